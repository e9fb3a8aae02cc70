//! The one mapping from core errors (`crate::error::FocusError`) to Python exceptions.
//!
//! `FocusError` is the base class; the other four classes also derive from the builtin exception
//! a Python user would catch (`ValueError`, `MemoryError`, `ArithmeticError`), so they are built
//! at import time with `type(name, (FocusError, builtin), namespace)` and cached per interpreter.
use pyo3::create_exception;
use pyo3::exceptions::{PyArithmeticError, PyException, PyMemoryError, PyValueError};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyTuple, PyType};

use crate::error::FocusError as CoreError;

create_exception!(
    focus_rs,
    FocusError,
    PyException,
    "Base class of every error raised by focus-rs."
);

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

pub(crate) fn invalid_input_type(py: Python<'_>) -> PyResult<Bound<'_, PyType>> {
    mixed_exception(
        py,
        &INVALID_INPUT,
        "InvalidInputError",
        py.get_type::<PyValueError>(),
        "Bad data: wrong shape or dtype, non-finite values, too few rows.",
    )
}

pub(crate) fn invalid_option_type(py: Python<'_>) -> PyResult<Bound<'_, PyType>> {
    mixed_exception(
        py,
        &INVALID_OPTION,
        "InvalidOptionError",
        py.get_type::<PyValueError>(),
        "An option value outside its domain; the message names the option.",
    )
}

pub(crate) fn too_large_type(py: Python<'_>) -> PyResult<Bound<'_, PyType>> {
    mixed_exception(
        py,
        &TOO_LARGE,
        "TooLargeError",
        py.get_type::<PyMemoryError>(),
        "The computation would not fit in memory; lower max_samples.",
    )
}

pub(crate) fn numerical_type(py: Python<'_>) -> PyResult<Bound<'_, PyType>> {
    mixed_exception(
        py,
        &NUMERICAL,
        "NumericalError",
        py.get_type::<PyArithmeticError>(),
        "A factorisation or optimisation failed on valid input.",
    )
}

/// The one place where core errors become Python exceptions.
pub(crate) fn to_pyerr(py: Python<'_>, err: CoreError) -> PyErr {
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

/// `InvalidOptionError` with `message` (which names the option).
pub(crate) fn invalid_option(py: Python<'_>, message: String) -> PyErr {
    to_pyerr(py, CoreError::InvalidOption(message))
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

/// A panic caught from the core: an allocation that failed (faer reports it by panicking)
/// is `TooLargeError`, anything else an internal error.
pub(crate) fn panic_to_pyerr(py: Python<'_>, payload: &(dyn std::any::Any + Send)) -> PyErr {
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

/// Adds the exception classes to the module.
pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("FocusError", py.get_type::<FocusError>())?;
    m.add("InvalidInputError", invalid_input_type(py)?)?;
    m.add("InvalidOptionError", invalid_option_type(py)?)?;
    m.add("TooLargeError", too_large_type(py)?)?;
    m.add("NumericalError", numerical_type(py)?)?;
    Ok(())
}
