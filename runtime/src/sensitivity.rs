//! `fgrl analyse sigma CONFIG`: how much a CMA-ES step size σ changes what
//! each level of a policy does, at the means a fresh run starts from.
//!
//! Why: σ0 is, in practice, the step size of a whole run. With λ = 64 and
//! n ≈ 3,000–13,000 parameters per level, CMA-ES's cumulation constant is
//! c_σ ≈ 0.005 and σ can shrink by at most that fraction per generation, so
//! a wrong σ0 is not repaired within the budgets of these studies. The same
//! σ means different things for different models and tasks: what matters is
//! how far a candidate's *behaviour* is from the mean's. This measures it:
//!
//! 1. for each of `means` initial means (the run's seed, seed + 1, ...), one
//!    reference episode with the mean's parameters records the observations;
//! 2. for each level and σ, `perturbations` candidates `mean + σ·z` (z a
//!    standard normal vector on that level only, as every level's CMA-ES
//!    samples its own block with C = I at the start) replay the recorded
//!    observations (open loop, so only the parameters differ);
//! 3. the **change** of the level's own output against the mean's, averaged
//!    over steps, nodes, candidates and means:
//!    - argmax outputs (softmax goals, discrete actions): the fraction of
//!      nodes whose argmax differs (chance: 1 − 1/k for k choices);
//!    - vector outputs (tanh goals, continuous actions): RMS(Δ) / RMS(mean's).
//!
//! The same noise is used for every σ (common random numbers), so a
//! level's change grows smoothly with σ and [`sigma_for`] can bisect for the
//! σ that gives a target change.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use fgrl_policy::{GoalActivation, Policy};
use fgrl_sim::ActionSpace;

use crate::config::RunConfig;
use crate::rollout::EnvPrototype;
use crate::train::{build_parts, initial_means, TrainError};
use fgrl_ipc::seeds::mix_seed;

/// What is measured, and on how much data.
#[derive(Clone, Debug)]
pub struct SensitivityOptions {
    /// Step sizes to measure.
    pub sigmas: Vec<f64>,
    /// Initial means (run seeds `seed`, `seed + 1`, ...).
    pub means: usize,
    /// Candidates per mean, level and σ.
    pub perturbations: usize,
    /// Longest reference episode, in steps.
    pub steps: usize,
    /// A change to find the σ for, per level (by bisection).
    pub target: Option<f64>,
}

impl Default for SensitivityOptions {
    fn default() -> Self {
        Self {
            sigmas: vec![0.01, 0.02, 0.05, 0.1, 0.25, 0.5],
            means: 4,
            perturbations: 8,
            steps: 200,
            target: None,
        }
    }
}

/// How a level's output is compared.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputKind {
    /// Rows of `choices` values per node (softmax goals): the fraction of
    /// nodes whose argmax changed.
    Argmax {
        /// Choices per node.
        choices: usize,
    },
    /// One chosen index per node (discrete actions): the fraction changed.
    Index {
        /// Choices per node.
        choices: usize,
    },
    /// RMS of the difference over RMS of the mean's output.
    Relative,
}

impl OutputKind {
    /// The change of a random output (argmax: 1 − 1/k); none for vectors.
    pub fn chance(self) -> Option<f64> {
        match self {
            OutputKind::Argmax { choices } | OutputKind::Index { choices } => {
                Some(1.0 - 1.0 / choices.max(1) as f64)
            }
            OutputKind::Relative => None,
        }
    }
}

/// One level's change at every σ.
#[derive(Clone, Debug)]
pub struct LevelSensitivity {
    /// 0 = workers.
    pub level: usize,
    /// The hierarchy's name of the level.
    pub name: String,
    /// What the level outputs: "actions" or "goals to <level below>".
    pub output: String,
    /// How it is compared.
    pub kind: OutputKind,
    /// Parameters of the level.
    pub params: usize,
    /// Change at each of [`SensitivityReport::sigmas`].
    pub change: Vec<f64>,
    /// The σ giving [`SensitivityOptions::target`], when asked and reachable.
    pub sigma_for_target: Option<f64>,
}

/// The measurement of one config.
#[derive(Clone, Debug)]
pub struct SensitivityReport {
    /// The step sizes measured.
    pub sigmas: Vec<f64>,
    /// The config's own σ0.
    pub config_sigma0: f64,
    /// Per level, bottom-up.
    pub levels: Vec<LevelSensitivity>,
    /// The target asked for.
    pub target: Option<f64>,
    /// Steps of the reference episodes, summed over means.
    pub reference_steps: usize,
}

/// Errors of the measurement.
#[derive(Debug, thiserror::Error)]
pub enum SensitivityError {
    /// The config could not be turned into an environment and a policy.
    #[error(transparent)]
    Setup(#[from] TrainError),
    /// External simulators cannot be stepped in-process.
    #[error("env.kind = \"external\": the sensitivity needs an in-process environment")]
    External,
    /// An option out of range.
    #[error("{0}")]
    Option(String),
}

/// A recorded reference episode and the mean's outputs along it.
struct Reference {
    means: Vec<Vec<f32>>,
    obs: Vec<Vec<f32>>,
    /// Per step, per level: the level's output (level 0: actions; l ≥ 1: goals(l − 1)).
    outputs: Vec<Vec<Vec<f32>>>,
}

/// What `level` output at the last step: level 0 its actions, a level above
/// the goals held by the level below.
fn level_output(state: &fgrl_policy::PolicyState, actions: &[f32], level: usize) -> Vec<f32> {
    if level == 0 {
        actions.to_vec()
    } else {
        state.goals(level - 1).to_vec()
    }
}

fn record(
    proto: &EnvPrototype,
    policy: &Policy,
    means: Vec<Vec<f32>>,
    seed: u64,
    steps: usize,
) -> Reference {
    let spec = proto.spec();
    let levels = policy.num_levels();
    let mut env = proto.instantiate();
    let mut obs = vec![0.0f32; spec.obs_len()];
    let mut actions = vec![0.0f32; spec.action_len()];
    let mut state = policy.new_state();
    policy.reset(&mut state);
    env.reset(seed, &mut obs);
    let params: Vec<&[f32]> = means.iter().map(|m| m.as_slice()).collect();
    let mut rec = Reference {
        means: Vec::new(),
        obs: Vec::new(),
        outputs: Vec::new(),
    };
    for _ in 0..steps.max(1) {
        rec.obs.push(obs.clone());
        policy.act(&params, &obs, &mut state, &mut actions);
        rec.outputs.push(
            (0..levels)
                .map(|l| level_output(&state, &actions, l))
                .collect(),
        );
        if env.step(&actions, &mut obs).done() {
            break;
        }
    }
    rec.means = means;
    rec
}

/// Change accumulator of one comparison kind.
#[derive(Default)]
struct Change {
    differ: f64,
    count: f64,
    diff_sq: f64,
    ref_sq: f64,
}

impl Change {
    fn add(&mut self, kind: OutputKind, reference: &[f32], candidate: &[f32]) {
        match kind {
            OutputKind::Argmax { choices } => {
                for (r, c) in reference
                    .chunks_exact(choices.max(1))
                    .zip(candidate.chunks_exact(choices.max(1)))
                {
                    self.differ += f64::from(u8::from(argmax(r) != argmax(c)));
                    self.count += 1.0;
                }
            }
            OutputKind::Index { .. } => {
                for (r, c) in reference.iter().zip(candidate) {
                    self.differ += f64::from(u8::from(r != c));
                    self.count += 1.0;
                }
            }
            OutputKind::Relative => {
                for (&r, &c) in reference.iter().zip(candidate) {
                    self.diff_sq += f64::from(c - r).powi(2);
                    self.ref_sq += f64::from(r).powi(2);
                }
            }
        }
    }

    fn value(&self, kind: OutputKind) -> f64 {
        match kind {
            OutputKind::Argmax { .. } | OutputKind::Index { .. } if self.count > 0.0 => {
                self.differ / self.count
            }
            OutputKind::Relative if self.ref_sq > 0.0 => (self.diff_sq / self.ref_sq).sqrt(),
            // The mean's outputs are all zero (zero initial means): no scale.
            OutputKind::Relative => f64::NAN,
            _ => 0.0,
        }
    }
}

/// Index of the largest value (the first of equals).
fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in row.iter().enumerate() {
        if v > row[best] {
            best = i;
        }
    }
    best
}

fn output_kind(proto: &EnvPrototype, policy: &Policy, level: usize) -> OutputKind {
    if level == 0 {
        return match proto.spec().action_space {
            ActionSpace::Discrete { n } => OutputKind::Index { choices: n },
            ActionSpace::Continuous { .. } => OutputKind::Relative,
        };
    }
    match policy.config().goal_activation {
        GoalActivation::Softmax => {
            let below = level - 1;
            let nodes = policy.hierarchy().levels[below].node_names.len().max(1);
            OutputKind::Argmax {
                choices: policy.new_state().goals(below).len() / nodes,
            }
        }
        GoalActivation::Tanh => OutputKind::Relative,
    }
}

/// The change of `level` at `sigma` over the references (common noise: the
/// same `z` for every σ).
fn change_at(
    kind: OutputKind,
    policy: &Policy,
    refs: &[Reference],
    level: usize,
    sigma: f64,
    k: usize,
    salt: u64,
) -> f64 {
    let mut acc = Change::default();
    let mut state = policy.new_state();
    let mut actions = vec![0.0f32; refs[0].outputs[0][0].len()];
    for (m, r) in refs.iter().enumerate() {
        for c in 0..k {
            let mut rng =
                ChaCha8Rng::seed_from_u64(mix_seed(&[salt, m as u64, level as u64, c as u64]));
            let mut cand = r.means.clone();
            for x in cand[level].iter_mut() {
                let z: f64 = StandardNormal.sample(&mut rng);
                *x += (sigma * z) as f32;
            }
            let params: Vec<&[f32]> = cand.iter().map(|v| v.as_slice()).collect();
            policy.reset(&mut state);
            for (t, obs) in r.obs.iter().enumerate() {
                policy.act(&params, obs, &mut state, &mut actions);
                let out = level_output(&state, &actions, level);
                acc.add(kind, &r.outputs[t][level], &out);
            }
        }
    }
    acc.value(kind)
}

/// Bisection on ln σ in [1e-4, 4] for the σ whose change is `target`
/// (none if even σ = 4 stays below it).
pub(crate) fn sigma_for(mut change: impl FnMut(f64) -> f64, target: f64) -> Option<f64> {
    let (mut lo, mut hi) = (1e-4f64.ln(), 4f64.ln());
    if change(hi.exp()) < target {
        return None;
    }
    if change(lo.exp()) >= target {
        return Some(lo.exp());
    }
    for _ in 0..24 {
        let mid = 0.5 * (lo + hi);
        if change(mid.exp()) < target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some((0.5 * (lo + hi)).exp())
}

/// Measures the sensitivity of `config`'s policy at its initial means.
pub fn measure(
    config: &RunConfig,
    opts: &SensitivityOptions,
) -> Result<SensitivityReport, SensitivityError> {
    if opts.means == 0 || opts.perturbations == 0 {
        return Err(SensitivityError::Option(
            "--means and --perturbations must be at least 1".into(),
        ));
    }
    if opts.sigmas.iter().any(|s| !(s.is_finite() && *s >= 0.0)) {
        return Err(SensitivityError::Option(
            "--sigmas must be finite and >= 0".into(),
        ));
    }
    let (proto, policy) = build_parts(config).map_err(TrainError::from)?;
    if proto.is_external() {
        return Err(SensitivityError::External);
    }
    let mut refs = Vec::with_capacity(opts.means);
    for m in 0..opts.means {
        let mut cfg = config.clone();
        cfg.run.seed = config.run.seed + m as u64;
        let means = initial_means(&cfg, &policy)?;
        let seed = mix_seed(&[cfg.run.seed, 0x5e_u64]);
        refs.push(record(&proto, &policy, means, seed, opts.steps));
    }
    let salt = config.run.seed;
    let counts = policy.param_counts();
    let levels = (0..policy.num_levels())
        .map(|l| {
            let kind = output_kind(&proto, &policy, l);
            let h = &policy.hierarchy().levels;
            let output = if l == 0 {
                "actions".to_string()
            } else {
                format!("goals to {}", h[l - 1].name)
            };
            let change = opts
                .sigmas
                .iter()
                .map(|&s| change_at(kind, &policy, &refs, l, s, opts.perturbations, salt))
                .collect();
            let sigma_for_target = opts.target.and_then(|t| {
                sigma_for(
                    |s| change_at(kind, &policy, &refs, l, s, opts.perturbations, salt),
                    t,
                )
            });
            LevelSensitivity {
                level: l,
                name: h
                    .get(l)
                    .map(|x| x.name.clone())
                    .unwrap_or_else(|| format!("level {l}")),
                output,
                kind,
                params: counts[l],
                change,
                sigma_for_target,
            }
        })
        .collect();
    Ok(SensitivityReport {
        sigmas: opts.sigmas.clone(),
        config_sigma0: config.optimizer.sigma0,
        levels,
        target: opts.target,
        reference_steps: refs.iter().map(|r| r.obs.len()).sum(),
    })
}

impl SensitivityReport {
    /// A markdown table: one row per level, one column per σ.
    pub fn markdown(&self) -> String {
        let mut s = String::from("| level | output | params | compared by |");
        for sg in &self.sigmas {
            s += &format!(" σ = {sg} |");
        }
        if let Some(t) = self.target {
            s += &format!(" σ for {t} |");
        }
        s += "\n|---|---|---|---|";
        for _ in &self.sigmas {
            s += "---|";
        }
        if self.target.is_some() {
            s += "---|";
        }
        s += "\n";
        for l in &self.levels {
            let how = match l.kind {
                OutputKind::Argmax { choices } | OutputKind::Index { choices } => {
                    format!(
                        "choice of {choices} (chance {:.2})",
                        1.0 - 1.0 / choices as f64
                    )
                }
                OutputKind::Relative => "RMS(Δ)/RMS".to_string(),
            };
            s += &format!(
                "| {} ({}) | {} | {} | {} |",
                l.level, l.name, l.output, l.params, how
            );
            for c in &l.change {
                if c.is_nan() {
                    s += " n/a (mean's output 0) |";
                } else {
                    s += &format!(" {c:.3} |");
                }
            }
            if self.target.is_some() {
                match l.sigma_for_target {
                    Some(x) => s += &format!(" {x:.4} |"),
                    None => s += " unreachable |",
                }
            }
            s += "\n";
        }
        s
    }

    /// CSV: level, name, output, params, sigma, change.
    pub fn csv(&self) -> String {
        let mut s = String::from("level,name,output,params,sigma,change\n");
        for l in &self.levels {
            for (sg, c) in self.sigmas.iter().zip(&l.change) {
                s += &format!(
                    "{},{},{},{},{},{:.6}\n",
                    l.level, l.name, l.output, l.params, sg, c
                );
            }
        }
        s
    }
}
