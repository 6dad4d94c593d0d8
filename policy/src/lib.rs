//! # fgrl-policy: hierarchies and models
//!
//! Owns the hierarchy graphs ([`hierarchy`]), the models FGNN, FDS, GNN, DS
//! and MLP ([`model`]) and the per-level reward shaping ([`reward`]).
//! A [`model::Policy`] maps a batch of per-node observations to a batch of
//! per-node actions given one flat parameter vector per hierarchy level; its
//! per-slot [`model::PolicyState`] holds goals and scratch, so a forward pass
//! allocates nothing.
//!
//! This crate must not step environments or run optimisers: parameters come
//! in, actions and intrinsic rewards go out.

#[macro_use]
mod simd;

pub mod fastmath;
pub mod hierarchy;
pub mod model;
pub mod nn;
pub mod reward;

pub use hierarchy::{Hierarchy, HierarchyError, HierarchyLevel};
pub use model::{Aggregation, GoalActivation, ModelConfig, ModelKind, Policy, PolicyState};
pub use reward::{change_alignment, IntrinsicKind, LevelReturns, RewardConfig};

/// Errors of policy construction and use.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A model setting is invalid.
    #[error("config field `{field}`: {message}")]
    Config {
        /// The config field.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// The hierarchy is invalid.
    #[error(transparent)]
    Hierarchy(#[from] HierarchyError),
    /// Parameter vectors do not fit the model.
    #[error("parameters: {0}")]
    Params(String),
}
