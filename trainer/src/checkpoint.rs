//! Checkpoints: the whole trainer state plus the run's progress, written
//! atomically (temporary file, fsync, rename, fsync of the folder), so that a
//! crash at any instant leaves either the previous or the new checkpoint.
//!
//! [`Checkpointer`] is a small trait so that the storage strategy can be
//! swapped (a file in the run folder here; something else later).

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::population::TrainerState;

/// Version of the checkpoint layout; bumped on incompatible changes.
pub const CHECKPOINT_FORMAT: u32 = 1;

/// Errors of checkpoint storage.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// Reading or writing failed.
    #[error("checkpoint {path}: {cause}")]
    Io {
        /// The file.
        path: String,
        /// Why it failed.
        cause: std::io::Error,
    },
    /// The file is not a checkpoint this version understands.
    #[error("checkpoint {path}: {message}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// The best parameters found so far (chosen by the top level's evaluation return).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BestParams {
    /// Generation whose evaluated means these are.
    pub generation: u64,
    /// Evaluation return of each level.
    pub eval_returns: Vec<f64>,
    /// One parameter vector per level.
    pub params: Vec<Vec<f32>>,
}

/// Run progress kept beside the optimiser state.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunProgress {
    /// Environment steps so far (training and evaluation).
    pub env_steps: u64,
    /// Training environment steps so far (evaluation not counted). Absent
    /// from checkpoints written before it was kept: 0 there, and the
    /// runtime recounts it from the run's metrics on resume.
    #[serde(default)]
    pub train_env_steps: u64,
    /// Wall seconds spent in generations so far.
    pub wall_seconds: f64,
    /// Evaluation success rate of every generation so far (for the running mean).
    pub eval_success: Vec<f32>,
    /// Best top-level evaluation return so far.
    pub best_eval_return: Option<f64>,
}

/// Everything needed to continue a run exactly where it stopped.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Checkpoint {
    /// [`CHECKPOINT_FORMAT`] at writing.
    pub format: u32,
    /// Completed generations.
    pub generation: u64,
    /// Optimiser state, RNG streams included.
    pub trainer: TrainerState,
    /// Progress counters.
    pub progress: RunProgress,
}

/// A place where checkpoints are kept.
pub trait Checkpointer {
    /// Saves, replacing the previous checkpoint atomically.
    fn save(&self, checkpoint: &Checkpoint) -> Result<(), CheckpointError>;
    /// Loads the latest checkpoint, `None` if there is none.
    fn load(&self) -> Result<Option<Checkpoint>, CheckpointError>;
}

/// A MessagePack file (compact: full-covariance states can be large).
#[derive(Clone, Debug)]
pub struct FileCheckpointer {
    path: PathBuf,
}

impl FileCheckpointer {
    /// Checkpoints at `path`.
    pub fn new(path: impl Into<PathBuf>) -> Self {
        FileCheckpointer { path: path.into() }
    }
    /// The file path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Checkpointer for FileCheckpointer {
    fn save(&self, checkpoint: &Checkpoint) -> Result<(), CheckpointError> {
        let bytes = rmp_serde::to_vec_named(checkpoint).map_err(|e| CheckpointError::Format {
            path: self.path.display().to_string(),
            message: e.to_string(),
        })?;
        write_atomic(&self.path, &bytes)
    }

    fn load(&self) -> Result<Option<Checkpoint>, CheckpointError> {
        let bytes = match std::fs::read(&self.path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(cause) => {
                return Err(CheckpointError::Io {
                    path: self.path.display().to_string(),
                    cause,
                })
            }
        };
        let ck: Checkpoint =
            rmp_serde::from_slice(&bytes).map_err(|e| CheckpointError::Format {
                path: self.path.display().to_string(),
                message: format!("not a readable checkpoint ({e})"),
            })?;
        if ck.format != CHECKPOINT_FORMAT {
            return Err(CheckpointError::Format {
                path: self.path.display().to_string(),
                message: format!(
                    "format {} but this fgrl reads format {CHECKPOINT_FORMAT}",
                    ck.format
                ),
            });
        }
        Ok(Some(ck))
    }
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, fsync,
/// rename over the target, fsync of the folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let io = |cause| CheckpointError::Io {
        path: path.display().to_string(),
        cause,
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "checkpoint".into());
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp).map_err(io)?;
        f.write_all(bytes).map_err(io)?;
        f.sync_all().map_err(io)?;
    }
    std::fs::rename(&tmp, path).map_err(io)?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::population::{OptimizerConfig, PopulationTrainer};

    #[test]
    fn save_load_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let c = FileCheckpointer::new(dir.path().join("checkpoint.msgpack"));
        assert!(c.load().unwrap().is_none());
        let t = PopulationTrainer::new(OptimizerConfig::default(), vec![10, 4], 3).unwrap();
        let ck = Checkpoint {
            format: CHECKPOINT_FORMAT,
            generation: 0,
            trainer: t.state(),
            progress: RunProgress {
                env_steps: 42,
                ..Default::default()
            },
        };
        c.save(&ck).unwrap();
        let back = c.load().unwrap().unwrap();
        assert_eq!(back.progress.env_steps, 42);
        let t2 = PopulationTrainer::from_state(back.trainer, &[10, 4]).unwrap();
        assert_eq!(t2.means(), t.means());
        // No temporary file is left behind.
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1);
        std::fs::write(c.path(), b"garbage").unwrap();
        let msg = c.load().unwrap_err().to_string();
        assert!(
            msg.contains("checkpoint.msgpack") && msg.contains("not a readable"),
            "{msg}"
        );
    }
}
