//! SMP's modular MuJoCo locomotion environments (feature `mujoco`).
//!
//! One graph node per body after the world body, in MuJoCo's body order
//! (torso first); edges follow the body tree. Needs MuJoCo 3.17: run
//! `scripts/setup-mujoco.sh` once (see `.cargo/config.toml`).
//!
//! # Observation row (20 values per node)
//! The 19-value limb state of SMP, then one static feature:
//!
//! | cols | value |
//! |---|---|
//! | 0..3 | body position; x minus the torso's x |
//! | 3..6 | linear velocity of the body origin, clipped to ±10 (times `velocity_scale`, default 1) |
//! | 6..9 | angular velocity (times `velocity_scale`) |
//! | 9..12 | orientation as an exponential map |
//! | 12..16 | limb-type one-hot ([`Agent::limb_type`]) |
//! | 16 | joint angle, `(deg(q) − lo)/(hi − lo)`; 0 for the torso |
//! | 17..19 | joint range, `((180 + lo)/360, (180 + hi)/360)`; 0 for the torso |
//! | 19 | graph distance from the torso (also `AgentGraph::node_features`) |
//!
//! Kinematic values are read from `mjData` as the last `mj_step` leaves them
//! (body poses of that step's last kinematics pass, velocities as the body
//! Jacobian of that pass times the current `qvel`), which is what mujoco-py's
//! `get_body_xpos` / `get_body_xvelp` / `get_body_xvelr` return in the
//! reference. SMP's x quirk (absolute x for non-torso limbs) is not kept.
//!
//! # Step
//! One action per node (`Continuous { dim: 1 }`), written to the actuator of
//! that node's joint (the torso's is discarded; MuJoCo clamps to the control
//! range), then `frame_skip` physics steps. Reward
//! `(x_after − x_before)/dt + alive − w·Σa²` with `x = qpos[0]`,
//! `dt = frame_skip·timestep`, `Σa²` over the actuated nodes' actions as
//! given: alive 1, w = 0.001 (walker, humanoid, hoppers); alive 0, w = 0.1
//! (cheetah). Termination per [`Agent`] on `qpos[1]` (height) and `qpos[2]`
//! (angle): walker `0.8 < h < 2`, humanoid `0.4 < h < 2.1`, both with
//! `|angle| < 1`; hoppers: finite state, `|[qpos, qvel][2..]| < 100`,
//! `h > 0.95` (hopper_5) / `h > 0.45` (hopper_3), `|angle| < 1`; cheetah
//! never. Truncated after `max_steps` steps (not when terminated).
//!
//! # Reset
//! `mj_resetData`, then `qpos = qpos0 + U(±0.005)`, `qvel = U(±0.005)`
//! (cheetah: `U(±0.1)` and `0.1·N(0, 1)`), drawn from
//! `ChaCha8Rng::seed_from_u64(seed)`, then `mj_forward`.

mod agent;
mod env;
pub mod kinematics;

pub use agent::Agent;
pub use env::ModularMujocoEnv;
/// The bindings this module is built on, for direct access to model and data.
pub use mujoco_rs;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Per-limb state width (`EnvSpec::state_dim`).
pub const LIMB_STATE_DIM: usize = 19;
/// Column of the joint angle (normalised to its range) in a limb state row.
pub const JOINT_ANGLE_COL: usize = 16;
/// Observation row width: the limb state plus the graph distance.
pub const OBS_DIM: usize = LIMB_STATE_DIM + 1;
/// Default physics steps per environment step.
pub const DEFAULT_FRAME_SKIP: usize = 4;
/// Default episode length.
pub const DEFAULT_MAX_STEPS: usize = 1000;
/// Folder of the model files, relative to the workspace root.
pub const MORPHOLOGY_DIR: &str = "configs/morphologies";

fn default_frame_skip() -> usize {
    DEFAULT_FRAME_SKIP
}

fn default_max_steps() -> usize {
    DEFAULT_MAX_STEPS
}

/// Configuration of a [`ModularMujocoEnv`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MujocoConfig {
    /// The morphology; picks the reward, termination, limb-type and noise rules.
    pub agent: Agent,
    /// Model file; default `configs/morphologies/<agent name>.xml`, looked up
    /// in the current directory and its ancestors, then in this workspace.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_file: Option<PathBuf>,
    /// Physics steps per environment step.
    #[serde(default = "default_frame_skip")]
    pub frame_skip: usize,
    /// Episode length limit.
    #[serde(default = "default_max_steps")]
    pub max_steps: usize,
    /// Factor on the linear (after its ±10 clip) and angular velocity
    /// columns of the observation. SMP's rows (1, the default) mix positions
    /// of order 1 with velocities of order 10, so a network's first layer
    /// and the intrinsic reward's state change are dominated by velocities;
    /// 0.1 brings them to the positions' scale.
    #[serde(default = "unit_scale", skip_serializing_if = "is_unit")]
    pub velocity_scale: f64,
}

fn unit_scale() -> f64 {
    1.0
}

fn is_unit(x: &f64) -> bool {
    *x == 1.0
}

impl MujocoConfig {
    /// The default configuration of `agent`.
    pub fn new(agent: Agent) -> Self {
        MujocoConfig {
            agent,
            model_file: None,
            frame_skip: DEFAULT_FRAME_SKIP,
            max_steps: DEFAULT_MAX_STEPS,
            velocity_scale: 1.0,
        }
    }

    /// The model file this configuration loads (see [`MujocoConfig::model_file`]).
    pub fn resolve_model_file(&self) -> Option<PathBuf> {
        if let Some(path) = &self.model_file {
            return Some(path.clone());
        }
        let rel = std::path::Path::new(MORPHOLOGY_DIR).join(format!("{}.xml", self.agent.name()));
        let cwd = std::env::current_dir().ok();
        let workspace = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        cwd.iter()
            .flat_map(|d| d.ancestors())
            .map(|d| d.join(&rel))
            .chain(std::iter::once(workspace.join(&rel)))
            .find(|p| p.is_file())
    }
}
