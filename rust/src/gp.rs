//! Gaussian-process marginal-likelihood learning of the conditioning-set kernel
//! (ARD length scales, signal variance, noise level = KCI's epsilon), the KCI paper's remedy
//! for the fixed-width regression on multi-dimensional z.
//!
//! Model: every target column y_c (n rows) is an independent draw of a zero-mean GP on z with
//! k(a, b) = s * exp(-1/2 sum_k (a_k - b_k)^2 / l_k^2) plus white noise of variance sigma^2,
//! all columns sharing (l, s, sigma^2). The negative log marginal likelihood of the n x d
//! target matrix Y is
//!   NLL = d/2 log|K| + 1/2 tr(Y^T K^-1 Y) + n d/2 log(2 pi),   K = s E + sigma^2 I,
//! and its gradient with respect to any hyperparameter t is
//!   dNLL/dt = 1/2 tr((d K^-1 - alpha alpha^T) dK/dt),  alpha = K^-1 Y.
//! It is minimised in log space by a projected L-BFGS with an Armijo backtracking line search,
//! inside box bounds like causal-learn's `use_gp` path (signal 1e-3..1e3, length scales
//! 1e-2..1e2, noise 1e-10..10, on standardised targets), from two deterministic starts.
//!
//! All linear algebra is sequential (`Par::Seq`): callers parallelise across tests with rayon,
//! and a fit must be bit-identical whatever the thread count.
use crate::error::{FocusError, Result};
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt;
use faer::{Mat, MatRef, Par};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Options of the hyperparameter fit.
#[derive(Debug, Clone)]
pub struct GpOptions {
    /// Rows used for the fit (a seeded subsample when n is larger); the kernel is then built on all rows.
    pub max_fit_samples: usize,
    /// Optimiser iterations (per start; two deterministic starts are tried, the best kept).
    pub max_iter: usize,
    /// Seed of the subsample.
    pub seed: u64,
    /// Append to z the z-scored least-squares index z b of the leading target (b from the
    /// OLS of that target on z) before the fit and the kernel. An axis-aligned ARD kernel
    /// cannot follow a function of one oblique direction of a multi-dimensional z (x and y
    /// both depending on z only through s = sum z_k / sqrt(6): the fit settles on long
    /// length scales, leaves the same function of s in both residuals and the test rejects
    /// 100%); the extra column lets it put a short length scale along that direction.
    /// Ignored when z has one column. See benches/gp_diagnostics.py.
    pub index_feature: bool,
}

impl Default for GpOptions {
    fn default() -> Self {
        Self {
            max_fit_samples: 400,
            max_iter: 100,
            seed: 0,
            index_feature: true,
        }
    }
}

/// Learned hyperparameters: k(a, b) = signal_variance * exp(-1/2 sum_k ((a_k - b_k) / lengthscales[k])^2),
/// observation noise variance `noise_variance` (used as KCI's epsilon).
///
/// `signal_variance` and `noise_variance` are in the units of the targets passed to
/// [`fit_gp_hyper`] (the fit standardises the targets internally and scales back).
#[derive(Debug, Clone, PartialEq)]
pub struct GpHyper {
    pub lengthscales: Vec<f64>,
    pub signal_variance: f64,
    pub noise_variance: f64,
}

impl GpHyper {
    /// Check that the hyperparameters are usable on a z with `d_z` columns.
    pub fn validate(&self, d_z: usize) -> Result<()> {
        if self.lengthscales.len() != d_z {
            return Err(FocusError::InvalidInput(format!(
                "GpHyper.lengthscales has {} entries, expected one per column of z ({d_z})",
                self.lengthscales.len()
            )));
        }
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !self.lengthscales.iter().all(|&l| ok(l)) {
            return Err(FocusError::InvalidInput(
                "GpHyper.lengthscales must be finite and > 0".into(),
            ));
        }
        if !ok(self.signal_variance) {
            return Err(FocusError::InvalidInput(
                "GpHyper.signal_variance must be finite and > 0".into(),
            ));
        }
        if !(self.noise_variance.is_finite() && self.noise_variance >= 0.0) {
            return Err(FocusError::InvalidInput(
                "GpHyper.noise_variance must be finite and >= 0".into(),
            ));
        }
        Ok(())
    }
}

// Box bounds in log space, on standardised targets (see module docs).
const LOG_LS_BOUNDS: (f64, f64) = (-4.605170185988091, 4.605170185988091); // 1e-2 .. 1e2
const LOG_SIGNAL_BOUNDS: (f64, f64) = (-6.907755278982137, 6.907755278982137); // 1e-3 .. 1e3
const LOG_NOISE_BOUNDS: (f64, f64) = (-23.025850929940457, std::f64::consts::LN_10); // 1e-10 .. 10
/// Added to the diagonal for numerical safety (relative to standardised targets), like
/// scikit-learn's default `alpha = 1e-10`; not part of the learned noise.
const JITTER: f64 = 1e-10;
const LBFGS_MEMORY: usize = 8;

/// Fit the hyperparameters by maximising the GP marginal likelihood of `targets` (n x d, each
/// column an output sharing the hyperparameters) given inputs `z` (n x d_z, already z-scored).
///
/// The target columns are centred and divided by their pooled standard deviation before the
/// fit (the bounds apply to that scale); the returned signal and noise variances are scaled
/// back to the units of `targets`. Rows used: a ChaCha8 subsample of `max_fit_samples` rows
/// (seeded by `opts.seed`, sorted) when n is larger, else all rows.
pub fn fit_gp_hyper(
    z: MatRef<'_, f64>,
    targets: MatRef<'_, f64>,
    opts: &GpOptions,
) -> Result<GpHyper> {
    fit_gp_hyper_cancellable(z, targets, opts, &std::sync::atomic::AtomicBool::new(false))
}

/// [`fit_gp_hyper`] polling `cancel` before every likelihood evaluation of the optimiser.
pub fn fit_gp_hyper_cancellable(
    z: MatRef<'_, f64>,
    targets: MatRef<'_, f64>,
    opts: &GpOptions,
    cancel: &std::sync::atomic::AtomicBool,
) -> Result<GpHyper> {
    let (n, d_z) = (z.nrows(), z.ncols());
    if d_z == 0 {
        return Err(FocusError::InvalidInput(
            "z must have at least one column for the GP fit".into(),
        ));
    }
    if targets.nrows() != n {
        return Err(FocusError::InvalidInput(format!(
            "targets has {} rows but z has {n}; they must match",
            targets.nrows()
        )));
    }
    if targets.ncols() == 0 {
        return Err(FocusError::InvalidInput(
            "targets must have at least one column for the GP fit".into(),
        ));
    }
    if n < 3 {
        return Err(FocusError::InvalidInput(format!(
            "the GP fit needs at least 3 rows, got {n}"
        )));
    }
    if opts.max_fit_samples < 3 {
        return Err(FocusError::InvalidOption(format!(
            "max_fit_samples must be >= 3, got {}",
            opts.max_fit_samples
        )));
    }
    crate::kernel::check_finite(z, "z")?;
    crate::kernel::check_finite(targets, "targets")?;

    let rows = fit_rows(n, opts.max_fit_samples, opts.seed);
    let m = rows.len();
    let zs = Mat::from_fn(m, d_z, |i, k| z[(rows[i], k)]);
    // Centre each target column and pool the scale, so bounds are relative to the data.
    let d = targets.ncols();
    let mut ys = Mat::from_fn(m, d, |i, c| targets[(rows[i], c)]);
    let mut sum_sq = 0.0;
    for c in 0..d {
        let mean = (0..m).map(|i| ys[(i, c)]).sum::<f64>() / m as f64;
        for i in 0..m {
            ys[(i, c)] -= mean;
            sum_sq += ys[(i, c)] * ys[(i, c)];
        }
    }
    let scale_var = sum_sq / (m * d) as f64;
    if !(scale_var > 1e-300) {
        // Constant targets: nothing to regress; the noise floor is the honest answer.
        return Ok(GpHyper {
            lengthscales: vec![1e2; d_z],
            signal_variance: 1e-3,
            noise_variance: 1e-10,
        });
    }
    let inv_sd = 1.0 / scale_var.sqrt();
    for c in 0..d {
        for i in 0..m {
            ys[(i, c)] *= inv_sd;
        }
    }

    crate::error::check_cancel(cancel)?;
    let sq = pairwise_sq_diffs(zs.as_ref());
    let md = median_distance(&sq, m, d_z);
    // Two deterministic starts: the median heuristic (smooth) and a rougher one.
    let starts = [(md, 1.0, 0.1), (0.25 * md, 1.0, 0.01)];
    let mut best: Option<(f64, Vec<f64>)> = None;
    for &(ls, sig, noise) in &starts {
        let mut theta = vec![clamp(ls.max(1e-2).ln(), LOG_LS_BOUNDS); d_z];
        theta.push(clamp(f64::ln(sig), LOG_SIGNAL_BOUNDS));
        theta.push(clamp(f64::ln(noise), LOG_NOISE_BOUNDS));
        let (th, f) = lbfgs_minimise(&sq, ys.as_ref(), theta, opts.max_iter, cancel)?;
        if f.is_finite() && best.as_ref().is_none_or(|(bf, _)| f < *bf) {
            best = Some((f, th));
        }
    }
    let (_, th) = best.ok_or_else(|| {
        FocusError::Numerical("GP marginal likelihood could not be evaluated at any start (kernel not positive definite)".into())
    })?;
    Ok(GpHyper {
        lengthscales: th[..d_z].iter().map(|v| v.exp()).collect(),
        signal_variance: th[d_z].exp() * scale_var,
        noise_variance: th[d_z + 1].exp() * scale_var,
    })
}

/// Peak bytes of one hyperparameter fit on m rows and d_z columns: the squared differences per
/// dimension and the kernel exponent (packed pairs, d_z + 1 arrays of m (m - 1) / 2), and the
/// kernel, its factor and inverse (3 m x m).
pub fn fit_bytes(m: usize, d_z: usize) -> u64 {
    let (m, d_z) = (m as u64, d_z as u64);
    let pairs = m.saturating_mul(m.saturating_sub(1)) / 2;
    (d_z + 1)
        .saturating_mul(pairs)
        .saturating_add(3u64.saturating_mul(m).saturating_mul(m))
        .saturating_mul(8)
}

/// The (uncentred) ARD kernel matrix on all rows of `z`:
/// K_ij = signal_variance * exp(-1/2 sum_k ((z_ik - z_jk) / lengthscales[k])^2) (no noise term).
///
/// Panics if `hyper.lengthscales.len() != z.ncols()`; call [`GpHyper::validate`] first on
/// hyperparameters that did not come from [`fit_gp_hyper`] on the same z.
pub fn ard_kernel(z: MatRef<'_, f64>, hyper: &GpHyper) -> Mat<f64> {
    crate::error::uninterruptible(|cancel| ard_kernel_cancellable(z, hyper, cancel))
}

/// [`ard_kernel`] polling `cancel` before every column (n d_z multiply-adds and n exps each).
pub fn ard_kernel_cancellable(
    z: MatRef<'_, f64>,
    hyper: &GpHyper,
    cancel: &std::sync::atomic::AtomicBool,
) -> Result<Mat<f64>> {
    let (n, d_z) = (z.nrows(), z.ncols());
    assert_eq!(
        hyper.lengthscales.len(),
        d_z,
        "one length scale per column of z"
    );
    // Scale the columns once, then a plain squared-distance kernel.
    let inv: Vec<f64> = hyper.lengthscales.iter().map(|l| 1.0 / l).collect();
    let zs = Mat::from_fn(n, d_z, |i, k| z[(i, k)] * inv[k]);
    let mut out = Mat::zeros(n, n);
    crate::linalg::clear_upper_vector_state();
    for j in 0..n {
        crate::error::check_cancel(cancel)?;
        out[(j, j)] = hyper.signal_variance;
        for i in (j + 1)..n {
            let mut d2 = 0.0;
            for k in 0..d_z {
                let diff = zs[(i, k)] - zs[(j, k)];
                d2 += diff * diff;
            }
            let v = hyper.signal_variance * (-0.5 * d2).exp();
            out[(i, j)] = v;
            out[(j, i)] = v;
        }
    }
    Ok(out)
}

/// Negative log marginal likelihood of `targets` (n x d, used as given: no centring or scaling)
/// under `hyper` on inputs `z`, with the fit's diagonal jitter (`JITTER`, 1e-10) added to the
/// noise variance, and its gradient with respect to
/// (log l_1 .. log l_dz, log signal_variance, log noise_variance). Exposed for tests and
/// diagnostics; `fit_gp_hyper` minimises the same function divided by n d.
pub fn gp_nll_and_grad(
    z: MatRef<'_, f64>,
    targets: MatRef<'_, f64>,
    hyper: &GpHyper,
) -> Result<(f64, Vec<f64>)> {
    hyper.validate(z.ncols())?;
    if targets.nrows() != z.nrows() {
        return Err(FocusError::InvalidInput(format!(
            "targets has {} rows but z has {}; they must match",
            targets.nrows(),
            z.nrows()
        )));
    }
    let sq = pairwise_sq_diffs(z);
    let mut theta: Vec<f64> = hyper.lengthscales.iter().map(|l| l.ln()).collect();
    theta.push(hyper.signal_variance.ln());
    theta.push(hyper.noise_variance.ln());
    // The optimiser works on NLL / (n d) (a scale-free step size); this reports the NLL itself.
    let scale = (targets.nrows() * targets.ncols()) as f64;
    let (f, grad) = nll_and_grad(&sq, targets, &theta)
        .ok_or_else(|| FocusError::Numerical("GP kernel matrix is not positive definite".into()))?;
    Ok((f * scale, grad.into_iter().map(|g| g * scale).collect()))
}

fn clamp(v: f64, (lo, hi): (f64, f64)) -> f64 {
    v.clamp(lo, hi)
}

fn bounds(d_z: usize, idx: usize) -> (f64, f64) {
    if idx < d_z {
        LOG_LS_BOUNDS
    } else if idx == d_z {
        LOG_SIGNAL_BOUNDS
    } else {
        LOG_NOISE_BOUNDS
    }
}

/// Sorted row indices of the fit: all rows, or a seeded subsample of `max` rows.
fn fit_rows(n: usize, max: usize, seed: u64) -> Vec<usize> {
    if n <= max {
        return (0..n).collect();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut rows = rand::seq::index::sample(&mut rng, n, max).into_vec();
    rows.sort_unstable();
    rows
}

/// Per-dimension squared differences of the strict lower triangle (i > j), packed column by
/// column (column j holds rows j+1..n), dimension-major: entry [k][p].
///
/// Column-major packing matches faer's column-major matrices, so filling the kernel and reading
/// the gradient weights walk memory contiguously: a row-major packing made every access a
/// stride-n jump and was 6x the cost of the Cholesky at 400 fit rows.
struct SqDiffs {
    n: usize,
    d_z: usize,
    per_dim: Vec<Vec<f64>>,
}

/// Start of packed column j (rows j+1..n) for an n x n matrix.
fn column_offset(n: usize, j: usize) -> usize {
    j * (2 * n - j - 1) / 2
}

fn pairwise_sq_diffs(z: MatRef<'_, f64>) -> SqDiffs {
    let (n, d_z) = (z.nrows(), z.ncols());
    let npairs = n * n.saturating_sub(1) / 2;
    // One allocation of exactly npairs per dimension (`vec![v; d]` would clone v without its
    // capacity, and each array would then grow by doubling).
    let mut per_dim: Vec<Vec<f64>> = (0..d_z).map(|_| Vec::with_capacity(npairs)).collect();
    for (k, dim) in per_dim.iter_mut().enumerate() {
        let col = z.col(k);
        for j in 0..n {
            let zj = col[j];
            dim.extend((j + 1..n).map(|i| {
                let diff = col[i] - zj;
                diff * diff
            }));
        }
    }
    SqDiffs { n, d_z, per_dim }
}

/// Median of the non-zero pairwise Euclidean distances (1.0 if all are zero).
fn median_distance(sq: &SqDiffs, n: usize, d_z: usize) -> f64 {
    let npairs = n * (n - 1) / 2;
    let mut dist: Vec<f64> = (0..npairs)
        .map(|p| (0..d_z).map(|k| sq.per_dim[k][p]).sum::<f64>().sqrt())
        .filter(|&v| v > 0.0)
        .collect();
    if dist.is_empty() {
        return 1.0;
    }
    let mid = dist.len() / 2;
    let (_, med, _) = dist.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    *med
}

/// NLL / (n d) and its gradient (same scaling) at log-parameters `theta`; None when the kernel
/// matrix is not numerically positive definite.
fn nll_and_grad(sq: &SqDiffs, y: MatRef<'_, f64>, theta: &[f64]) -> Option<(f64, Vec<f64>)> {
    let (n, d_z) = (sq.n, sq.d_z);
    let d = y.ncols();
    let inv_ls2: Vec<f64> = theta[..d_z].iter().map(|t| (-2.0 * t).exp()).collect();
    let signal = theta[d_z].exp();
    let noise = theta[d_z + 1].exp();

    // E (unit-signal kernel), packed lower triangle; dimension-outer loops over contiguous
    // slices (the sum over k runs in the same order for every pair).
    let npairs = n * n.saturating_sub(1) / 2;
    let mut e = vec![0.0; npairs];
    for (dim, &inv) in sq.per_dim.iter().zip(&inv_ls2) {
        let s = -0.5 * inv;
        for (ep, &d) in e.iter_mut().zip(dim) {
            *ep += d * s;
        }
    }
    crate::linalg::clear_upper_vector_state();
    e.iter_mut().for_each(|v| *v = v.exp());
    let mut l = Mat::<f64>::zeros(n, n);
    for j in 0..n {
        let off = column_offset(n, j);
        let col = l.col_as_slice_mut(j);
        col[j] = signal + noise + JITTER;
        for (c, &ep) in col[j + 1..].iter_mut().zip(&e[off..off + n - j - 1]) {
            *c = signal * ep;
        }
    }
    let mut mem = MemBuffer::new(llt::factor::cholesky_in_place_scratch::<f64>(
        n,
        Par::Seq,
        Default::default(),
    ));
    llt::factor::cholesky_in_place(
        l.as_mut(),
        Default::default(),
        Par::Seq,
        MemStack::new(&mut mem),
        Default::default(),
    )
    .ok()?;
    for j in 0..n {
        for i in 0..j {
            l[(i, j)] = 0.0;
        }
    }
    let mut logdet = 0.0;
    for i in 0..n {
        let v = l[(i, i)];
        if !(v > 0.0 && v.is_finite()) {
            return None;
        }
        logdet += 2.0 * v.ln();
    }
    let mut alpha = y.to_owned();
    llt::solve::solve_in_place(
        l.as_ref(),
        alpha.as_mut(),
        Par::Seq,
        MemStack::new(&mut MemBuffer::new(
            llt::solve::solve_in_place_scratch::<f64>(n, d, Par::Seq),
        )),
    );
    let mut fit = 0.0;
    for c in 0..d {
        for i in 0..n {
            fit += y[(i, c)] * alpha[(i, c)];
        }
    }
    let norm = 1.0 / (n * d) as f64;
    let f = norm
        * (0.5 * d as f64 * logdet
            + 0.5 * fit
            + 0.5 * (n * d) as f64 * (2.0 * std::f64::consts::PI).ln());
    if !f.is_finite() {
        return None;
    }

    let mut kinv = Mat::<f64>::zeros(n, n);
    let mut mem = MemBuffer::new(llt::inverse::inverse_scratch::<f64>(n, Par::Seq));
    llt::inverse::inverse(kinv.as_mut(), l.as_ref(), Par::Seq, MemStack::new(&mut mem));
    // W = d K^-1 - alpha alpha^T, in place of K^-1; only the lower triangle is read below
    // (faer's inverse guarantees that one).
    let mut w = kinv;
    for j in 0..n {
        for i in j..n {
            w[(i, j)] *= d as f64;
        }
    }
    faer::linalg::matmul::matmul(
        w.as_mut(),
        faer::Accum::Add,
        alpha.as_ref(),
        alpha.transpose(),
        -1.0,
        Par::Seq,
    );
    let mut grad = vec![0.0; d_z + 2];
    let trace_w: f64 = (0..n).map(|i| w[(i, i)]).sum();
    // Off-diagonal sums count each pair twice (symmetry); the diagonal of E is 1, of D is 0.
    // e becomes the pair weights 2 W_ij E_ij in place.
    for j in 0..n {
        let off = column_offset(n, j);
        let wcol = &w.col_as_slice(j)[j + 1..];
        for (ep, &wij) in e[off..off + n - j - 1].iter_mut().zip(wcol) {
            *ep *= 2.0 * wij;
        }
    }
    let g_signal = trace_w + e.iter().sum::<f64>();
    let g_ls: Vec<f64> = (0..d_z)
        .map(|k| e.iter().zip(&sq.per_dim[k]).map(|(a, b)| a * b).sum())
        .collect();
    for k in 0..d_z {
        grad[k] = norm * 0.5 * signal * g_ls[k] * inv_ls2[k];
    }
    grad[d_z] = norm * 0.5 * signal * g_signal;
    grad[d_z + 1] = norm * 0.5 * noise * trace_w;
    Some((f, grad))
}

/// Projected L-BFGS in the log-parameter box. Returns the best point and its (scaled) NLL
/// (+inf if the start itself could not be evaluated).
fn lbfgs_minimise(
    sq: &SqDiffs,
    y: MatRef<'_, f64>,
    mut x: Vec<f64>,
    max_iter: usize,
    cancel: &std::sync::atomic::AtomicBool,
) -> Result<(Vec<f64>, f64)> {
    let d_z = sq.d_z;
    let dim = x.len();
    let Some((mut f, mut g)) = nll_and_grad(sq, y, &x) else {
        return Ok((x, f64::INFINITY));
    };
    let mut s_hist: Vec<Vec<f64>> = Vec::new();
    let mut y_hist: Vec<Vec<f64>> = Vec::new();
    // Components pinned at a bound with the gradient pushing outwards do not move.
    let free = |x: &[f64], g: &[f64]| -> Vec<bool> {
        (0..dim)
            .map(|i| {
                let (lo, hi) = bounds(d_z, i);
                !((x[i] <= lo && g[i] > 0.0) || (x[i] >= hi && g[i] < 0.0))
            })
            .collect()
    };
    for _ in 0..max_iter {
        let act = free(&x, &g);
        let gp: Vec<f64> = (0..dim).map(|i| if act[i] { g[i] } else { 0.0 }).collect();
        let gnorm = gp.iter().map(|v| v.abs()).fold(0.0, f64::max);
        if gnorm < 1e-7 {
            break;
        }
        // Two-loop recursion on the free components.
        let mut q = gp.clone();
        let mut alphas = vec![0.0; s_hist.len()];
        for h in (0..s_hist.len()).rev() {
            let rho = 1.0 / dot(&y_hist[h], &s_hist[h]);
            alphas[h] = rho * dot(&s_hist[h], &q);
            for i in 0..dim {
                q[i] -= alphas[h] * y_hist[h][i];
            }
        }
        let gamma = match s_hist.last() {
            Some(s) => {
                dot(s, y_hist.last().unwrap()) / dot(y_hist.last().unwrap(), y_hist.last().unwrap())
            }
            None => 1.0 / gnorm.max(1.0),
        };
        for v in q.iter_mut() {
            *v *= gamma;
        }
        for h in 0..s_hist.len() {
            let rho = 1.0 / dot(&y_hist[h], &s_hist[h]);
            let beta = rho * dot(&y_hist[h], &q);
            for i in 0..dim {
                q[i] += (alphas[h] - beta) * s_hist[h][i];
            }
        }
        let mut dir: Vec<f64> = (0..dim).map(|i| if act[i] { -q[i] } else { 0.0 }).collect();
        if dot(&dir, &gp) >= 0.0 {
            // Not a descent direction: restart from steepest descent.
            s_hist.clear();
            y_hist.clear();
            dir = gp.iter().map(|v| -v / gnorm.max(1.0)).collect();
        }
        // Cap the step so no log-parameter moves by more than 3 (a factor of 20).
        let max_move = dir.iter().map(|v| v.abs()).fold(0.0, f64::max);
        let mut t = if max_move > 3.0 { 3.0 / max_move } else { 1.0 };
        let mut accepted = None;
        for _ in 0..30 {
            let xn: Vec<f64> = (0..dim)
                .map(|i| clamp(x[i] + t * dir[i], bounds(d_z, i)))
                .collect();
            let step: Vec<f64> = (0..dim).map(|i| xn[i] - x[i]).collect();
            crate::error::check_cancel(cancel)?;
            if let Some((fnew, gnew)) = nll_and_grad(sq, y, &xn) {
                if fnew <= f + 1e-4 * dot(&g, &step) {
                    accepted = Some((xn, fnew, gnew, step));
                    break;
                }
            }
            t *= 0.5;
        }
        let Some((xn, fnew, gnew, step)) = accepted else {
            break;
        };
        let yk: Vec<f64> = (0..dim).map(|i| gnew[i] - g[i]).collect();
        if dot(&step, &yk) > 1e-12 {
            s_hist.push(step);
            y_hist.push(yk);
            if s_hist.len() > LBFGS_MEMORY {
                s_hist.remove(0);
                y_hist.remove(0);
            }
        }
        let converged = (f - fnew).abs() <= 1e-10 * f.abs().max(1.0);
        x = xn;
        f = fnew;
        g = gnew;
        if converged {
            break;
        }
    }
    Ok((x, f))
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;
    use rand_distr::{Distribution, StandardNormal};

    fn normal_mat(rng: &mut ChaCha8Rng, n: usize, d: usize) -> Mat<f64> {
        Mat::from_fn(n, d, |_, _| StandardNormal.sample(rng))
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let z = normal_mat(&mut rng, 40, 3);
        let y = Mat::from_fn(40, 2, |i, c| {
            (z[(i, 0)] * (c + 1) as f64).sin() + 0.3 * rng.random::<f64>()
        });
        let hyper = GpHyper {
            lengthscales: vec![0.7, 1.5, 3.0],
            signal_variance: 0.8,
            noise_variance: 0.05,
        };
        let (f0, g) = gp_nll_and_grad(z.as_ref(), y.as_ref(), &hyper).unwrap();
        assert!(f0.is_finite());
        let sq = pairwise_sq_diffs(z.as_ref());
        let mut theta: Vec<f64> = hyper.lengthscales.iter().map(|l| l.ln()).collect();
        theta.push(hyper.signal_variance.ln());
        theta.push(hyper.noise_variance.ln());
        for k in 0..theta.len() {
            let h = 1e-5;
            let mut tp = theta.clone();
            tp[k] += h;
            let mut tm = theta.clone();
            tm[k] -= h;
            let fp = nll_and_grad(&sq, y.as_ref(), &tp).unwrap().0;
            let fm = nll_and_grad(&sq, y.as_ref(), &tm).unwrap().0;
            // nll_and_grad is the NLL / (n d); gp_nll_and_grad reports the NLL.
            let fd = (fp - fm) / (2.0 * h) * (40 * 2) as f64;
            assert!(
                (fd - g[k]).abs() < 1e-6 * (1.0 + fd.abs()),
                "param {k}: fd {fd} vs analytic {}",
                g[k]
            );
        }
    }

    #[test]
    fn relevant_input_gets_short_lengthscale_and_noise_is_recovered() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 300;
        let z = normal_mat(&mut rng, n, 2);
        let noise_sd = 0.2;
        let y = Mat::from_fn(n, 1, |i, _| {
            let e: f64 = StandardNormal.sample(&mut rng);
            (1.5 * z[(i, 0)]).sin() + noise_sd * e
        });
        let h = fit_gp_hyper(z.as_ref(), y.as_ref(), &GpOptions::default()).unwrap();
        assert!(
            h.lengthscales[0] < 1.5,
            "relevant input length scale {:?}",
            h.lengthscales
        );
        assert!(
            h.lengthscales[1] > 5.0,
            "irrelevant input length scale {:?}",
            h.lengthscales
        );
        let ratio = h.noise_variance / (noise_sd * noise_sd);
        assert!(
            (0.6..1.6).contains(&ratio),
            "noise variance {} vs true {}",
            h.noise_variance,
            noise_sd * noise_sd
        );
    }

    #[test]
    fn target_scale_is_equivariant() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let z = normal_mat(&mut rng, 120, 2);
        let y = Mat::from_fn(120, 2, |i, c| z[(i, c)].tanh() + 0.1 * (i as f64).cos());
        let y10 = Mat::from_fn(120, 2, |i, c| 10.0 * y[(i, c)] + 3.0);
        let a = fit_gp_hyper(z.as_ref(), y.as_ref(), &GpOptions::default()).unwrap();
        let b = fit_gp_hyper(z.as_ref(), y10.as_ref(), &GpOptions::default()).unwrap();
        for (la, lb) in a.lengthscales.iter().zip(&b.lengthscales) {
            assert!((la - lb).abs() < 1e-6 * la, "{la} vs {lb}");
        }
        assert!((b.noise_variance / a.noise_variance - 100.0).abs() < 1e-4);
        assert!((b.signal_variance / a.signal_variance - 100.0).abs() < 1e-4);
    }

    #[test]
    fn fit_is_deterministic_and_subsample_depends_on_seed() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let z = normal_mat(&mut rng, 500, 3);
        let y = Mat::from_fn(500, 1, |i, _| z[(i, 1)].powi(2) + 0.5 * z[(i, 2)]);
        let opts = GpOptions {
            max_fit_samples: 150,
            max_iter: 50,
            seed: 4,
            index_feature: true,
        };
        let a = fit_gp_hyper(z.as_ref(), y.as_ref(), &opts).unwrap();
        let b = fit_gp_hyper(z.as_ref(), y.as_ref(), &opts).unwrap();
        assert_eq!(a, b);
        let c = fit_gp_hyper(z.as_ref(), y.as_ref(), &GpOptions { seed: 5, ..opts }).unwrap();
        assert_ne!(a, c);
        assert_eq!(fit_rows(500, 150, 4), fit_rows(500, 150, 4));
        assert_eq!(fit_rows(500, 150, 4).len(), 150);
    }

    #[test]
    fn fitted_point_beats_both_starts() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let z = normal_mat(&mut rng, 100, 2);
        let y = Mat::from_fn(100, 1, |i, _| (2.0 * z[(i, 0)]).cos() + 0.1 * z[(i, 1)]);
        let h = fit_gp_hyper(z.as_ref(), y.as_ref(), &GpOptions::default()).unwrap();
        // Compare in the standardised units the fit works in.
        let mean = (0..100).map(|i| y[(i, 0)]).sum::<f64>() / 100.0;
        let var = (0..100).map(|i| (y[(i, 0)] - mean).powi(2)).sum::<f64>() / 100.0;
        let ys = Mat::from_fn(100, 1, |i, _| (y[(i, 0)] - mean) / var.sqrt());
        let scaled = GpHyper {
            lengthscales: h.lengthscales.clone(),
            signal_variance: h.signal_variance / var,
            noise_variance: h.noise_variance / var,
        };
        let f_fit = gp_nll_and_grad(z.as_ref(), ys.as_ref(), &scaled).unwrap().0;
        for ls in [0.5, 1.0, 2.0] {
            let start = GpHyper {
                lengthscales: vec![ls; 2],
                signal_variance: 1.0,
                noise_variance: 0.1,
            };
            let f0 = gp_nll_and_grad(z.as_ref(), ys.as_ref(), &start).unwrap().0;
            assert!(f_fit < f0, "fit {f_fit} not below start ls={ls}: {f0}");
        }
    }

    #[test]
    fn bad_inputs_are_rejected() {
        let z = Mat::<f64>::zeros(10, 2);
        let y = Mat::<f64>::zeros(9, 1);
        let opts = GpOptions::default();
        assert!(matches!(
            fit_gp_hyper(z.as_ref(), y.as_ref(), &opts),
            Err(FocusError::InvalidInput(_))
        ));
        let z0 = Mat::<f64>::zeros(10, 0);
        let y10 = Mat::<f64>::zeros(10, 1);
        assert!(matches!(
            fit_gp_hyper(z0.as_ref(), y10.as_ref(), &opts),
            Err(FocusError::InvalidInput(_))
        ));
        let mut zn = Mat::<f64>::zeros(10, 2);
        zn[(3, 1)] = f64::NAN;
        match fit_gp_hyper(zn.as_ref(), y10.as_ref(), &opts) {
            Err(FocusError::InvalidInput(msg)) => {
                assert!(msg.contains("row 3") && msg.contains("column 1"), "{msg}")
            }
            other => panic!("expected InvalidInput, got {other:?}"),
        }
        let bad = GpOptions {
            max_fit_samples: 2,
            ..GpOptions::default()
        };
        assert!(matches!(
            fit_gp_hyper(z.as_ref(), y10.as_ref(), &bad),
            Err(FocusError::InvalidOption(_))
        ));
        let hyper = GpHyper {
            lengthscales: vec![1.0],
            signal_variance: 1.0,
            noise_variance: 0.1,
        };
        assert!(hyper.validate(2).is_err());
        assert!(gp_nll_and_grad(z.as_ref(), y10.as_ref(), &hyper).is_err());
    }

    #[test]
    fn constant_targets_give_the_noise_floor() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let z = normal_mat(&mut rng, 30, 2);
        let y = Mat::from_fn(30, 1, |_, _| 4.0);
        let h = fit_gp_hyper(z.as_ref(), y.as_ref(), &GpOptions::default()).unwrap();
        assert!(h.noise_variance <= 1e-9 && h.signal_variance.is_finite());
    }

    #[test]
    fn ard_kernel_matches_definition() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let z = normal_mat(&mut rng, 6, 2);
        let h = GpHyper {
            lengthscales: vec![0.5, 2.0],
            signal_variance: 1.7,
            noise_variance: 0.0,
        };
        let k = ard_kernel(z.as_ref(), &h);
        for i in 0..6 {
            for j in 0..6 {
                let d2 = ((z[(i, 0)] - z[(j, 0)]) / 0.5).powi(2)
                    + ((z[(i, 1)] - z[(j, 1)]) / 2.0).powi(2);
                assert!((k[(i, j)] - 1.7 * (-0.5 * d2).exp()).abs() < 1e-12);
            }
        }
    }
}
