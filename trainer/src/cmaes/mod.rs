//! CMA-ES (minimisation) with an ask/tell interface and an exactly resumable,
//! serialisable state.
//!
//! Three covariance models:
//! - [`CovarianceModel::Separable`] (default): diagonal covariance, O(n) time
//!   and memory per candidate (Ros & Hansen 2008, learning rates × (n + 2)/3).
//! - [`CovarianceModel::Isotropic`]: no covariance learning, σ only (the
//!   separable model's sampling with the diagonal held at 1).
//! - [`CovarianceModel::Full`]: full covariance with active (negative-weight)
//!   update after Hansen's tutorial. The O(n³) eigendecomposition is done
//!   lazily, on a background thread: it is started at the end of a `tell` and
//!   picked up at the end of the next `tell`, so sampling uses B, D that lag
//!   one decomposition behind. The lag is fixed, so runs are reproducible.
//!
//! ```
//! use fgrl_trainer::cmaes::{CmaConfig, CmaEs};
//! let mut es = CmaEs::new(CmaConfig::new(3, 0.5, 7), vec![0.5; 3]).unwrap();
//! for _ in 0..200 {
//!     let f: Vec<f64> = es.ask().iter().map(|x| x.iter().map(|v| v * v).sum()).collect();
//!     es.tell(&f).unwrap();
//! }
//! assert!(es.best().unwrap().0 < 1e-10);
//! ```
//!
//! # Resuming
//! [`CmaEs::state`] captures everything (RNG, pending candidates, a pending
//! decomposition); `CmaEs::from_state(es.state())` continues bit-identically
//! on the same build and CPU. Use [`CmaState::to_bytes`] (MessagePack, exact
//! for f64) to store states; JSON float parsing is not guaranteed exact.
//!
//! # Timing
//! Time `ask` and `tell` separately, excluding the objective; see
//! [`time_ask_tell`], which does exactly that with a cheap sphere objective.

#![forbid(unsafe_code)]

mod error;
mod full;
mod params;
mod recipe;
mod sep;
mod state;
mod timing;

pub use error::CmaError;
pub use recipe::SepRecipe;
pub use state::CmaState;
pub use timing::{time_ask_tell, AskTellTiming};

use params::Params;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// Smallest step size accepted after an update.
pub const SIGMA_MIN: f64 = 1e-200;
/// Largest step size accepted after an update.
pub const SIGMA_MAX: f64 = 1e200;
/// Covariance condition number above which a multiple of the identity is
/// added to the covariance (as pycma does).
pub const MAX_CONDITION: f64 = 1e14;

/// Shape of the covariance matrix.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum CovarianceModel {
    /// Diagonal covariance (sep-CMA-ES), linear time and memory.
    #[default]
    Separable,
    /// Full covariance (active CMA-ES), O(n²) memory.
    Full,
    /// No covariance learning: C stays I and only σ adapts (a (μ/μ_w, λ)
    /// evolution strategy with cumulative step-size adaptation). At the
    /// dimensions of fgrl's levels (thousands) the full model's learning
    /// rates, ~2/n² and ~2μ_eff/n², leave C nearly I for thousands of
    /// generations, so this is what the full model does there at the
    /// separable model's cost; it tells apart what the separable model's
    /// faster diagonal learning does.
    Isotropic,
}

/// Optimiser configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CmaConfig {
    /// Search-space dimension n ≥ 1.
    pub dim: usize,
    /// Population size λ ≥ 2; see [`CmaConfig::default_population`].
    pub population: usize,
    /// Initial step size σ₀ > 0.
    pub sigma0: f64,
    /// Covariance model.
    pub model: CovarianceModel,
    /// Seed of the ChaCha8 random stream.
    pub seed: u64,
}

impl CmaConfig {
    /// Default λ = 4 + ⌊3 ln n⌋, separable model.
    pub fn new(dim: usize, sigma0: f64, seed: u64) -> Self {
        Self {
            dim,
            population: Self::default_population(dim),
            sigma0,
            model: CovarianceModel::default(),
            seed,
        }
    }

    /// Hansen's default population size 4 + ⌊3 ln n⌋.
    pub fn default_population(dim: usize) -> usize {
        4 + (3.0 * (dim.max(1) as f64).ln()).floor() as usize
    }

    fn validate(&self) -> Result<(), CmaError> {
        if self.dim == 0 {
            return Err(CmaError::InvalidConfig("dim must be at least 1".into()));
        }
        if self.population < 2 {
            return Err(CmaError::InvalidConfig(format!(
                "population must be at least 2, got {}",
                self.population
            )));
        }
        if !(self.sigma0.is_finite() && (SIGMA_MIN..=SIGMA_MAX).contains(&self.sigma0)) {
            return Err(CmaError::InvalidConfig(format!(
                "sigma0 must be finite and in [{SIGMA_MIN:e}, {SIGMA_MAX:e}], got {}",
                self.sigma0
            )));
        }
        if self.model == CovarianceModel::Full {
            self.dim
                .checked_mul(self.dim)
                .filter(|nn| nn.checked_mul(8).is_some())
                .ok_or_else(|| {
                    CmaError::InvalidConfig(format!("dim {} too large for Full", self.dim))
                })?;
        }
        Ok(())
    }
}

/// Covariance representation.
#[derive(Debug)]
enum Cov {
    Sep(sep::SepCov),
    Full(Box<full::FullCov>),
}

/// The CMA-ES optimiser (minimisation).
pub struct CmaEs {
    config: CmaConfig,
    params: Params,
    generation: u64,
    mean: Vec<f64>,
    sigma: f64,
    /// Conjugate evolution path pσ.
    ps: Vec<f64>,
    /// Evolution path pc.
    pc: Vec<f64>,
    cov: Cov,
    rng: ChaCha8Rng,
    /// Standard-normal draws of the current generation, λ rows of n.
    z: Vec<f64>,
    candidates: Vec<Vec<f64>>,
    /// `ask` produced `candidates` and `tell` has not consumed them yet.
    pending: bool,
    /// The random stream as the pending `ask` found it: with the mean, σ
    /// and the diagonal it rebuilds the candidates ([`SepRecipe`]).
    rng_at_ask: Option<ChaCha8Rng>,
    best: Option<(f64, Vec<f64>)>,
    // Scratch buffers (not part of the state).
    order: Vec<usize>,
    zw: Vec<f64>,
    yw: Vec<f64>,
    white: Vec<f64>,
}

impl std::fmt::Debug for CmaEs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CmaEs")
            .field("config", &self.config)
            .field("generation", &self.generation)
            .field("sigma", &self.sigma)
            .field("best", &self.best.as_ref().map(|b| b.0))
            .finish_non_exhaustive()
    }
}

impl CmaEs {
    /// Starts at `mean0` with covariance I and step size `config.sigma0`.
    pub fn new(config: CmaConfig, mean0: Vec<f64>) -> Result<Self, CmaError> {
        config.validate()?;
        let n = config.dim;
        if mean0.len() != n {
            return Err(CmaError::MeanLength {
                expected: n,
                got: mean0.len(),
            });
        }
        if let Some((index, &value)) = mean0.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(CmaError::NonFiniteMean { index, value });
        }
        let cov = match config.model {
            CovarianceModel::Separable | CovarianceModel::Isotropic => {
                Cov::Sep(sep::SepCov::new(n))
            }
            CovarianceModel::Full => Cov::Full(Box::new(full::FullCov::new(n, config.population))),
        };
        let rng = ChaCha8Rng::seed_from_u64(config.seed);
        Ok(Self::assemble(
            config,
            0,
            mean0,
            None,
            vec![0.0; n],
            vec![0.0; n],
            cov,
            rng,
            None,
            None,
        ))
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        config: CmaConfig,
        generation: u64,
        mean: Vec<f64>,
        sigma: Option<f64>,
        ps: Vec<f64>,
        pc: Vec<f64>,
        cov: Cov,
        rng: ChaCha8Rng,
        pending: Option<(Vec<f64>, Vec<Vec<f64>>)>,
        best: Option<(f64, Vec<f64>)>,
    ) -> Self {
        let (n, lambda) = (config.dim, config.population);
        let params = Params::new(n, lambda, config.model);
        let (z, candidates, is_pending) = match pending {
            Some((z, c)) => (z, c, true),
            None => (vec![0.0; n * lambda], vec![vec![0.0; n]; lambda], false),
        };
        let mut es = Self {
            sigma: sigma.unwrap_or(config.sigma0),
            config,
            params,
            generation,
            mean,
            ps,
            pc,
            cov,
            rng,
            z,
            candidates,
            pending: is_pending,
            rng_at_ask: None,
            best,
            order: (0..lambda).collect(),
            zw: vec![0.0; n],
            yw: vec![0.0; n],
            white: vec![0.0; n],
        };
        if is_pending {
            if let Cov::Full(f) = &mut es.cov {
                f.compute_steps(&es.z);
            }
        }
        es
    }

    /// The λ candidates of the current generation (each of length n).
    ///
    /// Calling `ask` again before `tell` returns the same candidates.
    pub fn ask(&mut self) -> &[Vec<f64>] {
        if !self.pending {
            self.rng_at_ask = Some(self.rng.clone());
            for v in &mut self.z {
                *v = self.rng.sample(StandardNormal);
            }
            match &mut self.cov {
                Cov::Sep(s) => s.sample(&self.z, &self.mean, self.sigma, &mut self.candidates),
                Cov::Full(f) => {
                    f.compute_steps(&self.z);
                    f.sample(&self.mean, self.sigma, &mut self.candidates);
                }
            }
            self.pending = true;
        }
        &self.candidates
    }

    /// Updates the distribution from the fitness (lower is better) of the
    /// candidates returned by the last [`ask`](Self::ask), in that order.
    pub fn tell(&mut self, fitness: &[f64]) -> Result<(), CmaError> {
        let (n, lambda) = (self.config.dim, self.config.population);
        if !self.pending {
            return Err(CmaError::TellWithoutAsk);
        }
        if fitness.len() != lambda {
            return Err(CmaError::FitnessLength {
                expected: lambda,
                got: fitness.len(),
            });
        }
        if let Some(index) = fitness.iter().position(|f| f.is_nan()) {
            return Err(CmaError::NanFitness { index });
        }
        self.pending = false;

        // Rank candidates; ties keep ask order, so ranking is deterministic.
        for (i, o) in self.order.iter_mut().enumerate() {
            *o = i;
        }
        self.order
            .sort_by(|&a, &b| fitness[a].total_cmp(&fitness[b]));
        let top = self.order[0];
        if self.best.as_ref().is_none_or(|(f, _)| fitness[top] < *f) {
            match &mut self.best {
                Some((f, x)) => {
                    *f = fitness[top];
                    x.copy_from_slice(&self.candidates[top]);
                }
                None => self.best = Some((fitness[top], self.candidates[top].clone())),
            }
        }

        let p = &self.params;
        let parents = &self.order[..p.mu];
        let weights = &p.weights[..p.mu];
        // zw = Σ w z, yw = Σ w y, white = C^{-1/2} yw (with the sampling B, D).
        match &self.cov {
            Cov::Sep(s) => s.recombine(&self.z, parents, weights, &mut self.zw, &mut self.yw),
            Cov::Full(f) => f.recombine(&self.z, parents, weights, &mut self.zw, &mut self.yw),
        }
        match &self.cov {
            Cov::Sep(_) => self.white.copy_from_slice(&self.zw),
            Cov::Full(f) => f.whiten(&self.zw, &mut self.white),
        }

        for (m, y) in self.mean.iter_mut().zip(&self.yw) {
            *m += self.sigma * y;
        }
        for (ps, w) in self.ps.iter_mut().zip(&self.white) {
            *ps = (1.0 - p.cs) * *ps + p.cs_norm * w;
        }
        let ps_norm = self.ps.iter().map(|v| v * v).sum::<f64>().sqrt();
        let g1 = (self.generation + 1) as f64;
        let ps_corr = (1.0 - (1.0 - p.cs).powf(2.0 * g1)).sqrt();
        let hsig = ps_norm / ps_corr < (1.4 + 2.0 / (n as f64 + 1.0)) * p.chi_n;
        let hs = if hsig { 1.0 } else { 0.0 };
        for (pc, y) in self.pc.iter_mut().zip(&self.yw) {
            *pc = (1.0 - p.cc) * *pc + hs * p.cc_norm * y;
        }
        let delta_h = (1.0 - hs) * p.cc * (2.0 - p.cc);
        let decay = 1.0 + p.c1 * delta_h - p.c1 - p.cmu * p.weight_sum;
        match &mut self.cov {
            Cov::Sep(s) => s.update(&self.z, parents, weights, p, decay, &self.pc),
            Cov::Full(f) => f.update(&self.z, &self.order, p, decay, &self.pc),
        }
        let log_step = (p.cs / p.damps * (ps_norm / p.chi_n - 1.0)).clamp(-1.0, 1.0);
        self.sigma *= log_step.exp();
        self.generation += 1;

        let generation = self.generation;
        if !(SIGMA_MIN..=SIGMA_MAX).contains(&self.sigma) {
            return Err(CmaError::SigmaOutOfRange {
                sigma: self.sigma,
                generation,
            });
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        for (name, v) in [
            ("mean", &self.mean),
            ("p_sigma", &self.ps),
            ("p_c", &self.pc),
        ] {
            if !finite(v) {
                return Err(CmaError::Numerical {
                    generation,
                    what: format!("{name} is not finite"),
                });
            }
        }
        match &mut self.cov {
            Cov::Sep(s) => s.finish_generation(generation),
            Cov::Full(f) => f.finish_generation(generation, p.eigen_interval),
        }
    }

    /// One generation: ask, evaluate every candidate with `f`, tell.
    pub fn step(&mut self, mut f: impl FnMut(&[f64]) -> f64) -> Result<(), CmaError> {
        let fitness: Vec<f64> = self.ask().iter().map(|x| f(x)).collect();
        self.tell(&fitness)
    }

    /// Current distribution mean.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// Current step size σ.
    pub fn sigma(&self) -> f64 {
        self.sigma
    }

    /// Number of completed generations (successful `tell`s).
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// Number of fitness evaluations told so far (generation × λ).
    pub fn evaluations(&self) -> u64 {
        self.generation * self.config.population as u64
    }

    /// The configuration.
    pub fn config(&self) -> &CmaConfig {
        &self.config
    }

    /// Best (fitness, candidate) ever told.
    pub fn best(&self) -> Option<(f64, &[f64])> {
        self.best.as_ref().map(|(f, x)| (*f, x.as_slice()))
    }

    /// Per-coordinate standard deviations σ·√C_ii of the search distribution.
    pub fn stds(&self) -> Vec<f64> {
        match &self.cov {
            Cov::Sep(s) => s.d.iter().map(|d| self.sigma * d).collect(),
            Cov::Full(f) => {
                f.c.diagonal()
                    .iter()
                    .map(|c| self.sigma * c.sqrt())
                    .collect()
            }
        }
    }

    /// What rebuilds the pending candidates of a separable optimiser exactly
    /// (mean, σ, diagonal and the random stream before `ask`): the few
    /// numbers a worker host needs instead of λ parameter vectors. `None`
    /// for full covariance (sampling needs B·D, n² numbers) or before `ask`.
    pub fn sampling_recipe(&self) -> Option<SepRecipe> {
        match (&self.cov, self.pending, &self.rng_at_ask) {
            (Cov::Sep(s), true, Some(rng)) => Some(SepRecipe {
                population: self.config.population,
                sigma: self.sigma,
                mean: self.mean.clone(),
                d: s.d.clone(),
                rng: rng.clone(),
            }),
            _ => None,
        }
    }

    /// Snapshot of the complete state. Waits for a running eigendecomposition.
    pub fn state(&self) -> CmaState {
        state::snapshot(self)
    }

    /// Rebuilds an optimiser from [`state`](Self::state); continues exactly.
    pub fn from_state(state: CmaState) -> Result<Self, CmaError> {
        state::restore(state)
    }
}
