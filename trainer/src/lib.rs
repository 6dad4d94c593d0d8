//! # fgrl-trainer: optimisers, fitness and checkpoints
//!
//! Owns CMA-ES ([`cmaes`]: separable and full covariance, ask/tell, exact
//! serialisable state), the per-level population trainer that turns
//! per-candidate, per-level returns into fitness ([`population`]), and
//! checkpoint storage ([`checkpoint`]).
//!
//! This crate must not know about environments or models: parameter vectors
//! go out, returns come in.

pub mod checkpoint;
pub mod cmaes;
pub mod population;
pub mod recipe;

pub use checkpoint::{BestParams, Checkpoint, Checkpointer, FileCheckpointer, RunProgress};
pub use population::{
    Covariance, Generation, InitialMean, OptimizationMode, OptimizerConfig, PopulationTrainer,
    TrainerError, TrainerState,
};
pub use recipe::{CandidateRebuild, SamplingRecipe};
