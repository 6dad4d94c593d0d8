//! Diagonal covariance (sep-CMA-ES).

use super::params::Params;
use super::{CmaError, MAX_CONDITION};

/// Diagonal covariance `c` and its square root `d` (used for sampling).
#[derive(Debug)]
pub(crate) struct SepCov {
    pub c: Vec<f64>,
    pub d: Vec<f64>,
    /// Scratch: Σ w z² per coordinate.
    zsq: Vec<f64>,
}

/// One coordinate of a candidate, `m + σ (d z)`: the one expression `ask`
/// and a recipe's rebuild both evaluate, so that they agree bit for bit.
#[inline(always)]
pub(crate) fn sample_point(m: f64, sigma: f64, d: f64, z: f64) -> f64 {
    m + sigma * (d * z)
}

impl SepCov {
    pub fn new(n: usize) -> Self {
        Self::from_parts(vec![1.0; n], vec![1.0; n])
    }

    pub fn from_parts(c: Vec<f64>, d: Vec<f64>) -> Self {
        let n = c.len();
        Self {
            c,
            d,
            zsq: vec![0.0; n],
        }
    }

    /// x_i = m + σ d ∘ z_i.
    pub fn sample(&self, z: &[f64], mean: &[f64], sigma: f64, out: &mut [Vec<f64>]) {
        let n = mean.len();
        for (x, zi) in out.iter_mut().zip(z.chunks_exact(n)) {
            for (((x, &m), &d), &z) in x.iter_mut().zip(mean).zip(&self.d).zip(zi) {
                *x = sample_point(m, sigma, d, z);
            }
        }
    }

    /// zw = Σ w z_parent, yw = d ∘ zw.
    pub fn recombine(
        &self,
        z: &[f64],
        parents: &[usize],
        w: &[f64],
        zw: &mut [f64],
        yw: &mut [f64],
    ) {
        let n = zw.len();
        zw.fill(0.0);
        for (&i, &wi) in parents.iter().zip(w) {
            for (acc, z) in zw.iter_mut().zip(&z[i * n..(i + 1) * n]) {
                *acc += wi * z;
            }
        }
        for ((y, z), d) in yw.iter_mut().zip(zw.iter()).zip(&self.d) {
            *y = d * z;
        }
    }

    /// c ← decay·c + c1·pc² + cμ·Σ w (d ∘ z)².
    pub fn update(
        &mut self,
        z: &[f64],
        parents: &[usize],
        w: &[f64],
        p: &Params,
        decay: f64,
        pc: &[f64],
    ) {
        let n = self.c.len();
        self.zsq.fill(0.0);
        for (&i, &wi) in parents.iter().zip(w) {
            for (acc, z) in self.zsq.iter_mut().zip(&z[i * n..(i + 1) * n]) {
                *acc += wi * z * z;
            }
        }
        for (((c, d), pc), zsq) in self.c.iter_mut().zip(&self.d).zip(pc).zip(&self.zsq) {
            *c = decay * *c + p.c1 * pc * pc + p.cmu * (d * d) * zsq;
        }
    }

    /// Bounds the condition number and refreshes `d`.
    pub fn finish_generation(&mut self, generation: u64) -> Result<(), CmaError> {
        let (mut min, mut max) = (f64::INFINITY, f64::NEG_INFINITY);
        for &c in &self.c {
            if !c.is_finite() {
                return Err(CmaError::Numerical {
                    generation,
                    what: "diagonal covariance is not finite".into(),
                });
            }
            min = min.min(c);
            max = max.max(c);
        }
        if max <= 0.0 {
            return Err(CmaError::Numerical {
                generation,
                what: "diagonal covariance has no positive entry".into(),
            });
        }
        if min * MAX_CONDITION < max {
            let delta = (max - MAX_CONDITION * min) / (MAX_CONDITION - 1.0);
            self.c.iter_mut().for_each(|c| *c += delta);
        }
        for (d, c) in self.d.iter_mut().zip(&self.c) {
            *d = c.sqrt();
        }
        Ok(())
    }
}
