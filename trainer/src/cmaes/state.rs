//! Serialisable snapshot of a [`CmaEs`].

use super::full::{EigenJob, FullCov};
use super::sep::SepCov;
use super::{CmaConfig, CmaError, CmaEs, Cov, CovarianceModel, SIGMA_MAX, SIGMA_MIN};
use nalgebra::{DMatrix, DVector};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

const FORMAT_VERSION: u32 = 1;

/// Complete optimiser state, including the RNG, candidates handed out by
/// `ask` but not yet told, and an unapplied eigendecomposition.
///
/// Matrices are stored column-major.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CmaState {
    format_version: u32,
    config: CmaConfig,
    generation: u64,
    mean: Vec<f64>,
    sigma: f64,
    ps: Vec<f64>,
    pc: Vec<f64>,
    covariance: CovState,
    rng: ChaCha8Rng,
    pending: Option<PendingState>,
    best: Option<BestState>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
enum CovState {
    Separable {
        c: Vec<f64>,
        d: Vec<f64>,
    },
    Full {
        c: Vec<f64>,
        b: Vec<f64>,
        d: Vec<f64>,
        eigen_generation: u64,
        unapplied_eigen: Option<EigenState>,
    },
}

#[derive(Clone, Debug, Serialize, Deserialize)]
enum EigenState {
    Ok { values: Vec<f64>, vectors: Vec<f64> },
    Failed,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct PendingState {
    z: Vec<f64>,
    candidates: Vec<Vec<f64>>,
    /// The random stream as `ask` found it (what a [`super::SepRecipe`]
    /// carries); absent in checkpoints written before it was kept.
    #[serde(default)]
    rng_at_ask: Option<ChaCha8Rng>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct BestState {
    fitness: f64,
    x: Vec<f64>,
}

impl CmaState {
    /// The configuration of the saved optimiser.
    pub fn config(&self) -> &CmaConfig {
        &self.config
    }

    /// Completed generations of the saved optimiser.
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// MessagePack encoding (exact for all f64 values).
    pub fn to_bytes(&self) -> Result<Vec<u8>, CmaError> {
        Ok(rmp_serde::to_vec_named(self)?)
    }

    /// Decodes [`to_bytes`](Self::to_bytes) output.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, CmaError> {
        Ok(rmp_serde::from_slice(bytes)?)
    }
}

pub(super) fn snapshot(es: &CmaEs) -> CmaState {
    let covariance = match &es.cov {
        Cov::Sep(s) => CovState::Separable {
            c: s.c.clone(),
            d: s.d.clone(),
        },
        Cov::Full(f) => CovState::Full {
            c: f.c.as_slice().to_vec(),
            b: f.b.as_slice().to_vec(),
            d: f.d.as_slice().to_vec(),
            eigen_generation: f.eigen_generation,
            unapplied_eigen: f.pending_eigen().map(|e| match e {
                Some((values, vectors)) => EigenState::Ok {
                    values: values.as_slice().to_vec(),
                    vectors: vectors.as_slice().to_vec(),
                },
                None => EigenState::Failed,
            }),
        },
    };
    CmaState {
        format_version: FORMAT_VERSION,
        config: es.config.clone(),
        generation: es.generation,
        mean: es.mean.clone(),
        sigma: es.sigma,
        ps: es.ps.clone(),
        pc: es.pc.clone(),
        covariance,
        rng: es.rng.clone(),
        pending: es.pending.then(|| PendingState {
            z: es.z.clone(),
            candidates: es.candidates.clone(),
            rng_at_ask: es.rng_at_ask.clone(),
        }),
        best: es.best.as_ref().map(|(fitness, x)| BestState {
            fitness: *fitness,
            x: x.clone(),
        }),
    }
}

fn check_len(what: &str, got: usize, expected: usize) -> Result<(), CmaError> {
    if got == expected {
        Ok(())
    } else {
        Err(CmaError::InvalidState(format!(
            "{what} has length {got}, expected {expected}"
        )))
    }
}

pub(super) fn restore(s: CmaState) -> Result<CmaEs, CmaError> {
    if s.format_version != FORMAT_VERSION {
        return Err(CmaError::InvalidState(format!(
            "format version {} is not supported (expected {FORMAT_VERSION})",
            s.format_version
        )));
    }
    s.config.validate()?;
    let (n, lambda) = (s.config.dim, s.config.population);
    check_len("mean", s.mean.len(), n)?;
    check_len("p_sigma", s.ps.len(), n)?;
    check_len("p_c", s.pc.len(), n)?;
    if !(SIGMA_MIN..=SIGMA_MAX).contains(&s.sigma) {
        return Err(CmaError::InvalidState(format!(
            "sigma {} out of range",
            s.sigma
        )));
    }
    if let Some(p) = &s.pending {
        check_len("pending z", p.z.len(), n * lambda)?;
        check_len("pending candidates", p.candidates.len(), lambda)?;
        for c in &p.candidates {
            check_len("pending candidate", c.len(), n)?;
        }
    }
    if let Some(b) = &s.best {
        check_len("best x", b.x.len(), n)?;
    }
    let cov = match (s.covariance, s.config.model) {
        (CovState::Separable { c, d }, CovarianceModel::Separable | CovarianceModel::Isotropic) => {
            check_len("diagonal covariance", c.len(), n)?;
            check_len("diagonal scale", d.len(), n)?;
            Cov::Sep(SepCov::from_parts(c, d))
        }
        (
            CovState::Full {
                c,
                b,
                d,
                eigen_generation,
                unapplied_eigen,
            },
            CovarianceModel::Full,
        ) => {
            check_len("covariance", c.len(), n * n)?;
            check_len("eigenvectors", b.len(), n * n)?;
            check_len("eigenvalue roots", d.len(), n)?;
            if eigen_generation > s.generation {
                return Err(CmaError::InvalidState(
                    "eigen_generation is after generation".into(),
                ));
            }
            let job = match unapplied_eigen {
                None => EigenJob::Idle,
                Some(EigenState::Failed) => EigenJob::Done(None),
                Some(EigenState::Ok { values, vectors }) => {
                    check_len("unapplied eigenvalues", values.len(), n)?;
                    check_len("unapplied eigenvectors", vectors.len(), n * n)?;
                    EigenJob::Done(Some((
                        DVector::from_vec(values),
                        DMatrix::from_vec(n, n, vectors),
                    )))
                }
            };
            Cov::Full(Box::new(FullCov::from_parts(
                DMatrix::from_vec(n, n, c),
                DMatrix::from_vec(n, n, b),
                DVector::from_vec(d),
                eigen_generation,
                job,
                lambda,
            )))
        }
        _ => {
            return Err(CmaError::InvalidState(
                "covariance data does not match config.model".into(),
            ))
        }
    };
    let rng_at_ask = s.pending.as_ref().and_then(|p| p.rng_at_ask.clone());
    let mut es = CmaEs::assemble(
        s.config,
        s.generation,
        s.mean,
        Some(s.sigma),
        s.ps,
        s.pc,
        cov,
        s.rng,
        s.pending.map(|p| (p.z, p.candidates)),
        s.best.map(|b| (b.fitness, b.x)),
    );
    es.rng_at_ask = rng_at_ask;
    Ok(es)
}
