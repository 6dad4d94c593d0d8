//! The clustering and CMA-ES suites: FGNN graph clustering throughput per
//! CPU second, the per-stage split of whole generations, CMA-ES timings.

use std::sync::atomic::AtomicBool;
use std::time::Instant;

use fgrl_ipc::seeds::mix_seed;
use fgrl_trainer::cmaes::{CmaConfig, CmaEs, CovarianceModel};

use super::suite::{BenchLog, ClusteringBench};
use crate::config::RunConfig;
use crate::rollout::Slot;
use crate::train::{build_parts, Experiment};

/// `fgrl bench clustering`: environment steps of the episode loop at the
/// initial means, per wall second and per CPU second of its threads.
pub(crate) fn clustering_throughput(
    opts: &ClusteringBench,
    log: &mut BenchLog,
) -> anyhow::Result<()> {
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

/// Seconds per generation of a whole training run (ask, episodes, tell,
/// evaluation).
pub(crate) fn clustering_generations(
    opts: &ClusteringBench,
    log: &mut BenchLog,
) -> anyhow::Result<()> {
    let mut config = RunConfig::load(opts.config, &[])?;
    config.run.generations = Some(opts.generations);
    config.run.max_env_steps = None;
    let dir = tempfile::tempdir()?;
    let mut exp = Experiment::create(config, dir.path())?;
    let stop = AtomicBool::new(false);
    let mut recs = Vec::new();
    exp.run(&stop, |r| recs.push(r.clone()))?;
    let med = |f: &dyn Fn(&crate::metrics::GenerationRecord) -> f64| {
        crate::metrics::median(&mut recs.iter().map(f).collect::<Vec<f64>>())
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

/// `fgrl bench cmaes`: ask and tell times of separable and full CMA-ES at
/// the parameter counts of the paper's models.
pub(crate) fn cmaes_suite(opts: &ClusteringBench, log: &mut BenchLog) -> anyhow::Result<()> {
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
                crate::metrics::median(&mut times),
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
