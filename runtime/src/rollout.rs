//! Episodes: wiring sim → policy → sim for one environment slot, and the
//! per-level returns that go to the trainer.

use fgrl_policy::{Hierarchy, LevelReturns, Policy, PolicyState, RewardConfig};
use fgrl_sim::clustering::ClusteringEnv;
use fgrl_sim::{Env, EnvSpec, EpisodeStats};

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
}

/// A prototype environment, cloned into every parallel slot.
#[derive(Clone)]
pub enum EnvPrototype {
    /// Graph clustering.
    Clustering(ClusteringEnv),
}

impl EnvPrototype {
    /// Builds the prototype from the config.
    pub fn new(config: &EnvConfig) -> Result<Self, SetupError> {
        Ok(match config {
            EnvConfig::Clustering(c) => EnvPrototype::Clustering(ClusteringEnv::new(c)?),
        })
    }
    /// A fresh environment slot.
    pub fn instantiate(&self) -> Box<dyn Env> {
        match self {
            EnvPrototype::Clustering(e) => Box::new(e.clone()),
        }
    }
    /// The static description.
    pub fn spec(&self) -> &EnvSpec {
        match self {
            EnvPrototype::Clustering(e) => e.spec(),
        }
    }
}

/// Builds the hierarchy the config asks for over the environment's agent graph.
pub fn build_hierarchy(
    config: &RunConfig,
    env: &EnvPrototype,
) -> Result<Option<Hierarchy>, SetupError> {
    let spec = env.spec();
    let names = &spec.graph.node_names;
    let edges = &spec.graph.edges;
    let periods = config.model.goal_periods.clone().unwrap_or_default();
    Ok(match &config.hierarchy {
        HierarchyConfig::None => None,
        HierarchyConfig::Communities => {
            let EnvPrototype::Clustering(c) = env;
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

/// Reusable buffers of one slot.
pub struct Slot {
    env: Box<dyn Env>,
    state: PolicyState,
    obs: Vec<f32>,
    actions: Vec<f32>,
    r_int: Vec<f32>,
    returns: LevelReturns,
}

impl Slot {
    /// A slot for `policy` on a fresh environment from `proto`.
    pub fn new(proto: &EnvPrototype, policy: &Policy) -> Self {
        let env = proto.instantiate();
        let spec = env.spec();
        Slot {
            obs: vec![0.0; spec.obs_len()],
            actions: vec![0.0; spec.action_len()],
            r_int: vec![0.0; policy.num_levels()],
            returns: LevelReturns::new(policy.num_levels()),
            state: policy.new_state(),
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
        self.returns.clear();
        policy.reset(&mut self.state);
        self.env.reset(seed, &mut self.obs);
        let feudal = policy.is_feudal() && reward.intrinsic;
        loop {
            policy.act(params, &self.obs, &mut self.state, &mut self.actions);
            let out = self.env.step(&self.actions, &mut self.obs);
            if feudal {
                policy.intrinsic(params, reward.kind, &self.obs, &mut self.state, &mut self.r_int);
            }
            self.returns
                .add_step(reward, out.reward, &self.r_int, out.terminated);
            if out.done() {
                break;
            }
        }
        EpisodeResult {
            returns: self.returns.returns.clone(),
            steps: self.returns.steps,
            stats: self.env.episode_stats(),
        }
    }
}

/// SplitMix64: derives independent episode seeds from the run seed.
pub fn mix_seed(parts: &[u64]) -> u64 {
    let mut h: u64 = 0x243f_6a88_85a3_08d3;
    for &p in parts {
        h ^= p;
        h = h.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = h;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        h = z ^ (z >> 31);
    }
    h
}
