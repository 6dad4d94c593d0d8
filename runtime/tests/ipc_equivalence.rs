//! The multi-process runtime (`fgrl launch`): same figures as in-process
//! `fgrl train` whatever the number of simulator processes, runs side by side
//! never mix, leftovers of a killed run are cleaned, bad process graphs are
//! refused before anything starts.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

use fgrl_runtime::metrics::without_timing;

const FGRL: &str = env!("CARGO_BIN_EXE_fgrl");

fn config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/clustering/fgnn.toml")
}

/// A small clustering FGNN run: population 8, 3 generations, 2 episodes per
/// candidate, 6 evaluation episodes.
fn small(seed: u64) -> Vec<String> {
    [
        "run.generations=3",
        "optimizer.population=8",
        "run.episodes_per_candidate=2",
        "run.eval_episodes=6",
        "run.threads=1",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([format!("run.seed={seed}")])
    .collect()
}

fn cmd(sub: &str, sets: &[String], extra: &[&str]) -> Command {
    let mut c = Command::new(FGRL);
    c.arg(sub);
    if sub != "sim" {
        c.arg(config());
    }
    for s in sets {
        c.arg("--set").arg(s);
    }
    c.args(extra).stdin(Stdio::null());
    c
}

fn launch(sets: &[String], sims: usize, slots: usize, out: &Path) -> Child {
    let mut s = sets.to_vec();
    s.push(format!("processes.sim.count={sims}"));
    s.push(format!("processes.sim.slots={slots}"));
    s.push("processes.policy.threads=2".into());
    cmd("launch", &s, &["--quiet", "--out", out.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn ok(o: Output, what: &str) {
    assert!(
        o.status.success(),
        "{what}: {:?}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
}

/// metrics.csv without the wall-time columns.
fn figures(dir: &Path) -> Vec<String> {
    let rows = without_timing(&std::fs::read_to_string(dir.join("metrics.csv")).unwrap());
    assert_eq!(rows.len(), 4, "header + 3 generations");
    rows
}

#[test]
fn launch_matches_train_with_one_two_and_three_simulators_side_by_side() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n);
    for seed in [1, 2] {
        let o = cmd(
            "train",
            &small(seed),
            &[
                "--quiet",
                "--out",
                d(&format!("train{seed}")).to_str().unwrap(),
            ],
        )
        .output()
        .unwrap();
        ok(o, "train");
    }
    // Two runs at once on one machine (each with its own run id): seed 1 on
    // one simulator process, seed 2 on two.
    let a = launch(&small(1), 1, 3, &d("one"));
    let b = launch(&small(2), 2, 2, &d("two"));
    ok(a.wait_with_output().unwrap(), "launch with 1 simulator");
    ok(b.wait_with_output().unwrap(), "launch with 2 simulators");
    assert_eq!(figures(&d("one")), figures(&d("train1")));
    assert_eq!(figures(&d("two")), figures(&d("train2")));
    assert_ne!(figures(&d("train1")), figures(&d("train2")), "seeds differ");
    // One at a time: seed 1 on two simulators, and seed 2 on three (the
    // policy's two lanes: one serves two simulators).
    for (seed, sims, slots, dir) in [(1, 2, 3, "one-b"), (2, 3, 2, "three")] {
        let o = launch(&small(seed), sims, slots, &d(dir))
            .wait_with_output()
            .unwrap();
        ok(o, &format!("launch with {sims} simulators"));
        assert_eq!(figures(&d(dir)), figures(&d(&format!("train{seed}"))));
    }
    for dir in ["one", "two", "one-b", "three"] {
        let status = std::fs::read_to_string(d(dir).join("run.json")).unwrap();
        assert!(status.contains("finished"), "{status}");
        assert!(d(dir).join("best.json").exists() && d(dir).join("checkpoint.msgpack").exists());
    }
}

/// `fgrl launch --resume` takes the limits `fgrl resume` takes: a run
/// stopped by its environment-step budget continues to a new one, ends with
/// the figures of a run that never stopped, and its folder keeps the budget.
#[test]
fn a_launched_run_resumes_with_a_larger_step_budget() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n);
    let o = cmd(
        "train",
        &small(3),
        &["--quiet", "--out", d("train").to_str().unwrap()],
    )
    .output()
    .unwrap();
    ok(o, "train");
    // The first generation reaches a budget of one step.
    let mut budget = small(3);
    budget.push("run.max_env_steps=1".into());
    ok(
        launch(&budget, 1, 4, &d("run")).wait_with_output().unwrap(),
        "launch",
    );
    let rows = std::fs::read_to_string(d("run").join("metrics.csv")).unwrap();
    assert_eq!(
        rows.lines().count(),
        2,
        "stopped after one generation:\n{rows}"
    );
    let o = Command::new(FGRL)
        .args(["launch", "--quiet", "--resume", d("run").to_str().unwrap()])
        .args(["--max-env-steps", "100000000"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    ok(o, "launch --resume --max-env-steps");
    assert_eq!(figures(&d("run")), figures(&d("train")));
    let config = std::fs::read_to_string(d("run").join("config.toml")).unwrap();
    assert!(config.contains("max_env_steps = 100000000"), "{config}");
}

#[test]
fn bad_process_graphs_are_refused_before_anything_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let cases: [(&[&str], &str); 5] = [
        (&[], "processes"),
        (&["processes.policy.threads=1"], "processes.sim"),
        (
            &["processes.sim.count=0", "processes.sim.slots=2"],
            "processes.sim.count",
        ),
        (
            &["processes.sim.count=1", "processes.sim.slots=0"],
            "processes.sim.slots",
        ),
        (
            &[
                "processes.sim.count=1",
                "processes.sim.slots=2",
                "processes.gpu.count=1",
            ],
            "processes.gpu",
        ),
    ];
    for (sets, field) in cases {
        let mut s = small(1);
        s.extend(sets.iter().map(|x| x.to_string()));
        let o = cmd("launch", &s, &["--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{sets:?} was accepted");
        assert!(err.contains(field), "{sets:?}: {err}");
        assert!(!out.exists(), "{sets:?}: the run folder was created");
    }
}

#[test]
fn leftovers_of_a_killed_run_are_cleaned_by_the_next() {
    let run_id = format!("killed-{}", std::process::id());
    let tmp = tempfile::tempdir().unwrap();
    let mut s = small(3);
    s.push("processes.sim.count=1".into());
    s.push("processes.sim.slots=2".into());
    // A simulator started by hand, killed with SIGKILL: it cannot clean up.
    let cfg = config();
    let mut sim = cmd(
        "sim",
        &s,
        &["--run-id", &run_id, "--config", cfg.to_str().unwrap()],
    )
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let mut seen = false;
    for _ in 0..100 {
        std::thread::sleep(Duration::from_millis(50));
        if fgrl_ipc::count_nodes(&run_id).unwrap().0 == 1 {
            seen = true;
            break;
        }
    }
    assert!(seen, "the simulator node never appeared");
    sim.kill().unwrap();
    sim.wait().unwrap();
    assert_eq!(
        fgrl_ipc::count_nodes(&run_id).unwrap(),
        (0, 1),
        "one dead node"
    );
    // The next run with that id removes it and trains normally.
    let o = cmd(
        "launch",
        &s,
        &[
            "--quiet",
            "--run-id",
            &run_id,
            "--out",
            tmp.path().join("r").to_str().unwrap(),
        ],
    )
    .output()
    .unwrap();
    ok(o, "launch after a killed run");
    assert!(tmp.path().join("r/best.json").exists());
    assert_eq!(fgrl_ipc::count_nodes(&run_id).unwrap(), (0, 0));
}
