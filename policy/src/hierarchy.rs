//! Multi-level hierarchy graphs: workers (level 0), sub-managers, one manager.
//!
//! A [`Hierarchy`] is layered: every node of level `l < top` has at least one
//! supervisor in level `l + 1` (several are allowed: clusters may overlap),
//! nodes of one level may be linked by undirected same-level edges, and the
//! top level holds exactly one node, the manager. Level 0 is the agent graph
//! of the environment.
//!
//! Hierarchy files are TOML:
//!
//! ```toml
//! # levels above the workers, bottom-up; the workers are the environment's nodes
//! [[levels]]
//! name = "sub-managers"
//! goal_period = 5            # goals this level sends are held for 5 steps
//! nodes = [
//!   { name = "torso-sm", children = ["torso"] },
//!   { name = "right-leg", children = ["thigh", "leg", "foot"] },
//!   { name = "left-leg", children = [4, 5, 6] },  # indices into the level below work too
//! ]
//! edges = [["torso-sm", "right-leg"], ["torso-sm", "left-leg"]]
//!
//! [[levels]]
//! name = "manager"
//! goal_period = 10
//! nodes = [{ name = "manager", children = "all" }]
//! ```

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

/// Errors of hierarchy construction; each names the file and the node.
#[derive(Debug, thiserror::Error)]
pub enum HierarchyError {
    /// The file does not exist.
    #[error("hierarchy file {file} does not exist")]
    Missing {
        /// The file.
        file: String,
    },
    /// The file could not be read.
    #[error("cannot read hierarchy file {file}: {cause}")]
    Io {
        /// The file.
        file: String,
        /// Why it failed.
        cause: std::io::Error,
    },
    /// The file is not valid TOML of the expected shape.
    #[error("hierarchy file {file}: {message}")]
    Parse {
        /// The file.
        file: String,
        /// What is wrong.
        message: String,
    },
    /// The hierarchy is structurally invalid.
    #[error("hierarchy {file}: node `{node}`: {message}")]
    Invalid {
        /// The file.
        file: String,
        /// The node.
        node: String,
        /// What is wrong.
        message: String,
    },
}

/// One level of a hierarchy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HierarchyLevel {
    /// Level name, for logs.
    pub name: String,
    /// Node names of this level.
    pub node_names: Vec<String>,
    /// Undirected same-level edges, each listed once.
    pub edges: Vec<(usize, usize)>,
    /// For each node, its supervisors (indices into the level above); empty on the top level.
    pub supervisors: Vec<Vec<usize>>,
    /// For each node, its children (indices into the level below); empty on level 0.
    pub children: Vec<Vec<usize>>,
    /// How many steps the goals this level sends down are held (levels >= 1; 1 = one-step goals).
    pub goal_period: usize,
}

impl HierarchyLevel {
    /// Number of nodes on this level.
    pub fn len(&self) -> usize {
        self.node_names.len()
    }
    /// True when the level has no node.
    pub fn is_empty(&self) -> bool {
        self.node_names.is_empty()
    }
}

/// A validated multi-level hierarchy; `levels[0]` are the workers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hierarchy {
    /// Levels bottom-up.
    pub levels: Vec<HierarchyLevel>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileHierarchy {
    levels: Vec<FileLevel>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileLevel {
    name: Option<String>,
    #[serde(default = "one")]
    goal_period: usize,
    nodes: Vec<FileNode>,
    #[serde(default)]
    edges: Vec<(NodeRef, NodeRef)>,
}

fn one() -> usize {
    1
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileNode {
    name: String,
    children: Children,
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum Children {
    All(String),
    List(Vec<NodeRef>),
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
enum NodeRef {
    Index(i64),
    Name(String),
}

impl std::fmt::Display for NodeRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NodeRef::Index(i) => write!(f, "{i}"),
            NodeRef::Name(n) => write!(f, "{n}"),
        }
    }
}

impl Hierarchy {
    /// Reads and validates a hierarchy file over the given workers (the environment's node names).
    pub fn from_file(path: &Path, worker_names: &[String]) -> Result<Self, HierarchyError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|cause| {
            if cause.kind() == std::io::ErrorKind::NotFound {
                HierarchyError::Missing { file: file.clone() }
            } else {
                HierarchyError::Io {
                    file: file.clone(),
                    cause,
                }
            }
        })?;
        Self::from_toml_str(&text, &file, worker_names)
    }

    /// Parses and validates a hierarchy from TOML text; `file` names the source in errors.
    pub fn from_toml_str(
        text: &str,
        file: &str,
        worker_names: &[String],
    ) -> Result<Self, HierarchyError> {
        let parsed: FileHierarchy = toml::from_str(text).map_err(|e| HierarchyError::Parse {
            file: file.to_string(),
            message: e.to_string(),
        })?;
        Self::from_parsed(parsed, file, worker_names)
    }

    fn from_parsed(
        parsed: FileHierarchy,
        file: &str,
        worker_names: &[String],
    ) -> Result<Self, HierarchyError> {
        let invalid = |node: &str, message: String| invalid_at(file, node, message);
        if parsed.levels.is_empty() {
            return Err(invalid(
                "-",
                "a hierarchy needs at least one level above the workers".into(),
            ));
        }
        // Every name of every level, with its level, to resolve references and find cycles.
        let mut level_names: Vec<Vec<String>> = vec![worker_names.to_vec()];
        for fl in &parsed.levels {
            level_names.push(fl.nodes.iter().map(|n| n.name.clone()).collect());
        }
        let mut where_is: HashMap<&str, (usize, usize)> = HashMap::new();
        for (l, names) in level_names.iter().enumerate() {
            for (i, n) in names.iter().enumerate() {
                if let Some((pl, _)) = where_is.insert(n.as_str(), (l, i)) {
                    return Err(invalid(
                        n,
                        format!("name used twice (levels {pl} and {l}); node names must be unique"),
                    ));
                }
            }
        }
        let resolved = resolve_children(&parsed, file, &level_names, &where_is)?;
        if let Some(cycle) = find_cycle(&level_names, &resolved) {
            return Err(invalid(
                &cycle[0],
                format!("cycle in supervision: {}", cycle.join(" -> ")),
            ));
        }
        check_layering(&resolved, file, &level_names)?;
        let mut levels = vec![HierarchyLevel {
            name: "workers".into(),
            node_names: worker_names.to_vec(),
            edges: Vec::new(),
            supervisors: Vec::new(),
            children: vec![Vec::new(); worker_names.len()],
            goal_period: 1,
        }];
        for (li, fl) in parsed.levels.iter().enumerate() {
            let level = li + 1;
            let mut edges = Vec::new();
            for (a, b) in &fl.edges {
                let ra = resolve(a, level, &level_names, &where_is)
                    .map_err(|m| invalid(&a.to_string(), format!("edge endpoint: {m}")))?;
                let rb = resolve(b, level, &level_names, &where_is)
                    .map_err(|m| invalid(&b.to_string(), format!("edge endpoint: {m}")))?;
                for (r, name) in [(ra, a), (rb, b)] {
                    if r.0 != level {
                        return Err(invalid(
                            &name.to_string(),
                            format!(
                                "edges of level {level} must join nodes of level {level}, not level {}",
                                r.0
                            ),
                        ));
                    }
                }
                edges.push((ra.1, rb.1));
            }
            levels.push(HierarchyLevel {
                name: fl.name.clone().unwrap_or_else(|| format!("level-{level}")),
                node_names: level_names[level].clone(),
                edges,
                supervisors: Vec::new(),
                children: resolved[li]
                    .iter()
                    .map(|refs| refs.iter().map(|r| r.1).collect())
                    .collect(),
                goal_period: fl.goal_period,
            });
        }
        Self::from_levels(levels, file)
    }

    /// Builds and validates a hierarchy from levels whose `children` are set;
    /// `supervisors` are derived. `source` names the origin in errors.
    pub fn from_levels(
        mut levels: Vec<HierarchyLevel>,
        source: &str,
    ) -> Result<Self, HierarchyError> {
        let invalid = |node: &str, message: String| HierarchyError::Invalid {
            file: source.to_string(),
            node: node.to_string(),
            message,
        };
        let top = levels.len() - 1;
        if levels[top].len() != 1 {
            return Err(invalid(
                &levels[top].name.clone(),
                format!(
                    "the top level must hold exactly one node (the manager), it holds {}",
                    levels[top].len()
                ),
            ));
        }
        for level in levels.iter_mut() {
            level.supervisors = vec![Vec::new(); level.len()];
        }
        for l in 1..levels.len() {
            if levels[l].goal_period == 0 {
                return Err(invalid(
                    &levels[l].name.clone(),
                    "goal_period must be at least 1".into(),
                ));
            }
            let below = levels[l - 1].len();
            for k in 0..levels[l].len() {
                let mut seen = Vec::new();
                for c in levels[l].children[k].clone() {
                    if c >= below {
                        return Err(invalid(
                            &levels[l].node_names[k].clone(),
                            format!(
                                "child index {c} out of range: level {} has {below} nodes",
                                l - 1
                            ),
                        ));
                    }
                    if seen.contains(&c) {
                        return Err(invalid(
                            &levels[l].node_names[k].clone(),
                            format!("child `{}` listed twice", levels[l - 1].node_names[c]),
                        ));
                    }
                    seen.push(c);
                    levels[l - 1].supervisors[c].push(k);
                }
            }
        }
        #[allow(clippy::needless_range_loop)] // `l` names the level in messages
        for l in 0..levels.len() {
            let n = levels[l].len();
            let mut edges = Vec::new();
            for &(a, b) in &levels[l].edges {
                if a >= n || b >= n {
                    return Err(invalid(
                        &levels[l].name.clone(),
                        format!("edge ({a}, {b}) out of range: level {l} has {n} nodes"),
                    ));
                }
                if a == b {
                    return Err(invalid(
                        &levels[l].node_names[a].clone(),
                        "edge from a node to itself".into(),
                    ));
                }
                let e = (a.min(b), a.max(b));
                if !edges.contains(&e) {
                    edges.push(e);
                }
            }
            levels[l].edges = edges;
            if l < top {
                for i in 0..n {
                    if levels[l].supervisors[i].is_empty() {
                        let what = if l == 0 { "worker" } else { "sub-manager" };
                        return Err(invalid(
                            &levels[l].node_names[i].clone(),
                            format!("{what} on level {l} has no supervisor"),
                        ));
                    }
                }
            }
        }
        Ok(Hierarchy { levels })
    }

    /// The clustering hierarchy: one sub-manager per community (complete graph
    /// among them), one manager over all sub-managers.
    pub fn communities(
        worker_names: &[String],
        worker_edges: &[(usize, usize)],
        communities: &[usize],
        goal_periods: [usize; 2],
    ) -> Result<Self, HierarchyError> {
        let k = communities.iter().copied().max().map_or(0, |m| m + 1);
        let mut children = vec![Vec::new(); k];
        for (i, &c) in communities.iter().enumerate() {
            children[c].push(i);
        }
        let mut sm_edges = Vec::new();
        for a in 0..k {
            for b in a + 1..k {
                sm_edges.push((a, b));
            }
        }
        let levels = vec![
            Self::worker_level(worker_names, worker_edges),
            HierarchyLevel {
                name: "sub-managers".into(),
                node_names: (0..k).map(|c| format!("community-{c}")).collect(),
                edges: sm_edges,
                supervisors: Vec::new(),
                children,
                goal_period: goal_periods[0],
            },
            HierarchyLevel {
                name: "manager".into(),
                node_names: vec!["manager".into()],
                edges: Vec::new(),
                supervisors: Vec::new(),
                children: vec![(0..k).collect()],
                goal_period: goal_periods[1],
            },
        ];
        Self::from_levels(levels, "<communities>")
    }

    /// Two levels: every worker under one manager.
    pub fn two_level(
        worker_names: &[String],
        worker_edges: &[(usize, usize)],
        goal_period: usize,
    ) -> Result<Self, HierarchyError> {
        let levels = vec![
            Self::worker_level(worker_names, worker_edges),
            HierarchyLevel {
                name: "manager".into(),
                node_names: vec!["manager".into()],
                edges: Vec::new(),
                supervisors: Vec::new(),
                children: vec![(0..worker_names.len()).collect()],
                goal_period,
            },
        ];
        Self::from_levels(levels, "<two-level>")
    }

    /// A single level of workers (flat models).
    pub fn flat(worker_names: &[String], worker_edges: &[(usize, usize)]) -> Self {
        let mut l = Self::worker_level(worker_names, worker_edges);
        l.supervisors = vec![Vec::new(); worker_names.len()];
        Hierarchy { levels: vec![l] }
    }

    fn worker_level(names: &[String], edges: &[(usize, usize)]) -> HierarchyLevel {
        HierarchyLevel {
            name: "workers".into(),
            node_names: names.to_vec(),
            edges: edges.to_vec(),
            supervisors: Vec::new(),
            children: vec![Vec::new(); names.len()],
            goal_period: 1,
        }
    }

    /// Replaces the worker edges (the environment's agent graph) and re-validates.
    pub fn with_worker_edges(mut self, edges: &[(usize, usize)]) -> Result<Self, HierarchyError> {
        self.levels[0].edges = edges.to_vec();
        if self.levels.len() == 1 {
            return Ok(self);
        }
        Self::from_levels(self.levels, "<hierarchy>")
    }

    /// Overrides the goal periods of levels 1.. (one value per level above the workers).
    pub fn set_goal_periods(&mut self, periods: &[usize]) -> Result<(), HierarchyError> {
        if periods.len() != self.levels.len() - 1 {
            return Err(HierarchyError::Invalid {
                file: "<config>".into(),
                node: "goal_periods".into(),
                message: format!(
                    "{} values given but the hierarchy has {} levels above the workers",
                    periods.len(),
                    self.levels.len() - 1
                ),
            });
        }
        for (l, &p) in periods.iter().enumerate() {
            if p == 0 {
                return Err(HierarchyError::Invalid {
                    file: "<config>".into(),
                    node: "goal_periods".into(),
                    message: "a goal period must be at least 1".into(),
                });
            }
            self.levels[l + 1].goal_period = p;
        }
        Ok(())
    }

    /// Number of levels, workers included.
    pub fn num_levels(&self) -> usize {
        self.levels.len()
    }
}

fn resolve(
    r: &NodeRef,
    default_level: usize,
    level_names: &[Vec<String>],
    where_is: &HashMap<&str, (usize, usize)>,
) -> Result<(usize, usize), String> {
    match r {
        NodeRef::Index(i) => {
            let n = level_names[default_level].len();
            if *i < 0 || *i as usize >= n {
                Err(format!(
                    "index {i} out of range: level {default_level} has {n} nodes (0..{})",
                    n.saturating_sub(1)
                ))
            } else {
                Ok((default_level, *i as usize))
            }
        }
        NodeRef::Name(name) => where_is
            .get(name.as_str())
            .copied()
            .ok_or_else(|| "no node of that name".to_string()),
    }
}

/// Finds a cycle in the parent -> child relation, returning the node names along it.
fn find_cycle(
    level_names: &[Vec<String>],
    resolved: &[Vec<Vec<(usize, usize)>>],
) -> Option<Vec<String>> {
    // 0 = unvisited, 1 = on stack, 2 = done
    let mut state: HashMap<(usize, usize), u8> = HashMap::new();
    fn children_of(
        node: (usize, usize),
        resolved: &[Vec<Vec<(usize, usize)>>],
    ) -> &[(usize, usize)] {
        if node.0 == 0 {
            &[]
        } else {
            &resolved[node.0 - 1][node.1]
        }
    }
    fn dfs(
        node: (usize, usize),
        resolved: &[Vec<Vec<(usize, usize)>>],
        state: &mut HashMap<(usize, usize), u8>,
        stack: &mut Vec<(usize, usize)>,
    ) -> Option<Vec<(usize, usize)>> {
        state.insert(node, 1);
        stack.push(node);
        for &c in children_of(node, resolved) {
            match state.get(&c).copied().unwrap_or(0) {
                1 => {
                    let start = stack.iter().position(|&n| n == c).unwrap_or(0);
                    let mut cyc = stack[start..].to_vec();
                    cyc.push(c);
                    return Some(cyc);
                }
                0 => {
                    if let Some(c) = dfs(c, resolved, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(node, 2);
        None
    }
    for (l, names) in level_names.iter().enumerate().skip(1) {
        for i in 0..names.len() {
            if state.get(&(l, i)).copied().unwrap_or(0) == 0 {
                let mut stack = Vec::new();
                if let Some(cyc) = dfs((l, i), resolved, &mut state, &mut stack) {
                    return Some(
                        cyc.iter()
                            .map(|&(l, i)| level_names[l][i].clone())
                            .collect(),
                    );
                }
            }
        }
    }
    None
}

/// A hierarchy-file error at `node`.
fn invalid_at(file: &str, node: &str, message: String) -> HierarchyError {
    HierarchyError::Invalid {
        file: file.to_string(),
        node: node.to_string(),
        message,
    }
}

/// Per level above the workers, per node, its children as (level, index).
type ResolvedChildren = Vec<Vec<Vec<(usize, usize)>>>;

/// Each node's children as (level, index) pairs. A reference to the same
/// or a higher level is kept for [`find_cycle`] and the layering check to
/// name (a cycle when it closes one, a level skip otherwise).
fn resolve_children(
    parsed: &FileHierarchy,
    file: &str,
    level_names: &[Vec<String>],
    where_is: &HashMap<&str, (usize, usize)>,
) -> Result<ResolvedChildren, HierarchyError> {
    let invalid = |node: &str, message: String| invalid_at(file, node, message);
    let mut resolved: ResolvedChildren = Vec::new();
    for (li, fl) in parsed.levels.iter().enumerate() {
        let level = li + 1;
        let mut per_node = Vec::new();
        for node in &fl.nodes {
            let refs: Vec<(usize, usize)> = match &node.children {
                Children::All(s) if s == "all" => (0..level_names[level - 1].len())
                    .map(|i| (level - 1, i))
                    .collect(),
                Children::All(s) => {
                    return Err(invalid(
                        &node.name,
                        format!("children = \"{s}\": expected a list or \"all\""),
                    ))
                }
                Children::List(list) => {
                    let mut out = Vec::new();
                    for r in list {
                        out.push(
                            resolve(r, level - 1, level_names, where_is)
                                .map_err(|m| invalid(&node.name, format!("child `{r}`: {m}")))?,
                        );
                    }
                    out
                }
            };
            if refs.is_empty() {
                return Err(invalid(&node.name, "has no children".into()));
            }
            per_node.push(refs);
        }
        resolved.push(per_node);
    }
    Ok(resolved)
}

/// Children must be on the level right below their supervisor.
fn check_layering(
    resolved: &ResolvedChildren,
    file: &str,
    level_names: &[Vec<String>],
) -> Result<(), HierarchyError> {
    let invalid = |node: &str, message: String| invalid_at(file, node, message);
    // Layering: children must be on the level right below.
    for (li, per_node) in resolved.iter().enumerate() {
        let level = li + 1;
        for (ni, refs) in per_node.iter().enumerate() {
            for &(cl, ci) in refs {
                if cl != level - 1 {
                    return Err(invalid(
                        &level_names[level][ni],
                        format!(
                            "child `{}` is on level {cl}, but children must be on level {} (the level right below)",
                            level_names[cl][ci],
                            level - 1
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn workers(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("w{i}")).collect()
    }

    #[test]
    fn parses_overlapping_memberships() {
        let text = r#"
            [[levels]]
            goal_period = 5
            nodes = [{ name = "a", children = ["w0", "w1"] }, { name = "b", children = [1, 2] }]
            edges = [["a", "b"]]
            [[levels]]
            goal_period = 10
            nodes = [{ name = "m", children = "all" }]
        "#;
        let h = Hierarchy::from_toml_str(text, "t.toml", &workers(3)).unwrap();
        assert_eq!(h.num_levels(), 3);
        assert_eq!(h.levels[0].supervisors[1], vec![0, 1]);
        assert_eq!(h.levels[1].edges, vec![(0, 1)]);
        assert_eq!(h.levels[2].children[0], vec![0, 1]);
        assert_eq!(h.levels[1].goal_period, 5);
    }

    #[test]
    fn worker_without_supervisor_is_named() {
        let text = r#"
            [[levels]]
            nodes = [{ name = "m", children = ["w0", "w1"] }]
        "#;
        let err = Hierarchy::from_toml_str(text, "h.toml", &workers(3)).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("h.toml") && msg.contains("`w2`") && msg.contains("no supervisor"),
            "{msg}"
        );
    }

    #[test]
    fn index_out_of_range_is_named() {
        let text = r#"
            [[levels]]
            nodes = [{ name = "m", children = [0, 1, 7] }]
        "#;
        let msg = Hierarchy::from_toml_str(text, "h.toml", &workers(3))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("`m`") && msg.contains("index 7 out of range"),
            "{msg}"
        );
    }

    #[test]
    fn cycle_is_named() {
        let text = r#"
            [[levels]]
            nodes = [{ name = "a", children = ["w0", "b"] }, { name = "b", children = ["a", "w1"] }]
            [[levels]]
            nodes = [{ name = "m", children = "all" }]
        "#;
        let msg = Hierarchy::from_toml_str(text, "h.toml", &workers(2))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("cycle") && msg.contains("a -> b -> a"),
            "{msg}"
        );
    }

    #[test]
    fn unknown_key_and_name_are_refused() {
        let text = r#"
            [[levels]]
            nodes = [{ name = "m", children = "all" }]
            goal_perod = 3
        "#;
        let msg = Hierarchy::from_toml_str(text, "h.toml", &workers(2))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("h.toml") && msg.contains("goal_perod"),
            "{msg}"
        );
        let text = r#"
            [[levels]]
            nodes = [{ name = "m", children = ["w0", "wx"] }]
        "#;
        let msg = Hierarchy::from_toml_str(text, "h.toml", &workers(2))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("`wx`") && msg.contains("no node of that name"),
            "{msg}"
        );
    }

    #[test]
    fn top_must_be_single_manager() {
        let text = r#"
            [[levels]]
            nodes = [{ name = "a", children = ["w0"] }, { name = "b", children = ["w1"] }]
        "#;
        let msg = Hierarchy::from_toml_str(text, "h.toml", &workers(2))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("exactly one node"), "{msg}");
    }

    #[test]
    fn communities_builds_one_submanager_each() {
        let h = Hierarchy::communities(&workers(4), &[(0, 1)], &[0, 0, 1, 1], [5, 10]).unwrap();
        assert_eq!(h.levels[1].children, vec![vec![0, 1], vec![2, 3]]);
        assert_eq!(h.levels[1].edges, vec![(0, 1)]);
        assert_eq!(h.levels[2].children, vec![vec![0, 1]]);
        assert_eq!((h.levels[1].goal_period, h.levels[2].goal_period), (5, 10));
    }
}
