//! Gaussian-process marginal-likelihood learning of the conditioning-set kernel
//! (ARD length scales, signal variance, noise level = KCI's epsilon), the KCI paper's remedy
//! for the fixed-width regression on multi-dimensional z.
//!
//! OWNED BY THE GP ENGINEER: the signatures below are the agreed interface; bodies to come.
use crate::error::{FocusError, Result};
use faer::{Mat, MatRef};

/// Options of the hyperparameter fit.
#[derive(Debug, Clone)]
pub struct GpOptions {
    /// Rows used for the fit (a seeded subsample when n is larger); the kernel is then built on all rows.
    pub max_fit_samples: usize,
    /// Optimiser iterations.
    pub max_iter: usize,
    /// Seed of the subsample.
    pub seed: u64,
}

impl Default for GpOptions {
    fn default() -> Self {
        Self { max_fit_samples: 400, max_iter: 100, seed: 0 }
    }
}

/// Learned hyperparameters: k(a, b) = signal_variance * exp(-1/2 sum_k ((a_k - b_k) / lengthscales[k])^2),
/// observation noise variance `noise_variance` (used as KCI's epsilon).
#[derive(Debug, Clone, PartialEq)]
pub struct GpHyper {
    pub lengthscales: Vec<f64>,
    pub signal_variance: f64,
    pub noise_variance: f64,
}

/// Fit the hyperparameters by maximising the GP marginal likelihood of `targets` (n x d, each
/// column an output sharing the hyperparameters) given inputs `z` (n x d_z, already z-scored).
pub fn fit_gp_hyper(z: MatRef<'_, f64>, targets: MatRef<'_, f64>, opts: &GpOptions) -> Result<GpHyper> {
    let _ = (z, targets, opts);
    Err(FocusError::Numerical("gp hyperparameter learning not implemented yet".into()))
}

/// The (uncentred) ARD kernel matrix on all rows of `z`.
pub fn ard_kernel(z: MatRef<'_, f64>, hyper: &GpHyper) -> Mat<f64> {
    let n = z.nrows();
    let _ = hyper;
    Mat::zeros(n, n)
}
