//! Rebuilding a separable optimiser's candidates from its distribution:
//! what a worker host receives instead of the λ parameter vectors.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::sep::{sample_point, SepCov};

/// The distribution a separable CMA-ES sampled one generation from, and its
/// random stream as `ask` found it. [`SepRecipe::candidates`] draws the same
/// standard normals in the same order and applies the same `m + σ d ∘ z`
/// (the one [`SepCov::sample`]), so the candidates are bit-identical to
/// `ask`'s on the same build.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SepRecipe {
    /// λ.
    pub population: usize,
    /// Step size σ.
    pub sigma: f64,
    /// Mean m.
    pub mean: Vec<f64>,
    /// Square root of the diagonal covariance, d.
    pub d: Vec<f64>,
    /// The ChaCha8 stream before the generation's draws.
    pub rng: ChaCha8Rng,
}

impl SepRecipe {
    /// The λ candidates, as `ask` returned them.
    pub fn candidates(&self) -> Vec<Vec<f64>> {
        let n = self.mean.len();
        let mut rng = self.rng.clone();
        let z: Vec<f64> = (0..n * self.population)
            .map(|_| rng.sample(StandardNormal))
            .collect();
        let cov = SepCov::from_parts(vec![0.0; n], self.d.clone());
        let mut out = vec![vec![0.0; n]; self.population];
        cov.sample(&z, &self.mean, self.sigma, &mut out);
        out
    }

    /// Draws the standard normals of `count` candidates from `rng` (a clone
    /// of [`Self::rng`] moved along by earlier draws) and drops them.
    pub fn skip(&self, rng: &mut ChaCha8Rng, count: usize) {
        for _ in 0..count * self.mean.len() {
            let _: f64 = rng.sample(StandardNormal);
        }
    }

    /// Draws the next candidate from `rng` into `out`, cast to `f32` as the
    /// trainer casts `ask`'s: the draws and the arithmetic of
    /// [`Self::candidates`] without its `f64` copies.
    pub fn draw_f32(&self, rng: &mut ChaCha8Rng, out: &mut [f32]) {
        debug_assert_eq!(out.len(), self.mean.len());
        for ((x, &m), &d) in out.iter_mut().zip(&self.mean).zip(&self.d) {
            let z: f64 = rng.sample(StandardNormal);
            *x = sample_point(m, self.sigma, d, z) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{CmaConfig, CmaEs};

    #[test]
    fn a_recipe_rebuilds_asks_candidates_bit_for_bit() {
        let mut es = CmaEs::new(CmaConfig::new(7, 0.4, 3), vec![0.1; 7]).unwrap();
        for g in 0..4 {
            let asked = es.ask().to_vec();
            let recipe = es.sampling_recipe().expect("separable, pending");
            assert_eq!(recipe.candidates(), asked, "generation {g}");
            // The recipe survives a state round trip with the pending candidates.
            let back = CmaEs::from_state(es.state()).unwrap();
            assert_eq!(back.sampling_recipe(), Some(recipe));
            let f: Vec<f64> = asked
                .iter()
                .map(|x| x.iter().map(|v| v * v).sum())
                .collect();
            es.tell(&f).unwrap();
            assert!(es.sampling_recipe().is_none());
        }
    }
}
