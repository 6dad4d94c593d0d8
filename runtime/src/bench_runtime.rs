//! `fgrl bench runtime`: what the multi-process runtime costs.
//!
//! * `runtime.raw_ping_pong_us.{p50,p99}`: round trip of 1 KiB samples
//!   between this process and a peer (the same executable started as the
//!   hidden `fgrl bench-peer`), each way one publish-subscribe sample plus
//!   one event notification, the receiver blocked in a WaitSet: the data
//!   plane's [`Sender`] / [`Receiver`] / [`Waiter`] and nothing else.
//! * `runtime.sim_policy_sim_us.{p50,p99}`: the simulator → policy →
//!   simulator round trip inside a short `fgrl launch` of the config
//!   (Walker FGNN by default), from its profile counters (policy compute
//!   included), and its ratio to the raw ping-pong p50.
//! * `runtime.launch_over_train`: training throughput (env steps per second
//!   of the generations after the first) of `fgrl launch` over in-process
//!   `fgrl train` on the same config, the same cores and the same seeds,
//!   best of [`REPEATS`] alternating runs each.
//! * `runtime.profile.record_ns`: cost of one always-on counter update
//!   including its clock read.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context};
use hdrhistogram::Histogram;

use crate::bench::{BenchLog, ClusteringBench};
use crate::ipc::protocol::now_ns;
use crate::ipc::{RunNode, Waiter, Wake, LIVENESS_TICK};
use crate::profile::{self, Hop};

/// Payload of one ping or pong, bytes.
pub const PAYLOAD: usize = 1024;
/// Round trips timed by the raw ping-pong (after [`WARMUP`]).
pub const ROUNDS: usize = 5000;
/// Round trips before timing.
pub const WARMUP: usize = 200;
/// Alternating train / launch runs for the throughput ratio.
pub const REPEATS: usize = 2;
/// Header value that tells the peer to stop.
const STOP: u64 = u64::MAX;

/// Overrides that make the launched and trained runs short.
fn short_run(generations: u64) -> Vec<String> {
    [
        format!("run.generations={}", generations.max(2)),
        "optimizer.population=16".into(),
        "run.eval_episodes=2".into(),
        "run.threads=0".into(),
        "env.max_steps=200".into(),
        "run.checkpoint_every=1000".into(),
    ]
    .into()
}

/// Runs the suite.
pub fn runtime_suite(opts: &ClusteringBench, log: &mut BenchLog) -> anyhow::Result<()> {
    log.record(
        "runtime.profile.record_ns",
        profile::record_cost_ns(1_000_000),
        "ns per counter update (clock read + histogram + window)",
    );
    let raw = raw_ping_pong(ROUNDS)?;
    let raw_p50 = raw.value_at_quantile(0.5) as f64 / 1e3;
    log.record("runtime.raw_ping_pong_us.p50", raw_p50, "us");
    log.record(
        "runtime.raw_ping_pong_us.p99",
        raw.value_at_quantile(0.99) as f64 / 1e3,
        "us",
    );

    let tmp = tempfile::tempdir()?;
    let sets = short_run(opts.generations);
    let mut train_best: f64 = 0.0;
    let mut launch_best: f64 = 0.0;
    for r in 0..REPEATS {
        let t = tmp.path().join(format!("train{r}"));
        run_fgrl("train", opts.config, &sets, &t)?;
        train_best = train_best.max(throughput(&t)?);
        let l = tmp.path().join(format!("launch{r}"));
        run_fgrl("launch", opts.config, &sets, &l)?;
        launch_best = launch_best.max(throughput(&l)?);
    }
    let profiles = profile::load_dir(&tmp.path().join("launch0"))?;
    let rt = profile::summarize(&profile::merged(&profiles, Hop::RoundTrip, Some("sim")));
    log.record("runtime.sim_policy_sim_us.p50", rt.p50, "us");
    log.record("runtime.sim_policy_sim_us.p99", rt.p99, "us");
    let compute = profile::summarize(&profile::merged(
        &profiles,
        Hop::PolicyCompute,
        Some("policy"),
    ));
    log.record("runtime.policy_compute_us.p50", compute.p50, "us");
    log.record(
        "runtime.sim_policy_sim_minus_compute_over_raw.p50",
        (rt.p50 - compute.p50).max(0.0) / raw_p50,
        "x (transport share of the round trip over the raw ping-pong; target <= 2)",
    );
    log.record(
        "runtime.sim_policy_sim_over_raw.p50",
        rt.p50 / raw_p50,
        "x (whole round trip, policy compute included)",
    );
    log.record("runtime.train_env_steps_per_second", train_best, "steps/s");
    log.record(
        "runtime.launch_env_steps_per_second",
        launch_best,
        "steps/s",
    );
    log.record(
        "runtime.launch_over_train",
        launch_best / train_best,
        "x (target >= 0.9)",
    );
    Ok(())
}

fn run_fgrl(sub: &str, config: &Path, sets: &[String], out: &Path) -> anyhow::Result<()> {
    let exe = std::env::current_exe()?;
    let mut c = Command::new(exe);
    c.arg(sub).arg(config).arg("--quiet").arg("--out").arg(out);
    for s in sets {
        c.arg("--set").arg(s);
    }
    let o = c
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("fgrl {sub}"))?;
    if !o.status.success() {
        bail!(
            "fgrl {sub} {}: {}\n{}",
            config.display(),
            o.status,
            String::from_utf8_lossy(&o.stderr)
        );
    }
    Ok(())
}

/// Env steps per second of a run folder's generations after the first.
fn throughput(dir: &Path) -> anyhow::Result<f64> {
    let text = std::fs::read_to_string(dir.join(crate::train::files::METRICS))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().context("empty metrics")?.split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).context(n.to_string());
    let (steps, wall) = (col("env_steps")?, col("wall_seconds")?);
    let (mut s, mut w) = (0.0, 0.0);
    for l in lines.skip(1) {
        let v: Vec<&str> = l.split(',').collect();
        s += v[steps].parse::<f64>()?;
        w += v[wall].parse::<f64>()?;
    }
    if w <= 0.0 {
        bail!("{}: fewer than 2 generations", dir.display());
    }
    Ok(s / w)
}

fn bench_run_id() -> String {
    format!("bench-{}-{}", std::process::id(), now_ns() % 1_000_000_000)
}

/// Times `rounds` 1 KiB ping-pong round trips with a peer process.
pub fn raw_ping_pong(rounds: usize) -> anyhow::Result<Histogram<u64>> {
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
        let mut hist = Histogram::new_with_bounds(1, profile::MAX_NS, 3)?;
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
