//! Binding layer: converts types, releases the GIL, maps errors. No numerics here.
//!
//! Every call into the core runs on a scoped worker thread while the calling thread, with the
//! GIL released, waits on a channel and wakes every `POLL_INTERVAL` to re-acquire the GIL, feed
//! the progress callback and call `check_signals`; a pending Ctrl-C sets the cancel flag the core
//! polls between tests, and the original `KeyboardInterrupt` is re-raised once the worker stops.
//! A panic anywhere in the core is caught on the worker and becomes a `FocusError`.
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::Duration;

use faer::Mat;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::create_exception;
use pyo3::exceptions::{PyArithmeticError, PyException, PyMemoryError, PyValueError};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyTuple, PyType};

use crate::error::FocusError as CoreError;
use crate::gp::GpOptions;
use crate::{
    CiTest, ConditioningRule, DiscoverOptions, KciOptions, NullDistribution, Target, ThresholdRule,
    WidthRule,
};

create_exception!(
    focus_rs,
    FocusError,
    PyException,
    "Base class of every error raised by focus-rs."
);

/// How often the waiting thread re-acquires the GIL to check signals and report progress.
const POLL_INTERVAL: Duration = Duration::from_millis(50);

static INVALID_INPUT: PyOnceLock<Py<PyType>> = PyOnceLock::new();
static INVALID_OPTION: PyOnceLock<Py<PyType>> = PyOnceLock::new();
static TOO_LARGE: PyOnceLock<Py<PyType>> = PyOnceLock::new();
static NUMERICAL: PyOnceLock<Py<PyType>> = PyOnceLock::new();

/// A subclass of both `FocusError` and a builtin exception. `create_exception!` takes one base
/// only, so the class is built with `type(name, (FocusError, builtin), namespace)`.
fn mixed_exception<'py>(
    py: Python<'py>,
    cell: &'static PyOnceLock<Py<PyType>>,
    name: &str,
    builtin: Bound<'py, PyType>,
    doc: &str,
) -> PyResult<Bound<'py, PyType>> {
    let ty = cell.get_or_try_init(py, || -> PyResult<Py<PyType>> {
        let bases = PyTuple::new(py, [py.get_type::<FocusError>(), builtin])?;
        let namespace = PyDict::new(py);
        namespace.set_item("__module__", "focus_rs")?;
        namespace.set_item("__doc__", doc)?;
        let builtins = py.import("builtins")?;
        let created = builtins.getattr("type")?.call1((name, bases, namespace))?;
        Ok(created.cast_into::<PyType>()?.unbind())
    })?;
    Ok(ty.bind(py).clone())
}

fn invalid_input_type(py: Python<'_>) -> PyResult<Bound<'_, PyType>> {
    mixed_exception(
        py,
        &INVALID_INPUT,
        "InvalidInputError",
        py.get_type::<PyValueError>(),
        "Bad data: wrong shape or dtype, non-finite values, too few rows.",
    )
}

fn invalid_option_type(py: Python<'_>) -> PyResult<Bound<'_, PyType>> {
    mixed_exception(
        py,
        &INVALID_OPTION,
        "InvalidOptionError",
        py.get_type::<PyValueError>(),
        "An option value outside its domain; the message names the option.",
    )
}

fn too_large_type(py: Python<'_>) -> PyResult<Bound<'_, PyType>> {
    mixed_exception(
        py,
        &TOO_LARGE,
        "TooLargeError",
        py.get_type::<PyMemoryError>(),
        "The computation would not fit in memory; lower max_samples.",
    )
}

fn numerical_type(py: Python<'_>) -> PyResult<Bound<'_, PyType>> {
    mixed_exception(
        py,
        &NUMERICAL,
        "NumericalError",
        py.get_type::<PyArithmeticError>(),
        "A factorisation or optimisation failed on valid input.",
    )
}

/// The one place where core errors become Python exceptions.
fn to_pyerr(py: Python<'_>, err: CoreError) -> PyErr {
    let message = err.to_string();
    let ty = match err {
        CoreError::InvalidInput(_) => invalid_input_type(py),
        CoreError::InvalidOption(_) => invalid_option_type(py),
        CoreError::TooLarge(_) => too_large_type(py),
        CoreError::Numerical(_) => numerical_type(py),
        CoreError::Interrupted => {
            return pyo3::exceptions::PyKeyboardInterrupt::new_err(
                "focus-rs computation interrupted",
            )
        }
    };
    match ty {
        Ok(ty) => PyErr::from_type(ty, message),
        Err(creation_failed) => creation_failed,
    }
}

/// What the worker hands to the core: a cancel flag to poll and a counter of finished tests.
pub(crate) struct Control {
    cancel: AtomicBool,
    done: AtomicUsize,
    total: AtomicUsize,
}

impl Control {
    fn new(total: usize) -> Self {
        Self {
            cancel: AtomicBool::new(false),
            done: AtomicUsize::new(0),
            total: AtomicUsize::new(total),
        }
    }

    /// The core's progress callback: workers report out of order, so keep the maximum.
    fn report(&self, done: usize, total: usize) {
        self.total.store(total, Ordering::Relaxed);
        self.done.fetch_max(done, Ordering::Relaxed);
    }
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "unknown panic payload".to_string()
    }
}

/// Runs `job` on a worker thread without the GIL; see the module documentation.
/// `progress`, when given, is called as `progress(done, total)` on the calling thread whenever
/// the finished-test counter moved.
fn run_guarded<T, F>(
    py: Python<'_>,
    total: usize,
    progress: Option<&Bound<'_, PyAny>>,
    job: F,
) -> PyResult<T>
where
    T: Send,
    F: FnOnce(&Control) -> Result<T, CoreError> + Send,
{
    let control = Control::new(total);
    let (sender, receiver) = mpsc::sync_channel::<std::thread::Result<Result<T, CoreError>>>(1);
    std::thread::scope(|scope| -> PyResult<T> {
        let control_ref = &control;
        let spawned = std::thread::Builder::new()
            .name("focus-rs-worker".into())
            .spawn_scoped(scope, move || {
                let outcome = catch_unwind(AssertUnwindSafe(|| job(control_ref)));
                // The calling thread holds the receiver until this result arrives: the send cannot fail.
                let _ = sender.send(outcome);
            });
        if let Err(spawn_error) = spawned {
            return Err(FocusError::new_err(format!(
                "could not start a worker thread: {spawn_error}"
            )));
        }
        let mut receiver = receiver;
        let mut interrupt: Option<PyErr> = None;
        let mut last_reported = usize::MAX;
        let outcome = loop {
            let (back, received) = py.detach(move || {
                let received = receiver.recv_timeout(POLL_INTERVAL);
                (receiver, received)
            });
            receiver = back;
            if let Some(callback) = progress {
                let total = control.total.load(Ordering::Relaxed);
                let done = control.done.load(Ordering::Relaxed).min(total);
                if done != last_reported && interrupt.is_none() {
                    last_reported = done;
                    if let Err(callback_error) = callback.call1((done, total)) {
                        control.cancel.store(true, Ordering::Relaxed);
                        interrupt = Some(callback_error);
                    }
                }
            }
            match received {
                Ok(outcome) => break outcome,
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    if interrupt.is_none() {
                        if let Err(signal) = py.check_signals() {
                            control.cancel.store(true, Ordering::Relaxed);
                            interrupt = Some(signal);
                        }
                    }
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    break Ok(Err(CoreError::Numerical(
                        "the worker thread stopped without a result".into(),
                    )))
                }
            }
        };
        if let Some(err) = interrupt {
            return Err(err);
        }
        match outcome {
            Ok(Ok(value)) => Ok(value),
            Ok(Err(err)) => Err(to_pyerr(py, err)),
            Err(payload) => Err(panic_to_pyerr(py, payload.as_ref())),
        }
    })
}

/// Copies a 2-D float64 numpy array (any strides) into a faer matrix.
fn to_mat(array: &PyReadonlyArray2<'_, f64>) -> Mat<f64> {
    let view = array.as_array();
    let (rows, cols) = view.dim();
    Mat::from_fn(rows, cols, |i, j| view[[i, j]])
}

/// Runs a quick, single-threaded core call with the GIL held, turning a panic into `FocusError`.
fn guarded_inline<T>(py: Python<'_>, job: impl FnOnce() -> Result<T, CoreError>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(job)) {
        Ok(Ok(value)) => Ok(value),
        Ok(Err(err)) => Err(to_pyerr(py, err)),
        Err(payload) => Err(panic_to_pyerr(py, payload.as_ref())),
    }
}

/// A panic caught from the core: an allocation that failed (faer reports it by panicking)
/// is `TooLargeError`, anything else an internal error.
fn panic_to_pyerr(py: Python<'_>, payload: &(dyn std::any::Any + Send)) -> PyErr {
    let message = panic_message(payload);
    if message.to_ascii_lowercase().contains("alloc") {
        return to_pyerr(
            py,
            CoreError::TooLarge(format!(
                "a memory allocation failed inside the core ({message}); use a smaller max_samples, \
                 fewer conditioning columns or fewer n_jobs"
            )),
        );
    }
    FocusError::new_err(format!(
        "internal error in the focus-rs core (please report it): {message}"
    ))
}

fn invalid_option(py: Python<'_>, message: String) -> PyErr {
    to_pyerr(py, CoreError::InvalidOption(message))
}

/// `kernel_width`: a rule name or a positive number (the width sigma, theta = 1 / sigma^2).
fn parse_width(py: Python<'_>, value: &Bound<'_, PyAny>, seed: u64) -> PyResult<WidthRule> {
    if let Ok(name) = value.extract::<String>() {
        return match name.as_str() {
            "auto" => Ok(WidthRule::Auto),
            "empirical" => Ok(WidthRule::Empirical),
            "median" => Ok(WidthRule::Median),
            "gp" => Ok(WidthRule::Gp(GpOptions { seed, ..GpOptions::default() })),
            other => Err(invalid_option(
                py,
                format!("kernel_width must be 'auto', 'empirical', 'median', 'gp' or a positive number, got {other:?}"),
            )),
        };
    }
    match value.extract::<f64>() {
        Ok(width) => Ok(WidthRule::Manual(width)),
        Err(_) => Err(pyo3::exceptions::PyTypeError::new_err(
            "kernel_width must be a rule name (str) or a positive number",
        )),
    }
}

fn parse_null(py: Python<'_>, name: &str, samples: usize) -> PyResult<NullDistribution> {
    match name {
        "gamma" => Ok(NullDistribution::Gamma),
        "spectral" => Ok(NullDistribution::Spectral { samples }),
        other => Err(invalid_option(
            py,
            format!("null must be 'gamma' or 'spectral', got {other:?}"),
        )),
    }
}

fn parse_threshold(py: Python<'_>, rule: &str, level: Option<f64>) -> PyResult<ThresholdRule> {
    let level_of = |rule: &str| {
        level.ok_or_else(|| {
            invalid_option(
                py,
                format!("threshold rule {rule:?} needs a level in (0, 1)"),
            )
        })
    };
    match rule {
        "auto" => Ok(ThresholdRule::Auto),
        "gap" => Ok(ThresholdRule::Gap),
        "alpha" => Ok(ThresholdRule::Alpha(level_of(rule)?)),
        "fdr" => Ok(ThresholdRule::Fdr(level_of(rule)?)),
        other => Err(invalid_option(
            py,
            format!("threshold must be 'auto', 'gap', 'fdr' or 'alpha', got {other:?}"),
        )),
    }
}

fn parse_core_option<T: std::str::FromStr<Err = CoreError>>(
    py: Python<'_>,
    text: &str,
) -> PyResult<T> {
    text.parse::<T>().map_err(|err| to_pyerr(py, err))
}

/// One KCI test; returns (pvalue, statistic).
#[pyfunction]
#[pyo3(signature = (x, y, z, kernel_width, null, epsilon, null_samples, seed, exact_reference, n_jobs=None))]
#[allow(clippy::too_many_arguments)]
fn kci_test(
    py: Python<'_>,
    x: PyReadonlyArray2<'_, f64>,
    y: PyReadonlyArray2<'_, f64>,
    z: Option<PyReadonlyArray2<'_, f64>>,
    kernel_width: &Bound<'_, PyAny>,
    null: &str,
    epsilon: f64,
    null_samples: usize,
    seed: u64,
    exact_reference: bool,
    n_jobs: Option<usize>,
) -> PyResult<(f64, f64)> {
    let options = KciOptions {
        width: parse_width(py, kernel_width, seed)?,
        null: parse_null(py, null, null_samples)?,
        epsilon,
        seed,
        exact_reference,
    };
    let (x, y, z) = (to_mat(&x), to_mat(&y), z.as_ref().map(to_mat));
    let result = run_guarded(py, 1, None, move |control| {
        // One test's independent blocks are rayon tasks on this pool.
        let pool = crate::resources::worker_pool(crate::resources::resolve_workers(n_jobs))?;
        let result = pool.install(|| {
            crate::kci_test_cancellable(
                x.as_ref(),
                y.as_ref(),
                z.as_ref().map(|z| z.as_ref()),
                &options,
                &control.cancel,
            )
        })?;
        control.report(1, 1);
        Ok(result)
    })?;
    Ok((result.pvalue, result.statistic))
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
    let rule = parse_threshold(py, rule, level)?;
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

/// The FOCUS sweep; returns a dict of numpy arrays and counts (see `focus_rs.structure`).
#[pyfunction]
#[pyo3(signature = (
    states, actions, next_states, test, rule, target, threshold_rule, threshold_level, kernel_width,
    max_samples, repeats, seed, n_jobs, progress, subtract_own_state=false, null="gamma",
    null_samples=5000, epsilon=1e-3, exact_reference=false
))]
#[allow(clippy::too_many_arguments)]
fn discover<'py>(
    py: Python<'py>,
    states: PyReadonlyArray2<'py, f64>,
    actions: PyReadonlyArray2<'py, f64>,
    next_states: PyReadonlyArray2<'py, f64>,
    test: &str,
    rule: &str,
    target: &str,
    threshold_rule: &str,
    threshold_level: Option<f64>,
    kernel_width: &Bound<'py, PyAny>,
    max_samples: usize,
    repeats: usize,
    seed: u64,
    n_jobs: Option<usize>,
    progress: Option<Bound<'py, PyAny>>,
    subtract_own_state: bool,
    null: &str,
    null_samples: usize,
    epsilon: f64,
    exact_reference: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let ci_test = match test {
        "kci" => CiTest::Kci(KciOptions {
            width: parse_width(py, kernel_width, seed)?,
            null: parse_null(py, null, null_samples)?,
            epsilon,
            seed,
            exact_reference,
        }),
        "fisherz" => CiTest::FisherZ,
        other => {
            return Err(invalid_option(
                py,
                format!("test must be 'kci' or 'fisherz', got {other:?}"),
            ))
        }
    };
    let options = DiscoverOptions {
        test: ci_test,
        rule: parse_core_option::<ConditioningRule>(py, rule)?,
        target: parse_core_option::<Target>(py, target)?,
        threshold: parse_threshold(py, threshold_rule, threshold_level)?,
        max_samples,
        repeats,
        seed,
        n_jobs,
        subtract_own_state,
    };
    let (states, actions, next_states) = (to_mat(&states), to_mat(&actions), to_mat(&next_states));
    let n_cells = (states.ncols() + actions.ncols()) * states.ncols();
    let runs = if states.nrows() > max_samples {
        repeats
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
    let (rows, cols) = (structure.n_inputs, structure.n_outputs);
    let shape_error =
        |what: &str| FocusError::new_err(format!("internal error: {what} has the wrong length"));
    let matrix = |values: Vec<f64>, what: &str| {
        Array2::from_shape_vec((rows, cols), values).map_err(|_| shape_error(what))
    };
    let sweeps = structure.repeat_pvalues.len();
    let repeat_flat: Vec<f64> = structure.repeat_pvalues.into_iter().flatten().collect();
    let repeat = Array3::from_shape_vec((sweeps, rows, cols), repeat_flat)
        .map_err(|_| shape_error("repeat_pvalues"))?;
    let mask =
        Array2::from_shape_vec((rows, cols), structure.mask).map_err(|_| shape_error("mask"))?;
    let out = PyDict::new(py);
    out.set_item(
        "pvalues",
        matrix(structure.pvalues, "pvalues")?.into_pyarray(py),
    )?;
    out.set_item(
        "statistics",
        matrix(structure.statistics, "statistics")?.into_pyarray(py),
    )?;
    out.set_item(
        "edge_frequency",
        matrix(structure.edge_frequency, "edge_frequency")?.into_pyarray(py),
    )?;
    out.set_item("mask", mask.into_pyarray(py))?;
    out.set_item("threshold", structure.threshold)?;
    out.set_item("repeat_pvalues", repeat.into_pyarray(py))?;
    out.set_item("repeat_thresholds", structure.repeat_thresholds)?;
    out.set_item("samples_per_sweep", structure.samples_used)?;
    out.set_item("sweeps", sweeps)?;
    Ok(out)
}

#[cfg(feature = "test-hooks")]
/// Test hook: panics inside the guarded runner, so tests can check a core panic becomes
/// `FocusError` instead of aborting the interpreter.
#[pyfunction]
fn _panic_for_tests(py: Python<'_>) -> PyResult<()> {
    run_guarded(py, 0, None, |_control| -> Result<(), CoreError> {
        panic!("deliberate test panic")
    })
}

#[cfg(feature = "test-hooks")]
/// Test hook: a job that spins until cancelled (or `seconds` pass), reporting one tick per
/// 10 ms to `progress`, so tests can check Ctrl-C handling and progress forwarding.
#[pyfunction]
#[pyo3(signature = (seconds, progress=None))]
fn _spin_for_tests(
    py: Python<'_>,
    seconds: f64,
    progress: Option<Bound<'_, PyAny>>,
) -> PyResult<usize> {
    let ticks = (seconds.max(0.0) * 100.0) as usize;
    run_guarded(py, ticks, progress.as_ref(), move |control| {
        for tick in 0..ticks {
            if control.cancel.load(Ordering::Relaxed) {
                return Err(CoreError::Interrupted);
            }
            std::thread::sleep(Duration::from_millis(10));
            control.done.store(tick + 1, Ordering::Relaxed);
        }
        Ok(ticks)
    })
}

#[cfg(feature = "test-hooks")]
/// Test hook: raises the Python exception of each core error variant.
#[pyfunction]
fn _raise_for_tests(py: Python<'_>, variant: &str) -> PyResult<()> {
    let err = match variant {
        "InvalidInput" => CoreError::InvalidInput("bad input".into()),
        "InvalidOption" => CoreError::InvalidOption("bad option".into()),
        "TooLarge" => CoreError::TooLarge("too large".into()),
        "Numerical" => CoreError::Numerical("failed".into()),
        "Interrupted" => CoreError::Interrupted,
        other => return Err(PyValueError::new_err(format!("unknown variant {other:?}"))),
    };
    Err(to_pyerr(py, err))
}

#[cfg(feature = "test-hooks")]
/// Sum of all entries (test hook for the array conversion: strides, copies).
#[pyfunction]
fn _matrix_checksum(array: PyReadonlyArray2<'_, f64>) -> (usize, usize, f64) {
    let mat = to_mat(&array);
    let mut weighted = 0.0;
    for j in 0..mat.ncols() {
        for i in 0..mat.nrows() {
            weighted += mat[(i, j)] * ((i * mat.ncols() + j) as f64 + 1.0);
        }
    }
    (mat.nrows(), mat.ncols(), weighted)
}

#[cfg(feature = "test-hooks")]
/// Test hook: the GP negative log marginal likelihood of `targets` on `z` under the given
/// hyperparameters, and its gradient (log length scales, log signal, log noise), so the tests can
/// check it against an independent multivariate-normal density.
#[pyfunction]
fn _gp_nll_for_tests(
    py: Python<'_>,
    z: PyReadonlyArray2<'_, f64>,
    targets: PyReadonlyArray2<'_, f64>,
    lengthscales: Vec<f64>,
    signal_variance: f64,
    noise_variance: f64,
) -> PyResult<(f64, Vec<f64>)> {
    let (z, targets) = (to_mat(&z), to_mat(&targets));
    let hyper = crate::gp::GpHyper {
        lengthscales,
        signal_variance,
        noise_variance,
    };
    guarded_inline(py, || {
        crate::gp::gp_nll_and_grad(z.as_ref(), targets.as_ref(), &hyper)
    })
}

// large-n route: begin
#[path = "large_n/binding.rs"]
mod large_n_binding;
// large-n route: end

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("__version__", crate::VERSION)?;
    m.add("FocusError", py.get_type::<FocusError>())?;
    m.add("InvalidInputError", invalid_input_type(py)?)?;
    m.add("InvalidOptionError", invalid_option_type(py)?)?;
    m.add("TooLargeError", too_large_type(py)?)?;
    m.add("NumericalError", numerical_type(py)?)?;
    m.add("MIN_ROWS", crate::kci::MIN_ROWS)?;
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
    {
        m.add_function(wrap_pyfunction!(_panic_for_tests, m)?)?;
        m.add_function(wrap_pyfunction!(_spin_for_tests, m)?)?;
        m.add_function(wrap_pyfunction!(_raise_for_tests, m)?)?;
        m.add_function(wrap_pyfunction!(_matrix_checksum, m)?)?;
        m.add_function(wrap_pyfunction!(_gp_nll_for_tests, m)?)?;
    }
    large_n_binding::register(m)?;
    Ok(())
}
