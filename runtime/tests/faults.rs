//! Crash tolerance of `fgrl launch`, with real processes killed by signals:
//! a simulator killed mid-generation, a hung simulator, a killed policy, a
//! killed trainer. Each run must finish with exactly the figures of an
//! uninterrupted in-process `fgrl train` of the same config and seed (every
//! episode of a lost simulator runs again from its seed, so no candidate is
//! scored from a partial or missing episode, and no generation is lost or
//! repeated). A simulator that dies at every start makes the run stop after
//! the restart limit, with its checkpoint intact.

mod support;

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fgrl_runtime::logging::{read_events, LoggedEvent};
use fgrl_runtime::metrics::without_timing;

const FGRL: &str = env!("CARGO_BIN_EXE_fgrl");

fn config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/clustering/fgnn.toml")
}

/// Clustering FGNN, population 16, 2 episodes per candidate, 5 generations,
/// on 2 simulators × 4 slots.
fn sets(seed: u64) -> Vec<String> {
    [
        "run.generations=5",
        "optimizer.population=16",
        "run.episodes_per_candidate=2",
        "run.eval_episodes=8",
        "run.threads=1",
        "run.checkpoint_every=2",
        "processes.sim.count=2",
        "processes.sim.slots=4",
        "processes.policy.threads=1",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([format!("run.seed={seed}")])
    .collect()
}

fn fgrl(sub: &str, sets: &[String], extra: &[&str]) -> Command {
    let mut c = Command::new(FGRL);
    c.arg(sub).arg(config());
    for s in sets {
        c.arg("--set").arg(s);
    }
    c.args(extra).stdin(Stdio::null());
    c
}

/// metrics.csv without the wall-time columns.
fn figures(dir: &Path) -> Vec<String> {
    without_timing(&std::fs::read_to_string(dir.join("metrics.csv")).unwrap())
}

fn reference(tmp: &Path, seed: u64) -> Vec<String> {
    let dir = tmp.join("train");
    let o = fgrl(
        "train",
        &sets(seed),
        &["--quiet", "--out", dir.to_str().unwrap()],
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f = figures(&dir);
    assert_eq!(f.len(), 6, "header + 5 generations");
    f
}

/// A launched run with its stderr in a file.
struct Launched {
    child: Child,
    run_id: String,
    dir: PathBuf,
    err: PathBuf,
}

fn launch(tmp: &Path, name: &str, sets: &[String]) -> Launched {
    let run_id = format!("fault-{name}-{}", std::process::id());
    let dir = tmp.join(name);
    let err = tmp.join(format!("{name}.stderr"));
    let child = fgrl(
        "launch",
        sets,
        &[
            "--quiet",
            "--run-id",
            &run_id,
            "--out",
            dir.to_str().unwrap(),
        ],
    )
    .stdout(Stdio::null())
    .stderr(File::create(&err).unwrap())
    .spawn()
    .unwrap();
    Launched {
        child,
        run_id,
        dir,
        err,
    }
}

impl Launched {
    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.err).unwrap_or_default()
    }

    /// Waits until `generations` rows are in metrics.csv.
    fn wait_generations(&mut self, generations: usize) {
        let t0 = Instant::now();
        loop {
            let rows = std::fs::read_to_string(self.dir.join("metrics.csv"))
                .map_or(0, |t| t.lines().count().saturating_sub(1));
            if rows >= generations {
                return;
            }
            if let Ok(Some(s)) = self.child.try_wait() {
                panic!("launch exited with {s} early:\n{}", self.stderr());
            }
            assert!(
                t0.elapsed() < Duration::from_secs(120),
                "no generation {generations}:\n{}",
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// The pid of the launcher's child whose command line holds all of `words`.
    fn child_pid(&self, words: &[&str]) -> u32 {
        let t0 = Instant::now();
        loop {
            if let Some(pid) = fgrl_runtime::signal::child_with_args(self.child.id(), words) {
                return pid;
            }
            assert!(t0.elapsed() < Duration::from_secs(30), "no child {words:?}");
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn signal(&self, words: &[&str], sig: i32) -> u32 {
        let pid = self.child_pid(words);
        // A child process of the launcher this test started.
        fgrl_runtime::signal::kill(pid, sig).unwrap();
        pid
    }

    /// Waits for the launcher to exit; its stderr.
    fn finish(mut self, expect_success: bool) -> (String, PathBuf) {
        let t0 = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            if t0.elapsed() > Duration::from_secs(180) {
                self.child.kill().ok();
                panic!("launch did not finish:\n{}", self.stderr());
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let err = self.stderr();
        assert_eq!(status.success(), expect_success, "{status}:\n{err}");
        support::assert_no_leftovers(&self.run_id);
        (err, self.dir)
    }
}

/// The run's events (`launch.log`: the launcher's and its processes').
fn events(dir: &Path) -> Vec<LoggedEvent> {
    read_events(&dir.join("launch.log"))
}

/// Episodes the policy said it would run again after losing a simulator.
fn rerun_episodes(dir: &Path) -> Vec<u64> {
    events(dir)
        .iter()
        .filter(|e| e.kind() == Some("lost_simulator"))
        .filter_map(|e| e.u64("requeued"))
        .collect()
}

/// The launcher saw `role` die of SIGKILL and is starting it again (a
/// `died` event is logged only with a restart scheduled).
fn killed_and_restarted(dir: &Path, role: &str) -> bool {
    events(dir).iter().any(|e| {
        e.kind() == Some("died")
            && e.process() == Some("launch")
            && e.str("role") == Some(role)
            && e.str("status") == Some("signal 9 (SIGKILL)")
            && e.u64("restart").is_some()
    })
}

fn launch_log(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("launch.log")).unwrap_or_default()
}

#[test]
fn a_simulator_killed_mid_generation_is_replaced_and_its_episodes_run_again() {
    let tmp = tempfile::tempdir().unwrap();
    let want = reference(tmp.path(), 11);
    let mut run = launch(tmp.path(), "sim", &sets(11));
    run.wait_generations(1);
    run.signal(&["sim", "--index", "0"], libc::SIGKILL);
    run.wait_generations(3);
    run.signal(&["sim", "--index", "1"], libc::SIGKILL);
    let (err, dir) = run.finish(true);
    assert!(
        killed_and_restarted(&dir, "sim 0") && killed_and_restarted(&dir, "sim 1"),
        "{}",
        launch_log(&dir)
    );
    let again = rerun_episodes(&dir);
    assert_eq!(again.len(), 2, "two simulators lost:\n{err}");
    assert!(
        again.iter().all(|&n| n > 0),
        "killed mid-generation, so some episodes ran again:\n{err}"
    );
    assert_eq!(
        figures(&dir),
        want,
        "the same figures as without the crashes"
    );
}

#[test]
fn a_hung_simulator_is_found_by_the_timeout_killed_and_replaced() {
    let tmp = tempfile::tempdir().unwrap();
    let want = reference(tmp.path(), 12);
    let mut s = sets(12);
    s.push("processes.sim.timeout=1.5".into());
    let mut run = launch(tmp.path(), "hung", &s);
    run.wait_generations(1);
    let t_stop = Instant::now();
    run.signal(&["sim", "--index", "1"], libc::SIGSTOP);
    run.wait_generations(2);
    assert!(t_stop.elapsed() >= Duration::from_millis(1400));
    let (err, dir) = run.finish(true);
    assert!(
        err.contains("no answer within 1.5 s (processes.sim.timeout)"),
        "{err}"
    );
    assert!(
        killed_and_restarted(&dir, "sim 1"),
        "the policy killed it, the launcher replaced it:\n{}",
        launch_log(&dir)
    );
    assert_eq!(figures(&dir), want);
}

#[test]
fn a_killed_policy_is_restarted_and_sent_the_current_parameters() {
    let tmp = tempfile::tempdir().unwrap();
    let want = reference(tmp.path(), 13);
    let mut run = launch(tmp.path(), "policy", &sets(13));
    run.wait_generations(2);
    run.signal(&["policy"], libc::SIGKILL);
    let (err, dir) = run.finish(true);
    assert!(killed_and_restarted(&dir, "policy"), "{}", launch_log(&dir));
    assert!(
        events(&dir)
            .iter()
            .any(|e| e.kind() == Some("resent") && e.process() == Some("trainer")),
        "the trainer sent its batch to the new policy:\n{err}\n{}",
        launch_log(&dir)
    );
    assert_eq!(figures(&dir), want);
}

#[test]
fn a_killed_trainer_resumes_from_its_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let want = reference(tmp.path(), 14);
    let mut run = launch(tmp.path(), "trainer", &sets(14));
    run.wait_generations(3);
    run.signal(&["trainer"], libc::SIGKILL);
    let (_err, dir) = run.finish(true);
    assert!(
        killed_and_restarted(&dir, "trainer"),
        "{}",
        launch_log(&dir)
    );
    assert_eq!(figures(&dir), want, "resumed, every generation once");
    let status = std::fs::read_to_string(dir.join("run.json")).unwrap();
    assert!(status.contains("finished"), "{status}");
}

#[test]
fn a_simulator_that_dies_at_every_start_stops_the_run_with_its_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let mut s = sets(15);
    s.extend(
        [
            "run.generations=200",
            "processes.external.count=1",
            "processes.external.command=[\"sh\", \"-c\", \"sleep 1; exit 3\"]",
            "processes.max_restarts=2",
        ]
        .map(String::from),
    );
    let run = launch(tmp.path(), "crashing", &s);
    let (err, dir) = run.finish(false);
    assert!(
        err.contains("external simulator 0 died 3 times within 60 s (last: exit code 3)")
            && err.contains("fgrl launch --resume"),
        "{err}"
    );
    let status = std::fs::read_to_string(dir.join("run.json")).unwrap();
    assert!(status.contains("interrupted"), "{status}");
    let done = figures(&dir).len() - 1;
    assert!(done < 200, "stopped early");
    // Stopped inside a batch (an evaluation with the next generation's
    // episodes): the status counts the generations with a metrics row.
    let status: serde_json::Value = serde_json::from_str(&status).unwrap();
    assert_eq!(status["generations_done"], done as u64, "{status}");
    // The checkpoint is whole: the run continues from it in-process.
    let target = (done + 1).to_string();
    let o = Command::new(FGRL)
        .args([
            "resume",
            dir.to_str().unwrap(),
            "--quiet",
            "--generations",
            &target,
        ])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(figures(&dir).len() - 1, done + 1);
}
