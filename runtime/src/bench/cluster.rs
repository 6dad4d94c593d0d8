//! `fgrl bench cluster`: the trainer and two worker hosts on this machine
//! (`fgrl cluster` + two `fgrl host`, over zenoh on 127.0.0.1) against one
//! `fgrl launch` of the same config with the same slots, in back-to-back
//! pairs ([`PAIRS`]). Per pair it records:
//!
//! * `cluster.throughput_ratio`: env steps per second of the cluster run over
//!   the launched one's, both over generations 1.. (`metrics.csv`'s
//!   `env_steps` and `wall_seconds`; generation 0 includes the start-up),
//!   and the two rates (`cluster.cluster_steps_per_s`,
//!   `cluster.launch_steps_per_s`: which side a pair's noise is on);
//! * `cluster.cpu_per_step_ratio`: CPU seconds per env step of every process
//!   of the cluster run (trainer, hosts and all they start) over the
//!   launched run's, start-up included: on a machine whose cores the runs
//!   keep busy, what the cluster's extra processes cost;
//! * `cluster.bytes_to_host_per_generation` / `cluster.bytes_to_trainer_per_generation`:
//!   per host and training batch, from the trainer's `profile/cluster.jsonl`;
//! * `cluster.params_to_host_p50_ms`, `…_p99_ms`, `cluster.returns_from_host_p50_ms`,
//!   `…_p99_ms`: the cross-host hops of the trainer's profile;
//! * `cluster.host_slot_occupancy` / `cluster.launch_slot_occupancy`: of the
//!   slots of every simulator batch the hosts' policies (together) and the
//!   launched policy computed, the share that ran an episode (the rest
//!   waited for a batch's or a part's last episodes): the tails the
//!   throughput loses, without the machine's noise;
//! * `cluster.same_figures`: 1 when both runs' `metrics.csv` (time columns
//!   aside) are identical.
//!
//! The two hosts get one simulator with the config's slots each and a policy
//! of one lane, each on half of the machine's CPUs (`fgrl host --cpus`), as
//! two machines would have them (on two cores a host's lane and simulator
//! are then pinned to its CPU, as the launched run's are to theirs); the
//! launched run gets the config's process graph with two simulators and
//! all the CPUs. No netem namespace: it needs privileges the bench does not ask for.

use std::path::Path;
use std::process::{Child, Stdio};

use anyhow::{bail, Context};

use super::runtime::{fgrl_command, measure_cpu, metrics_column, CpuUse};
use super::suite::{BenchLog, ClusteringBench};
use crate::cluster::traffic;
use crate::config::RunConfig;
use crate::metrics::{median, without_timing};
use crate::processes::ProcessGraph;
use fgrl_ipc::profiler::{Hop, COUNTERS};

/// Back-to-back pairs measured: the two runs of a pair are 10 % apart from
/// one pair to the next on a shared machine, so the median needs several.
pub(crate) const PAIRS: usize = 6;
const TOKEN: &str = "fgrl-bench-cluster";

/// Steady-state env steps per second of a finished run (generations 1..).
fn steps_per_second(dir: &Path) -> anyhow::Result<f64> {
    let steps = metrics_column(dir, "env_steps")?;
    let wall = metrics_column(dir, "wall_seconds")?;
    if steps.len() < 2 {
        bail!("{}: fewer than 2 generations", dir.display());
    }
    Ok(steps[1..].iter().sum::<f64>() / wall[1..].iter().sum::<f64>().max(1e-9))
}

fn wait_ok(mut c: Child, what: &str) -> anyhow::Result<()> {
    let s = c.wait().with_context(|| what.to_string())?;
    if !s.success() {
        bail!("{what}: {s}");
    }
    Ok(())
}

/// One cluster run in `dir`: trainer and two hosts, to their end.
fn cluster_run(config: &Path, sets: &[String], slots: usize, dir: &Path) -> anyhow::Result<()> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut s = sets.to_vec();
    s.push(format!("cluster.listen=\"{endpoint}\""));
    s.push(format!("cluster.token=\"{TOKEN}\""));
    let run = dir.join("run");
    let trainer = fgrl_command("cluster", config, &s, &run)?
        .stderr(Stdio::null())
        .spawn()?;
    let mut hosts = Vec::new();
    let cores = crate::roles::allowed_cpus();
    for (i, name) in ["a", "b"].into_iter().enumerate() {
        let mut c = std::process::Command::new(std::env::current_exe()?);
        c.arg("host");
        if cores.len() >= 2 {
            // Each host on CPUs of its own, as on a machine of its own.
            let half = cores.len() / 2;
            let mine = &cores[i * half..(i + 1) * half];
            let list: Vec<String> = mine.iter().map(|c| c.to_string()).collect();
            c.args(["--cpus", &list.join(",")]);
        }
        c.args(["--connect", &endpoint, "--token", TOKEN, "--name", name])
            .args(["--sims", "1", "--slots", &slots.to_string()])
            .args(["--set", "processes.policy.threads=1", "--dir"])
            .arg(dir.join(format!("host-{name}")))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        hosts.push(c.spawn()?);
    }
    wait_ok(trainer, "fgrl cluster")?;
    for (h, name) in hosts.into_iter().zip(["a", "b"]) {
        wait_ok(h, &format!("fgrl host {name}"))?;
    }
    Ok(())
}

/// Bytes to and from each host per training batch (`profile/cluster.jsonl`).
fn traffic(run: &Path) -> anyhow::Result<(Vec<f64>, Vec<f64>)> {
    let path = run.join("profile").join(traffic::TRAFFIC_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| path.display().to_string())?;
    let (mut to_host, mut to_trainer) = (Vec::new(), Vec::new());
    for batch in traffic::parse(&text).into_iter().filter(|b| b.is_train()) {
        for h in batch.hosts {
            to_host.push(h.bytes_to_host as f64);
            to_trainer.push(h.bytes_to_trainer as f64);
        }
    }
    Ok((to_host, to_trainer))
}

/// The slot occupancy of the policies whose profiles are in `dirs`
/// (`DIR/profile/policy-*.json`), all counted together.
fn slot_occupancy(dirs: &[std::path::PathBuf]) -> anyhow::Result<f64> {
    let mut counts = [0u64; COUNTERS.len()];
    for d in dirs {
        for p in crate::profile::load_dir(d)?
            .into_iter()
            .filter(|p| p.role == "policy")
        {
            for (c, n) in counts.iter_mut().zip(p.counts) {
                *c += n;
            }
        }
    }
    fgrl_ipc::profiler::slot_occupancy(&counts).with_context(|| {
        format!(
            "no policy slot counts in the profiles of {}",
            dirs.iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )
    })
}

/// p50 and p99 of a hop of the trainer's profile, ms.
fn hop_ms(run: &Path, hop: Hop) -> anyhow::Result<(f64, f64)> {
    let p = fgrl_ipc::profiler::load_file(&run.join("profile").join("trainer-0.json"))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let h = p
        .hops
        .iter()
        .find(|(k, _)| *k == hop)
        .map(|(_, h)| h)
        .with_context(|| format!("no {} in the trainer's profile", hop.name()))?;
    let ms = |q: f64| h.value_at_quantile(q) as f64 / 1e6;
    Ok((ms(0.5), ms(0.99)))
}

/// The suite.
pub(crate) fn cluster_suite(opts: &ClusteringBench, log: &mut BenchLog) -> anyhow::Result<()> {
    let sets = vec![
        format!("run.generations={}", opts.generations.max(2)),
        "run.threads=1".to_string(),
    ];
    let graph = ProcessGraph::from_config(&RunConfig::load(opts.config, &sets)?)?;
    let tmp = tempfile::tempdir()?;
    let (mut ratios, mut same) = (Vec::new(), true);
    for pair in 0..PAIRS {
        let launched = tmp.path().join(format!("launch-{pair}"));
        let dir = tmp.path().join(format!("cluster-{pair}"));
        // Every other pair runs the cluster first, so a machine that gets
        // slower or faster over the suite favours neither side.
        let run = dir.join("run");
        let cluster = || cluster_run(opts.config, &sets, graph.slots, &dir);
        let mut cluster_cpu = CpuUse::default();
        if pair % 2 == 1 {
            cluster_cpu = measure_cpu(cluster, &run)?;
        }
        let mut s = sets.clone();
        s.push("processes.sim.count=2".into());
        let launch = || {
            let o = fgrl_command("launch", opts.config, &s, &launched)?.output()?;
            if !o.status.success() {
                bail!(
                    "fgrl launch: {}\n{}",
                    o.status,
                    String::from_utf8_lossy(&o.stderr)
                );
            }
            Ok(())
        };
        let launch_cpu = measure_cpu(launch, &launched)?;
        if pair % 2 == 0 {
            cluster_cpu = measure_cpu(cluster, &run)?;
        }
        let (cluster_rate, launch_rate) = (steps_per_second(&run)?, steps_per_second(&launched)?);
        log.record(
            "cluster.cluster_steps_per_s",
            cluster_rate,
            "env steps per s",
        );
        log.record("cluster.launch_steps_per_s", launch_rate, "env steps per s");
        let ratio = cluster_rate / launch_rate;
        log.record(
            "cluster.throughput_ratio",
            ratio,
            "cluster / launch env steps per s",
        );
        ratios.push(ratio);
        log.record(
            "cluster.cpu_per_step_ratio",
            cluster_cpu.cpu_us_per_step() / launch_cpu.cpu_us_per_step(),
            "cluster / launch CPU s per env step",
        );
        let hosts: Vec<_> = ["a", "b"]
            .iter()
            .map(|n| dir.join(format!("host-{n}")))
            .collect();
        log.record(
            "cluster.host_slot_occupancy",
            slot_occupancy(&hosts)?,
            "busy / all slot steps",
        );
        log.record(
            "cluster.launch_slot_occupancy",
            slot_occupancy(std::slice::from_ref(&launched))?,
            "busy / all slot steps",
        );
        let read = |d: &Path| std::fs::read_to_string(d.join(crate::train::files::METRICS));
        same &= without_timing(&read(&run)?) == without_timing(&read(&launched)?);
        let (mut to_host, mut to_trainer) = traffic(&run)?;
        log.record(
            "cluster.bytes_to_host_per_generation",
            median(&mut to_host),
            "B per host (median)",
        );
        log.record(
            "cluster.bytes_to_trainer_per_generation",
            median(&mut to_trainer),
            "B per host (median)",
        );
        for (hop, name) in [
            (Hop::ParamsToHost, "params_to_host"),
            (Hop::ReturnsFromHost, "returns_from_host"),
        ] {
            let (p50, p99) = hop_ms(&run, hop)?;
            log.record(&format!("cluster.{name}_p50_ms"), p50, "ms");
            log.record(&format!("cluster.{name}_p99_ms"), p99, "ms");
        }
    }
    log.record(
        "cluster.throughput_ratio_median",
        median(&mut ratios),
        "cluster / launch",
    );
    log.record(
        "cluster.same_figures",
        f64::from(u8::from(same)),
        "1 = identical metrics",
    );
    log.skipped(
        "cluster.netem",
        "ms",
        "needs a network namespace (root); not attempted",
    );
    Ok(())
}
