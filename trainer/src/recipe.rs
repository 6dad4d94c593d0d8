//! A generation's candidates as their distribution: what a worker host of
//! `fgrl cluster` receives and rebuilds the candidates from exactly, instead
//! of λ parameter vectors (OpenAI ES's shared noise, EvoTorch's distributed
//! mode). Only separable optimisers have one: sampling a full covariance
//! needs its n² factor.

use serde::{Deserialize, Serialize};

use crate::cmaes::SepRecipe;
use crate::population::{split, OptimizationMode};

/// Everything [`crate::PopulationTrainer::ask`] used for one generation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamplingRecipe {
    /// Generation index.
    pub generation: u64,
    /// Per-level or joint.
    pub mode: OptimizationMode,
    /// Parameter count of each level.
    pub level_sizes: Vec<usize>,
    /// One per optimiser (one per level, or one joint).
    pub optimizers: Vec<SepRecipe>,
}

impl SamplingRecipe {
    /// `candidates[k][l]`, bit-identical to the generation's `ask`.
    pub fn candidates(&self) -> Vec<Vec<Vec<f32>>> {
        let lambda = self.optimizers.first().map_or(0, |o| o.population);
        let mut out = vec![Vec::with_capacity(self.level_sizes.len()); lambda];
        match self.mode {
            OptimizationMode::PerLevel => {
                for opt in &self.optimizers {
                    for (k, x) in opt.candidates().iter().enumerate() {
                        out[k].push(x.iter().map(|&v| v as f32).collect());
                    }
                }
            }
            OptimizationMode::Joint => {
                for (k, x) in self.optimizers[0].candidates().iter().enumerate() {
                    out[k] = split(x, &self.level_sizes);
                }
            }
        }
        out
    }

    /// The means the generation was sampled around, per level, as
    /// [`crate::PopulationTrainer::means`] gives them (the previous
    /// generation's evaluation runs these).
    pub fn means(&self) -> Vec<Vec<f32>> {
        match self.mode {
            OptimizationMode::PerLevel => self
                .optimizers
                .iter()
                .map(|o| o.mean.iter().map(|&v| v as f32).collect())
                .collect(),
            OptimizationMode::Joint => split(&self.optimizers[0].mean, &self.level_sizes),
        }
    }
}
