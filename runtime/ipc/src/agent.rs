//! The agent a simulator declares when it joins a run ([`AgentDecl`]): its
//! codec to and from a [`JoinRequest`] and its edge payload, and the check
//! against the agent the run expects (the error names both sides).

use fgrl_sim::{ActionSpace, EnvSpec};

use crate::protocol::{get_name, put_name, JoinRequest, MAX_SLOTS};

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
                2 * u64::from(req.num_edges)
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
    use fgrl_sim::AgentGraph;

    fn spec() -> EnvSpec {
        EnvSpec {
            name: "chain".into(),
            graph: AgentGraph {
                node_names: (0..3).map(|i| format!("n{i}")).collect(),
                edges: vec![(0, 1), (1, 2)],
                node_features: vec![],
                feature_dim: 0,
            },
            obs_dim: 4,
            state_dim: 4,
            action_space: ActionSpace::Continuous { dim: 2 },
            max_steps: 10,
        }
    }

    #[test]
    fn a_declaration_survives_the_wire() {
        let spec = spec();
        let decl = AgentDecl::of_spec("mine", &spec);
        let mut req = JoinRequest::default();
        let edges = decl.write(&mut req);
        let back = AgentDecl::read(&req, &edges).unwrap();
        assert_eq!(back, decl);
        back.check(4, &spec, None).unwrap();
        assert!(AgentDecl::read(&req, &edges[1..]).is_err());
    }

    #[test]
    fn mismatches_name_both_sides() {
        let spec = spec();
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
}
