//! The residual route: a cross-fitted, batch-means residual-covariance test of x and y given z.
//!
//! Method (a weighted generalised covariance measure with out-of-fold regressions):
//! - Features. Each side gets its z-scored columns plus `extra_features` seeded random Fourier
//!   features sqrt(2) cos(w . u + b) (w ~ N(0, I), b ~ U(0, 2 pi)); the x side (the tested
//!   input) also gets cos(s u), s = 1..`x_cosines`, so that an effect even in x is seen.
//! - Regressions. Each feature column of each side is regressed on z by Nystrom kernel ridge
//!   with its own GP kernel (ARD length scales, signal, noise and the index column) learned once
//!   on a seeded pilot. The rows are cut into 2 * FOLD_CHUNKS contiguous chunks, alternately in two folds;
//!   each fold's residuals come from the regression fitted on the other fold, so a row's own
//!   noise never enters its fitted value. Cost O(n m^2) per side for m landmarks; the kernel is
//!   streamed in row chunks (never an n x n or an n x m matrix).
//! - Statistic. R_t: the products of every x-residual feature with every y-residual feature,
//!   each also multiplied by tanh of every z column (`z_weights`), p columns. Under the null
//!   E[R_t] = 0 up to the product of the two regression errors (for any weight of z), which is
//!   why the regressions are fitted well (GP kernel, all rows) rather than on a block.
//! - Null with serial dependence. R_t is averaged over contiguous batches (batch means). The
//!   batch length L is the smallest on a doubling ladder from n / max_batches with
//!   L >= BATCH_AUTOCORR_TIMES * tau(L), tau(L) = L var(batch means) / var(R) the estimated
//!   integrated autocorrelation time (the largest over the p columns): batches then hold nearly
//!   independent sums even when the rows are time steps of long episodes. With b batches the
//!   default statistic is the sum of the p squared per-column t statistics against a scaled
//!   F(nu, b - 1) ([`batch_standardised_sum`]); the Hotelling T^2 of the batch means,
//!   (b - p) / (p (b - 1)) T^2 ~ F(p, b - p), is the alternative. The features' residuals are
//!   strongly correlated, and Hotelling weighs the mean by the inverse batch covariance, so a
//!   small regression bias along a low-variance direction becomes a large noncentrality; the
//!   standardised sum weighs each column's bias by its own variance only.
//!   The effective sample size reported is n / tau.
//!
//! Determinism: every reduction runs in row order inside one task; the two folds and the sides
//! are independent rayon tasks, so the p-value does not depend on the thread count.
use super::{index_map, mix, pilot_rows, take_rows, SideFit};
use crate::error::{check_cancel, FocusError, Result};
use crate::gp::{self, GpHyper, GpOptions};
use crate::kernel;
use crate::linalg;
use crate::vexp;
use faer::{Mat, MatRef};
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use std::sync::atomic::AtomicBool;

/// Contiguous chunks per fold (the folds alternate chunk by chunk).
pub const FOLD_CHUNKS: usize = 10;
/// Rows of kernel evaluated at once while streaming the Nystrom normal equations.
const STREAM_ROWS: usize = 1024;
/// A batch must be this many estimated autocorrelation times long.
pub const BATCH_AUTOCORR_TIMES: f64 = 10.0;
/// Fewest batches beyond the p columns of the statistic (the F null's denominator degrees).
pub const MIN_EXTRA_BATCHES: usize = 6;
/// Rows per batch at the most batches (the smallest n the route accepts is this x max_batches).
pub const MIN_ROWS_PER_BATCH: usize = 10;
/// Relative jitter of the landmark kernel in the Nystrom normal equations.
const LANDMARK_JITTER: f64 = 1e-8;
/// Eigenvalues of the batch covariance below this share of the largest are dropped.
const COVARIANCE_RTOL: f64 = 1e-9;

/// Options of the residual route.
#[derive(Debug, Clone)]
pub struct ResidualOptions {
    /// Nystrom landmarks per regression (the Python route grows them like sqrt(n)).
    pub landmarks: usize,
    /// Rows of the seeded pilot on which the GP hyperparameters are learned.
    pub pilot_size: usize,
    /// Most batches (the shortest batch is n / max_batches rows).
    pub max_batches: usize,
    /// Random Fourier features added to each side's columns.
    pub extra_features: usize,
    /// The Nystrom ridge over the GP's learned noise variance (below 1 undersmooths: less
    /// smoothing bias, which is what the statistic's bias is made of, for more fit variance).
    pub ridge_scale: f64,
    pub gp: GpOptions,
    pub seed: u64,
    /// First row of each episode (sorted, starting at 0), when the rows are time steps of
    /// independent episodes laid end to end: the batches are then made of whole episodes.
    pub episode_starts: Option<Vec<usize>>,
    /// How the batch means of the product columns are combined into one test.
    pub statistic: BatchStatistic,
    /// Multiply every product column by bounded functions of each z column (tanh of its
    /// z-score) as well as by 1: the weighted generalised covariance measure. Under the null
    /// E[rx ry | z] is the product of the two regression errors for every z, so any weight of z
    /// keeps the mean second order, and the weights see dependence whose sign changes with z
    /// (an effect of x that is multiplied by a function of z averages out of the plain product).
    pub z_weights: bool,
    /// Fixed features cos(s u), s = 1..x_cosines, of each z-scored column u of the x side (the
    /// tested input) only: an effect of x that is even in x (the car's speed falls with |a|) has
    /// no covariance with x's own residual. One more regression per input, not per target.
    pub x_cosines: usize,
    /// The Nystrom passes with libm's scalar exponential, row by row, and the full Gram
    /// products: the reference the fast passes (`vexp`, the Gram's lower triangle, products
    /// accumulated in place) are tested and benched against. Same maths, other rounding.
    pub exact_reference: bool,
}

/// The combination of the batch means of the p product columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchStatistic {
    /// Hotelling T^2: the mean vector weighed by the inverse batch covariance, F(p, b - p).
    Hotelling,
    /// The sum of the squared per-column t statistics, sum_c b mean_c^2 / var_c, against a
    /// scaled F(nu, b - 1) whose nu matches the variance of the weighted chi-square that the
    /// batch-means correlation implies. No inverse covariance: a small regression bias along a
    /// low-variance direction of correlated columns weighs only by its own t statistic.
    StandardisedSum,
}

impl ResidualOptions {
    pub fn new(seed: u64) -> Self {
        Self {
            landmarks: 200,
            pilot_size: 400,
            max_batches: 50,
            extra_features: 0,
            ridge_scale: 1.0,
            gp: GpOptions::default(),
            seed,
            episode_starts: None,
            statistic: BatchStatistic::StandardisedSum,
            z_weights: true,
            x_cosines: 1,
            exact_reference: false,
        }
    }

    fn check(&self, n: usize) -> Result<()> {
        if self.landmarks < 10 {
            return Err(FocusError::InvalidOption(format!(
                "landmarks must be >= 10, got {}",
                self.landmarks
            )));
        }
        if self.pilot_size < 20 {
            return Err(FocusError::InvalidOption(format!(
                "pilot_size must be >= 20, got {}",
                self.pilot_size
            )));
        }
        if !(self.ridge_scale > 0.0 && self.ridge_scale.is_finite()) {
            return Err(FocusError::InvalidOption(format!(
                "ridge_scale must be a positive finite number, got {}",
                self.ridge_scale
            )));
        }
        if self.max_batches < 10 {
            return Err(FocusError::InvalidOption(format!(
                "max_batches must be >= 10, got {}",
                self.max_batches
            )));
        }
        let least = MIN_ROWS_PER_BATCH * self.max_batches;
        if n < least {
            return Err(FocusError::InvalidOption(format!(
                "the residual route needs at least {least} rows ({MIN_ROWS_PER_BATCH} per batch at \
                 max_batches={}), got {n}; use the exact test",
                self.max_batches
            )));
        }
        if let Some(starts) = &self.episode_starts {
            let ordered = starts.windows(2).all(|w| w[0] < w[1]);
            if starts.first() != Some(&0) || !ordered || starts.last().is_some_and(|&l| l >= n) {
                return Err(FocusError::InvalidInput(format!(
                    "episode_starts must be strictly increasing row indices starting at 0 and below \
                     the {n} rows"
                )));
            }
        }
        Ok(())
    }
}

/// The result of one residual test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResidualResult {
    pub pvalue: f64,
    /// The statistic: the standardised sum or the Hotelling T^2 of the batch means.
    pub statistic: f64,
    /// Estimated integrated autocorrelation time of the products (>= 1).
    pub autocorr_time: f64,
    pub batches: usize,
    /// Columns of the statistic after dropping null directions of the batch covariance.
    pub dof: usize,
}

impl ResidualResult {
    /// A target that is constant (or has nothing to test): independent by definition.
    pub const INDEPENDENT: ResidualResult = ResidualResult {
        pvalue: 1.0,
        statistic: 0.0,
        autocorr_time: 1.0,
        batches: 0,
        dof: 0,
    };
}

/// Fold of row t: chunks of ceil(n / (2 FOLD_CHUNKS)) rows alternate between folds 0 and 1.
pub fn fold_of_rows(n: usize) -> Vec<u8> {
    let chunk = n.div_ceil(2 * FOLD_CHUNKS).max(1);
    (0..n).map(|t| ((t / chunk) % 2) as u8).collect()
}

/// u's columns followed by `extra` seeded random Fourier features and then cos(s u_k) for
/// s = 1..cosines and each column k (u already z-scored).
pub fn side_features(u: MatRef<'_, f64>, extra: usize, cosines: usize, seed: u64) -> Mat<f64> {
    let (n, d) = (u.nrows(), u.ncols());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut w = Mat::<f64>::zeros(d, extra);
    let mut b = vec![0.0; extra];
    for a in 0..extra {
        for k in 0..d {
            w[(k, a)] = StandardNormal.sample(&mut rng);
        }
        b[a] = rng.random::<f64>() * std::f64::consts::TAU;
    }
    Mat::from_fn(n, d + extra + cosines * d, |r, c| {
        if c < d {
            u[(r, c)]
        } else if c >= d + extra {
            let (s, k) = ((c - d - extra) / d, (c - d - extra) % d);
            ((s + 1) as f64 * u[(r, k)]).cos()
        } else {
            let a = c - d;
            let s: f64 = (0..d).map(|k| u[(r, k)] * w[(k, a)]).sum::<f64>() + b[a];
            std::f64::consts::SQRT_2 * s.cos()
        }
    })
}

/// Learns the GP kernel of the regression of `targets` on z on the pilot rows.
fn fit_regression(
    z: MatRef<'_, f64>,
    targets: MatRef<'_, f64>,
    rows: &[usize],
    gp_opts: &GpOptions,
    cancel: &AtomicBool,
) -> Result<SideFit> {
    let zp = take_rows(z, rows);
    let tp = take_rows(targets, rows);
    let index = if gp_opts.index_feature {
        index_map(zp.as_ref(), tp.col(0))?
    } else {
        None
    };
    let shell = SideFit {
        hyper: GpHyper {
            lengthscales: vec![],
            signal_variance: 1.0,
            noise_variance: 1.0,
        },
        index: index.clone(),
    };
    let inputs = shell.kernel_inputs(zp.as_ref());
    let hyper = gp::fit_gp_hyper_cancellable(inputs.as_ref(), tp.as_ref(), gp_opts, cancel)?;
    if !(hyper.noise_variance > 0.0 && hyper.noise_variance.is_finite()) {
        return Err(FocusError::Numerical(format!(
            "GP fit returned a noise variance of {}",
            hyper.noise_variance
        )));
    }
    Ok(SideFit { hyper, index })
}

/// ARD cross kernel between the rows of `a` and `b` (inputs already divided by the length scales).
/// Column by column of the result: each squared distance is summed over the inputs in their
/// order (as a row-by-row loop would), but along the contiguous columns of `a`, so the sums
/// vectorise; the exponentials follow in one vectorised pass over the column (`vexp`).
fn scaled_cross_kernel(a: &Mat<f64>, b: &Mat<f64>, signal: f64) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(a.nrows(), b.nrows());
    for j in 0..b.nrows() {
        let col = out.col_as_slice_mut(j);
        for k in 0..a.ncols() {
            let centre = b[(j, k)];
            for (d2, &v) in col.iter_mut().zip(a.col_as_slice(k)) {
                let diff = v - centre;
                *d2 += diff * diff;
            }
        }
        for v in col.iter_mut() {
            *v *= -0.5;
        }
        vexp::scaled_exp_in_place(col, signal);
    }
    out
}

/// [`scaled_cross_kernel`] element by element with libm's exponential (the reference).
fn scaled_cross_kernel_reference(a: &Mat<f64>, b: &Mat<f64>, signal: f64) -> Mat<f64> {
    Mat::from_fn(a.nrows(), b.nrows(), |i, j| {
        let mut d2 = 0.0;
        for k in 0..a.ncols() {
            let diff = a[(i, k)] - b[(j, k)];
            d2 += diff * diff;
        }
        signal * (-0.5 * d2).exp()
    })
}

/// The Nystrom regression of one feature column: landmarks, ridge, the landmarks' seed, and
/// whether the reference passes run (`ResidualOptions::exact_reference`).
#[derive(Clone, Copy)]
struct Nystrom {
    landmarks: usize,
    ridge: f64,
    seed: u64,
    exact_reference: bool,
}

/// Out-of-fold residuals of `targets` (n x q) regressed on z by Nystrom kernel ridge.
fn cross_fit_residuals(
    z: MatRef<'_, f64>,
    targets: MatRef<'_, f64>,
    fit: &SideFit,
    folds: &[u8],
    nystrom: &Nystrom,
    cancel: &AtomicBool,
) -> Result<Mat<f64>> {
    let Nystrom {
        landmarks,
        ridge,
        seed,
        exact_reference,
    } = *nystrom;
    let kernel = if exact_reference {
        scaled_cross_kernel_reference
    } else {
        scaled_cross_kernel
    };
    let (n, q) = (targets.nrows(), targets.ncols());
    let inputs = fit.kernel_inputs(z);
    fit.hyper.validate(inputs.ncols())?;
    let inv: Vec<f64> = fit.hyper.lengthscales.iter().map(|l| 1.0 / l).collect();
    let scaled = Mat::from_fn(n, inputs.ncols(), |r, c| inputs[(r, c)] * inv[c]);
    let signal = fit.hyper.signal_variance;
    let per_fold: Vec<Result<(Vec<usize>, Mat<f64>)>> = (0..2u8)
        .into_par_iter()
        .map(|f| {
            let train: Vec<usize> = (0..n).filter(|&t| folds[t] != f).collect();
            let test: Vec<usize> = (0..n).filter(|&t| folds[t] == f).collect();
            let m = landmarks.min(train.len() / 4);
            let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, 0x1A4D + f as u64));
            let mut pick = rand::seq::index::sample(&mut rng, train.len(), m).into_vec();
            pick.sort_unstable();
            let land_rows: Vec<usize> = pick.iter().map(|&i| train[i]).collect();
            let land = take_rows(scaled.as_ref(), &land_rows);
            let mut means = vec![0.0; q];
            for &t in &train {
                for c in 0..q {
                    means[c] += targets[(t, c)];
                }
            }
            for v in means.iter_mut() {
                *v /= train.len() as f64;
            }
            // Normal equations (K_tm^T K_tm + noise K_mm) alpha = K_tm^T (y - mean), streamed.
            let mut gram = Mat::<f64>::zeros(m, m);
            let mut rhs = Mat::<f64>::zeros(m, q);
            for chunk in train.chunks(STREAM_ROWS) {
                check_cancel(cancel)?;
                let k = kernel(&take_rows(scaled.as_ref(), chunk), &land, signal);
                let y = Mat::from_fn(chunk.len(), q, |r, c| targets[(chunk[r], c)] - means[c]);
                if exact_reference {
                    gram += linalg::matmul(k.transpose(), k.as_ref());
                    rhs += linalg::matmul(k.transpose(), y.as_ref());
                } else {
                    // Only the lower triangle: the Cholesky factorisation reads nothing else.
                    linalg::add_gram_lower(&mut gram, k.as_ref());
                    linalg::matmul_add(&mut rhs, k.transpose(), y.as_ref());
                }
            }
            let kmm = kernel(&land, &land, signal);
            let trace: f64 = (0..m).map(|i| gram[(i, i)]).sum::<f64>() / m as f64;
            for j in 0..m {
                for i in j..m {
                    gram[(i, j)] += ridge * kmm[(i, j)];
                }
                gram[(j, j)] += LANDMARK_JITTER * trace.max(1e-300);
            }
            linalg::cholesky_in_place(&mut gram, "the Nystrom normal equations of a residual fit")?;
            linalg::cholesky_solve_in_place(&gram, &mut rhs);
            let mut resid = Mat::<f64>::zeros(test.len(), q);
            for (ci, chunk) in test.chunks(STREAM_ROWS).enumerate() {
                check_cancel(cancel)?;
                let k = kernel(&take_rows(scaled.as_ref(), chunk), &land, signal);
                let pred = linalg::matmul(k.as_ref(), rhs.as_ref());
                for (r, &t) in chunk.iter().enumerate() {
                    for c in 0..q {
                        resid[(ci * STREAM_ROWS + r, c)] =
                            targets[(t, c)] - means[c] - pred[(r, c)];
                    }
                }
            }
            Ok((test, resid))
        })
        .collect();
    let mut out = Mat::<f64>::zeros(n, q);
    for fold in per_fold {
        let (test, resid) = fold?;
        for (r, &t) in test.iter().enumerate() {
            for c in 0..q {
                out[(t, c)] = resid[(r, c)];
            }
        }
    }
    Ok(out)
}

/// The residuals of one side: z-scored features minus their out-of-fold fit on z (the centred
/// features when z has no columns).
pub struct SideResiduals {
    /// The z-scored features (the regression targets).
    pub features: Mat<f64>,
    pub resid: Mat<f64>,
}

/// Fits and cross-fits one side (`u` z-scored, z z-scored with no constant columns).
pub fn side_residuals(
    u: MatRef<'_, f64>,
    z: MatRef<'_, f64>,
    opts: &ResidualOptions,
    tag: u64,
) -> Result<SideResiduals> {
    side_residuals_cancellable(u, z, opts, tag, &AtomicBool::new(false))
}

/// [`side_residuals`] that returns [`FocusError::Interrupted`] soon after `cancel` is set
/// (polled before each GP fit and every chunk of the Nystrom passes).
pub fn side_residuals_cancellable(
    u: MatRef<'_, f64>,
    z: MatRef<'_, f64>,
    opts: &ResidualOptions,
    tag: u64,
    cancel: &AtomicBool,
) -> Result<SideResiduals> {
    let n = u.nrows();
    // Tag 0 is the x side (the tested input); the targets get only the random features.
    let cosines = if tag == 0 { opts.x_cosines } else { 0 };
    let feats = side_features(
        u,
        opts.extra_features,
        cosines,
        mix(opts.seed, 0xFEA7 ^ tag),
    );
    let (feats, _) = kernel::zscore(feats.as_ref());
    if z.ncols() == 0 {
        return Ok(SideResiduals {
            resid: feats.clone(),
            features: feats,
        });
    }
    let rows = pilot_rows(n, opts.pilot_size, mix(opts.seed, tag));
    let folds = fold_of_rows(n);
    // One GP fit per feature column: the columns differ in smoothness and noise share (the
    // cosine feature is much noisier than the variable itself), and one kernel with one shared
    // noise over-smooths the cleaner column; its regression error then biases the statistic.
    let columns: Vec<Result<Mat<f64>>> = (0..feats.ncols())
        .into_par_iter()
        .map(|c| {
            let col = feats.as_ref().subcols(c, 1);
            // The GP fit uses the whole pilot (its own subsample cap would undo a larger pilot).
            let gp_opts = GpOptions {
                seed: mix(mix(opts.seed, 0x6B ^ tag), c as u64),
                max_fit_samples: opts.gp.max_fit_samples.max(opts.pilot_size),
                ..opts.gp.clone()
            };
            let fit = fit_regression(z, col, &rows, &gp_opts, cancel)?;
            cross_fit_residuals(
                z,
                col,
                &fit,
                &folds,
                &Nystrom {
                    landmarks: opts.landmarks,
                    ridge: opts.ridge_scale * fit.hyper.noise_variance,
                    seed: mix(opts.seed, 0x1A ^ tag),
                    exact_reference: opts.exact_reference,
                },
                cancel,
            )
        })
        .collect();
    let mut resid = Mat::<f64>::zeros(n, feats.ncols());
    for (c, column) in columns.into_iter().enumerate() {
        let column = column?;
        for t in 0..n {
            resid[(t, c)] = column[(t, 0)];
        }
    }
    Ok(SideResiduals {
        features: feats,
        resid,
    })
}

/// Row bounds of `b` contiguous batches of floor or ceil n / b rows.
fn equal_bounds(n: usize, b: usize) -> Vec<usize> {
    (0..=b).map(|k| k * n / b).collect()
}

/// Row bounds of `b` batches made of whole episodes (`ends`: the row after each episode, the
/// last one n; at least b episodes): an episode closes its batch when adding the next one would
/// take the batch further from an equal share of the rows left, or when the episodes left are
/// only enough for the batches left.
pub fn episode_bounds(ends: &[usize], b: usize) -> Vec<usize> {
    let n = *ends.last().unwrap_or(&0);
    let mut bounds = vec![0];
    for (e, &end) in ends.iter().enumerate() {
        let last = *bounds.last().unwrap_or(&0);
        let left = b + 1 - bounds.len();
        if left == 1 || e + 1 == ends.len() {
            continue;
        }
        let target = (n - last) as f64 / left as f64;
        let next_len = (ends[e + 1] - last) as f64;
        let closer_now = ((end - last) as f64 - target).abs() <= (next_len - target).abs();
        if closer_now || ends.len() - e - 1 == left - 1 {
            bounds.push(end);
        }
    }
    bounds.push(n);
    bounds
}

/// Batch statistics of the rows of `r` between consecutive `bounds`: the means, or with
/// `scaled` the sums over sqrt(length) (equal variance for batches of unequal length).
fn batch_stats(r: MatRef<'_, f64>, bounds: &[usize], scaled: bool) -> Mat<f64> {
    let (b, p) = (bounds.len() - 1, r.ncols());
    let mut out = Mat::<f64>::zeros(b, p);
    for k in 0..b {
        let (lo, hi) = (bounds[k], bounds[k + 1]);
        let len = (hi - lo) as f64;
        for c in 0..p {
            let s: f64 = (lo..hi).map(|t| r[(t, c)]).sum();
            out[(k, c)] = if scaled { s / len.sqrt() } else { s / len };
        }
    }
    out
}

/// tau = var(batch statistics) / var(rows) (the means scaled by their mean length), the largest
/// over columns.
fn autocorr_time(r: MatRef<'_, f64>, row_var: &[f64], bounds: &[usize], scaled: bool) -> f64 {
    let n = r.nrows();
    let b = bounds.len() - 1;
    let means = batch_stats(r, bounds, scaled);
    let len = if scaled { 1.0 } else { n as f64 / b as f64 };
    let mut tau: f64 = 0.0;
    for c in 0..r.ncols() {
        if !(row_var[c] > 0.0) {
            continue;
        }
        let mu: f64 = (0..b).map(|k| means[(k, c)]).sum::<f64>() / b as f64;
        let v: f64 = (0..b).map(|k| (means[(k, c)] - mu).powi(2)).sum::<f64>() / (b as f64 - 1.0);
        tau = tau.max(len * v / row_var[c]);
    }
    tau.max(1.0)
}

/// Products of every x-residual column with every y-residual column and every weight column
/// (n x q_x q_y k; `weights` None: one weight of 1).
fn products(
    rx: MatRef<'_, f64>,
    ry: MatRef<'_, f64>,
    weights: Option<MatRef<'_, f64>>,
) -> Mat<f64> {
    let qy = ry.ncols();
    let pairs = rx.ncols() * qy;
    let k = weights.map_or(1, |w| w.ncols());
    Mat::from_fn(rx.nrows(), pairs * k, |t, c| {
        let (pair, w) = (c % pairs, c / pairs);
        let prod = rx[(t, pair / qy)] * ry[(t, pair % qy)];
        match weights {
            Some(wm) => prod * wm[(t, w)],
            None => prod,
        }
    })
}

/// The weight columns of the weighted products: 1, then tanh of each z column (z-scored), so
/// that one far row of a heavy-tailed z cannot dominate a batch mean.
fn z_weight_columns(z: MatRef<'_, f64>) -> Mat<f64> {
    Mat::from_fn(z.nrows(), 1 + z.ncols(), |t, c| {
        if c == 0 {
            1.0
        } else {
            z[(t, c - 1)].tanh()
        }
    })
}

/// The batch layout of the rows of `r`: (bounds, scaled, tau). With `episode_starts` holding at
/// least `min_batches` episodes the batches are whole episodes (sums over independent episodes
/// need no autocorrelation ladder); otherwise they are contiguous and the ladder sets their length.
fn batch_layout(
    r: MatRef<'_, f64>,
    max_batches: usize,
    episode_starts: Option<&[usize]>,
    min_batches: usize,
) -> (Vec<usize>, bool, f64) {
    let (n, p) = (r.nrows(), r.ncols());
    let mut row_var = vec![0.0; p];
    for c in 0..p {
        let mu: f64 = (0..n).map(|t| r[(t, c)]).sum::<f64>() / n as f64;
        row_var[c] = (0..n).map(|t| (r[(t, c)] - mu).powi(2)).sum::<f64>() / (n as f64 - 1.0);
    }
    match episode_starts.filter(|s| s.len() >= min_batches) {
        Some(starts) => {
            let ends: Vec<usize> = starts.iter().skip(1).copied().chain([n]).collect();
            let b = max_batches.max(min_batches).min(ends.len());
            let bounds = episode_bounds(&ends, b);
            let tau = autocorr_time(r, &row_var, &bounds, true);
            (bounds, true, tau)
        }
        None => {
            // Doubling ladder of batch lengths: stop at the first long enough for its own tau.
            let mut b = max_batches.min(n / 2).max(min_batches);
            let mut bounds = equal_bounds(n, b);
            let mut tau = autocorr_time(r, &row_var, &bounds, false);
            while (n as f64 / b as f64) < BATCH_AUTOCORR_TIMES * tau && b / 2 >= min_batches {
                b /= 2;
                bounds = equal_bounds(n, b);
                tau = autocorr_time(r, &row_var, &bounds, false);
            }
            (bounds, false, tau)
        }
    }
}

/// Per-column means of the batch statistics and their batch covariance (p x p).
fn batch_moments(means: MatRef<'_, f64>) -> (Vec<f64>, Mat<f64>) {
    let (b, p) = (means.nrows(), means.ncols());
    let mut mu = vec![0.0; p];
    for c in 0..p {
        mu[c] = (0..b).map(|k| means[(k, c)]).sum::<f64>() / b as f64;
    }
    let mut cov = Mat::<f64>::zeros(p, p);
    for i in 0..p {
        for j in 0..=i {
            let s: f64 = (0..b)
                .map(|k| (means[(k, i)] - mu[i]) * (means[(k, j)] - mu[j]))
                .sum::<f64>()
                / (b as f64 - 1.0);
            cov[(i, j)] = s;
            cov[(j, i)] = s;
        }
    }
    (mu, cov)
}

/// The batch-means test of E[R] = 0 with the chosen statistic (see the module documentation).
/// With one column both statistics are the same t test, F(1, b - 1), and the Hotelling path
/// computes it.
pub fn batch_test(
    r: MatRef<'_, f64>,
    max_batches: usize,
    episode_starts: Option<&[usize]>,
    statistic: BatchStatistic,
) -> Result<ResidualResult> {
    match statistic {
        BatchStatistic::StandardisedSum if r.ncols() > 1 => {
            batch_standardised_sum(r, max_batches, episode_starts)
        }
        _ => batch_hotelling(r, max_batches, episode_starts),
    }
}

/// The batch-means Hotelling test of E[R] = 0: batches as in [`batch_layout`] with at least
/// p + MIN_EXTRA_BATCHES of them.
pub fn batch_hotelling(
    r: MatRef<'_, f64>,
    max_batches: usize,
    episode_starts: Option<&[usize]>,
) -> Result<ResidualResult> {
    let p = r.ncols();
    let (bounds, scaled, tau) = batch_layout(r, max_batches, episode_starts, p + MIN_EXTRA_BATCHES);
    let b = bounds.len() - 1;
    let means = batch_stats(r, &bounds, scaled);
    let (mu, cov) = batch_moments(means.as_ref());
    let (vals, vecs) = linalg::symmetric_eigen(cov.as_ref(), true, "the batch-means covariance")?;
    let vecs = vecs.ok_or_else(|| FocusError::Numerical("eigenvectors missing".into()))?;
    let top = vals.iter().cloned().fold(0.0_f64, f64::max);
    if !(top > 0.0) || !top.is_finite() {
        return Ok(ResidualResult {
            autocorr_time: tau,
            batches: b,
            ..ResidualResult::INDEPENDENT
        });
    }
    let mut t2 = 0.0;
    let mut dof = 0usize;
    for (k, &lam) in vals.iter().enumerate() {
        if lam > COVARIANCE_RTOL * top {
            let proj: f64 = (0..p).map(|c| vecs[(c, k)] * mu[c]).sum();
            t2 += proj * proj / lam;
            dof += 1;
        }
    }
    t2 *= b as f64;
    let (d1, d2) = (dof as f64, (b - dof) as f64);
    let f = (d2 / (d1 * (b as f64 - 1.0))) * t2;
    let pvalue = f_survival(f, d1, d2);
    Ok(ResidualResult {
        pvalue,
        statistic: t2,
        autocorr_time: tau,
        batches: b,
        dof,
    })
}

/// The standardised-sum test of E[R] = 0: T = sum_c t_c^2 with t_c = sqrt(b) mean_c / sd_c over
/// the b batch statistics (batches as in [`batch_layout`], at least 1 + MIN_EXTRA_BATCHES).
///
/// Null: with normal batch means each t_c^2 is F(1, b - 1) and the columns are correlated
/// through the batch-means correlation C. For large b, T is sum_k lambda_k chi^2_1 with lambda
/// the eigenvalues of C (mean p, variance 2 tr C^2); T / p is referred to F(nu, b - 1) with
/// nu = p^2 / tr C^2 (Satterthwaite's matched variance; the F's shared denominator carries the
/// small-b spread of the variance estimates, and its mean d2 / (d2 - 2) is that of each t_c^2).
/// tr C^2 uses r^2 - (1 - r^2) / (b - 2) for each off-diagonal r^2, which removes most of the
/// upward bias of a squared sample correlation (b - 2 is its residual degrees of freedom).
/// Columns whose batch variance is below COVARIANCE_RTOL of the largest are dropped.
pub fn batch_standardised_sum(
    r: MatRef<'_, f64>,
    max_batches: usize,
    episode_starts: Option<&[usize]>,
) -> Result<ResidualResult> {
    let (bounds, scaled, tau) = batch_layout(r, max_batches, episode_starts, 1 + MIN_EXTRA_BATCHES);
    let b = bounds.len() - 1;
    let means = batch_stats(r, &bounds, scaled);
    let (mu, cov) = batch_moments(means.as_ref());
    let p = r.ncols();
    let top = (0..p).map(|c| cov[(c, c)]).fold(0.0_f64, f64::max);
    if !(top > 0.0) || !top.is_finite() {
        return Ok(ResidualResult {
            autocorr_time: tau,
            batches: b,
            ..ResidualResult::INDEPENDENT
        });
    }
    let kept: Vec<usize> = (0..p)
        .filter(|&c| cov[(c, c)] > COVARIANCE_RTOL * top)
        .collect();
    let bf = b as f64;
    let mut stat = 0.0;
    let mut trace_c2 = 0.0;
    for (a, &i) in kept.iter().enumerate() {
        stat += bf * mu[i] * mu[i] / cov[(i, i)];
        trace_c2 += 1.0;
        for &j in &kept[..a] {
            let r2 = cov[(i, j)] * cov[(i, j)] / (cov[(i, i)] * cov[(j, j)]);
            trace_c2 += 2.0 * (r2 - (1.0 - r2) / (bf - 2.0)).max(0.0);
        }
    }
    let dof = kept.len();
    let nu = (dof * dof) as f64 / trace_c2;
    let pvalue = f_survival(stat / dof as f64, nu, bf - 1.0);
    Ok(ResidualResult {
        pvalue,
        statistic: stat,
        autocorr_time: tau,
        batches: b,
        dof,
    })
}

/// P(F >= f) for F ~ F(d1, d2): the regularised incomplete beta I_{d2 / (d2 + d1 f)}(d2/2, d1/2).
pub fn f_survival(f: f64, d1: f64, d2: f64) -> f64 {
    if !(f > 0.0) || !f.is_finite() {
        return if f.is_infinite() { 0.0 } else { 1.0 };
    }
    let x = d2 / (d2 + d1 * f);
    statrs::function::beta::checked_beta_reg(d2 / 2.0, d1 / 2.0, x)
        .unwrap_or(1.0)
        .clamp(0.0, 1.0)
}

/// The residual test of one x side against several targets sharing z.
/// `x` and each target are z-scored (no constant columns); `z` z-scored, constant columns dropped.
pub fn residual_tests(
    x: MatRef<'_, f64>,
    targets: &[Option<MatRef<'_, f64>>],
    z: MatRef<'_, f64>,
    opts: &ResidualOptions,
    cancel: &AtomicBool,
) -> Result<Vec<ResidualResult>> {
    opts.check(x.nrows())?;
    let (rx, ry) = rayon::join(
        || side_residuals_cancellable(x, z, opts, 0, cancel),
        || {
            targets
                .par_iter()
                .enumerate()
                .map(|(j, t)| match t {
                    None => Ok(None),
                    Some(y) => {
                        side_residuals_cancellable(*y, z, opts, 1 + j as u64, cancel).map(Some)
                    }
                })
                .collect::<Vec<Result<Option<SideResiduals>>>>()
        },
    );
    let rx = rx?;
    let weights = (opts.z_weights && z.ncols() > 0).then(|| z_weight_columns(z));
    ry.into_iter()
        .map(|side| match side? {
            None => Ok(ResidualResult::INDEPENDENT),
            Some(side) => batch_test(
                products(
                    rx.resid.as_ref(),
                    side.resid.as_ref(),
                    weights.as_ref().map(|w| w.as_ref()),
                )
                .as_ref(),
                opts.max_batches,
                opts.episode_starts.as_deref(),
                opts.statistic,
            ),
        })
        .collect()
}

/// One residual test of x and y given z (raw inputs; rows are samples; z may have no columns).
pub fn residual_test(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    z: Option<MatRef<'_, f64>>,
    opts: &ResidualOptions,
) -> Result<ResidualResult> {
    residual_test_cancellable(x, y, z, opts, &AtomicBool::new(false))
}

/// [`residual_test`] that returns [`FocusError::Interrupted`] soon after `cancel` is set.
pub fn residual_test_cancellable(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    z: Option<MatRef<'_, f64>>,
    opts: &ResidualOptions,
    cancel: &AtomicBool,
) -> Result<ResidualResult> {
    let n = x.nrows();
    if y.nrows() != n || z.is_some_and(|z| z.nrows() != n) {
        return Err(FocusError::InvalidInput(
            "x, y and z must have the same number of rows".into(),
        ));
    }
    kernel::check_finite(x, "x")?;
    kernel::check_finite(y, "y")?;
    if let Some(z) = z {
        kernel::check_finite(z, "z")?;
    }
    opts.check(n)?;
    let (xs, x_const) = kernel::zscore(x);
    let (ys, y_const) = kernel::zscore(y);
    if x_const.len() == x.ncols() || y_const.len() == y.ncols() {
        return Ok(ResidualResult::INDEPENDENT);
    }
    let keep_x: Vec<usize> = (0..x.ncols()).filter(|c| !x_const.contains(c)).collect();
    let keep_y: Vec<usize> = (0..y.ncols()).filter(|c| !y_const.contains(c)).collect();
    let xs = kernel::select_columns(xs.as_ref(), &keep_x);
    let ys = kernel::select_columns(ys.as_ref(), &keep_y);
    let zs = match z {
        Some(z) => {
            let (zs, z_const) = kernel::zscore(z);
            let keep: Vec<usize> = (0..z.ncols()).filter(|c| !z_const.contains(c)).collect();
            kernel::select_columns(zs.as_ref(), &keep)
        }
        None => Mat::zeros(n, 0),
    };
    let out = residual_tests(xs.as_ref(), &[Some(ys.as_ref())], zs.as_ref(), opts, cancel)?;
    Ok(out[0])
}

/// Residual tests of input i of a temporal sweep against every target (z = the other inputs).
pub fn residual_sweep_input(
    data: &super::SweepData,
    i: usize,
    opts: &ResidualOptions,
) -> Result<Vec<ResidualResult>> {
    residual_sweep_input_cancellable(data, i, opts, &AtomicBool::new(false))
}

/// [`residual_sweep_input`] that returns [`FocusError::Interrupted`] soon after `cancel` is set.
pub fn residual_sweep_input_cancellable(
    data: &super::SweepData,
    i: usize,
    opts: &ResidualOptions,
    cancel: &AtomicBool,
) -> Result<Vec<ResidualResult>> {
    let p = data.problem(i);
    let x = data.xs.col(i).as_mat();
    residual_tests(x, &p.targets, p.z.as_ref(), opts, cancel)
}
