//! `fgrl cluster` with worker hosts (`fgrl host`) on one machine: each host
//! is a process group of its own with its own iceoryx2 run id, and reaches
//! the trainer only through zenoh on 127.0.0.1 (a free port per test, so
//! the tests run side by side). The figures are those of in-process
//! `fgrl train` with the same seed, whoever ran which episode: with two
//! hosts, with one killed mid-run, with one silent past the timeout and
//! then back (a partition), with one joining late, with the trainer killed
//! and resumed, and over mutual TLS. A host with a wrong token, or without
//! a certificate under mutual TLS, is refused.

mod support;

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicU16, Ordering};
use std::time::{Duration, Instant};

use fgrl_runtime::cluster::traffic;
use fgrl_runtime::metrics::without_timing;

const FGRL: &str = env!("CARGO_BIN_EXE_fgrl");
const TOKEN: &str = "test-token-7f3a";

fn config(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../configs")
        .join(name)
}

/// A port nobody listens on now, below Linux's ephemeral range (32768..):
/// a port the kernel handed out to `bind(0)` and took back may be given to
/// another test's outgoing connection before the trainer listens on it.
/// Each call of this process tries the next candidate.
fn free_port() -> u16 {
    static NEXT: AtomicU16 = AtomicU16::new(0);
    loop {
        let k = NEXT.fetch_add(1, Ordering::SeqCst);
        let base = (std::process::id() % 500) as u16 * 20;
        let port = 20_000 + (base + k) % 12_000;
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            return port;
        }
    }
}

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A small clustering FGNN run; hosts rebuild the candidates from the
/// generation's recipe.
fn clustering(seed: u64, generations: u64, population: usize) -> Vec<String> {
    vec![
        format!("run.generations={generations}"),
        format!("optimizer.population={population}"),
        "run.episodes_per_candidate=2".into(),
        "run.eval_episodes=6".into(),
        "run.threads=1".into(),
        format!("run.seed={seed}"),
        "cluster.send=\"recipe\"".into(),
    ]
}

fn with_sets(mut c: Command, sets: &[String]) -> Command {
    for s in sets {
        c.arg("--set").arg(s);
    }
    c
}

/// In-process `fgrl train`, to compare with.
fn train(cfg: &Path, sets: &[String], out: &Path) {
    let mut c = Command::new(FGRL);
    c.arg("train").arg(cfg).arg("--quiet").arg("--out").arg(out);
    ok(
        with_sets(c, sets).stdin(Stdio::null()).output().unwrap(),
        "train",
    );
}

/// A child in a process group of its own (the test can kill it with
/// everything it started), its stderr going to a file: a
/// pipe nobody reads while the child runs would stop it once full, and the
/// file can be shown while it still runs (a test that gives up on it).
struct Proc {
    child: Child,
    stderr: PathBuf,
}

impl Proc {
    /// What it wrote to stderr so far.
    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    /// Has it ended?
    fn ended(&mut self) -> bool {
        self.child.try_wait().unwrap().is_some()
    }
}

/// A test that panics leaves no process behind: the group of a child still
/// running is killed when its `Proc` goes.
impl Drop for Proc {
    fn drop(&mut self) {
        if !self.ended() {
            kill_group(self);
            self.child.wait().ok();
        }
    }
}

/// Spawns `c` as [`Proc`], its stderr into `stderr`.
fn spawn_group(mut c: Command, stderr: PathBuf) -> Proc {
    let file = std::fs::File::create(&stderr).unwrap();
    let child = c
        .process_group(0)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(file)
        .spawn()
        .unwrap();
    Proc { child, stderr }
}

/// `dir`'s stderr file, beside it.
fn stderr_file(dir: &Path, what: &str) -> PathBuf {
    let name = dir.file_name().unwrap().to_string_lossy();
    dir.with_file_name(format!("{name}.{what}.stderr"))
}

/// A clustering FGNN run (`seed`, `generations`, `population`) trained in
/// one process into `dir/train` (the figures a cluster run must equal),
/// and `fgrl cluster` of the same run started into `dir/cluster` on a free
/// port: the trainer and its port.
fn reference_and_trainer(
    seed: u64,
    generations: u64,
    population: usize,
    dir: &Path,
) -> (Proc, u16) {
    let cfg = config("clustering/fgnn.toml");
    let sets = clustering(seed, generations, population);
    train(&cfg, &sets, &dir.join("train"));
    let port = free_port();
    (trainer(&cfg, &sets, port, &dir.join("cluster")), port)
}

fn trainer(cfg: &Path, sets: &[String], port: u16, out: &Path) -> Proc {
    let mut c = Command::new(FGRL);
    c.arg("cluster")
        .arg(cfg)
        .arg("--quiet")
        .arg("--out")
        .arg(out);
    let mut s = sets.to_vec();
    s.push(format!("cluster.listen=\"{}\"", endpoint(port)));
    s.push(format!("cluster.token=\"{TOKEN}\""));
    s.push("cluster.host_timeout=5".into());
    spawn_group(with_sets(c, &s), stderr_file(out, "trainer"))
}

fn resume_trainer(port: u16, out: &Path) -> Proc {
    let mut c = Command::new(FGRL);
    c.arg("cluster")
        .arg("--resume")
        .arg(out)
        .arg("--quiet")
        .arg("--listen")
        .arg(endpoint(port));
    spawn_group(c, stderr_file(out, "resumed"))
}

fn host(port: u16, token: &str, name: &str, dir: &Path) -> Proc {
    host_with(port, token, name, dir, &[])
}

/// [`host`] with more flags of `fgrl host`.
fn host_with(port: u16, token: &str, name: &str, dir: &Path, more: &[&str]) -> Proc {
    let mut c = Command::new(FGRL);
    c.arg("host")
        .arg("--connect")
        .arg(endpoint(port))
        .arg("--token")
        .arg(token)
        .arg("--sims")
        .arg("1")
        .arg("--slots")
        .arg("3")
        .arg("--set")
        .arg("processes.policy.threads=1")
        .arg("--name")
        .arg(name)
        .arg("--dir")
        .arg(dir)
        .arg("--wait")
        .arg("60")
        .args(more);
    spawn_group(c, stderr_file(dir, "host"))
}

fn ok(o: Output, what: &str) {
    assert!(
        o.status.success(),
        "{what}: {:?}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Waits for `c` at most `secs`; its output (killed, group and all, when it overran).
fn finish(mut c: Proc, secs: u64, what: &str) -> Output {
    let t0 = Instant::now();
    while !c.ended() {
        if t0.elapsed() > Duration::from_secs(secs) {
            kill_group(&c);
            c.child.wait().unwrap();
            panic!("{what} did not end within {secs} s\n{}", c.stderr());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Output {
        status: c.child.wait().unwrap(),
        stdout: Vec::new(),
        stderr: c.stderr().into_bytes(),
    }
}

fn kill_group(c: &Proc) {
    // SAFETY: killpg takes plain integers; the group is the child's own
    // (spawned with process_group(0)), so nothing else is signalled.
    unsafe {
        libc::killpg(c.child.id() as libc::pid_t, libc::SIGKILL);
    }
}

/// Live (not zombie) processes of group `pgid`, from /proc: a killed
/// host's children are reparented, and an init that does not reap leaves
/// them as zombies, which hold no iceoryx2 node.
fn live_in_group(pgid: u32) -> usize {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return 0;
    };
    dir.flatten()
        .filter_map(|e| std::fs::read_to_string(e.path().join("stat")).ok())
        .filter(|stat| {
            // pid (comm) state ppid pgrp ...: comm may hold spaces, so
            // split after its closing parenthesis.
            let rest = stat.rsplit_once(") ").map_or("", |(_, r)| r);
            let f: Vec<&str> = rest.split_whitespace().collect();
            f.len() > 2 && f[0] != "Z" && f[2] == pgid.to_string()
        })
        .count()
}

/// Waits until no live process of group `pgid` is left (at most `secs`).
fn wait_group_gone(pgid: u32, secs: u64) {
    let t0 = Instant::now();
    while live_in_group(pgid) > 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "process group {pgid} still there {secs} s after SIGKILL"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// metrics.csv without the wall-time columns.
fn figures(dir: &Path) -> Vec<String> {
    without_timing(&std::fs::read_to_string(dir.join("metrics.csv")).unwrap_or_default())
}

/// Waits until the run has written `rows` generations.
fn wait_rows(dir: &Path, rows: usize, secs: u64) {
    let t0 = Instant::now();
    while figures(dir).len() < rows + 1 {
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "{} generations not reached within {secs} s",
            rows
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// One host's line in a batch of the trainer's `profile/cluster.jsonl`.
#[derive(Debug)]
struct HostBatch {
    generation: u64,
    train: bool,
    name: String,
    parts: u64,
    recipe_parts: u64,
}

/// The run's batches, host by host (none yet: empty).
fn host_batches(run: &Path) -> Vec<HostBatch> {
    let text = std::fs::read_to_string(run.join("profile").join(traffic::TRAFFIC_FILE))
        .unwrap_or_default();
    let mut out = Vec::new();
    for b in traffic::parse(&text) {
        for h in &b.hosts {
            out.push(HostBatch {
                generation: b.generation,
                train: b.is_train(),
                name: h.name.clone(),
                parts: h.parts,
                recipe_parts: h.recipe_parts,
            });
        }
    }
    out
}

/// The parts the trainer said it runs again after losing host `name`.
fn requeued_after_losing(trainer_stderr: &str, name: &str) -> Option<usize> {
    let line = trainer_stderr
        .lines()
        .find(|l| l.contains(&format!("lost host {name} ")))?;
    let (_, rest) = line.split_once("; ")?;
    rest.split(' ').next()?.parse().ok()
}

/// A killed host's shared memory, removed as `fgrl launch` would.
fn clean_killed_host(dir: &Path) {
    let id = std::fs::read_to_string(dir.join("local-run-id")).unwrap();
    let id = id.trim();
    fgrl_ipc::cleanup_dead_nodes(id).unwrap();
    fgrl_ipc::remove_run_files(id, Duration::ZERO).unwrap();
    support::assert_no_leftovers(id);
}

#[test]
fn two_hosts_train_clustering_like_train() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n);
    let (t, port) = reference_and_trainer(5, 3, 8, tmp.path());
    let a = host(port, TOKEN, "a", &d("host-a"));
    let b = host(port, TOKEN, "b", &d("host-b"));
    ok(finish(t, 240, "trainer"), "trainer");
    // The hosts stop with the run.
    ok(finish(a, 60, "host a"), "host a");
    ok(finish(b, 60, "host b"), "host b");
    let f = figures(&d("cluster"));
    assert_eq!(f.len(), 4, "header + 3 generations");
    assert_eq!(f, figures(&d("train")), "cluster and train differ");
    // Both hosts ran episodes, of candidates they rebuilt from the recipe.
    let batches = host_batches(&d("cluster"));
    for name in ["a", "b"] {
        assert!(
            batches.iter().any(|b| b.name == name && b.parts > 0),
            "host {name} ran nothing: {batches:?}"
        );
    }
    for g in 0..3 {
        let recipe: u64 = batches
            .iter()
            .filter(|b| b.generation == g && b.train)
            .map(|b| b.recipe_parts)
            .sum();
        assert!(recipe > 0, "generation {g}: no part by recipe: {batches:?}");
    }
    // fgrl profile shows each host's progress: its parts over the run.
    let o = Command::new(FGRL)
        .arg("profile")
        .arg(d("cluster"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = String::from_utf8_lossy(&o.stdout);
    for name in ["a", "b"] {
        let parts: u64 = batches
            .iter()
            .filter(|b| b.name == name)
            .map(|b| b.parts)
            .sum();
        let row: Vec<&str> = table
            .lines()
            .map(|l| l.split_whitespace().collect::<Vec<_>>())
            .find(|w| w.get(1) == Some(&name))
            .unwrap_or_else(|| panic!("no row for host {name} in\n{table}"));
        assert_eq!(row[4], parts.to_string(), "host {name}'s parts in\n{table}");
    }
    for h in ["host-a", "host-b"] {
        let id = std::fs::read_to_string(d(h).join("local-run-id")).unwrap();
        support::assert_no_leftovers(id.trim());
    }
}

#[cfg(feature = "mujoco")]
#[test]
fn two_hosts_train_walker_like_train() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n);
    let sets: Vec<String> = [
        "run.generations=2",
        "optimizer.population=6",
        "run.eval_episodes=2",
        "run.threads=1",
        "env.max_steps=30",
        "run.seed=3",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    train(&config("walker.toml"), &sets, &d("train"));
    let port = free_port();
    let t = trainer(
        &config("launch/walker-fgnn.toml"),
        &sets,
        port,
        &d("cluster"),
    );
    let a = host(port, TOKEN, "a", &d("host-a"));
    let b = host(port, TOKEN, "b", &d("host-b"));
    ok(finish(t, 300, "trainer"), "trainer");
    ok(finish(a, 60, "host a"), "host a");
    ok(finish(b, 60, "host b"), "host b");
    let f = figures(&d("cluster"));
    assert_eq!(f.len(), 3, "header + 2 generations");
    assert_eq!(f, figures(&d("train")), "cluster and train differ");
}

#[test]
fn a_wrong_token_is_refused_and_named() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n);
    let cfg = config("clustering/fgnn.toml");
    let port = free_port();
    let mut t = trainer(&cfg, &clustering(1, 2, 8), port, &d("cluster"));
    let o = finish(
        host(port, "not-the-token", "intruder", &d("host")),
        60,
        "host",
    );
    kill_group(&t);
    t.child.wait().unwrap();
    let trainer_err = t.stderr();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "a wrong token was admitted");
    assert!(err.contains("refused") && err.contains("token"), "{err}");
    assert!(
        trainer_err.contains("refused host intruder") && trainer_err.contains("token"),
        "{trainer_err}"
    );
    assert!(figures(&d("cluster")).len() <= 1, "no generation ran");
    assert!(
        !d("host").join("local-run-id").exists(),
        "the host started nothing"
    );
}

/// PEM files of a test CA, the trainer's certificate for `localhost` and a
/// host's certificate, all signed by the CA: (ca, trainer cert, trainer key,
/// host cert, host key).
fn tls_files(dir: &Path) -> [PathBuf; 5] {
    use rcgen::{
        BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair,
        KeyUsagePurpose,
    };
    let ca_key = KeyPair::generate().unwrap();
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    ca.distinguished_name
        .push(DnType::CommonName, "fgrl test CA");
    let ca_cert = ca.self_signed(&ca_key).unwrap();
    let leaf = |name: &str, usage: ExtendedKeyUsagePurpose| {
        let key = KeyPair::generate().unwrap();
        let mut p = CertificateParams::new(vec![name.to_string()]).unwrap();
        p.distinguished_name.push(DnType::CommonName, name);
        p.extended_key_usages = vec![usage];
        let cert = p.signed_by(&key, &ca_cert, &ca_key).unwrap();
        (cert.pem(), key.serialize_pem())
    };
    let (trainer_cert, trainer_key) = leaf("localhost", ExtendedKeyUsagePurpose::ServerAuth);
    let (host_cert, host_key) = leaf("fgrl-host", ExtendedKeyUsagePurpose::ClientAuth);
    let files = [
        ("ca.pem", ca_cert.pem()),
        ("trainer.pem", trainer_cert),
        ("trainer-key.pem", trainer_key),
        ("host.pem", host_cert),
        ("host-key.pem", host_key),
    ];
    files.map(|(name, text)| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    })
}

fn toml_path(p: &Path) -> String {
    format!("\"{}\"", p.display())
}

/// A host connecting over TLS with the `[cluster]` table `table`.
fn tls_host(port: u16, name: &str, dir: &Path, table: &str, wait: u32) -> Proc {
    let cfg = dir.with_extension("toml");
    std::fs::write(&cfg, format!("[cluster]\n{table}")).unwrap();
    let mut c = Command::new(FGRL);
    c.arg("host")
        .arg("--connect")
        .arg(format!("tls/localhost:{port}"))
        .arg("--cluster-config")
        .arg(&cfg)
        .arg("--token")
        .arg(TOKEN)
        .args(["--sims", "1", "--slots", "3"])
        .args(["--set", "processes.policy.threads=1"])
        .arg("--name")
        .arg(name)
        .arg("--dir")
        .arg(dir)
        .arg("--wait")
        .arg(wait.to_string());
    spawn_group(c, stderr_file(dir, "host"))
}

#[test]
fn hosts_train_over_mutual_tls_and_a_host_without_a_certificate_is_not_let_in() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n);
    let [ca, cert, key, host_cert, host_key] = tls_files(tmp.path());
    let cfg = config("clustering/fgnn.toml");
    let sets = clustering(13, 3, 8);
    train(&cfg, &sets, &d("train"));
    let port = free_port();
    let mut s = sets.clone();
    s.extend([
        format!("cluster.listen=\"tls/localhost:{port}\""),
        format!("cluster.token=\"{TOKEN}\""),
        format!("cluster.tls_root_ca={}", toml_path(&ca)),
        format!("cluster.tls_cert={}", toml_path(&cert)),
        format!("cluster.tls_key={}", toml_path(&key)),
        "cluster.tls_mutual=true".into(),
    ]);
    let mut c = Command::new(FGRL);
    c.arg("cluster")
        .arg(&cfg)
        .arg("--quiet")
        .arg("--out")
        .arg(d("cluster"));
    let t = spawn_group(with_sets(c, &s), stderr_file(&d("cluster"), "trainer"));
    // A host that trusts the CA but has no certificate of its own: the
    // trainer's TLS refuses the link, so no answer comes within its wait.
    let stranger = tls_host(
        port,
        "stranger",
        &d("host-stranger"),
        &format!("tls_root_ca = {}\n", toml_path(&ca)),
        8,
    );
    let mutual = format!(
        "tls_root_ca = {}\ntls_cert = {}\ntls_key = {}\ntls_mutual = true\n",
        toml_path(&ca),
        toml_path(&host_cert),
        toml_path(&host_key)
    );
    let a = tls_host(port, "a", &d("host-a"), &mutual, 60);
    ok(finish(t, 240, "trainer"), "trainer");
    ok(finish(a, 60, "host a"), "host a");
    let o = finish(stranger, 60, "host stranger");
    assert!(!o.status.success(), "a host without a certificate got in");
    assert_eq!(
        figures(&d("cluster")),
        figures(&d("train")),
        "TLS run and train differ"
    );
    let batches = host_batches(&d("cluster"));
    assert!(
        batches.iter().all(|b| b.name == "a") && batches.iter().any(|b| b.parts > 0),
        "{batches:?}"
    );
}

#[test]
fn tls_settings_that_cannot_work_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config("clustering/fgnn.toml");
    let run = |extra: &[String]| {
        let mut s = clustering(1, 1, 4);
        s.extend(extra.iter().cloned());
        let mut c = Command::new(FGRL);
        c.arg("cluster")
            .arg(&cfg)
            .arg("--quiet")
            .arg("--out")
            .arg(tmp.path().join("x"));
        let o = with_sets(c, &s).stdin(Stdio::null()).output().unwrap();
        assert!(!o.status.success(), "{extra:?} was accepted");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let port = free_port();
    let err = run(&[format!("cluster.listen=\"tls/localhost:{port}\"")]);
    assert!(err.contains("tls_cert") && err.contains("listen"), "{err}");
    let err = run(&[
        format!("cluster.listen=\"tls/localhost:{port}\""),
        "cluster.tls_cert=\"/nonexistent/trainer.pem\"".into(),
        "cluster.tls_key=\"/nonexistent/trainer-key.pem\"".into(),
    ]);
    assert!(
        err.contains("tls_cert") && err.contains("/nonexistent/trainer.pem"),
        "{err}"
    );
    let err = run(&["cluster.tls_mutual=true".into()]);
    assert!(err.contains("tls_mutual") && err.contains("tls/"), "{err}");
}

#[test]
fn a_host_killed_mid_run_leaves_the_figures_unchanged() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n);
    let (t, port) = reference_and_trainer(7, 30, 16, tmp.path());
    let a = host(port, TOKEN, "a", &d("host-a"));
    let b = host(port, TOKEN, "b", &d("host-b"));
    wait_rows(&d("cluster"), 3, 240);
    // Host a, its worker, policy and simulator, all at once.
    kill_group(&a);
    let pgid = a.child.id();
    let _ = finish(a, 30, "killed host a");
    // Its worker, policy and simulator die after it: their iceoryx2 nodes
    // count as alive until they have, and a live run's files stay.
    wait_group_gone(pgid, 30);
    clean_killed_host(&d("host-a"));
    let o = finish(t, 240, "trainer");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    ok(o, "trainer");
    ok(finish(b, 60, "host b"), "host b");
    assert_eq!(
        figures(&d("cluster")),
        figures(&d("train")),
        "cluster and train differ"
    );
    // Killed mid-generation: parts it held ran again on b.
    let requeued = requeued_after_losing(&err, "a");
    assert!(requeued.is_some_and(|n| n > 0), "{requeued:?}\n{err}");
    let batches = host_batches(&d("cluster"));
    let last = batches.iter().map(|b| b.generation).max().unwrap();
    assert!(
        batches
            .iter()
            .any(|b| b.generation == last && b.name == "b" && b.parts > 0),
        "{batches:?}"
    );
    assert!(
        !batches
            .iter()
            .any(|b| b.generation == last && b.name == "a"),
        "{batches:?}"
    );
}

fn signal_group(c: &Proc, signal: libc::c_int) {
    // SAFETY: killpg takes plain integers; the group is the child's own.
    unsafe {
        libc::killpg(c.child.id() as libc::pid_t, signal);
    }
}

/// The last lines each of `procs` wrote to stderr, for a failure message.
fn tails(procs: &[(&str, &Proc)]) -> String {
    let mut out = String::new();
    for (what, p) in procs {
        let err = p.stderr();
        let lines: Vec<&str> = err.lines().collect();
        let from = lines.len().saturating_sub(40);
        out += &format!("--- {what} (stderr, last {} lines)\n", lines.len() - from);
        for l in &lines[from..] {
            out += l;
            out.push('\n');
        }
    }
    out
}

/// Waits up to `secs` until `pred` holds for the run's batches; `None`
/// when it does, else why not (a process ended, or the time ran out).
fn wait_batches(
    run: &Path,
    secs: u64,
    procs: &mut [(&str, &mut Proc)],
    pred: impl Fn(&[HostBatch]) -> bool,
) -> Option<String> {
    let t0 = Instant::now();
    loop {
        if pred(&host_batches(run)) {
            return None;
        }
        for (what, p) in procs.iter_mut() {
            if p.ended() {
                return Some(format!("{what} ended"));
            }
        }
        if t0.elapsed() > Duration::from_secs(secs) {
            return Some(format!("not within {secs} s"));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// A partition, as the trainer sees one: host a (worker, policy,
/// simulator), once it has run parts, stopped with SIGSTOP past
/// `host_timeout` (5 s), so it goes silent with parts in hand, then
/// continued. The trainer loses it, runs its parts on b, ignores what a
/// sends late for batches that moved on, and takes a back once it answers
/// again; the figures are those of `fgrl train`.
#[test]
fn a_host_silent_past_the_timeout_is_lost_then_taken_back_with_the_figures_unchanged() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n);
    let (mut t, port) = reference_and_trainer(17, 120, 16, tmp.path());
    let mut a = host(port, TOKEN, "a", &d("host-a"));
    let mut b = host(port, TOKEN, "b", &d("host-b"));
    // The processes' groups are killed as the panic drops them.
    let fail = |why: String, t: &Proc, a: &Proc, b: &Proc| -> ! {
        panic!(
            "{why}\n{}",
            tails(&[("trainer", t), ("host a", a), ("host b", b)])
        );
    };
    let ran = |name: &'static str, after: u64| {
        move |bs: &[HostBatch]| {
            bs.iter()
                .any(|x| x.name == name && x.generation >= after && x.parts > 0)
        }
    };
    if let Some(why) = wait_batches(
        &d("cluster"),
        120,
        &mut [
            ("the trainer", &mut t),
            ("host a", &mut a),
            ("host b", &mut b),
        ],
        ran("a", 0),
    ) {
        fail(format!("host a ran no part: {why}"), &t, &a, &b);
    }
    signal_group(&a, libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs(9));
    // metrics.csv's lines, its header included: one more than the
    // generations written while a was stopped.
    let stopped_until = figures(&d("cluster")).len() as u64;
    signal_group(&a, libc::SIGCONT);
    // Host a runs parts again, well before the run ends.
    if let Some(why) = wait_batches(
        &d("cluster"),
        120,
        &mut [
            ("the trainer", &mut t),
            ("host a", &mut a),
            ("host b", &mut b),
        ],
        ran("a", stopped_until + 1),
    ) {
        fail(
            format!("host a was not taken back after generation {stopped_until}: {why}"),
            &t,
            &a,
            &b,
        );
    }
    let o = finish(t, 400, "trainer");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    ok(o, "trainer");
    ok(finish(a, 60, "host a"), "host a");
    ok(finish(b, 60, "host b"), "host b");
    assert!(err.contains("lost host a "), "{err}");
    assert_eq!(
        figures(&d("cluster")),
        figures(&d("train")),
        "cluster and train differ"
    );
}

#[test]
fn a_host_joining_late_takes_parts_with_the_figures_unchanged() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n);
    let (t, port) = reference_and_trainer(9, 40, 16, tmp.path());
    let a = host(port, TOKEN, "a", &d("host-a"));
    wait_rows(&d("cluster"), 3, 240);
    let b = host(port, TOKEN, "b", &d("host-b"));
    ok(finish(t, 240, "trainer"), "trainer");
    ok(finish(a, 60, "host a"), "host a");
    ok(finish(b, 60, "host b"), "host b");
    assert_eq!(
        figures(&d("cluster")),
        figures(&d("train")),
        "cluster and train differ"
    );
    let batches = host_batches(&d("cluster"));
    let first_b = batches
        .iter()
        .filter(|b| b.name == "b")
        .map(|b| b.generation)
        .min();
    assert!(
        first_b.is_some_and(|g| g >= 3),
        "b was there from the start: {batches:?}"
    );
    assert!(
        batches.iter().any(|b| b.name == "b" && b.parts > 0),
        "b ran nothing: {batches:?}"
    );
}

#[test]
fn a_trainer_killed_and_resumed_is_rejoined_and_every_generation_appears_once() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n);
    let (t, port) = reference_and_trainer(11, 30, 16, tmp.path());
    let a = host(port, TOKEN, "a", &d("host-a"));
    let b = host(port, TOKEN, "b", &d("host-b"));
    wait_rows(&d("cluster"), 3, 240);
    kill_group(&t);
    let _ = finish(t, 30, "killed trainer");
    let killed_at = figures(&d("cluster")).len() - 1;
    assert!(killed_at < 30, "the run was over before the kill");
    let t = resume_trainer(port, &d("cluster"));
    ok(finish(t, 240, "resumed trainer"), "resumed trainer");
    for (h, name) in [(a, "a"), (b, "b")] {
        let o = finish(h, 60, name);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        ok(o, name);
        assert!(
            err.contains("joined run") && err.contains(" again"),
            "host {name}: {err}"
        );
    }
    let f = figures(&d("cluster"));
    assert_eq!(f.len(), 31, "header + 30 generations, each once: {f:?}");
    assert_eq!(f, figures(&d("train")), "cluster and train differ");
}

#[test]
fn a_host_whose_trainer_went_away_for_good_ends_and_says_why() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| tmp.path().join(n);
    let port = free_port();
    let cfg = config("clustering/fgnn.toml");
    let t = trainer(&cfg, &clustering(13, 200, 16), port, &d("cluster"));
    let a = host_with(port, TOKEN, "a", &d("host-a"), &["--rejoin-wait", "3"]);
    wait_rows(&d("cluster"), 2, 240);
    kill_group(&t);
    let _ = finish(t, 30, "killed trainer");
    let pgid = a.child.id();
    let o = finish(a, 90, "host a");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success(), "host a: {:?}\n{err}", o.status);
    assert!(
        err.contains("did not come back") && err.contains("--rejoin-wait 3"),
        "{err}"
    );
    // Its policy and simulators went with it.
    wait_group_gone(pgid, 30);
}

#[test]
fn a_host_given_cpus_it_cannot_have_says_which() {
    let tmp = tempfile::tempdir().unwrap();
    let o = Command::new(FGRL)
        .args([
            "host",
            "--connect",
            &endpoint(free_port()),
            "--token",
            TOKEN,
        ])
        .args(["--cpus", "0,1000", "--wait", "1", "--dir"])
        .arg(tmp.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("--cpus 0,1000: CPU 1000 not available"),
        "{err}"
    );
}
