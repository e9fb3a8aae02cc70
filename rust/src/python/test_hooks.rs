//! Test hooks (the `test-hooks` cargo feature, built by scripts/test.sh, never in a wheel):
//! private functions through which the Python tests reach the guard, the error mapping and the
//! array conversion directly.
use std::sync::atomic::Ordering;
use std::time::Duration;

use numpy::PyReadonlyArray2;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use super::convert::to_mat;
use super::errors::to_pyerr;
use super::guard::{guarded_inline, run_guarded};
use crate::error::FocusError as CoreError;

/// Test hook: panics inside the guarded runner, so tests can check a core panic becomes
/// `FocusError` instead of aborting the interpreter.
#[pyfunction]
fn _panic_for_tests(py: Python<'_>) -> PyResult<()> {
    run_guarded(py, 0, None, |_control| -> Result<(), CoreError> {
        panic!("deliberate test panic")
    })
}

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

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(_panic_for_tests, m)?)?;
    m.add_function(wrap_pyfunction!(_spin_for_tests, m)?)?;
    m.add_function(wrap_pyfunction!(_raise_for_tests, m)?)?;
    m.add_function(wrap_pyfunction!(_matrix_checksum, m)?)?;
    m.add_function(wrap_pyfunction!(_gp_nll_for_tests, m)?)?;
    Ok(())
}
