//! The Python simulator client (`clients/python`) against the real runtime:
//! `scripts/setup-python.sh` makes the project venv, then
//!
//! * the client's own unit tests (ctypes sizes, type names, the layout
//!   fingerprint against this build's `LAYOUT_FINGERPRINT`) run in it;
//! * `fgrl launch configs/external/gymnasium-walker.toml` trains Gymnasium's
//!   Walker2d-v5 for a few generations through two Python simulator
//!   processes, every candidate's episodes run in Python;
//! * a Python simulator SIGKILLed mid-run is restarted by the launcher, the
//!   Python simulators re-join a SIGKILLed (and restarted) policy, and the
//!   run completes every generation;
//! * the policy refuses wrong simulators (sizes, morphology, protocol
//!   version) in words, and the low-level `batches()` API serves a run.
//!
//! Needs python3 (3.11+) and PyPI (first run); feature `mujoco` (the policy
//! builds the walker_7_main agent from its MuJoCo model).
#![cfg(feature = "mujoco")]

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use fgrl_ipc::protocol::{LAYOUT_FINGERPRINT, PROTOCOL_VERSION};

const FGRL: &str = env!("CARGO_BIN_EXE_fgrl");

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()
        .unwrap()
}

fn config() -> PathBuf {
    root().join("configs/external/gymnasium-walker.toml")
}

/// The venv's python, after `scripts/setup-python.sh` (run once per test binary).
fn python() -> &'static Path {
    static PY: OnceLock<PathBuf> = OnceLock::new();
    PY.get_or_init(|| {
        let python3 = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
        let found = Command::new(&python3).arg("--version").output();
        assert!(
            found.as_ref().is_ok_and(|o| o.status.success()),
            "{python3} is missing: the Python simulator tests need Python 3.11 or newer \
             with the venv module (Debian: apt-get install python3 python3-venv); \
             set PYTHON=/path/to/python3 to use another ({found:?})"
        );
        let t0 = Instant::now();
        let o = Command::new("bash")
            .arg(root().join("scripts/setup-python.sh"))
            .stdin(Stdio::null())
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "scripts/setup-python.sh failed ({:?}):\n{}",
            o.status,
            String::from_utf8_lossy(&o.stderr)
        );
        let out = String::from_utf8_lossy(&o.stdout);
        let py = PathBuf::from(out.lines().last().unwrap_or("").trim());
        assert!(py.is_file(), "setup-python.sh printed no python: {out:?}");
        eprintln!(
            "python_sim: setup-python.sh took {:.1} s",
            t0.elapsed().as_secs_f64()
        );
        py
    })
}

/// Launches run one at a time (2 cores; each run has 4+ processes).
fn one_run_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static RUNS: Mutex<()> = Mutex::new(());
    RUNS.lock().unwrap_or_else(|e| e.into_inner())
}

/// The command of the config's [processes.external] when the venv is the
/// config's (`.venv`), else one naming the venv at hand.
fn walker_command(py: &Path, extra: &[&str]) -> Option<String> {
    if py == root().join(".venv/bin/python") && extra.is_empty() {
        return None;
    }
    let script = root().join("clients/python/examples/gymnasium_walker.py");
    let mut words = vec![
        py.display().to_string(),
        script.display().to_string(),
        "--slots".into(),
        "4".into(),
    ];
    words.extend(extra.iter().map(|s| s.to_string()));
    let quoted: Vec<String> = words.iter().map(|w| format!("{w:?}")).collect();
    Some(format!(
        "processes.external.command=[{}]",
        quoted.join(", ")
    ))
}

struct Launched {
    child: std::process::Child,
    stderr: std::thread::JoinHandle<String>,
    t0: Instant,
}

fn launch(out: &Path, run_id: &str, sets: &[String], envs: &[(&str, String)]) -> Launched {
    let mut c = Command::new(FGRL);
    c.arg("launch")
        .arg(config())
        .arg("--quiet")
        .arg("--out")
        .arg(out)
        .arg("--run-id")
        .arg(run_id);
    for s in sets {
        c.arg("--set").arg(s);
    }
    for (k, v) in envs {
        c.env(k, v);
    }
    let mut child = c
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = child.stderr.take().unwrap();
    let stderr = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    Launched {
        child,
        stderr,
        t0: Instant::now(),
    }
}

impl Launched {
    /// Waits for the launcher (at most `limit`); its exit success and stderr.
    fn finish(mut self, limit: Duration) -> (bool, String, f64) {
        let ok = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s.success();
            }
            if self.t0.elapsed() > limit {
                // SIGTERM: the launcher stops its children.
                // SAFETY: kill(2) on the pid of a child this test spawned and has not reaped.
                unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
                let _ = self.child.wait();
                let err = self.stderr.join().unwrap();
                panic!(
                    "fgrl launch did not finish within {:.0} s:\n{err}",
                    limit.as_secs_f64()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        let secs = self.t0.elapsed().as_secs_f64();
        (ok, self.stderr.join().unwrap(), secs)
    }
}

const TINY: &[&str] = &[
    "optimizer.population=8",
    "run.eval_episodes=2",
    "run.episodes_per_candidate=1",
    "processes.policy.threads=1",
];

fn sets(generations: u64, max_steps: u64, extra: Option<String>) -> Vec<String> {
    let mut v: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    v.push(format!("run.generations={generations}"));
    v.push(format!("env.max_steps={max_steps}"));
    v.extend(extra);
    v
}

/// metrics.csv rows as (column → value) maps; checks every fitness figure is finite.
fn metrics(dir: &Path, generations: usize) -> Vec<Vec<(String, f64)>> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    let rows: Vec<Vec<(String, f64)>> = lines
        .map(|l| {
            header
                .iter()
                .cloned()
                .zip(l.split(',').map(|v| v.parse::<f64>().unwrap_or(f64::NAN)))
                .collect()
        })
        .collect();
    assert_eq!(rows.len(), generations, "one row per generation:\n{text}");
    for (g, row) in rows.iter().enumerate() {
        let get = |k: &str| row.iter().find(|(c, _)| c == k).unwrap().1;
        assert_eq!(get("generation"), g as f64, "{text}");
        assert!(get("train_env_steps") > 0.0, "{text}");
        let fitness: Vec<&(String, f64)> = row
            .iter()
            .filter(|(c, _)| {
                c.starts_with("train_fitness_mean_l")
                    || c.starts_with("train_fitness_max_l")
                    || c.starts_with("eval_return_l")
            })
            .collect();
        assert_eq!(fitness.len(), 9, "3 levels × 3 figures: {header:?}");
        for (c, v) in fitness {
            assert!(v.is_finite(), "generation {g}: {c} = {v}\n{text}");
        }
    }
    rows
}

#[test]
fn python_client_unit_tests_pass_against_this_build() {
    let py = python();
    let o = Command::new(py)
        .args(["-m", "unittest", "discover", "-s", "tests", "-v"])
        .current_dir(root().join("clients/python"))
        .env(
            "FGRL_EXPECT_FINGERPRINT",
            format!("{LAYOUT_FINGERPRINT:#x}"),
        )
        .env("FGRL_EXPECT_PROTOCOL_VERSION", PROTOCOL_VERSION.to_string())
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "python -m unittest:\n{err}");
    assert!(
        err.lines().any(
            |l| l.starts_with("test_fingerprint_of_the_rust_build_at_hand")
                && l.ends_with("... ok")
        ),
        "the fingerprint test did not run:\n{err}"
    );
    eprintln!("{}", err.lines().last().unwrap_or(""));
}

#[test]
fn gymnasium_walker_trains_through_python_simulators() {
    let py = python();
    let _one = one_run_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let (generations, max_steps) = (2u64, 50u64);
    let stats = tmp.path().join("py-sim-{seat}.json");
    let run = launch(
        &out,
        &format!("pysim-train-{}", std::process::id()),
        &sets(generations, max_steps, walker_command(py, &[])),
        &[("FGRL_SIM_STATS_JSON", stats.display().to_string())],
    );
    let (ok, err, secs) = run.finish(Duration::from_secs(240));
    assert!(ok, "fgrl launch failed:\n{err}");
    eprintln!("python_sim: training run took {secs:.1} s");
    assert!(
        err.contains("joined as seat 0") && err.contains("joined as seat 1"),
        "{err}"
    );
    let rows = metrics(&out, generations as usize);
    // The time limit of the run (a --set override) reached the Python side.
    let per_gen = (8 + 2) as f64 * max_steps as f64;
    for row in &rows {
        let steps = row.iter().find(|(c, _)| c == "env_steps").unwrap().1;
        assert!(
            steps <= per_gen,
            "{steps} steps > {per_gen}: env.max_steps not followed"
        );
    }
    assert!(std::fs::read_to_string(out.join("run.json"))
        .unwrap()
        .contains("finished"));
    // Every episode of every candidate ran in a Python simulator.
    let mut episodes = 0.0;
    for seat in 0..2 {
        let p = tmp.path().join(format!("py-sim-{seat}.json"));
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}\n{err}", p.display())),
        )
        .unwrap();
        assert_eq!(v["format"], "fgrl-python-sim-stats-1");
        assert_eq!(v["max_steps"], max_steps);
        episodes += v["episodes"].as_f64().unwrap();
        eprintln!(
            "python_sim: seat {seat}: {} batches, {:.1} µs per env step, {:.1} µs overhead per batch, sim_step p50 {:.1} µs, round trip p50 {:.1} µs",
            v["batches"],
            v["us_per_env_step"].as_f64().unwrap(),
            v["us_per_batch_overhead"].as_f64().unwrap(),
            v["hops"]["sim_step"]["p50_us"].as_f64().unwrap(),
            v["hops"]["round_trip"]["p50_us"].as_f64().unwrap(),
        );
    }
    assert!(
        episodes >= (generations * (8 + 2)) as f64,
        "{episodes} episodes in Python for {generations} generations of 8 candidates + 2 evaluations"
    );
}

/// Pids of the Python simulators of a run in seat `seat` (from /proc).
fn python_sims(run_id: &str, seat: usize) -> Vec<i32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let (Ok(env), Ok(cmd)) = (
            std::fs::read(e.path().join("environ")),
            std::fs::read(e.path().join("cmdline")),
        ) else {
            continue;
        };
        let has = |hay: &[u8], needle: &str| {
            hay.split(|&b| b == 0)
                .any(|w| w == needle.as_bytes() || w.ends_with(needle.as_bytes()))
        };
        if has(&env, &format!("FGRL_RUN_ID={run_id}"))
            && has(&env, &format!("FGRL_SEAT={seat}"))
            && has(&cmd, "gymnasium_walker.py")
        {
            pids.push(pid);
        }
    }
    pids
}

/// Pid of the policy process of a run (from /proc).
fn policy_pid(run_id: &str) -> Option<i32> {
    std::fs::read_dir("/proc").unwrap().flatten().find_map(|e| {
        let pid = e.file_name().to_string_lossy().parse::<i32>().ok()?;
        let cmd = std::fs::read(e.path().join("cmdline")).ok()?;
        let words: Vec<&[u8]> = cmd.split(|&b| b == 0).collect();
        let is = words.len() > 3
            && words[1] == b"policy"
            && words
                .windows(2)
                .any(|w| w[0] == b"--run-id" && w[1] == run_id.as_bytes());
        is.then_some(pid)
    })
}

#[test]
fn killed_python_simulators_and_policies_are_survived() {
    let py = python();
    let _one = one_run_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let run_id = format!("pysim-kill-{}", std::process::id());
    let generations = 6u64;
    let run = launch(
        &out,
        &run_id,
        &sets(generations, 100, walker_command(py, &[])),
        &[],
    );
    let t0 = Instant::now();
    let rows = || {
        std::fs::read_to_string(out.join("metrics.csv"))
            .map(|t| t.lines().count().saturating_sub(1))
            .unwrap_or(0)
    };
    let wait_rows = |n: usize| {
        while rows() < n {
            assert!(
                t0.elapsed() < Duration::from_secs(150),
                "no generation {n} in 150 s"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    // Mid-run: once the first generation is in, SIGKILL seat 0's simulator.
    wait_rows(1);
    let pids = python_sims(&run_id, 0);
    assert_eq!(pids.len(), 1, "seat 0's Python simulator: {pids:?}");
    let sim_killed_at = rows();
    // SAFETY: kill(2) on a Python simulator of this test's run (found by its run id).
    unsafe { libc::kill(pids[0], libc::SIGKILL) };
    // Later, SIGKILL the policy: the Python simulators join its successor.
    wait_rows(sim_killed_at + 1);
    let policy = policy_pid(&run_id).expect("the run's policy process");
    let policy_killed_at = rows();
    // SAFETY: kill(2) on the policy process of this test's run (found by its run id).
    unsafe { libc::kill(policy, libc::SIGKILL) };
    let (ok, err, secs) = run.finish(Duration::from_secs(240));
    assert!(ok, "fgrl launch failed after the kills:\n{err}");
    eprintln!(
        "python_sim: kill run took {secs:.1} s (simulator killed after {sim_killed_at} generation(s), policy after {policy_killed_at})"
    );
    let log = std::fs::read_to_string(out.join("launch.log")).unwrap();
    let events = fgrl_runtime::logging::read_events(&out.join("launch.log"));
    let died = |role: &str| {
        events.iter().any(|e| {
            e.kind() == Some("died")
                && e.str("role") == Some(role)
                && e.str("status") == Some("signal 9 (SIGKILL)")
        })
    };
    assert!(died("external simulator 0"), "{log}\n{err}");
    assert!(
        events.iter().any(|e| e.kind() == Some("lost_simulator")),
        "{log}\n{err}"
    );
    if policy_killed_at < generations as usize {
        assert!(died("policy"), "{log}\n{err}");
        assert!(
            err.contains(&format!(
                "the policy of run {run_id} went away; joining again"
            )),
            "{err}"
        );
    }
    metrics(&out, generations as usize);
    assert!(std::fs::read_to_string(out.join("run.json"))
        .unwrap()
        .contains("finished"));
}

#[test]
fn wrong_simulators_are_refused_in_words_and_batches_serve_a_run() {
    let py = python();
    let _one = one_run_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let probe = root().join("clients/python/tests/probe_run.py");
    let command = format!(
        "processes.external.command=[{:?}, {:?}]",
        py.display().to_string(),
        probe.display().to_string()
    );
    let mut s = sets(1, 20, Some(command));
    s.push("processes.external.count=1".into());
    s.push("processes.max_restarts=0".into());
    let run = launch(
        &out,
        &format!("pysim-probe-{}", std::process::id()),
        &s,
        &[],
    );
    let (ok, err, _) = run.finish(Duration::from_secs(120));
    assert!(ok, "probe run failed:\n{err}");
    let version = format!(
        "probe: refused as expected (ProtocolVersionMismatch): simulator \"probe-version\" speaks fgrl protocol version {}",
        fgrl_ipc::protocol::PROTOCOL_VERSION + 1
    );
    for want in [
        "probe: refused as expected (Refused): simulator \"probe-sizes\" declares 7 nodes × 19 observation values",
        "probe: refused as expected (Refused): simulator \"probe-morphology\" follows morphology \"cheetah_7_full\"",
        &version,
        "through batches()",
    ] {
        assert!(err.contains(want), "no {want:?} in:\n{err}");
    }
    metrics(&out, 1);
}

/// Two Python simulators started by hand before the run: the first creates
/// the join channels, with the protocol's service settings, and both wait;
/// the run (its launched simulators taken off by
/// `processes.external.command=none`) opens them, and they train it.
#[test]
fn python_simulators_started_before_the_run_join_and_train() {
    let py = python();
    let _one = one_run_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let run_id = format!("pysim-early-{}", std::process::id());
    let script = root().join("clients/python/examples/gymnasium_walker.py");
    let mut sims: Vec<std::process::Child> = (0..2)
        .map(|_| {
            Command::new(py)
                .arg(&script)
                .args(["--slots", "4", "--join-timeout", "120", "--run-id", &run_id])
                .env_remove("FGRL_RUN_ID")
                .env_remove("FGRL_SEAT")
                .env_remove("FGRL_MANAGED")
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    // Both are up (their nodes exist) before the run starts.
    let t0 = Instant::now();
    while fgrl_ipc::count_nodes(&run_id).unwrap().0 < 2 {
        for s in &mut sims {
            assert!(s.try_wait().unwrap().is_none(), "a simulator ended early");
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the simulators never came up"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(500));
    let run = launch(
        &out,
        &run_id,
        &sets(2, 50, Some("processes.external.command=none".into())),
        &[],
    );
    let (ok, err, _) = run.finish(Duration::from_secs(240));
    let mut sim_err = String::new();
    for mut s in sims {
        let st = s.wait().unwrap();
        let mut e = String::new();
        s.stderr.take().unwrap().read_to_string(&mut e).ok();
        assert!(st.success(), "a Python simulator failed ({st}):\n{e}");
        sim_err += &e;
    }
    assert!(ok, "fgrl launch failed:\n{err}\n{sim_err}");
    assert!(
        err.contains("joined as seat 0") && err.contains("joined as seat 1"),
        "{err}"
    );
    metrics(&out, 2);
}
