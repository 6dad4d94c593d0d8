//! The per-level optimiser of a hierarchy: one CMA-ES per level (the method)
//! or one over all parameters (the "joint" ablation), with per-level fitness.
//!
//! Candidate `k` of a generation is the tuple (sample `k` of level 0, sample
//! `k` of level 1, ...): levels are paired by index and all update every
//! generation. The fitness told to level `l` is its own return minus
//! `l2_decay × mean(θ_l²)`; the joint optimiser is told the top level's return.
//!
//! Off the paper, a run can restart its search when the top level stops
//! improving ([`OptimizerConfig::restart_patience`]): every optimiser starts
//! again from a fresh initial mean with σ0 and the initial covariance, as
//! IPOP-CMA-ES does (without its population growth). Where a run starts
//! decides whether it solves the larger clustering cells; a restart is a new
//! start within the same budget. On FGNN (6, 10) one start in eleven solved
//! (`results/clustering/probe-b6-restarts/`): a small gain, not a fix.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::cmaes::{CmaConfig, CmaError, CmaEs, CmaState, CovarianceModel};
use crate::recipe::SamplingRecipe;

/// How the hierarchy's parameters are split between optimisers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OptimizationMode {
    /// One CMA-ES per level, each on its own return (the method).
    #[default]
    PerLevel,
    /// One CMA-ES over all levels on the top level's return (ablation).
    Joint,
}

/// Initial mean of the search distribution.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InitialMean {
    /// Uniform in [-r, r] per coordinate, r = [`OptimizerConfig::initial_range`]
    /// (the reference code: r = 1).
    #[default]
    Uniform,
    /// All zeros.
    Zeros,
}

/// Which covariance model (config spelling).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Covariance {
    /// Diagonal (sep-CMA-ES), the default.
    #[default]
    Separable,
    /// Full covariance, lazily decomposed off the critical path.
    Full,
    /// No covariance learning, σ only (see [`CovarianceModel::Isotropic`]).
    Isotropic,
}

/// The `[optimizer]` table of a run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimizerConfig {
    /// Population size λ (candidates per generation).
    #[serde(default = "default_population")]
    pub population: usize,
    /// Initial step size σ0.
    #[serde(default = "default_sigma0")]
    pub sigma0: f64,
    /// Covariance model.
    #[serde(default)]
    pub covariance: Covariance,
    /// Per-level or joint optimisation.
    #[serde(default)]
    pub mode: OptimizationMode,
    /// L2 weight decay on each level's parameters.
    #[serde(default = "default_l2")]
    pub l2_decay: f64,
    /// Initial mean.
    #[serde(default)]
    pub initial_mean: InitialMean,
    /// Half-width r of the uniform initial mean (the reference: 1, where the
    /// message-passing models start in the chaotic regime of random tanh
    /// networks). A smaller r starts nearer the ordered regime; on Walker
    /// that did not raise the return.
    #[serde(default = "default_initial_range")]
    pub initial_range: f64,
    /// Restart the search after this many generations in which the top
    /// level's mean fitness has not beaten its best since the last (re)start
    /// by more than [`restart_tolerance`](Self::restart_tolerance); 0: never
    /// (the paper).
    #[serde(default)]
    pub restart_patience: u64,
    /// Least gain in the top level's mean fitness that counts as progress.
    #[serde(default)]
    pub restart_tolerance: f64,
    /// No more restarts once the top level's mean fitness has reached this
    /// (the task is being solved); absent: no such bound.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restart_target: Option<f64>,
}

fn default_population() -> usize {
    64
}
fn default_sigma0() -> f64 {
    0.25
}
fn default_l2() -> f64 {
    0.01
}
fn default_initial_range() -> f64 {
    1.0
}

impl OptimizerConfig {
    /// Checks what [`CmaConfig`] does not: the initial mean's range. The
    /// runtime's config check calls it too, so the rule is written once.
    pub fn validate(&self) -> Result<(), TrainerError> {
        let r = self.initial_range;
        if !(r.is_finite() && r > 0.0) {
            return Err(TrainerError::Config(format!(
                "optimizer.initial_range must be a positive number, got {r}"
            )));
        }
        let tol = self.restart_tolerance;
        if !(tol.is_finite() && tol >= 0.0) {
            return Err(TrainerError::Config(format!(
                "optimizer.restart_tolerance must be a number of at least 0, got {tol}"
            )));
        }
        if let Some(t) = self.restart_target.filter(|t| !t.is_finite()) {
            return Err(TrainerError::Config(format!(
                "optimizer.restart_target must be a finite number, got {t}"
            )));
        }
        Ok(())
    }
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        OptimizerConfig {
            population: default_population(),
            sigma0: default_sigma0(),
            covariance: Covariance::default(),
            mode: OptimizationMode::default(),
            l2_decay: default_l2(),
            initial_mean: InitialMean::default(),
            initial_range: default_initial_range(),
            restart_patience: 0,
            restart_tolerance: 0.0,
            restart_target: None,
        }
    }
}

/// Errors of the population trainer.
#[derive(Debug, thiserror::Error)]
pub enum TrainerError {
    /// An optimiser failed.
    #[error("CMA-ES of level {level}: {cause}")]
    Cma {
        /// The hierarchy level.
        level: usize,
        /// Why it failed.
        cause: CmaError,
    },
    /// Returns do not fit the generation.
    #[error("returns: {0}")]
    Returns(String),
    /// The configuration cannot be used.
    #[error("{0}")]
    Config(String),
    /// A saved state does not fit the model.
    #[error("trainer state: {0}")]
    State(String),
}

/// One generation's candidates, tagged with the generation index.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Generation {
    /// Generation index (0-based).
    pub index: u64,
    /// `candidates[k][l]`: level `l`'s parameters of candidate `k`.
    pub candidates: Vec<Vec<Vec<f32>>>,
}

/// The serialisable state of a [`PopulationTrainer`].
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainerState {
    /// The configuration it was built with.
    pub config: OptimizerConfig,
    /// Parameter count of each level.
    pub level_sizes: Vec<usize>,
    /// Completed generations.
    pub generation: u64,
    /// One state per optimiser.
    pub optimizers: Vec<CmaState>,
    /// The run's seed (absent from checkpoints written before restarts).
    #[serde(default)]
    pub seed: Option<u64>,
    /// Restart bookkeeping (absent from checkpoints written before restarts:
    /// no restart yet).
    #[serde(default)]
    pub restart: RestartState,
}

/// Where the search stands against [`OptimizerConfig::restart_patience`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RestartState {
    /// Restarts so far.
    pub restarts: u32,
    /// Best mean top-level fitness of a generation since the last (re)start.
    pub best_mean: Option<f64>,
    /// Generations since `best_mean` last improved by more than the tolerance.
    pub stalled: u64,
    /// Whether the mean fitness has reached `restart_target`.
    pub target_reached: bool,
}

impl RestartState {
    /// Takes a generation's mean top-level fitness; true when the search
    /// should start again.
    fn observe(&mut self, mean: f64, config: &OptimizerConfig) -> bool {
        if config.restart_target.is_some_and(|t| mean >= t) {
            self.target_reached = true;
        }
        match self.best_mean {
            Some(b) if mean <= b + config.restart_tolerance => self.stalled += 1,
            _ => {
                self.best_mean = Some(mean);
                self.stalled = 0;
            }
        }
        config.restart_patience > 0
            && self.stalled >= config.restart_patience
            && !self.target_reached
    }
}

/// One CMA-ES per level (or one joint), ask/tell over per-level f32 vectors.
#[derive(Debug)]
pub struct PopulationTrainer {
    config: OptimizerConfig,
    level_sizes: Vec<usize>,
    optimizers: Vec<CmaEs>,
    generation: u64,
    seed: u64,
    restart: RestartState,
}

impl PopulationTrainer {
    /// Builds the optimisers; level `l` uses seed `seed + l`.
    pub fn new(
        config: OptimizerConfig,
        level_sizes: Vec<usize>,
        seed: u64,
    ) -> Result<Self, TrainerError> {
        config.validate()?;
        let optimizers = fresh_optimizers(&config, &level_sizes, seed, 0)?;
        Ok(PopulationTrainer {
            config,
            level_sizes,
            optimizers,
            generation: 0,
            seed,
            restart: RestartState::default(),
        })
    }

    /// Restores a trainer; `level_sizes` must match the saved ones.
    pub fn from_state(state: TrainerState, level_sizes: &[usize]) -> Result<Self, TrainerError> {
        if state.level_sizes != level_sizes {
            return Err(TrainerError::State(format!(
                "saved for levels of sizes {:?}, the model has {:?}",
                state.level_sizes, level_sizes
            )));
        }
        let optimizers = state
            .optimizers
            .into_iter()
            .enumerate()
            .map(|(l, s)| {
                CmaEs::from_state(s).map_err(|cause| TrainerError::Cma { level: l, cause })
            })
            .collect::<Result<Vec<_>, _>>()?;
        // Checkpoints from before restarts have no seed and never restarted,
        // so level 0's optimiser still has the run's seed.
        let seed = state.seed.unwrap_or_else(|| optimizers[0].config().seed);
        Ok(PopulationTrainer {
            config: state.config,
            level_sizes: state.level_sizes,
            optimizers,
            generation: state.generation,
            seed,
            restart: state.restart,
        })
    }

    /// The whole state, for checkpoints.
    pub fn state(&self) -> TrainerState {
        TrainerState {
            config: self.config.clone(),
            level_sizes: self.level_sizes.clone(),
            generation: self.generation,
            optimizers: self.optimizers.iter().map(|o| o.state()).collect(),
            seed: Some(self.seed),
            restart: self.restart.clone(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &OptimizerConfig {
        &self.config
    }
    /// Completed generations.
    pub fn generation(&self) -> u64 {
        self.generation
    }
    /// Restarts of the search so far ([`OptimizerConfig::restart_patience`]).
    pub fn restarts(&self) -> u32 {
        self.restart.restarts
    }
    /// Population size.
    pub fn population(&self) -> usize {
        self.config.population
    }
    /// Parameter count of each level.
    pub fn level_sizes(&self) -> &[usize] {
        &self.level_sizes
    }

    /// The candidates of the current generation (the same ones until [`tell`](Self::tell)).
    pub fn ask(&mut self) -> Generation {
        let lambda = self.config.population;
        let mut candidates = vec![Vec::with_capacity(self.level_sizes.len()); lambda];
        match self.config.mode {
            OptimizationMode::PerLevel => {
                for opt in &mut self.optimizers {
                    for (k, x) in opt.ask().iter().enumerate() {
                        candidates[k].push(x.iter().map(|&v| v as f32).collect());
                    }
                }
            }
            OptimizationMode::Joint => {
                let xs = self.optimizers[0].ask();
                for (k, x) in xs.iter().enumerate() {
                    candidates[k] = split(x, &self.level_sizes);
                }
            }
        }
        Generation {
            index: self.generation,
            candidates,
        }
    }

    /// Tells the per-candidate, per-level returns (higher is better) of the
    /// generation from [`ask`](Self::ask). Returns the fitness (return minus
    /// L2 decay) of each optimiser, `[optimizer][candidate]`.
    pub fn tell(
        &mut self,
        generation: &Generation,
        returns: &[Vec<f64>],
    ) -> Result<Vec<Vec<f64>>, TrainerError> {
        if generation.index != self.generation {
            return Err(TrainerError::Returns(format!(
                "returns are for generation {}, the trainer is at generation {}",
                generation.index, self.generation
            )));
        }
        let lambda = self.config.population;
        let levels = self.level_sizes.len();
        if returns.len() != lambda {
            return Err(TrainerError::Returns(format!(
                "{} candidates' returns given, the population is {lambda}",
                returns.len()
            )));
        }
        if let Some((k, r)) = returns.iter().enumerate().find(|(_, r)| r.len() != levels) {
            return Err(TrainerError::Returns(format!(
                "candidate {k}: {} level returns given, the model has {levels} levels",
                r.len()
            )));
        }
        let l2 = self.config.l2_decay;
        let mut all = Vec::new();
        match self.config.mode {
            OptimizationMode::PerLevel => {
                for (l, opt) in self.optimizers.iter_mut().enumerate() {
                    let fit: Vec<f64> = (0..lambda)
                        .map(|k| returns[k][l] - l2 * mean_square(&generation.candidates[k][l]))
                        .collect();
                    let neg: Vec<f64> = fit.iter().map(|f| -f).collect();
                    opt.tell(&neg)
                        .map_err(|cause| TrainerError::Cma { level: l, cause })?;
                    all.push(fit);
                }
            }
            OptimizationMode::Joint => {
                let fit: Vec<f64> = (0..lambda)
                    .map(|k| {
                        let all: Vec<f32> = generation.candidates[k].concat();
                        returns[k][levels - 1] - l2 * mean_square(&all)
                    })
                    .collect();
                let neg: Vec<f64> = fit.iter().map(|f| -f).collect();
                self.optimizers[0]
                    .tell(&neg)
                    .map_err(|cause| TrainerError::Cma { level: 0, cause })?;
                all.push(fit);
            }
        }
        self.generation += 1;
        let top = all.last().expect("at least one optimiser");
        if self
            .restart
            .observe(top.iter().sum::<f64>() / lambda as f64, &self.config)
        {
            let count = self.restart.restarts + 1;
            self.optimizers = fresh_optimizers(&self.config, &self.level_sizes, self.seed, count)?;
            self.restart = RestartState {
                restarts: count,
                ..RestartState::default()
            };
        }
        Ok(all)
    }

    /// The current means, one vector per level.
    pub fn means(&self) -> Vec<Vec<f32>> {
        match self.config.mode {
            OptimizationMode::PerLevel => self
                .optimizers
                .iter()
                .map(|o| o.mean().iter().map(|&v| v as f32).collect())
                .collect(),
            OptimizationMode::Joint => split(self.optimizers[0].mean(), &self.level_sizes),
        }
    }

    /// The distribution the pending candidates of [`ask`](Self::ask) were
    /// drawn from, to rebuild them elsewhere ([`SamplingRecipe`]); `None`
    /// before `ask`, with full covariance, or for candidates restored from
    /// a checkpoint that did not keep the random stream.
    pub fn sampling_recipe(&self) -> Option<SamplingRecipe> {
        Some(SamplingRecipe {
            generation: self.generation,
            mode: self.config.mode,
            level_sizes: self.level_sizes.clone(),
            optimizers: self
                .optimizers
                .iter()
                .map(|o| o.sampling_recipe())
                .collect::<Option<Vec<_>>>()?,
        })
    }

    /// Step size of each level (the joint optimiser's for every level in joint mode).
    pub fn sigmas(&self) -> Vec<f64> {
        match self.config.mode {
            OptimizationMode::PerLevel => self.optimizers.iter().map(|o| o.sigma()).collect(),
            OptimizationMode::Joint => vec![self.optimizers[0].sigma(); self.level_sizes.len()],
        }
    }
}

/// The optimisers of (re)start `restart` (0: the run's first): level `l`
/// of the first start uses seed `seed + l`, later starts a seed mixed from
/// it and the restart's index.
fn fresh_optimizers(
    config: &OptimizerConfig,
    level_sizes: &[usize],
    seed: u64,
    restart: u32,
) -> Result<Vec<CmaEs>, TrainerError> {
    let model = match config.covariance {
        Covariance::Separable => CovarianceModel::Separable,
        Covariance::Full => CovarianceModel::Full,
        Covariance::Isotropic => CovarianceModel::Isotropic,
    };
    let dims: Vec<usize> = match config.mode {
        OptimizationMode::PerLevel => level_sizes.to_vec(),
        OptimizationMode::Joint => vec![level_sizes.iter().sum()],
    };
    let r = config.initial_range;
    let mut optimizers = Vec::new();
    for (l, &dim) in dims.iter().enumerate() {
        let mut s = seed.wrapping_add(l as u64);
        if restart > 0 {
            s ^= u64::from(restart).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        }
        // The initial mean has its own stream so that it does not shift the sampling stream.
        let mut rng = ChaCha8Rng::seed_from_u64(s ^ 0x6d65_616e_5f69_6e69);
        let mean0: Vec<f64> = match config.initial_mean {
            InitialMean::Uniform => (0..dim).map(|_| r * rng.random_range(-1.0..1.0)).collect(),
            InitialMean::Zeros => vec![0.0; dim],
        };
        let cfg = CmaConfig {
            dim,
            population: config.population,
            sigma0: config.sigma0,
            model,
            seed: s,
        };
        optimizers
            .push(CmaEs::new(cfg, mean0).map_err(|cause| TrainerError::Cma { level: l, cause })?);
    }
    Ok(optimizers)
}

pub(crate) fn split(x: &[f64], sizes: &[usize]) -> Vec<Vec<f32>> {
    let mut out = Vec::with_capacity(sizes.len());
    let mut at = 0;
    for &s in sizes {
        out.push(x[at..at + s].iter().map(|&v| v as f32).collect());
        at += s;
    }
    out
}

fn mean_square(x: &[f32]) -> f64 {
    if x.is_empty() {
        return 0.0;
    }
    x.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>() / x.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quad_returns(g: &Generation) -> Vec<Vec<f64>> {
        g.candidates
            .iter()
            .map(|c| {
                c.iter()
                    .map(|p| -p.iter().map(|&v| ((v - 0.3) as f64).powi(2)).sum::<f64>())
                    .collect()
            })
            .collect()
    }

    #[test]
    fn per_level_optimisers_improve_their_own_return() {
        let cfg = OptimizerConfig {
            population: 16,
            sigma0: 0.3,
            l2_decay: 0.0,
            ..Default::default()
        };
        let mut t = PopulationTrainer::new(cfg, vec![5, 3], 1).unwrap();
        for _ in 0..150 {
            let g = t.ask();
            let r = quad_returns(&g);
            t.tell(&g, &r).unwrap();
        }
        for m in t.means() {
            for v in m {
                assert!((v - 0.3).abs() < 0.05, "{v}");
            }
        }
    }

    #[test]
    fn state_round_trip_continues_identically() {
        for mode in [OptimizationMode::PerLevel, OptimizationMode::Joint] {
            let cfg = OptimizerConfig {
                population: 8,
                mode,
                ..Default::default()
            };
            let mut a = PopulationTrainer::new(cfg, vec![4, 6, 2], 9).unwrap();
            for _ in 0..3 {
                let g = a.ask();
                a.tell(&g, &quad_returns(&g)).unwrap();
            }
            let mut b = PopulationTrainer::from_state(a.state(), &[4, 6, 2]).unwrap();
            for _ in 0..3 {
                let (ga, gb) = (a.ask(), b.ask());
                assert_eq!(ga, gb);
                a.tell(&ga, &quad_returns(&ga)).unwrap();
                b.tell(&gb, &quad_returns(&gb)).unwrap();
            }
            assert_eq!(a.means(), b.means());
            assert!(PopulationTrainer::from_state(a.state(), &[4, 6]).is_err());
        }
    }

    #[test]
    fn a_sampling_recipe_rebuilds_the_generation() {
        for mode in [OptimizationMode::PerLevel, OptimizationMode::Joint] {
            let cfg = OptimizerConfig {
                population: 6,
                mode,
                ..Default::default()
            };
            let mut t = PopulationTrainer::new(cfg, vec![4, 3], 5).unwrap();
            assert!(t.sampling_recipe().is_none());
            for _ in 0..3 {
                let means = t.means();
                let g = t.ask();
                let r = t.sampling_recipe().unwrap();
                assert_eq!(r.candidates(), g.candidates);
                assert_eq!(r.means(), means);
                t.tell(&g, &quad_returns(&g)).unwrap();
            }
        }
    }

    #[test]
    fn the_initial_range_scales_the_uniform_mean() {
        let wide = PopulationTrainer::new(OptimizerConfig::default(), vec![50, 20], 3).unwrap();
        let cfg = OptimizerConfig {
            initial_range: 0.1,
            ..Default::default()
        };
        let narrow = PopulationTrainer::new(cfg.clone(), vec![50, 20], 3).unwrap();
        for (w, n) in wide.means().iter().zip(narrow.means()) {
            assert!(w.iter().any(|v| v.abs() > 0.5));
            for (a, b) in w.iter().zip(&n) {
                assert!((a * 0.1 - b).abs() < 1e-6, "{a} {b}");
            }
        }
        for r in [0.0, -1.0, f64::NAN] {
            let bad = OptimizerConfig {
                initial_range: r,
                ..cfg.clone()
            };
            let msg = PopulationTrainer::new(bad, vec![5], 0)
                .unwrap_err()
                .to_string();
            assert!(msg.contains("optimizer.initial_range"), "{msg}");
        }
    }

    /// Every candidate's return is `value` at every level: no progress.
    fn flat_returns(g: &Generation, value: f64) -> Vec<Vec<f64>> {
        g.candidates.iter().map(|c| vec![value; c.len()]).collect()
    }

    #[test]
    fn a_stalled_search_restarts_from_a_fresh_mean_and_resumes_exactly() {
        for mode in [OptimizationMode::PerLevel, OptimizationMode::Joint] {
            let cfg = OptimizerConfig {
                population: 8,
                sigma0: 0.2,
                mode,
                l2_decay: 0.0,
                restart_patience: 3,
                restart_tolerance: 0.1,
                ..Default::default()
            };
            let mut t = PopulationTrainer::new(cfg.clone(), vec![4, 3], 7).unwrap();
            let first = t.means();
            // Gains of 0.03 a generation stay under the tolerance: stalled.
            let mut copy = None;
            for gen in 0..4 {
                let g = t.ask();
                t.tell(&g, &flat_returns(&g, 0.03 * gen as f64)).unwrap();
                assert_eq!(
                    t.restarts(),
                    u32::from(gen == 3),
                    "{mode:?} generation {gen}"
                );
                if gen == 1 {
                    copy = Some(PopulationTrainer::from_state(t.state(), &[4, 3]).unwrap());
                }
            }
            let second = t.means();
            assert_ne!(first, second);
            assert!(t.sigmas().iter().all(|&s| s == 0.2), "{:?}", t.sigmas());
            for m in &second {
                assert!(m.iter().all(|v| v.abs() <= 1.0));
            }
            // The same run resumed before the restart makes the same restart.
            let mut b = copy.unwrap();
            for gen in 2..4 {
                let g = b.ask();
                b.tell(&g, &flat_returns(&g, 0.03 * gen as f64)).unwrap();
            }
            assert_eq!(b.restarts(), 1);
            assert_eq!(b.means(), second);
            assert_eq!(b.ask(), t.ask());
            // Progress above the tolerance keeps the search going.
            let mut c = PopulationTrainer::new(cfg, vec![4, 3], 7).unwrap();
            for gen in 0..10 {
                let g = c.ask();
                c.tell(&g, &flat_returns(&g, 0.2 * gen as f64)).unwrap();
            }
            assert_eq!(c.restarts(), 0);
        }
    }

    #[test]
    fn no_restart_once_the_target_is_reached_or_when_off() {
        let cfg = OptimizerConfig {
            population: 8,
            restart_patience: 2,
            restart_target: Some(1.0),
            ..Default::default()
        };
        let mut t = PopulationTrainer::new(cfg.clone(), vec![3], 1).unwrap();
        for value in [2.0, 0.0, 0.0, 0.0, 0.0] {
            let g = t.ask();
            t.tell(&g, &flat_returns(&g, value)).unwrap();
        }
        assert_eq!(t.restarts(), 0);
        let off = OptimizerConfig {
            restart_patience: 0,
            ..cfg.clone()
        };
        let mut t = PopulationTrainer::new(off, vec![3], 1).unwrap();
        for _ in 0..6 {
            let g = t.ask();
            t.tell(&g, &flat_returns(&g, 0.0)).unwrap();
        }
        assert_eq!(t.restarts(), 0);
        for (bad, key) in [
            (
                OptimizerConfig {
                    restart_tolerance: -1.0,
                    ..cfg.clone()
                },
                "optimizer.restart_tolerance",
            ),
            (
                OptimizerConfig {
                    restart_target: Some(f64::INFINITY),
                    ..cfg.clone()
                },
                "optimizer.restart_target",
            ),
        ] {
            let msg = PopulationTrainer::new(bad, vec![3], 0)
                .unwrap_err()
                .to_string();
            assert!(msg.contains(key), "{msg}");
        }
    }

    #[test]
    fn wrong_returns_are_refused() {
        let mut t = PopulationTrainer::new(OptimizerConfig::default(), vec![3, 2], 0).unwrap();
        let g = t.ask();
        let msg = t.tell(&g, &vec![vec![0.0; 2]; 5]).unwrap_err().to_string();
        assert!(msg.contains("population is 64"), "{msg}");
        let msg = t.tell(&g, &vec![vec![0.0; 3]; 64]).unwrap_err().to_string();
        assert!(msg.contains("2 levels"), "{msg}");
        let mut stale = g.clone();
        stale.index = 5;
        assert!(t.tell(&stale, &vec![vec![0.0; 2]; 64]).is_err());
    }
}
