//! [`ModularMujocoEnv`]: the [`Env`] implementation over mujoco-rs.

use std::cmp::Ordering;
use std::f64::consts::{PI, TAU};
use std::path::Path;
use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel, MjtJoint, MjtObjBase, MjtTrn};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::agent::{ResetNoise, Termination};
use super::{Agent, MujocoConfig, LIMB_STATE_DIM, OBS_DIM};
use crate::{ActionSpace, AgentGraph, Env, EnvSpec, EpisodeStats, SimError, StepOutcome};

/// Linear velocities in the observation are clipped to ±this.
const VEL_CLIP: f64 = 10.0;

/// Static per-node facts.
#[derive(Clone, Debug)]
struct Limb {
    body: usize,
    /// qpos address and range in degrees of the limb's joint; `None` for the torso.
    joint: Option<(usize, [f64; 2])>,
    limb_type: Option<usize>,
    depth: f32,
}

/// Everything fixed for a model, shared between clones.
#[derive(Debug)]
struct Shared {
    agent: Agent,
    spec: EnvSpec,
    frame_skip: usize,
    dt: f64,
    limbs: Vec<Limb>,
    /// Node index driving each actuator.
    actuator_node: Vec<usize>,
    /// Per body: parent, first dof, dof count, root body (index 0 = world).
    body_parent: Vec<usize>,
    body_dofs: Vec<(usize, usize)>,
    body_root: Vec<usize>,
    qpos0: Vec<f64>,
    termination: Termination,
    reset_noise: ResetNoise,
    alive_bonus: f64,
    ctrl_cost_weight: f64,
    /// [`MujocoConfig::velocity_scale`].
    velocity_scale: f64,
}

/// A modular MuJoCo locomotion environment (see the [module docs](super)).
///
/// Clones share the `MjModel` and the static description (both behind
/// `Arc`) and copy the `MjData`, so one loaded environment can be cloned
/// per parallel slot.
///
/// ```
/// use fgrl_sim::mujoco::{Agent, ModularMujocoEnv, MujocoConfig};
/// use fgrl_sim::Env;
///
/// let mut env = ModularMujocoEnv::new(&MujocoConfig::new(Agent::Hopper3)).unwrap();
/// let mut obs = vec![0.0; env.spec().obs_len()];
/// env.reset(0, &mut obs);
/// let out = env.step(&vec![0.0; env.spec().action_len()], &mut obs);
/// assert!(!out.done());
/// ```
#[derive(Debug, Clone)]
pub struct ModularMujocoEnv {
    shared: Arc<Shared>,
    data: MjData<Arc<MjModel>>,
    /// Per-body spatial velocity scratch (rot:lin at the root's subtree com).
    cvel: Vec<[f64; 6]>,
    steps: usize,
    done: bool,
}

fn format_err(path: &Path, message: impl Into<String>) -> SimError {
    SimError::ModelFormat {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// The environment parameters of a config a model cannot fix.
fn check_config(config: &MujocoConfig) -> Result<(), SimError> {
    if config.frame_skip == 0 {
        return Err(bad_param("frame_skip", "must be at least 1"));
    }
    if config.max_steps == 0 {
        return Err(bad_param("max_steps", "must be at least 1"));
    }
    if !(config.velocity_scale > 0.0 && config.velocity_scale.is_finite()) {
        return Err(bad_param("velocity_scale", "must be a positive number"));
    }
    Ok(())
}

/// The planar root: slide (x), slide (z), hinge (y) at qpos 0..3 on the torso.
fn check_root_joints(m: &MjModel, path: &Path) -> Result<(), SimError> {
    let root_joints = [
        MjtJoint::mjJNT_SLIDE,
        MjtJoint::mjJNT_SLIDE,
        MjtJoint::mjJNT_HINGE,
    ];
    let torso_jnt = (m.body_jntadr()[1], m.body_jntnum()[1]);
    if torso_jnt.0 != 0
        || torso_jnt.1 < 3
        || m.jnt_type()[..3] != root_joints
        || m.jnt_qposadr()[..3] != [0, 1, 2]
    {
        return Err(format_err(
            path,
            "the torso's first joints must be slide (x), slide (z), hinge (y) at qpos 0..3",
        ));
    }
    Ok(())
}

fn body_name(m: &MjModel, b: usize) -> String {
    m.id_to_name(MjtObjBase::mjOBJ_BODY, b)
        .unwrap_or("")
        .to_string()
}

/// One limb per body below the world: the torso, then every body with one
/// limited hinge joint.
fn limbs_of(
    m: &MjModel,
    path: &Path,
    agent: Agent,
    body_parent: &[usize],
) -> Result<Vec<Limb>, SimError> {
    let nbody = body_parent.len();
    let jnt_type = m.jnt_type();
    let name = |b: usize| body_name(m, b);
    let mut limbs = Vec::with_capacity(nbody - 1);
    let mut depth = vec![0usize; nbody];
    for b in 1..nbody {
        let body_name = name(b);
        depth[b] = if b == 1 { 0 } else { depth[body_parent[b]] + 1 };
        let joint = if b == 1 {
            None
        } else {
            let (adr, num) = (m.body_jntadr()[b], m.body_jntnum()[b]);
            if num != 1 || jnt_type[adr as usize] != MjtJoint::mjJNT_HINGE {
                return Err(format_err(
                    path,
                    format!("body `{body_name}` must have exactly one hinge joint"),
                ));
            }
            let j = adr as usize;
            let range = m.jnt_range()[j];
            if !m.jnt_limited()[j] || range[1].partial_cmp(&range[0]) != Some(Ordering::Greater) {
                return Err(format_err(
                    path,
                    format!("the joint of body `{body_name}` needs a limited range"),
                ));
            }
            Some((
                m.jnt_qposadr()[j] as usize,
                [range[0].to_degrees(), range[1].to_degrees()],
            ))
        };
        limbs.push(Limb {
            body: b,
            joint,
            limb_type: agent.limb_type(&body_name),
            depth: depth[b] as f32,
        });
    }
    Ok(limbs)
}

/// The node each actuator drives (one actuator per limb, none on the torso).
fn actuator_nodes(m: &MjModel, path: &Path) -> Result<Vec<usize>, SimError> {
    let name = |b: usize| body_name(m, b);
    let nu = m.ffi().nu as usize;
    let mut actuator_node = Vec::with_capacity(nu);
    for u in 0..nu {
        let joint = m.actuator_trnid()[u][0];
        if m.actuator_trntype()[u] != MjtTrn::mjTRN_JOINT || joint < 0 {
            return Err(format_err(path, format!("actuator {u} must drive a joint")));
        }
        let body = m.jnt_bodyid()[joint as usize] as usize;
        if body < 2 {
            return Err(format_err(
                path,
                format!("actuator {u} drives a torso joint"),
            ));
        }
        if actuator_node.contains(&(body - 1)) {
            return Err(format_err(
                path,
                format!("body `{}` has two actuators", name(body)),
            ));
        }
        actuator_node.push(body - 1);
    }
    Ok(actuator_node)
}

fn bad_param(field: &str, message: impl Into<String>) -> SimError {
    SimError::BadParameter {
        field: field.to_string(),
        message: message.into(),
    }
}

/// SMP's `quat2expmap`: `θ·v/(|v| + ε)` with `θ = 2·atan2(|v|, w)` folded
/// into [0, π] (flipping the axis), ε = f32 machine epsilon.
pub(crate) fn quat_to_expmap(q: &[f64; 4]) -> [f64; 3] {
    let v = [q[1], q[2], q[3]];
    let sin_half = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let mut theta = (2.0 * sin_half.atan2(q[0]) + TAU).rem_euclid(TAU);
    let mut sign = 1.0;
    if theta > PI {
        theta = TAU - theta;
        sign = -1.0;
    }
    let scale = sign * theta / (sin_half + f64::from(f32::EPSILON));
    [v[0] * scale, v[1] * scale, v[2] * scale]
}

impl ModularMujocoEnv {
    /// Loads the model file of `config` and builds the environment.
    ///
    /// # Errors
    /// [`SimError::Missing`] when the model file is missing,
    /// [`SimError::ModelFormat`] when MuJoCo rejects it or it does not have
    /// SMP's layout (one tree under the world, root joints x-slide, z-slide,
    /// y-hinge on the torso, exactly one limited hinge per other body, at most
    /// one joint actuator per body), [`SimError::BadParameter`] for a zero
    /// `frame_skip` / `max_steps`.
    pub fn new(config: &MujocoConfig) -> Result<Self, SimError> {
        let path = config
            .resolve_model_file()
            .ok_or_else(|| SimError::Missing {
                what: "MuJoCo model file",
                path: format!(
                    "{}/{}.xml (looked for in the current folder, its ancestors and the workspace)",
                    super::MORPHOLOGY_DIR,
                    config.agent.name()
                ),
            })?;
        if !path.is_file() {
            return Err(SimError::Missing {
                what: "MuJoCo model file",
                path: path.display().to_string(),
            });
        }
        let model = MjModel::from_xml(&path).map_err(|e| format_err(&path, e.to_string()))?;
        Self::from_model(config, Arc::new(model), &path)
    }

    /// Builds the environment on an already loaded model (`path` only names
    /// it in errors; `config.model_file` is ignored). Errors as [`Self::new`].
    pub fn from_model(
        config: &MujocoConfig,
        model: Arc<MjModel>,
        path: &Path,
    ) -> Result<Self, SimError> {
        let shared = Arc::new(Self::describe(config, &model, path)?);
        let nbody = model.ffi().nbody as usize;
        let mut data = MjData::new(model);
        data.forward();
        Ok(ModularMujocoEnv {
            shared,
            data,
            cvel: vec![[0.0; 6]; nbody],
            steps: 0,
            done: true,
        })
    }

    fn describe(config: &MujocoConfig, m: &MjModel, path: &Path) -> Result<Shared, SimError> {
        check_config(config)?;
        let agent = config.agent;
        let nbody = m.ffi().nbody as usize;
        if nbody < 2 {
            return Err(format_err(path, "no body besides the world"));
        }
        let idx = |v: i32| v.max(0) as usize;
        let body_parent: Vec<usize> = m.body_parentid().iter().map(|&p| idx(p)).collect();
        let body_root: Vec<usize> = m.body_rootid().iter().map(|&r| idx(r)).collect();
        let body_dofs: Vec<(usize, usize)> = m
            .body_dofadr()
            .iter()
            .zip(m.body_dofnum())
            .map(|(&a, &n)| (idx(a), idx(n)))
            .collect();
        if body_root[1..].iter().any(|&r| r != 1) {
            return Err(format_err(
                path,
                "the world must have exactly one child body (the torso)",
            ));
        }
        check_root_joints(m, path)?;
        let name = |b: usize| body_name(m, b);
        let limbs = limbs_of(m, path, agent, &body_parent)?;
        let actuator_node = actuator_nodes(m, path)?;

        let edges = (2..nbody).map(|b| (body_parent[b] - 1, b - 1)).collect();
        let graph = AgentGraph {
            node_names: (1..nbody).map(name).collect(),
            edges,
            node_features: limbs.iter().map(|l| l.depth).collect(),
            feature_dim: 1,
        };
        let spec = EnvSpec {
            name: agent.name().to_string(),
            graph,
            obs_dim: OBS_DIM,
            state_dim: LIMB_STATE_DIM,
            action_space: ActionSpace::Continuous { dim: 1 },
            max_steps: config.max_steps,
        };
        Ok(Shared {
            agent,
            spec,
            frame_skip: config.frame_skip,
            dt: m.ffi().opt.timestep * config.frame_skip as f64,
            limbs,
            actuator_node,
            body_parent,
            body_dofs,
            body_root,
            qpos0: m.qpos0().to_vec(),
            termination: agent.termination(),
            reset_noise: agent.reset_noise(),
            alive_bonus: agent.alive_bonus(),
            ctrl_cost_weight: agent.ctrl_cost_weight(),
            velocity_scale: config.velocity_scale,
        })
    }

    /// The agent.
    pub fn agent(&self) -> Agent {
        self.shared.agent
    }

    /// The shared model.
    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// The simulation data (read-only).
    pub fn data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    /// Torso x, `qpos[0]` (what the reward differentiates).
    pub fn x_position(&self) -> f64 {
        self.data.qpos()[0]
    }

    /// Generalised positions.
    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    /// Generalised velocities.
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// Environment step length `frame_skip · timestep` in seconds.
    pub fn dt(&self) -> f64 {
        self.shared.dt
    }

    /// Steps taken in the current episode.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Whether the current state ends the episode by the agent's rule.
    pub fn is_terminal(&self) -> bool {
        self.shared
            .termination
            .terminated(self.data.qpos(), self.data.qvel())
    }

    /// Node index driving each actuator, in actuator order.
    pub fn actuator_nodes(&self) -> &[usize] {
        &self.shared.actuator_node
    }

    /// Sets the state by hand (`mj_forward` after), keeping the step count;
    /// the episode counts as running afterwards.
    ///
    /// # Panics
    /// When the lengths differ from `nq` / `nv`.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        self.done = false;
    }

    /// Writes the observation batch of the current state (`spec().obs_len()` values).
    pub fn observe(&mut self, obs: &mut [f32]) {
        let sh = &*self.shared;
        assert_eq!(
            obs.len(),
            sh.limbs.len() * OBS_DIM,
            "observation batch length"
        );
        let d = &self.data;
        let (qpos, qvel, cdof) = (d.qpos(), d.qvel(), d.cdof());
        let (xpos, xquat, com) = (d.xpos(), d.xquat(), d.subtree_com());
        // Spatial velocity of each body: the body Jacobian of the last
        // kinematics pass (cdof) times the current qvel, accumulated down the tree.
        self.cvel[0] = [0.0; 6];
        for b in 1..self.cvel.len() {
            let mut v = self.cvel[sh.body_parent[b]];
            let (adr, num) = sh.body_dofs[b];
            for dof in adr..adr + num {
                for (vk, ck) in v.iter_mut().zip(&cdof[dof]) {
                    *vk += ck * qvel[dof];
                }
            }
            self.cvel[b] = v;
        }
        let torso_x = xpos[1][0];
        for (limb, row) in sh.limbs.iter().zip(obs.chunks_exact_mut(OBS_DIM)) {
            let b = limb.body;
            let p = xpos[b];
            let v = &self.cvel[b];
            let c = com[sh.body_root[b]];
            let r = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            // Linear velocity at the body origin: lin + ω × (p − com).
            let lin = [
                v[3] + v[1] * r[2] - v[2] * r[1],
                v[4] + v[2] * r[0] - v[0] * r[2],
                v[5] + v[0] * r[1] - v[1] * r[0],
            ];
            let e = quat_to_expmap(&xquat[b]);
            row[0] = (p[0] - torso_x) as f32;
            row[1] = p[1] as f32;
            row[2] = p[2] as f32;
            let vs = sh.velocity_scale;
            for k in 0..3 {
                row[3 + k] = (lin[k].clamp(-VEL_CLIP, VEL_CLIP) * vs) as f32;
                row[6 + k] = (v[k] * vs) as f32;
                row[9 + k] = e[k] as f32;
            }
            row[12..16].fill(0.0);
            if let Some(t) = limb.limb_type {
                row[12 + t] = 1.0;
            }
            match limb.joint {
                None => row[16..19].fill(0.0),
                Some((adr, [lo, hi])) => {
                    row[super::JOINT_ANGLE_COL] =
                        ((qpos[adr].to_degrees() - lo) / (hi - lo)) as f32;
                    row[17] = ((180.0 + lo) / 360.0) as f32;
                    row[18] = ((180.0 + hi) / 360.0) as f32;
                }
            }
            row[19] = limb.depth;
        }
    }
}

impl Env for ModularMujocoEnv {
    fn spec(&self) -> &EnvSpec {
        &self.shared.spec
    }

    /// See the [module docs](super) for the noise.
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.data.reset();
        let sh = &*self.shared;
        sh.reset_noise
            .perturb_qpos(&mut rng, &sh.qpos0, self.data.qpos_mut());
        sh.reset_noise.draw_qvel(&mut rng, self.data.qvel_mut());
        self.data.forward();
        self.steps = 0;
        self.done = false;
        self.observe(obs);
    }

    /// # Panics
    /// When the episode is over (or was never reset), or on wrong batch lengths.
    fn step(&mut self, actions: &[f32], obs: &mut [f32]) -> StepOutcome {
        assert!(
            !self.done,
            "ModularMujocoEnv::step on a finished episode: call reset first"
        );
        let sh = &*self.shared;
        assert_eq!(actions.len(), sh.limbs.len(), "action batch length");
        let x_before = self.data.qpos()[0];
        let mut ctrl_sq = 0.0;
        for (c, &node) in self.data.ctrl_mut().iter_mut().zip(&sh.actuator_node) {
            let a = f64::from(actions[node]);
            *c = a;
            ctrl_sq += a * a;
        }
        for _ in 0..sh.frame_skip {
            self.data.step();
        }
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let reward = (qpos[0] - x_before) / sh.dt + sh.alive_bonus - sh.ctrl_cost_weight * ctrl_sq;
        let terminated = sh.termination.terminated(qpos, qvel);
        self.steps += 1;
        let truncated = !terminated && self.steps >= sh.spec.max_steps;
        self.done = terminated || truncated;
        self.observe(obs);
        StepOutcome {
            reward: reward as f32,
            terminated,
            truncated,
        }
    }

    /// No success or NMI in locomotion: both `None`.
    fn episode_stats(&self) -> EpisodeStats {
        EpisodeStats::default()
    }

    /// `qpos` (root x, z, angle, then the hinge angles in joint order).
    fn physics_state(&self) -> Option<Vec<f64>> {
        Some(self.data.qpos().to_vec())
    }
}
