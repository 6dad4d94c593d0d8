//! `fgrl analyse reach`: the branch steps replay the real ones, and the
//! figures are the policy's own intrinsic reward and its bounds.
#![cfg(feature = "mujoco")]

use std::path::{Path, PathBuf};

use fgrl_runtime::config::RunConfig;
use fgrl_runtime::reach::{reach, reach_episode, ReachError};
use fgrl_runtime::rollout::EnvPrototype;
use fgrl_runtime::train::{build_parts, initial_means};

fn config(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../configs")
        .join(name)
}

#[test]
fn a_fresh_walkers_workers_are_bounded_by_their_best_and_worst_actions() {
    let config = RunConfig::load(&config("walker.toml"), &["env.max_steps=40".into()]).unwrap();
    let (proto, policy) = build_parts(&config).unwrap();
    let means = initial_means(&config, &policy).unwrap();
    let params: Vec<&[f32]> = means.iter().map(|p| p.as_slice()).collect();
    let EnvPrototype::Mujoco(env) = proto else {
        panic!("walker.toml is a MuJoCo config");
    };
    let r = reach_episode(&policy, &params, &config, &env, 11, 5);

    assert!(r.steps >= 1 && r.steps <= 40, "{} steps", r.steps);
    assert_eq!(r.actions, 5);
    // The branch environment replays the real step exactly.
    assert!(r.replay_error < 1e-6, "replay error {}", r.replay_error);
    // The figures are the policy's own reward: 1 + the mean cosine over nodes.
    let own: f64 = r.workers.iter().map(|w| w.own).sum::<f64>() / r.workers.len() as f64;
    assert!(
        (r.intrinsic_per_step - (1.0 + own)).abs() < 1e-3,
        "intrinsic {} against 1 + {own}",
        r.intrinsic_per_step
    );
    assert_eq!(r.workers.len(), 7);
    let torso = &r.workers[0];
    assert!(!torso.actuated);
    assert_eq!(
        (torso.best, torso.worst, torso.control),
        (torso.own, torso.own, 0.0)
    );
    for w in r.workers.iter().filter(|w| w.actuated) {
        assert!(w.best >= w.own && w.own >= w.worst, "{w:?}");
        // A limb's torque changes its own state change.
        assert!(w.best > w.worst && w.control > 0.0, "{w:?}");
        assert!((0.0..=1.0).contains(&w.aligned), "{w:?}");
    }
    assert_eq!(r.workers.iter().filter(|w| w.actuated).count(), 6);
    let shares: f64 = r.group_share.iter().sum();
    assert!((shares - 1.0).abs() < 1e-9, "shares sum to {shares}");
    // The limb-type and joint-range columns are constant.
    assert_eq!((r.group_share[4], r.group_share[6]), (0.0, 0.0));
    assert!(r.markdown().contains("| **actuated, mean** |"));
    assert_eq!(r.csv().lines().count(), 8);
}

#[test]
fn a_clustering_run_is_refused_naming_its_config() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        config("clustering/fgnn.toml"),
        dir.path().join("config.toml"),
    )
    .unwrap();
    let err = reach(dir.path(), 0, 5).unwrap_err();
    assert!(matches!(err, ReachError::Unsupported { .. }), "{err}");
    let text = err.to_string();
    assert!(
        text.contains("config.toml") && text.contains("MuJoCo"),
        "{text}"
    );
}
