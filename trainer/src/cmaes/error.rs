//! Error type of the CMA-ES optimiser.

/// Everything that can go wrong in [`CmaEs`](super::CmaEs).
///
/// Argument errors (`FitnessLength`, `NanFitness`, `TellWithoutAsk`) leave the
/// optimiser untouched, so the call can be retried. Numerical errors
/// (`SigmaOutOfRange`, `Numerical`, `Eigendecomposition`) end the run: the
/// state may already hold the offending values.
#[derive(Debug, thiserror::Error)]
pub enum CmaError {
    /// The configuration cannot be used.
    #[error("invalid CMA-ES configuration: {0}")]
    InvalidConfig(String),
    /// `mean0` does not have `config.dim` entries.
    #[error("initial mean has length {got}, but config.dim is {expected}")]
    MeanLength {
        /// `config.dim`.
        expected: usize,
        /// Length of the given mean.
        got: usize,
    },
    /// A coordinate of `mean0` is NaN or infinite.
    #[error("initial mean coordinate {index} is not finite ({value})")]
    NonFiniteMean {
        /// Offending coordinate.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// `tell` got a slice whose length is not the population size.
    #[error("tell() got {got} fitness values, but ask() produced {expected} candidates")]
    FitnessLength {
        /// Population size λ.
        expected: usize,
        /// Length of the given slice.
        got: usize,
    },
    /// A fitness value is NaN.
    #[error("fitness value of candidate {index} is NaN")]
    NanFitness {
        /// Index of the candidate in the slice returned by `ask`.
        index: usize,
    },
    /// `tell` was called without a preceding `ask`.
    #[error("tell() called without a pending ask()")]
    TellWithoutAsk,
    /// The step size left the range [`SIGMA_MIN`](super::SIGMA_MIN), [`SIGMA_MAX`](super::SIGMA_MAX).
    #[error("step size sigma = {sigma:e} out of range after generation {generation}")]
    SigmaOutOfRange {
        /// The new step size.
        sigma: f64,
        /// Generation that produced it.
        generation: u64,
    },
    /// A non-finite or otherwise unusable value appeared in the state.
    #[error("numerical failure in generation {generation}: {what}")]
    Numerical {
        /// Generation in which it was detected.
        generation: u64,
        /// What went wrong.
        what: String,
    },
    /// The symmetric eigensolver did not converge (or its thread panicked).
    #[error(
        "eigendecomposition of the covariance matrix started after generation {generation} failed"
    )]
    Eigendecomposition {
        /// Generation whose covariance matrix was decomposed.
        generation: u64,
    },
    /// A [`CmaState`](super::CmaState) is inconsistent.
    #[error("invalid CMA-ES state: {0}")]
    InvalidState(String),
    /// MessagePack encoding of a state failed.
    #[error("encoding CMA-ES state failed: {0}")]
    Encode(#[from] rmp_serde::encode::Error),
    /// MessagePack decoding of a state failed.
    #[error("decoding CMA-ES state failed: {0}")]
    Decode(#[from] rmp_serde::decode::Error),
}
