//! What can go wrong in a training run ([`TrainError`]).

use std::path::{Path, PathBuf};

use crate::rollout::SetupError;

/// Errors of a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Building the parts failed.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// The optimiser failed.
    #[error(transparent)]
    Trainer(#[from] fgrl_trainer::TrainerError),
    /// Checkpoint storage failed.
    #[error(transparent)]
    Checkpoint(#[from] fgrl_trainer::checkpoint::CheckpointError),
    /// The config could not be read.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// A folder given as a run folder holds no run.
    #[error("{} is not a run folder (no config.toml); run folders are made by `fgrl train` and `fgrl launch`", .0.display())]
    NotARunFolder(PathBuf),
    /// Run-folder IO failed.
    #[error("{path}: {message}")]
    RunDir {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// An episode returned a NaN or infinite return; nothing was told to
    /// the optimisers (a restart would replay the same episode).
    #[error("generation {generation}: the {phase} episode {episode} of parameter set {set} returned {value} at level {level}; a non-finite return cannot be ranked, so the run was stopped before the update (its checkpoint, of the last generation completed, is intact); look for a NaN or infinite reward or observation in the environment")]
    NonFinite {
        /// The generation.
        generation: u64,
        /// Training or evaluation.
        phase: &'static str,
        /// The parameter set.
        set: usize,
        /// The episode.
        episode: usize,
        /// The hierarchy level.
        level: usize,
        /// The value.
        value: f64,
    },
    /// The episode runner stopped on a termination signal.
    #[error("stopped by a signal")]
    Interrupted,
    /// The episode runner (another process) failed.
    #[error("episode runner: {0}")]
    Runner(String),
}

impl TrainError {
    /// True when running the same again cannot help: the config, the set-up
    /// or the run folder is wrong, or the episodes or the optimiser produced
    /// a value that a replay would produce again.
    pub(crate) fn is_fatal(&self) -> bool {
        matches!(
            self,
            TrainError::Setup(_)
                | TrainError::Config(_)
                | TrainError::NotARunFolder(_)
                | TrainError::NonFinite { .. }
                | TrainError::Trainer(_)
        )
    }
}

/// A run-folder error naming the file or folder.
pub(crate) fn run_dir_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::RunDir {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}
