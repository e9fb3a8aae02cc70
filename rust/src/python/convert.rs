//! Conversion at the binding, done once per call: numpy arrays -> faer matrices, the Python
//! options objects (`focus_rs.DiscoverOptions`, `focus_rs.KCIOptions`) -> the core's option
//! types, and the core's sweep result -> the frozen `SweepResult` class.
//!
//! The Python side checks every option first, so that messages can name Python types; the
//! conversions here still refuse anything outside an enum's domain with `InvalidOptionError`
//! naming the option, so no unchecked value reaches the core.
use faer::Mat;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArray2};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;

use super::errors::{invalid_option, FocusError};
use crate::gp::GpOptions;
use crate::{
    CiTest, ConditioningRule, DiscoverOptions, KciOptions, NullDistribution, Structure, Target,
    ThresholdRule, WidthRule,
};

/// Copies a 2-D float64 numpy array (any strides) into a faer matrix.
pub(crate) fn to_mat(array: &PyReadonlyArray2<'_, f64>) -> Mat<f64> {
    let view = array.as_array();
    let (rows, cols) = view.dim();
    Mat::from_fn(rows, cols, |i, j| view[[i, j]])
}

/// Attribute `name` of an options object; a wrong type is a `TypeError` naming the option, a
/// value outside an enum's domain the conversion's own `InvalidOptionError`.
pub(crate) fn option_attribute<T>(options: &Bound<'_, PyAny>, name: &str) -> PyResult<T>
where
    T: for<'a, 'py> FromPyObject<'a, 'py, Error = PyErr>,
{
    let py = options.py();
    let value = options.getattr(name)?;
    value.extract::<T>().map_err(|err| {
        if err.is_instance_of::<PyTypeError>(py) {
            PyTypeError::new_err(format!("option {name}: {}", err.value(py)))
        } else {
            err
        }
    })
}

/// The name of an option given as a string (`TypeError` for anything else).
fn option_name(value: &Bound<'_, PyAny>, option: &str) -> PyResult<String> {
    value.extract::<String>().map_err(|_| {
        PyTypeError::new_err(format!(
            "{option} must be a str, got {}",
            value
                .get_type()
                .name()
                .map(|n| n.to_string())
                .unwrap_or_default()
        ))
    })
}

impl<'a, 'py> FromPyObject<'a, 'py> for ConditioningRule {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        let name = option_name(&obj, "rule")?;
        name.parse()
            .map_err(|err: crate::FocusError| invalid_option(obj.py(), err.to_string()))
    }
}

impl<'a, 'py> FromPyObject<'a, 'py> for Target {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        let name = option_name(&obj, "target")?;
        name.parse()
            .map_err(|err: crate::FocusError| invalid_option(obj.py(), err.to_string()))
    }
}

/// `kernel_width`: a rule name or a positive number (the width sigma, theta = 1 / sigma^2).
/// `"gp"` carries the default GP options; the seed is set from the options' own seed.
impl<'a, 'py> FromPyObject<'a, 'py> for WidthRule {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        if let Ok(name) = obj.extract::<String>() {
            return match name.as_str() {
                "auto" => Ok(WidthRule::Auto),
                "empirical" => Ok(WidthRule::Empirical),
                "median" => Ok(WidthRule::Median),
                "gp" => Ok(WidthRule::Gp(GpOptions::default())),
                other => Err(invalid_option(
                    obj.py(),
                    format!(
                        "kernel_width must be 'auto', 'empirical', 'median', 'gp' or a positive \
                         number, got {other:?}"
                    ),
                )),
            };
        }
        match obj.extract::<f64>() {
            Ok(width) => Ok(WidthRule::Manual(width)),
            Err(_) => Err(PyTypeError::new_err(
                "kernel_width must be a rule name (str) or a positive number",
            )),
        }
    }
}

/// The width rule with its GP seed (the seed of the options it came with).
fn seeded(width: WidthRule, seed: u64) -> WidthRule {
    match width {
        WidthRule::Gp(gp) => WidthRule::Gp(GpOptions { seed, ..gp }),
        other => other,
    }
}

/// The null distribution's name; `"spectral"` takes its draws from `null_samples`.
#[derive(Clone, Copy)]
enum NullName {
    Gamma,
    Spectral,
}

impl<'a, 'py> FromPyObject<'a, 'py> for NullName {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        match option_name(&obj, "null")?.as_str() {
            "gamma" => Ok(NullName::Gamma),
            "spectral" => Ok(NullName::Spectral),
            other => Err(invalid_option(
                obj.py(),
                format!("null must be 'gamma' or 'spectral', got {other:?}"),
            )),
        }
    }
}

/// The test of a sweep by name; the KCI options come from the rest of the options object.
#[derive(Clone, Copy)]
enum TestName {
    Kci,
    FisherZ,
}

impl<'a, 'py> FromPyObject<'a, 'py> for TestName {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        match option_name(&obj, "test")?.as_str() {
            "kci" => Ok(TestName::Kci),
            "fisherz" => Ok(TestName::FisherZ),
            other => Err(invalid_option(
                obj.py(),
                format!("test must be 'kci' or 'fisherz', got {other:?}"),
            )),
        }
    }
}

/// A threshold rule from its normalised form `(rule, level)`: level `None` for `"auto"` and
/// `"gap"`, a number in (0, 1) for `"fdr"` and `"alpha"` (the Python side fills the default
/// levels of a bare rule name).
impl<'a, 'py> FromPyObject<'a, 'py> for ThresholdRule {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        let (rule, level) = obj.extract::<(String, Option<f64>)>().map_err(|_| {
            PyTypeError::new_err("threshold must be given as a (rule, level or None) pair")
        })?;
        threshold_rule(obj.py(), &rule, level)
    }
}

/// The threshold rule named `rule` at `level` (needed by `"fdr"` and `"alpha"`).
pub(crate) fn threshold_rule(
    py: Python<'_>,
    rule: &str,
    level: Option<f64>,
) -> PyResult<ThresholdRule> {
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

/// The options of one KCI test, read from a `focus_rs.KCIOptions` (or any object with its
/// attributes: kernel_width, null, epsilon, null_samples, seed, exact_reference).
pub(crate) struct KciTestOptions(pub(crate) KciOptions);

impl<'a, 'py> FromPyObject<'a, 'py> for KciTestOptions {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        let seed: u64 = option_attribute(&obj, "seed")?;
        let width: WidthRule = option_attribute(&obj, "kernel_width")?;
        let null = match option_attribute::<NullName>(&obj, "null")? {
            NullName::Gamma => NullDistribution::Gamma,
            NullName::Spectral => NullDistribution::Spectral {
                samples: option_attribute(&obj, "null_samples")?,
            },
        };
        Ok(Self(KciOptions {
            width: seeded(width, seed),
            null,
            epsilon: option_attribute(&obj, "epsilon")?,
            seed,
            exact_reference: option_attribute(&obj, "exact_reference")?,
        }))
    }
}

/// The options of a sweep, read from a `focus_rs.DiscoverOptions`: test, rule, target,
/// `threshold_rule` (the normalised threshold), kernel_width, max_samples, repeats, seed,
/// n_jobs (None for all cores) and subtract_own_state.
pub(crate) struct SweepOptions(pub(crate) DiscoverOptions);

impl SweepOptions {
    /// The sweep's options with the null distribution, ridge and exactness of its KCI tests
    /// taken from `kci` (the kernel width and seed stay the sweep's own).
    pub(crate) fn with_kci_null(mut self, kci: Option<KciTestOptions>) -> Self {
        if let (CiTest::Kci(sweep), Some(KciTestOptions(given))) = (&mut self.0.test, kci) {
            sweep.null = given.null;
            sweep.epsilon = given.epsilon;
            sweep.exact_reference = given.exact_reference;
        }
        self
    }
}

impl<'a, 'py> FromPyObject<'a, 'py> for SweepOptions {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        let seed: u64 = option_attribute(&obj, "seed")?;
        let test = match option_attribute::<TestName>(&obj, "test")? {
            TestName::Kci => CiTest::Kci(KciOptions {
                width: seeded(option_attribute(&obj, "kernel_width")?, seed),
                seed,
                ..KciOptions::default()
            }),
            TestName::FisherZ => CiTest::FisherZ,
        };
        Ok(Self(DiscoverOptions {
            test,
            rule: option_attribute(&obj, "rule")?,
            target: option_attribute(&obj, "target")?,
            threshold: option_attribute(&obj, "threshold_rule")?,
            max_samples: option_attribute(&obj, "max_samples")?,
            repeats: option_attribute(&obj, "repeats")?,
            seed,
            n_jobs: option_attribute(&obj, "n_jobs")?,
            // None is the Python default ("on for the residual route only"), which this sweep
            // (the exact and subsample routes) resolves to off.
            subtract_own_state: option_attribute::<Option<bool>>(&obj, "subtract_own_state")?
                .unwrap_or(false),
        }))
    }
}

/// The outcome of a sweep (`_core.discover`), read-only. Matrices are (n_s + n_a, n_s): rows
/// the inputs at t (states then actions), columns the states at t+1.
#[pyclass(frozen, get_all, module = "focus_rs._core", name = "SweepResult")]
pub(crate) struct SweepResult {
    /// p-values (the median over sweeps when there are several).
    pvalues: Py<PyArray2<f64>>,
    /// Test statistics (the median over sweeps).
    statistics: Py<PyArray2<f64>>,
    /// Share of sweeps that kept each edge.
    edge_frequency: Py<PyArray2<f64>>,
    /// The edges.
    mask: Py<PyArray2<bool>>,
    /// p* (the median over sweeps).
    threshold: f64,
    /// (sweeps, n_s + n_a, n_s): each sweep's p-values.
    repeat_pvalues: Py<PyArray3<f64>>,
    /// Each sweep's p*.
    repeat_thresholds: Vec<f64>,
    /// Rows each sweep used.
    samples_per_sweep: usize,
    /// How many sweeps ran.
    sweeps: usize,
}

impl SweepResult {
    /// Moves the core's row-major vectors into numpy arrays.
    pub(crate) fn from_structure(py: Python<'_>, structure: Structure) -> PyResult<Self> {
        let (rows, cols) = (structure.n_inputs, structure.n_outputs);
        let shape_error = |what: &str| {
            FocusError::new_err(format!("internal error: {what} has the wrong length"))
        };
        let matrix = |values: Vec<f64>, what: &str| -> PyResult<Py<PyArray2<f64>>> {
            let array =
                Array2::from_shape_vec((rows, cols), values).map_err(|_| shape_error(what))?;
            Ok(array.into_pyarray(py).unbind())
        };
        let sweeps = structure.repeat_pvalues.len();
        let repeat_flat: Vec<f64> = structure.repeat_pvalues.into_iter().flatten().collect();
        let repeat = Array3::from_shape_vec((sweeps, rows, cols), repeat_flat)
            .map_err(|_| shape_error("repeat_pvalues"))?;
        let mask = Array2::from_shape_vec((rows, cols), structure.mask)
            .map_err(|_| shape_error("mask"))?;
        Ok(Self {
            pvalues: matrix(structure.pvalues, "pvalues")?,
            statistics: matrix(structure.statistics, "statistics")?,
            edge_frequency: matrix(structure.edge_frequency, "edge_frequency")?,
            mask: mask.into_pyarray(py).unbind(),
            threshold: structure.threshold,
            repeat_pvalues: repeat.into_pyarray(py).unbind(),
            repeat_thresholds: structure.repeat_thresholds,
            samples_per_sweep: structure.samples_used,
            sweeps,
        })
    }
}

#[pymethods]
impl SweepResult {
    fn __repr__(&self) -> String {
        format!(
            "SweepResult(sweeps={}, samples_per_sweep={}, threshold={})",
            self.sweeps, self.samples_per_sweep, self.threshold
        )
    }
}
