//! `fgrl render`: the drawn body positions are MuJoCo's, and the page has a
//! frame per state of the trajectory.
#![cfg(feature = "mujoco")]

use std::path::Path;

use fgrl_runtime::render::{frames, render, Trajectory};
use fgrl_sim::mujoco::{Agent, ModularMujocoEnv, MujocoConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

/// A walker trajectory of `steps` steps with random bent poses drifting forward.
fn write_trajectory(path: &Path, steps: usize) -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let qpos: Vec<Vec<f64>> = (0..=steps)
        .map(|t| {
            (0..9)
                .map(|i| match i {
                    0 => 0.05 * t as f64,
                    1 => 0.1 * rng.random::<f64>(),
                    _ => rng.random_range(-0.5..0.5),
                })
                .collect()
        })
        .collect();
    let mut text = json!({
        "format": "fgrl-trajectory",
        "version": 1,
        "env": "walker_7_main",
        "env_config": {"kind": "mujoco", "agent": "walker_7_main", "frame_skip": 4, "max_steps": 1000},
        "model": "fgnn",
        "generation": 7,
        "node_names": ["torso", "thigh", "leg", "foot", "thigh_left", "leg_left", "foot_left"],
        "initial_qpos": qpos[0],
    })
    .to_string()
        + "\n";
    for (t, q) in qpos.iter().enumerate().skip(1) {
        let goals: Vec<Vec<f64>> = (0..7).map(|i| vec![0.1 * i as f64; 19]).collect();
        text += &json!({"t": t - 1, "qpos": q, "reward": 1.0, "goals": [goals], "terminated": false, "truncated": t == steps})
            .to_string();
        text += "\n";
    }
    std::fs::write(path, text).unwrap();
    qpos
}

#[test]
fn drawn_bodies_are_mujocos_and_the_page_has_a_frame_per_state() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("walk.jsonl");
    let qpos = write_trajectory(&path, 12);

    // Every projected body origin is MuJoCo's xpos (x, z) after mj_forward.
    let traj = Trajectory::read(&path).unwrap();
    let (_, drawn) = frames(&traj, None).unwrap();
    assert_eq!(drawn.len(), 13);
    let mut env = ModularMujocoEnv::new(&MujocoConfig::new(Agent::Walker7)).unwrap();
    let qvel = vec![0.0; env.qvel().len()];
    for (f, q) in drawn.iter().zip(&qpos) {
        env.set_state(q, &qvel);
        let xpos = env.data().xpos();
        assert_eq!(f.bodies.len(), xpos.len());
        for (b, (&(x, z), p)) in f.bodies.iter().zip(xpos).enumerate() {
            assert!(
                (x - p[0]).abs() < 1e-12 && (z - p[2]).abs() < 1e-12,
                "body {b}: ({x}, {z}) vs {p:?}"
            );
        }
        assert_eq!(f.torso, f.bodies[1]);
        // Every limb is drawn: a shape per geom on a body.
        assert!(f.shapes.len() >= 7, "{} shapes", f.shapes.len());
    }

    let out = render(&path, Some(&dir.path().join("out")), None, 4).unwrap();
    assert_eq!(out.frames, 13);
    assert!(
        (out.distance - 0.6).abs() < 1e-9,
        "distance {}",
        out.distance
    );
    let html = std::fs::read_to_string(&out.html).unwrap();
    assert_eq!(
        html.matches("class=\"frame\"").count(),
        13,
        "one frame per state"
    );
    assert_eq!(
        html.matches("style=\"display:none\"").count(),
        12,
        "the first frame shows"
    );
    assert!(html.contains("walked 0.60 m"));
    assert!(
        !html.contains("src=\"http") && !html.contains("href=\"http"),
        "self-contained"
    );
    let png = std::fs::read(&out.filmstrip).unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n") && png.len() > 2_000);

    // Not a trajectory: named.
    std::fs::write(dir.path().join("x.jsonl"), "{\"a\": 1}\n").unwrap();
    let e = render(&dir.path().join("x.jsonl"), None, None, 4)
        .unwrap_err()
        .to_string();
    assert!(e.contains("x.jsonl") && e.contains("fgrl eval"), "{e}");
}
