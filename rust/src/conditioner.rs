//! The regression on z of the conditional test: the blocks R = eps (K~z + eps I)^-1,
//! A = R K~x R and B = R K~y R, built once by a [`Conditioner`] that the single test
//! (`kci.rs`) and the sweep (`batch.rs`, which reuses one A for every target of an input)
//! share. Under fixed widths one R serves x and every target; under the GP rule each side gets
//! its own z-kernel from a marginal-likelihood fit (`gp.rs`), as causal-learn's `use_gp=True`
//! (the learned z-kernels are not centred; epsilon is the learned noise variance).
use crate::error::{check_cancel, FocusError, Result};
use crate::gp::{self, GpOptions};
use crate::kernel::{self, center_in_place, gaussian_kernel_cancellable};
use crate::linalg::{self, RegressionOperator};
use crate::options::{KciOptions, WidthRule};
use faer::{Mat, MatRef};
use std::sync::atomic::AtomicBool;

/// The z side of one conditional test: z-scored z (>= 1 column), the resolved width rule and
/// the regression options. [`Conditioner::regress_input`] gives A (and the R that regresses
/// the targets under fixed widths); [`Conditioner::regress_target`] gives B for a target.
pub(crate) struct Conditioner<'z> {
    zs: MatRef<'z, f64>,
    width: WidthRule,
    epsilon: f64,
    exact: bool,
    /// Seed of the median rule's row subsample (n > 1000).
    width_seed: u64,
}

/// A = R K~x R of one input, with the R that regresses its targets under fixed widths (the GP
/// rule fits a z-kernel per target instead, so holds none).
pub(crate) struct RegressedInput {
    pub(crate) a: Mat<f64>,
    shared: Option<RegressionOperator>,
}

impl<'z> Conditioner<'z> {
    /// `zs`: z-scored conditioning columns (>= 1). `width_seed` seeds the median rule's
    /// subsample (the test's seed in a single test, the run's in a sweep).
    pub(crate) fn new(zs: MatRef<'z, f64>, opts: &KciOptions, width_seed: u64) -> Self {
        Self {
            zs,
            width: opts.width.resolved(),
            epsilon: opts.epsilon,
            exact: opts.exact_reference,
            width_seed,
        }
    }

    /// The reference's empirical precision of all three kernels, set by n and d_z.
    fn empirical_theta(&self) -> f64 {
        kernel::empirical_theta_kci(self.zs.nrows(), self.zs.ncols())
    }

    /// Precision of a kernel on `data` (x with z, or a target) under the width rule; the GP
    /// rule uses the empirical widths for x and y and learns only the z-kernel. `cancel` is
    /// polled inside the median rule's pairwise distances.
    fn theta_of(&self, data: MatRef<'_, f64>, cancel: &AtomicBool) -> Result<f64> {
        Ok(match &self.width {
            WidthRule::Median => kernel::median_theta_cancellable(data, self.width_seed, cancel)?,
            WidthRule::Manual(w) => 1.0 / (w * w),
            _ => self.empirical_theta(),
        })
    }

    /// The target kernel's precision when it depends on z (the empirical rule, by n and d_z);
    /// None when it is the target's own (median, manual), so that one kernel of a target
    /// serves every conditioning set.
    pub(crate) fn z_dependent_target_theta(&self) -> Option<f64> {
        match &self.width {
            WidthRule::Median | WidthRule::Manual(_) => None,
            _ => Some(self.empirical_theta()),
        }
    }

    /// The centred target kernel (low-rank unless exact) at this test's precision.
    pub(crate) fn target_kernel(&self, ys: MatRef<'_, f64>) -> CenteredKernel {
        crate::error::uninterruptible(|cancel| self.target_kernel_cancellable(ys, cancel))
    }

    /// [`Conditioner::target_kernel`] polling `cancel` inside the width rule and the full
    /// kernel's build.
    pub(crate) fn target_kernel_cancellable(
        &self,
        ys: MatRef<'_, f64>,
        cancel: &AtomicBool,
    ) -> Result<CenteredKernel> {
        // The exact path keeps the full target kernel: parity with the reference to round-off.
        centered_target_kernel_cancellable(ys, self.theta_of(ys, cancel)?, !self.exact, cancel)
    }

    /// A = R K~x R for the input `xs` (z-scored), the kernel taken on [x, z / 2] as the
    /// reference. Fixed widths: the z side (kernel, centring, factor) and the x side (kernel,
    /// centring, jittered factor) are independent rayon tasks, sequential inside, so the values
    /// do not depend on the thread count.
    pub(crate) fn regress_input(
        &self,
        xs: MatRef<'_, f64>,
        cancel: &AtomicBool,
    ) -> Result<RegressedInput> {
        check_cancel(cancel)?;
        let xaug = kernel::hstack_scaled(xs, self.zs, 0.5);
        if let WidthRule::Gp(g) = &self.width {
            let a = gp_regressed(
                xaug.as_ref(),
                self.zs,
                self.empirical_theta(),
                g,
                false,
                cancel,
            )?;
            return Ok(RegressedInput {
                a: a.into_full(),
                shared: None,
            });
        }
        let (r, kx) = rayon::join(
            || self.z_regression(cancel),
            || {
                let theta = self.theta_of(xaug.as_ref(), cancel)?;
                let mut kx = gaussian_kernel_cancellable(xaug.as_ref(), theta, cancel)?;
                center_in_place(&mut kx);
                if self.exact {
                    Ok(linalg::JitteredFactor::Unfactored(kx))
                } else {
                    linalg::jittered_factor_cancellable(kx, cancel)
                }
            },
        );
        let (r, kx) = (r?, kx?);
        check_cancel(cancel)?;
        let a = r.sandwich_from_factor_cancellable(kx, cancel)?;
        Ok(RegressedInput { a, shared: Some(r) })
    }

    /// R = eps (K~z + eps I)^-1 under fixed widths, held as its Cholesky factor (`cancel`
    /// polled between the factorisation's panels).
    fn z_regression(&self, cancel: &AtomicBool) -> Result<RegressionOperator> {
        let theta = self.theta_of(self.zs, cancel)?;
        let mut kz = gaussian_kernel_cancellable(self.zs, theta, cancel)?;
        center_in_place(&mut kz);
        regression_operator(kz, self.epsilon, cancel)
    }

    /// B = R K~y R for the target `ys` (z-scored), with the R of `input` under fixed widths.
    /// Under the GP rule it does not need the input, so a sweep may run it beside
    /// [`Conditioner::regress_input`].
    pub(crate) fn regress_target(
        &self,
        input: Option<&RegressedInput>,
        ys: MatRef<'_, f64>,
        cancel: &AtomicBool,
    ) -> Result<Regressed> {
        if let WidthRule::Gp(g) = &self.width {
            return gp_regressed(ys, self.zs, self.empirical_theta(), g, !self.exact, cancel);
        }
        let ky = self.target_kernel_cancellable(ys, cancel)?;
        match input.and_then(RegressedInput::shared_regression) {
            Some(r) => self.regress_kernel(r, &ky, cancel),
            None => self.regress_kernel(&self.z_regression(cancel)?, &ky, cancel),
        }
    }

    /// B = R K~y R for a target kernel computed once and shared (fixed widths).
    pub(crate) fn regress_kernel(
        &self,
        r: &RegressionOperator,
        ky: &CenteredKernel,
        cancel: &AtomicBool,
    ) -> Result<Regressed> {
        regressed(r, ky, self.exact, cancel)
    }
}

impl RegressedInput {
    /// The R that regresses this input's targets (fixed widths; None under the GP rule).
    pub(crate) fn shared_regression(&self) -> Option<&RegressionOperator> {
        self.shared.as_ref()
    }

    /// A, the R it was built with freed (once the targets are regressed, the null needs A only).
    pub(crate) fn into_a(self) -> Mat<f64> {
        self.a
    }
}

/// A centred kernel, either as the full matrix or as a factor Q with K~ ~= Q Q^T.
pub(crate) enum CenteredKernel {
    Full(Mat<f64>),
    Factor(Mat<f64>),
}

/// Tolerance of the low-rank target factor: residual trace <= this * n (see the p-value check
/// in the tests: p moves by far less than 1e-3).
pub(crate) const TARGET_FACTOR_RTOL: f64 = 1e-10;
/// Largest rank tried for a target factor before falling back to the full kernel.
pub(crate) const TARGET_FACTOR_MAX_RANK: usize = 200;

/// The centred Gaussian kernel of y (z-scored), low-rank when a tight factor exists.
#[cfg(test)]
pub(crate) fn centered_target_kernel(
    ys: MatRef<'_, f64>,
    theta: f64,
    allow_factor: bool,
) -> CenteredKernel {
    crate::error::uninterruptible(|cancel| {
        centered_target_kernel_cancellable(ys, theta, allow_factor, cancel)
    })
}

/// [`centered_target_kernel`] polling `cancel` inside the factor's and the full kernel's builds.
pub(crate) fn centered_target_kernel_cancellable(
    ys: MatRef<'_, f64>,
    theta: f64,
    allow_factor: bool,
    cancel: &AtomicBool,
) -> Result<CenteredKernel> {
    let n = ys.nrows();
    if allow_factor {
        let max_rank = TARGET_FACTOR_MAX_RANK.min(n / 4);
        if let Some(mut g) = kernel::pivoted_cholesky_gaussian_cancellable(
            ys,
            theta,
            TARGET_FACTOR_RTOL * n as f64,
            max_rank,
            cancel,
        )? {
            kernel::center_columns_in_place(&mut g);
            return Ok(CenteredKernel::Factor(g));
        }
    }
    let mut k = gaussian_kernel_cancellable(ys, theta, cancel)?;
    center_in_place(&mut k);
    Ok(CenteredKernel::Full(k))
}

/// The regression operator R = eps (Kz + eps I)^-1, Kz given (centred or not); `cancel` is
/// polled between the factorisation's panels.
pub(crate) fn regression_operator(
    kz: Mat<f64>,
    eps: f64,
    cancel: &AtomicBool,
) -> Result<RegressionOperator> {
    RegressionOperator::new_cancellable(
        kz,
        eps,
        "the regularised z kernel (Kz + epsilon I)",
        cancel,
    )
}

/// R K~ R, as the full matrix, or as the factor R Q when K~ = Q Q^T (never formed then).
pub(crate) enum Regressed {
    Full(Mat<f64>),
    Factor(Mat<f64>),
}

impl Regressed {
    /// The full matrix, moved out (formed from the factor when needed).
    pub(crate) fn into_full(self) -> Mat<f64> {
        match self {
            Regressed::Full(m) => m,
            Regressed::Factor(p) => linalg::outer_gram(p.as_ref()),
        }
    }
}

/// R K~ R for a centred kernel in either representation (`exact`: see
/// [`RegressionOperator::sandwich`]); a full K~ is copied, as it is shared.
pub(crate) fn regressed(
    r: &RegressionOperator,
    k: &CenteredKernel,
    exact: bool,
    cancel: &AtomicBool,
) -> Result<Regressed> {
    Ok(match k {
        CenteredKernel::Full(k) => {
            Regressed::Full(r.sandwich_cancellable(k.clone(), exact, cancel)?)
        }
        CenteredKernel::Factor(q) => Regressed::Factor(r.apply_cancellable(q.clone(), cancel)?),
    })
}

/// [`regressed`] for a kernel that no other test needs (consumed: no copy of a full K~).
pub(crate) fn regressed_owned(
    r: &RegressionOperator,
    k: CenteredKernel,
    exact: bool,
    cancel: &AtomicBool,
) -> Result<Regressed> {
    Ok(match k {
        CenteredKernel::Full(k) => Regressed::Full(r.sandwich_cancellable(k, exact, cancel)?),
        CenteredKernel::Factor(q) => Regressed::Factor(r.apply_cancellable(q, cancel)?),
    })
}

/// Largest number of GP targets. The reference uses min(400, n/4); the fit's cost grows
/// linearly with the number of target columns (measured with gp.rs at 400 fit rows, d_z = 6:
/// 0.43 s for 1 column, 3.1 s for 50, 11 s for 300), and the leading eigenvectors carry the
/// kernel: with 20 instead of up to 125 targets the p-value moved by about 0.01 on the
/// measured cases (n = 500, |z| = 3).
const GP_MAX_TARGETS: usize = 20;
/// Rank cap of the pivoted-Cholesky factor whose eigenvectors give the GP targets.
pub(crate) const GP_FACTOR_MAX_RANK: usize = 600;

/// The order of a dense n^3 problem that costs as much as `rows` x `inner` x `inner`
/// multiply-adds (what [`linalg::run_interruptible`] weighs against a thread's start).
fn cubic_order(rows: usize, inner: usize) -> usize {
    ((rows as f64) * (inner as f64) * (inner as f64)).cbrt() as usize
}

/// GP regression targets for a centred kernel as the reference: eigenvectors of K~ with
/// eigenvalue > 1e-5 of the largest (top min(400, n/4)), scaled by sqrt(w) * 2 sqrt(n) / sqrt(w_0).
/// Computed from a pivoted-Cholesky factor of the uncentred kernel instead of an n x n
/// eigendecomposition (same leading eigenpairs up to the factor's residual).
pub fn gp_targets(data: MatRef<'_, f64>, theta: f64) -> Result<Mat<f64>> {
    gp_targets_cancellable(data, theta, &AtomicBool::new(false))
}

/// [`gp_targets`] polling `cancel` before every column of the pivoted-Cholesky factor; its
/// Gram matrix (n r^2 multiply-adds) and eigendecomposition run through
/// [`linalg::run_interruptible`].
pub fn gp_targets_cancellable(
    data: MatRef<'_, f64>,
    theta: f64,
    cancel: &AtomicBool,
) -> Result<Mat<f64>> {
    let n = data.nrows();
    let (mut g, _) = kernel::pivoted_cholesky_partial_cancellable(
        data,
        theta,
        1e-8 * n as f64,
        GP_FACTOR_MAX_RANK.min(n),
        cancel,
    )?;
    kernel::center_columns_in_place(&mut g);
    let order = cubic_order(n, g.ncols());
    let (g, gram) = linalg::run_interruptible(
        order,
        "the Gram matrix of the GP target factor",
        cancel,
        move || {
            let gram = linalg::matmul(g.transpose(), g.as_ref());
            Ok((g, gram))
        },
    )?;
    let (vals, vecs) = linalg::symmetric_eigen_cancellable(
        gram,
        true,
        "the GP target factor Gram matrix",
        cancel,
    )?;
    let u = vecs.expect("vectors requested");
    let r = vals.len();
    let w0 = vals.last().copied().unwrap_or(0.0);
    if !(w0 > 0.0) {
        return Err(FocusError::Numerical(
            "GP targets: the centred kernel is zero".into(),
        ));
    }
    let limit = GP_MAX_TARGETS.min(n / 4).max(1);
    let order: Vec<usize> = (0..r)
        .rev()
        .take(limit)
        .filter(|&k| vals[k] > w0 * 1e-5)
        .collect();
    // G u_k = v_k sqrt(w_k) (u_k unit eigenvector of G^T G).
    let mut sel = Mat::<f64>::zeros(r, order.len());
    for (c, &k) in order.iter().enumerate() {
        for i in 0..r {
            sel[(i, c)] = u[(i, k)];
        }
    }
    let mut t = linalg::matmul(g.as_ref(), sel.as_ref());
    linalg::scale_in_place(&mut t, 2.0 * (n as f64).sqrt() / w0.sqrt());
    Ok(t)
}

/// Relative ridge of the least-squares index fit (keeps collinear z columns solvable).
const GP_INDEX_RIDGE: f64 = 1e-8;

/// b = argmin |target - c - z b|^2 (d x 1, a relative ridge keeping collinear columns
/// solvable) for z with column means 0, so the intercept only shifts the target's mean; None
/// when z has fewer than 2 columns (an index adds nothing to one column).
pub(crate) fn index_coefficients(
    zs: MatRef<'_, f64>,
    target: faer::ColRef<'_, f64>,
) -> Result<Option<Mat<f64>>> {
    index_coefficients_cancellable(zs, target, &AtomicBool::new(false))
}

/// [`index_coefficients`] polling `cancel` between the panels of the d x d factorisation (d^3 / 3
/// multiply-adds: half a minute for a z of 10,000 columns); the Gram matrix z^T z (n d^2) runs
/// through [`linalg::run_interruptible`] on a copy of z.
pub(crate) fn index_coefficients_cancellable(
    zs: MatRef<'_, f64>,
    target: faer::ColRef<'_, f64>,
    cancel: &AtomicBool,
) -> Result<Option<Mat<f64>>> {
    let (n, d) = (zs.nrows(), zs.ncols());
    if d < 2 {
        return Ok(None);
    }
    let mean_t = (0..n).map(|i| target[i]).sum::<f64>() / n as f64;
    let z_owned = zs.to_owned();
    let mut gram = linalg::run_interruptible(
        cubic_order(n, d),
        "the z Gram matrix of the GP index fit",
        cancel,
        move || Ok(linalg::matmul(z_owned.transpose(), z_owned.as_ref())),
    )?;
    let ridge = GP_INDEX_RIDGE * (0..d).map(|k| gram[(k, k)]).sum::<f64>() / d as f64;
    for k in 0..d {
        gram[(k, k)] += ridge.max(1e-300);
    }
    let mut b = Mat::from_fn(d, 1, |k, _| {
        (0..n)
            .map(|i| zs[(i, k)] * (target[i] - mean_t))
            .sum::<f64>()
    });
    check_cancel(cancel)?;
    linalg::cholesky_in_place_cancellable(
        &mut gram,
        "the z Gram matrix of the GP index fit",
        cancel,
    )?;
    linalg::cholesky_solve_in_place(&gram, &mut b);
    Ok(Some(b))
}

/// [z, u] with u the z-scored least-squares index z b, b = argmin |target - c - z b|^2 (see
/// `GpOptions::index_feature`); None when z has one column or the index is constant.
/// `zs` is z-scored (column means 0), so the intercept only shifts the target's mean.
fn with_index_column(
    zs: MatRef<'_, f64>,
    target: faer::ColRef<'_, f64>,
    cancel: &AtomicBool,
) -> Result<Option<Mat<f64>>> {
    let (n, d) = (zs.nrows(), zs.ncols());
    let Some(b) = index_coefficients_cancellable(zs, target, cancel)? else {
        return Ok(None);
    };
    let u = linalg::matmul(zs, b.as_ref());
    let mean_u = (0..n).map(|i| u[(i, 0)]).sum::<f64>() / n as f64;
    let var_u = (0..n).map(|i| (u[(i, 0)] - mean_u).powi(2)).sum::<f64>() / (n as f64 - 1.0);
    if !(var_u > 1e-24) || !var_u.is_finite() {
        return Ok(None);
    }
    let sd_u = var_u.sqrt();
    Ok(Some(Mat::from_fn(n, d + 1, |i, k| {
        if k < d {
            zs[(i, k)]
        } else {
            (u[(i, 0)] - mean_u) / sd_u
        }
    })))
}

/// Peak bytes of one side's GP regression on n rows and `d_z` conditioning columns beyond its
/// n x n matrices (those the caller counts): the target factor (the pivoted columns and their
/// copy as a matrix, n x r each, r = min(n, 600)) with its r x r Gram matrix, eigenvectors and
/// the decomposition's scratch; under `index_feature` the d_z x d_z Gram matrix of the index
/// fit and the copy of z it is formed from; z with the index column and its length-scaled copy
/// (n x (d_z + 1) each); the hyperparameter fit's subsample and pairwise arrays
/// ([`gp::fit_bytes`]). Summed, though the phases do not overlap, so it bounds the peak.
pub(crate) fn gp_regression_bytes(n: usize, d_z: usize, g: &GpOptions) -> u64 {
    let index = g.index_feature && d_z >= 2;
    let d_fit = d_z + usize::from(index);
    let (n64, d64, r) = (n as u64, d_z as u64, n.min(GP_FACTOR_MAX_RANK) as u64);
    let m = n.min(g.max_fit_samples);
    let targets = 2 * n64 * r + 3 * r * r;
    let index_fit = if index { d64 * d64 + n64 * d64 } else { 0 };
    let inputs = 2 * n64 * (d_fit as u64) + (m as u64) * (d_fit as u64);
    targets
        .saturating_add(index_fit)
        .saturating_add(inputs)
        .saturating_mul(8)
        .saturating_add(gp::fit_bytes(m, d_fit))
}

/// R K~ R with R = eps (Kz + eps I)^-1 from GP hyperparameters fitted to the targets of `data`.
pub(crate) fn gp_regressed(
    data: MatRef<'_, f64>,
    zs: MatRef<'_, f64>,
    theta: f64,
    gp_opts: &GpOptions,
    allow_factor: bool,
    cancel: &AtomicBool,
) -> Result<Regressed> {
    let targets = gp_targets_cancellable(data, theta, cancel)?;
    let z_index = if gp_opts.index_feature {
        with_index_column(zs, targets.col(0), cancel)?
    } else {
        None
    };
    let zs = z_index.as_ref().map_or(zs, |m| m.as_ref());
    let hyper = gp::fit_gp_hyper_cancellable(zs, targets.as_ref(), gp_opts, cancel)?;
    let eps = hyper.noise_variance;
    if !(eps > 0.0 && eps.is_finite()) {
        return Err(FocusError::Numerical(format!(
            "GP fit returned a noise variance of {eps}"
        )));
    }
    let kz = gp::ard_kernel_cancellable(zs, &hyper, cancel)?;
    const WHAT: &str = "the regularised GP z kernel (Kz + epsilon I)";
    match centered_target_kernel_cancellable(data, theta, allow_factor, cancel)? {
        // R Q by two triangular solves: no n x n inverse.
        CenteredKernel::Factor(q) => Ok(Regressed::Factor(
            RegressionOperator::new_cancellable(kz, eps, WHAT, cancel)?
                .apply_cancellable(q, cancel)?,
        )),
        CenteredKernel::Full(k) => {
            // The z factor and K's jittered factor are independent rayon tasks.
            let (r, c) = rayon::join(
                || RegressionOperator::new_cancellable(kz, eps, WHAT, cancel),
                || linalg::jittered_factor_cancellable(k, cancel),
            );
            check_cancel(cancel)?;
            let (r, c) = (r?, c?);
            Ok(Regressed::Full(
                r.sandwich_from_factor_cancellable(c, cancel)?,
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn index_column_is_the_standardised_least_squares_index() {
        let n = 120;
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let z = Mat::from_fn(n, 3, |_, _| rng.random::<f64>() * 2.0 - 1.0);
        let (zs, _) = kernel::zscore(z.as_ref());
        let index: Vec<f64> = (0..n).map(|i| zs[(i, 0)] - 2.0 * zs[(i, 2)]).collect();
        let t = Mat::from_fn(n, 1, |i, _| 3.0 * index[i] + 5.0);
        let go = AtomicBool::new(false);
        let za = with_index_column(zs.as_ref(), t.col(0), &go)
            .unwrap()
            .unwrap();
        assert_eq!(za.ncols(), 4);
        let m = index.iter().sum::<f64>() / n as f64;
        let sd = (index.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n as f64 - 1.0)).sqrt();
        for i in 0..n {
            assert!((za[(i, 3)] - (index[i] - m) / sd).abs() < 1e-6);
            assert_eq!(za[(i, 1)], zs[(i, 1)]);
        }
        // One z column: nothing to add.
        assert!(with_index_column(zs.subcols(0, 1), t.col(0), &go)
            .unwrap()
            .is_none());
    }
}
