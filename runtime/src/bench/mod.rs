//! `fgrl bench SUITE`: throughput and latency figures as JSON lines,
//! `{"bench": NAME, "value": X, "unit": U}`, printed and appended to a file.
//! Figures that matter are ratios measured in one run (the machines are shared).
//!
//! * [`suite`]: the options and the log every suite gets;
//! * [`clustering`]: graph clustering throughput and generations, CMA-ES;
//! * [`mujoco`]: raw physics vs env vs training, per agent;
//! * [`runtime`]: raw ping-pong vs runtime round trip, launch vs train;
//! * [`faults`]: detection and recovery times of killed processes;
//! * [`cluster`]: trainer and two local worker hosts vs one `fgrl launch`;
//! * [`chaos`]: a run soaked in random kills, stops and bad values, against
//!   the same run undisturbed.

pub mod chaos;
pub mod cluster;
pub mod clustering;
pub mod faults;
pub mod mujoco;
pub mod runtime;
pub mod suite;

use suite::{BenchLog, ClusteringBench};

/// Runs a suite by name.
pub fn run_suite(name: &str, opts: &ClusteringBench) -> anyhow::Result<()> {
    let mut log = BenchLog::new();
    match name {
        "clustering" => {
            clustering::clustering_throughput(opts, &mut log)?;
            clustering::clustering_generations(opts, &mut log)?;
            clustering::cmaes_suite(opts, &mut log)?;
        }
        "cmaes" => clustering::cmaes_suite(opts, &mut log)?,
        "mujoco" => mujoco::mujoco_suite(opts, &mut log)?,
        "runtime" => runtime::runtime_suite(opts, &mut log)?,
        "faults" => faults::faults_suite(opts, &mut log)?,
        "cluster" => cluster::cluster_suite(opts, &mut log)?,
        "chaos" => {
            let r = chaos::chaos_suite(opts, &mut log);
            // The figures so far are written even when the soak failed.
            log.write(opts.out)?;
            r?
        }
        other => anyhow::bail!(
            "unknown bench suite `{other}` (known: clustering, cmaes, mujoco, runtime, faults, chaos, cluster)"
        ),
    }
    log.write(opts.out)?;
    eprintln!("bench: wrote {}", opts.out.display());
    Ok(())
}
