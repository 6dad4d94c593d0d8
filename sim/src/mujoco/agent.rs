//! Per-agent rules of SMP's modular environments: limb types, reward,
//! termination and reset noise.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// One of SMP's morphologies. Serialised as the model name
/// (`"walker_7_main"`, …); the variant name in snake case is an alias.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Agent {
    /// Walker with two three-segment legs (7 bodies, 6 actuators).
    #[serde(rename = "walker_7_main", alias = "walker7")]
    Walker7,
    /// Planar humanoid with legs and arms (9 bodies, 8 actuators).
    #[serde(rename = "humanoid_2d_9_full", alias = "humanoid2d9")]
    Humanoid2d9,
    /// Half-cheetah (7 bodies, 6 actuators).
    #[serde(rename = "cheetah_7_full", alias = "cheetah7")]
    Cheetah7,
    /// Hopper with a four-segment leg (5 bodies, 4 actuators); the paper's Hopper.
    #[serde(rename = "hopper_5", alias = "hopper5")]
    Hopper5,
    /// Hopper with thigh and foot only (3 bodies, 2 actuators).
    #[serde(rename = "hopper_3", alias = "hopper3")]
    Hopper3,
}

/// When an episode ends by the task's own rule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Termination {
    /// Ends unless `lo < qpos[1] < hi` and `-1 < qpos[2] < 1`.
    HeightAngle { lo: f64, hi: f64 },
    /// Ends unless every qpos/qvel is finite, `|s[2..]| < 100` for
    /// `s = [qpos, qvel]`, `qpos[1] > min_height` and `|qpos[2]| < 1`.
    Hopper { min_height: f64 },
    /// Never ends.
    Never,
}

impl Termination {
    /// True when the state ends the episode.
    pub(crate) fn terminated(&self, qpos: &[f64], qvel: &[f64]) -> bool {
        let (height, angle) = (qpos[1], qpos[2]);
        match *self {
            // Written as in the reference (`not (...)`) so NaN terminates.
            Termination::HeightAngle { lo, hi } => {
                !(height > lo && height < hi && angle > -1.0 && angle < 1.0)
            }
            Termination::Hopper { min_height } => {
                let finite = qpos.iter().chain(qvel).all(|v| v.is_finite());
                let bounded = qpos[2..].iter().chain(qvel).all(|v| v.abs() < 100.0);
                !(finite && bounded && height > min_height && angle.abs() < 1.0)
            }
            Termination::Never => false,
        }
    }
}

/// Noise added to the initial state at reset.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum ResetNoise {
    /// Uniform in `[-scale, scale)` on every qpos and qvel entry.
    Uniform { scale: f64 },
    /// Cheetah: uniform ±0.1 on qpos, `0.1·N(0, 1)` on qvel.
    Cheetah,
}

impl ResetNoise {
    /// Writes `qpos0 + noise` into `qpos` (drawn before [`ResetNoise::draw_qvel`]).
    pub(crate) fn perturb_qpos(&self, rng: &mut ChaCha8Rng, qpos0: &[f64], qpos: &mut [f64]) {
        let scale = match *self {
            ResetNoise::Uniform { scale } => scale,
            ResetNoise::Cheetah => 0.1,
        };
        for (q, &q0) in qpos.iter_mut().zip(qpos0) {
            *q = q0 + uniform(rng, scale);
        }
    }

    /// Writes the velocity noise into `qvel` (the initial qvel is zero).
    pub(crate) fn draw_qvel(&self, rng: &mut ChaCha8Rng, qvel: &mut [f64]) {
        match *self {
            ResetNoise::Uniform { scale } => qvel.iter_mut().for_each(|v| *v = uniform(rng, scale)),
            ResetNoise::Cheetah => qvel
                .iter_mut()
                .for_each(|v| *v = 0.1 * standard_normal(rng)),
        }
    }
}

/// Uniform in `[-scale, scale)`, as `low + (high - low) · U[0, 1)`.
fn uniform(rng: &mut ChaCha8Rng, scale: f64) -> f64 {
    -scale + 2.0 * scale * rng.random::<f64>()
}

/// One N(0, 1) draw (Box–Muller, two uniforms per draw).
fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1 = 1.0 - rng.random::<f64>(); // (0, 1]: ln is finite
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

impl Agent {
    /// All agents.
    pub const ALL: [Agent; 5] = [
        Agent::Walker7,
        Agent::Humanoid2d9,
        Agent::Cheetah7,
        Agent::Hopper5,
        Agent::Hopper3,
    ];

    /// Model name, also the file stem under `configs/morphologies/`.
    pub fn name(self) -> &'static str {
        match self {
            Agent::Walker7 => "walker_7_main",
            Agent::Humanoid2d9 => "humanoid_2d_9_full",
            Agent::Cheetah7 => "cheetah_7_full",
            Agent::Hopper5 => "hopper_5",
            Agent::Hopper3 => "hopper_3",
        }
    }

    /// Limb-type one-hot of a body, by SMP's per-agent name rule (index of
    /// the hot entry; `None` = all zeros). Humanoid: SMP tests the *body*
    /// names for "hip"/"knee"/"shoulder"/"elbow", which none of
    /// humanoid_2d_9_full's bodies contain, so all its limbs (torso
    /// included) get zeros; kept as in the reference.
    pub fn limb_type(self, body_name: &str) -> Option<usize> {
        let rules: &[&str] = match self {
            Agent::Walker7 => &["1", "2", "3"],
            Agent::Hopper5 | Agent::Hopper3 => &["thigh", "leg", "foot"],
            Agent::Cheetah7 => &["thigh", "shin", "foot"],
            Agent::Humanoid2d9 => {
                return ["hip", "knee", "shoulder", "elbow"]
                    .iter()
                    .position(|k| body_name.contains(k));
            }
        };
        if body_name == "torso" {
            return Some(0);
        }
        rules
            .iter()
            .position(|k| body_name.contains(k))
            .map(|i| i + 1)
    }

    /// Alive bonus per step.
    pub fn alive_bonus(self) -> f64 {
        match self {
            Agent::Cheetah7 => 0.0,
            _ => 1.0,
        }
    }

    /// Weight of `Σ a²` in the reward.
    pub fn ctrl_cost_weight(self) -> f64 {
        match self {
            Agent::Cheetah7 => 0.1,
            _ => 1e-3,
        }
    }

    /// Whether the state `(qpos, qvel)` ends an episode by this agent's rule
    /// (what [`ModularMujocoEnv`](super::ModularMujocoEnv) checks after a step).
    pub fn is_terminal_state(self, qpos: &[f64], qvel: &[f64]) -> bool {
        self.termination().terminated(qpos, qvel)
    }

    pub(crate) fn termination(self) -> Termination {
        match self {
            Agent::Walker7 => Termination::HeightAngle { lo: 0.8, hi: 2.0 },
            Agent::Humanoid2d9 => Termination::HeightAngle { lo: 0.4, hi: 2.1 },
            Agent::Hopper5 => Termination::Hopper { min_height: 0.95 },
            Agent::Hopper3 => Termination::Hopper { min_height: 0.45 },
            Agent::Cheetah7 => Termination::Never,
        }
    }

    pub(crate) fn reset_noise(self) -> ResetNoise {
        match self {
            Agent::Cheetah7 => ResetNoise::Cheetah,
            _ => ResetNoise::Uniform { scale: 0.005 },
        }
    }
}
