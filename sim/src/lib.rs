//! # fgrl-sim: environments
//!
//! Owns the environment interface ([`Env`]) and the environments themselves:
//! the synthetic graph clustering task ([`clustering`], with its MinCut
//! reward and the NMI and success [`metrics`]) and, with the cargo feature
//! `mujoco`, the modular MuJoCo agents of the SMP benchmark (`mujoco`:
//! per-limb observations and actions on Humanoid-2D-9, Walker-7, Hopper-5
//! and HalfCheetah-7, from the project's own model files). An environment
//! exposes its agent graph (nodes, undirected edges, static node features),
//! writes one f32 observation row per node, takes one action row per node and
//! returns the extrinsic reward with terminated / truncated flags.
//!
//! This crate must not know about policies, hierarchies or optimisers: data
//! enters as a flat batch of per-node actions and leaves as a flat batch of
//! per-node observations plus a [`StepOutcome`]. That message shape is what
//! the multi-process runtime sends over shared memory.

pub mod clustering;
pub mod metrics;
#[cfg(feature = "mujoco")]
pub mod mujoco;

use serde::{Deserialize, Serialize};

/// The agent graph of an environment: one node per limb / graph node.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentGraph {
    /// Human-readable node names (body names in MuJoCo, `n0..` in clustering).
    pub node_names: Vec<String>,
    /// Undirected edges `(i, j)` with `i != j`, each listed once.
    pub edges: Vec<(usize, usize)>,
    /// Static per-node features, `num_nodes × feature_dim`, row-major.
    pub node_features: Vec<f32>,
    /// Width of one row of `node_features`.
    pub feature_dim: usize,
}

impl AgentGraph {
    /// Number of nodes.
    pub fn num_nodes(&self) -> usize {
        self.node_names.len()
    }
}

/// What the actions of one node are.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ActionSpace {
    /// One choice among `n`; the action row holds the chosen index as f32.
    Discrete {
        /// Number of choices.
        n: usize,
    },
    /// `dim` continuous values in [-1, 1].
    Continuous {
        /// Values per node.
        dim: usize,
    },
}

impl ActionSpace {
    /// Width of one node's action row.
    pub fn row_width(&self) -> usize {
        match *self {
            ActionSpace::Discrete { .. } => 1,
            ActionSpace::Continuous { dim } => dim,
        }
    }
    /// Number of policy outputs per node (logits for discrete actions).
    pub fn policy_outputs(&self) -> usize {
        match *self {
            ActionSpace::Discrete { n } => n,
            ActionSpace::Continuous { dim } => dim,
        }
    }
}

/// Static description of an environment, fixed for a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Environment name, for logs and errors.
    pub name: String,
    /// The agent graph.
    pub graph: AgentGraph,
    /// Width of one node's observation row.
    pub obs_dim: usize,
    /// The first `state_dim` entries of an observation row are the node's
    /// *state* `s_i`: what worker goals are compared against (the one-hot
    /// label in clustering, the 19 limb values in MuJoCo). The remaining
    /// entries are time and static features.
    pub state_dim: usize,
    /// Per-node actions.
    pub action_space: ActionSpace,
    /// Episode length limit `T`.
    pub max_steps: usize,
}

impl EnvSpec {
    /// Number of nodes.
    pub fn num_nodes(&self) -> usize {
        self.graph.num_nodes()
    }
    /// Length of a whole observation batch for one environment.
    pub fn obs_len(&self) -> usize {
        self.num_nodes() * self.obs_dim
    }
    /// Length of a whole action batch for one environment.
    pub fn action_len(&self) -> usize {
        self.num_nodes() * self.action_space.row_width()
    }
}

/// The result of one environment step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepOutcome {
    /// Extrinsic reward of this step.
    pub reward: f32,
    /// The episode ended by the task's own rule (solved, fell over).
    pub terminated: bool,
    /// The episode ended by the step limit.
    pub truncated: bool,
}

impl StepOutcome {
    /// True when the episode is over, for either reason.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// Task-specific figures of a finished episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    /// 1.0 when the task was solved, else 0.0 (`None` where the task has no notion of success).
    pub success: Option<f32>,
    /// Normalised mutual information of the final labels against the ground truth.
    pub nmi: Option<f32>,
}

/// One environment instance (one slot). Implementations must be deterministic
/// given the seed passed to [`Env::reset`].
pub trait Env: Send {
    /// The static description.
    fn spec(&self) -> &EnvSpec;
    /// Starts an episode from `seed` and writes the first observation batch
    /// (`spec().obs_len()` values).
    fn reset(&mut self, seed: u64, obs: &mut [f32]);
    /// Applies one action batch (`spec().action_len()` values) and writes the
    /// next observation batch.
    fn step(&mut self, actions: &[f32], obs: &mut [f32]) -> StepOutcome;
    /// Figures of the current (usually just finished) episode.
    fn episode_stats(&self) -> EpisodeStats;
    /// The simulator state for analysis and replay (MuJoCo: `qpos`), if the
    /// environment has one beyond its observations; `None` by default.
    fn physics_state(&self) -> Option<Vec<f64>> {
        None
    }
}

/// Errors of environment construction.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A model or graph file does not exist (`what` says which kind).
    #[error("{what} {path} does not exist")]
    Missing {
        /// What is missing.
        what: &'static str,
        /// The file.
        path: String,
    },
    /// A graph file could not be read or written.
    #[error("cannot access graph file {path}: {cause}")]
    GraphIo {
        /// The file.
        path: String,
        /// Why it failed.
        cause: std::io::Error,
    },
    /// A graph file is not valid.
    #[error("graph file {path}: {message}")]
    GraphFormat {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// A MuJoCo model file is not valid (MuJoCo rejects it, or it does not
    /// have the modular layout).
    #[error("MuJoCo model file {path}: {message}")]
    ModelFormat {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// A parameter is out of its allowed range.
    #[error("environment parameter `{field}`: {message}")]
    BadParameter {
        /// The config field.
        field: String,
        /// What is wrong.
        message: String,
    },
}
