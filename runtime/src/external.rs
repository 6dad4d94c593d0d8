//! Simulators outside fgrl: the `[env] kind = "external"` table, which
//! describes the agent such a simulator must declare when it joins, and the
//! check of a declaration ([`AgentDecl`]) against it.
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

use crate::ipc::protocol::{get_name, put_name, JoinRequest, MAX_SLOTS};
use crate::rollout::SetupError;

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

fn bad(msg: String) -> SetupError {
    SetupError::Config(msg)
}

impl ExternalConfig {
    /// The environment description the policy is built for.
    pub fn spec(&self) -> Result<EnvSpec, SetupError> {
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
    fn morphology_spec(&self, m: &str) -> Result<EnvSpec, SetupError> {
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
    fn morphology_spec(&self, m: &str) -> Result<EnvSpec, SetupError> {
        Err(bad(format!(
            "env.morphology = {m:?} needs fgrl built with the `mujoco` feature"
        )))
    }
}

/// 0 for continuous actions, `n` for one choice among `n`.
fn choices(spec: &EnvSpec) -> usize {
    match spec.action_space {
        ActionSpace::Continuous { .. } => 0,
        ActionSpace::Discrete { n } => n,
    }
}

/// The agent a simulator declares when it joins a run.
#[derive(Clone, Debug, PartialEq)]
pub struct AgentDecl {
    /// The simulator's name.
    pub name: String,
    /// Nodes.
    pub num_nodes: usize,
    /// Observation values per node.
    pub obs_dim: usize,
    /// Action values per node.
    pub action_dim: usize,
    /// Static feature values per node.
    pub feature_dim: usize,
    /// 0 for continuous actions; `n` for one choice among `n` per node.
    pub action_choices: usize,
    /// Undirected edges (empty when `morphology` names the agent).
    pub edges: Vec<(usize, usize)>,
    /// Episode step limit (0: not declared).
    pub max_steps: usize,
    /// The morphology followed, if the simulator names one.
    pub morphology: Option<String>,
}

impl AgentDecl {
    /// The declaration of an environment fgrl hosts.
    pub fn of_spec(name: &str, spec: &EnvSpec) -> Self {
        AgentDecl {
            name: name.to_string(),
            num_nodes: spec.num_nodes(),
            obs_dim: spec.obs_dim,
            action_dim: spec.action_space.row_width(),
            feature_dim: spec.graph.feature_dim,
            action_choices: choices(spec),
            edges: spec.graph.edges.clone(),
            max_steps: spec.max_steps,
            morphology: None,
        }
    }

    /// Fills the agent fields of a join request; returns the edge payload.
    pub fn write(&self, req: &mut JoinRequest) -> Vec<u32> {
        req.num_nodes = self.num_nodes as u32;
        req.obs_dim = self.obs_dim as u32;
        req.action_dim = self.action_dim as u32;
        req.feature_dim = self.feature_dim as u32;
        req.num_edges = self.edges.len() as u32;
        req.max_steps = self.max_steps as u32;
        req.action_choices = self.action_choices as u32;
        put_name(&mut req.name, &self.name);
        put_name(
            &mut req.morphology,
            self.morphology.as_deref().unwrap_or(""),
        );
        self.edges
            .iter()
            .flat_map(|&(i, j)| [i as u32, j as u32])
            .collect()
    }

    /// Reads a join request and its edge payload.
    pub fn read(req: &JoinRequest, edges: &[u32]) -> Result<Self, String> {
        if edges.len() != 2 * req.num_edges as usize {
            return Err(format!(
                "the request announces {} edges but carries {} node indices (expected {})",
                req.num_edges,
                edges.len(),
                2 * req.num_edges
            ));
        }
        let morphology = get_name(&req.morphology);
        Ok(AgentDecl {
            name: get_name(&req.name),
            num_nodes: req.num_nodes as usize,
            obs_dim: req.obs_dim as usize,
            action_dim: req.action_dim as usize,
            feature_dim: req.feature_dim as usize,
            action_choices: req.action_choices as usize,
            edges: edges
                .chunks_exact(2)
                .map(|e| (e[0] as usize, e[1] as usize))
                .collect(),
            max_steps: req.max_steps as usize,
            morphology: (!morphology.is_empty()).then_some(morphology),
        })
    }

    /// Checks this declaration against the agent a run expects (`spec`, and
    /// the morphology its config names, if any); the error names both sides.
    pub fn check(
        &self,
        slots: usize,
        spec: &EnvSpec,
        run_morphology: Option<&str>,
    ) -> Result<(), String> {
        if slots == 0 || slots > MAX_SLOTS {
            return Err(format!(
                "simulator {:?} offers {slots} slots; a simulator hosts 1 to {MAX_SLOTS}",
                self.name
            ));
        }
        let run_action = spec.action_space.row_width();
        let sizes = |n, o, a, f| {
            format!("{n} nodes × {o} observation values, {a} action values, {f} static features per node")
        };
        if (
            self.num_nodes,
            self.obs_dim,
            self.action_dim,
            self.feature_dim,
        ) != (
            spec.num_nodes(),
            spec.obs_dim,
            run_action,
            spec.graph.feature_dim,
        ) {
            return Err(format!(
                "simulator {:?} declares {}; run {:?} expects {}",
                self.name,
                sizes(
                    self.num_nodes,
                    self.obs_dim,
                    self.action_dim,
                    self.feature_dim
                ),
                spec.name,
                sizes(
                    spec.num_nodes(),
                    spec.obs_dim,
                    run_action,
                    spec.graph.feature_dim
                )
            ));
        }
        let kind = |n: usize| match n {
            0 => "continuous actions".to_string(),
            n => format!("one choice among {n} per node"),
        };
        if self.action_choices != choices(spec) {
            return Err(format!(
                "simulator {:?} declares {}; run {:?} expects {}",
                self.name,
                kind(self.action_choices),
                spec.name,
                kind(choices(spec))
            ));
        }
        match (&self.morphology, run_morphology) {
            (Some(theirs), Some(ours)) if theirs == ours => return Ok(()),
            (Some(theirs), Some(ours)) => {
                return Err(format!(
                    "simulator {:?} follows morphology {theirs:?}; run {:?} expects {ours:?}",
                    self.name, spec.name
                ))
            }
            _ => {}
        }
        let norm = |e: &[(usize, usize)]| {
            let mut v: Vec<_> = e.iter().map(|&(i, j)| (i.min(j), i.max(j))).collect();
            v.sort_unstable();
            v.dedup();
            v
        };
        let (theirs, ours) = (norm(&self.edges), norm(&spec.graph.edges));
        if theirs != ours {
            let only = |a: &[(usize, usize)], b: &[(usize, usize)]| {
                a.iter()
                    .filter(|e| !b.contains(e))
                    .map(|(i, j)| format!("{i}-{j}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let named = self
                .morphology
                .as_ref()
                .map(|m| format!(" (morphology {m:?}, which this run does not name)"))
                .unwrap_or_default();
            return Err(format!(
                "simulator {:?} declares {} edges{named}, run {:?} has {}; only the simulator's: [{}]; only the run's: [{}]",
                self.name,
                theirs.len(),
                spec.name,
                ours.len(),
                only(&theirs, &ours),
                only(&ours, &theirs)
            ));
        }
        Ok(())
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
    fn mismatches_name_both_sides() {
        let spec = cfg().spec().unwrap();
        let mut d = AgentDecl::of_spec("mine", &spec);
        d.obs_dim = 5;
        let msg = d.check(1, &spec, None).unwrap_err();
        assert!(
            msg.contains("3 nodes × 5") && msg.contains("3 nodes × 4"),
            "{msg}"
        );
        let mut d = AgentDecl::of_spec("mine", &spec);
        d.edges = vec![(0, 1), (0, 2)];
        let msg = d.check(1, &spec, None).unwrap_err();
        assert!(msg.contains("0-2") && msg.contains("1-2"), "{msg}");
        let mut d = AgentDecl::of_spec("mine", &spec);
        d.action_choices = 3;
        let msg = d.check(1, &spec, None).unwrap_err();
        assert!(
            msg.contains("one choice among 3") && msg.contains("continuous"),
            "{msg}"
        );
        let d = AgentDecl::of_spec("mine", &spec);
        assert!(d.check(0, &spec, None).is_err());
        assert!(d.check(MAX_SLOTS + 1, &spec, None).is_err());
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
