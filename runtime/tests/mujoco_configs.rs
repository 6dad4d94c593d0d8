//! The MuJoCo run configs load, build the reference's models and keep their
//! baselines reachable by `--set model.kind=...` (feature `mujoco`).
#![cfg(feature = "mujoco")]

use std::path::{Path, PathBuf};

use fgrl_runtime::config::{EnvConfig, RunConfig};
use fgrl_runtime::train::build_parts;

fn config_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../configs")
        .join(format!("{name}.toml"))
}

fn load(name: &str, overrides: &[&str]) -> RunConfig {
    let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    RunConfig::load(&config_path(name), &o).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn counts(name: &str, overrides: &[&str]) -> Vec<usize> {
    let (_, policy) = build_parts(&load(name, overrides)).unwrap();
    policy.param_counts()
}

#[test]
fn fgnn_parameter_counts_are_the_reference_ones() {
    for name in ["walker", "cheetah", "humanoid"] {
        assert_eq!(counts(name, &[]), vec![3481, 5519, 3700], "{name}");
    }
    assert_eq!(counts("hopper", &[]), vec![3481, 3669]);
}

#[test]
fn configs_hold_the_paper_settings() {
    for name in ["walker", "cheetah", "humanoid", "hopper"] {
        let c = load(name, &[]);
        assert_eq!(
            (c.optimizer.population, c.optimizer.sigma0),
            (64, 0.25),
            "{name}"
        );
        assert_eq!(
            (c.model.hidden, c.model.representation, c.model.rounds),
            (30, 20, 2)
        );
        assert!(c.reward.zero_on_terminal && c.reward.scale == 1.0);
        let EnvConfig::Mujoco(e) = &c.env else {
            panic!("{name}: not a MuJoCo config")
        };
        assert_eq!((e.frame_skip, e.max_steps), (4, 1000));
        // The one departure: Humanoid scales its observation velocities
        // (README, "Where we depart"); the other agents see them raw.
        let velocity_scale = if name == "humanoid" { 0.1 } else { 1.0 };
        assert_eq!(e.velocity_scale, velocity_scale, "{name}");
        assert!(c.notes().is_empty(), "{name}: {:?}", c.notes());
        let (_, policy) = build_parts(&c).unwrap();
        let h = policy.hierarchy();
        assert!(h.levels[1..].iter().all(|l| l.goal_period == 1), "{name}");
        assert_eq!(
            h.levels.last().unwrap().children[0].len(),
            h.levels[h.num_levels() - 2].len()
        );
    }
}

#[test]
fn hierarchies_have_the_reference_shape() {
    let (_, p) = build_parts(&load("walker", &[])).unwrap();
    let h = p.hierarchy();
    assert_eq!(h.levels[0].node_names[0], "torso");
    assert_eq!(
        h.levels[1].children,
        vec![vec![0], vec![1, 2, 3], vec![4, 5, 6]]
    );
    assert_eq!(h.levels[1].edges, vec![(0, 1), (0, 2)]);

    let (_, p) = build_parts(&load("humanoid", &[])).unwrap();
    let h = p.hierarchy();
    assert_eq!(h.levels[1].len(), 5);
    assert_eq!(h.levels[1].edges, vec![(0, 1), (0, 2), (0, 3), (0, 4)]);
    let sup = |name: &str| {
        let i = h.levels[0]
            .node_names
            .iter()
            .position(|n| n == name)
            .unwrap();
        h.levels[0].supervisors[i].clone()
    };
    assert_eq!(sup("torso"), vec![0]);
    assert_eq!(sup("right_thigh"), vec![0, 1]);
    assert_eq!(sup("left_lower_arm"), vec![4]);

    let (_, p) = build_parts(&load("hopper", &[])).unwrap();
    assert_eq!(p.hierarchy().num_levels(), 2);
    assert_eq!(p.hierarchy().levels[1].children, vec![vec![0, 1, 2, 3, 4]]);
}

#[test]
fn baselines_are_reachable_by_set() {
    assert_eq!(counts("walker", &["model.kind=gnn"]), vec![2911]);
    assert_eq!(counts("walker", &["model.kind=ds"]), vec![631]);
    assert_eq!(counts("walker", &["model.kind=mlp"]).len(), 1);
    assert_eq!(counts("walker", &["model.kind=fds"]).len(), 3);
    assert_eq!(counts("hopper", &["model.kind=fds"]).len(), 2);
    for name in ["walker", "cheetah", "humanoid", "hopper"] {
        let c = load(name, &["model.kind=gnn"]);
        assert!(c.hierarchy_unused());
        assert!(c.notes()[0].contains("not used"), "{:?}", c.notes());
        let (_, p) = build_parts(&c).unwrap();
        assert_eq!(p.num_levels(), 1);
    }
}

#[test]
fn model_file_is_resolved_like_the_other_paths() {
    let c = load("walker", &["env.model_file=morphologies/walker_7_main.xml"]);
    let EnvConfig::Mujoco(e) = &c.env else {
        panic!("not a MuJoCo config")
    };
    assert!(e.model_file.as_ref().unwrap().is_file());
    build_parts(&c).unwrap();
    let err = RunConfig::load(&config_path("walker"), &["env.agent=walker9".into()])
        .unwrap_err()
        .to_string();
    assert!(err.contains("walker9"), "{err}");
    let err = RunConfig::load(
        &config_path("walker"),
        &["hierarchy.kind=communities".into()],
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("clustering"), "{err}");
}
