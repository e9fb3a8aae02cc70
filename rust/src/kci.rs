//! Kernel (conditional) independence tests with the reference semantics
//! (causal-learn 0.1.4.8's `KCI_UInd` / `KCI_CInd`), plus the GP-calibrated conditional test.
//!
//! Constant columns (a defined result instead of the reference's NaN):
//! - every column of x constant, or every column of y constant: statistic 0, p-value 1
//!   (a constant is independent of everything);
//! - a constant column among several of x or y: z-scored to zeros, as the reference
//!   (it then contributes nothing to the kernel);
//! - constant columns of z: kept as zero columns under the empirical rule, as the reference
//!   (they count in its d_z; a z of constant columns only gives the conditional test with
//!   R = I up to epsilon), dropped under the other rules (when every column of z is constant
//!   the test is then the unconditional one); see [`WidthRule::keeps_constant_z_columns`].
use crate::conditioner::{regressed_owned, Conditioner, Regressed};
use crate::error::{FocusError, Result};
use crate::kernel::{self, center_in_place, gaussian_kernel_cancellable};
use crate::linalg::{self, fused_pair_sums};
use crate::null::{gamma_pvalue, spectral_pvalue, truncate_spectrum};
use crate::options::{KciOptions, NullDistribution, TestResult, WidthRule, MIN_ROWS};
use faer::{Mat, MatRef};
use std::borrow::Cow;
use std::sync::atomic::AtomicBool;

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

/// [`kci_test`] that returns [`FocusError::Interrupted`] soon after `cancel` is set: polled
/// between the panels of the Cholesky factorisations, the blocks of the R K R products, the
/// columns of the kernel builds, median widths and factor sums, the spectral null's draws and
/// the GP optimiser's steps; the eigendecompositions and the exact route's explicit products
/// run on a detached thread that is left to finish on its own (see
/// [`linalg::run_interruptible`]), as do the GP targets' and the index fit's Gram matrices and
/// the targets' eigendecomposition. The pivoted-Cholesky factors (of the target kernel, rank <=
/// 200, and of the GP targets, rank <= 600) poll before every column; the solves R Q with the
/// target factor run through [`linalg::run_interruptible`].
pub fn kci_test_cancellable(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    z: Option<MatRef<'_, f64>>,
    opts: &KciOptions,
    cancel: &AtomicBool,
) -> Result<TestResult> {
    opts.validate()?;
    let n = x.nrows();
    kernel::check_test_data(x, y, z)?;
    check_columns_and_rows(x, y)?;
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
    let zs = z.map(|z| match opts.width.keeps_constant_z_columns() {
        true => kernel::zscore(z).0,
        false => kernel::zscore_without_constant(z),
    });
    match zs {
        Some(zs) if zs.ncols() > 0 => {
            conditional_zscored(xs.as_ref(), ys.as_ref(), zs.as_ref(), opts, cancel)
        }
        _ => {
            let standardised = Standardised {
                xs: xs.as_ref(),
                ys: ys.as_ref(),
                x,
                y,
            };
            unconditional_zscored(&standardised, opts, cancel)
        }
    }
}

/// Live n x n matrices of one test (or one sweep worker's test) on the fast path.
pub const FAST_PATH_MATRICES: usize = 6;
/// Live n x n matrices on the exact-reference path: A, B, their eigen-reconstructions, and the
/// copy, eigenvectors and scratch of the decomposition under way (R is shared with the
/// detached products, not copied). Measured: a peak of 9.0 to 9.8 matrices at n = 1500 over
/// repeated runs (the allocator keeps some freed matrices resident), so 10 bounds it.
pub const EXACT_PATH_MATRICES: usize = 10;
/// Memory of one test that does not grow with its arrays: the worker and detached threads'
/// stacks and allocator arenas (which keep some freed blocks resident) and the small buffers.
/// Measured above the counted arrays: 3 to 5 MiB on GP tests of 8 to 1500 rows, up to 21 MiB
/// on the exact-reference route at 1200 rows.
pub const TEST_OVERHEAD_BYTES: u64 = 32 << 20;

/// Peak bytes of one test on n rows with `d_z` conditioning columns: its live n x n matrices
/// ([`FAST_PATH_MATRICES`] or [`EXACT_PATH_MATRICES`]), [`TEST_OVERHEAD_BYTES`] and, under the
/// GP rule, what the GP regression adds (see [`crate::conditioner::gp_regression_bytes`]: the
/// d_z x d_z Gram matrix of the index fit, the fit's pairwise arrays, the target factor).
pub fn test_bytes(n: usize, d_z: usize, opts: &KciOptions) -> u64 {
    let n_mats = if opts.exact_reference {
        EXACT_PATH_MATRICES
    } else {
        FAST_PATH_MATRICES
    };
    let matrices = crate::resources::bytes_for(n, n_mats, 1).saturating_add(TEST_OVERHEAD_BYTES);
    match opts.width.resolved() {
        WidthRule::Gp(g) if d_z > 0 => {
            matrices.saturating_add(crate::conditioner::gp_regression_bytes(n, d_z, &g))
        }
        _ => matrices,
    }
}

/// x and y need a column each and the test at least [`MIN_ROWS`] rows.
fn check_columns_and_rows(x: MatRef<'_, f64>, y: MatRef<'_, f64>) -> Result<()> {
    let n = x.nrows();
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

/// x and y of an unconditional test: z-scored (the kernels' data) and as given (the data of
/// the reference's median width, on the exact-reference path).
pub(crate) struct Standardised<'a> {
    pub(crate) xs: MatRef<'a, f64>,
    pub(crate) ys: MatRef<'a, f64>,
    pub(crate) x: MatRef<'a, f64>,
    pub(crate) y: MatRef<'a, f64>,
}

/// Unconditional test (HSIC) on z-scored x, y.
pub(crate) fn unconditional_zscored(
    data: &Standardised<'_>,
    opts: &KciOptions,
    cancel: &AtomicBool,
) -> Result<TestResult> {
    let (xs, ys) = (data.xs, data.ys);
    let n = xs.nrows();
    let (tx, ty) = match opts.width.resolved() {
        WidthRule::Empirical | WidthRule::Gp(_) | WidthRule::Auto => (
            kernel::empirical_theta_hsic(n, xs.ncols()),
            kernel::empirical_theta_hsic(n, ys.ncols()),
        ),
        // The reference takes this median before z-scoring, so its width follows the data's
        // units (a 1e10 scale makes the kernel constant and p = 1): reproduced on the
        // exact-reference path only, the default stays scale-free.
        WidthRule::Median if opts.exact_reference => (
            kernel::median_theta_as_given_cancellable(data.x, opts.seed, cancel)?,
            kernel::median_theta_as_given_cancellable(data.y, opts.seed, cancel)?,
        ),
        WidthRule::Median => (
            kernel::median_theta_cancellable(xs, opts.seed, cancel)?,
            kernel::median_theta_cancellable(ys, opts.seed, cancel)?,
        ),
        WidthRule::Manual(w) => (1.0 / (w * w), 1.0 / (w * w)),
    };
    let mut kx = gaussian_kernel_cancellable(xs, tx, cancel)?;
    center_in_place(&mut kx);
    let mut ky = gaussian_kernel_cancellable(ys, ty, cancel)?;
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
            let (ex, _) =
                linalg::symmetric_eigen_cancellable(kx, false, "centred kernel of x", cancel)?;
            let (ey, _) =
                linalg::symmetric_eigen_cancellable(ky, false, "centred kernel of y", cancel)?;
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
        Regressed::Factor(p) => linalg::fused_factor_sums_cancellable(a, p, cancel)?,
    };
    if !opts.exact_reference {
        let pvalue = match opts.null {
            NullDistribution::Gamma => gamma_pvalue(stat, mean_fast, 2.0 * var_half),
            NullDistribution::Spectral { samples } => {
                let ab = hadamard(a, full_cancellable(b, cancel)?.as_ref());
                let (eig, _) = linalg::symmetric_eigen_cancellable(ab, false, "A o B", cancel)?;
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
    // The decompositions own their input (see `linalg::symmetric_eigen_cancellable`): A and B
    // stay the caller's, so each is copied in turn.
    let ak = truncated_reconstruction(a.clone(), "A = R Kx R", cancel)?;
    let bk = truncated_reconstruction(
        full_cancellable(b, cancel)?.into_owned(),
        "B = R Ky R",
        cancel,
    )?;
    let (_, mean, var_half) = fused_pair_sums(&ak, &bk);
    let pvalue = match opts.null {
        NullDistribution::Gamma => gamma_pvalue(stat, mean, 2.0 * var_half),
        NullDistribution::Spectral { samples } => {
            let ab = hadamard(&ak, &bk);
            // The decomposition copies its input: free the reconstructions before it.
            drop((ak, bk));
            let (eig, _) = linalg::symmetric_eigen_cancellable(ab, false, "A_k o B_k", cancel)?;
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

/// B in full: borrowed, or formed from its factor P as P P^T (polling `cancel`).
fn full_cancellable<'b>(b: &'b Regressed, cancel: &AtomicBool) -> Result<Cow<'b, Mat<f64>>> {
    Ok(match b {
        Regressed::Full(m) => Cow::Borrowed(m),
        Regressed::Factor(p) => Cow::Owned(linalg::outer_gram_cancellable(p.clone(), cancel)?),
    })
}

fn hadamard(a: &Mat<f64>, b: &Mat<f64>) -> Mat<f64> {
    Mat::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)] * b[(i, j)])
}

/// V_k W_k V_k^T over the eigenpairs with eigenvalue > 1e-5 * the largest (reference truncation).
fn truncated_reconstruction(m: Mat<f64>, what: &str, cancel: &AtomicBool) -> Result<Mat<f64>> {
    let n = m.nrows();
    let (vals, vecs) = linalg::symmetric_eigen_cancellable(m, true, what, cancel)?;
    let v = vecs.expect("vectors requested");
    let max = vals.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let keep: Vec<usize> = (0..vals.len()).filter(|&k| vals[k] > max * 1e-5).collect();
    let scaled = Mat::from_fn(n, keep.len(), |i, c| v[(i, keep[c])] * vals[keep[c]].sqrt());
    drop(v);
    linalg::outer_gram_cancellable(scaled, cancel)
}

/// Conditional test on z-scored x, y and z (z without constant columns, >= 1 column).
pub(crate) fn conditional_zscored(
    xs: MatRef<'_, f64>,
    ys: MatRef<'_, f64>,
    zs: MatRef<'_, f64>,
    opts: &KciOptions,
    cancel: &AtomicBool,
) -> Result<TestResult> {
    let conditioner = Conditioner::new(zs, opts, opts.seed);
    let (input, b) = if matches!(opts.width.resolved(), WidthRule::Gp(_)) {
        let input = conditioner.regress_input(xs, cancel)?;
        let b = conditioner.regress_target(Some(&input), ys, cancel)?;
        (input, b)
    } else {
        // The target kernel is built beside R and A (independent rayon tasks).
        let (input, ky) = rayon::join(
            || conditioner.regress_input(xs, cancel),
            || conditioner.target_kernel_cancellable(ys, cancel),
        );
        let (input, ky) = (input?, ky?);
        // One test: the target kernel is this test's alone, so it is consumed, not copied.
        let b = match input.shared_regression() {
            Some(r) => regressed_owned(r, ky, opts.exact_reference, cancel)?,
            None => conditioner.regress_target(Some(&input), ys, cancel)?,
        };
        (input, b)
    };
    // R is freed before the null's eigendecompositions (one n x n matrix less at the peak).
    conditional_from_ab(&input.into_a(), &b, opts, opts.seed, cancel)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conditioner::{centered_target_kernel, regressed, regression_operator};
    use crate::gp::GpOptions;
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
        let mut kz = kernel::gaussian_kernel(zs.as_ref(), t);
        center_in_place(&mut kz);
        let r = regression_operator(kz, 1e-3, &AtomicBool::new(false)).unwrap();
        let mut kx = kernel::gaussian_kernel(xaug.as_ref(), t);
        center_in_place(&mut kx);
        let a = r.sandwich(kx, false);
        let go = AtomicBool::new(false);
        let full = regressed(
            &r,
            &centered_target_kernel(ys.as_ref(), t, false),
            false,
            &go,
        )
        .unwrap();
        let fact = regressed(
            &r,
            &centered_target_kernel(ys.as_ref(), t, true),
            false,
            &go,
        )
        .unwrap();
        assert!(matches!(full, Regressed::Full(_)) && matches!(fact, Regressed::Factor(_)));
        let o = KciOptions {
            width: WidthRule::Empirical,
            ..KciOptions::default()
        };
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
    fn the_exact_path_counts_ten_matrices_and_the_fast_path_six() {
        let exact = KciOptions {
            width: WidthRule::Empirical,
            exact_reference: true,
            ..KciOptions::default()
        };
        let fast = KciOptions {
            exact_reference: false,
            ..exact.clone()
        };
        let per_matrix = 1000 * 1000 * 8;
        assert_eq!(
            test_bytes(1000, 3, &exact),
            10 * per_matrix + TEST_OVERHEAD_BYTES
        );
        assert_eq!(
            test_bytes(1000, 3, &fast),
            6 * per_matrix + TEST_OVERHEAD_BYTES
        );
    }

    /// The index fit's z^T z is d_z x d_z: on 5 rows and 10,000 columns it is the test's
    /// largest matrix by far (800 MB), and the guard counts it.
    #[test]
    fn the_gp_guard_counts_the_index_gram_of_a_wide_z() {
        let gp = |index_feature| KciOptions {
            width: WidthRule::Gp(GpOptions {
                index_feature,
                ..GpOptions::default()
            }),
            ..KciOptions::default()
        };
        let gram = 10_000u64 * 10_000 * 8;
        assert!(test_bytes(5, 10_000, &gp(true)) >= gram);
        // Without the index the z copies and the pairwise arrays remain (a few MB).
        assert!(test_bytes(5, 10_000, &gp(false)) < TEST_OVERHEAD_BYTES + gram / 100);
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
