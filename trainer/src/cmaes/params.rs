//! Strategy parameters (weights and learning rates), derived from the
//! configuration only, so they are recomputed rather than stored in a state.
//!
//! Formulas: N. Hansen, "The CMA Evolution Strategy: A Tutorial" (2016/2023),
//! Table 1 with active (negative) weights for the full model; positive weights
//! only and covariance learning rates × (n + 2)/3 for the separable model
//! (Ros & Hansen 2008).

use super::CovarianceModel;

/// Derived strategy parameters.
#[derive(Clone, Debug)]
pub(crate) struct Params {
    /// Number of parents μ = ⌊λ/2⌋ (candidates with positive weight).
    pub mu: usize,
    /// Recombination weights for all λ ranks; the first μ are positive and
    /// sum to 1, the rest are ≤ 0 (full model) or 0 (separable).
    pub weights: Vec<f64>,
    /// Σ of all λ weights (the decay term of the covariance update).
    pub weight_sum: f64,
    /// Variance-effective selection mass μ_eff.
    #[cfg_attr(not(test), allow(dead_code))]
    pub mueff: f64,
    pub cs: f64,
    pub damps: f64,
    pub cc: f64,
    pub c1: f64,
    pub cmu: f64,
    /// E‖N(0, I)‖.
    pub chi_n: f64,
    /// √(cσ(2 − cσ)μ_eff).
    pub cs_norm: f64,
    /// √(cc(2 − cc)μ_eff).
    pub cc_norm: f64,
    /// Generations between eigendecompositions (full model): a new one is
    /// started once more than this many generations have passed.
    pub eigen_interval: f64,
}

impl Params {
    pub fn new(dim: usize, lambda: usize, model: CovarianceModel) -> Self {
        let n = dim as f64;
        let mu = lambda / 2;
        let half = (lambda as f64 + 1.0) / 2.0;
        let raw: Vec<f64> = (1..=lambda).map(|i| half.ln() - (i as f64).ln()).collect();
        let pos_sum: f64 = raw[..mu].iter().sum();
        let pos_sq: f64 = raw[..mu].iter().map(|w| w * w).sum();
        let mueff = pos_sum * pos_sum / pos_sq;
        let neg = &raw[mu..];
        let neg_abs_sum: f64 = neg.iter().map(|w| w.abs()).sum();
        let neg_sq: f64 = neg.iter().map(|w| w * w).sum();
        let mueff_neg = if neg_sq > 0.0 {
            neg_abs_sum * neg_abs_sum / neg_sq
        } else {
            0.0
        };

        let cs = (mueff + 2.0) / (n + mueff + 5.0);
        let damps = 1.0 + 2.0 * (((mueff - 1.0) / (n + 1.0)).sqrt() - 1.0).max(0.0) + cs;
        let cc = (4.0 + mueff / n) / (n + 4.0 + 2.0 * mueff / n);
        let alpha_cov = 2.0;
        let c1_full = alpha_cov / ((n + 1.3).powi(2) + mueff);
        let cmu_full = (1.0 - c1_full).min(
            alpha_cov * (0.25 + mueff + 1.0 / mueff - 2.0)
                / ((n + 2.0).powi(2) + alpha_cov * mueff / 2.0),
        );

        let mut weights: Vec<f64> = raw.iter().map(|w| w / pos_sum).collect();
        let (c1, cmu) = match model {
            CovarianceModel::Full => {
                if neg_abs_sum > 0.0 && cmu_full > 0.0 {
                    let alpha_mu = 1.0 + c1_full / cmu_full;
                    let alpha_mueff = 1.0 + 2.0 * mueff_neg / (mueff + 2.0);
                    let alpha_posdef = (1.0 - c1_full - cmu_full) / (n * cmu_full);
                    let scale = alpha_mu.min(alpha_mueff).min(alpha_posdef) / neg_abs_sum;
                    for (w, r) in weights[mu..].iter_mut().zip(neg) {
                        *w = if *r < 0.0 { r * scale } else { 0.0 };
                    }
                } else {
                    weights[mu..].iter_mut().for_each(|w| *w = 0.0);
                }
                (c1_full, cmu_full)
            }
            CovarianceModel::Separable => {
                weights[mu..].iter_mut().for_each(|w| *w = 0.0);
                let factor = (n + 2.0) / 3.0;
                let c1 = (c1_full * factor).min(1.0);
                (c1, (cmu_full * factor).min(1.0 - c1))
            }
            CovarianceModel::Isotropic => {
                weights[mu..].iter_mut().for_each(|w| *w = 0.0);
                (0.0, 0.0)
            }
        };
        let weight_sum = weights.iter().sum();
        let chi_n = n.sqrt() * (1.0 - 1.0 / (4.0 * n) + 1.0 / (21.0 * n * n));
        // Infinite (never) without covariance learning; only the full model reads it.
        let eigen_interval = 1.0 / ((c1 + cmu) * n * 10.0);
        Self {
            mu,
            weights,
            weight_sum,
            mueff,
            cs,
            damps,
            cc,
            c1,
            cmu,
            chi_n,
            cs_norm: (cs * (2.0 - cs) * mueff).sqrt(),
            cc_norm: (cc * (2.0 - cc) * mueff).sqrt(),
            eigen_interval,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tutorial_values_n10() {
        let p = Params::new(10, 10, CovarianceModel::Full);
        assert_eq!(p.mu, 5);
        assert!((p.weights[..5].iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!((p.mueff - 3.1672).abs() < 1e-3, "{}", p.mueff);
        // alpha_posdef limits the negative weights; decay stays positive.
        assert!(p.weights[5..].iter().all(|w| *w < 0.0));
        assert!(1.0 - p.c1 - p.cmu * p.weight_sum > 0.0);
        let s = Params::new(10, 10, CovarianceModel::Separable);
        assert!((s.c1 / p.c1 - 4.0).abs() < 1e-12);
        assert!(s.weights[5..].iter().all(|w| *w == 0.0));
        assert!(s.c1 + s.cmu <= 1.0);
    }

    /// Values printed by pycma 4.6.0 (`CMAParameters` docstring, n = 20, λ = 12).
    #[test]
    fn matches_pycma_n20() {
        let p = Params::new(20, 12, CovarianceModel::Full);
        assert!((p.c1 - 0.004_372_35).abs() < 1e-8, "{}", p.c1);
        assert!((p.cmu - 0.009_216_56).abs() < 1e-8, "{}", p.cmu);
        assert!((p.cc - 0.171_767).abs() < 1e-6, "{}", p.cc);
        let pycma = [
            0.402_402_942_8,
            0.253_389_084_0,
            0.166_221_564_5,
            0.104_375_225_2,
            0.056_403_477_57,
            0.017_207_705_76,
            -0.050_187_136_36,
            -0.140_616_789_4,
            -0.220_381_396_3,
            -0.291_733_268_6,
            -0.356_278_888_4,
            -0.415_204_422_5,
        ];
        for (w, r) in p.weights.iter().zip(pycma) {
            assert!((w - r).abs() < 1e-9, "{w} vs {r}");
        }
    }
}
