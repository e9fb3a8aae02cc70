//! Binding of the large-n route (a child of the binding layer: it reuses its guarded runner).
//! No numerics here. The sweep is exposed as three steps so that a distributed backend can run
//! the units on other processes and get the same bits: `large_n_fit` (the pilot fits, an
//! opaque float64 matrix), `large_n_units` (block moments of (block, input) units) and
//! `large_n_aggregate`; `large_n_discover` runs the three locally in one call.
use super::{invalid_option, run_guarded, run_one_test, to_mat, worker_pool};
use crate::error::FocusError as CoreError;
use crate::large_n::residual::{self, BatchStatistic, ResidualOptions, ResidualResult};
use crate::large_n::{self, BlockOptions, ProblemFit, SideFit, SweepData};
use crate::Target;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyReadonlyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::atomic::Ordering;

fn parse_target(py: Python<'_>, target: &str) -> PyResult<Target> {
    match target {
        "next" => Ok(Target::Next),
        "delta" => Ok(Target::Delta),
        other => Err(invalid_option(
            py,
            format!("target must be 'next' or 'delta', got {other:?}"),
        )),
    }
}

/// The sweep's arrays and target (the attributes of a `focus_rs.large_n.LargeNSweep`).
#[derive(FromPyObject)]
struct SweepArgs<'py> {
    #[pyo3(attribute)]
    states: PyReadonlyArray2<'py, f64>,
    #[pyo3(attribute)]
    actions: PyReadonlyArray2<'py, f64>,
    #[pyo3(attribute)]
    next_states: PyReadonlyArray2<'py, f64>,
    #[pyo3(attribute)]
    target: String,
    #[pyo3(attribute)]
    subtract_own_state: bool,
}

/// The converted arrays of a sweep, owned so that the guarded job can build its data.
struct SweepMats {
    s: faer::Mat<f64>,
    a: faer::Mat<f64>,
    ns: faer::Mat<f64>,
    target: Target,
    subtract_own_state: bool,
}

impl SweepArgs<'_> {
    fn convert(&self, py: Python<'_>) -> PyResult<SweepMats> {
        Ok(SweepMats {
            s: to_mat(&self.states),
            a: to_mat(&self.actions),
            ns: to_mat(&self.next_states),
            target: parse_target(py, &self.target)?,
            subtract_own_state: self.subtract_own_state,
        })
    }
}

impl SweepMats {
    /// The sweep's z-scored data (one place for every entry point).
    fn data(&self) -> Result<SweepData, CoreError> {
        SweepData::new(
            self.s.as_ref(),
            self.a.as_ref(),
            self.ns.as_ref(),
            self.target,
            self.subtract_own_state,
        )
    }
}

fn block_options(
    block_size: usize,
    pilot_size: usize,
    seed: u64,
    gp_max_iter: usize,
) -> BlockOptions {
    let mut o = BlockOptions::new(block_size, seed);
    o.pilot_size = pilot_size;
    o.gp.max_iter = gp_max_iter;
    o
}

/// Fits as rows of a float64 matrix: row i * (1 + n_s) is input i's x fit, the next n_s rows
/// its target fits; column 0 = 1 when the row holds a fit, then the encoding, NaN padded.
fn encode_fits(fits: &[ProblemFit], n_s: usize) -> Array2<f64> {
    let mut rows: Vec<Option<Vec<f64>>> = Vec::new();
    for f in fits {
        rows.push(f.x.as_ref().map(SideFit::encode));
        for j in 0..n_s {
            rows.push(
                f.targets
                    .get(j)
                    .and_then(|t| t.as_ref())
                    .map(SideFit::encode),
            );
        }
    }
    let width = 1 + rows.iter().flatten().map(|r| r.len()).max().unwrap_or(0);
    let mut out = Array2::from_elem((rows.len(), width), f64::NAN);
    for (r, row) in rows.iter().enumerate() {
        out[[r, 0]] = if row.is_some() { 1.0 } else { 0.0 };
        if let Some(v) = row {
            for (c, x) in v.iter().enumerate() {
                out[[r, c + 1]] = *x;
            }
        }
    }
    out
}

fn decode_fits(m: &Array2<f64>, n_x: usize, n_s: usize) -> Result<Vec<ProblemFit>, CoreError> {
    if m.nrows() != n_x * (1 + n_s) {
        return Err(CoreError::InvalidInput(format!(
            "fits has {} rows; this data needs {} ({n_x} inputs x (1 + {n_s} targets))",
            m.nrows(),
            n_x * (1 + n_s)
        )));
    }
    let row = |r: usize| -> Result<Option<SideFit>, CoreError> {
        if m[[r, 0]] != 1.0 {
            return Ok(None);
        }
        let v: Vec<f64> = m.row(r).iter().skip(1).copied().collect();
        SideFit::decode(&v).map(Some)
    };
    (0..n_x)
        .map(|i| {
            let base = i * (1 + n_s);
            Ok(ProblemFit {
                x: row(base)?,
                targets: (0..n_s)
                    .map(|j| row(base + 1 + j))
                    .collect::<Result<Vec<_>, _>>()?,
            })
        })
        .collect()
}

/// Pilot GP fits of the temporal sweep on the block route; returns (fits, n_blocks).
#[pyfunction]
#[pyo3(signature = (sweep, block_size, pilot_size, seed, gp_max_iter=100, n_jobs=None))]
fn large_n_fit<'py>(
    py: Python<'py>,
    sweep: SweepArgs<'py>,
    block_size: usize,
    pilot_size: usize,
    seed: u64,
    gp_max_iter: usize,
    n_jobs: Option<usize>,
) -> PyResult<(Bound<'py, numpy::PyArray2<f64>>, usize)> {
    let opts = block_options(block_size, pilot_size, seed, gp_max_iter);
    let mats = sweep.convert(py)?;
    let (fits, n_blocks, n_s) = run_guarded(py, 1, None, move |_| {
        let data = mats.data()?;
        let n_blocks = opts.n_blocks(data.xs.nrows())?;
        let fits = worker_pool(n_jobs)?.install(|| large_n::fit_sweep(&data, n_blocks, &opts))?;
        Ok((fits, n_blocks, data.n_outputs()))
    })?;
    Ok((encode_fits(&fits, n_s).into_pyarray(py), n_blocks))
}

/// Block moments of the units (rows of `units`: block, input); returns (len(units), n_s, 3).
#[pyfunction]
#[pyo3(signature = (sweep, block_size, fits, units, n_jobs=None, progress=None))]
fn large_n_units<'py>(
    py: Python<'py>,
    sweep: SweepArgs<'py>,
    block_size: usize,
    fits: PyReadonlyArray2<'py, f64>,
    units: PyReadonlyArray2<'py, i64>,
    n_jobs: Option<usize>,
    progress: Option<Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, numpy::PyArray3<f64>>> {
    let opts = BlockOptions::new(block_size, 0);
    let mats = sweep.convert(py)?;
    let fits = fits.as_array().to_owned();
    let units_view = units.as_array();
    if units_view.ncols() != 2 {
        return Err(invalid_option(
            py,
            format!(
                "units must have 2 columns (block, input), got {}",
                units_view.ncols()
            ),
        ));
    }
    let mut unit_list = Vec::with_capacity(units_view.nrows());
    for r in 0..units_view.nrows() {
        let (k, i) = (units_view[[r, 0]], units_view[[r, 1]]);
        if k < 0 || i < 0 {
            return Err(invalid_option(
                py,
                format!("units row {r} has a negative index"),
            ));
        }
        unit_list.push((k as usize, i as usize));
    }
    let total = unit_list.len();
    let n_s = mats.s.ncols();
    let flat = run_guarded(py, total, progress.as_ref(), move |control| {
        let data = mats.data()?;
        let n_blocks = opts.n_blocks(data.xs.nrows())?;
        let fits = decode_fits(&fits, data.n_inputs(), data.n_outputs())?;
        let workers = crate::resources::resolve_workers(n_jobs);
        large_n::check_block_memory(block_size, workers)?;
        let done = std::sync::atomic::AtomicUsize::new(0);
        worker_pool(n_jobs)?.install(|| {
            large_n::moments_for_units(
                &data,
                &fits,
                n_blocks,
                &unit_list,
                &|| control.cancel.load(Ordering::Relaxed),
                &|| {
                    let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                    control.report(d, total);
                },
            )
        })
    })?;
    let values: Vec<f64> = flat
        .into_iter()
        .flat_map(|u| u.into_iter().flatten())
        .collect();
    let out = Array3::from_shape_vec((total, n_s, 3), values).map_err(|_| {
        super::FocusError::new_err("internal error: unit moments have the wrong length")
    })?;
    Ok(out.into_pyarray(py))
}

/// Aggregates block moments (n_blocks, n_x * n_s, 3) into a dict of (n_x, n_s) matrices:
/// pvalues, statistics, inflation.
#[pyfunction]
fn large_n_aggregate<'py>(
    py: Python<'py>,
    moments: numpy::PyReadonlyArray3<'py, f64>,
    n_inputs: usize,
    n_outputs: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let m = moments.as_array();
    let (n_blocks, cells, three) = m.dim();
    if cells != n_inputs * n_outputs || three != 3 {
        return Err(invalid_option(
            py,
            format!(
                "moments must have shape (n_blocks, {}, 3), got ({n_blocks}, {cells}, {three})",
                n_inputs * n_outputs
            ),
        ));
    }
    let per_block: Vec<Vec<Vec<[f64; 3]>>> = (0..n_blocks)
        .map(|k| {
            (0..n_inputs)
                .map(|i| {
                    (0..n_outputs)
                        .map(|j| {
                            let c = i * n_outputs + j;
                            [m[[k, c, 0]], m[[k, c, 1]], m[[k, c, 2]]]
                        })
                        .collect()
                })
                .collect()
        })
        .collect();
    let results = super::guarded_inline(py, || {
        large_n::aggregate_sweep(&per_block, n_inputs, n_outputs)
    })?;
    let shape = (n_inputs, n_outputs);
    let matrix = |f: &dyn Fn(&large_n::BlockResult) -> f64| {
        Array2::from_shape_vec(shape, results.iter().map(f).collect()).expect("n_x * n_s results")
    };
    let out = PyDict::new(py);
    out.set_item("pvalues", matrix(&|r| r.test.pvalue).into_pyarray(py))?;
    out.set_item("statistics", matrix(&|r| r.test.statistic).into_pyarray(py))?;
    out.set_item("inflation", matrix(&|r| r.inflation).into_pyarray(py))?;
    Ok(out)
}

/// One block KCI test; returns (pvalue, statistic, inflation, n_blocks).
#[pyfunction]
#[pyo3(signature = (x, y, z, block_size, pilot_size, seed, gp_max_iter=100, n_jobs=None))]
#[allow(clippy::too_many_arguments)]
fn large_n_kci_test(
    py: Python<'_>,
    x: PyReadonlyArray2<'_, f64>,
    y: PyReadonlyArray2<'_, f64>,
    z: Option<PyReadonlyArray2<'_, f64>>,
    block_size: usize,
    pilot_size: usize,
    seed: u64,
    gp_max_iter: usize,
    n_jobs: Option<usize>,
) -> PyResult<(f64, f64, f64, usize)> {
    let opts = block_options(block_size, pilot_size, seed, gp_max_iter);
    let (r, n_blocks) = run_one_test(py, &x, &y, z.as_ref(), n_jobs, move |x, y, z, _cancel| {
        large_n::block_kci_test(x, y, z, &opts)
    })?;
    Ok((r.test.pvalue, r.test.statistic, r.inflation, n_blocks))
}

/// Memory of the block matrices for `workers` workers, in bytes (what is checked).
#[pyfunction]
fn large_n_block_bytes(block_size: usize, workers: usize) -> u64 {
    large_n::block_bytes(block_size, workers)
}

/// The residual route's settings, passed from Python as one dict (`focus_rs.large_n`'s
/// `residual_settings`), so the single test and the sweep read them in one place.
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct ResidualSettings {
    landmarks: usize,
    pilot_size: usize,
    max_batches: usize,
    extra_features: usize,
    ridge_scale: f64,
    gp_max_iter: usize,
    episode_starts: Option<Vec<usize>>,
    /// "sum" (the standardised sum) or "hotelling".
    statistic: String,
    z_weights: bool,
    x_cosines: usize,
}

impl ResidualSettings {
    fn options(self, py: Python<'_>, seed: u64) -> PyResult<ResidualOptions> {
        let mut o = ResidualOptions::new(seed);
        o.landmarks = self.landmarks;
        o.pilot_size = self.pilot_size;
        o.max_batches = self.max_batches;
        o.extra_features = self.extra_features;
        o.ridge_scale = self.ridge_scale;
        o.gp.max_iter = self.gp_max_iter;
        o.episode_starts = self.episode_starts;
        o.statistic = match self.statistic.as_str() {
            "sum" => BatchStatistic::StandardisedSum,
            "hotelling" => BatchStatistic::Hotelling,
            other => {
                return Err(invalid_option(
                    py,
                    format!("statistic must be 'sum' or 'hotelling', got {other:?}"),
                ))
            }
        };
        o.z_weights = self.z_weights;
        o.x_cosines = self.x_cosines;
        Ok(o)
    }
}

fn residual_row(r: &ResidualResult) -> [f64; 5] {
    [
        r.pvalue,
        r.statistic,
        r.autocorr_time,
        r.batches as f64,
        r.dof as f64,
    ]
}

/// One residual test; returns [pvalue, statistic, autocorrelation time, batches, dof].
#[pyfunction]
#[pyo3(signature = (x, y, z, seed, settings, n_jobs=None))]
fn large_n_residual_test(
    py: Python<'_>,
    x: PyReadonlyArray2<'_, f64>,
    y: PyReadonlyArray2<'_, f64>,
    z: Option<PyReadonlyArray2<'_, f64>>,
    seed: u64,
    settings: ResidualSettings,
    n_jobs: Option<usize>,
) -> PyResult<[f64; 5]> {
    let opts = settings.options(py, seed)?;
    let r = run_one_test(py, &x, &y, z.as_ref(), n_jobs, move |x, y, z, cancel| {
        residual::residual_test_cancellable(x, y, z, &opts, cancel)
    })?;
    Ok(residual_row(&r))
}

/// Residual tests of the listed inputs of a temporal sweep against every target;
/// returns (len(inputs), n_s, 5): [pvalue, statistic, autocorrelation time, batches, dof].
#[pyfunction]
#[pyo3(signature = (sweep, inputs, seed, settings, n_jobs=None, progress=None))]
fn large_n_residual_sweep<'py>(
    py: Python<'py>,
    sweep: SweepArgs<'py>,
    inputs: Vec<i64>,
    seed: u64,
    settings: ResidualSettings,
    n_jobs: Option<usize>,
    progress: Option<Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, numpy::PyArray3<f64>>> {
    let opts = settings.options(py, seed)?;
    let mats = sweep.convert(py)?;
    let n_x = mats.s.ncols() + mats.a.ncols();
    let mut input_list = Vec::with_capacity(inputs.len());
    for &i in &inputs {
        if i < 0 || i as usize >= n_x {
            return Err(invalid_option(
                py,
                format!("inputs: {i} is outside the {n_x} inputs (states then actions)"),
            ));
        }
        input_list.push(i as usize);
    }
    let total = input_list.len();
    let n_s = mats.s.ncols();
    let rows = run_guarded(py, total, progress.as_ref(), move |control| {
        let data = mats.data()?;
        let done = std::sync::atomic::AtomicUsize::new(0);
        let pool = worker_pool(n_jobs)?;
        let mut out = Vec::with_capacity(total);
        for &i in &input_list {
            if control.cancel.load(Ordering::Relaxed) {
                return Err(CoreError::Interrupted);
            }
            out.push(pool.install(|| {
                residual::residual_sweep_input_cancellable(&data, i, &opts, &control.cancel)
            })?);
            let d = done.fetch_add(1, Ordering::Relaxed) + 1;
            control.report(d, total);
        }
        Ok(out)
    })?;
    let values: Vec<f64> = rows
        .iter()
        .flat_map(|row| row.iter().flat_map(residual_row))
        .collect();
    let out = Array3::from_shape_vec((total, n_s, 5), values).map_err(|_| {
        super::FocusError::new_err("internal error: residual results have the wrong length")
    })?;
    Ok(out.into_pyarray(py))
}

/// (features, residuals) of one side, n x q each.
#[cfg(feature = "test-hooks")]
type FeaturesAndResiduals<'py> = (
    Bound<'py, numpy::PyArray2<f64>>,
    Bound<'py, numpy::PyArray2<f64>>,
);

/// Test hook: the z-scored features of one side and their out-of-fold residuals (n x q each),
/// so a diagnostic can compare the fitted E[feature | z] with a generator's known one.
#[cfg(feature = "test-hooks")]
#[pyfunction]
fn _large_n_residual_side_for_tests<'py>(
    py: Python<'py>,
    u: PyReadonlyArray2<'py, f64>,
    z: PyReadonlyArray2<'py, f64>,
    seed: u64,
    tag: u64,
    settings: ResidualSettings,
) -> PyResult<FeaturesAndResiduals<'py>> {
    let opts = settings.options(py, seed)?;
    let (u, z) = (to_mat(&u), to_mat(&z));
    let (feats, resid) = run_guarded(py, 1, None, move |_control| {
        let (us, _) = crate::kernel::zscore(u.as_ref());
        let (zs, _) = crate::kernel::zscore(z.as_ref());
        let side = residual::side_residuals(us.as_ref(), zs.as_ref(), &opts, tag)?;
        Ok((side.features, side.resid))
    })?;
    let to_array = |m: &faer::Mat<f64>| {
        Array2::from_shape_fn((m.nrows(), m.ncols()), |(r, c)| m[(r, c)]).into_pyarray(py)
    };
    Ok((to_array(&feats), to_array(&resid)))
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(large_n_fit, m)?)?;
    m.add_function(wrap_pyfunction!(large_n_units, m)?)?;
    m.add_function(wrap_pyfunction!(large_n_aggregate, m)?)?;
    m.add_function(wrap_pyfunction!(large_n_kci_test, m)?)?;
    m.add_function(wrap_pyfunction!(large_n_block_bytes, m)?)?;
    m.add_function(wrap_pyfunction!(large_n_residual_test, m)?)?;
    m.add_function(wrap_pyfunction!(large_n_residual_sweep, m)?)?;
    #[cfg(feature = "test-hooks")]
    m.add_function(wrap_pyfunction!(_large_n_residual_side_for_tests, m)?)?;
    m.add("LARGE_N_MIN_BLOCKS", large_n::MIN_BLOCKS)?;
    Ok(())
}
