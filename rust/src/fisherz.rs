//! Fisher-z partial-correlation test (linear; the paper's FOCUS(-KCI) ablation), with the
//! semantics of causal-learn's `fisherz`: r from the pseudo-inverse of the correlation matrix
//! of [x, y, z], statistic sqrt(n - |z| - 3) |atanh r|, two-sided normal p-value (computed with
//! erfc, so it does not underflow to 0 early).
//! Constant x or y: statistic 0, p = 1. Constant z columns are dropped.
use crate::error::{FocusError, Result};
use crate::kernel;
use crate::linalg;
use crate::options::TestResult;
use faer::{Mat, MatRef};

/// Partial-correlation test of the single columns x and y given the columns of z (may be
/// None or have zero columns).
pub fn fisher_z_test(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    z: Option<MatRef<'_, f64>>,
) -> Result<TestResult> {
    let n = x.nrows();
    if x.ncols() != 1 || y.ncols() != 1 {
        return Err(FocusError::InvalidInput(format!(
            "fisher-z needs one column in x and in y, got {} and {}",
            x.ncols(),
            y.ncols()
        )));
    }
    kernel::check_test_data(x, y, z)?;
    let (xs, xc) = kernel::zscore(x);
    let (ys, yc) = kernel::zscore(y);
    if !xc.is_empty() || !yc.is_empty() {
        return Ok(TestResult::INDEPENDENT);
    }
    let zs = match z {
        Some(z) => kernel::zscore_without_constant(z),
        None => Mat::zeros(n, 0),
    };
    fisher_z_zscored(xs.col(0).as_mat(), ys.col(0).as_mat(), zs.as_ref())
}

/// Fisher-z on z-scored, non-constant columns (z may have zero columns).
pub(crate) fn fisher_z_zscored(
    xs: MatRef<'_, f64>,
    ys: MatRef<'_, f64>,
    zs: MatRef<'_, f64>,
) -> Result<TestResult> {
    let n = xs.nrows();
    let dz = zs.ncols();
    let dof = n as f64 - dz as f64 - 3.0;
    if dof <= 0.0 {
        return Err(FocusError::InvalidInput(format!(
            "fisher-z needs more than |z| + 3 = {} rows, got {n}",
            dz + 3
        )));
    }
    let d = dz + 2;
    let col = |k: usize, r: usize| -> f64 {
        match k {
            0 => xs[(r, 0)],
            1 => ys[(r, 0)],
            _ => zs[(r, k - 2)],
        }
    };
    // Correlation matrix of z-scored columns: X^T X / (n - 1).
    let corr = Mat::from_fn(d, d, |a, b| {
        (0..n).map(|r| col(a, r) * col(b, r)).sum::<f64>() / (n as f64 - 1.0)
    });
    // Pseudo-inverse by eigendecomposition (cut-off as numpy's pinv: 1e-15 of the largest).
    let (vals, vecs) = linalg::symmetric_eigen(corr.as_ref(), true, "the correlation matrix")?;
    let v = vecs.expect("vectors requested");
    let max = vals.iter().cloned().fold(0.0, f64::max);
    let inv = |a: usize, b: usize| -> f64 {
        (0..d)
            .filter(|&k| vals[k] > 1e-15 * max)
            .map(|k| v[(a, k)] * v[(b, k)] / vals[k])
            .sum()
    };
    let (i00, i11, i01) = (inv(0, 0), inv(1, 1), inv(0, 1));
    let r = (-i01 / (i00 * i11).sqrt()).clamp(-1.0, 1.0);
    if r.abs() >= 1.0 - 1e-15 {
        return Ok(TestResult {
            statistic: f64::INFINITY,
            pvalue: 0.0,
        });
    }
    let stat = dof.sqrt() * r.atanh().abs();
    let pvalue = statrs::function::erf::erfc(stat / std::f64::consts::SQRT_2);
    TestResult {
        statistic: stat,
        pvalue,
    }
    .checked("Fisher-z test")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_closed_form_without_z() {
        let n = 50;
        let x = Mat::from_fn(n, 1, |r, _| ((r * 7) % 13) as f64);
        let y = Mat::from_fn(n, 1, |r, _| {
            ((r * 7) % 13) as f64 * 0.3 + ((r * 5) % 11) as f64
        });
        let res = fisher_z_test(x.as_ref(), y.as_ref(), None).unwrap();
        let (mx, my) = (
            (0..n).map(|r| x[(r, 0)]).sum::<f64>() / n as f64,
            (0..n).map(|r| y[(r, 0)]).sum::<f64>() / n as f64,
        );
        let sxy: f64 = (0..n).map(|r| (x[(r, 0)] - mx) * (y[(r, 0)] - my)).sum();
        let sxx: f64 = (0..n).map(|r| (x[(r, 0)] - mx).powi(2)).sum();
        let syy: f64 = (0..n).map(|r| (y[(r, 0)] - my).powi(2)).sum();
        let rho = sxy / (sxx * syy).sqrt();
        let stat = ((n - 3) as f64).sqrt() * rho.atanh().abs();
        assert!((res.statistic - stat).abs() < 1e-10);
        let p = statrs::function::erf::erfc(stat / 2f64.sqrt());
        assert!((res.pvalue - p).abs() < 1e-12);
    }

    #[test]
    fn partial_correlation_removes_common_cause() {
        // x = z + e1, y = z + e2 with e1, e2 deterministic but unrelated: given z, r ~ 0.
        let n = 400;
        let z = Mat::from_fn(n, 1, |r, _| (r as f64 * 0.37).sin() * 3.0);
        let e1 = |r: usize| ((r * 31) % 17) as f64 / 17.0 - 0.5;
        let e2 = |r: usize| ((r * 19) % 23) as f64 / 23.0 - 0.5;
        let x = Mat::from_fn(n, 1, |r, _| z[(r, 0)] + e1(r));
        let y = Mat::from_fn(n, 1, |r, _| z[(r, 0)] + e2(r));
        let marginal = fisher_z_test(x.as_ref(), y.as_ref(), None).unwrap();
        assert!(marginal.pvalue < 1e-10);
        let given = fisher_z_test(x.as_ref(), y.as_ref(), Some(z.as_ref())).unwrap();
        assert!(given.pvalue > 0.01, "{given:?}");
        let c = Mat::from_fn(n, 1, |_, _| 2.0);
        assert_eq!(
            fisher_z_test(c.as_ref(), y.as_ref(), None).unwrap(),
            TestResult::INDEPENDENT
        );
    }
}
