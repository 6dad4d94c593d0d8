//! A generation's candidates as their distribution: what a worker host of
//! `fgrl cluster` receives and rebuilds the candidates from exactly, instead
//! of λ parameter vectors (OpenAI ES's shared noise, EvoTorch's distributed
//! mode). Only separable optimisers have one: sampling a full covariance
//! needs its n² factor.

use std::ops::Range;

use rand_chacha::ChaCha8Rng;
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
    /// `candidates[k][l]`, bit-identical to the generation's `ask`: all λ of
    /// a [`CandidateRebuild`].
    pub fn candidates(&self) -> Vec<Vec<Vec<f32>>> {
        let mut all = CandidateRebuild::new(self.clone());
        let lambda = all.population();
        all.take(0..lambda).expect("0..λ is within λ")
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

/// A generation's candidates rebuilt a range at a time, for a worker host
/// that runs only some of them: the normals of the candidates before a
/// range are drawn and dropped (about 6 ns a number), only the range's are
/// turned into parameters. Ranges asked in ascending order, as a host's
/// parts come, draw every normal once; a range below one already drawn
/// (a lost host's part run again here) starts the streams over.
#[derive(Clone, Debug)]
pub struct CandidateRebuild {
    recipe: SamplingRecipe,
    /// One stream per optimiser, at candidate `next`.
    rngs: Vec<ChaCha8Rng>,
    next: usize,
}

impl CandidateRebuild {
    /// Streams at the generation's first candidate.
    pub fn new(recipe: SamplingRecipe) -> Self {
        let rngs = recipe.optimizers.iter().map(|o| o.rng.clone()).collect();
        CandidateRebuild {
            recipe,
            rngs,
            next: 0,
        }
    }

    /// The recipe's generation.
    pub fn generation(&self) -> u64 {
        self.recipe.generation
    }

    /// λ.
    pub fn population(&self) -> usize {
        self.recipe.optimizers.first().map_or(0, |o| o.population)
    }

    /// [`SamplingRecipe::means`].
    pub fn means(&self) -> Vec<Vec<f32>> {
        self.recipe.means()
    }

    /// `candidates()[range]`, bit for bit; `None` when the range goes past λ.
    pub fn take(&mut self, range: Range<usize>) -> Option<Vec<Vec<Vec<f32>>>> {
        if range.end > self.population() || range.start > range.end {
            return None;
        }
        if range.start < self.next {
            *self = CandidateRebuild::new(self.recipe.clone());
        }
        let skip = range.start - self.next;
        let sizes = &self.recipe.level_sizes;
        let mut out: Vec<Vec<Vec<f32>>> = (0..range.len())
            .map(|_| sizes.iter().map(|&n| vec![0.0; n]).collect())
            .collect();
        match self.recipe.mode {
            OptimizationMode::PerLevel => {
                for (l, (opt, rng)) in self
                    .recipe
                    .optimizers
                    .iter()
                    .zip(&mut self.rngs)
                    .enumerate()
                {
                    opt.skip(rng, skip);
                    for candidate in &mut out {
                        opt.draw_f32(rng, &mut candidate[l]);
                    }
                }
            }
            OptimizationMode::Joint => {
                let (opt, rng) = (&self.recipe.optimizers[0], &mut self.rngs[0]);
                opt.skip(rng, skip);
                let mut joint = vec![0.0; opt.mean.len()];
                for candidate in &mut out {
                    opt.draw_f32(rng, &mut joint);
                    let mut at = 0;
                    for level in candidate.iter_mut() {
                        let n = level.len();
                        level.copy_from_slice(&joint[at..at + n]);
                        at += n;
                    }
                }
            }
        }
        self.next = range.end;
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{OptimizerConfig, PopulationTrainer};

    /// The candidates `ask` gave and the recipe of three generations.
    fn generations(mode: OptimizationMode) -> Vec<(Vec<Vec<Vec<f32>>>, SamplingRecipe)> {
        let cfg = OptimizerConfig {
            population: 10,
            mode,
            ..Default::default()
        };
        let mut t = PopulationTrainer::new(cfg, vec![5, 3, 4], 7).unwrap();
        (0..3)
            .map(|_| {
                let g = t.ask();
                let r = t.sampling_recipe().unwrap();
                // Returns that move every level's distribution.
                let returns: Vec<Vec<f64>> = g
                    .candidates
                    .iter()
                    .map(|c| {
                        c.iter()
                            .map(|l| -l.iter().map(|v| (*v as f64).powi(2)).sum::<f64>())
                            .collect()
                    })
                    .collect();
                t.tell(&g, &returns).unwrap();
                (g.candidates, r)
            })
            .collect()
    }

    #[test]
    fn ranges_rebuild_asks_candidates_bit_for_bit() {
        for mode in [OptimizationMode::PerLevel, OptimizationMode::Joint] {
            for (asked, recipe) in generations(mode) {
                let mut r = CandidateRebuild::new(recipe.clone());
                assert_eq!(r.population(), 10);
                assert_eq!(r.means(), recipe.means());
                // Ascending with gaps (the other host's parts), then a range
                // below the drawn ones (a lost host's part), then the rest.
                for range in [0..2, 4..7, 7..7, 9..10, 1..5, 5..10] {
                    let got = r.take(range.clone()).expect("within λ");
                    assert_eq!(got, asked[range.clone()].to_vec(), "{mode:?} {range:?}");
                }
                assert!(r.take(8..11).is_none());
                assert_eq!(r.take(0..10).unwrap(), asked);
            }
        }
    }
}
