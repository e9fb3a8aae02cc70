//! Kernel (conditional) independence tests with the reference semantics
//! (causal-learn 0.1.4.8's `KCI_UInd` / `KCI_CInd`), plus the GP-calibrated conditional test.
//!
//! Constant columns (a defined result instead of the reference's NaN):
//! - every column of x constant, or every column of y constant: statistic 0, p-value 1
//!   (a constant is independent of everything);
//! - a constant column among several of x or y: z-scored to zeros, as the reference
//!   (it then contributes nothing to the kernel);
//! - constant columns of z are dropped (d_z in the empirical width counts the rest); when every
//!   column of z is constant the test is the unconditional one.
use crate::error::{FocusError, Result};
use crate::gp::{self, GpOptions};
use crate::kernel::{self, center_in_place, gaussian_kernel};
use crate::linalg::{self, fused_pair_sums, RegressionOperator};
use crate::null::{gamma_pvalue, spectral_pvalue, truncate_spectrum};
use faer::{Mat, MatRef};
use std::sync::atomic::AtomicBool;

/// Kernel-width rule for the Gaussian kernels.
#[derive(Debug, Clone)]
pub enum WidthRule {
    /// The reference rule: fixed widths by sample size and dimension.
    Empirical,
    /// theta = 1 / (2 md^2), md = median non-zero pairwise distance of the z-scored data
    /// (seeded 1000-row subsample when n > 1000). (causal-learn's unconditional test takes the
    /// median before z-scoring; this core always uses z-scored data.)
    Median,
    /// theta = 1 / width^2 for every kernel; width > 0.
    Manual(f64),
    /// Calibrated conditional test: empirical widths for x and y, the z-kernel (ARD length
    /// scales, signal variance) and epsilon learned by GP marginal likelihood (`gp.rs`),
    /// separately for the x and the y regression, as causal-learn's `use_gp=True`.
    /// Without z it is the empirical unconditional test.
    Gp(GpOptions),
    /// The project default, resolved by [`WidthRule::resolved`] to [`auto_width_rule`].
    Auto,
}

/// What `WidthRule::Auto` means: the GP-learned z-kernel, the calibrated conditional test.
/// Measured (benches/calibration.py, 200 null repeats per cell, rejection rate at 0.05, x and y
/// nonlinear in a correlated z): the reference `Empirical` widths reject far too often as |z|
/// grows (0.28 at n = 500, 0.53 at n = 2000 with |z| = 6), `Gp` stays near alpha (README,
/// "Calibration"), and recovers more of the Toy Car graph (0.98 against 0.93 at n = 800).
/// It costs 2 to 40x the reference's time per test (20-40x at n = 500, 2-4x at n = 2000; 49
/// hyperparameter fits per 7 x 6 sweep).
/// Without z (unconditional test) it is the reference HSIC.
pub fn auto_width_rule() -> WidthRule {
    WidthRule::Gp(GpOptions::default())
}

impl WidthRule {
    /// `Auto` replaced by the rule it stands for.
    pub fn resolved(&self) -> WidthRule {
        match self {
            WidthRule::Auto => auto_width_rule(),
            other => other.clone(),
        }
    }
}

/// Null distribution of the statistic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NullDistribution {
    /// Gamma approximation by moment matching; p from the survival function.
    Gamma,
    /// Weighted chi^2_1 sum over the spectrum, `samples` seeded draws.
    Spectral { samples: usize },
}

/// Options of one test.
#[derive(Debug, Clone)]
pub struct KciOptions {
    pub width: WidthRule,
    pub null: NullDistribution,
    /// Ridge of the kernel regression on z (reference 1e-3); ignored by `WidthRule::Gp`,
    /// which learns it.
    pub epsilon: f64,
    /// Seed of the spectral draws and of the median-width subsample.
    pub seed: u64,
    /// Conditional Gamma/spectral null exactly as the reference (eigenpairs of A and B above
    /// 1e-5 of the largest); `false` (default) uses the untruncated trace identities
    /// (no eigendecomposition on the Gamma path; p moves by about 1e-5).
    pub exact_reference: bool,
}

impl Default for KciOptions {
    fn default() -> Self {
        Self {
            width: WidthRule::Auto,
            null: NullDistribution::Gamma,
            epsilon: 1e-3,
            seed: 0,
            exact_reference: false,
        }
    }
}

impl KciOptions {
    /// Rejects out-of-domain option values, naming the option.
    pub fn validate(&self) -> Result<()> {
        if !(self.epsilon > 0.0 && self.epsilon.is_finite()) {
            return Err(FocusError::InvalidOption(format!(
                "epsilon must be a positive finite number, got {}",
                self.epsilon
            )));
        }
        if let WidthRule::Manual(w) = self.width {
            if !(w > 0.0 && w.is_finite()) {
                return Err(FocusError::InvalidOption(format!(
                    "kernel_width must be a positive finite number, got {w}"
                )));
            }
        }
        if let WidthRule::Gp(g) = &self.width {
            if g.max_fit_samples < 2 || g.max_iter == 0 {
                return Err(FocusError::InvalidOption(format!(
                    "gp options need max_fit_samples >= 2 and max_iter >= 1, got {} and {}",
                    g.max_fit_samples, g.max_iter
                )));
            }
        }
        if let NullDistribution::Spectral { samples } = self.null {
            if samples == 0 || samples > crate::null::MAX_NULL_SAMPLES {
                return Err(FocusError::InvalidOption(format!(
                    "null_samples must be >= 1 and <= {}, got {samples}",
                    crate::null::MAX_NULL_SAMPLES
                )));
            }
        }
        Ok(())
    }
}

/// Result of one test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TestResult {
    pub statistic: f64,
    pub pvalue: f64,
}

impl TestResult {
    /// The defined result of a trivially true independence (constant x or y).
    pub const INDEPENDENT: TestResult = TestResult {
        statistic: 0.0,
        pvalue: 1.0,
    };

    /// The result, or [`FocusError::Numerical`] naming `what` when the statistic is NaN or
    /// infinite (an infinite statistic is allowed only with p = 0: Fisher z at |r| = 1) or the
    /// p-value is not a number in [0, 1]: a failed computation never passes for a p-value.
    pub(crate) fn checked(self, what: &str) -> Result<TestResult> {
        let p_ok = (0.0..=1.0).contains(&self.pvalue);
        let stat_ok =
            self.statistic.is_finite() || (self.statistic == f64::INFINITY && self.pvalue == 0.0);
        if p_ok && stat_ok {
            return Ok(self);
        }
        Err(FocusError::Numerical(format!(
            "the {what} gave statistic {} and p-value {}; the data may be degenerate (duplicated \
             or near-constant columns)",
            self.statistic, self.pvalue
        )))
    }
}

/// Fewest rows a test accepts.
pub const MIN_ROWS: usize = 5;

/// KCI test of x independent of y (given z when `z` is Some with >= 1 column).
/// x: n x d_x, y: n x d_y, z: n x d_z; rows are samples. Errors: mismatched rows, zero columns
/// in x or y, fewer than [`MIN_ROWS`] rows, non-finite values (naming array, row, column),
/// invalid options, and [`FocusError::TooLarge`] when the n x n matrices would not fit in memory.
pub fn kci_test(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    z: Option<MatRef<'_, f64>>,
    opts: &KciOptions,
) -> Result<TestResult> {
    kci_test_cancellable(x, y, z, opts, &AtomicBool::new(false))
}

/// [`kci_test`] that returns [`FocusError::Interrupted`] soon after `cancel` is set (polled in
/// the spectral null's draws and the GP optimiser's steps).
pub fn kci_test_cancellable(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    z: Option<MatRef<'_, f64>>,
    opts: &KciOptions,
    cancel: &AtomicBool,
) -> Result<TestResult> {
    opts.validate()?;
    let n = x.nrows();
    check_shapes(x, y, z)?;
    kernel::check_finite(x, "x")?;
    kernel::check_finite(y, "y")?;
    if let Some(z) = z {
        kernel::check_finite(z, "z")?;
    }
    let d_z = z.map_or(0, |z| z.ncols());
    crate::resources::check_memory_bytes(
        n,
        test_bytes(n, d_z, opts),
        &format!("one test of {n} rows with {d_z} conditioning columns"),
    )?;
    let (xs, x_const) = kernel::zscore(x);
    let (ys, y_const) = kernel::zscore(y);
    if x_const.len() == x.ncols() || y_const.len() == y.ncols() {
        return Ok(TestResult::INDEPENDENT);
    }
    let zs = z.map(kernel::zscore_without_constant);
    match zs {
        Some(zs) if zs.ncols() > 0 => {
            conditional_zscored(xs.as_ref(), ys.as_ref(), zs.as_ref(), opts, cancel)
        }
        _ => unconditional_zscored(xs.as_ref(), ys.as_ref(), opts, cancel),
    }
}

/// Peak bytes of one test on n rows with `d_z` conditioning columns: its live n x n matrices
/// (6, or 9 on the exact-reference path) and, under the GP rule, the hyperparameter fit's
/// pairwise arrays (see [`gp::fit_bytes`]).
pub fn test_bytes(n: usize, d_z: usize, opts: &KciOptions) -> u64 {
    let n_mats = if opts.exact_reference { 9 } else { 6 };
    let matrices = crate::resources::bytes_for(n, n_mats, 1);
    match opts.width.resolved() {
        WidthRule::Gp(g) if d_z > 0 => {
            let index_column = usize::from(g.index_feature && d_z >= 2);
            matrices.saturating_add(gp::fit_bytes(n.min(g.max_fit_samples), d_z + index_column))
        }
        _ => matrices,
    }
}

fn check_shapes(x: MatRef<'_, f64>, y: MatRef<'_, f64>, z: Option<MatRef<'_, f64>>) -> Result<()> {
    let n = x.nrows();
    if y.nrows() != n {
        return Err(FocusError::InvalidInput(format!(
            "x has {n} rows but y has {} rows",
            y.nrows()
        )));
    }
    if let Some(z) = z {
        if z.nrows() != n {
            return Err(FocusError::InvalidInput(format!(
                "x has {n} rows but z has {} rows",
                z.nrows()
            )));
        }
    }
    if x.ncols() == 0 || y.ncols() == 0 {
        return Err(FocusError::InvalidInput(format!(
            "x and y need at least one column, got {} and {}",
            x.ncols(),
            y.ncols()
        )));
    }
    if n < MIN_ROWS {
        return Err(FocusError::InvalidInput(format!(
            "x has {n} rows; the test needs at least {MIN_ROWS}"
        )));
    }
    Ok(())
}

/// Unconditional test (HSIC) on z-scored x, y.
pub(crate) fn unconditional_zscored(
    xs: MatRef<'_, f64>,
    ys: MatRef<'_, f64>,
    opts: &KciOptions,
    cancel: &AtomicBool,
) -> Result<TestResult> {
    let n = xs.nrows();
    let (tx, ty) = match opts.width.resolved() {
        WidthRule::Empirical | WidthRule::Gp(_) | WidthRule::Auto => (
            kernel::empirical_theta_hsic(n, xs.ncols()),
            kernel::empirical_theta_hsic(n, ys.ncols()),
        ),
        WidthRule::Median => (
            kernel::median_theta(xs, opts.seed),
            kernel::median_theta(ys, opts.seed),
        ),
        WidthRule::Manual(w) => (1.0 / (w * w), 1.0 / (w * w)),
    };
    let mut kx = gaussian_kernel(xs, tx);
    center_in_place(&mut kx);
    let mut ky = gaussian_kernel(ys, ty);
    center_in_place(&mut ky);
    let (stat, _, _) = fused_pair_sums(&kx, &ky);
    let pvalue = match opts.null {
        NullDistribution::Gamma => {
            let tr = |k: &Mat<f64>| (0..n).map(|t| k[(t, t)]).sum::<f64>();
            let fro2 = |k: &Mat<f64>| {
                (0..n)
                    .map(|j| k.col_as_slice(j).iter().map(|v| v * v).sum::<f64>())
                    .sum::<f64>()
            };
            let nf = n as f64;
            let mean = tr(&kx) * tr(&ky) / nf;
            let var = 2.0 * fro2(&kx) * fro2(&ky) / (nf * nf);
            gamma_pvalue(stat, mean, var)
        }
        NullDistribution::Spectral { samples } => {
            let num_eig = if n > 1000 { n / 2 } else { n };
            let (ex, _) = linalg::symmetric_eigen(kx.as_ref(), false, "centred kernel of x")?;
            let (ey, _) = linalg::symmetric_eigen(ky.as_ref(), false, "centred kernel of y")?;
            // Top num_eig of each (the reference), then products above 1e-6 of the largest product.
            let mut ex = ex;
            let mut ey = ey;
            ex.sort_by(|a, b| b.partial_cmp(a).unwrap());
            ey.sort_by(|a, b| b.partial_cmp(a).unwrap());
            ex.truncate(num_eig);
            ey.truncate(num_eig);
            let max = ex
                .iter()
                .flat_map(|a| ey.iter().map(move |b| a * b))
                .fold(f64::NEG_INFINITY, f64::max);
            let prods: Vec<f64> = ex
                .iter()
                .flat_map(|a| ey.iter().map(move |b| a * b))
                .filter(|&p| p > max * 1e-6)
                .collect();
            spectral_pvalue(&prods, stat, 1.0 / n as f64, samples, opts.seed, cancel)?
        }
    };
    TestResult {
        statistic: stat,
        pvalue,
    }
    .checked("unconditional KCI test")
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
pub(crate) fn centered_target_kernel(
    ys: MatRef<'_, f64>,
    theta: f64,
    allow_factor: bool,
) -> CenteredKernel {
    let n = ys.nrows();
    if allow_factor {
        let max_rank = TARGET_FACTOR_MAX_RANK.min(n / 4);
        if let Some(mut g) =
            kernel::pivoted_cholesky_gaussian(ys, theta, TARGET_FACTOR_RTOL * n as f64, max_rank)
        {
            kernel::center_columns_in_place(&mut g);
            return CenteredKernel::Factor(g);
        }
    }
    let mut k = gaussian_kernel(ys, theta);
    center_in_place(&mut k);
    CenteredKernel::Full(k)
}

/// The regression operator R = eps (Kz + eps I)^-1, Kz given (centred or not).
pub(crate) fn regression_operator(kz: Mat<f64>, eps: f64) -> Result<RegressionOperator> {
    RegressionOperator::new(kz, eps, "the regularised z kernel (Kz + epsilon I)")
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

    pub(crate) fn full(&self) -> std::borrow::Cow<'_, Mat<f64>> {
        match self {
            Regressed::Full(m) => std::borrow::Cow::Borrowed(m),
            Regressed::Factor(p) => std::borrow::Cow::Owned(linalg::outer_gram(p.as_ref())),
        }
    }
}

/// R K~ R for a centred kernel in either representation (`exact`: see
/// [`RegressionOperator::sandwich`]).
pub(crate) fn regressed(r: &RegressionOperator, k: &CenteredKernel, exact: bool) -> Regressed {
    match k {
        CenteredKernel::Full(k) => Regressed::Full(r.sandwich(k.clone(), exact)),
        CenteredKernel::Factor(q) => Regressed::Factor(r.apply(q.as_ref())),
    }
}

/// Statistic and p-value from A = R K~x R and B = R K~y R.
pub(crate) fn conditional_from_ab(
    a: &Mat<f64>,
    b: &Regressed,
    opts: &KciOptions,
    seed: u64,
    cancel: &AtomicBool,
) -> Result<TestResult> {
    let (stat, mean_fast, var_half) = match b {
        Regressed::Full(b) => fused_pair_sums(a, b),
        Regressed::Factor(p) => linalg::fused_factor_sums(a, p),
    };
    if !opts.exact_reference {
        let pvalue = match opts.null {
            NullDistribution::Gamma => gamma_pvalue(stat, mean_fast, 2.0 * var_half),
            NullDistribution::Spectral { samples } => {
                let ab = hadamard(a, &b.full());
                let (eig, _) = linalg::symmetric_eigen(ab.as_ref(), false, "A o B")?;
                let w = truncate_spectrum(eig, 1e-5, a.nrows());
                spectral_pvalue(&w, stat, 1.0, samples, seed, cancel)?
            }
        };
        return TestResult {
            statistic: stat,
            pvalue,
        }
        .checked("conditional KCI test");
    }
    // Reference path: truncated eigen-reconstructions A_k, B_k.
    let b = b.full();
    let ak = truncated_reconstruction(a, "A = R Kx R")?;
    let bk = truncated_reconstruction(&b, "B = R Ky R")?;
    let (_, mean, var_half) = fused_pair_sums(&ak, &bk);
    let pvalue = match opts.null {
        NullDistribution::Gamma => gamma_pvalue(stat, mean, 2.0 * var_half),
        NullDistribution::Spectral { samples } => {
            let ab = hadamard(&ak, &bk);
            let (eig, _) = linalg::symmetric_eigen(ab.as_ref(), false, "A_k o B_k")?;
            let w = truncate_spectrum(eig, 1e-5, a.nrows());
            spectral_pvalue(&w, stat, 1.0, samples, seed, cancel)?
        }
    };
    TestResult {
        statistic: stat,
        pvalue,
    }
    .checked("conditional KCI test")
}

fn hadamard(a: &Mat<f64>, b: &Mat<f64>) -> Mat<f64> {
    Mat::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)] * b[(i, j)])
}

/// V_k W_k V_k^T over the eigenpairs with eigenvalue > 1e-5 * the largest (reference truncation).
fn truncated_reconstruction(m: &Mat<f64>, what: &str) -> Result<Mat<f64>> {
    let (vals, vecs) = linalg::symmetric_eigen(m.as_ref(), true, what)?;
    let v = vecs.expect("vectors requested");
    let max = vals.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let keep: Vec<usize> = (0..vals.len()).filter(|&k| vals[k] > max * 1e-5).collect();
    let scaled = Mat::from_fn(m.nrows(), keep.len(), |i, c| {
        v[(i, keep[c])] * vals[keep[c]].sqrt()
    });
    Ok(linalg::outer_gram(scaled.as_ref()))
}

/// Kernel precisions (theta_x on x_aug, theta_y, theta_z) for the non-GP conditional rules.
pub(crate) fn conditional_thetas(
    xaug: MatRef<'_, f64>,
    ys: MatRef<'_, f64>,
    zs: MatRef<'_, f64>,
    width: &WidthRule,
    seed: u64,
) -> (f64, f64, f64) {
    let n = zs.nrows();
    match width.resolved() {
        WidthRule::Median => (
            kernel::median_theta(xaug, seed),
            kernel::median_theta(ys, seed),
            kernel::median_theta(zs, seed),
        ),
        WidthRule::Manual(w) => (1.0 / (w * w), 1.0 / (w * w), 1.0 / (w * w)),
        _ => {
            let t = kernel::empirical_theta_kci(n, zs.ncols());
            (t, t, t)
        }
    }
}

/// Conditional test on z-scored x, y and z (z without constant columns, >= 1 column).
pub(crate) fn conditional_zscored(
    xs: MatRef<'_, f64>,
    ys: MatRef<'_, f64>,
    zs: MatRef<'_, f64>,
    opts: &KciOptions,
    cancel: &AtomicBool,
) -> Result<TestResult> {
    let xaug = kernel::hstack_scaled(xs, zs, 0.5);
    let (tx, ty, tz) = conditional_thetas(xaug.as_ref(), ys, zs, &opts.width, opts.seed);
    if let WidthRule::Gp(g) = opts.width.resolved() {
        return gp_conditional(xaug.as_ref(), ys, zs, tx, ty, &g, opts, cancel);
    }
    let (ra, ky) = rayon::join(
        || {
            regression_and_a(
                zs,
                xaug.as_ref(),
                tz,
                tx,
                opts.epsilon,
                opts.exact_reference,
            )
        },
        // The exact path keeps the full target kernel: parity with the reference to round-off.
        || centered_target_kernel(ys, ty, !opts.exact_reference),
    );
    let (r, a) = ra?;
    let b = regressed(&r, &ky, opts.exact_reference);
    drop(r);
    conditional_from_ab(&a, &b, opts, opts.seed, cancel)
}

/// R = eps (K~z + eps I)^-1 and A = R K~x R under fixed kernel precisions. The z side (kernel,
/// centring, factor) and the x side (kernel, centring, jittered factor) are independent rayon
/// tasks; sequential inside, so the values do not depend on the thread count.
pub(crate) fn regression_and_a(
    zs: MatRef<'_, f64>,
    xaug: MatRef<'_, f64>,
    tz: f64,
    tx: f64,
    eps: f64,
    exact: bool,
) -> Result<(RegressionOperator, Mat<f64>)> {
    let (r, kx) = rayon::join(
        || {
            let mut kz = gaussian_kernel(zs, tz);
            center_in_place(&mut kz);
            regression_operator(kz, eps)
        },
        || {
            let mut kx = gaussian_kernel(xaug, tx);
            center_in_place(&mut kx);
            if exact {
                linalg::JitteredFactor::Unfactored(kx)
            } else {
                linalg::jittered_factor(kx)
            }
        },
    );
    let r = r?;
    let a = r.sandwich_from_factor(kx);
    Ok((r, a))
}

/// Largest number of GP targets. The reference uses min(400, n/4); the fit's cost grows
/// linearly with the number of target columns (measured with gp.rs at 400 fit rows, d_z = 6:
/// 0.43 s for 1 column, 3.1 s for 50, 11 s for 300), and the leading eigenvectors carry the
/// kernel: with 20 instead of up to 125 targets the p-value moved by about 0.01 on the
/// measured cases (n = 500, |z| = 3).
const GP_MAX_TARGETS: usize = 20;
/// Rank cap of the pivoted-Cholesky factor whose eigenvectors give the GP targets.
const GP_FACTOR_MAX_RANK: usize = 600;

/// GP regression targets for a centred kernel as the reference: eigenvectors of K~ with
/// eigenvalue > 1e-5 of the largest (top min(400, n/4)), scaled by sqrt(w) * 2 sqrt(n) / sqrt(w_0).
/// Computed from a pivoted-Cholesky factor of the uncentred kernel instead of an n x n
/// eigendecomposition (same leading eigenpairs up to the factor's residual).
pub fn gp_targets(data: MatRef<'_, f64>, theta: f64) -> Result<Mat<f64>> {
    let n = data.nrows();
    let (mut g, _) =
        kernel::pivoted_cholesky_partial(data, theta, 1e-8 * n as f64, GP_FACTOR_MAX_RANK.min(n));
    kernel::center_columns_in_place(&mut g);
    let gram = linalg::matmul(g.transpose(), g.as_ref());
    let (vals, vecs) =
        linalg::symmetric_eigen(gram.as_ref(), true, "the GP target factor Gram matrix")?;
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

/// [z, u] with u the z-scored least-squares index z b, b = argmin |target - c - z b|^2 (see
/// `GpOptions::index_feature`); None when z has one column or the index is constant.
/// `zs` is z-scored (column means 0), so the intercept only shifts the target's mean.
fn with_index_column(
    zs: MatRef<'_, f64>,
    target: faer::ColRef<'_, f64>,
) -> Result<Option<Mat<f64>>> {
    let (n, d) = (zs.nrows(), zs.ncols());
    if d < 2 {
        return Ok(None);
    }
    let mean_t = (0..n).map(|i| target[i]).sum::<f64>() / n as f64;
    let mut gram = linalg::matmul(zs.transpose(), zs);
    let ridge = GP_INDEX_RIDGE * (0..d).map(|k| gram[(k, k)]).sum::<f64>() / d as f64;
    for k in 0..d {
        gram[(k, k)] += ridge.max(1e-300);
    }
    let mut b = Mat::from_fn(d, 1, |k, _| {
        (0..n)
            .map(|i| zs[(i, k)] * (target[i] - mean_t))
            .sum::<f64>()
    });
    linalg::cholesky_in_place(&mut gram, "the z Gram matrix of the GP index fit")?;
    linalg::cholesky_solve_in_place(&gram, &mut b);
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

/// The GP-calibrated conditional test (causal-learn's `use_gp=True` semantics: the learned
/// z-kernels are NOT centred; epsilon_x, epsilon_y are the learned noise variances).
#[allow(clippy::too_many_arguments)]
fn gp_conditional(
    xaug: MatRef<'_, f64>,
    ys: MatRef<'_, f64>,
    zs: MatRef<'_, f64>,
    tx: f64,
    ty: f64,
    gp_opts: &GpOptions,
    opts: &KciOptions,
    cancel: &AtomicBool,
) -> Result<TestResult> {
    let a = gp_regressed(xaug, zs, tx, gp_opts, false, cancel)?.into_full();
    let b = gp_regressed(ys, zs, ty, gp_opts, !opts.exact_reference, cancel)?;
    conditional_from_ab(&a, &b, opts, opts.seed, cancel)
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
    let targets = gp_targets(data, theta)?;
    let z_index = if gp_opts.index_feature {
        with_index_column(zs, targets.col(0))?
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
    let kz = gp::ard_kernel(zs, &hyper);
    const WHAT: &str = "the regularised GP z kernel (Kz + epsilon I)";
    match centered_target_kernel(data, theta, allow_factor) {
        // R Q by two triangular solves: no n x n inverse.
        CenteredKernel::Factor(q) => Ok(Regressed::Factor(
            RegressionOperator::new(kz, eps, WHAT)?.apply(q.as_ref()),
        )),
        CenteredKernel::Full(k) => {
            // The z factor and K's jittered factor are independent rayon tasks.
            let (r, c) = rayon::join(
                || RegressionOperator::new(kz, eps, WHAT),
                || linalg::jittered_factor(k),
            );
            Ok(Regressed::Full(r?.sandwich_from_factor(c)))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The low-rank target factor moves the p-value by far less than the allowed 1e-3.
    #[test]
    fn target_factor_matches_full_kernel() {
        let n = 400;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let z = Mat::from_fn(n, 3, |_, _| rng.random::<f64>() * 4.0 - 2.0);
        let x = Mat::from_fn(n, 1, |r, _| {
            (z[(r, 0)] + z[(r, 1)]).sin() + 0.3 * rng.random::<f64>()
        });
        let y = Mat::from_fn(n, 1, |r, _| {
            z[(r, 2)].tanh() + 0.3 * rng.random::<f64>() + 0.1 * x[(r, 0)]
        });
        let (xs, _) = kernel::zscore(x.as_ref());
        let (ys, _) = kernel::zscore(y.as_ref());
        let (zs, _) = kernel::zscore(z.as_ref());
        let xaug = kernel::hstack_scaled(xs.as_ref(), zs.as_ref(), 0.5);
        let t = kernel::empirical_theta_kci(n, 3);
        let mut kz = gaussian_kernel(zs.as_ref(), t);
        center_in_place(&mut kz);
        let r = regression_operator(kz, 1e-3).unwrap();
        let mut kx = gaussian_kernel(xaug.as_ref(), t);
        center_in_place(&mut kx);
        let a = r.sandwich(kx, false);
        let full = regressed(&r, &centered_target_kernel(ys.as_ref(), t, false), false);
        let fact = regressed(&r, &centered_target_kernel(ys.as_ref(), t, true), false);
        assert!(matches!(full, Regressed::Full(_)) && matches!(fact, Regressed::Factor(_)));
        let o = KciOptions {
            width: WidthRule::Empirical,
            ..KciOptions::default()
        };
        let go = AtomicBool::new(false);
        let pf = conditional_from_ab(&a, &full, &o, 0, &go).unwrap();
        let pl = conditional_from_ab(&a, &fact, &o, 0, &go).unwrap();
        // The full route's Cholesky jitter (1e-12 tr K) moves the statistic by ~1e-8 relative.
        assert!(
            (pf.statistic - pl.statistic).abs() < 1e-7 * pf.statistic.abs(),
            "{pf:?} {pl:?}"
        );
        assert!((pf.pvalue - pl.pvalue).abs() < 1e-6, "{pf:?} {pl:?}");
    }

    #[test]
    fn gp_calibrated_test_runs_and_detects_dependence() {
        let n = 200;
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let z = Mat::from_fn(n, 2, |_, _| rng.random::<f64>() * 4.0 - 2.0);
        let x = Mat::from_fn(n, 1, |r, _| (z[(r, 0)]).sin() + 0.3 * rng.random::<f64>());
        let y_ind = Mat::from_fn(n, 1, |r, _| z[(r, 1)].tanh() + 0.3 * rng.random::<f64>());
        let y_dep = Mat::from_fn(n, 1, |r, _| y_ind[(r, 0)] + 0.8 * x[(r, 0)]);
        let o = KciOptions {
            width: WidthRule::Gp(GpOptions::default()),
            ..KciOptions::default()
        };
        let dep = kci_test(x.as_ref(), y_dep.as_ref(), Some(z.as_ref()), &o).unwrap();
        let ind = kci_test(x.as_ref(), y_ind.as_ref(), Some(z.as_ref()), &o).unwrap();
        assert!(dep.pvalue < 1e-3, "{dep:?}");
        assert!(ind.pvalue > 0.01, "{ind:?}");
        assert_eq!(
            kci_test(x.as_ref(), y_ind.as_ref(), Some(z.as_ref()), &o).unwrap(),
            ind,
            "deterministic"
        );
    }

    #[test]
    fn index_column_is_the_standardised_least_squares_index() {
        let n = 120;
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let z = Mat::from_fn(n, 3, |_, _| rng.random::<f64>() * 2.0 - 1.0);
        let (zs, _) = kernel::zscore(z.as_ref());
        let index: Vec<f64> = (0..n).map(|i| zs[(i, 0)] - 2.0 * zs[(i, 2)]).collect();
        let t = Mat::from_fn(n, 1, |i, _| 3.0 * index[i] + 5.0);
        let za = with_index_column(zs.as_ref(), t.col(0)).unwrap().unwrap();
        assert_eq!(za.ncols(), 4);
        let m = index.iter().sum::<f64>() / n as f64;
        let sd = (index.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n as f64 - 1.0)).sqrt();
        for i in 0..n {
            assert!((za[(i, 3)] - (index[i] - m) / sd).abs() < 1e-6);
            assert_eq!(za[(i, 1)], zs[(i, 1)]);
        }
        // One z column: nothing to add.
        assert!(with_index_column(zs.subcols(0, 1), t.col(0))
            .unwrap()
            .is_none());
    }

    /// x and y depend on a 4-dim z only through s = sum z_k / 2: the ARD GP alone leaves the
    /// same function of s in both residuals and rejects; with the index column it does not.
    #[test]
    fn gp_index_feature_calibrates_a_single_index_null() {
        let n = 300;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let z = Mat::from_fn(n, 4, |_, _| rng.random::<f64>() * 4.0 - 2.0);
        let s: Vec<f64> = (0..n)
            .map(|r| (0..4).map(|k| z[(r, k)]).sum::<f64>() / 2.0)
            .collect();
        let x = Mat::from_fn(n, 1, |r, _| {
            (1.5 * s[r]).sin() + 0.3 * (rng.random::<f64>() - 0.5)
        });
        let y = Mat::from_fn(n, 1, |r, _| {
            2.0 * s[r].tanh() + 0.3 * (rng.random::<f64>() - 0.5)
        });
        let with = |index_feature: bool| KciOptions {
            width: WidthRule::Gp(GpOptions {
                index_feature,
                ..GpOptions::default()
            }),
            ..KciOptions::default()
        };
        let off = kci_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &with(false)).unwrap();
        let on = kci_test(x.as_ref(), y.as_ref(), Some(z.as_ref()), &with(true)).unwrap();
        eprintln!("single-index null: off {off:?} on {on:?}");
        assert!(off.pvalue < 0.01, "{off:?}");
        assert!(on.pvalue > 0.05, "{on:?}");
    }
}
