//! Null distributions of the KCI statistics: the Gamma approximation (p from the survival
//! function, accurate far into the tail) and the spectral null (weighted sum of seeded chi^2_1
//! draws, drawn one at a time: memory O(weights), never a weights x draws matrix).
use crate::error::{check_cancel, Result};
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::sync::atomic::AtomicBool;

/// p = P(G >= stat) for G ~ Gamma(shape = mean^2 / var, scale = var / mean), via the regularised
/// upper incomplete gamma function Q (statrs' continued fraction, no `1 - cdf` cancellation).
/// Degenerate nulls (mean or var not positive, e.g. a kernel that is identically zero after
/// centring) give p = 1.
pub fn gamma_pvalue(stat: f64, mean: f64, var: f64) -> f64 {
    if !(mean > 0.0 && var > 0.0) || !stat.is_finite() {
        return 1.0;
    }
    if stat <= 0.0 {
        return 1.0;
    }
    let shape = mean * mean / var;
    let scale = var / mean;
    statrs::function::gamma::checked_gamma_ur(shape, stat / scale)
        .unwrap_or(1.0)
        .clamp(0.0, 1.0)
}

/// p = share of `samples` draws of `scale * sum_k weights[k] chi^2_1` that are > stat
/// (strictly greater, as the reference). Seeded: the same (weights, seed) give the same p.
/// `cancel` is polled every [`DRAWS_PER_CANCEL_CHECK`] draws.
pub fn spectral_pvalue(
    weights: &[f64],
    stat: f64,
    scale: f64,
    samples: usize,
    seed: u64,
    cancel: &AtomicBool,
) -> Result<f64> {
    if samples == 0 {
        return Ok(1.0);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut above = 0usize;
    for draw in 0..samples {
        if draw % DRAWS_PER_CANCEL_CHECK == 0 {
            check_cancel(cancel)?;
        }
        let mut acc = 0.0;
        for &w in weights {
            let g: f64 = StandardNormal.sample(&mut rng);
            acc += w * g * g;
        }
        if scale * acc > stat {
            above += 1;
        }
    }
    Ok(above as f64 / samples as f64)
}

/// Draws between two cancellation checks of the spectral null (a draw costs one normal
/// sample per weight, at most n of them: well under a millisecond for 64 draws at n = 2000).
pub const DRAWS_PER_CANCEL_CHECK: usize = 64;

/// Largest accepted `null_samples`: 10^7 draws at n = 1000 weights already take minutes, and a
/// larger count cannot sharpen a p-value beyond its Monte-Carlo resolution in useful time.
pub const MAX_NULL_SAMPLES: usize = 10_000_000;

/// Keeps the values above `rel * max` (the reference's eigenvalue truncation), largest first,
/// at most `limit` of them before the cut.
pub fn truncate_spectrum(mut eig: Vec<f64>, rel: f64, limit: usize) -> Vec<f64> {
    eig.sort_by(|a, b| b.partial_cmp(a).unwrap());
    eig.truncate(limit);
    let max = eig.first().copied().unwrap_or(0.0);
    eig.retain(|&v| v > max * rel);
    eig
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gamma_survival_matches_closed_forms() {
        // shape 1 (mean = sqrt(var)) is Exponential(scale): p = exp(-x / scale).
        let p = gamma_pvalue(3.0, 2.0, 4.0);
        assert!((p - (-1.5f64).exp()).abs() < 1e-14);
        // Far tail: exp(-400) ~ 1.9e-174 stays representable (1 - cdf would be 0).
        let far = gamma_pvalue(800.0, 2.0, 4.0);
        assert!((far / (-400.0f64).exp() - 1.0).abs() < 1e-10, "{far}");
        // shape 2, scale 1: Q(2, x) = (1 + x) e^-x.
        let q = gamma_pvalue(5.0, 2.0, 2.0);
        assert!((q - 6.0 * (-5.0f64).exp()).abs() < 1e-13);
        assert_eq!(gamma_pvalue(1.0, 0.0, 0.0), 1.0);
    }

    #[test]
    fn spectral_is_seeded_and_matches_chi_square_tail() {
        let w = [1.0];
        let go = AtomicBool::new(false);
        let a = spectral_pvalue(&w, 3.841458820694124, 1.0, 20000, 7, &go).unwrap();
        let b = spectral_pvalue(&w, 3.841458820694124, 1.0, 20000, 7, &go).unwrap();
        assert_eq!(a, b);
        // P(chi2_1 > 3.8415) = 0.05; Monte Carlo sd ~ 0.0015.
        assert!((a - 0.05).abs() < 0.006, "{a}");
        assert_ne!(
            spectral_pvalue(&w, 1.0, 1.0, 2000, 1, &go).unwrap(),
            spectral_pvalue(&w, 1.0, 1.0, 2000, 2, &go).unwrap()
        );
        let stop = AtomicBool::new(true);
        assert_eq!(
            spectral_pvalue(&w, 1.0, 1.0, 2000, 2, &stop),
            Err(crate::error::FocusError::Interrupted)
        );
    }

    #[test]
    fn truncation_keeps_top_values() {
        assert_eq!(
            truncate_spectrum(vec![1e-9, 2.0, 1.0, 0.5], 0.3, 10),
            vec![2.0, 1.0]
        );
        assert_eq!(
            truncate_spectrum(vec![3.0, 2.0, 1.0], 0.0, 2),
            vec![3.0, 2.0]
        );
    }
}
