//! The FOCUS sweep: every (input i at t, state j at t+1) test over one data matrix in one call.
//!
//! Parallelism: rayon across tests on a local pool of `n_jobs` threads, and across the fixed
//! blocks of one test's products (the z and x factorisations, column blocks of the solves, row
//! blocks of R K R: nested rayon tasks on the same pool, so idle threads help the last rows);
//! faer sequential inside every task.
//! Every test's seed is derived from (seed, repeat, i, j) and results are collected by index,
//! so the output is bit-identical for any thread count.
//!
//! Sharing under the `temporal` rule (the default): for input i, x = X_i and z = X_{-i} are the
//! same for every target j, so R_i = eps (K~z + eps I)^-1 (held as its Cholesky factor) and
//! A_i = R_i K~x R_i are computed once per i; each target kernel K~y_j is computed once per j, as a pivoted-Cholesky factor Q_j when
//! one exists at residual trace <= 1e-10 n (the p-value moves by < 1e-6 in the tests), so
//! B_ij = (R_i Q_j)(R_i Q_j)^T costs O(n^2 r) per test. Live n x n matrices per worker: 3 (the
//! factor L_i of K~z + eps I, K~x overwritten by its factor and then by E, A_i) while building
//! A_i, then L_i and A_i, plus B_ij and its temporary when a target has no low-rank factor; the
//! memory check budgets 6.
//!
//! Subsampling with votes: when n > max_samples, `repeats` seeded subsamples of max_samples rows
//! (without replacement) are each tested and thresholded on their own; `edge_frequency` is the
//! share of repeats with the edge, `mask` the majority vote (frequency > 0.5), `pvalues` and
//! `statistics` the element-wise medians, `threshold` the median of the repeat thresholds
//! (informational: with several repeats the mask is the vote, not `pvalues <= threshold`).
//! When n <= max_samples there is one run on all rows whatever `repeats` says.
use crate::conditioner::{CenteredKernel, Conditioner, Regressed, RegressedInput};
use crate::error::{FocusError, Result};
use crate::fisherz::fisher_z_zscored;
use crate::kci;
use crate::kernel;
use crate::options::{KciOptions, TestResult, WidthRule, MIN_ROWS};
use crate::rules::{conditioning_columns, ConditioningRule, Target};
use crate::threshold::{choose_threshold, ThresholdRule};
use faer::{Mat, MatRef};
use rand::seq::index::sample;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// The conditional-independence test of the sweep.
#[derive(Debug, Clone)]
pub enum CiTest {
    Kci(KciOptions),
    /// Linear partial correlation (the paper's FOCUS(-KCI)).
    FisherZ,
}

/// Options of [`discover`].
#[derive(Debug, Clone)]
pub struct DiscoverOptions {
    pub test: CiTest,
    pub rule: ConditioningRule,
    pub target: Target,
    pub threshold: ThresholdRule,
    /// Rows per run; larger data are subsampled (>= 5).
    pub max_samples: usize,
    /// Seeded subsamples when n > max_samples (>= 1).
    pub repeats: usize,
    pub seed: u64,
    /// Worker threads; None = all available cores; Some(0) is rejected.
    pub n_jobs: Option<usize>,
    /// For i != j, test s'_j - s_j instead of s'_j: the same hypothesis whenever s_j is in Z
    /// (rules `temporal` and `all`), and an easier regression. Only with
    /// `Target::Next` and a rule other than `none` (else InvalidOption).
    pub subtract_own_state: bool,
}

impl Default for DiscoverOptions {
    fn default() -> Self {
        Self {
            test: CiTest::Kci(KciOptions::default()),
            rule: ConditioningRule::Temporal,
            target: Target::Next,
            threshold: ThresholdRule::Auto,
            max_samples: 2000,
            repeats: 1,
            seed: 0,
            n_jobs: None,
            subtract_own_state: false,
        }
    }
}

/// Result of [`discover`]. Matrices are row-major `n_inputs x n_outputs`: row i = input at t
/// (states then actions), column j = state j at t+1; entry (i, j) is at `i * n_outputs + j`.
#[derive(Debug, Clone, PartialEq)]
pub struct Structure {
    pub n_inputs: usize,
    pub n_outputs: usize,
    pub pvalues: Vec<f64>,
    pub statistics: Vec<f64>,
    pub mask: Vec<bool>,
    pub threshold: f64,
    pub edge_frequency: Vec<f64>,
    /// One p-matrix per repeat (row-major as above).
    pub repeat_pvalues: Vec<Vec<f64>>,
    pub repeat_thresholds: Vec<f64>,
    /// Rows used by each run.
    pub samples_used: usize,
}

/// Live n x n matrices per worker of a KCI test or sweep.
fn matrices_per_worker(test: &CiTest) -> usize {
    match test {
        CiTest::FisherZ => 0,
        CiTest::Kci(o) if o.exact_reference => kci::EXACT_PATH_MATRICES,
        CiTest::Kci(_) => kci::FAST_PATH_MATRICES,
    }
}

/// Estimated peak bytes of a sweep run on n rows with `workers` threads.
pub fn estimate_sweep_bytes(n: usize, workers: usize, test: &CiTest) -> u64 {
    bytes_for(n, matrices_per_worker(test), workers)
}

/// Largest accepted `max_samples`: 2^32 rows per sweep, far past any that fits in memory
/// (the memory check then names the size that does).
pub const MAX_SAMPLES: usize = 1 << 32;
/// Largest accepted `repeats` (subsample votes; more cannot change a majority vote usefully).
pub const MAX_REPEATS: usize = 100_000;
/// Largest accepted `n_jobs` (worker threads).
pub const MAX_JOBS: usize = 4096;

use crate::resources::{bytes_for, derive_seed};
pub use crate::resources::{check_memory, resolve_workers, worker_pool};

/// Runs the sweep. `cancel` is polled between tests (set it from a signal handler: the call
/// then returns Interrupted); `progress(done, total)` is called after every test from worker
/// threads, total = n_inputs * n_outputs * runs.
pub fn discover(
    states: MatRef<'_, f64>,
    actions: MatRef<'_, f64>,
    next_states: MatRef<'_, f64>,
    opts: &DiscoverOptions,
    cancel: &AtomicBool,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Structure> {
    let n = states.nrows();
    let n_s = states.ncols();
    let n_a = actions.ncols();
    if n_s == 0 {
        return Err(FocusError::InvalidInput(
            "states must have at least one column".into(),
        ));
    }
    if n_a > 0 && actions.nrows() != n {
        return Err(FocusError::InvalidInput(format!(
            "states has {n} rows but actions has {} rows",
            actions.nrows()
        )));
    }
    if next_states.nrows() != n {
        return Err(FocusError::InvalidInput(format!(
            "states has {n} rows but next_states has {} rows",
            next_states.nrows()
        )));
    }
    if next_states.ncols() != n_s {
        return Err(FocusError::InvalidInput(format!(
            "next_states must have {n_s} columns (as states), got {}",
            next_states.ncols()
        )));
    }
    kernel::check_finite(states, "states")?;
    kernel::check_finite(actions, "actions")?;
    kernel::check_finite(next_states, "next_states")?;
    validate(opts)?;
    if n < MIN_ROWS {
        return Err(FocusError::InvalidInput(format!(
            "states has {n} rows; the sweep needs at least {}",
            MIN_ROWS
        )));
    }
    let n_x = n_s + n_a;
    // X = [states, actions]; Y = next (or delta) targets.
    let x_all = Mat::from_fn(n, n_x, |r, c| {
        if c < n_s {
            states[(r, c)]
        } else {
            actions[(r, c - n_s)]
        }
    });
    let y_all = Mat::from_fn(n, n_s, |r, c| match opts.target {
        Target::Next => next_states[(r, c)],
        Target::Delta => next_states[(r, c)] - states[(r, c)],
    });
    if opts.target == Target::Delta {
        // s'_j - s_j of finite values can still overflow (values beyond about 1e308).
        kernel::check_finite(y_all.as_ref(), "next_states - states (target 'delta')")?;
    }
    let workers = resolve_workers(opts.n_jobs);
    let (runs, m) = if n > opts.max_samples {
        (opts.repeats, opts.max_samples)
    } else {
        (1, n)
    };
    // The exact-reference temporal path also caches the n_s full target kernels.
    let cached = match &opts.test {
        CiTest::Kci(k) if k.exact_reference && opts.rule == ConditioningRule::Temporal => n_s,
        _ => 0,
    };
    let busy = workers.min(n_x * n_s) as u64;
    let d_z_max = match opts.rule {
        ConditioningRule::Temporal => n_x - 1,
        ConditioningRule::All => n_x + n_s - 2,
        ConditioningRule::None => 0,
    };
    let per_test = match &opts.test {
        CiTest::Kci(k) => kci::test_bytes(m, d_z_max, k),
        CiTest::FisherZ => 0,
    };
    crate::resources::check_memory_bytes(
        m,
        per_test
            .saturating_mul(busy)
            .saturating_add(bytes_for(m, cached, 1)),
        &format!("{busy} concurrent tests of {m} rows with up to {d_z_max} conditioning columns"),
    )?;
    let pool = worker_pool(workers)?;
    let total = n_x * n_s * runs;
    let done = AtomicUsize::new(0);
    let mut repeat_p = Vec::with_capacity(runs);
    let mut repeat_s = Vec::with_capacity(runs);
    let mut repeat_t = Vec::with_capacity(runs);
    let mut repeat_m = Vec::with_capacity(runs);
    for run in 0..runs {
        let run_seed = derive_seed(opts.seed, 0xA11CE, run as u64, 0);
        let (xr, yr) = if m < n {
            let mut rng = ChaCha8Rng::seed_from_u64(run_seed);
            let mut idx = sample(&mut rng, n, m).into_vec();
            idx.sort_unstable();
            (
                Mat::from_fn(m, n_x, |r, c| x_all[(idx[r], c)]),
                Mat::from_fn(m, n_s, |r, c| y_all[(idx[r], c)]),
            )
        } else {
            (x_all.clone(), y_all.clone())
        };
        let ctx = SweepContext {
            opts,
            run_seed,
            cancel,
            progress,
            done: &done,
            total,
        };
        let results = pool.install(|| sweep(xr.as_ref(), yr.as_ref(), &ctx))?;
        let pv: Vec<f64> = results.iter().map(|r| r.pvalue).collect();
        let st: Vec<f64> = results.iter().map(|r| r.statistic).collect();
        let thr = choose_threshold(&pv, &opts.threshold)?;
        repeat_m.push(pv.iter().map(|&p| p <= thr).collect::<Vec<bool>>());
        repeat_p.push(pv);
        repeat_s.push(st);
        repeat_t.push(thr);
    }
    let cells = n_x * n_s;
    let median_of = |rows: &Vec<Vec<f64>>, k: usize| median(rows.iter().map(|r| r[k]).collect());
    let edge_frequency: Vec<f64> = (0..cells)
        .map(|k| repeat_m.iter().filter(|m| m[k]).count() as f64 / runs as f64)
        .collect();
    Ok(Structure {
        n_inputs: n_x,
        n_outputs: n_s,
        pvalues: (0..cells).map(|k| median_of(&repeat_p, k)).collect(),
        statistics: (0..cells).map(|k| median_of(&repeat_s, k)).collect(),
        mask: edge_frequency.iter().map(|&f| f > 0.5).collect(),
        threshold: median(repeat_t.clone()),
        edge_frequency,
        repeat_pvalues: repeat_p,
        repeat_thresholds: repeat_t,
        samples_used: m,
    })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    let k = v.len();
    if k % 2 == 1 {
        v[k / 2]
    } else {
        0.5 * (v[k / 2 - 1] + v[k / 2])
    }
}

fn validate(opts: &DiscoverOptions) -> Result<()> {
    if let CiTest::Kci(k) = &opts.test {
        k.validate()?;
    }
    opts.threshold.validate()?;
    if opts.max_samples < MIN_ROWS {
        return Err(FocusError::InvalidOption(format!(
            "max_samples must be >= {}, got {}",
            MIN_ROWS, opts.max_samples
        )));
    }
    if opts.max_samples > MAX_SAMPLES {
        return Err(FocusError::InvalidOption(format!(
            "max_samples must be <= {MAX_SAMPLES}, got {}",
            opts.max_samples
        )));
    }
    if opts.repeats == 0 || opts.repeats > MAX_REPEATS {
        return Err(FocusError::InvalidOption(format!(
            "repeats must be >= 1 and <= {MAX_REPEATS}, got {}",
            opts.repeats
        )));
    }
    if opts.n_jobs.is_some_and(|j| j == 0 || j > MAX_JOBS) {
        return Err(FocusError::InvalidOption(format!(
            "n_jobs must be >= 1 and <= {MAX_JOBS} (or None for all cores), got {:?}",
            opts.n_jobs
        )));
    }
    if opts.subtract_own_state
        && (opts.rule == ConditioningRule::None || opts.target == Target::Delta)
    {
        return Err(FocusError::InvalidOption(
            "subtract_own_state needs target 'next' and rule 'temporal' or 'all' (s_j must be conditioned on)".into(),
        ));
    }
    Ok(())
}

struct SweepContext<'a> {
    opts: &'a DiscoverOptions,
    run_seed: u64,
    cancel: &'a AtomicBool,
    progress: &'a (dyn Fn(usize, usize) + Sync),
    done: &'a AtomicUsize,
    total: usize,
}

impl SweepContext<'_> {
    fn check_cancel(&self) -> Result<()> {
        if self.cancel.load(Ordering::Relaxed) {
            Err(FocusError::Interrupted)
        } else {
            Ok(())
        }
    }
    fn tick(&self) {
        let d = self.done.fetch_add(1, Ordering::Relaxed) + 1;
        (self.progress)(d, self.total);
    }
    /// Whether the KCI test keeps constant z columns (never for Fisher z, which drops them).
    fn keeps_constant_z_columns(&self) -> bool {
        matches!(&self.opts.test, CiTest::Kci(k) if k.width.keeps_constant_z_columns())
    }
    fn test_seed(&self, i: usize, j: usize) -> u64 {
        derive_seed(self.run_seed, 0x7E57, i as u64, j as u64)
    }
}

/// The data of one run, z-scored and as given: inputs, targets, optional own-state-subtracted
/// targets.
struct Prepared<'a> {
    x: MatRef<'a, f64>,
    y: MatRef<'a, f64>,
    xs: Mat<f64>,
    x_const: Vec<usize>,
    ys: Mat<f64>,
    y_const: Vec<usize>,
    /// s'_j - s_j as given and z-scored (only with subtract_own_state).
    ds: Option<(Mat<f64>, Mat<f64>, Vec<usize>)>,
}

impl Prepared<'_> {
    /// The z-scored target column for test (i, j) and whether it is constant.
    fn target(&self, i: usize, j: usize) -> (MatRef<'_, f64>, bool) {
        match &self.ds {
            Some((_, d, dc)) if i != j => (d.col(j).as_mat(), dc.contains(&j)),
            _ => (self.ys.col(j).as_mat(), self.y_const.contains(&j)),
        }
    }
    fn uses_delta(&self, i: usize, j: usize) -> bool {
        self.ds.is_some() && i != j
    }
    /// Input i and the target of test (i, j) for an unconditional test.
    fn unconditional(&self, i: usize, j: usize) -> kci::Standardised<'_> {
        let y = match &self.ds {
            Some((d, _, _)) if i != j => d.col(j).as_mat(),
            _ => self.y.col(j).as_mat(),
        };
        kci::Standardised {
            xs: self.xs.col(i).as_mat(),
            ys: self.target(i, j).0,
            x: self.x.col(i).as_mat(),
            y,
        }
    }
}

/// All n_x * n_s tests on one data matrix (row-major results).
fn sweep(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    ctx: &SweepContext<'_>,
) -> Result<Vec<TestResult>> {
    let (n_x, n_s) = (x.ncols(), y.ncols());
    let (xs, x_const) = kernel::zscore(x);
    let (ys, y_const) = kernel::zscore(y);
    let ds = match ctx.opts.subtract_own_state {
        true => {
            let d = Mat::from_fn(x.nrows(), n_s, |r, c| y[(r, c)] - x[(r, c)]);
            // A difference of finite values can still overflow (values beyond about 1e308).
            kernel::check_finite(d.as_ref(), "next_states - states (subtract_own_state)")?;
            let (dz, d_const) = kernel::zscore(d.as_ref());
            Some((d, dz, d_const))
        }
        false => None,
    };
    let prep = Prepared {
        x,
        y,
        xs,
        x_const,
        ys,
        y_const,
        ds,
    };
    match (&ctx.opts.test, ctx.opts.rule) {
        (CiTest::Kci(k), ConditioningRule::Temporal) => temporal_kci(&prep, n_x, n_s, k, ctx),
        _ => {
            let cells: Vec<(usize, usize)> = (0..n_x)
                .flat_map(|i| (0..n_s).map(move |j| (i, j)))
                .collect();
            cells
                .par_iter()
                .map(|&(i, j)| {
                    ctx.check_cancel()?;
                    let r = single_cell(&prep, i, j, n_x, n_s, ctx)?;
                    ctx.tick();
                    Ok(r)
                })
                .collect()
        }
    }
}

/// z-scored conditioning matrix for (i, j); constant columns dropped unless the test keeps
/// them (see [`WidthRule::keeps_constant_z_columns`]).
fn conditioning_matrix(
    prep: &Prepared,
    i: usize,
    j: usize,
    n_x: usize,
    n_s: usize,
    ctx: &SweepContext<'_>,
) -> Mat<f64> {
    let (xc, yc) = conditioning_columns(ctx.opts.rule, i, j, n_x, n_s);
    let keep = ctx.keeps_constant_z_columns();
    let xc: Vec<usize> = xc
        .into_iter()
        .filter(|c| keep || !prep.x_const.contains(c))
        .collect();
    // t+1 variables in Z are the plain (or delta) targets of the run.
    let yc: Vec<usize> = yc
        .into_iter()
        .filter(|c| keep || !prep.y_const.contains(c))
        .collect();
    let n = prep.xs.nrows();
    Mat::from_fn(n, xc.len() + yc.len(), |r, c| {
        if c < xc.len() {
            prep.xs[(r, xc[c])]
        } else {
            prep.ys[(r, yc[c - xc.len()])]
        }
    })
}

/// One test of the generic path (rules `all` / `none`, and Fisher-z under any rule).
fn single_cell(
    prep: &Prepared,
    i: usize,
    j: usize,
    n_x: usize,
    n_s: usize,
    ctx: &SweepContext<'_>,
) -> Result<TestResult> {
    if prep.x_const.contains(&i) {
        return Ok(TestResult::INDEPENDENT);
    }
    let (yj, y_constant) = prep.target(i, j);
    if y_constant {
        return Ok(TestResult::INDEPENDENT);
    }
    let xi = prep.xs.col(i).as_mat();
    let z = conditioning_matrix(prep, i, j, n_x, n_s, ctx);
    match &ctx.opts.test {
        CiTest::FisherZ => fisher_z_zscored(xi, yj, z.as_ref()),
        CiTest::Kci(k) => {
            let mut o = k.clone();
            o.seed = ctx.test_seed(i, j);
            if z.ncols() == 0 {
                kci::unconditional_zscored(&prep.unconditional(i, j), &o, ctx.cancel)
            } else {
                kci::conditional_zscored(xi, yj, z.as_ref(), &o, ctx.cancel)
            }
        }
    }
}

/// A target kernel computed once per target for every input's test: the kernel, and its
/// precision when that depends on the conditioning set (see
/// [`Conditioner::z_dependent_target_theta`]); a test whose own precision differs builds its own.
struct SharedTarget {
    theta: Option<f64>,
    kernel: CenteredKernel,
}

/// The plain and (with subtract_own_state) delta kernel of one target.
type SharedTargets = (SharedTarget, Option<SharedTarget>);

/// The shared temporal KCI sweep: R_i, A_i once per i; target kernels once per j.
fn temporal_kci(
    prep: &Prepared,
    n_x: usize,
    n_s: usize,
    k: &KciOptions,
    ctx: &SweepContext<'_>,
) -> Result<Vec<TestResult>> {
    let shared = shared_target_kernels(prep, n_x, n_s, k, ctx);
    let per_i: Vec<Result<Vec<TestResult>>> = (0..n_x)
        .into_par_iter()
        .map(|i| temporal_row(prep, i, n_x, n_s, k, &shared, ctx))
        .collect();
    let mut out = Vec::with_capacity(n_x * n_s);
    for row in per_i {
        out.extend(row?);
    }
    Ok(out)
}

/// Target kernels once per target (plain and, with subtract_own_state, delta) under the
/// conditioning set of the typical input (no constant input column); none under the GP rule,
/// whose target regressions build their own kernels.
fn shared_target_kernels(
    prep: &Prepared,
    n_x: usize,
    n_s: usize,
    k: &KciOptions,
    ctx: &SweepContext<'_>,
) -> Vec<Option<SharedTargets>> {
    if matches!(k.width.resolved(), WidthRule::Gp(_)) {
        return (0..n_s).map(|_| None).collect();
    }
    let n = prep.xs.nrows();
    let dropped = match ctx.keeps_constant_z_columns() {
        true => 0,
        false => prep.x_const.len().min(n_x - 1),
    };
    let d_z_typical = (n_x - 1 - dropped).max(1);
    let typical_z = Mat::<f64>::zeros(n, d_z_typical);
    let conditioner = Conditioner::new(typical_z.as_ref(), k, ctx.run_seed);
    let shared = |target: MatRef<'_, f64>| SharedTarget {
        theta: conditioner.z_dependent_target_theta(),
        kernel: conditioner.target_kernel(target),
    };
    (0..n_s)
        .into_par_iter()
        .map(|j| {
            let plain = shared(prep.ys.col(j).as_mat());
            let delta = prep.ds.as_ref().map(|(_, d, _)| shared(d.col(j).as_mat()));
            Some((plain, delta))
        })
        .collect()
}

/// The n_s tests of input i under the temporal rule: one conditioner (R_i, A_i) for all.
fn temporal_row(
    prep: &Prepared,
    i: usize,
    n_x: usize,
    n_s: usize,
    k: &KciOptions,
    shared: &[Option<SharedTargets>],
    ctx: &SweepContext<'_>,
) -> Result<Vec<TestResult>> {
    ctx.check_cancel()?;
    let mut row = Vec::with_capacity(n_s);
    if prep.x_const.contains(&i) {
        for _ in 0..n_s {
            row.push(TestResult::INDEPENDENT);
            ctx.tick();
        }
        return Ok(row);
    }
    let xi = prep.xs.col(i).as_mat();
    let zs = conditioning_matrix(prep, i, 0, n_x, n_s, ctx);
    if zs.ncols() == 0 {
        for j in 0..n_s {
            ctx.check_cancel()?;
            let r = if prep.target(i, j).1 {
                TestResult::INDEPENDENT
            } else {
                let mut o = k.clone();
                o.seed = ctx.test_seed(i, j);
                kci::unconditional_zscored(&prep.unconditional(i, j), &o, ctx.cancel)?
            };
            row.push(r);
            ctx.tick();
        }
        return Ok(row);
    }
    let conditioner = Conditioner::new(zs.as_ref(), k, ctx.run_seed);
    let (input, gp_targets) = if matches!(k.width.resolved(), WidthRule::Gp(_)) {
        // The x fit and the n_s y fits of this row are independent rayon tasks, so idle threads
        // take a share of a row (7 rows on 2 threads would otherwise leave one idle).
        // Each fit is sequential and deterministic: results do not depend on the schedule.
        let (input, bs) = rayon::join(
            || conditioner.regress_input(xi, ctx.cancel),
            || {
                (0..n_s)
                    .into_par_iter()
                    .map(|j| {
                        ctx.check_cancel()?;
                        let (yj, yc) = prep.target(i, j);
                        if yc {
                            return Ok(None);
                        }
                        conditioner.regress_target(None, yj, ctx.cancel).map(Some)
                    })
                    .collect::<Vec<Result<Option<Regressed>>>>()
            },
        );
        (input?, Some(bs))
    } else {
        (conditioner.regress_input(xi, ctx.cancel)?, None)
    };
    let mut gp_targets = gp_targets.map(|bs| bs.into_iter());
    for j in 0..n_s {
        ctx.check_cancel()?;
        let b = match gp_targets.as_mut().and_then(Iterator::next) {
            Some(b) => b?,
            None => fixed_width_target(prep, &conditioner, &input, shared, i, j, ctx)?,
        };
        let r = match b {
            None => TestResult::INDEPENDENT,
            Some(b) => kci::conditional_from_ab(&input.a, &b, k, ctx.test_seed(i, j), ctx.cancel)?,
        };
        row.push(r);
        ctx.tick();
    }
    Ok(row)
}

/// B_ij under fixed widths: from the target's shared kernel when its precision fits this
/// conditioning set, else from a kernel of its own; None for a constant target.
fn fixed_width_target(
    prep: &Prepared,
    conditioner: &Conditioner<'_>,
    input: &RegressedInput,
    shared: &[Option<SharedTargets>],
    i: usize,
    j: usize,
    ctx: &SweepContext<'_>,
) -> Result<Option<Regressed>> {
    let (yj, yc) = prep.target(i, j);
    if yc {
        return Ok(None);
    }
    let cached = shared[j].as_ref().and_then(|(plain, delta)| {
        if prep.uses_delta(i, j) {
            delta.as_ref()
        } else {
            Some(plain)
        }
    });
    let b = match (cached, input.shared_regression()) {
        (Some(t), Some(r)) if t.theta == conditioner.z_dependent_target_theta() => {
            conditioner.regress_kernel(r, &t.kernel, ctx.cancel)?
        }
        _ => conditioner.regress_target(Some(input), yj, ctx.cancel)?,
    };
    Ok(Some(b))
}
