//! Simulators outside fgrl: the `[env] kind = "external"` table, which
//! describes the agent such a simulator must declare when it joins (the
//! declaration and its check are `fgrl_ipc::agent::AgentDecl`).
//!
//! ```toml
//! [env]
//! kind = "external"
//! name = "rendezvous-6"
//! nodes = ["n0", "n1", "n2", "n3", "n4", "n5"]   # names, for hierarchy files
//! edges = [[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]]
//! obs_dim = 6          # observation values per node
//! action_dim = 2       # continuous action values per node, in [-1, 1]
//! max_steps = 50
//! ```
//!
//! or, for an agent built like one of fgrl's MuJoCo morphologies (nodes,
//! edges and sizes are then those of the morphology):
//!
//! ```toml
//! [env]
//! kind = "external"
//! name = "gymnasium-walker"
//! morphology = "walker_7_main"
//! max_steps = 1000
//! ```

use serde::{Deserialize, Serialize};

use fgrl_sim::{ActionSpace, AgentGraph, EnvSpec};

#[cfg(test)]
use fgrl_ipc::{agent::AgentDecl, protocol::JoinRequest};

fn zero() -> usize {
    0
}

/// The `[env]` table of a run whose simulators are external processes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExternalConfig {
    /// Name of the environment, for logs and errors.
    pub name: String,
    /// An fgrl MuJoCo morphology (`walker_7_main`, …) whose agent graph and
    /// sizes the simulator follows; then `nodes`, `edges` and the sizes are
    /// not given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub morphology: Option<String>,
    /// Node names (hierarchy files refer to them).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub nodes: Vec<String>,
    /// Undirected edges between node indices.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub edges: Vec<[usize; 2]>,
    /// Observation values per node.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs_dim: Option<usize>,
    /// Leading observation values that are the node's state (goals are
    /// compared against them); default all of `obs_dim`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_dim: Option<usize>,
    /// Continuous action values per node, in [-1, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_dim: Option<usize>,
    /// Instead of `action_dim`: one choice among this many per node (sent as
    /// the chosen index in one f32).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub discrete_actions: Option<usize>,
    /// Static feature values per node, counted in `obs_dim`.
    #[serde(default = "zero")]
    pub feature_dim: usize,
    /// Episode step limit (the simulator truncates; used for reporting).
    pub max_steps: usize,
}

/// Errors of an `[env] kind = "external"` table.
#[derive(Debug, thiserror::Error)]
pub enum ExternalError {
    /// A field is missing or does not fit.
    #[error("config: {0}")]
    Config(String),
    /// The morphology named could not be loaded.
    #[error(transparent)]
    Sim(#[from] fgrl_sim::SimError),
}

fn bad(msg: String) -> ExternalError {
    ExternalError::Config(msg)
}

impl ExternalConfig {
    /// The environment description the policy is built for.
    pub fn spec(&self) -> Result<EnvSpec, ExternalError> {
        if let Some(m) = &self.morphology {
            if !self.nodes.is_empty()
                || !self.edges.is_empty()
                || self.obs_dim.is_some()
                || self.action_dim.is_some()
                || self.discrete_actions.is_some()
            {
                return Err(bad(format!(
                    "env.morphology = {m:?} gives the nodes, edges and sizes: drop env.nodes, env.edges, env.obs_dim, env.action_dim and env.discrete_actions"
                )));
            }
            return self.morphology_spec(m);
        }
        if self.nodes.is_empty() {
            return Err(bad(
                "env.kind = \"external\" needs env.nodes (the node names) or env.morphology".into(),
            ));
        }
        let n = self.nodes.len();
        let obs_dim = self
            .obs_dim
            .filter(|&d| d > 0)
            .ok_or_else(|| bad("env.obs_dim: set the observation values per node (≥ 1)".into()))?;
        let state_dim = self.state_dim.unwrap_or(obs_dim);
        if state_dim == 0 || state_dim > obs_dim {
            return Err(bad(format!(
                "env.state_dim = {state_dim} must be between 1 and env.obs_dim = {obs_dim}"
            )));
        }
        if self.feature_dim + state_dim > obs_dim {
            return Err(bad(format!(
                "env.feature_dim = {} plus env.state_dim = {state_dim} exceed env.obs_dim = {obs_dim}",
                self.feature_dim
            )));
        }
        let action_space = match (self.action_dim, self.discrete_actions) {
            (Some(d), None) if d > 0 => ActionSpace::Continuous { dim: d },
            (None, Some(k)) if k > 1 => ActionSpace::Discrete { n: k },
            _ => {
                return Err(bad(
                    "set exactly one of env.action_dim (≥ 1 continuous values per node) and env.discrete_actions (≥ 2 choices)"
                        .into(),
                ))
            }
        };
        let mut edges = Vec::with_capacity(self.edges.len());
        for (k, &[i, j]) in self.edges.iter().enumerate() {
            if i >= n || j >= n || i == j {
                return Err(bad(format!(
                    "env.edges[{k}] = [{i}, {j}]: nodes are 0..{n} and an edge joins two different nodes"
                )));
            }
            edges.push((i.min(j), i.max(j)));
        }
        edges.sort_unstable();
        edges.dedup();
        if self.max_steps == 0 {
            return Err(bad("env.max_steps must be at least 1".into()));
        }
        Ok(EnvSpec {
            name: self.name.clone(),
            graph: AgentGraph {
                node_names: self.nodes.clone(),
                edges,
                node_features: vec![],
                feature_dim: self.feature_dim,
            },
            obs_dim,
            state_dim,
            action_space,
            max_steps: self.max_steps,
        })
    }

    #[cfg(feature = "mujoco")]
    fn morphology_spec(&self, m: &str) -> Result<EnvSpec, ExternalError> {
        use fgrl_sim::mujoco::{Agent, ModularMujocoEnv, MujocoConfig};
        use fgrl_sim::Env;
        let agent: Agent = toml::Value::String(m.to_string())
            .try_into()
            .map_err(|_| {
                bad(format!(
                    "env.morphology = {m:?}: not an fgrl morphology (walker_7_main, humanoid_2d_9_full, cheetah_7_full, hopper_5, hopper_3)"
                ))
            })?;
        let mut mc = MujocoConfig::new(agent);
        mc.max_steps = self.max_steps;
        let env = ModularMujocoEnv::new(&mc)?;
        let mut spec = env.spec().clone();
        spec.name = self.name.clone();
        Ok(spec)
    }

    #[cfg(not(feature = "mujoco"))]
    fn morphology_spec(&self, m: &str) -> Result<EnvSpec, ExternalError> {
        Err(bad(format!(
            "env.morphology = {m:?} needs fgrl built with the `mujoco` feature"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> ExternalConfig {
        ExternalConfig {
            name: "chain".into(),
            morphology: None,
            nodes: (0..3).map(|i| format!("n{i}")).collect(),
            edges: vec![[0, 1], [2, 1]],
            obs_dim: Some(4),
            state_dim: None,
            action_dim: Some(2),
            discrete_actions: None,
            feature_dim: 0,
            max_steps: 10,
        }
    }

    #[test]
    fn a_matching_declaration_passes_and_survives_the_wire() {
        let spec = cfg().spec().unwrap();
        assert_eq!(spec.graph.edges, vec![(0, 1), (1, 2)]);
        let decl = AgentDecl::of_spec("mine", &spec);
        let mut req = JoinRequest::default();
        let edges = decl.write(&mut req);
        let back = AgentDecl::read(&req, &edges).unwrap();
        assert_eq!(back, decl);
        back.check(4, &spec, None).unwrap();
    }

    #[test]
    fn bad_tables_name_the_field() {
        let mut c = cfg();
        c.edges.push([0, 3]);
        assert!(c.spec().unwrap_err().to_string().contains("env.edges[2]"));
        let mut c = cfg();
        c.action_dim = None;
        assert!(c.spec().unwrap_err().to_string().contains("env.action_dim"));
        let mut c = cfg();
        c.nodes.clear();
        assert!(c.spec().unwrap_err().to_string().contains("env.nodes"));
    }
}
