//! `fgrl bench SUITE`: throughput and latency figures as JSON lines,
//! `{"bench": NAME, "value": X, "unit": U}`, printed and appended to a file.
//! Figures that matter are ratios measured in one run (the machines are shared).

use std::io::Write;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use serde_json::json;

use fgrl_trainer::cmaes::{CmaConfig, CmaEs, CovarianceModel};

use crate::config::RunConfig;
use crate::rollout::{mix_seed, Slot};
use crate::train::{build_parts, Experiment};

/// Collects bench records, prints each as it comes and writes them all at the end.
pub struct BenchLog {
    lines: Vec<String>,
}

impl BenchLog {
    fn new() -> Self {
        BenchLog { lines: Vec::new() }
    }
    /// Records one figure.
    pub fn record(&mut self, bench: &str, value: f64, unit: &str) {
        let v = if value.is_finite() {
            json!(value)
        } else {
            json!(null)
        };
        let line = json!({"bench": bench, "value": v, "unit": unit}).to_string();
        println!("{line}");
        let _ = std::io::stdout().flush();
        self.lines.push(line);
    }
    /// Records a figure that was not measured, with the reason.
    pub fn skipped(&mut self, bench: &str, unit: &str, reason: &str) {
        let line =
            json!({"bench": bench, "value": null, "unit": unit, "skipped": reason}).to_string();
        println!("{line}");
        self.lines.push(line);
    }
    fn write(&self, path: &Path) -> std::io::Result<()> {
        if let Some(p) = path.parent() {
            std::fs::create_dir_all(p)?;
        }
        std::fs::write(path, self.lines.join("\n") + "\n")
    }
}

/// Options of the clustering suite.
pub struct ClusteringBench<'a> {
    /// The run config to measure (FGNN clustering).
    pub config: &'a Path,
    /// Generations to time for the per-stage split.
    pub generations: u64,
    /// Seconds per throughput measurement.
    pub seconds: f64,
    /// Largest dimension for full-covariance CMA-ES timings.
    pub full_max_dim: usize,
    /// Where to write the JSON lines.
    pub out: &'a Path,
}

/// Runs a suite by name.
pub fn run_suite(name: &str, opts: &ClusteringBench) -> anyhow::Result<()> {
    let mut log = BenchLog::new();
    match name {
        "clustering" => {
            clustering_throughput(opts, &mut log)?;
            clustering_generations(opts, &mut log)?;
            cmaes_suite(opts, &mut log)?;
        }
        "cmaes" => cmaes_suite(opts, &mut log)?,
        "mujoco" => crate::bench_mujoco::mujoco_suite(opts, &mut log)?,
        "runtime" => crate::bench_runtime::runtime_suite(opts, &mut log)?,
        "faults" => crate::bench_faults::faults_suite(opts, &mut log)?,
        other => anyhow::bail!(
            "unknown bench suite `{other}` (known: clustering, cmaes, mujoco, runtime, faults)"
        ),
    }
    log.write(opts.out)?;
    eprintln!("bench: wrote {}", opts.out.display());
    Ok(())
}

fn clustering_throughput(opts: &ClusteringBench, log: &mut BenchLog) -> anyhow::Result<()> {
    let config = RunConfig::load(opts.config, &[])?;
    let (proto, policy) = build_parts(&config)?;
    let means = crate::train::initial_means(&config, &policy)?;
    let refs: Vec<&[f32]> = means.iter().map(|p| p.as_slice()).collect();
    // Steps per wall second, and per CPU second of the worker threads (robust
    // on a shared machine: other processes' load does not count).
    let measure = |threads: usize| -> anyhow::Result<(f64, f64)> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        let start = Instant::now();
        let (steps, cpu_ns): (u64, u64) = pool.install(|| {
            use rayon::prelude::*;
            (0..threads)
                .into_par_iter()
                .map(|w| {
                    let cpu0 = thread_cpu_ns();
                    let mut slot = Slot::new(&proto, &policy);
                    let mut steps = 0;
                    let mut i = 0u64;
                    while start.elapsed().as_secs_f64() < opts.seconds {
                        let r = slot.run_episode(
                            &policy,
                            &refs,
                            &config.reward,
                            mix_seed(&[w as u64, i]),
                        );
                        steps += r.steps;
                        i += 1;
                    }
                    (steps, thread_cpu_ns().saturating_sub(cpu0))
                })
                .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1))
        });
        Ok((
            steps as f64 / start.elapsed().as_secs_f64(),
            steps as f64 / (cpu_ns.max(1) as f64 * 1e-9),
        ))
    };
    let (one, one_cpu) = measure(1)?;
    log.record(
        "clustering.fgnn.env_steps_per_second.1_thread",
        one,
        "steps/s",
    );
    log.record(
        "clustering.fgnn.env_steps_per_cpu_second",
        one_cpu,
        "steps/cpu-s",
    );
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (all, _) = measure(cores)?;
    log.record(
        &format!("clustering.fgnn.env_steps_per_second.{cores}_threads"),
        all,
        "steps/s",
    );
    log.record(
        "clustering.fgnn.speedup_vs_reference_per_core",
        one_cpu / 900.0,
        "x (per CPU second; reference: 900 steps/s/core)",
    );
    Ok(())
}

fn clustering_generations(opts: &ClusteringBench, log: &mut BenchLog) -> anyhow::Result<()> {
    let mut config = RunConfig::load(opts.config, &[])?;
    config.run.generations = Some(opts.generations);
    config.run.max_env_steps = None;
    let dir = tempfile::tempdir()?;
    let mut exp = Experiment::create(config, dir.path())?;
    let stop = AtomicBool::new(false);
    let mut recs = Vec::new();
    exp.run(&stop, |r| recs.push(r.clone()))?;
    let med = |f: &dyn Fn(&crate::metrics::GenerationRecord) -> f64| {
        crate::train::median(&mut recs.iter().map(f).collect::<Vec<f64>>())
    };
    let total = med(&|r| r.wall_seconds);
    log.record("clustering.fgnn.generation_seconds.median", total, "s");
    log.record(
        "clustering.fgnn.generation_seconds.ask",
        med(&|r| r.times.ask),
        "s",
    );
    log.record(
        "clustering.fgnn.generation_seconds.episodes",
        med(&|r| r.times.episodes),
        "s",
    );
    log.record(
        "clustering.fgnn.generation_seconds.tell",
        med(&|r| r.times.tell),
        "s",
    );
    log.record(
        "clustering.fgnn.generation_seconds.eval",
        med(&|r| r.times.eval),
        "s",
    );
    log.record(
        "clustering.fgnn.cmaes_share_of_generation",
        med(&|r| (r.times.ask + r.times.tell) / r.wall_seconds),
        "fraction",
    );
    log.record(
        "clustering.fgnn.generation_speedup_vs_reference",
        8.5 / total,
        "x (reference: 8-9 s/generation)",
    );
    Ok(())
}

fn cmaes_suite(opts: &ClusteringBench, log: &mut BenchLog) -> anyhow::Result<()> {
    for &n in &[2733usize, 5519, 12700] {
        for (model, tag) in [
            (CovarianceModel::Separable, "separable"),
            (CovarianceModel::Full, "full"),
        ] {
            let name = format!("cmaes.{tag}.n{n}.ask_tell_seconds");
            if model == CovarianceModel::Full && n > opts.full_max_dim {
                log.skipped(
                    &format!("{name}.median"),
                    "s",
                    &format!(
                        "full covariance above --full-max-dim {} (n² doubles per matrix: {:.1} GB)",
                        opts.full_max_dim,
                        (n * n * 8) as f64 / 1e9
                    ),
                );
                continue;
            }
            let gens = if model == CovarianceModel::Full {
                12
            } else {
                30
            };
            let cfg = CmaConfig {
                dim: n,
                population: 64,
                sigma0: 0.25,
                model,
                seed: 1,
            };
            let mut es = CmaEs::new(cfg, vec![0.1; n])?;
            let mut times = Vec::new();
            for _ in 0..gens {
                let t = Instant::now();
                let f: Vec<f64> = es
                    .ask()
                    .iter()
                    .map(|x| x.iter().map(|v| v * v).sum())
                    .collect();
                let t_ask = t.elapsed().as_secs_f64();
                // The objective is outside the clock.
                let t = Instant::now();
                es.tell(&f)?;
                times.push(t_ask + t.elapsed().as_secs_f64());
            }
            log.record(
                &format!("{name}.median"),
                crate::train::median(&mut times),
                "s",
            );
            log.record(&format!("{name}.worst"), *times.last().unwrap(), "s");
        }
    }
    Ok(())
}

/// CPU time of the calling thread in nanoseconds (Linux `/proc/thread-self/schedstat`;
/// 0 where unavailable, which makes per-CPU-second figures meaningless but harmless).
fn thread_cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(0)
}
