//! The run folder's files: their names, `run.json` ([`RunStatus`]) and
//! `best.json`. Everything here is written atomically (a crash leaves the
//! previous version, never half a file).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use fgrl_policy::Policy;
use fgrl_trainer::checkpoint::write_atomic;
use fgrl_trainer::BestParams;

use super::error::{run_dir_err, TrainError};

/// File names inside a run folder.
pub mod files {
    /// Resolved config.
    pub(crate) const CONFIG: &str = "config.toml";
    /// Per-generation metrics.
    pub const METRICS: &str = "metrics.csv";
    /// Latest checkpoint.
    pub const CHECKPOINT: &str = "checkpoint.msgpack";
    /// Best parameters.
    pub const BEST: &str = "best.json";
    /// Run status.
    pub const STATUS: &str = "run.json";
}

/// The config file of a run folder, after checking that the folder holds a
/// run ([`TrainError::NotARunFolder`] otherwise).
pub fn run_folder_config(run_dir: &Path) -> Result<PathBuf, TrainError> {
    let path = run_dir.join(files::CONFIG);
    if path.is_file() {
        Ok(path)
    } else {
        Err(TrainError::NotARunFolder(run_dir.to_path_buf()))
    }
}

/// `run.json`: what state the run is in.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunStatus {
    /// fgrl version that wrote it.
    pub fgrl_version: String,
    /// `running`, `finished` or `interrupted`.
    pub status: String,
    /// Completed generations.
    pub generations_done: u64,
    /// Generations the run aims for (absent when only the step budget bounds it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub generations_target: Option<u64>,
    /// Environment steps taken so far (training and evaluation).
    #[serde(default)]
    pub env_steps_done: u64,
    /// Of them, training steps (absent from run folders written before
    /// they were counted).
    #[serde(default)]
    pub train_env_steps_done: u64,
    /// The run's environment-step budget, if it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_env_steps: Option<u64>,
    /// The run's training-step budget, if it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_train_env_steps: Option<u64>,
    /// With `failed`: why the run stopped before its first checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// Marks a launched run folder that failed before the trainer wrote its
/// first checkpoint (a set-up error, a process that could not start):
/// `run.json` with status `failed` and the error, so the folder says why.
/// A folder with a checkpoint keeps its own `run.json` (it can be resumed).
pub fn mark_failed_start(run_dir: &Path, error: &str) -> Result<(), TrainError> {
    if !run_dir.is_dir() || run_dir.join(files::CHECKPOINT).exists() {
        return Ok(());
    }
    let s = RunStatus {
        fgrl_version: env!("CARGO_PKG_VERSION").into(),
        status: "failed".into(),
        generations_done: 0,
        generations_target: None,
        env_steps_done: 0,
        train_env_steps_done: 0,
        max_env_steps: None,
        max_train_env_steps: None,
        error: Some(error.to_string()),
    };
    write_atomic(
        &run_dir.join(files::STATUS),
        &serde_json::to_vec_pretty(&s).expect("status serialises"),
    )?;
    Ok(())
}

/// Loads `best.json` of a run folder.
pub fn load_best(run_dir: &Path) -> Result<BestParams, TrainError> {
    let path = run_dir.join(files::BEST);
    let bytes = std::fs::read(&path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            run_dir_err(
                run_dir,
                "has no best.json yet: the run has not finished a generation",
            )
        } else {
            run_dir_err(&path, e)
        }
    })?;
    serde_json::from_slice(&bytes).map_err(|e| run_dir_err(&path, format!("malformed ({e})")))
}

/// Loads `best.json` of a run folder and checks its blocks fit `policy`
/// (the policy its config builds): a best file of another model is an error
/// naming the file.
pub fn load_best_for(run_dir: &Path, policy: &Policy) -> Result<BestParams, TrainError> {
    let best = load_best(run_dir)?;
    let refs: Vec<&[f32]> = best.params.iter().map(|p| p.as_slice()).collect();
    policy
        .check_params(&refs)
        .map_err(|e| run_dir_err(&run_dir.join(files::BEST), e))?;
    Ok(best)
}

/// Writes `run.json`.
pub(crate) fn write_status(run_dir: &Path, status: &RunStatus) -> Result<(), TrainError> {
    write_atomic(
        &run_dir.join(files::STATUS),
        &serde_json::to_vec_pretty(status).expect("status serialises"),
    )?;
    Ok(())
}
