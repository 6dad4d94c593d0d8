//! Full covariance (active CMA-ES) with a lazy, background eigendecomposition.

use super::params::Params;
use super::{CmaError, MAX_CONDITION};
use nalgebra::{DMatrix, DMatrixView, DVector, DVectorView, DVectorViewMut};
use std::sync::{Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;

/// Below this dimension the decomposition is cheaper than a thread spawn and
/// is computed inline; it is still applied at the same later point, so the
/// results do not depend on this threshold.
const THREAD_MIN_DIM: usize = 24;

/// Eigenvalues and eigenvectors (columns), or `None` if the solver failed.
pub(crate) type Eigen = Option<(DVector<f64>, DMatrix<f64>)>;

/// A decomposition started but not yet applied.
#[derive(Debug)]
pub(crate) enum EigenJob {
    Idle,
    Running(JoinHandle<Eigen>),
    Done(Eigen),
}

/// Full covariance C = B D² Bᵀ; sampling uses `bd` = B·diag(D).
pub(crate) struct FullCov {
    pub c: DMatrix<f64>,
    pub b: DMatrix<f64>,
    pub d: DVector<f64>,
    bd: DMatrix<f64>,
    /// Generation whose C the latest (pending or applied) decomposition used.
    pub eigen_generation: u64,
    job: Mutex<EigenJob>,
    /// Steps y_i = B D z_i of the pending candidates (n × λ).
    y: DMatrix<f64>,
    /// Scratch for the rank-μ update: weighted steps (n × λ), steps ᵀ (λ × n).
    ysw: DMatrix<f64>,
    yt: DMatrix<f64>,
}

impl std::fmt::Debug for FullCov {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FullCov")
            .field("dim", &self.c.nrows())
            .field("eigen_generation", &self.eigen_generation)
            .finish_non_exhaustive()
    }
}

/// C = B diag(values) Bᵀ, by faer's blocked tridiagonal solver: at the
/// levels of a clustering FGNN (n = 3,000–4,700) nalgebra's took 21–114 s
/// and held each generation up, faer's is about 4.5 times faster (one
/// thread: faer is built without rayon, so the result is the same on every
/// run).
fn decompose(c: DMatrix<f64>) -> Eigen {
    let n = c.nrows();
    let m = faer::MatRef::from_column_major_slice(c.as_slice(), n, n);
    let e = m.self_adjoint_eigen(faer::Side::Lower).ok()?;
    let (u, s) = (e.U(), e.S().column_vector());
    let values = DVector::from_fn(n, |i, _| s[i]);
    let vectors = DMatrix::from_fn(n, n, |i, j| u[(i, j)]);
    Some((values, vectors))
}

fn scale_columns(b: &DMatrix<f64>, d: &DVector<f64>) -> DMatrix<f64> {
    let mut bd = b.clone();
    for (mut col, dj) in bd.column_iter_mut().zip(d.iter()) {
        col *= *dj;
    }
    bd
}

fn lock(job: &Mutex<EigenJob>) -> MutexGuard<'_, EigenJob> {
    job.lock().unwrap_or_else(PoisonError::into_inner)
}

impl FullCov {
    pub fn new(n: usize, lambda: usize) -> Self {
        let eye = DMatrix::identity(n, n);
        Self::from_parts(
            eye.clone(),
            eye,
            DVector::from_element(n, 1.0),
            0,
            EigenJob::Idle,
            lambda,
        )
    }

    pub fn from_parts(
        c: DMatrix<f64>,
        b: DMatrix<f64>,
        d: DVector<f64>,
        eigen_generation: u64,
        job: EigenJob,
        lambda: usize,
    ) -> Self {
        let n = c.nrows();
        Self {
            bd: scale_columns(&b, &d),
            c,
            b,
            d,
            eigen_generation,
            job: Mutex::new(job),
            y: DMatrix::zeros(n, lambda),
            ysw: DMatrix::zeros(n, lambda),
            yt: DMatrix::zeros(lambda, n),
        }
    }

    /// y = B D Z for the λ draws in `z` (column i = candidate i).
    pub fn compute_steps(&mut self, z: &[f64]) {
        let (n, lambda) = self.y.shape();
        let zv = DMatrixView::from_slice(z, n, lambda);
        self.y.gemm(1.0, &self.bd, &zv, 0.0);
    }

    /// x_i = m + σ y_i.
    pub fn sample(&self, mean: &[f64], sigma: f64, out: &mut [Vec<f64>]) {
        for (x, y) in out.iter_mut().zip(self.y.column_iter()) {
            for ((x, m), y) in x.iter_mut().zip(mean).zip(y.iter()) {
                *x = m + sigma * y;
            }
        }
    }

    /// zw = Σ w z_parent, yw = Σ w y_parent.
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
        yw.fill(0.0);
        for (&i, &wi) in parents.iter().zip(w) {
            for (acc, z) in zw.iter_mut().zip(&z[i * n..(i + 1) * n]) {
                *acc += wi * z;
            }
            for (acc, y) in yw.iter_mut().zip(self.y.column(i).iter()) {
                *acc += wi * y;
            }
        }
    }

    /// white = B zw = C^{-1/2} yw for the B, D that sampled this generation.
    pub fn whiten(&self, zw: &[f64], white: &mut [f64]) {
        let n = zw.len();
        let mut out = DVectorViewMut::from_slice(white, n);
        out.gemv(1.0, &self.b, &DVectorView::from_slice(zw, n), 0.0);
    }

    /// C ← decay·C + c1·pc pcᵀ + cμ Σ_k w°_k y_k y_kᵀ (active: negative
    /// weights rescaled by n / ‖C^{-1/2} y_k‖² = n / ‖z_k‖²).
    pub fn update(&mut self, z: &[f64], order: &[usize], p: &Params, decay: f64, pc: &[f64]) {
        let n = self.c.nrows();
        for (k, &i) in order.iter().enumerate() {
            let w = p.weights[k];
            let w = if w < 0.0 {
                let zz: f64 = z[i * n..(i + 1) * n].iter().map(|v| v * v).sum();
                if zz > 0.0 {
                    w * n as f64 / zz
                } else {
                    0.0
                }
            } else {
                w
            };
            let scale = p.cmu * w;
            for j in 0..n {
                let v = self.y[(j, i)];
                self.ysw[(j, k)] = scale * v;
                self.yt[(k, j)] = v;
            }
        }
        self.c *= decay;
        let pcv = DVectorView::from_slice(pc, n);
        self.c.ger(p.c1, &pcv, &pcv, 1.0);
        self.c.gemm(1.0, &self.ysw, &self.yt, 1.0);
        for j in 0..n {
            for i in j + 1..n {
                let v = 0.5 * (self.c[(i, j)] + self.c[(j, i)]);
                self.c[(i, j)] = v;
                self.c[(j, i)] = v;
            }
        }
    }

    /// End of a generation: apply the decomposition started at the previous
    /// generation (waiting for it if needed), then start a new one if due.
    pub fn finish_generation(&mut self, generation: u64, interval: f64) -> Result<(), CmaError> {
        if !self.c.iter().all(|v| v.is_finite()) {
            return Err(CmaError::Numerical {
                generation,
                what: "covariance matrix is not finite".into(),
            });
        }
        let job = std::mem::replace(&mut *lock(&self.job), EigenJob::Idle);
        let outcome = match job {
            EigenJob::Idle => None,
            EigenJob::Running(h) => Some(h.join().unwrap_or(None)),
            EigenJob::Done(e) => Some(e),
        };
        if let Some(e) = outcome {
            self.apply(e, generation)?;
        }
        if (generation - self.eigen_generation) as f64 > interval {
            self.start(generation);
        }
        Ok(())
    }

    fn start(&mut self, generation: u64) {
        self.eigen_generation = generation;
        let c = self.c.clone();
        let job = if self.c.nrows() < THREAD_MIN_DIM {
            EigenJob::Done(decompose(c))
        } else {
            match std::thread::Builder::new()
                .name("cma-eigen".into())
                .spawn(move || decompose(c))
            {
                Ok(h) => EigenJob::Running(h),
                Err(_) => EigenJob::Done(decompose(self.c.clone())),
            }
        };
        *lock(&self.job) = job;
    }

    fn apply(&mut self, eigen: Eigen, generation: u64) -> Result<(), CmaError> {
        let (mut values, vectors) = eigen.ok_or(CmaError::Eigendecomposition {
            generation: self.eigen_generation,
        })?;
        if !values.iter().chain(vectors.iter()).all(|v| v.is_finite()) {
            return Err(CmaError::Numerical {
                generation,
                what: "eigendecomposition is not finite".into(),
            });
        }
        let (min, max) = (values.min(), values.max());
        if max <= 0.0 {
            return Err(CmaError::Numerical {
                generation,
                what: "covariance matrix has no positive eigenvalue".into(),
            });
        }
        if min * MAX_CONDITION < max {
            // Lift all eigenvalues (and C) so that the condition is MAX_CONDITION.
            let delta = (max - MAX_CONDITION * min) / (MAX_CONDITION - 1.0);
            values.add_scalar_mut(delta);
            for i in 0..self.c.nrows() {
                self.c[(i, i)] += delta;
            }
        }
        self.d = values.map(f64::sqrt);
        self.b = vectors;
        self.bd = scale_columns(&self.b, &self.d);
        Ok(())
    }

    /// The unapplied decomposition, waiting for a running one.
    pub fn pending_eigen(&self) -> Option<Eigen> {
        let mut job = lock(&self.job);
        if matches!(*job, EigenJob::Running(_)) {
            if let EigenJob::Running(h) = std::mem::replace(&mut *job, EigenJob::Idle) {
                *job = EigenJob::Done(h.join().unwrap_or(None));
            }
        }
        match &*job {
            EigenJob::Done(e) => Some(e.clone()),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_decomposition_rebuilds_the_matrix_with_orthonormal_vectors() {
        let n = 40;
        // I + A Aᵀ / 10 for a fixed A: symmetric positive definite.
        let a = DMatrix::from_fn(n, 7, |i, j| ((i * 31 + j * 17) % 13) as f64 / 13.0 - 0.5);
        let c = DMatrix::identity(n, n) + &a * a.transpose() * 0.1;
        let (values, b) = decompose(c.clone()).expect("converges");
        let rebuilt = &b * DMatrix::from_diagonal(&values) * b.transpose();
        assert!((rebuilt - &c).amax() < 1e-12);
        assert!((b.transpose() * &b - DMatrix::identity(n, n)).amax() < 1e-12);
        assert!(values.iter().all(|&v| v >= 1.0 - 1e-12), "{values}");
    }
}
