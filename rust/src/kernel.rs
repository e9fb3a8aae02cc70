//! Pre-processing and Gaussian kernels with the reference semantics (causal-learn 0.1.4.8):
//! z-scoring with ddof = 1, k(a, b) = exp(-theta/2 ||a - b||^2), centring H K H, the width
//! rules and a pivoted-Cholesky low-rank factor.
use crate::error::{check_cancel, FocusError, Result};
use faer::{Mat, MatRef};
use rand::seq::index::sample;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::sync::atomic::AtomicBool;

/// Columns z-scored with the sample standard deviation (ddof = 1). A constant column (all
/// values equal) becomes all zeros (causal-learn's NaN -> 0); its index is returned in the
/// second value. Needs at least 2 rows.
///
/// Scale-safe: squaring deviations overflows above about 1e154 and underflows below about
/// 1e-154 (a column would silently become zeros or NaN). A column whose values, or whose
/// deviations from the mean, fall outside [2^-400, 2^400] is first multiplied by a power of
/// two that brings them near 1. Multiplying by a power of two is exact and commutes with every
/// step (sums, the division by n - 1, sqrt of a factor 4^k), so the z-scores are those of
/// unscaled arithmetic, and data in the ordinary range take the unscaled path bit for bit.
/// For finite input the standard deviation of a non-constant column is then finite and positive.
pub fn zscore(x: MatRef<'_, f64>) -> (Mat<f64>, Vec<usize>) {
    let (n, d) = (x.nrows(), x.ncols());
    let mut out = Mat::<f64>::zeros(n, d);
    let mut constant = Vec::new();
    let mut values = vec![0.0; n];
    let mut deviations = vec![0.0; n];
    for c in 0..d {
        let col = x.col(c);
        let first = col[0];
        if (0..n).all(|r| col[r] == first) {
            constant.push(c);
            continue;
        }
        let (v1, v2) = safe_scale((0..n).map(|r| col[r].abs()).fold(0.0, f64::max));
        values
            .iter_mut()
            .enumerate()
            .for_each(|(r, v)| *v = col[r] * v1 * v2);
        let mean = values.iter().sum::<f64>() / n as f64;
        deviations
            .iter_mut()
            .zip(&values)
            .for_each(|(e, v)| *e = v - mean);
        let (d1, d2) = safe_scale(deviations.iter().map(|e| e.abs()).fold(0.0, f64::max));
        if (d1, d2) != (1.0, 1.0) {
            deviations.iter_mut().for_each(|e| *e = *e * d1 * d2);
        }
        let var = deviations.iter().map(|e| e.powi(2)).sum::<f64>() / (n as f64 - 1.0);
        let sd = var.sqrt();
        for (r, e) in deviations.iter().enumerate() {
            out[(r, c)] = e / sd;
        }
    }
    (out, constant)
}

/// Magnitudes whose squares (times a row count) stay normal floats: no scaling needed inside.
const SAFE_MAGNITUDE: (f64, f64) = (
    f64::from_bits(0x26F0_0000_0000_0000),
    f64::from_bits(0x58F0_0000_0000_0000),
);

/// (1, 1) for a largest magnitude inside [2^-400, 2^400], else two powers of two whose product
/// brings it into [1, 2) (0 stays unscaled). Two factors, applied one after the other, because
/// the product alone (up to 2^1074 for a subnormal) is not always representable.
fn safe_scale(max_abs: f64) -> (f64, f64) {
    if max_abs == 0.0 || (SAFE_MAGNITUDE.0..=SAFE_MAGNITUDE.1).contains(&max_abs) {
        return (1.0, 1.0);
    }
    // Subnormals have no exponent to read: lift them into the normal range first (exactly).
    let (lifted, extra) = if max_abs < f64::MIN_POSITIVE {
        (max_abs * 2f64.powi(64), 64)
    } else {
        (max_abs, 0)
    };
    let exponent = ((lifted.to_bits() >> 52) & 0x7ff) as i32 - 1023 - extra;
    let half = -exponent / 2;
    (2f64.powi(half), 2f64.powi(-exponent - half))
}

/// z-scored columns of a conditioning set with its constant columns dropped: a constant z
/// column carries no information to condition on.
pub fn zscore_without_constant(z: MatRef<'_, f64>) -> Mat<f64> {
    let (zs, constant) = zscore(z);
    let keep: Vec<usize> = (0..z.ncols()).filter(|c| !constant.contains(c)).collect();
    select_columns(zs.as_ref(), &keep)
}

/// The columns of `x` listed in `cols`, as a new matrix.
pub fn select_columns(x: MatRef<'_, f64>, cols: &[usize]) -> Mat<f64> {
    Mat::from_fn(x.nrows(), cols.len(), |r, c| x[(r, cols[c])])
}

/// `[a, scale * b]` side by side.
pub fn hstack_scaled(a: MatRef<'_, f64>, b: MatRef<'_, f64>, scale: f64) -> Mat<f64> {
    let da = a.ncols();
    Mat::from_fn(a.nrows(), da + b.ncols(), |r, c| {
        if c < da {
            a[(r, c)]
        } else {
            scale * b[(r, c - da)]
        }
    })
}

/// Squared Euclidean distance between rows `a` and `b` of `x`, by explicit differences
/// (as scipy's pdist: no cancellation from the norm expansion).
#[inline]
fn sq_dist(x: MatRef<'_, f64>, a: usize, b: usize) -> f64 {
    (0..x.ncols())
        .map(|c| (x[(a, c)] - x[(b, c)]).powi(2))
        .sum()
}

/// Gaussian kernel matrix `exp(-theta/2 ||x_a - x_b||^2)` (n x n, symmetric, unit diagonal).
pub fn gaussian_kernel(x: MatRef<'_, f64>, theta: f64) -> Mat<f64> {
    crate::error::uninterruptible(|cancel| gaussian_kernel_cancellable(x, theta, cancel))
}

/// [`gaussian_kernel`] that stops with [`FocusError::Interrupted`] soon after `cancel` is set:
/// it is polled before every column of the lower triangle (n d multiply-adds and n exps each),
/// so a kernel on thousands of rows or columns does not run to its end after Ctrl-C.
pub fn gaussian_kernel_cancellable(
    x: MatRef<'_, f64>,
    theta: f64,
    cancel: &AtomicBool,
) -> Result<Mat<f64>> {
    let n = x.nrows();
    let d = x.ncols();
    // Row-major copy: the inner distance loop then reads contiguous memory.
    let rows: Vec<f64> = (0..n)
        .flat_map(|r| (0..d).map(move |c| (r, c)))
        .map(|(r, c)| x[(r, c)])
        .collect();
    let mut k = Mat::<f64>::zeros(n, n);
    let half = -0.5 * theta;
    crate::linalg::clear_upper_vector_state();
    for b in 0..n {
        check_cancel(cancel)?;
        let rb = &rows[b * d..(b + 1) * d];
        let col = k.col_as_slice_mut(b);
        col[b] = 1.0;
        for a in (b + 1)..n {
            let ra = &rows[a * d..(a + 1) * d];
            let s: f64 = ra.iter().zip(rb).map(|(u, v)| (u - v) * (u - v)).sum();
            col[a] = (half * s).exp();
        }
    }
    crate::linalg::mirror_lower(&mut k);
    Ok(k)
}

/// H K H in place (K symmetric): K - row means - column means + grand mean.
pub fn center_in_place(k: &mut Mat<f64>) {
    let n = k.nrows();
    let means: Vec<f64> = (0..n)
        .map(|j| k.col_as_slice(j).iter().sum::<f64>() / n as f64)
        .collect();
    let grand = means.iter().sum::<f64>() / n as f64;
    for j in 0..n {
        let mj = means[j];
        let col = k.col_as_slice_mut(j);
        for (i, v) in col.iter_mut().enumerate() {
            *v += grand - means[i] - mj;
        }
    }
}

/// Centres the columns of a factor G in place, so that (H G)(H G)^T = H G G^T H.
pub fn center_columns_in_place(g: &mut Mat<f64>) {
    for c in 0..g.ncols() {
        let col = g.col_as_slice_mut(c);
        let m = col.iter().sum::<f64>() / col.len() as f64;
        col.iter_mut().for_each(|v| *v -= m);
    }
}

/// Reference `empirical` precision of the unconditional test for a d-column variable:
/// w = 0.8 (n < 200), 0.5 (n < 1200), else 0.3; theta = d / w^2.
pub fn empirical_theta_hsic(n: usize, d: usize) -> f64 {
    let w: f64 = if n < 200 {
        0.8
    } else if n < 1200 {
        0.5
    } else {
        0.3
    };
    d as f64 / (w * w)
}

/// Reference `empirical` precision of the conditional test (all three kernels):
/// w = 1.2 (n < 200), 0.7 (n < 1200), else 0.4; theta = 1 / (w^2 d_z).
pub fn empirical_theta_kci(n: usize, d_z: usize) -> f64 {
    let w: f64 = if n < 200 {
        1.2
    } else if n < 1200 {
        0.7
    } else {
        0.4
    };
    1.0 / (w * w * d_z as f64)
}

/// Reference `median` precision: md = median of the non-zero pairwise distances of the rows of
/// `x` (a seeded subsample of 1000 rows when n > 1000), theta = 1 / (2 md^2). All rows equal
/// (no non-zero distance): theta = 1 (the kernel is constant anyway).
pub fn median_theta(x: MatRef<'_, f64>, seed: u64) -> f64 {
    crate::error::uninterruptible(|cancel| median_theta_cancellable(x, seed, cancel))
}

/// [`median_theta`] polling `cancel` before every row's distances (up to 1000 rows against
/// the rest, d subtractions each: wide data make the pairs the slow part).
pub fn median_theta_cancellable(x: MatRef<'_, f64>, seed: u64, cancel: &AtomicBool) -> Result<f64> {
    let n = x.nrows();
    let idx: Vec<usize> = if n > 1000 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut v = sample(&mut rng, n, 1000).into_vec();
        v.sort_unstable();
        v
    } else {
        (0..n).collect()
    };
    let mut dists = Vec::with_capacity(idx.len() * idx.len() / 2);
    for (p, &a) in idx.iter().enumerate() {
        check_cancel(cancel)?;
        for &b in &idx[p + 1..] {
            let d = sq_dist(x, a, b).sqrt();
            if d > 0.0 {
                dists.push(d);
            }
        }
    }
    if dists.is_empty() {
        return Ok(1.0);
    }
    // numpy's median over the full symmetric matrix counts every pair twice: same median.
    dists.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let m = dists.len();
    let md = if m % 2 == 1 {
        dists[m / 2]
    } else {
        0.5 * (dists[m / 2 - 1] + dists[m / 2])
    };
    Ok(1.0 / (2.0 * md * md))
}

/// [`median_theta`] of data as given (not z-scored), safe at any magnitude: data whose largest
/// magnitude is outside [2^-400, 2^400] are first multiplied by a power of two (exact), the
/// precision scaled back after; ordinary data take [`median_theta`] bit for bit. A precision
/// that the units push beyond f64 (data near 1e-160 or 1e160) comes back as inf or 0, the width
/// rule's own answer there.
pub fn median_theta_as_given(x: MatRef<'_, f64>, seed: u64) -> f64 {
    crate::error::uninterruptible(|cancel| median_theta_as_given_cancellable(x, seed, cancel))
}

/// [`median_theta_as_given`] polling `cancel` as [`median_theta_cancellable`] does.
pub fn median_theta_as_given_cancellable(
    x: MatRef<'_, f64>,
    seed: u64,
    cancel: &AtomicBool,
) -> Result<f64> {
    let max_abs = (0..x.ncols())
        .flat_map(|c| (0..x.nrows()).map(move |r| x[(r, c)].abs()))
        .fold(0.0, f64::max);
    let (s1, s2) = safe_scale(max_abs);
    if (s1, s2) == (1.0, 1.0) {
        return median_theta_cancellable(x, seed, cancel);
    }
    let scaled = Mat::from_fn(x.nrows(), x.ncols(), |r, c| x[(r, c)] * s1 * s2);
    // theta scales as 1 / distance^2: distances of the scaled data are s1 s2 times larger.
    Ok(median_theta_cancellable(scaled.as_ref(), seed, cancel)? * s1 * s1 * s2 * s2)
}

/// Pivoted Cholesky factor G (n x r) of the Gaussian kernel of `x` with precision `theta`,
/// K ~= G G^T, stopping when the trace of the residual is <= `tol` (absolute) or at
/// `max_rank` columns. Returns None when `max_rank` is reached before `tol`.
pub fn pivoted_cholesky_gaussian(
    x: MatRef<'_, f64>,
    theta: f64,
    tol: f64,
    max_rank: usize,
) -> Option<Mat<f64>> {
    let (g, converged) = pivoted_cholesky_partial(x, theta, tol, max_rank);
    converged.then_some(g)
}

/// [`pivoted_cholesky_gaussian`] polling `cancel` before every column of the factor.
pub fn pivoted_cholesky_gaussian_cancellable(
    x: MatRef<'_, f64>,
    theta: f64,
    tol: f64,
    max_rank: usize,
    cancel: &AtomicBool,
) -> Result<Option<Mat<f64>>> {
    let (g, converged) = pivoted_cholesky_partial_cancellable(x, theta, tol, max_rank, cancel)?;
    Ok(converged.then_some(g))
}

/// As [`pivoted_cholesky_gaussian`] but always returns the factor built so far, with a flag
/// saying whether `tol` was reached.
pub fn pivoted_cholesky_partial(
    x: MatRef<'_, f64>,
    theta: f64,
    tol: f64,
    max_rank: usize,
) -> (Mat<f64>, bool) {
    crate::error::uninterruptible(|cancel| {
        pivoted_cholesky_partial_cancellable(x, theta, tol, max_rank, cancel)
    })
}

/// [`pivoted_cholesky_partial`] polling `cancel` before every column of the factor (n (d +
/// rank) multiply-adds and n exps each: the 600 columns of a GP target factor on 10,000 rows
/// take seconds in all).
pub fn pivoted_cholesky_partial_cancellable(
    x: MatRef<'_, f64>,
    theta: f64,
    tol: f64,
    max_rank: usize,
    cancel: &AtomicBool,
) -> Result<(Mat<f64>, bool)> {
    let n = x.nrows();
    let mut diag = vec![1.0f64; n];
    let mut cols: Vec<Vec<f64>> = Vec::new();
    let half = -0.5 * theta;
    crate::linalg::clear_upper_vector_state();
    loop {
        let residual: f64 = diag.iter().sum();
        if residual <= tol {
            break;
        }
        if cols.len() >= max_rank.min(n) {
            return Ok((columns_to_mat(n, cols), false));
        }
        check_cancel(cancel)?;
        let (p, &dp) = diag
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.partial_cmp(b.1).unwrap())
            .expect("n > 0");
        if dp <= 0.0 {
            break;
        }
        let mut g: Vec<f64> = (0..n).map(|a| (half * sq_dist(x, a, p)).exp()).collect();
        for c in &cols {
            let cp = c[p];
            for (ga, ca) in g.iter_mut().zip(c) {
                *ga -= ca * cp;
            }
        }
        let s = dp.sqrt();
        g.iter_mut().for_each(|v| *v /= s);
        for (dv, gv) in diag.iter_mut().zip(&g) {
            *dv = (*dv - gv * gv).max(0.0);
        }
        diag[p] = 0.0;
        cols.push(g);
    }
    Ok((columns_to_mat(n, cols), true))
}

/// The n x r matrix of `cols` (each n long), each column freed once copied, so that the factor
/// is never held twice in full.
fn columns_to_mat(n: usize, cols: Vec<Vec<f64>>) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(n, cols.len());
    for (c, col) in cols.into_iter().enumerate() {
        out.col_as_slice_mut(c).copy_from_slice(&col);
    }
    out
}

/// The data checks every test makes before any work: x, y (and z) have the same number of
/// rows and only finite values; the error names the array (and the row and column).
pub fn check_test_data(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    z: Option<MatRef<'_, f64>>,
) -> Result<()> {
    let n = x.nrows();
    for (other, name) in [(Some(y), "y"), (z, "z")] {
        if let Some(other) = other.filter(|o| o.nrows() != n) {
            return Err(FocusError::InvalidInput(format!(
                "x has {n} rows but {name} has {} rows",
                other.nrows()
            )));
        }
    }
    check_finite(x, "x")?;
    check_finite(y, "y")?;
    if let Some(z) = z {
        check_finite(z, "z")?;
    }
    Ok(())
}

/// Checks that every entry of `x` is finite; the error names the array, row and column.
pub fn check_finite(x: MatRef<'_, f64>, name: &str) -> Result<()> {
    for c in 0..x.ncols() {
        for r in 0..x.nrows() {
            let v = x[(r, c)];
            if !v.is_finite() {
                return Err(FocusError::InvalidInput(format!(
                    "{name} has a non-finite value ({v}) at row {r}, column {c}"
                )));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zscore_and_constant_columns() {
        let x = Mat::from_fn(4, 2, |r, c| if c == 0 { r as f64 } else { 3.0 });
        let (z, constant) = zscore(x.as_ref());
        assert_eq!(constant, vec![1]);
        // 0,1,2,3: mean 1.5, sd (ddof=1) = sqrt(5/3).
        let sd = (5.0f64 / 3.0).sqrt();
        assert!((z[(0, 0)] + 1.5 / sd).abs() < 1e-15);
        assert!((0..4).all(|r| z[(r, 1)] == 0.0));
    }

    /// Squaring deviations overflows above ~1e154 and underflows below ~1e-154: scaled copies
    /// of a column (huge, tiny, subnormal) give its z-scores, and ordinary data are untouched.
    #[test]
    fn zscore_is_scale_safe() {
        let n = 50;
        let x = Mat::from_fn(n, 1, |r, _| ((r * 7) % 13) as f64 - 4.5 + 0.01 * r as f64);
        let (want, _) = zscore(x.as_ref());
        for scale in [1e200, 1e300, 1e-200, 1e-300, 1e-310, 1e-320, 2f64.powi(600)] {
            let scaled = Mat::from_fn(n, 1, |r, _| x[(r, 0)] * scale);
            let (got, constant) = zscore(scaled.as_ref());
            assert!(constant.is_empty(), "scale {scale}");
            // 1e-320 keeps only about 10 significant bits.
            let tol = if scale < 1e-315 {
                1e-2
            } else if scale < 1e-300 {
                1e-11
            } else {
                1e-13
            };
            for r in 0..n {
                assert!(
                    (got[(r, 0)] - want[(r, 0)]).abs() < tol,
                    "scale {scale}, row {r}: {} vs {}",
                    got[(r, 0)],
                    want[(r, 0)]
                );
            }
        }
        // A power of two in the ordinary range: exactly the same bits.
        let doubled = Mat::from_fn(n, 1, |r, _| x[(r, 0)] * 2f64.powi(300));
        assert_eq!(zscore(doubled.as_ref()).0, want);
        // A large offset with a tiny spread: deviations scaled, not the values.
        let offset = Mat::from_fn(n, 1, |r, _| 1.0 + x[(r, 0)] * 1e-140);
        let (got, _) = zscore(offset.as_ref());
        assert!((0..n).all(|r| got[(r, 0)].is_finite()));
    }

    #[test]
    fn kernel_values_and_centring() {
        let x = Mat::from_fn(3, 1, |r, _| r as f64);
        let k = gaussian_kernel(x.as_ref(), 2.0);
        assert!((k[(0, 1)] - (-1.0f64).exp()).abs() < 1e-15);
        assert!((k[(2, 0)] - (-4.0f64).exp()).abs() < 1e-15);
        let mut kc = k.clone();
        center_in_place(&mut kc);
        for j in 0..3 {
            assert!(kc.col_as_slice(j).iter().sum::<f64>().abs() < 1e-14);
        }
    }

    /// The kernel build and the median width stop with Interrupted once the flag is set
    /// (before, or 20 ms into a build that takes far longer), and give the same values
    /// through both entry points otherwise.
    #[test]
    fn kernel_builds_stop_once_cancelled() {
        let (n, d) = (2000, 500);
        let x = Mat::from_fn(n, d, |r, c| ((r * 7 + c * 13) % 101) as f64 / 50.0 - 1.0);
        let set = AtomicBool::new(true);
        assert!(matches!(
            gaussian_kernel_cancellable(x.as_ref(), 0.01, &set),
            Err(FocusError::Interrupted)
        ));
        assert!(matches!(
            median_theta_cancellable(x.as_ref(), 0, &set),
            Err(FocusError::Interrupted)
        ));
        assert!(matches!(
            median_theta_as_given_cancellable(x.as_ref(), 0, &set),
            Err(FocusError::Interrupted)
        ));
        let go = AtomicBool::new(false);
        let small = x.as_ref().subrows(0, 50);
        let k = gaussian_kernel_cancellable(small, 0.01, &go).unwrap();
        assert_eq!(k, gaussian_kernel(small, 0.01));
        assert_eq!(
            median_theta_cancellable(small, 3, &go).unwrap(),
            median_theta(small, 3)
        );
        // n^2 d / 2 = 1e9 multiply-adds: well over 20 ms on any machine.
        let (outcome, waited) = crate::linalg::run_cancelled_after_20_ms(|cancel| {
            gaussian_kernel_cancellable(x.as_ref(), 0.01, cancel)
        });
        assert!(matches!(outcome, Err(FocusError::Interrupted)));
        let t = std::time::Instant::now();
        gaussian_kernel(x.as_ref(), 0.01);
        let whole = t.elapsed();
        assert!(
            waited < whole / 2,
            "stopped after {waited:?}; the whole build takes {whole:?}"
        );
    }

    #[test]
    fn width_rules_match_reference_values() {
        assert!((empirical_theta_hsic(150, 2) - 2.0 / 0.64).abs() < 1e-12);
        assert!((empirical_theta_hsic(500, 1) - 4.0).abs() < 1e-12);
        assert!((empirical_theta_hsic(1500, 1) - 1.0 / 0.09).abs() < 1e-12);
        assert!((empirical_theta_kci(150, 2) - 1.0 / (1.44 * 2.0)).abs() < 1e-15);
        assert!((empirical_theta_kci(800, 3) - 1.0 / (0.49 * 3.0)).abs() < 1e-15);
        assert!((empirical_theta_kci(2000, 6) - 1.0 / (0.16 * 6.0)).abs() < 1e-15);
        // Distances among 0, 1, 3: 1, 2, 3 -> median 2 -> theta = 1/8.
        let x = Mat::from_fn(3, 1, |r, _| [0.0, 1.0, 3.0][r]);
        assert_eq!(median_theta(x.as_ref(), 0), 1.0 / 8.0);
    }

    #[test]
    fn pivoted_cholesky_reconstructs_kernel() {
        let x = Mat::from_fn(200, 1, |r, _| ((r * 37) % 101) as f64 / 25.0 - 2.0);
        let g = pivoted_cholesky_gaussian(x.as_ref(), 1.0, 1e-10, 200).unwrap();
        assert!(g.ncols() < 60, "rank {}", g.ncols());
        let k = gaussian_kernel(x.as_ref(), 1.0);
        let rec = crate::linalg::matmul(g.as_ref(), g.transpose());
        let err = (0..200)
            .flat_map(|i| (0..200).map(move |j| (i, j)))
            .map(|(i, j)| (k[(i, j)] - rec[(i, j)]).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-9, "max error {err}");
        assert!(pivoted_cholesky_gaussian(x.as_ref(), 1.0, 1e-10, 3).is_none());
    }
}
