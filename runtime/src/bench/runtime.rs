//! `fgrl bench runtime`: what the multi-process runtime costs.
//!
//! * `runtime.raw_ping_pong_us.{p50,p99}`: round trip of 1 KiB samples
//!   between this process and a peer (the same executable started as the
//!   hidden `fgrl bench-peer`), each way one publish-subscribe sample plus
//!   one event notification, the receiver blocked in [`Waiter`]'s `poll`:
//!   the data plane's [`Sender`](fgrl_ipc::Sender) / [`Receiver`](fgrl_ipc::Receiver) /
//!   [`Waiter`] and nothing else.
//! * `runtime.sim_policy_sim_us.{p50,p99}`: the simulator → policy →
//!   simulator round trip inside a short `fgrl launch` of the config
//!   (Walker FGNN by default), from its profile counters (policy compute
//!   included), and its ratio to the raw ping-pong p50.
//! * `runtime.transport_us.{p50,p99}` and `runtime.transport_over_raw.*`:
//!   each batch's round trip less the policy's compute of that batch (the
//!   `transport` hop), against the raw ping-pong at the same quantile.
//! * `runtime.launch_over_train`: training throughput (env steps per second
//!   of the generations after the first) of `fgrl launch` over in-process
//!   `fgrl train` on the same config, the same cores and the same seeds:
//!   the median, over [`REPEATS`] back-to-back pairs, of each pair's ratio
//!   (a shared machine's speed drifts between minutes, less within a pair);
//!   `.best` is best launch over best train, `.min` / `.max` the pairs' range.
//! * `runtime.{train,launch}_cpu_us_per_env_step` and `_core_utilisation`:
//!   CPU time of all the processes per env step, and CPU seconds over wall
//!   seconds × cores, for the same runs: where the throughput gap goes.
//! * `runtime.profile.record_ns`: cost of one always-on counter update
//!   including its clock read.
//! * `runtime.python.*`: the same run with Python simulators
//!   (`configs/external/gymnasium-walker.toml`: Gymnasium's Walker2d-v5
//!   through `clients/python`, 2 processes × 8 slots like the Rust run),
//!   and with the client's physics-free `null_sim.py`: round trip (the
//!   client's own counters, the same hop as the Rust `round_trip`),
//!   training throughput and its ratio to the Rust simulators', and where a
//!   Python simulator's time goes (environment, client overhead per batch,
//!   waiting). Skipped with a note when the Python environment cannot be
//!   set up (`scripts/setup-python.sh`).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context};
use hdrhistogram::Histogram;

use super::suite::{BenchLog, ClusteringBench};
use crate::profile;
use fgrl_ipc::profiler::Hop;
use fgrl_ipc::protocol::now_ns;
use fgrl_ipc::{RunNode, Waiter, Wake, LIVENESS_TICK};

/// Payload of one ping or pong, bytes.
pub(crate) const PAYLOAD: usize = 1024;
/// Round trips timed by the raw ping-pong (after [`WARMUP`]).
pub(crate) const ROUNDS: usize = 5000;
/// Round trips before timing.
pub(crate) const WARMUP: usize = 200;
/// Back-to-back train / launch pairs for the throughput ratio.
pub(crate) const REPEATS: usize = 5;
/// Header value that tells the peer to stop.
const STOP: u64 = u64::MAX;

/// Overrides that make the launched and trained runs short.
///
/// The config's population and evaluation episodes are kept: how well the
/// runtime keeps its slots busy depends on them (a population no larger
/// than the slots leaves them idle behind the longest episode).
fn short_run(generations: u64) -> Vec<String> {
    [
        format!("run.generations={}", generations.max(2)),
        "run.threads=0".into(),
        "env.max_steps=200".into(),
        "run.checkpoint_every=1000".into(),
    ]
    .into()
}

/// The launched run `run`'s hops against the raw ping-pong (`raw_p50`,
/// `raw_p99`, in µs): the sim → policy → sim round trip, the policy's
/// compute, and the transport (the round trip less that batch's compute).
fn record_latency(
    log: &mut BenchLog,
    run: &Path,
    raw_p50: f64,
    raw_p99: f64,
) -> anyhow::Result<()> {
    let profiles = profile::load_dir(run)?;
    let rt = profile::summarize(&profile::merged(&profiles, Hop::RoundTrip, Some("sim")));
    log.record("runtime.sim_policy_sim_us.p50", rt.p50, "us");
    log.record("runtime.sim_policy_sim_us.p99", rt.p99, "us");
    let compute = profile::summarize(&profile::merged(
        &profiles,
        Hop::PolicyCompute,
        Some("policy"),
    ));
    log.record("runtime.policy_compute_us.p50", compute.p50, "us");
    // Per batch: the round trip less that batch's compute.
    let transport = profile::summarize(&profile::merged(&profiles, Hop::Transport, Some("sim")));
    log.record("runtime.transport_us.p50", transport.p50, "us");
    log.record("runtime.transport_us.p99", transport.p99, "us");
    log.record(
        "runtime.transport_over_raw.p50",
        transport.p50 / raw_p50,
        "x (round trip less the policy's compute of the same batch, over the raw ping-pong; target <= 2)",
    );
    log.record(
        "runtime.transport_over_raw.p99",
        transport.p99 / raw_p99,
        "x (the same at p99, over the raw ping-pong's p99)",
    );
    log.record(
        "runtime.sim_policy_sim_over_raw.p50",
        rt.p50 / raw_p50,
        "x (whole round trip, policy compute included)",
    );
    Ok(())
}

/// Runs the suite.
pub(crate) fn runtime_suite(opts: &ClusteringBench, log: &mut BenchLog) -> anyhow::Result<()> {
    log.record(
        "runtime.profile.record_ns",
        profile::record_cost_ns(1_000_000),
        "ns per counter update (clock read + histogram + window)",
    );
    let raw = raw_ping_pong(ROUNDS)?;
    let raw_p50 = raw.value_at_quantile(0.5) as f64 / 1e3;
    let raw_p99 = raw.value_at_quantile(0.99) as f64 / 1e3;
    log.record("runtime.raw_ping_pong_us.p50", raw_p50, "us");
    log.record("runtime.raw_ping_pong_us.p99", raw_p99, "us");

    let tmp = tempfile::tempdir()?;
    let sets = short_run(opts.generations);
    let (mut train_sps, mut launch_sps) = (Vec::new(), Vec::new());
    let (mut train_cpu, mut launch_cpu) = (CpuUse::default(), CpuUse::default());
    for r in 0..REPEATS {
        let t = tmp.path().join(format!("train{r}"));
        train_cpu.add(&measure_cpu(
            || run_fgrl("train", opts.config, &sets, &t),
            &t,
        )?);
        train_sps.push(throughput(&t)?);
        let l = tmp.path().join(format!("launch{r}"));
        launch_cpu.add(&measure_cpu(
            || run_fgrl("launch", opts.config, &sets, &l),
            &l,
        )?);
        launch_sps.push(throughput(&l)?);
    }
    let best = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
    let (train_best, launch_best) = (best(&train_sps), best(&launch_sps));
    let mut ratios: Vec<f64> = launch_sps
        .iter()
        .zip(&train_sps)
        .map(|(l, t)| l / t)
        .collect();
    let ratio_median = crate::metrics::median(&mut ratios); // sorts them
    record_latency(log, &tmp.path().join("launch0"), raw_p50, raw_p99)?;
    log.record("runtime.train_env_steps_per_second", train_best, "steps/s");
    log.record(
        "runtime.launch_env_steps_per_second",
        launch_best,
        "steps/s",
    );
    log.record(
        "runtime.launch_over_train",
        ratio_median,
        &format!("x (median of {REPEATS} pairs' ratios; target >= 0.9)"),
    );
    log.record(
        "runtime.launch_over_train.min",
        ratios[0],
        "x (lowest pair)",
    );
    log.record(
        "runtime.launch_over_train.max",
        ratios[ratios.len() - 1],
        "x (highest pair)",
    );
    log.record(
        "runtime.launch_over_train.best",
        launch_best / train_best,
        "x (best launch over best train)",
    );
    // Where the gap goes: CPU time per env step (all processes, start-up
    // included) and the share of the cores kept busy.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    for (what, c) in [("train", &train_cpu), ("launch", &launch_cpu)] {
        log.record(
            &format!("runtime.{what}_cpu_us_per_env_step"),
            c.cpu_us_per_step(),
            "us of CPU (user + system, every process) per env step",
        );
        log.record(
            &format!("runtime.{what}_core_utilisation"),
            c.utilisation(cores),
            "CPU seconds over wall seconds × cores",
        );
    }
    log.record(
        "runtime.launch_over_train_cpu_per_step",
        launch_cpu.cpu_us_per_step() / train_cpu.cpu_us_per_step(),
        "x (CPU cost of an env step under launch over in-process)",
    );
    match python_venv() {
        Ok(python) => python_sims(opts, log, &sets, launch_best, &python, tmp.path())?,
        Err(e) => log.record(
            "runtime.python.skipped",
            1.0,
            &format!("Python simulators not measured: {e}"),
        ),
    }
    Ok(())
}

/// The project's Python environment (set up by `scripts/setup-python.sh`,
/// run from the repository root); its python.
fn python_venv() -> anyhow::Result<std::path::PathBuf> {
    let script = Path::new("scripts/setup-python.sh");
    if !script.is_file() {
        bail!("run fgrl bench from the repository root (no scripts/setup-python.sh here)");
    }
    let o = Command::new("bash")
        .arg(script)
        .stdin(Stdio::null())
        .stderr(Stdio::inherit())
        .output()?;
    if !o.status.success() {
        bail!("scripts/setup-python.sh failed ({})", o.status);
    }
    let out = String::from_utf8_lossy(&o.stdout);
    let py = out
        .lines()
        .last()
        .context("setup-python.sh printed no python")?;
    Ok(std::path::PathBuf::from(py.trim()))
}

/// Launches the Gymnasium walker with Python simulators (and the physics-free
/// null simulator), records their round trip, throughput and time split.
fn python_sims(
    _opts: &ClusteringBench,
    log: &mut BenchLog,
    sets: &[String],
    rust_launch: f64,
    python: &Path,
    tmp: &Path,
) -> anyhow::Result<()> {
    let config = Path::new("configs/external/gymnasium-walker.toml");
    for (name, script) in [
        ("gymnasium", "clients/python/examples/gymnasium_walker.py"),
        ("null", "clients/python/examples/null_sim.py"),
    ] {
        let script = std::path::absolute(script)?;
        let mut s = sets.to_vec();
        s.push(format!(
            "processes.external.command=[{:?}, {:?}, \"--slots\", \"8\"]",
            python.display().to_string(),
            script.display().to_string()
        ));
        s.push("processes.external.count=2".into());
        let out = tmp.join(format!("python-{name}"));
        let stats = tmp.join(format!("py-{name}-{{seat}}.json"));
        let mut cmd = fgrl_command("launch", config, &s, &out)?;
        cmd.env("FGRL_SIM_STATS_JSON", &stats);
        run_checked(
            cmd,
            &format!(
                "fgrl launch {} with {name} Python simulators",
                config.display()
            ),
        )?;
        let steps = throughput(&out)?;
        let key = |k: &str| format!("runtime.python.{name}.{k}");
        log.record(&key("launch_env_steps_per_second"), steps, "steps/s");
        if name == "gymnasium" {
            log.record(
                &key("over_rust_launch"),
                steps / rust_launch,
                "x (throughput with Python simulators over Rust simulators; different physics code: Gymnasium's Walker2d-v5 vs fgrl's walker_7_main)",
            );
        }
        // Per-process summaries: weight by batches.
        let mut sum = PySummary::default();
        for seat in 0..2 {
            let path = tmp.join(format!("py-{name}-{seat}.json"));
            if let Ok(text) = std::fs::read_to_string(&path) {
                sum.add(&serde_json::from_str(&text)?);
            }
        }
        if sum.n == 0 {
            bail!("the Python simulators wrote no stats ({})", stats.display());
        }
        let n = sum.n as f64;
        log.record(
            &key("round_trip_us.p50"),
            sum.rt_p50 / n,
            "us (mean over processes)",
        );
        log.record(
            &key("round_trip_us.p99"),
            sum.rt_p99 / n,
            "us (mean over processes)",
        );
        log.record(
            &key("env_us_per_step"),
            sum.env_us / n,
            "us inside reset/step per env step",
        );
        log.record(
            &key("client_overhead_us_per_batch"),
            sum.overhead_us / n,
            "us of protocol work per batch in the Python process (receive, views, publish)",
        );
        log.record(
            &key("busy_fraction"),
            sum.busy / n,
            "share of a Python simulator's time spent working (the rest: waiting for the policy)",
        );
    }
    Ok(())
}

#[derive(Default)]
struct PySummary {
    n: usize,
    rt_p50: f64,
    rt_p99: f64,
    env_us: f64,
    overhead_us: f64,
    busy: f64,
}

impl PySummary {
    fn add(&mut self, v: &serde_json::Value) {
        let f = |p: &[&str]| {
            p.iter()
                .try_fold(v, |v, k| v.get(*k))
                .and_then(|x| x.as_f64())
                .unwrap_or(f64::NAN)
        };
        self.n += 1;
        self.rt_p50 += f(&["hops", "round_trip", "p50_us"]);
        self.rt_p99 += f(&["hops", "round_trip", "p99_us"]);
        self.env_us += f(&["us_per_env_step"]);
        self.overhead_us += f(&["us_per_batch_overhead"]);
        self.busy += f(&["busy_fraction"]);
    }
}

/// `fgrl SUB CONFIG --quiet --out OUT --set …` of this executable, stdin closed.
pub(crate) fn fgrl_command(
    sub: &str,
    config: &Path,
    sets: &[String],
    out: &Path,
) -> anyhow::Result<Command> {
    let mut c = Command::new(std::env::current_exe()?);
    c.arg(sub).arg(config).arg("--quiet").arg("--out").arg(out);
    for s in sets {
        c.arg("--set").arg(s);
    }
    c.stdin(Stdio::null());
    Ok(c)
}

fn run_fgrl(sub: &str, config: &Path, sets: &[String], out: &Path) -> anyhow::Result<()> {
    run_checked(
        fgrl_command(sub, config, sets, out)?,
        &format!("fgrl {sub} {}", config.display()),
    )
}

/// Runs `cmd` to its end; a failure carries `what`, the status and its stderr.
fn run_checked(mut cmd: Command, what: &str) -> anyhow::Result<()> {
    let o = cmd.output().with_context(|| what.to_string())?;
    if !o.status.success() {
        bail!(
            "{what}: {}\n{}",
            o.status,
            String::from_utf8_lossy(&o.stderr)
        );
    }
    Ok(())
}

/// CPU and wall time of finished child processes, and the env steps they made.
#[derive(Default)]
pub(crate) struct CpuUse {
    cpu_s: f64,
    wall_s: f64,
    steps: f64,
}

impl CpuUse {
    fn add(&mut self, o: &CpuUse) {
        self.cpu_s += o.cpu_s;
        self.wall_s += o.wall_s;
        self.steps += o.steps;
    }
    pub(crate) fn cpu_us_per_step(&self) -> f64 {
        self.cpu_s * 1e6 / self.steps.max(1.0)
    }
    fn utilisation(&self, cores: f64) -> f64 {
        self.cpu_s / (self.wall_s * cores).max(1e-9)
    }
}

/// User + system CPU seconds of every waited-for descendant so far
/// (`fgrl launch` waits for its children, so they are counted in it).
fn children_cpu_seconds() -> f64 {
    let mut ru = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage writes one rusage into the pointer, which points to
    // memory of that type; RUSAGE_CHILDREN is a valid `who`.
    let rc = unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, ru.as_mut_ptr()) };
    if rc != 0 {
        return 0.0;
    }
    // SAFETY: getrusage succeeded, so it initialised the struct (and it was zeroed before).
    let ru = unsafe { ru.assume_init() };
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    secs(ru.ru_utime) + secs(ru.ru_stime)
}

/// Runs `f` (which starts and waits for an fgrl process writing `dir`) and
/// returns the CPU, wall time and env steps of that process and its children.
pub(crate) fn measure_cpu(
    f: impl FnOnce() -> anyhow::Result<()>,
    dir: &Path,
) -> anyhow::Result<CpuUse> {
    let (cpu0, t0) = (children_cpu_seconds(), std::time::Instant::now());
    f()?;
    let (cpu, wall) = (children_cpu_seconds() - cpu0, t0.elapsed().as_secs_f64());
    let steps = metrics_column(dir, "env_steps")?.iter().sum();
    Ok(CpuUse {
        cpu_s: cpu,
        wall_s: wall,
        steps,
    })
}

/// One column of a run folder's `metrics.csv`, a value per generation
/// (read by [`crate::metrics::MetricsTable`], the one reader of the file).
pub(crate) fn metrics_column(dir: &Path, name: &str) -> anyhow::Result<Vec<f64>> {
    let path = dir.join(crate::train::files::METRICS);
    let table = crate::metrics::MetricsTable::read(&path)?;
    table
        .column(name)
        .with_context(|| format!("{}: no column {name}", path.display()))
}

/// Env steps per second of a run folder's generations after the first.
fn throughput(dir: &Path) -> anyhow::Result<f64> {
    let (steps, wall) = (
        metrics_column(dir, "env_steps")?,
        metrics_column(dir, "wall_seconds")?,
    );
    let s: f64 = steps.iter().skip(1).sum();
    let w: f64 = wall.iter().skip(1).sum();
    if w <= 0.0 {
        bail!("{}: fewer than 2 generations", dir.display());
    }
    Ok(s / w)
}

fn bench_run_id() -> String {
    format!("bench-{}-{}", std::process::id(), now_ns() % 1_000_000_000)
}

/// Times `rounds` 1 KiB ping-pong round trips with a peer process.
pub(crate) fn raw_ping_pong(rounds: usize) -> anyhow::Result<Histogram<u64>> {
    let run_id = bench_run_id();
    let node = RunNode::open(&run_id, "bench")?;
    let pong_rx = node.receiver::<u8, u64>("pong")?;
    let ping_tx = node.sender::<u8, u64>("ping", PAYLOAD)?;
    let mut peer = Command::new(std::env::current_exe()?)
        .arg("bench-peer")
        .arg("--run-id")
        .arg(&run_id)
        .stdin(Stdio::null())
        .spawn()
        .context("starting the peer")?;
    let result = (|| -> anyhow::Result<Histogram<u64>> {
        ping_tx.wait_connected(&node, Duration::from_secs(30))?;
        let waiter = Waiter::new()?;
        let mut hist = Histogram::new_with_bounds(1, fgrl_ipc::profiler::MAX_NS, 3)?;
        for i in 0..(WARMUP + rounds) as u64 {
            let t0 = now_ns();
            ping_tx.send(PAYLOAD, |p| {
                p[0] = i as u8;
                i
            })?;
            loop {
                if let Some(s) = pong_rx.try_receive()? {
                    if *s.user_header() != i || s.payload().len() != PAYLOAD {
                        bail!("pong {} for ping {i}", s.user_header());
                    }
                    break;
                }
                if waiter.wait(&[pong_rx.listener()], Duration::from_secs(10))? == Wake::Tick {
                    bail!("the peer did not answer ping {i}");
                }
            }
            if i >= WARMUP as u64 {
                hist.saturating_record(now_ns() - t0);
            }
        }
        ping_tx.send(0, |_| STOP)?;
        Ok(hist)
    })();
    if result.is_err() {
        let _ = peer.kill();
    }
    let _ = peer.wait();
    // Nothing of the bench's run stays in shared memory, iceoryx2's global
    // management file of the run's prefix included.
    drop((pong_rx, ping_tx, node));
    fgrl_ipc::cleanup_dead_nodes(&run_id).ok();
    fgrl_ipc::remove_run_files(&run_id, Duration::ZERO).ok();
    result
}

/// The hidden `fgrl bench-peer`: answers every ping with a pong of the same
/// size until told to stop.
pub fn peer(run_id: &str) -> anyhow::Result<()> {
    let node = RunNode::open(run_id, "peer")?;
    let mut ping_rx = node.receiver::<u8, u64>("ping")?;
    let pong_tx = node.sender::<u8, u64>("pong", PAYLOAD)?;
    pong_tx.wait_connected(&node, Duration::from_secs(30))?;
    let waiter = Waiter::new()?;
    loop {
        while let Some(s) = ping_rx.try_receive()? {
            let h = *s.user_header();
            if h == STOP {
                return Ok(());
            }
            let data = s.payload();
            pong_tx.send(data.len(), |p| {
                p.copy_from_slice(data);
                h
            })?;
        }
        if waiter.wait(&[ping_rx.listener()], LIVENESS_TICK)? == Wake::Tick {
            ping_rx.check_alive()?;
        }
    }
}
