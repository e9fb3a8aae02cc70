//! The large-n route: a block KCI test that uses every row at a cost linear in n.
//!
//! Method (the B-test construction for the calibrated conditional KCI):
//! - Rows are laid out in `n_blocks = floor(n / block_size)` disjoint blocks by stride: row t goes
//!   to block t mod n_blocks. With rows in time order (a dataset of episodes laid end to end),
//!   the rows inside one block are `n_blocks` steps apart, and neighbouring blocks hold
//!   neighbouring time steps.
//! - The GP z-kernels (ARD length scales, signal, noise = KCI's epsilon, and the index column)
//!   of every regression are learned ONCE on a seeded pilot subsample and reused on every block.
//! - Each block gets the exact KCI statistic T_k = sum A o B (A = R_x K~x R_x, B = R_y K~y R_y)
//!   and its null moments (M_k, V_k) from the same trace identities as the exact test.
//! - Under the null the block statistics of independent rows are independent, so the sum
//!   S = sum T_k has mean sum M_k and variance sum V_k; p comes from the moment-matched Gamma.
//! - Serially dependent rows make neighbouring blocks' statistics correlated (the rows of block
//!   k and k + l are l time steps apart), which inflates the variance of S. The inflation factor
//!   F = 1 + 2 sum_l w_l r_l is estimated from the circular autocorrelation r_l of the
//!   standardised, demeaned block statistics u_k = (T_k - M_k) / sqrt(V_k) (Bartlett weights,
//!   lags up to sqrt(n_blocks)), clipped at 1; the Gamma null uses variance F sum V_k and the
//!   effective sample size reported is n / F. Demeaning keeps a true dependence (which shifts
//!   every u_k up) from being mistaken for serial correlation.
//!
//! Work is split into independent units (block k, input i): one A and one B per target.
//! Units are computed sequentially inside (faer's nested tasks use fixed blocks) and summed in
//! block order, so results are bit-identical for any thread count and for any backend that
//! computes the units separately (see `moments_for_units`).
//!
//! Memory: never an n x n matrix; per worker about 6 block_size^2 float64 (the z factor, K~x
//! and its solve, A, the target's regression factor, B when the target has no low-rank factor),
//! checked against the available memory before any work; plus O(n d) for the z-scored data.
use crate::conditioner::{gp_targets, index_coefficients};
use crate::error::{FocusError, Result};
use crate::gp::{self, GpHyper, GpOptions};
use crate::kernel;
use crate::linalg::{self, RegressionOperator};
use crate::null::gamma_pvalue;
use crate::options::{TestResult, MIN_ROWS};
use crate::rules::Target;
use faer::{Mat, MatRef};
use rand::seq::index::sample;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

pub mod residual;
#[cfg(test)]
mod tests;

/// Fewest blocks the route accepts: the serial-correlation estimate needs a sequence of blocks.
pub const MIN_BLOCKS: usize = 8;
/// Live block_size x block_size matrices per worker (see the module documentation).
pub const MATRICES_PER_WORKER: usize = 6;
/// Tolerance and rank cap of the low-rank target factor (as the exact test).
const TARGET_FACTOR_RTOL: f64 = 1e-10;
const TARGET_FACTOR_MAX_RANK: usize = 200;

/// Options of the block route.
#[derive(Debug, Clone)]
pub struct BlockOptions {
    /// Nominal rows per block (blocks get floor or ceil of n / n_blocks rows).
    pub block_size: usize,
    /// Rows of the seeded pilot subsample on which the GP hyperparameters are learned.
    pub pilot_size: usize,
    pub gp: GpOptions,
    pub seed: u64,
}

impl BlockOptions {
    pub fn new(block_size: usize, seed: u64) -> Self {
        Self {
            block_size,
            pilot_size: block_size,
            gp: GpOptions::default(),
            seed,
        }
    }

    /// Checks the options against n rows; returns the number of blocks.
    pub fn n_blocks(&self, n: usize) -> Result<usize> {
        if self.block_size < MIN_ROWS.max(20) {
            return Err(FocusError::InvalidOption(format!(
                "block_size must be >= 20, got {}",
                self.block_size
            )));
        }
        if self.pilot_size < 20 {
            return Err(FocusError::InvalidOption(format!(
                "pilot_size must be >= 20, got {}",
                self.pilot_size
            )));
        }
        let blocks = n / self.block_size;
        if blocks < MIN_BLOCKS {
            return Err(FocusError::InvalidOption(format!(
                "the block route needs at least {MIN_BLOCKS} blocks: {n} rows with block_size={} give {blocks}; \
                 use a smaller block_size or the exact test",
                self.block_size
            )));
        }
        Ok(blocks)
    }
}

/// SplitMix64 over (seed, tag): the pilot's and the GP subsample's seeds.
fn mix(seed: u64, tag: u64) -> u64 {
    let mut x = seed ^ tag.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Rows of block k: t = k, k + n_blocks, k + 2 n_blocks, ... (< n).
pub fn block_rows(n: usize, n_blocks: usize, k: usize) -> Vec<usize> {
    (k..n).step_by(n_blocks).collect()
}

/// The seeded pilot subsample (sorted rows), all rows when n <= pilot_size.
pub fn pilot_rows(n: usize, pilot_size: usize, seed: u64) -> Vec<usize> {
    if n <= pilot_size {
        return (0..n).collect();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, 0x9170));
    let mut idx = sample(&mut rng, n, pilot_size).into_vec();
    idx.sort_unstable();
    idx
}

fn take_rows(m: MatRef<'_, f64>, rows: &[usize]) -> Mat<f64> {
    Mat::from_fn(rows.len(), m.ncols(), |r, c| m[(rows[r], c)])
}

/// The least-squares index column u = (z b - mean) / sd learned on the pilot (see
/// `GpOptions::index_feature`): the direction is fitted once and applied to every block.
#[derive(Debug, Clone, PartialEq)]
pub struct IndexMap {
    pub coef: Vec<f64>,
    pub mean: f64,
    pub sd: f64,
}

/// The GP fit of one regression (one side of one test), learned on the pilot.
#[derive(Debug, Clone, PartialEq)]
pub struct SideFit {
    pub hyper: GpHyper,
    pub index: Option<IndexMap>,
}

impl SideFit {
    /// z with the index column appended (the inputs of the learned ARD kernel).
    fn kernel_inputs(&self, z: MatRef<'_, f64>) -> Mat<f64> {
        let d = z.ncols();
        match &self.index {
            None => z.to_owned(),
            Some(ix) => Mat::from_fn(z.nrows(), d + 1, |r, c| {
                if c < d {
                    z[(r, c)]
                } else {
                    let u: f64 = (0..d).map(|k| z[(r, k)] * ix.coef[k]).sum();
                    (u - ix.mean) / ix.sd
                }
            }),
        }
    }

    /// R = eps (Kz + eps I)^-1 on one block's z.
    fn regression(&self, z: MatRef<'_, f64>) -> Result<RegressionOperator> {
        let inputs = self.kernel_inputs(z);
        self.hyper.validate(inputs.ncols())?;
        let kz = gp::ard_kernel(inputs.as_ref(), &self.hyper);
        RegressionOperator::new(
            kz,
            self.hyper.noise_variance,
            "the regularised GP z kernel of a block (Kz + epsilon I)",
        )
    }

    /// Flat encoding: [d, lengthscales.., signal, noise, has_index, mean, sd, coef..].
    pub fn encode(&self) -> Vec<f64> {
        let h = &self.hyper;
        let mut v = vec![h.lengthscales.len() as f64];
        v.extend(&h.lengthscales);
        v.push(h.signal_variance);
        v.push(h.noise_variance);
        match &self.index {
            None => v.extend([0.0, 0.0, 1.0]),
            Some(ix) => {
                v.extend([1.0, ix.mean, ix.sd]);
                v.extend(&ix.coef);
            }
        }
        v
    }

    /// Inverse of [`SideFit::encode`]; errors name the problem instead of panicking.
    pub fn decode(v: &[f64]) -> Result<SideFit> {
        let bad = || FocusError::InvalidInput("fits: a malformed GP fit row".into());
        let d = *v.first().ok_or_else(bad)?;
        if !(d >= 1.0 && d.fract() == 0.0 && d < 1e6) {
            return Err(bad());
        }
        let d = d as usize;
        if v.len() < d + 6 {
            return Err(bad());
        }
        let hyper = GpHyper {
            lengthscales: v[1..=d].to_vec(),
            signal_variance: v[d + 1],
            noise_variance: v[d + 2],
        };
        let index = if v[d + 3] == 1.0 {
            let z_cols = d - 1;
            if v.len() < d + 6 + z_cols {
                return Err(bad());
            }
            Some(IndexMap {
                mean: v[d + 4],
                sd: v[d + 5],
                coef: v[d + 6..d + 6 + z_cols].to_vec(),
            })
        } else {
            None
        };
        let fit = SideFit { hyper, index };
        fit.hyper.validate(d)?;
        if !(fit.hyper.noise_variance > 0.0) {
            return Err(bad());
        }
        Ok(fit)
    }
}

/// Fits one regression on the pilot: GP targets of `data` (the test's own kernel targets),
/// the index direction from the leading target, then the GP marginal-likelihood fit.
fn fit_side(
    data: MatRef<'_, f64>,
    z: MatRef<'_, f64>,
    theta: f64,
    gp_opts: &GpOptions,
) -> Result<SideFit> {
    let targets = gp_targets(data, theta)?;
    let index = if gp_opts.index_feature {
        index_map(z, targets.col(0))?
    } else {
        None
    };
    let fit_inputs = SideFit {
        hyper: GpHyper {
            lengthscales: vec![],
            signal_variance: 1.0,
            noise_variance: 1.0,
        },
        index: index.clone(),
    }
    .kernel_inputs(z);
    let hyper = gp::fit_gp_hyper(fit_inputs.as_ref(), targets.as_ref(), gp_opts)?;
    if !(hyper.noise_variance > 0.0 && hyper.noise_variance.is_finite()) {
        return Err(FocusError::Numerical(format!(
            "GP fit returned a noise variance of {}",
            hyper.noise_variance
        )));
    }
    Ok(SideFit { hyper, index })
}

/// The least-squares index z b of `target` (ridge-stabilised), standardised on these rows;
/// None when z has one column or the index is constant.
fn index_map(z: MatRef<'_, f64>, target: faer::ColRef<'_, f64>) -> Result<Option<IndexMap>> {
    let (n, d) = (z.nrows(), z.ncols());
    let Some(b) = index_coefficients(z, target)? else {
        return Ok(None);
    };
    let coef: Vec<f64> = (0..d).map(|k| b[(k, 0)]).collect();
    let u: Vec<f64> = (0..n)
        .map(|i| (0..d).map(|k| z[(i, k)] * coef[k]).sum())
        .collect();
    let mean = u.iter().sum::<f64>() / n as f64;
    let var = u.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n as f64 - 1.0);
    if !(var > 1e-24) || !var.is_finite() {
        return Ok(None);
    }
    Ok(Some(IndexMap {
        coef,
        mean,
        sd: var.sqrt(),
    }))
}

/// One test family sharing x and z: the x side (x augmented with z / 2, as the exact test) and
/// the targets tested against it (None: a constant target, independent by definition).
pub struct Problem<'a> {
    /// [x, z / 2], z-scored on all rows.
    pub xaug: Mat<f64>,
    /// z, z-scored on all rows, constant columns dropped (0 columns: the unconditional test).
    pub z: Mat<f64>,
    pub targets: Vec<Option<MatRef<'a, f64>>>,
}

/// The learned fits of one problem: the x side and one per target (None for constant targets
/// or without z).
#[derive(Debug, Clone, PartialEq)]
pub struct ProblemFit {
    pub x: Option<SideFit>,
    pub targets: Vec<Option<SideFit>>,
}

/// Kernel precision of the blocks (the exact test's rule at the block's size).
fn block_theta(block_len: usize, d_z: usize) -> f64 {
    kernel::empirical_theta_kci(block_len, d_z.max(1))
}

/// Learns a problem's fits on the pilot rows. The x fit and the target fits are rayon tasks;
/// each fit is sequential and seeded, so the result does not depend on the schedule.
pub fn fit_problem(p: &Problem<'_>, n_blocks: usize, opts: &BlockOptions) -> Result<ProblemFit> {
    let n = p.xaug.nrows();
    if p.z.ncols() == 0 {
        return Ok(ProblemFit {
            x: None,
            targets: p.targets.iter().map(|_| None).collect(),
        });
    }
    let rows = pilot_rows(n, opts.pilot_size, opts.seed);
    let theta = block_theta(n / n_blocks, p.z.ncols());
    let zp = take_rows(p.z.as_ref(), &rows);
    let gp_opts = GpOptions {
        seed: mix(opts.seed, 0x6B),
        ..opts.gp.clone()
    };
    let (x, targets) = rayon::join(
        || {
            fit_side(
                take_rows(p.xaug.as_ref(), &rows).as_ref(),
                zp.as_ref(),
                theta,
                &gp_opts,
            )
        },
        || {
            p.targets
                .par_iter()
                .map(|t| match t {
                    None => Ok(None),
                    Some(y) => {
                        fit_side(take_rows(*y, &rows).as_ref(), zp.as_ref(), theta, &gp_opts)
                            .map(Some)
                    }
                })
                .collect::<Vec<Result<Option<SideFit>>>>()
        },
    );
    Ok(ProblemFit {
        x: Some(x?),
        targets: targets.into_iter().collect::<Result<Vec<_>>>()?,
    })
}

/// Block moments [T_k, M_k, V_k] of every target of a problem on block k.
/// A constant target gives [0, 0, 0] (p = 1 after aggregation).
pub fn block_moments(
    p: &Problem<'_>,
    fit: &ProblemFit,
    n_blocks: usize,
    k: usize,
) -> Result<Vec<[f64; 3]>> {
    let n = p.xaug.nrows();
    let rows = block_rows(n, n_blocks, k);
    let m = rows.len();
    let xb = take_rows(p.xaug.as_ref(), &rows);
    if p.z.ncols() == 0 {
        return unconditional_block(xb.as_ref(), p, &rows);
    }
    let zb = take_rows(p.z.as_ref(), &rows);
    let theta = block_theta(n / n_blocks, p.z.ncols());
    let x_fit = fit
        .x
        .as_ref()
        .ok_or_else(|| FocusError::InvalidInput("fits: the x fit is missing".into()))?;
    let rx = x_fit.regression(zb.as_ref())?;
    let mut kx = kernel::gaussian_kernel(xb.as_ref(), theta);
    kernel::center_in_place(&mut kx);
    let a = rx.sandwich_from_factor(linalg::jittered_factor(kx));
    drop(rx);
    let mut out = Vec::with_capacity(p.targets.len());
    for (t, target) in p.targets.iter().enumerate() {
        let (Some(y), Some(y_fit)) = (target, fit.targets.get(t).and_then(|f| f.as_ref())) else {
            out.push([0.0, 0.0, 0.0]);
            continue;
        };
        let yb = take_rows(*y, &rows);
        let ry = y_fit.regression(zb.as_ref())?;
        let max_rank = TARGET_FACTOR_MAX_RANK.min(m / 4);
        let (stat, mean, var_half) = match kernel::pivoted_cholesky_gaussian(
            yb.as_ref(),
            theta,
            TARGET_FACTOR_RTOL * m as f64,
            max_rank,
        ) {
            Some(mut g) => {
                kernel::center_columns_in_place(&mut g);
                linalg::fused_factor_sums(&a, &ry.apply(g.as_ref()))
            }
            None => {
                let mut ky = kernel::gaussian_kernel(yb.as_ref(), theta);
                kernel::center_in_place(&mut ky);
                let b = ry.sandwich_from_factor(linalg::jittered_factor(ky));
                linalg::fused_pair_sums(&a, &b)
            }
        };
        out.push([stat, mean, 2.0 * var_half]);
    }
    Ok(out)
}

/// HSIC block moments (no z): the exact unconditional test's statistic and Gamma moments.
fn unconditional_block(
    xb: MatRef<'_, f64>,
    p: &Problem<'_>,
    rows: &[usize],
) -> Result<Vec<[f64; 3]>> {
    let m = rows.len();
    let mf = m as f64;
    let centred = |d: MatRef<'_, f64>| {
        let mut k = kernel::gaussian_kernel(d, kernel::empirical_theta_hsic(m, d.ncols()));
        kernel::center_in_place(&mut k);
        let tr: f64 = (0..m).map(|t| k[(t, t)]).sum();
        let fro2: f64 = (0..m)
            .map(|j| k.col_as_slice(j).iter().map(|v| v * v).sum::<f64>())
            .sum();
        (k, tr, fro2)
    };
    let (kx, trx, frox) = centred(xb);
    Ok(p.targets
        .iter()
        .map(|t| match t {
            None => [0.0, 0.0, 0.0],
            Some(y) => {
                let (ky, try_, froy) = centred(take_rows(*y, rows).as_ref());
                let (stat, _, _) = linalg::fused_pair_sums(&kx, &ky);
                [stat, trx * try_ / mf, 2.0 * frox * froy / (mf * mf)]
            }
        })
        .collect())
}

/// The aggregated result of one test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BlockResult {
    pub test: TestResult,
    /// Variance inflation F >= 1 from the serial correlation of the block statistics.
    pub inflation: f64,
}

/// Sum over blocks (in block order) and the Gamma p-value under the inflated variance.
/// `moments[k]` are block k's [T_k, M_k, V_k].
pub fn aggregate(moments: &[[f64; 3]]) -> BlockResult {
    let (mut s, mut mean, mut var) = (0.0, 0.0, 0.0);
    for m in moments {
        s += m[0];
        mean += m[1];
        var += m[2];
    }
    if !(mean > 0.0 && var > 0.0) {
        return BlockResult {
            test: TestResult::INDEPENDENT,
            inflation: 1.0,
        };
    }
    let inflation = serial_inflation(moments);
    BlockResult {
        test: TestResult {
            statistic: s,
            pvalue: gamma_pvalue(s, mean, inflation * var),
        },
        inflation,
    }
}

/// F = max(1, 1 + 2 sum_{l=1..L} (1 - l / (L + 1)) r_l), r_l the circular lag-l autocorrelation
/// of u_k = (T_k - M_k) / sqrt(V_k) after removing its mean, L = ceil(sqrt(n_blocks)).
/// Block k and block k + l (mod n_blocks) hold rows l (or n_blocks - l) time steps apart, so
/// the circular sequence is the time-lag structure of the statistic.
pub fn serial_inflation(moments: &[[f64; 3]]) -> f64 {
    let k = moments.len();
    if k < MIN_BLOCKS {
        return 1.0;
    }
    let u: Vec<f64> = moments
        .iter()
        .map(|m| {
            if m[2] > 0.0 {
                (m[0] - m[1]) / m[2].sqrt()
            } else {
                0.0
            }
        })
        .collect();
    let mean = u.iter().sum::<f64>() / k as f64;
    let c: Vec<f64> = u.iter().map(|v| v - mean).collect();
    let c0: f64 = c.iter().map(|v| v * v).sum();
    if !(c0 > 0.0) {
        return 1.0;
    }
    let lags = ((k as f64).sqrt().ceil() as usize).min(k / 2);
    let mut f = 1.0;
    for l in 1..=lags {
        let cl: f64 = (0..k).map(|t| c[t] * c[(t + l) % k]).sum();
        f += 2.0 * (1.0 - l as f64 / (lags as f64 + 1.0)) * cl / c0;
    }
    if f.is_finite() {
        f.max(1.0)
    } else {
        1.0
    }
}

/// Errors with TooLarge when the workers' block matrices would not fit in memory.
pub fn check_block_memory(block_size: usize, workers: usize) -> Result<()> {
    crate::resources::check_memory(block_size + 1, MATRICES_PER_WORKER * workers.max(1))
}

/// Bytes of the block matrices of `workers` workers (the figure `check_block_memory` checks).
pub fn block_bytes(block_size: usize, workers: usize) -> u64 {
    crate::resources::bytes_for(block_size + 1, MATRICES_PER_WORKER, workers.max(1))
}

/// One block KCI test of x and y given z (rows are samples; z may have no columns).
pub fn block_kci_test(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    z: Option<MatRef<'_, f64>>,
    opts: &BlockOptions,
) -> Result<(BlockResult, usize)> {
    let n = x.nrows();
    kernel::check_test_data(x, y, z)?;
    let n_blocks = opts.n_blocks(n)?;
    check_block_memory(opts.block_size, rayon::current_num_threads())?;
    let (xs, x_const) = kernel::zscore(x);
    let (ys, y_const) = kernel::zscore(y);
    if x_const.len() == x.ncols() || y_const.len() == y.ncols() {
        return Ok((
            BlockResult {
                test: TestResult::INDEPENDENT,
                inflation: 1.0,
            },
            n_blocks,
        ));
    }
    let zs = match z {
        Some(z) => kernel::zscore_without_constant(z),
        None => Mat::zeros(n, 0),
    };
    let p = Problem {
        xaug: if zs.ncols() > 0 {
            kernel::hstack_scaled(xs.as_ref(), zs.as_ref(), 0.5)
        } else {
            xs
        },
        z: zs,
        targets: vec![Some(ys.as_ref())],
    };
    let fit = fit_problem(&p, n_blocks, opts)?;
    let per_block: Vec<Result<Vec<[f64; 3]>>> = (0..n_blocks)
        .into_par_iter()
        .map(|k| block_moments(&p, &fit, n_blocks, k))
        .collect();
    let mut moments = Vec::with_capacity(n_blocks);
    for b in per_block {
        moments.push(b?[0]);
    }
    Ok((aggregate(&moments), n_blocks))
}

/// The data of a temporal-rule sweep, z-scored on all rows: inputs X = [states, actions] and
/// targets (s' or s' - s; with `subtract_own_state`, s'_j - s_j for i != j).
pub struct SweepData {
    pub xs: Mat<f64>,
    pub x_const: Vec<usize>,
    pub ys: Mat<f64>,
    pub y_const: Vec<usize>,
    pub ds: Option<(Mat<f64>, Vec<usize>)>,
}

impl SweepData {
    pub fn new(
        states: MatRef<'_, f64>,
        actions: MatRef<'_, f64>,
        next_states: MatRef<'_, f64>,
        target: Target,
        subtract_own_state: bool,
    ) -> Result<SweepData> {
        let n = states.nrows();
        let n_s = states.ncols();
        if n_s == 0 || next_states.ncols() != n_s {
            return Err(FocusError::InvalidInput(
                "states and next_states need the same number (>= 1) of columns".into(),
            ));
        }
        if next_states.nrows() != n || (actions.ncols() > 0 && actions.nrows() != n) {
            return Err(FocusError::InvalidInput(
                "states, actions and next_states must have the same number of rows".into(),
            ));
        }
        kernel::check_finite(states, "states")?;
        kernel::check_finite(actions, "actions")?;
        kernel::check_finite(next_states, "next_states")?;
        let n_a = actions.ncols();
        let x = Mat::from_fn(n, n_s + n_a, |r, c| {
            if c < n_s {
                states[(r, c)]
            } else {
                actions[(r, c - n_s)]
            }
        });
        let y = Mat::from_fn(n, n_s, |r, c| match target {
            Target::Next => next_states[(r, c)],
            Target::Delta => next_states[(r, c)] - states[(r, c)],
        });
        let ds = subtract_own_state.then(|| {
            let d = Mat::from_fn(n, n_s, |r, c| y[(r, c)] - x[(r, c)]);
            kernel::zscore(d.as_ref())
        });
        let (xs, x_const) = kernel::zscore(x.as_ref());
        let (ys, y_const) = kernel::zscore(y.as_ref());
        Ok(SweepData {
            xs,
            x_const,
            ys,
            y_const,
            ds,
        })
    }

    pub fn n_inputs(&self) -> usize {
        self.xs.ncols()
    }

    pub fn n_outputs(&self) -> usize {
        self.ys.ncols()
    }

    /// The test family of input i under the temporal rule (z = the other inputs at t).
    pub fn problem(&self, i: usize) -> Problem<'_> {
        let n_x = self.n_inputs();
        let keep: Vec<usize> = (0..n_x)
            .filter(|&c| c != i && !self.x_const.contains(&c))
            .collect();
        let z = kernel::select_columns(self.xs.as_ref(), &keep);
        let xi = self.xs.col(i).as_mat();
        let xaug = if z.ncols() > 0 {
            kernel::hstack_scaled(xi, z.as_ref(), 0.5)
        } else {
            xi.to_owned()
        };
        let x_constant = self.x_const.contains(&i);
        let targets = (0..self.n_outputs())
            .map(|j| {
                if x_constant {
                    return None;
                }
                match &self.ds {
                    Some((d, dc)) if i != j => (!dc.contains(&j)).then(|| d.col(j).as_mat()),
                    _ => (!self.y_const.contains(&j)).then(|| self.ys.col(j).as_mat()),
                }
            })
            .collect();
        Problem { xaug, z, targets }
    }
}

/// The pilot fits of every input's problem (rayon across inputs; deterministic).
pub fn fit_sweep(
    data: &SweepData,
    n_blocks: usize,
    opts: &BlockOptions,
) -> Result<Vec<ProblemFit>> {
    (0..data.n_inputs())
        .into_par_iter()
        .map(|i| fit_problem(&data.problem(i), n_blocks, opts))
        .collect()
}

/// Block moments of the listed units (block k, input i): out[u][j] = [T, M, V] of target j.
/// The units are independent rayon tasks; `cancel` is polled before each, `tick` called after.
pub fn moments_for_units(
    data: &SweepData,
    fits: &[ProblemFit],
    n_blocks: usize,
    units: &[(usize, usize)],
    cancel: &(dyn Fn() -> bool + Sync),
    tick: &(dyn Fn() + Sync),
) -> Result<Vec<Vec<[f64; 3]>>> {
    let n_x = data.n_inputs();
    if fits.len() != n_x {
        return Err(FocusError::InvalidInput(format!(
            "fits: expected {n_x} input fits, got {}",
            fits.len()
        )));
    }
    for &(k, i) in units {
        if k >= n_blocks || i >= n_x {
            return Err(FocusError::InvalidInput(format!(
                "units: ({k}, {i}) is outside {n_blocks} blocks x {n_x} inputs"
            )));
        }
    }
    let problems: Vec<Problem<'_>> = (0..n_x).map(|i| data.problem(i)).collect();
    units
        .par_iter()
        .map(|&(k, i)| {
            if cancel() {
                return Err(FocusError::Interrupted);
            }
            let r = block_moments(&problems[i], &fits[i], n_blocks, k);
            tick();
            r
        })
        .collect()
}

/// Aggregates `moments[k][i][j]` (all blocks of all inputs) into row-major n_x x n_s results.
pub fn aggregate_sweep(
    moments: &[Vec<Vec<[f64; 3]>>],
    n_x: usize,
    n_s: usize,
) -> Result<Vec<BlockResult>> {
    let mut out = Vec::with_capacity(n_x * n_s);
    for i in 0..n_x {
        for j in 0..n_s {
            let mut seq = Vec::with_capacity(moments.len());
            for block in moments {
                let v = block.get(i).and_then(|row| row.get(j)).ok_or_else(|| {
                    FocusError::InvalidInput(
                        "moments: a block lacks an (input, target) entry".into(),
                    )
                })?;
                seq.push(*v);
            }
            out.push(aggregate(&seq));
        }
    }
    Ok(out)
}

/// The whole local block sweep: fits on the pilot, all units, aggregation.
pub fn block_sweep(
    data: &SweepData,
    opts: &BlockOptions,
    cancel: &(dyn Fn() -> bool + Sync),
    tick: &(dyn Fn() + Sync),
) -> Result<(Vec<BlockResult>, usize)> {
    let n = data.xs.nrows();
    let n_blocks = opts.n_blocks(n)?;
    check_block_memory(opts.block_size, rayon::current_num_threads())?;
    let fits = fit_sweep(data, n_blocks, opts)?;
    let n_x = data.n_inputs();
    let units: Vec<(usize, usize)> = (0..n_blocks)
        .flat_map(|k| (0..n_x).map(move |i| (k, i)))
        .collect();
    let flat = moments_for_units(data, &fits, n_blocks, &units, cancel, tick)?;
    let mut per_block: Vec<Vec<Vec<[f64; 3]>>> = vec![Vec::with_capacity(n_x); n_blocks];
    for (&(k, _), m) in units.iter().zip(flat) {
        per_block[k].push(m);
    }
    Ok((
        aggregate_sweep(&per_block, n_x, data.n_outputs())?,
        n_blocks,
    ))
}
