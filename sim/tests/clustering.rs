//! Tests of the clustering environment, its graph generator / file format and
//! the NMI metric.

use fgrl_sim::clustering::{
    ClusteringConfig, ClusteringEnv, CommunityGraph, CutDenominator, DEFAULT_MAX_STEPS,
};
use fgrl_sim::metrics::{entropy, mutual_information, nmi, ContingencyTable};
use fgrl_sim::{ActionSpace, Env, SimError};

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/clustering-b2n10-graph.json"
);

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

macro_rules! assert_close {
    ($a:expr, $b:expr, $tol:expr) => {{
        let (a, b) = ($a as f64, $b as f64);
        assert!(close(a, b, $tol), "{} = {a}, expected {b}", stringify!($a));
    }};
}

/// Path 0 - 1 - 2 - 3; communities {0, 1} and {2, 3}.
/// Degrees 1, 2, 2, 1; vol = 6.
/// Ã weights: w01 = w23 = 1/√2, w12 = 1/2.
fn path4() -> CommunityGraph {
    CommunityGraph {
        num_nodes: 4,
        communities: vec![0, 0, 1, 1],
        coords: vec![[-2.0, 0.5], [-1.5, 0.0], [1.5, 0.25], [2.0, -0.5]],
        edges: vec![(0, 1), (1, 2), (2, 3)],
        source: None,
    }
}

/// Path 0 - 1 - 2 - 3 - 4 - 5; communities {0, 1}, {2, 3}, {4, 5}.
fn path6() -> CommunityGraph {
    CommunityGraph {
        num_nodes: 6,
        communities: vec![0, 0, 1, 1, 2, 2],
        coords: (0..6).map(|i| [i as f32, -(i as f32) / 2.0]).collect(),
        edges: vec![(0, 1), (1, 2), (2, 3), (3, 4), (4, 5)],
        source: None,
    }
}

fn env_on(graph: CommunityGraph) -> ClusteringEnv {
    ClusteringEnv::from_graph(graph, DEFAULT_MAX_STEPS).unwrap()
}

/// Action moving `label` to `target` in one step, when they are at most one
/// apart (mod β).
fn action_towards(label: usize, target: usize, beta: usize) -> f32 {
    match (target + beta - label) % beta {
        0 => 1.0,
        1 => 2.0,
        d if d == beta - 1 => 0.0,
        _ => panic!("target not reachable in one step"),
    }
}

fn obs_buf(env: &ClusteringEnv) -> Vec<f32> {
    vec![f32::NAN; env.spec().obs_len()]
}

// ---------------------------------------------------------------- reward ---

#[test]
fn reward_of_hand_partitions() {
    let env = env_on(path4());
    let s2 = std::f64::consts::SQRT_2;

    // Solved [0,0,1,1]: tr(CᵀÃC) = 2(w01 + w23) = 2√2; L_cut = −2√2/6 = −√2/3;
    // sizes (2,2): CᵀC/‖·‖ = I/√2, so L_orth = 0. Reward √2/3 ≈ 0.4714045.
    let l = env.mincut_losses(&[0, 0, 1, 1]);
    assert_close!(l.cut, -s2 / 3.0, 1e-12);
    assert_close!(l.orth, 0.0, 1e-12);
    assert_close!(l.reward(), 0.471_404_520_8, 1e-9);
    // Label permutation does not matter.
    assert_close!(
        env.mincut_losses(&[1, 1, 0, 0]).reward(),
        0.471_404_520_8,
        1e-9
    );

    // One label [0,0,0,0]: tr = 2(1/√2 + 1/√2 + 1/2) = 2√2 + 1; L_cut = −(2√2+1)/6
    // ≈ −0.6380712. Sizes (4,0): CᵀC/‖·‖ = diag(1,0), minus I/√2 gives
    // diag(1 − 1/√2, −1/√2), norm √((1−1/√2)² + 1/2) ≈ 0.7653669.
    // Reward 0.6380712 − 0.7653669 ≈ −0.1272957.
    let l = env.mincut_losses(&[0, 0, 0, 0]);
    assert_close!(l.cut, -(2.0 * s2 + 1.0) / 6.0, 1e-12);
    assert_close!(l.orth, 0.765_366_864_7, 1e-9);
    assert_close!(l.reward(), -0.127_295_677_3, 1e-9);
    assert_close!(
        env.mincut_losses(&[1, 1, 1, 1]).reward(),
        -0.127_295_677_3,
        1e-9
    );

    // [0,1,1,1]: same-label edges (1,2), (2,3): tr = 2(1/2 + 1/√2) ≈ 2.4142136,
    // L_cut ≈ −0.4023689. Sizes (1,3), ‖·‖ = √10: (1/√10 − 1/√2, 3/√10 − 1/√2)
    // = (−0.3908790, 0.2415764), norm ≈ 0.4595058. Reward ≈ −0.0571369.
    assert_close!(
        env.mincut_losses(&[0, 1, 1, 1]).reward(),
        -0.057_136_914_0,
        1e-9
    );

    // The paper's denominator Σ Ã_ij = 2√2 + 1: solved 2√2/(2√2+1) ≈ 0.7387961,
    // one label 1 − 0.7653669 ≈ 0.2346331.
    let paper = env.with_cut_denominator(CutDenominator::NormalizedDegree);
    assert_close!(
        paper.mincut_losses(&[0, 0, 1, 1]).reward(),
        0.738_796_125_0,
        1e-9
    );
    assert_close!(paper.mincut_losses(&[0, 0, 0, 0]).cut, -1.0, 1e-12);
    assert_close!(
        paper.mincut_losses(&[0, 0, 0, 0]).reward(),
        0.234_633_135_3,
        1e-9
    );
}

#[test]
fn reward_of_reference_graph() {
    // The reference implementation gives 0.2327 (solved, before the bonus)
    // and −0.4956 (all one label) on this graph.
    let graph = CommunityGraph::from_json_file(FIXTURE).unwrap();
    let env = env_on(graph.clone());
    let solved = env.mincut_losses(&graph.communities);
    assert_close!(solved.reward(), 0.2327, 5e-5);
    assert_close!(solved.orth, 0.0, 1e-12);
    let one = env.mincut_losses(&[0; 20]);
    assert_close!(one.reward(), -0.4956, 5e-5);
    assert_close!(one.orth, 0.765_366_864_7, 1e-9);
    assert_close!(
        env.terminal_reward(&graph.communities, 3),
        0.2327 + 47.0,
        5e-5
    );
}

// ------------------------------------------------------------ dynamics ---

#[test]
fn termination_on_solve_with_bonus() {
    for (graph, seed) in [(path4(), 7u64), (path6(), 11)] {
        let mut env = env_on(graph.clone());
        let beta = env.beta();
        let mut obs = obs_buf(&env);
        env.reset(seed, &mut obs);
        assert!(!env.is_solved());

        // Three steps of "stay" keep the (unsolved) labels: no reward, not done.
        for _ in 0..3 {
            let out = env.step(&vec![1.0; graph.num_nodes], &mut obs);
            assert_eq!(out.reward, 0.0);
            assert!(!out.done());
        }
        // Then move every node to its community's label: solved at t = 4.
        let actions: Vec<f32> = env
            .labels()
            .iter()
            .zip(&graph.communities)
            .map(|(&l, &c)| action_towards(l, c, beta))
            .collect();
        let out = env.step(&actions, &mut obs);
        assert_eq!(env.labels(), &graph.communities[..]);
        assert!(out.terminated && !out.truncated);
        assert_eq!(env.steps(), 4);
        let expected = env.mincut_losses(&graph.communities).reward() + (50.0 - 4.0);
        assert_close!(out.reward, expected, 1e-4);
        let stats = env.episode_stats();
        assert_eq!(stats.success, Some(1.0));
        assert_close!(stats.nmi.unwrap(), 1.0, 1e-6);
    }
    // path4 solved after 4 steps: √2/3 + 46 ≈ 46.4714045.
    let mut env = env_on(path4());
    let mut obs = obs_buf(&env);
    env.reset(3, &mut obs);
    let actions: Vec<f32> = env
        .labels()
        .iter()
        .zip([0, 0, 1, 1])
        .map(|(&l, c)| action_towards(l, c, 2))
        .collect();
    let out = env.step(&actions, &mut obs);
    assert!(out.terminated);
    assert_close!(out.reward, 49.471_404_5, 1e-4);
}

#[test]
fn solved_means_any_permutation_of_labels() {
    let env = env_on(path6());
    assert!(env.is_partition_solved(&[2, 2, 0, 0, 1, 1]));
    assert!(env.is_partition_solved(&[0, 0, 1, 1, 2, 2]));
    assert!(!env.is_partition_solved(&[0, 0, 0, 0, 1, 1])); // two communities share a label
    assert!(!env.is_partition_solved(&[0, 1, 1, 1, 2, 2])); // a community split
}

#[test]
fn truncation_at_t() {
    let mut env = ClusteringEnv::from_graph(path4(), 50).unwrap();
    let mut obs = obs_buf(&env);
    env.reset(5, &mut obs);
    let start = env.labels().to_vec();
    for t in 1..=50 {
        let out = env.step(&[1.0; 4], &mut obs);
        if t < 50 {
            assert_eq!(out.reward, 0.0, "step {t}");
            assert!(!out.done(), "step {t}");
        } else {
            assert!(out.truncated && !out.terminated);
            // No bonus at t = T.
            let expected = env.mincut_losses(&start).reward();
            assert_close!(out.reward, expected, 1e-6);
            assert_close!(env.terminal_reward(&start, 50), expected, 1e-12);
        }
    }
    assert_eq!(env.labels(), &start[..]);
    assert_eq!(env.episode_stats().success, Some(0.0));
    // Time feature reaches 0 at t = T.
    assert_eq!(obs[2], 0.0);
}

#[test]
fn short_episode_limit() {
    let mut env = ClusteringEnv::from_graph(path4(), 3).unwrap();
    assert_eq!(env.spec().max_steps, 3);
    let mut obs = obs_buf(&env);
    env.reset(1, &mut obs);
    assert!(!env.step(&[1.0; 4], &mut obs).done());
    assert!(!env.step(&[1.0; 4], &mut obs).done());
    assert!(env.step(&[1.0; 4], &mut obs).truncated);
}

#[test]
#[should_panic(expected = "finished episode")]
fn step_after_done_panics() {
    let mut env = ClusteringEnv::from_graph(path4(), 1).unwrap();
    let mut obs = obs_buf(&env);
    env.reset(1, &mut obs);
    assert!(env.step(&[1.0; 4], &mut obs).truncated);
    env.step(&[1.0; 4], &mut obs);
}

#[test]
fn wrap_around_labels_and_action_clamping() {
    let mut env = env_on(path6());
    let mut obs = obs_buf(&env);
    env.reset(2, &mut obs);
    let before = env.labels().to_vec();

    // All left: label ← (label − 1) mod 3, so 0 → 2.
    env.step(&[0.0; 6], &mut obs);
    let left: Vec<usize> = before.iter().map(|&l| (l + 2) % 3).collect();
    assert_eq!(env.labels(), &left[..]);
    // All right twice undoes left once and moves once more: 2 → 0 wraps.
    env.step(&[2.0; 6], &mut obs);
    assert_eq!(env.labels(), &before[..]);

    // Out of range values are rounded and clamped: −5 → left, 7 → right,
    // 1.4 → stay, 0.6 → stay, NaN → stay, 1.6 → right.
    let prev = env.labels().to_vec();
    env.step(&[-5.0, 7.0, 1.4, 0.6, f32::NAN, 1.6], &mut obs);
    let expected = [
        (prev[0] + 2) % 3,
        (prev[1] + 1) % 3,
        prev[2],
        prev[3],
        prev[4],
        (prev[5] + 1) % 3,
    ];
    // (Uniform shifts keep an unsolved partition unsolved, so the episode
    // is still running here; this step may solve it, which is fine.)
    assert_eq!(env.labels(), &expected[..]);
}

#[test]
fn wrap_around_on_two_labels() {
    let mut env = env_on(path4());
    let mut obs = obs_buf(&env);
    env.reset(9, &mut obs);
    let before = env.labels().to_vec();
    // With β = 2 left and right both flip the label.
    env.step(&[0.0, 2.0, 0.0, 2.0], &mut obs);
    let flipped: Vec<usize> = before.iter().map(|&l| 1 - l).collect();
    assert_eq!(env.labels(), &flipped[..]);
}

// --------------------------------------------------------- observation ---

#[test]
fn observation_layout_and_spec() {
    let graph = path6();
    let mut env = env_on(graph.clone());
    let spec = env.spec().clone();
    assert_eq!(spec.state_dim, 3);
    assert_eq!(spec.obs_dim, 6);
    assert_eq!(spec.action_space, ActionSpace::Discrete { n: 3 });
    assert_eq!(spec.max_steps, 50);
    assert_eq!(spec.obs_len(), 36);
    assert_eq!(spec.action_len(), 6);
    assert_eq!(spec.graph.feature_dim, 2);
    assert_eq!(spec.graph.node_names, ["n0", "n1", "n2", "n3", "n4", "n5"]);
    assert_eq!(spec.graph.edges, graph.edges);
    let flat: Vec<f32> = graph.coords.iter().flatten().copied().collect();
    assert_eq!(spec.graph.node_features, flat);

    let check = |env: &ClusteringEnv, obs: &[f32], time: f32| {
        for (i, row) in obs.chunks(6).enumerate() {
            let mut onehot = [0.0; 3];
            onehot[env.labels()[i]] = 1.0;
            assert_eq!(&row[..3], &onehot, "node {i}");
            assert_close!(row[3], time, 1e-6);
            assert_eq!([row[4], row[5]], graph.coords[i], "node {i}");
        }
    };
    let mut obs = obs_buf(&env);
    env.reset(4, &mut obs);
    check(&env, &obs, 1.0);
    env.step(&[2.0, 1.0, 0.0, 2.0, 1.0, 0.0], &mut obs);
    check(&env, &obs, 1.0 - 1.0 / 50.0);
}

// --------------------------------------------------------------- reset ---

#[test]
fn reset_is_deterministic_and_never_solved() {
    let graph = CommunityGraph::from_json_file(FIXTURE).unwrap();
    let mut a = env_on(graph);
    let mut b = a.clone();
    let (mut oa, mut ob) = (obs_buf(&a), obs_buf(&b));
    a.reset(42, &mut oa);
    b.reset(42, &mut ob);
    assert_eq!(oa, ob);
    let first = a.labels().to_vec();

    // Run a while, then reset with the same seed: same start.
    a.step(&[2.0; 20], &mut oa);
    a.reset(42, &mut oa);
    assert_eq!(a.labels(), &first[..]);
    assert_eq!(oa, ob);

    b.reset(43, &mut ob);
    assert_ne!(b.labels(), &first[..]);

    // On the 2-node-per-community path, a random draw is solved with
    // probability 2/16; reset must redraw those.
    let mut env = env_on(path4());
    let mut obs = obs_buf(&env);
    for seed in 0..200 {
        env.reset(seed, &mut obs);
        assert!(!env.is_partition_solved(env.labels()), "seed {seed}");
        assert!(!env.is_solved() && !env.is_done());
        assert_eq!(env.steps(), 0);
    }
}

#[test]
fn clones_share_the_graph() {
    let env = env_on(path4());
    let other = env.clone();
    assert!(std::ptr::eq(env.graph(), other.graph()));
    assert_eq!(env.communities(), &[0, 0, 1, 1]);
}

#[test]
fn episode_stats_report_nmi_of_current_labels() {
    let graph = CommunityGraph::from_json_file(FIXTURE).unwrap();
    let mut env = env_on(graph.clone());
    let mut obs = obs_buf(&env);
    env.reset(8, &mut obs);
    let stats = env.episode_stats();
    assert_eq!(stats.success, Some(0.0));
    let expected = nmi(env.labels(), &graph.communities) as f32;
    assert_eq!(stats.nmi, Some(expected));
    assert!(expected < 0.9);
}

// ----------------------------------------------------------------- NMI ---

#[test]
fn nmi_known_pairs() {
    // Identical up to a permutation (and arbitrary label values).
    assert_close!(nmi(&[0, 0, 1, 1, 2], &[2, 2, 0, 0, 1]), 1.0, 1e-12);
    assert_close!(nmi(&[5, 5, 9, 9], &[0, 0, 1, 1]), 1.0, 1e-12);
    // Independent: every combination once.
    assert_close!(nmi(&[0, 0, 1, 1], &[0, 1, 0, 1]), 0.0, 1e-12);

    // a = [0,0,1,1], b = [0,0,0,1]. H(a) = ln 2 ≈ 0.6931472,
    // H(b) = −(¾ ln ¾ + ¼ ln ¼) ≈ 0.5623351. Cells: (0,0)=2, (1,0)=1, (1,1)=1:
    // I = ½ ln(4·2/(2·3)) + ¼ ln(4·1/(2·3)) + ¼ ln(4·1/(2·1))
    //   = ½ ln(4/3) + ¼ ln(2/3) + ¼ ln 2 ≈ 0.2157616.
    // NMI = 2·0.2157616 / (0.6931472 + 0.5623351) ≈ 0.3437110.
    let (a, b) = ([0, 0, 1, 1], [0, 0, 0, 1]);
    assert_close!(entropy(&a), std::f64::consts::LN_2, 1e-12);
    assert_close!(entropy(&b), 0.562_335_144_6, 1e-9);
    assert_close!(mutual_information(&a, &b), 0.215_761_554_3, 1e-9);
    assert_close!(nmi(&a, &b), 0.343_711_018_5, 1e-9);
    assert_close!(nmi(&b, &a), 0.343_711_018_5, 1e-9);
}

#[test]
fn nmi_degenerate_cases() {
    // Both single-cluster: the same partition.
    assert_eq!(nmi(&[3, 3, 3], &[0, 0, 0]), 1.0);
    assert_eq!(nmi(&[], &[]), 1.0);
    // One single-cluster, the other not: no shared information.
    assert_eq!(nmi(&[0, 0, 0, 0], &[0, 1, 0, 1]), 0.0);
    assert_eq!(nmi(&[0, 1, 2, 3], &[7, 7, 7, 7]), 0.0);
}

#[test]
#[should_panic(expected = "different lengths")]
fn nmi_rejects_length_mismatch() {
    nmi(&[0, 1], &[0]);
}

#[test]
fn contingency_table_counts() {
    let t = ContingencyTable::new(&[0, 0, 1, 1, 7], &[4, 5, 5, 5, 4]);
    assert_eq!(t.row_labels, [0, 1, 7]);
    assert_eq!(t.col_labels, [4, 5]);
    assert_eq!(t.counts, [1, 1, 0, 2, 1, 0]);
    assert_eq!(t.get(1, 1), 2);
    assert_eq!(t.total(), 5);
    assert_eq!(t.row_sums(), [2, 2, 1]);
    assert_eq!(t.col_sums(), [2, 3]);
}

// ----------------------------------------------------------- generator ---

#[test]
fn generator_properties() {
    for (beta, n_beta) in [(2usize, 10usize), (3, 5), (4, 10)] {
        let g = CommunityGraph::generate(beta, n_beta, 1);
        let n = beta * n_beta;
        assert_eq!(g.num_nodes, n);
        assert_eq!(g.coords.len(), n);
        assert_eq!(g.community_sizes(), vec![n_beta; beta]);
        assert!((0..n).all(|i| g.communities[i] == i / n_beta));
        assert!(g.isolated_nodes().is_empty());
        g.validate().unwrap();

        // Coordinates within √N_β of the community centre.
        for (i, c) in g.coords.iter().enumerate() {
            let centre = CommunityGraph::community_centre(beta, n, g.communities[i]);
            let d = ((c[0] as f64 - centre[0]).powi(2) + (c[1] as f64 - centre[1]).powi(2)).sqrt();
            assert!(d < (n_beta as f64).sqrt() + 1e-5, "node {i} at {d}");
        }

        // Inter-community edges: int((N² − Σ size²)/(2N)) = N_β(β−1)/2 rounded down.
        let inter = g
            .edges
            .iter()
            .filter(|&&(i, j)| g.communities[i] != g.communities[j])
            .count();
        let expected = (n * n - beta * n_beta * n_beta) / (2 * n);
        assert_eq!(inter, expected);
        assert_eq!(CommunityGraph::inter_edge_count(beta, n_beta), expected);

        // Intra-community edges: exactly the pairs closer than ε (up to f32 storage).
        let eps = CommunityGraph::epsilon(n);
        for i in 0..n {
            for j in i + 1..n {
                if g.communities[i] != g.communities[j] {
                    continue;
                }
                let (a, b) = (g.coords[i], g.coords[j]);
                let d = (((a[0] - b[0]) as f64).powi(2) + ((a[1] - b[1]) as f64).powi(2)).sqrt();
                let has = g.edges.binary_search(&(i, j)).is_ok();
                if has {
                    assert!(d <= eps + 1e-4, "edge ({i},{j}) at {d} > {eps}");
                } else {
                    assert!(d >= eps - 1e-4, "missing edge ({i},{j}) at {d} < {eps}");
                }
            }
        }
        // Sorted, i < j, no duplicates.
        assert!(g.edges.windows(2).all(|w| w[0] < w[1]));
        assert!(g.edges.iter().all(|&(i, j)| i < j));
    }
    // Reference numbers: β=2,N_β=10 → 5 inter edges; β=4,N_β=10 → 15; β=6,N_β=40 → 100.
    assert_eq!(CommunityGraph::inter_edge_count(2, 10), 5);
    assert_eq!(CommunityGraph::inter_edge_count(4, 10), 15);
    assert_eq!(CommunityGraph::inter_edge_count(6, 40), 100);
    assert_close!(CommunityGraph::epsilon(20), 1.495_348_781, 1e-8);
}

#[test]
fn generator_seeds() {
    let a = CommunityGraph::generate(2, 10, 3);
    assert_eq!(a, CommunityGraph::generate(2, 10, 3));
    let b = CommunityGraph::generate(2, 10, 5);
    assert_ne!(a.edges, b.edges);
    assert_ne!(a.coords, b.coords);

    // Seeds 12..=20 give graphs with isolated nodes, so 12 regenerates up to 21.
    let regen = CommunityGraph::generate(2, 10, 12);
    let direct = CommunityGraph::generate(2, 10, 21);
    assert_eq!(regen.edges, direct.edges);
    assert_eq!(regen.coords, direct.coords);
    assert!(regen.source.as_deref().unwrap().contains("used seed 21"));
}

#[test]
fn generator_rejects_bad_parameters() {
    for (beta, n_beta, field) in [(1, 10, "beta"), (0, 10, "beta"), (2, 1, "n_beta")] {
        match CommunityGraph::try_generate(beta, n_beta, 0) {
            Err(SimError::BadParameter { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{beta},{n_beta}: {other:?}"),
        }
    }
}

#[test]
fn reference_graph_matches_centre_convention() {
    // pygsp puts community k at angle 2π(k+1)/β: for β = 2, community 0 sits
    // around (−√20, 0) and community 1 around (+√20, 0).
    let g = CommunityGraph::from_json_file(FIXTURE).unwrap();
    assert_eq!(g.num_nodes, 20);
    assert_eq!(g.edges.len(), 36);
    let inter = g
        .edges
        .iter()
        .filter(|&&(i, j)| g.communities[i] != g.communities[j])
        .count();
    assert_eq!(inter, CommunityGraph::inter_edge_count(2, 10));
    for (i, c) in g.coords.iter().enumerate() {
        let centre = CommunityGraph::community_centre(2, 20, g.communities[i]);
        let d = ((c[0] as f64 - centre[0]).powi(2) + (c[1] as f64 - centre[1]).powi(2)).sqrt();
        assert!(d < 10f64.sqrt(), "node {i} at {d} from its centre");
    }
}

// ---------------------------------------------------------------- JSON ---

#[test]
fn json_round_trip() {
    let g = CommunityGraph::generate(3, 6, 4);
    let text = g.to_json();
    assert_eq!(CommunityGraph::from_json_str(&text).unwrap(), g);

    let fixture = CommunityGraph::from_json_file(FIXTURE).unwrap();
    assert_eq!(
        CommunityGraph::from_json_str(&fixture.to_json()).unwrap(),
        fixture
    );

    let path = std::env::temp_dir().join(format!("fgrl-sim-roundtrip-{}.json", std::process::id()));
    g.write_json_file(&path).unwrap();
    let back = CommunityGraph::from_json_file(&path);
    std::fs::remove_file(&path).ok();
    assert_eq!(back.unwrap(), g);
}

#[test]
fn json_accepts_reversed_edges_and_no_degrees() {
    let text = r#"{"n_nodes": 4, "community_of_node": [0, 0, 1, 1],
        "undirected_edges": [[2, 1], [1, 0], [3, 2]],
        "coords_float32": [[0, 0], [1, 0], [2, 0], [3, 0]]}"#;
    let g = CommunityGraph::from_json_str(text).unwrap();
    assert_eq!(g.edges, [(0, 1), (1, 2), (2, 3)]);
    assert_eq!(g.source, None);
    assert_eq!(g.degrees(), [1, 2, 2, 1]);
}

fn format_error(text: &str) -> String {
    match CommunityGraph::from_json_str(text) {
        Err(SimError::GraphFormat { path, message }) => {
            assert_eq!(path, "<inline>");
            message
        }
        other => panic!("expected GraphFormat, got {other:?}"),
    }
}

#[test]
fn malformed_json_errors_name_the_problem() {
    let good = path4();
    let base = |edges: &str, extra: &str| {
        format!(
            r#"{{"n_nodes": 4, "community_of_node": [0, 0, 1, 1], "undirected_edges": {edges},
                "coords_float32": [[0, 0], [1, 0], [2, 0], [3, 0]]{extra}}}"#
        )
    };
    assert!(CommunityGraph::from_json_str(&good.to_json()).is_ok());

    let m = format_error(&base("[[0, 1], [1, 2], [2, 2], [2, 3]]", ""));
    assert!(
        m.contains("self loop") && m.contains("undirected_edges[2]"),
        "{m}"
    );
    let m = format_error(&base("[[0, 1], [1, 4], [2, 3]]", ""));
    assert!(m.contains("node 4 out of range"), "{m}");
    let m = format_error(&base("[[0, 1], [1, 2]]", ""));
    assert!(m.contains("node 3 is isolated"), "{m}");
    let m = format_error(&base("[[0, 1], [1, 2], [2, 3], [2, 1]]", ""));
    assert!(m.contains("(1, 2) listed twice"), "{m}");
    let m = format_error(&base(
        "[[0, 1], [1, 2], [2, 3]]",
        r#", "degrees": [1, 2, 2, 2]"#,
    ));
    assert!(m.contains("degrees[3]"), "{m}");
    let m = format_error(&base("[[0, 1], [1, 2], [2, 3]]", r#", "comment": "x""#));
    assert!(m.contains("unknown field `comment`"), "{m}");
    let m = format_error(&base("[[0, 1], [1, -2], [2, 3]]", ""));
    assert!(m.contains("-2"), "{m}");

    let m = format_error(
        r#"{"n_nodes": 2, "community_of_node": [0, 1], "undirected_edges": [[0, 1]]}"#,
    );
    assert!(m.contains("missing field `coords_float32`"), "{m}");
    let m = format_error(
        r#"{"community_of_node": [0, 1], "undirected_edges": [[0, 1]], "coords_float32": [[0,0],[1,1]]}"#,
    );
    assert!(m.contains("missing field `n_nodes`"), "{m}");
    let m = format_error(
        r#"{"n_nodes": 3, "community_of_node": [0, 1], "undirected_edges": [[0, 1]], "coords_float32": [[0,0],[1,1]]}"#,
    );
    assert!(m.contains("community_of_node has 2 entries"), "{m}");
    let m = format_error(
        r#"{"n_nodes": 3, "community_of_node": [0, 2, 2], "undirected_edges": [[0, 1], [1, 2]], "coords_float32": [[0,0],[1,1],[2,2]]}"#,
    );
    assert!(m.contains("community 1 has no nodes"), "{m}");
    let m = format_error("not json");
    assert!(!m.is_empty());
}

#[test]
fn missing_file_is_an_io_error() {
    match CommunityGraph::from_json_file("/nonexistent/fgrl/graph.json") {
        Err(e @ SimError::Missing { .. }) => assert_eq!(
            e.to_string(),
            "graph file /nonexistent/fgrl/graph.json does not exist"
        ),
        other => panic!("expected Missing, got {other:?}"),
    }
}

// -------------------------------------------------------------- config ---

#[test]
fn config_defaults_and_strictness() {
    let cfg: ClusteringConfig =
        serde_json::from_str(r#"{"beta": 2, "n_beta": 10, "seed": 1}"#).unwrap();
    assert_eq!(cfg, ClusteringConfig::new(2, 10, 1));
    assert_eq!(cfg.max_steps, 50);
    assert_eq!(cfg.cut_denominator, CutDenominator::Volume);
    let cfg: ClusteringConfig = serde_json::from_str(
        r#"{"beta": 2, "n_beta": 10, "seed": 1, "cut_denominator": "normalized_degree", "max_steps": 20}"#,
    )
    .unwrap();
    assert_eq!(cfg.cut_denominator, CutDenominator::NormalizedDegree);
    assert_eq!(cfg.max_steps, 20);
    assert!(serde_json::from_str::<ClusteringConfig>(
        r#"{"beta": 2, "n_beta": 10, "seed": 1, "T": 5}"#
    )
    .is_err());
}

#[test]
fn env_from_config() {
    let env = ClusteringEnv::new(&ClusteringConfig::new(2, 10, 1)).unwrap();
    assert_eq!(env.graph(), &CommunityGraph::generate(2, 10, 1));
    assert_eq!(env.spec().num_nodes(), 20);

    let mut cfg = ClusteringConfig::new(2, 10, 99);
    cfg.graph_file = Some(FIXTURE.into());
    cfg.cut_denominator = CutDenominator::NormalizedDegree;
    let env = ClusteringEnv::new(&cfg).unwrap();
    assert_eq!(
        env.graph(),
        &CommunityGraph::from_json_file(FIXTURE).unwrap()
    );
    assert_eq!(env.cut_denominator(), CutDenominator::NormalizedDegree);

    cfg.beta = 3;
    assert!(
        matches!(ClusteringEnv::new(&cfg), Err(SimError::BadParameter { field, .. }) if field == "beta")
    );
    cfg.beta = 2;
    cfg.n_beta = 11;
    assert!(
        matches!(ClusteringEnv::new(&cfg), Err(SimError::BadParameter { field, .. }) if field == "n_beta")
    );
    let mut cfg = ClusteringConfig::new(2, 10, 1);
    cfg.max_steps = 0;
    assert!(
        matches!(ClusteringEnv::new(&cfg), Err(SimError::BadParameter { field, .. }) if field == "max_steps")
    );
}

#[test]
fn from_graph_validates() {
    let mut g = path4();
    g.edges.push((3, 3));
    assert!(matches!(
        ClusteringEnv::from_graph(g, 50),
        Err(SimError::GraphFormat { .. })
    ));
    let mut g = path4();
    g.communities = vec![0; 4];
    assert!(matches!(
        ClusteringEnv::from_graph(g, 50),
        Err(SimError::BadParameter { field, .. }) if field == "beta"
    ));
}
