//! Episodes: wiring sim → policy → sim for one environment slot, and the
//! per-level returns that go to the trainer.

use fgrl_policy::{Hierarchy, LevelReturns, Policy, PolicyState, RewardConfig};
use fgrl_sim::clustering::ClusteringEnv;
#[cfg(feature = "mujoco")]
use fgrl_sim::mujoco::ModularMujocoEnv;
use fgrl_sim::{Env, EnvSpec, EpisodeStats, StepOutcome};

use crate::config::{EnvConfig, HierarchyConfig, RunConfig};

/// Errors of building an experiment's parts.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    /// The environment could not be built.
    #[error(transparent)]
    Sim(#[from] fgrl_sim::SimError),
    /// The hierarchy or model could not be built.
    #[error(transparent)]
    Policy(#[from] fgrl_policy::PolicyError),
    /// The hierarchy could not be built.
    #[error(transparent)]
    Hierarchy(#[from] fgrl_policy::HierarchyError),
    /// A config combination is not supported.
    #[error("config: {0}")]
    Config(String),
    /// The `[env] kind = "external"` table is not valid.
    #[error(transparent)]
    External(#[from] crate::external::ExternalError),
}

/// A prototype environment, cloned into every parallel slot.
#[derive(Clone)]
pub enum EnvPrototype {
    /// Graph clustering.
    Clustering(ClusteringEnv),
    /// A modular MuJoCo agent (clones share the loaded model).
    #[cfg(feature = "mujoco")]
    Mujoco(ModularMujocoEnv),
    /// Simulators outside fgrl: only the description (no environment runs here).
    External(Box<EnvSpec>),
}

impl EnvPrototype {
    /// Builds the prototype from the config.
    pub fn new(config: &EnvConfig) -> Result<Self, SetupError> {
        Ok(match config {
            EnvConfig::Clustering(c) => EnvPrototype::Clustering(ClusteringEnv::new(c)?),
            #[cfg(feature = "mujoco")]
            EnvConfig::Mujoco(c) => EnvPrototype::Mujoco(ModularMujocoEnv::new(c)?),
            EnvConfig::External(c) => EnvPrototype::External(Box::new(c.spec()?)),
        })
    }
    /// True for simulators outside fgrl, whose environments only run there.
    pub(crate) fn is_external(&self) -> bool {
        matches!(self, EnvPrototype::External(_))
    }
    /// A fresh environment slot.
    ///
    /// # Panics
    /// For an external environment (check [`EnvPrototype::is_external`]):
    /// it runs in another process.
    pub(crate) fn instantiate(&self) -> Box<dyn Env> {
        match self {
            EnvPrototype::External(s) => panic!(
                "environment {:?} is external: it runs in a simulator process, not in fgrl",
                s.name
            ),
            EnvPrototype::Clustering(e) => Box::new(e.clone()),
            #[cfg(feature = "mujoco")]
            EnvPrototype::Mujoco(e) => Box::new(e.clone()),
        }
    }
    /// The static description.
    pub fn spec(&self) -> &EnvSpec {
        match self {
            EnvPrototype::Clustering(e) => e.spec(),
            #[cfg(feature = "mujoco")]
            EnvPrototype::Mujoco(e) => e.spec(),
            EnvPrototype::External(s) => s,
        }
    }
}

/// Builds the environment prototype and the policy for a config.
pub fn build_parts(config: &RunConfig) -> Result<(EnvPrototype, Policy), SetupError> {
    let proto = EnvPrototype::new(&config.env)?;
    let hierarchy = build_hierarchy(config, &proto)?;
    let policy = Policy::new(&config.model, proto.spec(), hierarchy)?;
    Ok((proto, policy))
}

/// Builds the hierarchy the config asks for over the environment's agent graph
/// (`None` for flat models, which do not use one).
pub(crate) fn build_hierarchy(
    config: &RunConfig,
    env: &EnvPrototype,
) -> Result<Option<Hierarchy>, SetupError> {
    let spec = env.spec();
    let names = &spec.graph.node_names;
    let edges = &spec.graph.edges;
    let periods = config.model.goal_periods.clone().unwrap_or_default();
    if !config.model.kind.is_feudal() {
        return Ok(None);
    }
    Ok(match &config.hierarchy {
        HierarchyConfig::None => None,
        HierarchyConfig::Communities => {
            #[allow(irrefutable_let_patterns)]
            let EnvPrototype::Clustering(c) = env
            else {
                return Err(SetupError::Config(
                    "hierarchy.kind = \"communities\" needs the clustering environment".into(),
                ));
            };
            let p = [
                periods.first().copied().unwrap_or(1),
                periods.get(1).copied().unwrap_or(1),
            ];
            Some(Hierarchy::communities(names, edges, c.communities(), p)?)
        }
        HierarchyConfig::TwoLevel => Some(Hierarchy::two_level(
            names,
            edges,
            periods.first().copied().unwrap_or(1),
        )?),
        HierarchyConfig::File { path } => Some(Hierarchy::from_file(path, names)?),
    })
}

/// The outcome of one episode.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeResult {
    /// Return of each level.
    pub returns: Vec<f64>,
    /// Environment steps taken.
    pub steps: u64,
    /// Task figures (success, NMI).
    pub stats: EpisodeStats,
}

/// What [`Slot::run_episode_observed`] shows after the reset and after each step.
pub(crate) struct StepView<'a> {
    /// Index of the step just taken; `None` right after the reset.
    pub step: Option<u64>,
    /// The environment, in the state after the step.
    pub env: &'a dyn Env,
    /// The observation batch after the step.
    pub obs: &'a [f32],
    /// The policy state; its goals are those the step's actions were chosen with.
    pub policy: &'a PolicyState,
    /// The action batch of the step (stale after the reset).
    pub actions: &'a [f32],
    /// Reward and flags of the step (default after the reset).
    pub outcome: StepOutcome,
    /// Intrinsic reward of each level below the top for the step (zeros for flat models).
    pub r_int: &'a [f32],
}

/// What an episode does after a step ([`EpisodeCursor::record`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Next {
    /// It goes on: compute the next actions ([`EpisodeCursor::act`]).
    Act,
    /// It is over: its returns are final.
    Done,
}

/// The policy's side of one episode, wherever its environment runs: the
/// in-process slots ([`Slot`]) and the policy process's lanes both drive
/// it, so an episode means the same thing in `fgrl train` and `fgrl launch`.
///
/// The sequence: [`EpisodeCursor::begin`] (with the environment's reset),
/// then per step [`EpisodeCursor::act`] → the environment steps →
/// [`EpisodeCursor::record`] with the observation after the step, until
/// `record` says [`Next::Done`].
pub(crate) struct EpisodeCursor {
    state: PolicyState,
    returns: LevelReturns,
    r_int: Vec<f32>,
}

impl EpisodeCursor {
    /// A cursor for `policy`'s episodes.
    pub fn new(policy: &Policy) -> Self {
        EpisodeCursor {
            state: policy.new_state(),
            returns: LevelReturns::new(policy.num_levels()),
            r_int: vec![0.0; policy.num_levels()],
        }
    }

    /// Starts an episode: returns and intrinsic rewards zeroed, the policy
    /// state reset.
    pub(crate) fn begin(&mut self, policy: &Policy) {
        self.returns.clear();
        self.r_int.fill(0.0);
        policy.reset(&mut self.state);
    }

    /// The actions for observation `obs` (written into `actions`).
    pub fn act(&mut self, policy: &Policy, params: &[&[f32]], obs: &[f32], actions: &mut [f32]) {
        policy.act(params, obs, &mut self.state, actions);
    }

    /// Records a step: `obs` is the observation after it, `r_ext` its
    /// extrinsic reward; the levels' intrinsic rewards are computed from
    /// `obs` (feudal models with `reward.intrinsic`). [`Next::Done`] when
    /// the step ended the episode (`terminated` or `truncated`).
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &mut self,
        policy: &Policy,
        reward: &RewardConfig,
        params: &[&[f32]],
        obs: &[f32],
        r_ext: f32,
        terminated: bool,
        truncated: bool,
    ) -> Next {
        if policy.is_feudal() && reward.intrinsic {
            policy.intrinsic(params, reward.kind, obs, &mut self.state, &mut self.r_int);
        }
        self.returns
            .add_step(reward, r_ext, &self.r_int, terminated);
        if terminated || truncated {
            Next::Done
        } else {
            Next::Act
        }
    }

    /// Each level's return and the steps so far.
    pub fn returns(&self) -> &LevelReturns {
        &self.returns
    }

    /// The policy state (its goals are those the last actions were chosen with).
    pub fn state(&self) -> &PolicyState {
        &self.state
    }

    /// The intrinsic reward of each level below the top for the last step.
    pub fn r_int(&self) -> &[f32] {
        &self.r_int
    }
}

/// Reusable buffers of one slot: an environment and an [`EpisodeCursor`].
pub struct Slot {
    env: Box<dyn Env>,
    cursor: EpisodeCursor,
    obs: Vec<f32>,
    actions: Vec<f32>,
}

impl Slot {
    /// A slot for `policy` on a fresh environment from `proto`.
    pub fn new(proto: &EnvPrototype, policy: &Policy) -> Self {
        let env = proto.instantiate();
        let spec = env.spec();
        Slot {
            obs: vec![0.0; spec.obs_len()],
            actions: vec![0.0; spec.action_len()],
            cursor: EpisodeCursor::new(policy),
            env,
        }
    }

    /// Runs one whole episode from `seed` with the given parameters.
    pub fn run_episode(
        &mut self,
        policy: &Policy,
        params: &[&[f32]],
        reward: &RewardConfig,
        seed: u64,
    ) -> EpisodeResult {
        self.run_episode_observed(policy, params, reward, seed, |_| {})
    }

    /// [`Slot::run_episode`], showing `observe` the state after the reset and
    /// after every step (for trajectories; a no-op closure costs nothing).
    pub(crate) fn run_episode_observed(
        &mut self,
        policy: &Policy,
        params: &[&[f32]],
        reward: &RewardConfig,
        seed: u64,
        mut observe: impl FnMut(&StepView),
    ) -> EpisodeResult {
        let c = &mut self.cursor;
        c.begin(policy);
        self.env.reset(seed, &mut self.obs);
        observe(&StepView {
            step: None,
            env: &*self.env,
            obs: &self.obs,
            policy: c.state(),
            actions: &self.actions,
            outcome: StepOutcome::default(),
            r_int: c.r_int(),
        });
        loop {
            c.act(policy, params, &self.obs, &mut self.actions);
            let out = self.env.step(&self.actions, &mut self.obs);
            let next = c.record(
                policy,
                reward,
                params,
                &self.obs,
                out.reward,
                out.terminated,
                out.truncated,
            );
            observe(&StepView {
                step: Some(c.returns().steps - 1),
                env: &*self.env,
                obs: &self.obs,
                policy: c.state(),
                actions: &self.actions,
                outcome: out,
                r_int: c.r_int(),
            });
            if next == Next::Done {
                break;
            }
        }
        EpisodeResult {
            returns: c.returns().returns.clone(),
            steps: c.returns().steps,
            stats: self.env.episode_stats(),
        }
    }
}
