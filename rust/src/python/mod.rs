//! The binding: `#[pyfunction]` wrappers only, no numerics. Each wrapper converts its
//! arguments (`convert`), runs the core under the guard (`guard`: GIL released, Ctrl-C polled,
//! panics caught) and maps errors in one place (`errors`).
mod convert;
mod errors;
mod guard;
#[cfg(feature = "test-hooks")]
mod test_hooks;

use faer::MatRef;
use numpy::{PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;
use std::sync::atomic::AtomicBool;

use crate::error::FocusError as CoreError;

use crate::{ThresholdRule, WidthRule};
use convert::{threshold_rule, KciTestOptions, SweepOptions, SweepResult};
// Also the helpers of the child module `large_n_binding` (reached there as `super::...`).
use convert::to_mat;
use errors::{invalid_option, FocusError};
use guard::{guarded_inline, run_guarded};

/// One KCI test under `options` (a `focus_rs.KCIOptions`); returns (pvalue, statistic).
#[pyfunction]
#[pyo3(signature = (x, y, z, options, n_jobs=None))]
fn kci_test(
    py: Python<'_>,
    x: PyReadonlyArray2<'_, f64>,
    y: PyReadonlyArray2<'_, f64>,
    z: Option<PyReadonlyArray2<'_, f64>>,
    options: KciTestOptions,
    n_jobs: Option<usize>,
) -> PyResult<(f64, f64)> {
    let options = options.0;
    let result = run_one_test(py, &x, &y, z.as_ref(), n_jobs, move |x, y, z, cancel| {
        crate::kci_test_cancellable(x, y, z, &options, cancel)
    })?;
    Ok((result.pvalue, result.statistic))
}

/// The rayon pool of `n_jobs` workers (None or -1: all cores) a binding runs its core call on.
fn worker_pool(n_jobs: Option<usize>) -> Result<rayon::ThreadPool, CoreError> {
    crate::resources::worker_pool(crate::resources::resolve_workers(n_jobs))
}

/// Runs one test of x and y given z under the guard on an `n_jobs` pool (one progress tick);
/// `test` gets the arrays and the cancel flag to poll. A test's independent blocks are rayon
/// tasks on that pool.
fn run_one_test<T, F>(
    py: Python<'_>,
    x: &PyReadonlyArray2<'_, f64>,
    y: &PyReadonlyArray2<'_, f64>,
    z: Option<&PyReadonlyArray2<'_, f64>>,
    n_jobs: Option<usize>,
    test: F,
) -> PyResult<T>
where
    T: Send,
    F: FnOnce(
            MatRef<'_, f64>,
            MatRef<'_, f64>,
            Option<MatRef<'_, f64>>,
            &AtomicBool,
        ) -> Result<T, CoreError>
        + Send,
{
    let (x, y, z) = (to_mat(x), to_mat(y), z.map(to_mat));
    run_guarded(py, 1, None, move |control| {
        let out = worker_pool(n_jobs)?.install(|| {
            test(
                x.as_ref(),
                y.as_ref(),
                z.as_ref().map(|z| z.as_ref()),
                &control.cancel,
            )
        })?;
        control.report(1, 1);
        Ok(out)
    })
}

/// One Fisher-z partial-correlation test; returns (pvalue, statistic).
#[pyfunction]
#[pyo3(signature = (x, y, z))]
fn fisher_z_test(
    py: Python<'_>,
    x: PyReadonlyArray2<'_, f64>,
    y: PyReadonlyArray2<'_, f64>,
    z: Option<PyReadonlyArray2<'_, f64>>,
) -> PyResult<(f64, f64)> {
    let (x, y, z) = (to_mat(&x), to_mat(&y), z.as_ref().map(to_mat));
    let result = guarded_inline(py, || {
        crate::fisher_z_test(x.as_ref(), y.as_ref(), z.as_ref().map(|z| z.as_ref()))
    })?;
    Ok((result.pvalue, result.statistic))
}

/// p* of a threshold rule for a flat list of p-values.
#[pyfunction]
#[pyo3(signature = (pvalues, rule, level))]
fn choose_threshold(
    py: Python<'_>,
    pvalues: PyReadonlyArray1<'_, f64>,
    rule: &str,
    level: Option<f64>,
) -> PyResult<f64> {
    let rule = threshold_rule(py, rule, level)?;
    let values: Vec<f64> = pvalues.as_array().iter().copied().collect();
    guarded_inline(py, || crate::choose_threshold(&values, &rule))
}

/// The rule `threshold="auto"` stands for, as (name, level or None).
#[pyfunction]
fn auto_threshold_rule() -> (&'static str, Option<f64>) {
    match ThresholdRule::Auto.resolved() {
        ThresholdRule::Gap => ("gap", None),
        ThresholdRule::Alpha(a) => ("alpha", Some(a)),
        ThresholdRule::Fdr(q) => ("fdr", Some(q)),
        ThresholdRule::Auto => ("auto", None),
    }
}

/// The rule `kernel_width="auto"` stands for, as (name, width or None).
#[pyfunction]
fn auto_width_rule() -> (&'static str, Option<f64>) {
    match WidthRule::Auto.resolved() {
        WidthRule::Empirical => ("empirical", None),
        WidthRule::Median => ("median", None),
        WidthRule::Manual(w) => ("manual", Some(w)),
        WidthRule::Gp(_) => ("gp", None),
        WidthRule::Auto => ("auto", None),
    }
}

/// The FOCUS sweep under `options` (a `focus_rs.DiscoverOptions`); `progress(done, total)`
/// is called as tests finish. `kci` (a `focus_rs.KCIOptions`), when given, sets the null
/// distribution, ridge and exactness of the sweep's KCI tests (default: `KciOptions`'s, the
/// Gamma null at the reference ridge); its kernel width and seed are not used.
#[pyfunction]
#[pyo3(signature = (states, actions, next_states, options, progress=None, kci=None))]
fn discover<'py>(
    py: Python<'py>,
    states: PyReadonlyArray2<'py, f64>,
    actions: PyReadonlyArray2<'py, f64>,
    next_states: PyReadonlyArray2<'py, f64>,
    options: SweepOptions,
    progress: Option<Bound<'py, PyAny>>,
    kci: Option<KciTestOptions>,
) -> PyResult<SweepResult> {
    let options = options.with_kci_null(kci).0;
    let (states, actions, next_states) = (to_mat(&states), to_mat(&actions), to_mat(&next_states));
    let n_cells = (states.ncols() + actions.ncols()) * states.ncols();
    let runs = if states.nrows() > options.max_samples {
        options.repeats
    } else {
        1
    };
    let structure = run_guarded(
        py,
        n_cells.saturating_mul(runs),
        progress.as_ref(),
        move |control| {
            crate::discover(
                states.as_ref(),
                actions.as_ref(),
                next_states.as_ref(),
                &options,
                &control.cancel,
                &|done, total| control.report(done, total),
            )
        },
    )?;
    SweepResult::from_structure(py, structure)
}

#[path = "../large_n/binding.rs"]
mod large_n_binding;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", crate::VERSION)?;
    errors::register(m)?;
    m.add_class::<SweepResult>()?;
    m.add("MIN_ROWS", crate::options::MIN_ROWS)?;
    m.add("MAX_NULL_SAMPLES", crate::null::MAX_NULL_SAMPLES)?;
    m.add("MAX_SAMPLES", crate::batch::MAX_SAMPLES)?;
    m.add("MAX_REPEATS", crate::batch::MAX_REPEATS)?;
    m.add("MAX_JOBS", crate::batch::MAX_JOBS)?;
    m.add_function(wrap_pyfunction!(kci_test, m)?)?;
    m.add_function(wrap_pyfunction!(fisher_z_test, m)?)?;
    m.add_function(wrap_pyfunction!(choose_threshold, m)?)?;
    m.add_function(wrap_pyfunction!(auto_threshold_rule, m)?)?;
    m.add_function(wrap_pyfunction!(auto_width_rule, m)?)?;
    m.add_function(wrap_pyfunction!(discover, m)?)?;
    #[cfg(feature = "test-hooks")]
    test_hooks::register(m)?;
    large_n_binding::register(m)?;
    Ok(())
}
