//! Short Walker-7 training runs end to end: metrics, determinism and
//! `fgrl eval --trajectory` (feature `mujoco`).
#![cfg(feature = "mujoco")]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::AtomicBool;

use serde_json::Value;

use fgrl_runtime::config::RunConfig;
use fgrl_runtime::rollout::Slot;
use fgrl_runtime::train::{build_parts, eval_run, files, load_best, Experiment};
use fgrl_runtime::trajectory::{write_trajectory, FIELDS, FORMAT};

const SMALL: &[&str] = &[
    "run.generations=2",
    "optimizer.population=4",
    "run.eval_episodes=2",
    "run.threads=1",
    "env.max_steps=40",
    "run.seed=5",
];

fn walker(overrides: &[&str]) -> RunConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/walker.toml");
    let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    RunConfig::load(&path, &o).unwrap()
}

fn train(dir: &Path) {
    let mut exp = Experiment::create(walker(SMALL), dir).unwrap();
    assert!(exp.run(&AtomicBool::new(false), |_| {}).unwrap());
}

/// metrics.csv rows without the wall-time columns.
fn deterministic_rows(dir: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(dir.join(files::METRICS)).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    lines
        .map(|l| {
            l.split(',')
                .zip(&header)
                .filter(|(_, h)| !h.contains("seconds"))
                .map(|(v, _)| v.to_string())
                .collect()
        })
        .collect()
}

fn read_lines(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn short_walker_training_writes_metrics_and_is_deterministic() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    train(a.path());
    train(b.path());
    let rows = deterministic_rows(a.path());
    assert_eq!(rows.len(), 2);
    let header = std::fs::read_to_string(a.path().join(files::METRICS)).unwrap();
    assert!(header.starts_with("generation,") && header.contains("eval_return_l2"));
    assert_eq!(rows, deterministic_rows(b.path()));
    assert!(a.path().join(files::BEST).is_file() && a.path().join(files::CHECKPOINT).is_file());
    // The same seed gives the same episode returns twice.
    let (_, s1) = eval_run(a.path(), 3, 9).unwrap();
    let (_, s2) = eval_run(a.path(), 3, 9).unwrap();
    assert_eq!((&s1.returns, s1.steps), (&s2.returns, s2.steps));
    assert_eq!(s1.returns.len(), 3);
    assert!(
        s1.success.is_nan() && s1.nmi_median.is_nan(),
        "no success notion in locomotion"
    );
    let config = walker(SMALL);
    let (proto, policy) = build_parts(&config).unwrap();
    let best = load_best(a.path()).unwrap();
    let params: Vec<&[f32]> = best.params.iter().map(|p| p.as_slice()).collect();
    let mut slot = Slot::new(&proto, &policy);
    let r1 = slot.run_episode(&policy, &params, &config.reward, 17);
    let r2 = Slot::new(&proto, &policy).run_episode(&policy, &params, &config.reward, 17);
    assert_eq!(r1, r2);
    assert!(r1.steps >= 1 && r1.steps <= 40);
    // Intrinsic rewards reach the levels below the top: 1 + cos is in [0, 2] per step.
    let ext = r1.returns[2];
    assert!(r1.returns[0] >= ext && r1.returns[0] <= ext + 2.0 * r1.steps as f64);
}

#[test]
fn eval_trajectory_writes_one_line_per_step() {
    let run = tempfile::tempdir().unwrap();
    train(run.path());
    let out: PathBuf = run.path().join("traj/walker.jsonl");
    let status = Command::new(env!("CARGO_BIN_EXE_fgrl"))
        .args([
            "eval",
            run.path().to_str().unwrap(),
            "--episodes",
            "2",
            "--seed",
            "4",
        ])
        .arg("--trajectory")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&status.stdout);
    assert!(
        status.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&status.stderr)
    );
    assert!(stdout.contains("trajectory:"), "{stdout}");

    let lines = read_lines(&out);
    let header = &lines[0];
    assert_eq!(header["format"], FORMAT);
    let fields: Vec<&str> = header["fields"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(fields, FIELDS);
    let names = header["node_names"].as_array().unwrap();
    assert_eq!(names.len(), 7);
    assert_eq!(names[0], "torso");
    let levels = header["levels"].as_array().unwrap();
    assert_eq!(levels.len(), 3);
    assert_eq!(levels[1]["nodes"].as_array().unwrap().len(), 3);
    assert_eq!(header["initial_qpos"].as_array().unwrap().len(), 9);

    let steps = &lines[1..];
    assert!(!steps.is_empty() && steps.len() <= 40);
    let mut total = 0.0;
    for (t, s) in steps.iter().enumerate() {
        for f in FIELDS {
            assert!(s.get(f).is_some(), "step {t} lacks `{f}`");
        }
        assert_eq!(s["t"], t as u64);
        assert_eq!(s["qpos"].as_array().unwrap().len(), 9);
        assert_eq!(s["actions"].as_array().unwrap().len(), 7);
        assert_eq!(s["state"].as_array().unwrap().len(), 7);
        assert_eq!(s["state"][0].as_array().unwrap().len(), 19);
        let goals = s["goals"].as_array().unwrap();
        assert_eq!(goals.len(), 2);
        assert_eq!(
            (
                goals[0].as_array().unwrap().len(),
                goals[0][0].as_array().unwrap().len()
            ),
            (7, 19)
        );
        assert_eq!(
            (
                goals[1].as_array().unwrap().len(),
                goals[1][0].as_array().unwrap().len()
            ),
            (3, 20)
        );
        assert_eq!(s["intrinsic"].as_array().unwrap().len(), 2);
        let done = s["terminated"].as_bool().unwrap() || s["truncated"].as_bool().unwrap();
        assert_eq!(done, t + 1 == steps.len(), "step {t}");
        total += s["reward"].as_f64().unwrap();
    }
    // The library call gives the same episode, and its top-level return is the rewards' sum.
    let again = run.path().join("again.jsonl");
    let summary = write_trajectory(run.path(), 4, &again).unwrap();
    assert_eq!(summary.steps as usize, steps.len());
    assert!(
        (summary.returns[2] - total).abs() < 1e-3,
        "{} vs {total}",
        summary.returns[2]
    );
    assert_eq!(read_lines(&again)[1..], lines[1..]);
}
