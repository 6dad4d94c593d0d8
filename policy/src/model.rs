//! The models: FGNN, FDS (feudal), GNN, DS (flat modular) and MLP (non-modular).
//!
//! Parameters are one flat f32 vector per hierarchy level. Ownership follows the
//! reference code: level 0 owns the encoder `W1`, the worker message function
//! `phi_0` and the action function `mu`; level `l >= 1` owns `rho_{l-1}`
//! (encoding of level `l-1` into level `l`), `psi_{l-1}` (goals for level
//! `l-1`) and `phi_l` (only below the top). Flat models have one level.

use serde::{Deserialize, Serialize};

use fgrl_sim::{ActionSpace, EnvSpec};

use crate::fastmath;
use crate::hierarchy::Hierarchy;
use crate::nn::{argmax, dot, softmax_inplace, tanh_inplace, LayoutBuilder, Linear, Mlp};
use crate::reward::{change_alignment, IntrinsicKind};
use crate::PolicyError;

/// Deepest hierarchy supported.
pub const MAX_LEVELS: usize = 16;

/// Which architecture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// Feudal graph neural network: hierarchy + message passing (the method).
    Fgnn,
    /// Feudal deep sets: hierarchy, no message passing.
    Fds,
    /// Flat message passing on the agent graph.
    Gnn,
    /// Deep set: a shared per-node MLP, no structure.
    Ds,
    /// Non-modular MLP over the concatenated observations.
    Mlp,
}

impl ModelKind {
    /// True for the models that use a hierarchy (and intrinsic rewards).
    pub fn is_feudal(self) -> bool {
        matches!(self, ModelKind::Fgnn | ModelKind::Fds)
    }
}

/// How values from several nodes are combined.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Aggregation {
    /// Sum.
    Sum,
    /// Arithmetic mean.
    Mean,
}

/// Final activation of the goal functions `psi`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GoalActivation {
    /// Softmax (clustering: a goal is a distribution over labels).
    Softmax,
    /// tanh (MuJoCo: a goal is a latent vector).
    Tanh,
}

/// Model hyper-parameters (the `[model]` table of a run config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Architecture.
    pub kind: ModelKind,
    /// Hidden width of every MLP.
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// Size of node representations `h`.
    #[serde(default = "default_representation")]
    pub representation: usize,
    /// Message-passing rounds (FGNN, GNN; FDS, DS and MLP ignore it).
    #[serde(default = "default_rounds")]
    pub rounds: usize,
    /// How `rho` outputs of children are combined into a supervisor's `h0`.
    #[serde(default = "default_child_aggregation")]
    pub child_aggregation: Aggregation,
    /// How goals from several supervisors are combined.
    #[serde(default = "default_goal_aggregation")]
    pub goal_aggregation: Aggregation,
    /// How a node's messages from its same-level neighbours are combined
    /// (the paper: sum). With a mean, a node's representation does not grow
    /// with its degree (e.g. with β in the complete graph of sub-managers).
    #[serde(
        default = "default_message_aggregation",
        skip_serializing_if = "is_sum"
    )]
    pub message_aggregation: Aggregation,
    /// Final activation of `psi`.
    #[serde(default = "default_goal_activation")]
    pub goal_activation: GoalActivation,
    /// Goal size of levels >= 1 (workers' goals have the size of the node state).
    /// Default: the node-state size for softmax goals, the representation size for tanh goals.
    #[serde(default)]
    pub upper_goal_dim: Option<usize>,
    /// Off the paper: the limb-state columns a worker's goal is over (its
    /// size is their number, and the cosine intrinsic reward compares it with
    /// the change of those columns only). Default: all of the node state,
    /// as the paper. E.g. `[7]`, a planar limb's angular velocity about y,
    /// the value its torque moves most.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worker_goal_columns: Option<Vec<usize>>,
    /// Goal periods of levels 1.. (how many steps a level's goals are held); overrides the hierarchy file.
    #[serde(default)]
    pub goal_periods: Option<Vec<usize>>,
}

fn default_hidden() -> usize {
    30
}
fn default_representation() -> usize {
    20
}
fn default_rounds() -> usize {
    2
}
fn default_child_aggregation() -> Aggregation {
    Aggregation::Mean
}
fn default_goal_aggregation() -> Aggregation {
    Aggregation::Sum
}
fn default_message_aggregation() -> Aggregation {
    Aggregation::Sum
}
fn is_sum(a: &Aggregation) -> bool {
    *a == Aggregation::Sum
}
fn default_goal_activation() -> GoalActivation {
    GoalActivation::Softmax
}

/// Where each function's parameters sit in the level vectors, by model family:
/// a variant holds exactly the functions its models have, so the forward
/// passes match on it instead of unwrapping optional ones.
#[derive(Clone, Debug)]
enum Layout {
    /// FGNN, FDS and GNN (a GNN has no managers).
    Graph(GraphLayout),
    /// DS: one level.
    Ds {
        /// `W1` (no bias).
        encoder: Linear,
        /// Output layer after `tanh(W1 x)`.
        out: Linear,
        /// Parameter count.
        len: usize,
    },
    /// MLP: one level, the whole network.
    Mlp {
        /// The network over the concatenated observations.
        mlp: Mlp,
        /// Parameter count.
        len: usize,
    },
}

impl Layout {
    /// Parameter count of each level.
    fn param_counts(&self) -> Vec<usize> {
        match self {
            Layout::Graph(g) => std::iter::once(g.workers.len)
                .chain(g.managers.iter().map(|m| m.len))
                .collect(),
            Layout::Ds { len, .. } | Layout::Mlp { len, .. } => vec![*len],
        }
    }

    /// Number of parameter vectors.
    fn num_levels(&self) -> usize {
        match self {
            Layout::Graph(g) => 1 + g.managers.len(),
            Layout::Ds { .. } | Layout::Mlp { .. } => 1,
        }
    }
}

/// The levels of a graph model: level 0 is `workers`, level `l >= 1` is
/// `managers[l - 1]`.
#[derive(Clone, Debug)]
struct GraphLayout {
    workers: WorkerLayout,
    managers: Vec<ManagerLayout>,
}

impl GraphLayout {
    /// The message function of level `l`; `None` without message passing
    /// (FDS, `rounds = 0`) and at the top of a hierarchy.
    fn phi(&self, l: usize) -> Option<Mlp> {
        match l {
            0 => self.workers.phi,
            _ => self.managers[l - 1].phi,
        }
    }
}

/// Parameter layout of level 0 of a graph model, in vector order.
#[derive(Clone, Copy, Debug)]
struct WorkerLayout {
    /// `W1` (no bias).
    encoder: Linear,
    /// Message function, if the model passes messages.
    phi: Option<Mlp>,
    /// Action function.
    mu: Mlp,
    /// Parameter count.
    len: usize,
}

/// Parameter layout of a level `l >= 1` of a feudal model, in vector order.
#[derive(Clone, Copy, Debug)]
struct ManagerLayout {
    /// Encoding of the children's `h0`.
    rho: Mlp,
    /// Message function, if the model passes messages and `l` is below the top.
    phi: Option<Mlp>,
    /// Goals for the children.
    psi: Mlp,
    /// Parameter count.
    len: usize,
}

/// Compressed adjacency of one level (both directions of every edge).
#[derive(Clone, Debug, Default)]
struct Adjacency {
    start: Vec<usize>,
    neighbours: Vec<usize>,
}

impl Adjacency {
    fn new(n: usize, edges: &[(usize, usize)]) -> Self {
        let mut lists = vec![Vec::new(); n];
        for &(a, b) in edges {
            lists[a].push(b);
            lists[b].push(a);
        }
        let mut start = vec![0];
        let mut neighbours = Vec::new();
        for l in lists {
            neighbours.extend(l);
            start.push(neighbours.len());
        }
        Adjacency { start, neighbours }
    }
    #[inline]
    fn of(&self, i: usize) -> &[usize] {
        &self.neighbours[self.start[i]..self.start[i + 1]]
    }
}

/// A policy: an architecture bound to an environment's shapes and a hierarchy.
/// Stateless and shareable across threads; per-slot state lives in [`PolicyState`].
#[derive(Clone, Debug)]
pub struct Policy {
    config: ModelConfig,
    hierarchy: Hierarchy,
    layout: Layout,
    adjacency: Vec<Adjacency>,
    /// Goal size received by each level below the top.
    goal_dims: Vec<usize>,
    /// The node-state columns a worker's goal is over (`goal_dims[0]` of them).
    worker_goal_columns: Vec<usize>,
    num_nodes: usize,
    obs_dim: usize,
    state_dim: usize,
    action_space: ActionSpace,
    rounds: usize,
}

/// Per-slot mutable state of a policy: held goals, the step counter and all
/// scratch buffers, so that [`Policy::act`] allocates nothing.
#[derive(Clone, Debug)]
pub struct PolicyState {
    t: usize,
    h0: Vec<Vec<f32>>,
    hf: Vec<Vec<f32>>,
    goals: Vec<Vec<f32>>,
    prev_state: Vec<f32>,
    next_h0: Vec<Vec<f32>>,
    /// The observation [`Policy::intrinsic`] encoded into `next_h0` (levels
    /// below the top), while `next_h0_valid`: the next [`Policy::act`] on
    /// the same observation with the same parameter slices takes those
    /// representations instead of encoding it again (the same arithmetic, so
    /// the same bits).
    next_obs: Vec<f32>,
    next_params: Vec<(usize, usize)>,
    next_h0_valid: bool,
    achieved: Vec<Vec<f32>>,
    // scratch
    side_a: Vec<f32>,
    side_b: Vec<f32>,
    msg_sum: Vec<f32>,
    hidden: Vec<f32>,
    out: Vec<f32>,
    degree: Vec<f32>,
    /// The action function's inputs, hidden values and outputs, one row per worker.
    mu_in: Vec<f32>,
    mu_hidden: Vec<f32>,
    mu_out: Vec<f32>,
}

impl PolicyState {
    /// Steps taken since the last reset.
    pub fn step(&self) -> usize {
        self.t
    }
    /// Goals currently held by the nodes of `level` (row-major, one row per node).
    pub fn goals(&self, level: usize) -> &[f32] {
        &self.goals[level]
    }
}

impl Policy {
    /// Builds the policy for an environment. Feudal models need a hierarchy of
    /// at least two levels; flat models ignore it.
    pub fn new(
        config: &ModelConfig,
        env: &EnvSpec,
        hierarchy: Option<Hierarchy>,
    ) -> Result<Self, PolicyError> {
        let n = env.num_nodes();
        if config.hidden == 0 {
            return Err(config_err("hidden", "must be at least 1".into()));
        }
        if config.representation == 0 {
            return Err(config_err("representation", "must be at least 1".into()));
        }
        let hierarchy = hierarchy_for(config, env, hierarchy)?;
        let rounds = match config.kind {
            ModelKind::Fgnn | ModelKind::Gnn => config.rounds,
            _ => 0,
        };
        let levels = hierarchy.num_levels();
        if levels > MAX_LEVELS {
            return Err(config_err(
                "kind",
                format!("{levels} hierarchy levels; at most {MAX_LEVELS} are supported"),
            ));
        }
        let top = levels - 1;
        let upper = config
            .upper_goal_dim
            .unwrap_or(match config.goal_activation {
                GoalActivation::Softmax => env.state_dim,
                GoalActivation::Tanh => config.representation,
            });
        let worker_goal_columns = match &config.worker_goal_columns {
            None => (0..env.state_dim).collect(),
            Some(cols) => {
                let field = "worker_goal_columns";
                if config.goal_activation == GoalActivation::Softmax {
                    return Err(config_err(
                        field,
                        "needs tanh goals (softmax goals are labels over the whole state)".into(),
                    ));
                }
                if cols.is_empty() {
                    return Err(config_err(field, "lists no column".into()));
                }
                if let Some(&c) = cols.iter().find(|&&c| c >= env.state_dim) {
                    return Err(config_err(
                        field,
                        format!(
                            "column {c} is outside the node state (0..{})",
                            env.state_dim
                        ),
                    ));
                }
                if cols.windows(2).any(|w| w[0] >= w[1]) {
                    return Err(config_err(
                        field,
                        format!("{cols:?}: list the columns in increasing order, each once"),
                    ));
                }
                cols.clone()
            }
        };
        let goal_dims: Vec<usize> = (0..top)
            .map(|l| {
                if l == 0 {
                    worker_goal_columns.len()
                } else {
                    upper
                }
            })
            .collect();
        let layout = layout_for(config, env, levels, rounds, &goal_dims);
        let adjacency = hierarchy
            .levels
            .iter()
            .map(|lv| Adjacency::new(lv.len(), &lv.edges))
            .collect();
        Ok(Policy {
            config: config.clone(),
            hierarchy,
            layout,
            adjacency,
            goal_dims,
            worker_goal_columns,
            num_nodes: n,
            obs_dim: env.obs_dim,
            state_dim: env.state_dim,
            action_space: env.action_space,
            rounds,
        })
    }

    /// The node-state columns a worker's goal is over (all of them unless
    /// `model.worker_goal_columns` says otherwise).
    pub fn worker_goal_columns(&self) -> &[usize] {
        &self.worker_goal_columns
    }

    /// The model configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }
    /// The hierarchy (a single level for flat models).
    pub fn hierarchy(&self) -> &Hierarchy {
        &self.hierarchy
    }
    /// Number of parameter vectors (hierarchy levels; 1 for flat models).
    pub fn num_levels(&self) -> usize {
        self.layout.num_levels()
    }
    /// Parameter count of each level.
    pub fn param_counts(&self) -> Vec<usize> {
        self.layout.param_counts()
    }
    /// True for feudal models (levels below the top earn intrinsic rewards).
    pub fn is_feudal(&self) -> bool {
        self.config.kind.is_feudal()
    }

    /// Checks that `params` has one vector per level of the right length.
    pub fn check_params(&self, params: &[&[f32]]) -> Result<(), PolicyError> {
        let counts = self.param_counts();
        if params.len() != counts.len() {
            return Err(PolicyError::Params(format!(
                "{} parameter vectors given, the model has {} levels",
                params.len(),
                counts.len()
            )));
        }
        for (l, (p, &c)) in params.iter().zip(&counts).enumerate() {
            if p.len() != c {
                return Err(PolicyError::Params(format!(
                    "level {l}: {} parameters given, the model needs {c}",
                    p.len()
                )));
            }
            if let Some(i) = p.iter().position(|v| !v.is_finite()) {
                return Err(PolicyError::Params(format!(
                    "level {l}: parameter {i} is not finite ({})",
                    p[i]
                )));
            }
        }
        Ok(())
    }

    /// A fresh per-slot state.
    pub fn new_state(&self) -> PolicyState {
        let rep = self.config.representation;
        let hid = self.config.hidden;
        let levels = &self.hierarchy.levels;
        let max_n = levels.iter().map(|l| l.len()).max().unwrap_or(1).max(1);
        let outputs = self.action_space.policy_outputs();
        let max_out = [
            outputs * self.num_nodes,
            rep,
            self.goal_dims.iter().copied().max().unwrap_or(0),
        ]
        .into_iter()
        .max()
        .unwrap_or(1);
        let top = levels.len() - 1;
        PolicyState {
            t: 0,
            h0: levels.iter().map(|l| vec![0.0; l.len() * rep]).collect(),
            hf: levels.iter().map(|l| vec![0.0; l.len() * rep]).collect(),
            goals: (0..top)
                .map(|l| vec![0.0; levels[l].len() * self.goal_dims[l]])
                .collect(),
            prev_state: vec![0.0; self.num_nodes * self.state_dim],
            next_h0: levels.iter().map(|l| vec![0.0; l.len() * rep]).collect(),
            next_obs: vec![0.0; self.num_nodes * self.obs_dim],
            next_params: vec![(0, 0); levels.len()],
            next_h0_valid: false,
            achieved: levels
                .iter()
                .map(|l| vec![0.0; l.len() * self.state_dim])
                .collect(),
            side_a: vec![0.0; max_n * hid.max(rep)],
            side_b: vec![0.0; max_n * hid.max(rep)],
            msg_sum: vec![0.0; max_n * hid.max(rep)],
            hidden: vec![0.0; hid.max(1)],
            out: vec![0.0; max_out.max(1)],
            degree: vec![0.0; max_n],
            mu_in: vec![0.0; self.num_nodes * (rep + self.goal_dims.first().copied().unwrap_or(0))],
            mu_hidden: vec![0.0; self.num_nodes * hid],
            mu_out: vec![0.0; self.num_nodes * outputs],
        }
    }

    /// Starts a new episode in `state`.
    pub fn reset(&self, state: &mut PolicyState) {
        state.t = 0;
        state.next_h0_valid = false;
        for g in &mut state.goals {
            g.fill(0.0);
        }
    }

    /// One step: reads the observation batch of one environment, writes its
    /// action batch (`EnvSpec::action_len()` values). Allocation-free.
    pub fn act(
        &self,
        params: &[&[f32]],
        obs: &[f32],
        state: &mut PolicyState,
        actions: &mut [f32],
    ) {
        debug_assert_eq!(obs.len(), self.num_nodes * self.obs_dim);
        // Remember the node states for the worker intrinsic reward.
        for i in 0..self.num_nodes {
            state.prev_state[i * self.state_dim..(i + 1) * self.state_dim]
                .copy_from_slice(&obs[i * self.obs_dim..i * self.obs_dim + self.state_dim]);
        }
        match &self.layout {
            Layout::Ds { encoder, out, .. } => {
                self.act_ds(encoder, out, params[0], obs, state, actions)
            }
            Layout::Mlp { mlp, .. } => self.act_mlp(mlp, params[0], obs, state, actions),
            Layout::Graph(graph) => self.act_graph(graph, params, obs, state, actions),
        }
        state.t += 1;
    }

    /// Acts for a batch of environment slots, each with its own parameters and state.
    pub fn act_batch(
        &self,
        params: &[Vec<&[f32]>],
        obs: &[f32],
        states: &mut [PolicyState],
        actions: &mut [f32],
    ) {
        let ol = self.num_nodes * self.obs_dim;
        let al = self.num_nodes * self.action_space.row_width();
        for (k, st) in states.iter_mut().enumerate() {
            self.act(
                &params[k],
                &obs[k * ol..(k + 1) * ol],
                st,
                &mut actions[k * al..(k + 1) * al],
            );
        }
    }

    fn write_action(&self, logits: &mut [f32], actions: &mut [f32]) {
        match self.action_space {
            ActionSpace::Discrete { .. } => actions[0] = argmax(logits) as f32,
            ActionSpace::Continuous { dim } => {
                for k in 0..dim {
                    actions[k] = fastmath::tanh(logits[k]);
                }
            }
        }
    }

    fn act_ds(
        &self,
        enc: &Linear,
        out: &Linear,
        p: &[f32],
        obs: &[f32],
        st: &mut PolicyState,
        actions: &mut [f32],
    ) {
        let aw = self.action_space.row_width();
        let no = out.outputs;
        for i in 0..self.num_nodes {
            let h = &mut st.hidden[..enc.outputs];
            enc.forward(p, &obs[i * self.obs_dim..(i + 1) * self.obs_dim], h);
            tanh_inplace(h);
            out.forward(p, h, &mut st.out[..no]);
            self.write_action(&mut st.out[..no], &mut actions[i * aw..(i + 1) * aw]);
        }
    }

    fn act_mlp(
        &self,
        mlp: &Mlp,
        p: &[f32],
        obs: &[f32],
        st: &mut PolicyState,
        actions: &mut [f32],
    ) {
        let aw = self.action_space.row_width();
        let no = self.action_space.policy_outputs();
        let mut hidden = std::mem::take(&mut st.hidden);
        mlp.forward(p, obs, &mut hidden, &mut st.out[..mlp.outputs()]);
        st.hidden = hidden;
        for i in 0..self.num_nodes {
            let (o, a) = (
                &mut st.out[i * no..(i + 1) * no],
                &mut actions[i * aw..(i + 1) * aw],
            );
            match self.action_space {
                ActionSpace::Discrete { .. } => a[0] = argmax(o) as f32,
                ActionSpace::Continuous { dim } => {
                    for k in 0..dim {
                        a[k] = fastmath::tanh(o[k]);
                    }
                }
            }
        }
    }

    /// Which sender levels recompute their goals at step `t`.
    #[inline]
    fn recomputes(&self, level: usize, t: usize) -> bool {
        t.is_multiple_of(self.hierarchy.levels[level].goal_period)
    }

    fn act_graph(
        &self,
        graph: &GraphLayout,
        params: &[&[f32]],
        obs: &[f32],
        st: &mut PolicyState,
        actions: &mut [f32],
    ) {
        let levels = &self.hierarchy.levels;
        let top = levels.len() - 1;
        let t = st.t;
        // Which representations this step needs.
        let mut max_h0 = 0;
        let mut need_hf = [false; MAX_LEVELS];
        need_hf[0] = true;
        for l in 1..=top {
            if self.recomputes(l, t) {
                max_h0 = max_h0.max(if l == top { top } else { l - 1 });
                need_hf[l - 1] = true;
            }
        }
        // Bottom-up encoding, or the levels below the top that the intrinsic
        // reward already encoded from this observation.
        let same_params = || {
            params
                .iter()
                .zip(&st.next_params)
                .take(top)
                .all(|(p, &(ptr, len))| p.as_ptr() as usize == ptr && p.len() == len)
        };
        let reused = if st.next_h0_valid && st.next_obs[..] == obs[..] && same_params() {
            let below_top = max_h0.min(top.saturating_sub(1));
            for l in 0..=below_top {
                std::mem::swap(&mut st.h0[l], &mut st.next_h0[l]);
            }
            below_top + 1
        } else {
            self.encode_workers(graph, params[0], obs, &mut st.h0[0]);
            1
        };
        st.next_h0_valid = false;
        for (l, &p) in params.iter().enumerate().take(max_h0 + 1).skip(reused) {
            self.encode_level_in(graph, l, p, &mut st.h0, &mut st.side_a, &mut st.hidden);
        }
        // Message passing on the levels that need final representations.
        for l in 0..top.max(1) {
            if need_hf[l] {
                self.propagate(graph, l, params[l], st);
            }
        }
        if top > 0 && self.recomputes(top, t) {
            let (h0, hf) = (&st.h0[top], &mut st.hf[top]);
            hf.copy_from_slice(h0);
        }
        // Top-down goals.
        for l in (1..=top).rev() {
            if self.recomputes(l, t) {
                self.make_goals(graph, l, params[l], st);
            }
        }
        // Actions.
        let mu = graph.workers.mu;
        let rep = self.config.representation;
        let gd = if top > 0 { self.goal_dims[0] } else { 0 };
        let aw = self.action_space.row_width();
        let no = mu.outputs();
        let n = self.num_nodes;
        let width = gd + rep;
        for (i, inp) in st.mu_in[..n * width].chunks_exact_mut(width).enumerate() {
            if gd > 0 {
                inp[..gd].copy_from_slice(&st.goals[0][i * gd..(i + 1) * gd]);
            }
            inp[gd..].copy_from_slice(&st.hf[0][i * rep..(i + 1) * rep]);
        }
        let hidden = &mut st.mu_hidden[..n * mu.hidden()];
        mu.first
            .forward_rows(params[0], &st.mu_in[..n * width], hidden, n);
        tanh_inplace(hidden);
        mu.second
            .forward_rows(params[0], hidden, &mut st.mu_out[..n * no], n);
        for (o, a) in st.mu_out[..n * no]
            .chunks_exact_mut(no)
            .zip(actions.chunks_exact_mut(aw))
        {
            self.write_action(o, a);
        }
    }

    /// `h0 = W1 x` for every worker.
    fn encode_workers(&self, graph: &GraphLayout, p: &[f32], obs: &[f32], h0: &mut [f32]) {
        let enc = graph.workers.encoder;
        enc.forward_rows(p, obs, h0, self.num_nodes);
    }

    /// `h0` of level `l` (`levels[l]`) from `h0` of level `l-1`
    /// (`levels[l - 1]`): aggregate `rho(h0 child)`.
    fn encode_level_in(
        &self,
        graph: &GraphLayout,
        l: usize,
        p: &[f32],
        levels: &mut [Vec<f32>],
        scratch: &mut [f32],
        hidden: &mut [f32],
    ) {
        let rho = graph.managers[l - 1].rho;
        let (lower, upper) = levels.split_at_mut(l);
        let (lower, upper) = (&lower[l - 1], &mut upper[0]);
        let rep = self.config.representation;
        let below = &self.hierarchy.levels[l - 1];
        let this = &self.hierarchy.levels[l];
        // rho of each child once (a child may have several supervisors).
        for c in 0..below.len() {
            rho.forward(
                p,
                &lower[c * rep..(c + 1) * rep],
                hidden,
                &mut scratch[c * rep..(c + 1) * rep],
            );
        }
        for k in 0..this.len() {
            let dst = &mut upper[k * rep..(k + 1) * rep];
            dst.fill(0.0);
            let ch = &this.children[k];
            for &c in ch {
                for (d, s) in dst.iter_mut().zip(&scratch[c * rep..(c + 1) * rep]) {
                    *d += s;
                }
            }
            if self.config.child_aggregation == Aggregation::Mean && !ch.is_empty() {
                let inv = 1.0 / ch.len() as f32;
                dst.iter_mut().for_each(|d| *d *= inv);
            }
        }
    }

    /// Message passing on level `l`: `h_i <- sum_j phi([h_i, h_j])` for `rounds` rounds,
    /// from `h0` into `hf`. With a linear output layer the second layer commutes
    /// with the sum, so each edge costs one hidden-width tanh.
    fn propagate(&self, graph: &GraphLayout, l: usize, p: &[f32], st: &mut PolicyState) {
        let rep = self.config.representation;
        let n = self.hierarchy.levels[l].len();
        st.hf[l].copy_from_slice(&st.h0[l]);
        let Some(phi) = graph.phi(l) else {
            return;
        };
        if self.rounds == 0 {
            return;
        }
        let hid = phi.hidden();
        let adj = &self.adjacency[l];
        for _ in 0..self.rounds {
            let h = &st.hf[l][..n * rep];
            let a = &mut st.side_a[..n * hid];
            phi.first.forward_block_rows(p, 0, h, a, n, false);
            for ai in a.chunks_exact_mut(hid) {
                phi.first.add_bias(p, ai);
            }
            phi.first
                .forward_block_rows(p, rep, h, &mut st.side_b[..n * hid], n, false);
            for i in 0..n {
                st.degree[i] = adj.of(i).len() as f32;
            }
            fastmath::neighbour_tanh_sums(
                &st.side_a[..n * hid],
                &st.side_b[..n * hid],
                hid,
                &adj.start,
                &adj.neighbours,
                &mut st.msg_sum[..n * hid],
            );
            let mean = self.config.message_aggregation == Aggregation::Mean;
            if mean {
                // The second layer is linear: the mean of its outputs is
                // its output of the mean hidden sum.
                for (row, &d) in st.msg_sum[..n * hid]
                    .chunks_exact_mut(hid)
                    .zip(&st.degree[..n])
                {
                    if d > 0.0 {
                        let inv = 1.0 / d;
                        row.iter_mut().for_each(|x| *x *= inv);
                    }
                }
            }
            let h = &mut st.hf[l];
            phi.second
                .forward_block_rows(p, 0, &st.msg_sum[..n * hid], h, n, false);
            let b2 = phi.second.bias_slice(p);
            for (dst, &d) in h.chunks_exact_mut(rep).zip(&st.degree[..n]) {
                if d == 0.0 {
                    dst.fill(0.0);
                    continue;
                }
                let scale = if mean { 1.0 } else { d };
                for (x, b) in dst.iter_mut().zip(b2) {
                    *x += scale * b;
                }
            }
        }
    }

    /// Goals from level `l` to level `l-1`:
    /// `g_i = AGG_{k in P(i)} psi([s_k, hf_i, h0_i])`.
    fn make_goals(&self, graph: &GraphLayout, l: usize, p: &[f32], st: &mut PolicyState) {
        let psi = graph.managers[l - 1].psi;
        let rep = self.config.representation;
        let top = self.hierarchy.levels.len() - 1;
        let hid = psi.hidden();
        let s_dim = if l == top { rep } else { self.goal_dims[l] };
        let gd = self.goal_dims[l - 1];
        let this = &self.hierarchy.levels[l];
        let below = &self.hierarchy.levels[l - 1];
        // v_k = W_s s_k for each supervisor.
        for k in 0..this.len() {
            let s = if l == top {
                &st.hf[top][k * rep..(k + 1) * rep]
            } else {
                &st.goals[l][k * s_dim..(k + 1) * s_dim]
            };
            psi.first
                .forward_block(p, 0, s, &mut st.side_b[k * hid..(k + 1) * hid], false);
        }
        let (lower_goals, _) = st.goals.split_at_mut(l);
        let goals = &mut lower_goals[l - 1];
        for i in 0..below.len() {
            // u_i = W_f hf_i + W_0 h0_i + b1.
            let u = &mut st.side_a[..hid];
            psi.first
                .forward_block(p, s_dim, &st.hf[l - 1][i * rep..(i + 1) * rep], u, false);
            psi.first.forward_block(
                p,
                s_dim + rep,
                &st.h0[l - 1][i * rep..(i + 1) * rep],
                u,
                true,
            );
            psi.first.add_bias(p, u);
            let dst = &mut goals[i * gd..(i + 1) * gd];
            dst.fill(0.0);
            let sup = &below.supervisors[i];
            for &k in sup {
                let h = &mut st.hidden[..hid];
                fastmath::tanh_sum(&st.side_a[..hid], &st.side_b[k * hid..(k + 1) * hid], h);
                let o = &mut st.out[..gd];
                psi.second.forward(p, h, o);
                match self.config.goal_activation {
                    GoalActivation::Softmax => softmax_inplace(o),
                    GoalActivation::Tanh => tanh_inplace(o),
                }
                for (d, v) in dst.iter_mut().zip(o.iter()) {
                    *d += v;
                }
            }
            if self.config.goal_aggregation == Aggregation::Mean && sup.len() > 1 {
                let inv = 1.0 / sup.len() as f32;
                dst.iter_mut().for_each(|d| *d *= inv);
            }
        }
    }

    /// Intrinsic reward of every level below the top for the transition that
    /// led to `next_obs`, written to `out[..num_levels-1]`. Call after
    /// [`Policy::act`] and the environment step. Flat models write nothing.
    pub fn intrinsic(
        &self,
        params: &[&[f32]],
        kind: IntrinsicKind,
        next_obs: &[f32],
        st: &mut PolicyState,
        out: &mut [f32],
    ) {
        // Flat models (GNN, DS, MLP) have no level below a top.
        let (true, Layout::Graph(graph)) = (self.is_feudal(), &self.layout) else {
            return;
        };
        let levels = &self.hierarchy.levels;
        let top = levels.len() - 1;
        let sd = self.state_dim;
        match kind {
            IntrinsicKind::LabelMatch => {
                // Level 0: did the node reach the label its goal points to?
                let gd = self.goal_dims[0];
                let mut sum = 0.0;
                for i in 0..self.num_nodes {
                    let s = &next_obs[i * self.obs_dim..i * self.obs_dim + sd];
                    let j = argmax(&st.goals[0][i * gd..(i + 1) * gd]);
                    sum += if j < sd { s[j] } else { 0.0 };
                    st.achieved[0][i * sd..(i + 1) * sd].copy_from_slice(s);
                }
                out[0] = sum / self.num_nodes as f32 - 0.5;
                // Levels above: cosine between the goal label and the children's label histogram.
                for l in 1..top {
                    let gd = self.goal_dims[l];
                    let (lo, hi) = st.achieved.split_at_mut(l);
                    let (lower, cur) = (&lo[l - 1], &mut hi[0]);
                    let mut sum = 0.0;
                    for k in 0..levels[l].len() {
                        let dst = &mut cur[k * sd..(k + 1) * sd];
                        dst.fill(0.0);
                        let ch = &levels[l].children[k];
                        for &c in ch {
                            for (d, v) in dst.iter_mut().zip(&lower[c * sd..(c + 1) * sd]) {
                                *d += v;
                            }
                        }
                        let inv = 1.0 / ch.len().max(1) as f32;
                        dst.iter_mut().for_each(|d| *d *= inv);
                        let norm = dot(dst, dst).sqrt();
                        let j = argmax(&st.goals[l][k * gd..(k + 1) * gd]);
                        if norm > 0.0 && j < sd {
                            sum += dst[j] / norm;
                        }
                    }
                    out[l] = sum / levels[l].len() as f32 - 0.5;
                }
            }
            IntrinsicKind::Cosine => {
                let gd = self.goal_dims[0];
                let mut sum = 0.0;
                for i in 0..self.num_nodes {
                    let s1 = &next_obs[i * self.obs_dim..i * self.obs_dim + sd];
                    let s0 = &st.prev_state[i * sd..(i + 1) * sd];
                    let g = &st.goals[0][i * gd..(i + 1) * gd];
                    if let Some(cos) = change_alignment(g, s0, s1, &self.worker_goal_columns) {
                        sum += 1.0 + cos;
                    }
                }
                out[0] = sum / self.num_nodes as f32;
                if top >= 2 {
                    // h0 of the new observation, bottom-up.
                    self.encode_workers(graph, params[0], next_obs, &mut st.next_h0[0]);
                    for l in 1..top {
                        self.encode_level_in(
                            graph,
                            l,
                            params[l],
                            &mut st.next_h0,
                            &mut st.side_a,
                            &mut st.hidden,
                        );
                        let rep = self.config.representation;
                        let gd = self.goal_dims[l];
                        let mut sum = 0.0;
                        for k in 0..levels[l].len() {
                            let h = &st.next_h0[l][k * rep..(k + 1) * rep];
                            let g = &st.goals[l][k * gd..(k + 1) * gd];
                            let m = rep.min(gd);
                            let (gg, hh, gh) = (
                                dot(&g[..m], &g[..m]),
                                dot(&h[..m], &h[..m]),
                                dot(&g[..m], &h[..m]),
                            );
                            if gg > 0.0 && hh > 0.0 {
                                sum += 1.0 + gh / (gg.sqrt() * hh.sqrt());
                            }
                        }
                        out[l] = sum / levels[l].len() as f32;
                    }
                    st.next_obs.copy_from_slice(next_obs);
                    for (slot, p) in st.next_params.iter_mut().zip(params) {
                        *slot = (p.as_ptr() as usize, p.len());
                    }
                    st.next_h0_valid = true;
                }
            }
        }
    }
}

/// A config error naming its `model.` field.
fn config_err(field: &str, message: String) -> PolicyError {
    PolicyError::Config {
        field: format!("model.{field}"),
        message,
    }
}

/// The hierarchy a model runs on: the given one, checked against the
/// environment and with the worker edges and goal periods set, for a feudal
/// model; one flat level of the agent graph otherwise.
fn hierarchy_for(
    config: &ModelConfig,
    env: &EnvSpec,
    hierarchy: Option<Hierarchy>,
) -> Result<Hierarchy, PolicyError> {
    let n = env.num_nodes();
    let names = &env.graph.node_names;
    let mut hierarchy = if config.kind.is_feudal() {
        let h = hierarchy.ok_or_else(|| {
            config_err(
                "kind",
                format!("{:?} needs a hierarchy (set `hierarchy`)", config.kind),
            )
        })?;
        if h.num_levels() < 2 {
            return Err(config_err(
                "kind",
                "a feudal model needs at least two levels (workers and a manager)".into(),
            ));
        }
        if h.levels[0].len() != n {
            return Err(config_err(
                "kind",
                format!(
                    "the hierarchy has {} workers but the environment has {n} nodes",
                    h.levels[0].len()
                ),
            ));
        }
        h.with_worker_edges(&env.graph.edges)?
    } else {
        Hierarchy::flat(names, &env.graph.edges)
    };
    if let (true, Some(p)) = (config.kind.is_feudal(), &config.goal_periods) {
        hierarchy.set_goal_periods(p)?;
    }
    Ok(hierarchy)
}

/// Where each function's parameters sit in each level's vector.
fn layout_for(
    config: &ModelConfig,
    env: &EnvSpec,
    levels: usize,
    rounds: usize,
    goal_dims: &[usize],
) -> Layout {
    let n = env.num_nodes();
    let top = levels - 1;
    let rep = config.representation;
    let hid = config.hidden;
    let outputs = env.action_space.policy_outputs();
    match config.kind {
        ModelKind::Ds => {
            let mut b = LayoutBuilder::default();
            let encoder = b.linear(env.obs_dim, hid, false);
            let out = b.linear(hid, outputs, true);
            Layout::Ds {
                encoder,
                out,
                len: b.len(),
            }
        }
        ModelKind::Mlp => {
            let mut b = LayoutBuilder::default();
            let mlp = b.mlp(n * env.obs_dim, hid, n * outputs);
            Layout::Mlp { mlp, len: b.len() }
        }
        ModelKind::Fgnn | ModelKind::Fds | ModelKind::Gnn => {
            // Each level's functions in vector order: its encoding (`W1` or
            // `rho`), `phi` (below the top, or on the only level of a GNN),
            // then its output (`mu` or `psi`).
            let mut b = LayoutBuilder::default();
            let encoder = b.linear(env.obs_dim, rep, false);
            let phi = (rounds > 0).then(|| b.mlp(2 * rep, hid, rep));
            let g = if top > 0 { goal_dims[0] } else { 0 };
            let mu = b.mlp(g + rep, hid, outputs);
            let workers = WorkerLayout {
                encoder,
                phi,
                mu,
                len: b.len(),
            };
            let managers = (1..levels)
                .map(|l| {
                    let mut b = LayoutBuilder::default();
                    let rho = b.mlp(rep, hid, rep);
                    let phi = (l < top && rounds > 0).then(|| b.mlp(2 * rep, hid, rep));
                    let s_dim = if l == top { rep } else { goal_dims[l] };
                    let psi = b.mlp(s_dim + 2 * rep, hid, goal_dims[l - 1]);
                    ManagerLayout {
                        rho,
                        phi,
                        psi,
                        len: b.len(),
                    }
                })
                .collect();
            Layout::Graph(GraphLayout { workers, managers })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fgrl_sim::AgentGraph;

    /// The fast message passing equals `sum_j phi([h_i, h_j])` computed naively.
    #[test]
    fn propagate_matches_naive_message_passing() {
        let n = 6;
        let spec = EnvSpec {
            name: "t".into(),
            graph: AgentGraph {
                node_names: (0..n).map(|i| format!("n{i}")).collect(),
                edges: vec![(0, 1), (1, 2), (2, 0), (3, 4)],
                node_features: vec![],
                feature_dim: 0,
            },
            obs_dim: 4,
            state_dim: 2,
            action_space: ActionSpace::Discrete { n: 3 },
            max_steps: 10,
        };
        let cfg = ModelConfig {
            kind: ModelKind::Gnn,
            hidden: 7,
            representation: 5,
            rounds: 2,
            child_aggregation: Aggregation::Mean,
            goal_aggregation: Aggregation::Sum,
            goal_activation: GoalActivation::Softmax,
            upper_goal_dim: None,
            worker_goal_columns: None,
            goal_periods: None,
            message_aggregation: Aggregation::Sum,
        };
        let policy = Policy::new(&cfg, &spec, None).unwrap();
        let p: Vec<f32> = (0..policy.param_counts()[0])
            .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
            .collect();
        let mut st = policy.new_state();
        for (i, v) in st.h0[0].iter_mut().enumerate() {
            *v = (i as f32 * 0.3).sin();
        }
        let mut h = st.h0[0].clone();
        let Layout::Graph(graph) = &policy.layout else {
            panic!("a GNN has a graph layout");
        };
        policy.propagate(graph, 0, &p, &mut st);
        let phi = graph.workers.phi.unwrap();
        let adj = &policy.adjacency[0];
        let (rep, mut hidden, mut out) = (5, vec![0.0; 7], vec![0.0; 5]);
        for _ in 0..2 {
            let mut next = vec![0.0; n * rep];
            for i in 0..n {
                for &j in adj.of(i) {
                    let x: Vec<f32> = h[i * rep..(i + 1) * rep]
                        .iter()
                        .chain(&h[j * rep..(j + 1) * rep])
                        .copied()
                        .collect();
                    phi.forward(&p, &x, &mut hidden, &mut out);
                    for k in 0..rep {
                        next[i * rep + k] += out[k];
                    }
                }
            }
            h = next;
        }
        for (a, b) in h.iter().zip(&st.hf[0]) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
        // The isolated node receives nothing.
        assert!(st.hf[0][5 * rep..].iter().all(|&v| v == 0.0));
    }
}
