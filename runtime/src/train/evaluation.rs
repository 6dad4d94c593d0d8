//! Evaluation of parameter sets: the summary of a set of episodes
//! ([`EvalSummary`]: mean returns, success, NMI) and the re-evaluation of a
//! run folder's best parameters (`fgrl eval`).

use std::path::Path;

use serde::{Deserialize, Serialize};

use fgrl_policy::Policy;
use fgrl_trainer::BestParams;

use crate::config::RunConfig;
use crate::metrics::median_sorted;
use crate::rollout::{EnvPrototype, EpisodeResult};
use fgrl_ipc::seeds::mix_seed;

use super::batch::{run_episodes, thread_pool};
use super::error::TrainError;
use super::folder::{load_best_for, run_folder_config};
use crate::rollout::build_parts;

/// Summary of an evaluation of one parameter set.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Mean return of each level.
    pub returns: Vec<f64>,
    /// Fraction of episodes solved (NaN where the task has no success notion).
    pub success: f64,
    /// Median NMI (NaN where not applicable).
    pub nmi_median: f64,
    /// Mean NMI (NaN where not applicable).
    pub nmi_mean: f64,
    /// Environment steps taken.
    pub steps: u64,
    /// Episodes run.
    pub episodes: usize,
}

/// Evaluates one parameter set on the given episode seeds, in parallel.
pub fn evaluate(
    pool: &rayon::ThreadPool,
    proto: &EnvPrototype,
    policy: &Policy,
    config: &RunConfig,
    params: &[Vec<f32>],
    seeds: &[u64],
) -> EvalSummary {
    let jobs: Vec<(&[Vec<f32>], u64)> = seeds.iter().map(|&s| (params, s)).collect();
    summarize(&run_episodes(pool, proto, policy, &config.reward, &jobs))
}

/// Means, success rate and NMI median of a set of episodes.
pub fn summarize(results: &[EpisodeResult]) -> EvalSummary {
    let n = results.len().max(1) as f64;
    let levels = results.first().map_or(0, |r| r.returns.len());
    let returns = (0..levels)
        .map(|l| results.iter().map(|r| r.returns[l]).sum::<f64>() / n)
        .collect();
    let succ: Vec<f64> = results
        .iter()
        .filter_map(|r| r.stats.success.map(f64::from))
        .collect();
    let mut nmis: Vec<f64> = results
        .iter()
        .filter_map(|r| r.stats.nmi.map(f64::from))
        .collect();
    nmis.sort_by(f64::total_cmp);
    EvalSummary {
        returns,
        success: if succ.is_empty() {
            f64::NAN
        } else {
            mean(&succ)
        },
        nmi_median: median_sorted(&nmis),
        nmi_mean: if nmis.is_empty() {
            f64::NAN
        } else {
            mean(&nmis)
        },
        steps: results.iter().map(|r| r.steps).sum(),
        episodes: results.len(),
    }
}

pub(crate) fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len().max(1) as f64
}

/// Re-evaluates the best parameters of a run folder.
pub fn eval_run(
    run_dir: &Path,
    episodes: usize,
    seed: u64,
) -> Result<(BestParams, EvalSummary), TrainError> {
    let config = RunConfig::load(&run_folder_config(run_dir)?, &[])?;
    let (proto, policy) = build_parts(&config)?;
    let best = load_best_for(run_dir, &policy)?;
    let pool = thread_pool(config.run.threads)?;
    let seeds: Vec<u64> = (0..episodes as u64)
        .map(|i| mix_seed(&[seed, 3, i]))
        .collect();
    let summary = evaluate(&pool, &proto, &policy, &config, &best.params, &seeds);
    Ok((best, summary))
}
