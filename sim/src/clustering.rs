//! The synthetic graph clustering task.
//!
//! A community graph with β communities of N_β nodes each ([`CommunityGraph`]);
//! every node carries a label in `0..β` and moves it left / stays / moves it
//! right each step (periodic, all nodes at once). The episode ends when the
//! labels reproduce the communities up to a permutation of labels, or after
//! `T` steps.
//!
//! # Reward
//! 0 on every step but the last; on the last step (termination or truncation)
//! after `t` steps
//!
//! `R = -(L_cut + L_orth) + (T - t)`,
//! `L_cut = -tr(CᵀÃC) / den`, `L_orth = ‖CᵀC/‖CᵀC‖_F - I_β/√β‖_F`,
//!
//! with `C` the N×β one-hot label matrix and `Ã = D^-1/2 A D^-1/2`. The paper
//! writes `den = tr(CᵀD̃C)` with `D̃` the degree matrix of `Ã`; the reference
//! code divides by `tr(CᵀDC)` with the *raw* degrees. Since every row of `C` is
//! one-hot, both are constants: `vol(G) = Σ_i d_i` for the code's choice (the
//! default, [`CutDenominator::Volume`]) and `Σ_ij Ã_ij` for the paper's
//! ([`CutDenominator::NormalizedDegree`]). Solving after `t` steps earns the
//! bonus `T - t`; truncation at `t = T` earns none.

use std::collections::BTreeSet;
use std::f64::consts::TAU;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::metrics::nmi;
use crate::{ActionSpace, AgentGraph, Env, EnvSpec, EpisodeStats, SimError, StepOutcome};

/// Default episode length `T`.
pub const DEFAULT_MAX_STEPS: usize = 50;

/// How many consecutive seeds [`CommunityGraph::try_generate`] tries before
/// giving up on finding a graph without isolated nodes.
pub const MAX_GENERATION_ATTEMPTS: u64 = 10_000;

/// Path reported in errors for graphs that do not come from a file.
const INLINE_PATH: &str = "<inline>";

/// A graph with ground-truth communities and 2-D node coordinates.
///
/// # JSON format
/// The layout of the reference file `clustering-b2n10-graph.json`, one object:
/// ```json
/// {
///   "source": "free text (optional)",
///   "n_nodes": 4,
///   "community_of_node": [0, 0, 1, 1],
///   "undirected_edges": [[0, 1], [1, 2], [2, 3]],
///   "degrees": [1, 2, 2, 1],
///   "coords_float32": [[-2.0, 0.1], [-1.5, 0.0], [1.5, 0.0], [2.0, -0.1]]
/// }
/// ```
/// `n_nodes`, `community_of_node`, `undirected_edges` and `coords_float32` are
/// required; `degrees` is optional and, when present, must match the edges;
/// other keys are rejected. Community labels must be `0..β` with every
/// community non-empty; each undirected edge is listed once, in either
/// orientation (duplicates and self loops are errors); no node may be
/// isolated. Edges are stored as `(min, max)`, sorted.
#[derive(Clone, Debug, PartialEq)]
pub struct CommunityGraph {
    /// Number of nodes N.
    pub num_nodes: usize,
    /// Ground-truth community of each node, in `0..β`.
    pub communities: Vec<usize>,
    /// Node coordinates (the static node features).
    pub coords: Vec<[f32; 2]>,
    /// Undirected edges `(i, j)`, `i < j`, sorted, each listed once.
    pub edges: Vec<(usize, usize)>,
    /// Free-text provenance (generator parameters and the seed actually used).
    pub source: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct GraphFileIn {
    source: Option<String>,
    n_nodes: Option<usize>,
    community_of_node: Option<Vec<usize>>,
    undirected_edges: Option<Vec<(usize, usize)>>,
    degrees: Option<Vec<usize>>,
    coords_float32: Option<Vec<[f32; 2]>>,
}

#[derive(Serialize)]
struct GraphFileOut<'a> {
    #[serde(skip_serializing_if = "Option::is_none")]
    source: Option<&'a str>,
    n_nodes: usize,
    community_of_node: &'a [usize],
    undirected_edges: &'a [(usize, usize)],
    degrees: Vec<usize>,
    coords_float32: &'a [[f32; 2]],
}

fn format_err(path: &str, message: impl Into<String>) -> SimError {
    SimError::GraphFormat {
        path: path.to_string(),
        message: message.into(),
    }
}

fn bad_param(field: &str, message: impl Into<String>) -> SimError {
    SimError::BadParameter {
        field: field.to_string(),
        message: message.into(),
    }
}

impl CommunityGraph {
    /// Centre of community `k` for a graph of `beta` communities and
    /// `num_nodes` nodes: radius √N at angle 2π(k+1)/β. This is pygsp's
    /// indexing (`np.arange(1, Nc + 1)`), the same set of centres as 2πk/β
    /// with community k at the next position; it is what the reference graph
    /// file shows (community 0 around (−√N, 0) for β = 2).
    pub fn community_centre(beta: usize, num_nodes: usize, k: usize) -> [f64; 2] {
        let radius = (num_nodes as f64).sqrt();
        let angle = TAU * (k + 1) as f64 / beta as f64;
        [radius * angle.cos(), radius * angle.sin()]
    }

    /// Number of inter-community edges the generator draws:
    /// `int((N² − Σ size²) / (2N))` (pygsp's default world density 1/N),
    /// computed in exact integer arithmetic.
    pub fn inter_edge_count(beta: usize, n_beta: usize) -> usize {
        let n = beta * n_beta;
        (n * n - beta * n_beta * n_beta) / (2 * n)
    }

    /// Intra-community connection radius ε = √(2√N)/2.
    pub fn epsilon(num_nodes: usize) -> f64 {
        (2.0 * (num_nodes as f64).sqrt()).sqrt() / 2.0
    }

    /// Generates pygsp's community graph (see [`Self::try_generate`]).
    ///
    /// # Panics
    /// Where [`Self::try_generate`] returns an error.
    pub fn generate(beta: usize, n_beta: usize, seed: u64) -> Self {
        Self::try_generate(beta, n_beta, seed).unwrap_or_else(|e| panic!("{e}"))
    }

    /// Generates a community graph the way pygsp's `graphs.Community` does
    /// with equal community sizes and default densities, with the random
    /// stream of `ChaCha8Rng::seed_from_u64(seed)` (so not pygsp's exact
    /// graphs): N = β·N_β nodes, node i in community ⌊i/N_β⌋; each node at its
    /// [centre](Self::community_centre) plus √N_β·r·(cos 2πθ, sin 2πθ), with
    /// r then θ drawn uniform in [0, 1) node by node; an edge between every
    /// two nodes of a community at distance ≤ [ε](Self::epsilon); then
    /// [`Self::inter_edge_count`] distinct inter-community edges, drawing
    /// random node pairs and keeping those in different communities. While
    /// any node is isolated the graph is regenerated with seed + 1, seed + 2,
    /// …; the seed used is recorded in `source`.
    ///
    /// Errors: `beta < 2`, `n_beta < 2`, or no isolated-free graph within
    /// [`MAX_GENERATION_ATTEMPTS`] seeds.
    pub fn try_generate(beta: usize, n_beta: usize, seed: u64) -> Result<Self, SimError> {
        if beta < 2 {
            return Err(bad_param("beta", format!("{beta}; need at least 2")));
        }
        if n_beta < 2 {
            return Err(bad_param("n_beta", format!("{n_beta}; need at least 2")));
        }
        if beta
            .checked_mul(n_beta)
            .and_then(|n| n.checked_mul(n))
            .is_none()
        {
            return Err(bad_param("n_beta", "beta * n_beta is too large"));
        }
        for attempt in 0..MAX_GENERATION_ATTEMPTS {
            let used = seed.wrapping_add(attempt);
            let mut graph = Self::generate_once(beta, n_beta, used);
            if graph.isolated_nodes().is_empty() {
                graph.source = Some(format!(
                    "fgrl-sim CommunityGraph::generate(beta={beta}, n_beta={n_beta}, seed={seed}), \
                     used seed {used}"
                ));
                return Ok(graph);
            }
        }
        Err(bad_param(
            "n_beta",
            format!(
                "no graph without isolated nodes for beta={beta}, n_beta={n_beta} \
                 in seeds {seed}..{seed}+{MAX_GENERATION_ATTEMPTS}"
            ),
        ))
    }

    fn generate_once(beta: usize, n_beta: usize, seed: u64) -> Self {
        let n = beta * n_beta;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let communities: Vec<usize> = (0..n).map(|i| i / n_beta).collect();
        let spread = (n_beta as f64).sqrt();
        let pos: Vec<[f64; 2]> = communities
            .iter()
            .map(|&k| {
                let r: f64 = rng.random();
                let theta: f64 = rng.random();
                let c = Self::community_centre(beta, n, k);
                let a = TAU * theta;
                [c[0] + spread * r * a.cos(), c[1] + spread * r * a.sin()]
            })
            .collect();

        let eps = Self::epsilon(n);
        let mut edges = BTreeSet::new();
        for k in 0..beta {
            let lo = k * n_beta;
            for i in lo..lo + n_beta {
                for j in i + 1..lo + n_beta {
                    let (dx, dy) = (pos[i][0] - pos[j][0], pos[i][1] - pos[j][1]);
                    if (dx * dx + dy * dy).sqrt() <= eps {
                        edges.insert((i, j));
                    }
                }
            }
        }

        let wanted = Self::inter_edge_count(beta, n_beta);
        let mut inter = BTreeSet::new();
        while inter.len() < wanted {
            let a = rng.random_range(0..n);
            let b = rng.random_range(0..n);
            if communities[a] != communities[b] {
                inter.insert((a.min(b), a.max(b)));
            }
        }
        edges.extend(inter);

        CommunityGraph {
            num_nodes: n,
            communities,
            coords: pos.iter().map(|p| [p[0] as f32, p[1] as f32]).collect(),
            edges: edges.into_iter().collect(),
            source: None,
        }
    }

    /// Number of communities β (`max label + 1`; 0 for an empty graph).
    pub fn num_communities(&self) -> usize {
        self.communities.iter().max().map_or(0, |&m| m + 1)
    }

    /// Number of nodes of each community.
    pub fn community_sizes(&self) -> Vec<usize> {
        let mut sizes = vec![0; self.num_communities()];
        for &c in &self.communities {
            sizes[c] += 1;
        }
        sizes
    }

    /// The nodes of each community, ascending.
    pub fn community_members(&self) -> Vec<Vec<usize>> {
        let mut members = vec![Vec::new(); self.num_communities()];
        for (i, &c) in self.communities.iter().enumerate() {
            members[c].push(i);
        }
        members
    }

    /// Degree of every node (edges with out-of-range ends are skipped).
    pub fn degrees(&self) -> Vec<usize> {
        let mut deg = vec![0; self.num_nodes];
        for &(i, j) in &self.edges {
            if i < self.num_nodes && j < self.num_nodes {
                deg[i] += 1;
                deg[j] += 1;
            }
        }
        deg
    }

    /// Nodes without edges.
    pub fn isolated_nodes(&self) -> Vec<usize> {
        self.degrees()
            .iter()
            .enumerate()
            .filter(|(_, &d)| d == 0)
            .map(|(i, _)| i)
            .collect()
    }

    /// Checks the invariants listed on the type (lengths, community labels,
    /// edges in range, no self loops or duplicates, no isolated node, finite
    /// coordinates); the error names the offending field and node or edge.
    pub fn validate(&self) -> Result<(), SimError> {
        self.check().map_err(|m| format_err(INLINE_PATH, m))
    }

    fn check(&self) -> Result<(), String> {
        let n = self.num_nodes;
        if n == 0 {
            return Err("n_nodes is 0".into());
        }
        if self.communities.len() != n {
            return Err(format!(
                "community_of_node has {} entries, n_nodes is {n}",
                self.communities.len()
            ));
        }
        if self.coords.len() != n {
            return Err(format!(
                "coords_float32 has {} entries, n_nodes is {n}",
                self.coords.len()
            ));
        }
        if let Some(i) = self
            .coords
            .iter()
            .position(|c| !c[0].is_finite() || !c[1].is_finite())
        {
            return Err(format!("coords_float32[{i}] (node {i}) is not finite"));
        }
        if let Some(i) = self.communities.iter().position(|&c| c >= n) {
            return Err(format!(
                "community_of_node[{i}] = {}: community label of node {i} must be < n_nodes = {n}",
                self.communities[i]
            ));
        }
        let sizes = self.community_sizes();
        if let Some(k) = sizes.iter().position(|&s| s == 0) {
            return Err(format!(
                "community_of_node: community {k} has no nodes (labels must be 0..{} with none empty)",
                sizes.len()
            ));
        }
        let mut sorted = Vec::with_capacity(self.edges.len());
        for (e, &(i, j)) in self.edges.iter().enumerate() {
            if i >= n || j >= n {
                let bad = if i >= n { i } else { j };
                return Err(format!(
                    "undirected_edges[{e}] = [{i}, {j}]: node {bad} out of range (n_nodes = {n})"
                ));
            }
            if i == j {
                return Err(format!(
                    "undirected_edges[{e}] = [{i}, {j}]: self loop on node {i}"
                ));
            }
            sorted.push((i.min(j), i.max(j), e));
        }
        sorted.sort_unstable();
        for w in sorted.windows(2) {
            if (w[0].0, w[0].1) == (w[1].0, w[1].1) {
                return Err(format!(
                    "undirected_edges[{}] and [{}]: edge ({}, {}) listed twice",
                    w[0].2, w[1].2, w[0].0, w[0].1
                ));
            }
        }
        if let Some(&i) = self.isolated_nodes().first() {
            return Err(format!("undirected_edges: node {i} is isolated (no edges)"));
        }
        Ok(())
    }

    /// Parses the JSON format described on the type.
    pub fn from_json_str(text: &str) -> Result<Self, SimError> {
        Self::parse(text, INLINE_PATH)
    }

    /// Reads a graph file in the JSON format described on the type.
    pub fn from_json_file(path: impl AsRef<Path>) -> Result<Self, SimError> {
        let path = path.as_ref();
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|cause| {
            if cause.kind() == std::io::ErrorKind::NotFound {
                SimError::Missing {
                    what: "graph file",
                    path: shown.clone(),
                }
            } else {
                SimError::GraphIo {
                    path: shown.clone(),
                    cause,
                }
            }
        })?;
        Self::parse(&text, &shown)
    }

    fn parse(text: &str, path: &str) -> Result<Self, SimError> {
        let raw: GraphFileIn =
            serde_json::from_str(text).map_err(|e| format_err(path, e.to_string()))?;
        let missing = |field: &str| format_err(path, format!("missing field `{field}`"));
        let num_nodes = raw.n_nodes.ok_or_else(|| missing("n_nodes"))?;
        let communities = raw
            .community_of_node
            .ok_or_else(|| missing("community_of_node"))?;
        let edges = raw
            .undirected_edges
            .ok_or_else(|| missing("undirected_edges"))?;
        let coords = raw
            .coords_float32
            .ok_or_else(|| missing("coords_float32"))?;
        let mut graph = CommunityGraph {
            num_nodes,
            communities,
            coords,
            edges,
            source: raw.source,
        };
        graph.check().map_err(|m| format_err(path, m))?;
        if let Some(given) = raw.degrees {
            if given.len() != num_nodes {
                return Err(format_err(
                    path,
                    format!(
                        "degrees has {} entries, n_nodes is {num_nodes}",
                        given.len()
                    ),
                ));
            }
            let actual = graph.degrees();
            if let Some(i) = (0..num_nodes).find(|&i| given[i] != actual[i]) {
                return Err(format_err(
                    path,
                    format!(
                        "degrees[{i}] = {} but node {i} has {} edges",
                        given[i], actual[i]
                    ),
                ));
            }
        }
        for e in &mut graph.edges {
            *e = (e.0.min(e.1), e.0.max(e.1));
        }
        graph.edges.sort_unstable();
        Ok(graph)
    }

    /// Writes the JSON format described on the type (with `degrees`).
    pub fn to_json(&self) -> String {
        let out = GraphFileOut {
            source: self.source.as_deref(),
            n_nodes: self.num_nodes,
            community_of_node: &self.communities,
            undirected_edges: &self.edges,
            degrees: self.degrees(),
            coords_float32: &self.coords,
        };
        serde_json::to_string_pretty(&out).expect("graph serialises")
    }

    /// Writes [`Self::to_json`] to `path`.
    pub fn write_json_file(&self, path: impl AsRef<Path>) -> Result<(), SimError> {
        let path = path.as_ref();
        std::fs::write(path, self.to_json() + "\n").map_err(|cause| SimError::GraphIo {
            path: path.display().to_string(),
            cause,
        })
    }
}

/// Which constant divides `tr(CᵀÃC)` in the cut loss (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CutDenominator {
    /// `tr(CᵀDC) = vol(G) = Σ_i d_i`, raw degrees: the reference code.
    #[default]
    Volume,
    /// `tr(CᵀD̃C) = Σ_ij Ã_ij`, `D̃` the degree matrix of `Ã`: the paper's formula.
    NormalizedDegree,
}

fn default_max_steps() -> usize {
    DEFAULT_MAX_STEPS
}

/// Configuration of the clustering environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClusteringConfig {
    /// Number of communities β (also the number of labels).
    pub beta: usize,
    /// Nodes per community N_β.
    pub n_beta: usize,
    /// Graph generator seed (ignored with `graph_file`).
    pub seed: u64,
    /// Load the graph from this JSON file (see [`CommunityGraph`]) instead
    /// of generating it; `beta` must equal its number of communities and
    /// `beta * n_beta` its number of nodes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub graph_file: Option<PathBuf>,
    /// Episode length T.
    #[serde(default = "default_max_steps")]
    pub max_steps: usize,
    /// Denominator of the cut loss.
    #[serde(default)]
    pub cut_denominator: CutDenominator,
    /// Factor on the node coordinates in observations and node features
    /// (1 = the reference's raw coordinates, which reach about ±2·sqrt(N)).
    #[serde(default = "unit_scale")]
    pub coordinate_scale: f32,
    /// Divide the coordinates by their largest absolute value so that they lie
    /// in [-1, 1] like the label one-hot (replaces `coordinate_scale`).
    #[serde(default)]
    pub normalize_coordinates: bool,
}

fn unit_scale() -> f32 {
    1.0
}

impl ClusteringConfig {
    /// A generated-graph configuration with the default T and reward.
    pub fn new(beta: usize, n_beta: usize, seed: u64) -> Self {
        ClusteringConfig {
            beta,
            n_beta,
            seed,
            graph_file: None,
            max_steps: DEFAULT_MAX_STEPS,
            cut_denominator: CutDenominator::Volume,
            coordinate_scale: 1.0,
            normalize_coordinates: false,
        }
    }
}

/// The two MinCut terms of a partition.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MinCutLosses {
    /// `L_cut = -tr(CᵀÃC) / den`, in [-1, 0] with the paper's denominator.
    pub cut: f64,
    /// `L_orth = ‖CᵀC/‖CᵀC‖_F − I_β/√β‖_F`, in [0, √(2 − 2/√β)].
    pub orth: f64,
}

impl MinCutLosses {
    /// `-(L_cut + L_orth)`: the final reward before the time bonus.
    pub fn reward(&self) -> f64 {
        -(self.cut + self.orth)
    }
}

#[derive(Clone, Debug)]
struct Shared {
    graph: CommunityGraph,
    spec: EnvSpec,
    beta: usize,
    /// `(i, j, 1/√(d_i d_j))` per undirected edge.
    weighted_edges: Vec<(usize, usize, f64)>,
    /// `Σ_i d_i`.
    volume: f64,
    /// `Σ_ij Ã_ij`.
    normalized_sum: f64,
}

/// Sentinel for "no label yet" in the solved check.
const NONE: usize = usize::MAX;

impl Shared {
    /// True when every community is single-labelled and the communities'
    /// labels are distinct. `scratch` holds at least 2β entries.
    fn solved(&self, labels: &[usize], scratch: &mut [usize]) -> bool {
        let (comm_label, seen) = scratch[..2 * self.beta].split_at_mut(self.beta);
        comm_label.fill(NONE);
        seen.fill(0);
        for (&l, &c) in labels.iter().zip(&self.graph.communities) {
            if comm_label[c] == NONE {
                if seen[l] != 0 {
                    return false;
                }
                seen[l] = 1;
                comm_label[c] = l;
            } else if comm_label[c] != l {
                return false;
            }
        }
        true
    }

    /// O(edges + N + β); `sizes` holds at least β entries.
    fn losses(&self, den: CutDenominator, labels: &[usize], sizes: &mut [usize]) -> MinCutLosses {
        let trace: f64 = self
            .weighted_edges
            .iter()
            .filter(|&&(i, j, _)| labels[i] == labels[j])
            .map(|&(_, _, w)| 2.0 * w)
            .sum();
        let denominator = match den {
            CutDenominator::Volume => self.volume,
            CutDenominator::NormalizedDegree => self.normalized_sum,
        };
        let sizes = &mut sizes[..self.beta];
        sizes.fill(0);
        for &l in labels {
            sizes[l] += 1;
        }
        let fro = sizes.iter().map(|&s| (s * s) as f64).sum::<f64>().sqrt();
        let diag = 1.0 / (self.beta as f64).sqrt();
        let orth = sizes
            .iter()
            .map(|&s| {
                let d = s as f64 / fro - diag;
                d * d
            })
            .sum::<f64>()
            .sqrt();
        MinCutLosses {
            cut: -trace / denominator,
            orth,
        }
    }
}

/// The clustering environment (one episode slot). Cloning is cheap: the graph
/// and precomputed tables are shared.
///
/// Observation row of node i: `[onehot(label_i) (β), 1 − t/T, x_i, y_i]`, so
/// `state_dim = β` and `obs_dim = β + 3`; `t` is the number of steps taken.
/// Action row: one value, the index 0 (left), 1 (stay) or 2 (right); the new
/// label is `(label + a − 1) mod β`. Out-of-range values are clamped: the
/// value is rounded to the nearest integer and clamped to 0..=2, NaN counts
/// as stay. The episode terminates when solved (then `truncated` is false,
/// even at t = T) and is truncated at t = T otherwise.
#[derive(Clone, Debug)]
pub struct ClusteringEnv {
    shared: Arc<Shared>,
    cut_denominator: CutDenominator,
    coordinate_scale: f32,
    labels: Vec<usize>,
    t: usize,
    solved: bool,
    done: bool,
    scratch: Vec<usize>,
}

/// Maps an action value to 0, 1 or 2 (see [`ClusteringEnv`]).
fn action_index(a: f32) -> usize {
    if a.is_nan() {
        1
    } else {
        a.round().clamp(0.0, 2.0) as usize
    }
}

impl ClusteringEnv {
    /// Builds the environment from a configuration: generates the graph, or
    /// loads `graph_file` and checks it against `beta` / `n_beta`.
    pub fn new(config: &ClusteringConfig) -> Result<Self, SimError> {
        let graph = match &config.graph_file {
            None => CommunityGraph::try_generate(config.beta, config.n_beta, config.seed)?,
            Some(path) => {
                let graph = CommunityGraph::from_json_file(path)?;
                let k = graph.num_communities();
                if k != config.beta {
                    return Err(bad_param(
                        "beta",
                        format!("{} but {} has {k} communities", config.beta, path.display()),
                    ));
                }
                if config.beta * config.n_beta != graph.num_nodes {
                    return Err(bad_param(
                        "n_beta",
                        format!(
                            "beta * n_beta = {} but {} has {} nodes",
                            config.beta * config.n_beta,
                            path.display(),
                            graph.num_nodes
                        ),
                    ));
                }
                graph
            }
        };
        if !(config.coordinate_scale.is_finite() && config.coordinate_scale > 0.0) {
            return Err(bad_param(
                "coordinate_scale",
                format!("{}; must be a positive number", config.coordinate_scale),
            ));
        }
        let scale = if config.normalize_coordinates {
            if config.coordinate_scale != 1.0 {
                return Err(bad_param(
                    "coordinate_scale",
                    "set either coordinate_scale or normalize_coordinates, not both",
                ));
            }
            let max = graph
                .coords
                .iter()
                .flatten()
                .fold(0.0f32, |m, v| m.max(v.abs()));
            if max > 0.0 {
                1.0 / max
            } else {
                1.0
            }
        } else {
            config.coordinate_scale
        };
        Ok(Self::from_graph(graph, config.max_steps)?
            .with_cut_denominator(config.cut_denominator)
            .with_coordinate_scale(scale))
    }

    /// Builds the environment on a given graph with episode length
    /// `max_steps` and the default reward. Errors: an invalid graph
    /// ([`CommunityGraph::validate`]), fewer than 2 communities, `max_steps = 0`.
    pub fn from_graph(graph: CommunityGraph, max_steps: usize) -> Result<Self, SimError> {
        graph.validate()?;
        let beta = graph.num_communities();
        if beta < 2 {
            return Err(bad_param(
                "beta",
                format!("the graph has {beta} community; need at least 2"),
            ));
        }
        if max_steps == 0 {
            return Err(bad_param("max_steps", "0; need at least 1"));
        }
        let n = graph.num_nodes;
        let degrees = graph.degrees();
        let weighted_edges: Vec<(usize, usize, f64)> = graph
            .edges
            .iter()
            .map(|&(i, j)| (i, j, 1.0 / ((degrees[i] * degrees[j]) as f64).sqrt()))
            .collect();
        let volume = degrees.iter().sum::<usize>() as f64;
        let normalized_sum = 2.0 * weighted_edges.iter().map(|e| e.2).sum::<f64>();
        let spec = EnvSpec {
            name: "clustering".to_string(),
            graph: AgentGraph {
                node_names: (0..n).map(|i| format!("n{i}")).collect(),
                edges: graph.edges.clone(),
                node_features: graph.coords.iter().flatten().copied().collect(),
                feature_dim: 2,
            },
            obs_dim: beta + 3,
            state_dim: beta,
            action_space: ActionSpace::Discrete { n: 3 },
            max_steps,
        };
        Ok(ClusteringEnv {
            shared: Arc::new(Shared {
                graph,
                spec,
                beta,
                weighted_edges,
                volume,
                normalized_sum,
            }),
            cut_denominator: CutDenominator::Volume,
            coordinate_scale: 1.0,
            labels: vec![0; n],
            t: 0,
            solved: false,
            done: true,
            scratch: vec![0; 2 * beta],
        })
    }

    /// Scales the coordinates seen in observations and node features.
    pub fn with_coordinate_scale(mut self, scale: f32) -> Self {
        self.coordinate_scale = scale;
        let shared = Arc::make_mut(&mut self.shared);
        shared.spec.graph.node_features = shared
            .graph
            .coords
            .iter()
            .flatten()
            .map(|v| v * scale)
            .collect();
        self
    }

    /// Selects the cut-loss denominator.
    pub fn with_cut_denominator(mut self, den: CutDenominator) -> Self {
        self.cut_denominator = den;
        self
    }

    /// The cut-loss denominator in use.
    pub fn cut_denominator(&self) -> CutDenominator {
        self.cut_denominator
    }

    /// The graph.
    pub fn graph(&self) -> &CommunityGraph {
        &self.shared.graph
    }

    /// Ground-truth community of each node.
    pub fn communities(&self) -> &[usize] {
        &self.shared.graph.communities
    }

    /// Number of communities and labels β.
    pub fn beta(&self) -> usize {
        self.shared.beta
    }

    /// Current labels.
    pub fn labels(&self) -> &[usize] {
        &self.labels
    }

    /// Steps taken in the current episode.
    pub fn steps(&self) -> usize {
        self.t
    }

    /// True when the current labels solve the task.
    pub fn is_solved(&self) -> bool {
        self.solved
    }

    /// True when the current episode is over (also before the first reset).
    pub fn is_done(&self) -> bool {
        self.done
    }

    fn check_labels(&self, labels: &[usize]) {
        assert_eq!(
            labels.len(),
            self.shared.graph.num_nodes,
            "one label per node"
        );
        assert!(
            labels.iter().all(|&l| l < self.shared.beta),
            "labels must be < beta = {}",
            self.shared.beta
        );
    }

    /// True when `labels` solve the task.
    ///
    /// # Panics
    /// On a wrong length or a label ≥ β.
    pub fn is_partition_solved(&self, labels: &[usize]) -> bool {
        self.check_labels(labels);
        self.shared
            .solved(labels, &mut vec![0; 2 * self.shared.beta])
    }

    /// The MinCut terms of `labels` under the configured denominator.
    ///
    /// # Panics
    /// On a wrong length or a label ≥ β.
    pub fn mincut_losses(&self, labels: &[usize]) -> MinCutLosses {
        self.check_labels(labels);
        self.shared
            .losses(self.cut_denominator, labels, &mut vec![0; self.shared.beta])
    }

    /// The reward of an episode ending with `labels` after `steps` steps:
    /// `-(L_cut + L_orth) + (T − steps)`.
    pub fn terminal_reward(&self, labels: &[usize], steps: usize) -> f64 {
        self.mincut_losses(labels).reward() + self.shared.spec.max_steps as f64 - steps as f64
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let beta = self.shared.beta;
        let width = beta + 3;
        assert_eq!(
            obs.len(),
            self.labels.len() * width,
            "observation batch length"
        );
        let time = 1.0 - self.t as f32 / self.shared.spec.max_steps as f32;
        let coords = &self.shared.graph.coords;
        for ((row, &l), c) in obs.chunks_exact_mut(width).zip(&self.labels).zip(coords) {
            row[..beta].fill(0.0);
            row[l] = 1.0;
            row[beta] = time;
            row[beta + 1] = c[0] * self.coordinate_scale;
            row[beta + 2] = c[1] * self.coordinate_scale;
        }
    }
}

impl Env for ClusteringEnv {
    fn spec(&self) -> &EnvSpec {
        &self.shared.spec
    }

    /// Draws every label uniformly from `ChaCha8Rng::seed_from_u64(seed)`,
    /// redrawing all of them while the draw is already solved.
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let beta = self.shared.beta;
        loop {
            for l in &mut self.labels {
                *l = rng.random_range(0..beta);
            }
            if !self.shared.solved(&self.labels, &mut self.scratch) {
                break;
            }
        }
        self.t = 0;
        self.solved = false;
        self.done = false;
        self.write_obs(obs);
    }

    /// # Panics
    /// When the episode is over (or was never reset), or on wrong batch lengths.
    fn step(&mut self, actions: &[f32], obs: &mut [f32]) -> StepOutcome {
        assert!(
            !self.done,
            "ClusteringEnv::step on a finished episode: call reset first"
        );
        assert_eq!(actions.len(), self.labels.len(), "action batch length");
        let beta = self.shared.beta;
        for (l, &a) in self.labels.iter_mut().zip(actions) {
            *l = (*l + action_index(a) + beta - 1) % beta;
        }
        self.t += 1;
        self.solved = self.shared.solved(&self.labels, &mut self.scratch);
        let max_steps = self.shared.spec.max_steps;
        let truncated = !self.solved && self.t >= max_steps;
        self.done = self.solved || truncated;
        let reward = if self.done {
            let losses = self
                .shared
                .losses(self.cut_denominator, &self.labels, &mut self.scratch);
            losses.reward() + (max_steps - self.t) as f64
        } else {
            0.0
        };
        self.write_obs(obs);
        StepOutcome {
            reward: reward as f32,
            terminated: self.solved,
            truncated,
        }
    }

    /// `success`: 1.0 when the current labels solve the task; `nmi`: NMI of
    /// the current labels against the communities.
    fn episode_stats(&self) -> EpisodeStats {
        EpisodeStats {
            success: Some(if self.solved { 1.0 } else { 0.0 }),
            nmi: Some(nmi(&self.labels, &self.shared.graph.communities) as f32),
        }
    }

    /// The current labels (the whole state of the task), for trajectories.
    fn physics_state(&self) -> Option<Vec<f64>> {
        Some(self.labels.iter().map(|&l| l as f64).collect())
    }
}
