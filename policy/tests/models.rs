//! Parameter counts, goal holding, allocation-free forward passes.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use fgrl_policy::{
    Aggregation, GoalActivation, Hierarchy, IntrinsicKind, ModelConfig, ModelKind, Policy,
};
use fgrl_sim::{ActionSpace, AgentGraph, EnvSpec};

struct Counting;
thread_local! {
    /// Allocations made by this thread (tests run on several threads at once).
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}
fn allocs() -> usize {
    ALLOCS.with(|c| c.get())
}
// SAFETY: every call is forwarded to the system allocator unchanged; the
// counter touches only a thread-local cell (`try_with`: no allocation, no
// panic during thread teardown).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: forwarding to the system allocator with the caller's layout.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: `p` was allocated by `System` with layout `l`.
        unsafe { System.dealloc(p, l) }
    }
}
#[global_allocator]
static GLOBAL: Counting = Counting;

fn ring(n: usize) -> Vec<(usize, usize)> {
    (0..n).map(|i| (i, (i + 1) % n)).collect()
}

fn clustering_spec(beta: usize, n_beta: usize) -> (EnvSpec, Vec<usize>) {
    let n = beta * n_beta;
    let spec = EnvSpec {
        name: "clustering".into(),
        graph: AgentGraph {
            node_names: (0..n).map(|i| format!("n{i}")).collect(),
            edges: ring(n),
            node_features: vec![0.0; 2 * n],
            feature_dim: 2,
        },
        obs_dim: beta + 3,
        state_dim: beta,
        action_space: ActionSpace::Discrete { n: 3 },
        max_steps: 50,
    };
    (spec, (0..n).map(|i| i / n_beta).collect())
}

fn walker_spec() -> EnvSpec {
    let names = [
        "torso",
        "thigh",
        "leg",
        "foot",
        "thigh_left",
        "leg_left",
        "foot_left",
    ];
    EnvSpec {
        name: "walker".into(),
        graph: AgentGraph {
            node_names: names.iter().map(|s| s.to_string()).collect(),
            edges: vec![(0, 1), (1, 2), (2, 3), (0, 4), (4, 5), (5, 6)],
            node_features: vec![0.0; 7],
            feature_dim: 1,
        },
        obs_dim: 20,
        state_dim: 19,
        action_space: ActionSpace::Continuous { dim: 1 },
        max_steps: 1000,
    }
}

fn config(kind: ModelKind) -> ModelConfig {
    ModelConfig {
        kind,
        hidden: 30,
        representation: 20,
        rounds: 2,
        child_aggregation: Aggregation::Mean,
        goal_aggregation: Aggregation::Sum,
        goal_activation: GoalActivation::Softmax,
        upper_goal_dim: None,
        worker_goal_columns: None,
        message_aggregation: Aggregation::Sum,
        goal_periods: Some(vec![5, 10]),
    }
}

fn walker_hierarchy(spec: &EnvSpec) -> Hierarchy {
    let text = r#"
        [[levels]]
        nodes = [
          { name = "sm-torso", children = ["torso"] },
          { name = "sm-right", children = ["thigh", "leg", "foot"] },
          { name = "sm-left", children = ["thigh_left", "leg_left", "foot_left"] },
        ]
        edges = [["sm-torso", "sm-right"], ["sm-torso", "sm-left"]]
        [[levels]]
        nodes = [{ name = "manager", children = "all" }]
    "#;
    Hierarchy::from_toml_str(text, "walker.toml", &spec.graph.node_names).unwrap()
}

#[test]
fn clustering_fgnn_counts_match_reference() {
    let (spec, comm) = clustering_spec(2, 10);
    let h =
        Hierarchy::communities(&spec.graph.node_names, &spec.graph.edges, &comm, [5, 10]).unwrap();
    let p = Policy::new(&config(ModelKind::Fgnn), &spec, Some(h)).unwrap();
    assert_eq!(p.param_counts(), vec![2733, 4452, 3142]);
}

#[test]
fn walker_sized_counts_match_reference() {
    let spec = walker_spec();
    let mut c = config(ModelKind::Fgnn);
    c.goal_activation = GoalActivation::Tanh;
    c.child_aggregation = Aggregation::Sum;
    c.goal_aggregation = Aggregation::Mean;
    c.goal_periods = None;
    let p = Policy::new(&c, &spec, Some(walker_hierarchy(&spec))).unwrap();
    assert_eq!(p.param_counts(), vec![3481, 5519, 3700]);
    assert_eq!(p.param_counts().iter().sum::<usize>(), 12_700);
    // Hopper-5 style: two levels.
    let two = Hierarchy::two_level(&spec.graph.node_names, &spec.graph.edges, 1).unwrap();
    let p = Policy::new(&c, &spec, Some(two)).unwrap();
    assert_eq!(p.param_counts(), vec![3481, 3669]);
    let p = Policy::new(&config(ModelKind::Gnn), &spec, None).unwrap();
    assert_eq!(p.param_counts(), vec![2911]);
    let p = Policy::new(&config(ModelKind::Ds), &spec, None).unwrap();
    assert_eq!(p.param_counts(), vec![631]);
    // The paper's table: GNN 4865 and DS 673 with width 32.
    let mut c32 = config(ModelKind::Gnn);
    c32.hidden = 32;
    c32.representation = 32;
    assert_eq!(
        Policy::new(&c32, &spec, None).unwrap().param_counts(),
        vec![4865]
    );
    c32.kind = ModelKind::Ds;
    assert_eq!(
        Policy::new(&c32, &spec, None).unwrap().param_counts(),
        vec![673]
    );
}

fn random_params(counts: &[usize], seed: u32) -> Vec<Vec<f32>> {
    let mut x = seed.wrapping_mul(2654435761).max(1);
    counts
        .iter()
        .map(|&c| {
            (0..c)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 17;
                    x ^= x << 5;
                    (x as f32 / u32::MAX as f32) * 2.0 - 1.0
                })
                .collect()
        })
        .collect()
}

fn clustering_obs(spec: &EnvSpec, t: usize, labels: &[usize]) -> Vec<f32> {
    let n = spec.num_nodes();
    let b = spec.state_dim;
    let mut obs = vec![0.0; spec.obs_len()];
    for i in 0..n {
        let row = &mut obs[i * spec.obs_dim..(i + 1) * spec.obs_dim];
        row[labels[i]] = 1.0;
        row[b] = 1.0 - t as f32 / 50.0;
        row[b + 1] = (i as f32 * 0.7).sin() * 3.0;
        row[b + 2] = (i as f32 * 1.3).cos() * 3.0;
    }
    obs
}

#[test]
fn goals_are_held_for_their_period() {
    let (spec, comm) = clustering_spec(2, 10);
    let h =
        Hierarchy::communities(&spec.graph.node_names, &spec.graph.edges, &comm, [5, 10]).unwrap();
    let policy = Policy::new(&config(ModelKind::Fgnn), &spec, Some(h)).unwrap();
    let params = random_params(&policy.param_counts(), 7);
    let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
    let mut st = policy.new_state();
    let mut actions = vec![0.0; spec.action_len()];
    let mut labels: Vec<usize> = (0..20).map(|i| i % 2).collect();
    let mut worker_goals = Vec::new();
    let mut sm_goals = Vec::new();
    for t in 0..20 {
        let obs = clustering_obs(&spec, t, &labels);
        policy.act(&refs, &obs, &mut st, &mut actions);
        worker_goals.push(st.goals(0).to_vec());
        sm_goals.push(st.goals(1).to_vec());
        for (l, a) in labels.iter_mut().zip(&actions) {
            *l = (*l + *a as usize + 1) % 2;
        }
    }
    for t in 0..20 {
        let w0 = t - t % 5;
        let s0 = t - t % 10;
        assert_eq!(
            worker_goals[t], worker_goals[w0],
            "worker goals changed at step {t}"
        );
        assert_eq!(
            sm_goals[t], sm_goals[s0],
            "sub-manager goals changed at step {t}"
        );
    }
    // ...and they do change when recomputed (the observation changed).
    assert_ne!(worker_goals[0], worker_goals[5]);
    // Goals are distributions over labels (softmax, one supervisor each).
    for row in worker_goals[3].chunks(2) {
        assert!((row[0] + row[1] - 1.0).abs() < 1e-5);
    }
}

#[test]
fn forward_and_intrinsic_do_not_allocate() {
    let (spec, comm) = clustering_spec(4, 10);
    let h =
        Hierarchy::communities(&spec.graph.node_names, &spec.graph.edges, &comm, [5, 10]).unwrap();
    for kind in [
        ModelKind::Fgnn,
        ModelKind::Fds,
        ModelKind::Gnn,
        ModelKind::Ds,
        ModelKind::Mlp,
    ] {
        let policy = Policy::new(&config(kind), &spec, Some(h.clone())).unwrap();
        let params = random_params(&policy.param_counts(), 3);
        let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
        let mut st = policy.new_state();
        let mut actions = vec![0.0; spec.action_len()];
        let labels: Vec<usize> = (0..40).map(|i| i % 4).collect();
        let obs = clustering_obs(&spec, 0, &labels);
        let mut r_int = vec![0.0; 3];
        policy.act(&refs, &obs, &mut st, &mut actions);
        let before = allocs();
        for _ in 0..25 {
            policy.act(&refs, &obs, &mut st, &mut actions);
            policy.intrinsic(&refs, IntrinsicKind::LabelMatch, &obs, &mut st, &mut r_int);
        }
        let after = allocs();
        assert_eq!(
            after,
            before,
            "{kind:?}: {} allocations in 25 steps",
            after - before
        );
        assert!(actions.iter().all(|&a| a == 0.0 || a == 1.0 || a == 2.0));
    }
}

#[test]
fn label_match_intrinsic_rewards_following_goals() {
    let (spec, comm) = clustering_spec(2, 10);
    let h =
        Hierarchy::communities(&spec.graph.node_names, &spec.graph.edges, &comm, [5, 10]).unwrap();
    let policy = Policy::new(&config(ModelKind::Fgnn), &spec, Some(h)).unwrap();
    let params = random_params(&policy.param_counts(), 11);
    let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
    let mut st = policy.new_state();
    let mut actions = vec![0.0; spec.action_len()];
    let labels = vec![0usize; 20];
    let obs = clustering_obs(&spec, 0, &labels);
    policy.act(&refs, &obs, &mut st, &mut actions);
    // Move every node to the label its goal points at: worker reward is 1 - 0.5.
    let target: Vec<usize> = st
        .goals(0)
        .chunks(2)
        .map(|g| if g[1] > g[0] { 1 } else { 0 })
        .collect();
    let next = clustering_obs(&spec, 1, &target);
    let mut r = [0.0f32; 2];
    policy.intrinsic(&refs, IntrinsicKind::LabelMatch, &next, &mut st, &mut r);
    assert!((r[0] - 0.5).abs() < 1e-6, "worker intrinsic {}", r[0]);
    // The opposite labels: 0 - 0.5.
    let wrong: Vec<usize> = target.iter().map(|&l| 1 - l).collect();
    let next = clustering_obs(&spec, 1, &wrong);
    policy.intrinsic(&refs, IntrinsicKind::LabelMatch, &next, &mut st, &mut r);
    assert!((r[0] + 0.5).abs() < 1e-6, "worker intrinsic {}", r[0]);
    assert!(r[1] >= -0.5 - 1e-6 && r[1] <= 0.5 + 1e-6);
}

#[test]
fn bad_params_are_refused_with_level() {
    let spec = walker_spec();
    let p = Policy::new(&config(ModelKind::Gnn), &spec, None).unwrap();
    let v = vec![0.0f32; 10];
    let msg = p.check_params(&[&v]).unwrap_err().to_string();
    assert!(msg.contains("level 0") && msg.contains("2911"), "{msg}");
}

/// The intrinsic reward encodes the next observation; the following `act`
/// reuses that encoding instead of computing it again. Actions and goals
/// must be the same bits as from a state that never computed an intrinsic
/// reward, also when the goals are held (the top level not recomputed) and
/// when `act` is given another observation or other parameters.
#[test]
fn act_after_intrinsic_equals_act_alone() {
    let spec = walker_spec();
    let h = walker_hierarchy(&spec);
    for periods in [vec![1, 1], vec![2, 3]] {
        let mut cfg = config(ModelKind::Fgnn);
        cfg.goal_activation = GoalActivation::Tanh;
        cfg.goal_periods = Some(periods.clone());
        let policy = Policy::new(&cfg, &spec, Some(h.clone())).unwrap();
        let params = random_params(&policy.param_counts(), 5);
        let other = random_params(&policy.param_counts(), 6);
        let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
        let other_refs: Vec<&[f32]> = other.iter().map(|p| p.as_slice()).collect();
        let (mut with, mut alone) = (policy.new_state(), policy.new_state());
        let (mut a1, mut a2) = (vec![0.0; spec.action_len()], vec![0.0; spec.action_len()]);
        let mut r_int = vec![0.0; 3];
        let mut x = 0.3f32;
        let mut obs_at = |t: usize| -> Vec<f32> {
            (0..spec.obs_len())
                .map(|i| {
                    x = (x * 3.7 + 0.11 * (i + t) as f32).sin();
                    x
                })
                .collect()
        };
        let mut obs = obs_at(0);
        for t in 0..40 {
            // Every 7th step: the intrinsic reward sees a different observation
            // than the next act; every 11th: act runs with other parameters.
            let p = if t % 11 == 10 { &other_refs } else { &refs };
            policy.act(p, &obs, &mut with, &mut a1);
            policy.act(p, &obs, &mut alone, &mut a2);
            assert_eq!(a1, a2, "{periods:?}: actions differ at step {t}");
            for l in 0..2 {
                assert_eq!(
                    with.goals(l),
                    alone.goals(l),
                    "{periods:?}: goals of level {l} at step {t}"
                );
            }
            let next = obs_at(t + 1);
            let seen = if t % 7 == 6 {
                obs_at(t + 100)
            } else {
                next.clone()
            };
            policy.intrinsic(&refs, IntrinsicKind::Cosine, &seen, &mut with, &mut r_int);
            obs = next;
        }
    }
}

/// With `worker_goal_columns`, a worker's goal has one value per listed
/// column and its intrinsic reward compares the goal with the change of
/// those columns only: here one column, so 1 + cos is 2 where the goal's
/// sign is the change's, 0 where it is not, whatever the other columns did.
#[test]
fn worker_goals_over_chosen_columns_compare_those_columns_only() {
    let spec = walker_spec();
    let mut cfg = config(ModelKind::Fgnn);
    cfg.goal_activation = GoalActivation::Tanh;
    cfg.goal_periods = None;
    let full = Policy::new(&cfg, &spec, Some(walker_hierarchy(&spec))).unwrap();
    cfg.worker_goal_columns = Some(vec![7]);
    let policy = Policy::new(&cfg, &spec, Some(walker_hierarchy(&spec))).unwrap();
    assert_eq!(policy.worker_goal_columns(), &[7]);
    // psi of level 1 emits 1 value a worker instead of 19: 18 × (30 + 1) fewer.
    assert_eq!(full.param_counts()[1] - policy.param_counts()[1], 18 * 31);
    let params = random_params(&policy.param_counts(), 3);
    let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
    let mut st = policy.new_state();
    let obs: Vec<f32> = (0..spec.obs_len())
        .map(|i| (i as f32 * 0.37).sin())
        .collect();
    let mut act = vec![0.0; spec.action_len()];
    policy.act(&refs, &obs, &mut st, &mut act);
    let goals = st.goals(0).to_vec();
    assert_eq!(goals.len(), spec.num_nodes());
    // Every other column moves at random; column 7 moves by +1 for
    // the first three nodes and by -1 for the rest.
    let mut next = obs.clone();
    for (i, v) in next.iter_mut().enumerate() {
        let (node, col) = (i / spec.obs_dim, i % spec.obs_dim);
        *v += if col == 7 {
            if node < 3 {
                1.0
            } else {
                -1.0
            }
        } else {
            ((i * 7919) % 13) as f32 - 6.0
        };
    }
    let expected: f32 = (0..spec.num_nodes())
        .map(|i| {
            let change = if i < 3 { 1.0 } else { -1.0 };
            if goals[i] == 0.0 {
                0.0
            } else if goals[i] * change > 0.0 {
                2.0
            } else {
                0.0
            }
        })
        .sum::<f32>()
        / spec.num_nodes() as f32;
    let mut r_int = vec![0.0; 2];
    policy.intrinsic(&refs, IntrinsicKind::Cosine, &next, &mut st, &mut r_int);
    assert!(
        (r_int[0] - expected).abs() < 1e-6,
        "{} vs {expected}",
        r_int[0]
    );
    // The goals' signs are not all one: the test sees both cases.
    assert!(goals.iter().any(|&g| g > 0.0) && goals.iter().any(|&g| g < 0.0));

    for (cols, says) in [
        (vec![19], "column 19 is outside the node state (0..19)"),
        (vec![7, 3], "increasing order"),
        (vec![], "lists no column"),
    ] {
        cfg.worker_goal_columns = Some(cols);
        let err = Policy::new(&cfg, &spec, Some(walker_hierarchy(&spec)))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("model.worker_goal_columns") && err.contains(says),
            "{err}"
        );
    }
}
