//! The in-process training loop: ask → episodes (parallel over cores) → tell
//! → evaluation of the means, one generation at a time, with a run folder.
//! A generation's evaluation runs in one batch with the next generation's
//! training episodes (the figures stay those of the one-at-a-time order:
//! every episode's seed is a function of its generation and job).
//!
//! A run folder holds `config.toml` (the resolved config), `metrics.csv` (one
//! row per generation), `checkpoint.msgpack` (the whole optimiser and RNG
//! state, written atomically), `best.json` (the best means so far, chosen by
//! the top level's evaluation return) and `run.json` (status).
//!
//! Modules: [`experiment`] (the loop), [`batch`] (episode batches and their
//! runners, the in-process pool among them), [`evaluation`] (summaries,
//! `fgrl eval`), [`folder`] (the run folder's files) and [`error`].
//! This module must not know how episodes run elsewhere: the multi-process
//! runtime plugs in through [`EpisodeRunner`].

pub mod batch;
pub mod error;
pub mod evaluation;
pub mod experiment;
pub mod folder;

pub use crate::rollout::build_parts;
pub use batch::{check_finite, BatchPhase, EpisodeBatch, EpisodeRunner, PoolRunner};
pub use error::TrainError;
pub use evaluation::{eval_run, evaluate, summarize, EvalSummary};
pub use experiment::{initial_means, Experiment, NewLimits};
pub use folder::{
    files, load_best, load_best_for, mark_failed_start, run_folder_config, RunStatus,
};
