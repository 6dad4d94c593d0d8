//! Simulators outside fgrl (`env.kind = "external"`): the example simulator
//! of `examples/external_sim` (the rendezvous task) joins runs of
//! `fgrl launch configs/external/rendezvous.toml`, started by hand or by the
//! launcher; wrong declarations and other protocol versions are refused in
//! words that name both sides; a simulator that leaves in the middle of an
//! episode costs the run nothing but time.
//!
//! Cargo builds only this package's binaries for these tests, so the
//! example's binary is built here, once, with `cargo build -p
//! fgrl-external-sim` into the folder that holds `fgrl` (a no-op when it is
//! up to date).

mod support;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const FGRL: &str = env!("CARGO_BIN_EXE_fgrl");
/// Longest a run or a simulator may take in these tests before it counts as hung.
const DEADLINE: Duration = Duration::from_secs(60);
/// Steps of one generation: 8 candidates and 4 evaluation episodes of 50 steps.
const GEN_STEPS: u64 = (8 + 4) * 50;

fn workspace() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap()
}

fn config() -> PathBuf {
    workspace().join("configs/external/rendezvous.toml")
}

/// The example simulator, built (once per test process) next to `fgrl`.
fn example_sim() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        let profile_dir = Path::new(FGRL).parent().unwrap();
        let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
        let mut c = Command::new(cargo);
        c.current_dir(workspace())
            .args([
                "build",
                "--quiet",
                "-p",
                "fgrl-external-sim",
                "--target-dir",
            ])
            .arg(profile_dir.parent().unwrap());
        match profile_dir.file_name().and_then(|n| n.to_str()) {
            Some("debug") => {}
            Some("release") => {
                c.arg("--release");
            }
            Some(other) => {
                c.args(["--profile", other]);
            }
            None => panic!("unexpected location of fgrl: {FGRL}"),
        }
        let st = c
            .status()
            .expect("running cargo build -p fgrl-external-sim");
        assert!(st.success(), "cargo build -p fgrl-external-sim: {st}");
        let bin = profile_dir.join("fgrl-external-sim");
        assert!(bin.exists(), "{} was not built", bin.display());
        bin
    })
}

/// A run id of its own for every run of every test.
fn run_id(what: &str) -> String {
    format!("xsim-{what}-{}", std::process::id())
}

/// A small run: population 8, 3 generations, 4 evaluation episodes.
fn small() -> Vec<String> {
    [
        "run.generations=3",
        "optimizer.population=8",
        "run.eval_episodes=4",
        "run.threads=1",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

/// A process whose stderr is collected line by line while it runs; killed
/// (by its pid) if the test fails before it ends.
struct Proc {
    child: Child,
    lines: Arc<Mutex<Vec<String>>>,
    reader: Option<JoinHandle<()>>,
    what: String,
}

impl Proc {
    fn spawn(mut c: Command, what: &str) -> Proc {
        let mut child = c
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {what}: {e}"));
        let lines = Arc::new(Mutex::new(Vec::new()));
        let (l, err) = (lines.clone(), child.stderr.take().unwrap());
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                l.lock().unwrap().push(line);
            }
        });
        Proc {
            child,
            lines,
            reader: Some(reader),
            what: what.to_string(),
        }
    }

    fn stderr(&self) -> String {
        self.lines.lock().unwrap().join("\n")
    }

    fn running(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// Waits until a line of stderr contains `pattern`.
    fn wait_for_line(&mut self, pattern: &str) {
        let t0 = Instant::now();
        while !self
            .lines
            .lock()
            .unwrap()
            .iter()
            .any(|l| l.contains(pattern))
        {
            assert!(
                t0.elapsed() < DEADLINE,
                "{}: no line with {pattern:?} within {DEADLINE:?}:\n{}",
                self.what,
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits for the exit; returns the status and the whole stderr.
    fn wait(&mut self) -> (ExitStatus, String) {
        let t0 = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            assert!(
                t0.elapsed() < DEADLINE,
                "{} still running after {DEADLINE:?}:\n{}",
                self.what,
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        if let Some(r) = self.reader.take() {
            r.join().unwrap();
        }
        (status, self.stderr())
    }

    fn signal(&self, sig: libc::c_int) {
        // SAFETY: kill(2) on the pid of a child this test spawned and has not reaped.
        unsafe { libc::kill(self.child.id() as libc::pid_t, sig) };
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// `fgrl launch configs/external/rendezvous.toml` with `sets` into `out`;
/// returns once the run's first process is up.
///
/// (`fgrl launch` removes the files of an earlier run of the same id before
/// it starts its children; a simulator that starts during that clean-up can
/// lose its own files. Its children start after it.)
fn launch(id: &str, sets: &[String], out: &Path) -> Proc {
    let mut c = Command::new(FGRL);
    c.arg("launch").arg(config());
    for s in sets {
        c.arg("--set").arg(s);
    }
    c.args(["--quiet", "--run-id", id, "--out"]).arg(out);
    let mut p = Proc::spawn(c, &format!("fgrl launch (run {id})"));
    let t0 = Instant::now();
    while fgrl_ipc::count_nodes(id).unwrap().0 == 0 {
        assert!(p.running(), "{} ended:\n{}", p.what, p.stderr());
        assert!(t0.elapsed() < DEADLINE, "{}: no process came up", p.what);
        std::thread::sleep(Duration::from_millis(10));
    }
    p
}

/// The example simulator started by hand for run `id`.
fn sim(id: &str, extra: &[&str]) -> Proc {
    let mut c = Command::new(example_sim());
    c.args(["--run-id", id])
        .args(extra)
        .env_remove("FGRL_SEAT")
        .env_remove("FGRL_MANAGED")
        .env_remove("FGRL_RUN_ID");
    Proc::spawn(c, &format!("fgrl-external-sim {extra:?} (run {id})"))
}

fn ok(p: &mut Proc) -> String {
    let (st, err) = p.wait();
    assert!(st.success(), "{}: {st}\n{err}", p.what);
    err
}

/// metrics.csv as (header, rows), every row checked: all generations, every
/// episode of every candidate run to its 50 steps, finite figures.
fn metrics(dir: &Path, generations: usize) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    let rows: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    assert_eq!(rows.len(), generations, "{text}");
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    for (g, r) in rows.iter().enumerate() {
        assert_eq!(r[col("generation")], g.to_string());
        assert_eq!(r[col("env_steps")], GEN_STEPS.to_string(), "{text}");
        assert_eq!(r[col("train_env_steps")], (8 * 50).to_string(), "{text}");
        for (h, v) in header.iter().zip(r) {
            if h.starts_with("train_fitness_") || h.starts_with("eval_return_") {
                let x: f64 = v.parse().unwrap();
                assert!(x.is_finite(), "generation {g}: {h} = {v}");
            }
        }
    }
    let status = std::fs::read_to_string(dir.join("run.json")).unwrap();
    assert!(status.contains("finished"), "{status}");
    (header, rows)
}

/// metrics.csv without the wall-time columns (they differ run to run),
/// after [`metrics`] checked it.
fn figures(dir: &Path, generations: usize) -> Vec<String> {
    metrics(dir, generations);
    fgrl_runtime::metrics::without_timing(
        &std::fs::read_to_string(dir.join("metrics.csv")).unwrap(),
    )
}

#[test]
fn a_simulator_started_by_hand_serves_a_whole_run() {
    let tmp = tempfile::tempdir().unwrap();
    let id = run_id("hand");
    let mut run = launch(&id, &small(), &tmp.path().join("run"));
    let mut s = sim(&id, &[]);
    let err = ok(&mut run);
    assert!(err.contains("joined as seat 0"), "{err}");
    let serr = ok(&mut s);
    assert!(serr.contains("is over"), "{serr}");
    metrics(&tmp.path().join("run"), 3);
}

#[test]
fn a_simulator_declaring_other_sizes_is_refused_and_the_run_goes_on() {
    let tmp = tempfile::tempdir().unwrap();
    let id = run_id("sizes");
    let mut run = launch(&id, &small(), &tmp.path().join("run"));
    let mut bad = sim(&id, &["--obs-dim-extra", "1"]);
    let (st, err) = bad.wait();
    assert_eq!(st.code(), Some(2), "{err}");
    assert!(
        err.contains("refused") && err.contains("7 observation") && err.contains("6 observation"),
        "the message names both sides: {err}"
    );
    assert!(run.running(), "the run stopped:\n{}", run.stderr());
    // A good simulator after the refused one serves the whole run.
    let mut good = sim(&id, &[]);
    let err = ok(&mut run);
    assert!(err.contains("refused simulator"), "{err}");
    ok(&mut good);
    metrics(&tmp.path().join("run"), 3);
}

#[test]
fn a_simulator_of_another_protocol_version_is_refused_in_words() {
    let tmp = tempfile::tempdir().unwrap();
    let id = run_id("version");
    let dir = tmp.path().join("run");
    let mut run = launch(&id, &small(), &dir);
    let mut bad = sim(&id, &["--protocol-version", "1"]);
    let (st, err) = bad.wait();
    assert_eq!(st.code(), Some(2), "{err}");
    assert!(
        err.contains("version 1")
            && err.contains(&format!("version {}", fgrl_ipc::protocol::PROTOCOL_VERSION)),
        "the message names both versions: {err}"
    );
    // The run still waits for a simulator; Ctrl-C stops it cleanly.
    std::thread::sleep(Duration::from_millis(300));
    assert!(run.running(), "the run stopped:\n{}", run.stderr());
    run.signal(libc::SIGINT);
    let (st, err) = run.wait();
    assert_eq!(st.code(), Some(130), "{err}");
    let status = std::fs::read_to_string(dir.join("run.json")).unwrap();
    assert!(status.contains("interrupted"), "{status}");
}

#[test]
fn a_simulator_that_leaves_mid_episode_changes_no_figure() {
    let tmp = tempfile::tempdir().unwrap();
    // Reference: one good simulator, started and supervised by fgrl launch.
    let mut sets = small();
    sets.push(format!(
        "processes.external.command=[{:?}]",
        example_sim().to_str().unwrap()
    ));
    let mut run = launch(&run_id("ref"), &sets, &tmp.path().join("ref"));
    ok(&mut run);
    let reference = figures(&tmp.path().join("ref"), 3);

    // Two seats: a simulator that leaves after 30 steps of its 4 slots (in
    // its first episodes), and a good one that joins after it.
    let id = run_id("leave");
    let mut sets = small();
    sets.push("processes.external.count=2".into());
    let mut run = launch(&id, &sets, &tmp.path().join("leave"));
    let mut leaver = sim(&id, &["--exit-after-steps", "30"]);
    run.wait_for_line(&format!("(pid {}, 4 slots) joined", leaver.child.id()));
    let mut good = sim(&id, &[]);
    let err = ok(&mut run);
    let lerr = ok(&mut leaver);
    assert!(lerr.contains("leaving now"), "{lerr}");
    ok(&mut good);
    let lost = err
        .lines()
        .find(|l| l.contains("lost simulator"))
        .unwrap_or_else(|| panic!("the policy never noticed:\n{err}"));
    let again: usize = lost
        .split("; ")
        .last()
        .and_then(|s| s.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{lost}"));
    assert!(again >= 1, "it left in the middle of episodes: {lost}");
    assert!(
        lost.contains("its process died") || lost.contains("it left the run"),
        "noticed by its death, not by processes.sim.timeout: {lost}"
    );
    assert_eq!(figures(&tmp.path().join("leave"), 3), reference);
}

#[test]
fn without_a_run_id_the_example_says_how_to_give_one() {
    let o: Output = Command::new(example_sim())
        .env_remove("FGRL_RUN_ID")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("--run-id") && err.contains("FGRL_RUN_ID"),
        "{err}"
    );
}

/// The figures of a run served by one good simulator launched by fgrl.
fn reference_figures(tmp: &Path) -> Vec<String> {
    let mut sets = small();
    sets.push(format!(
        "processes.external.command=[{:?}]",
        example_sim().to_str().unwrap()
    ));
    // Its own id: the test of a leaving simulator runs a reference too, at the same time.
    let mut run = launch(&run_id("ref-finite"), &sets, &tmp.join("ref"));
    ok(&mut run);
    figures(&tmp.join("ref"), 3)
}

#[test]
fn non_finite_values_drop_the_session_and_change_no_figure() {
    let tmp = tempfile::tempdir().unwrap();
    let reference = reference_figures(tmp.path());
    for (field, value, shown) in [
        ("reward", "nan", "reward = NaN"),
        ("reward", "inf", "reward = inf"),
        ("observation", "nan", "observation[node 0][0] = NaN"),
        ("observation", "-inf", "observation[node 0][0] = -inf"),
    ] {
        // Two seats: a simulator that sends one bad value at its 30th step
        // (in its first episodes), and a good one that joins after it.
        let id = run_id(&format!("bad-{field}-{}", value.replace('-', "m")));
        let mut sets = small();
        sets.push("processes.external.count=2".into());
        let dir = tmp.path().join(&id);
        let mut run = launch(&id, &sets, &dir);
        let bad_value = format!("--bad-value={value}");
        let mut bad = sim(
            &id,
            &[
                "--bad-value-at-step",
                "30",
                "--bad-field",
                field,
                &bad_value,
            ],
        );
        run.wait_for_line(&format!("(pid {}, 4 slots) joined", bad.child.id()));
        let mut good = sim(&id, &[]);
        let err = ok(&mut run);
        ok(&mut good);
        // The dropped simulator joins again; when the run ended before its
        // new session opened, it waits to join a run that is over: stop it.
        let t0 = Instant::now();
        while bad.running() && t0.elapsed() < Duration::from_secs(2) {
            std::thread::sleep(Duration::from_millis(20));
        }
        bad.signal(libc::SIGINT);
        let (_, berr) = bad.wait();
        assert!(berr.contains("--bad-value-at-step 30: sending"), "{berr}");
        let lost = err
            .lines()
            .find(|l| l.contains("lost simulator"))
            .unwrap_or_else(|| panic!("{field} = {value} was accepted:\n{err}"));
        assert!(
            lost.contains("(seat 0,") && lost.contains(&format!("sent {shown}")),
            "the message names seat, slot, field and value: {lost}"
        );
        assert!(lost.contains("will run again"), "{lost}");
        assert_eq!(
            figures(&dir, 3),
            reference,
            "{field} = {value}: the figures differ from the undisturbed run"
        );
        support::assert_no_leftovers(&id);
    }
}

#[test]
fn a_simulator_started_before_the_run_joins_and_trains() {
    let tmp = tempfile::tempdir().unwrap();
    let id = run_id("early");
    // The simulator comes first: it creates the join channels and waits.
    let mut s = sim(&id, &[]);
    let t0 = Instant::now();
    while fgrl_ipc::count_nodes(&id).unwrap().0 == 0 {
        assert!(s.running(), "{}", s.stderr());
        assert!(t0.elapsed() < DEADLINE, "the simulator never came up");
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_secs(1));
    assert!(s.running(), "the simulator gave up:\n{}", s.stderr());
    let mut run = launch(&id, &small(), &tmp.path().join("run"));
    let err = ok(&mut run);
    assert!(err.contains("joined as seat 0"), "{err}");
    ok(&mut s);
    metrics(&tmp.path().join("run"), 3);
    support::assert_no_leftovers(&id);
}
