"""Bad input to kci_test / discover_structure: clear errors naming the array and the problem;
accepted variants (non-contiguous, float32, int, 1-D, zero action columns) give the same answer."""

import numpy as np
import pytest

import focus_rs
from focus_rs import (
    FocusError,
    InvalidInputError,
    InvalidOptionError,
    NumericalError,
    TooLargeError,
    discover_structure,
    kci_test,
)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(5)
    n = 120
    states = rng.normal(size=(n, 2))
    actions = rng.normal(size=(n, 1))
    next_states = np.column_stack([np.tanh(states[:, 0]) + 0.3 * actions[:, 0], states[:, 1]]) + 0.1 * rng.normal(
        size=(n, 2)
    )
    return states, actions, next_states


FAST = {"kernel_width": "empirical", "threshold": "alpha"}


def test_exception_hierarchy():
    assert issubclass(InvalidInputError, FocusError) and issubclass(InvalidInputError, ValueError)
    assert issubclass(InvalidOptionError, FocusError) and issubclass(InvalidOptionError, ValueError)
    assert issubclass(TooLargeError, FocusError) and issubclass(TooLargeError, MemoryError)
    assert issubclass(NumericalError, FocusError) and issubclass(NumericalError, ArithmeticError)
    assert issubclass(FocusError, Exception)
    assert focus_rs.errors.FocusError is focus_rs._core.FocusError


@pytest.mark.parametrize(
    "variant, expected",
    [
        ("InvalidInput", InvalidInputError),
        ("InvalidOption", InvalidOptionError),
        ("TooLarge", TooLargeError),
        ("Numerical", NumericalError),
        ("Interrupted", KeyboardInterrupt),
    ],
)
def test_each_core_error_maps_to_one_exception(variant, expected, core_hooks):
    with pytest.raises(expected):
        core_hooks._raise_for_tests(variant)


def test_a_core_panic_becomes_focus_error(core_hooks):
    with pytest.raises(FocusError, match="internal error"):
        core_hooks._panic_for_tests()


@pytest.mark.parametrize("array", ["states", "actions", "next_states"])
@pytest.mark.parametrize("bad_value, word", [(np.nan, "NaN"), (np.inf, r"\+inf"), (-np.inf, "-inf")])
def test_non_finite_values_name_array_row_and_column(data, array, bad_value, word):
    arrays = dict(zip(["states", "actions", "next_states"], (a.copy() for a in data)))
    column = arrays[array].shape[1] - 1
    arrays[array][17, column] = bad_value
    with pytest.raises(InvalidInputError, match=rf"{array} contains {word} at row 17, column {column}"):
        discover_structure(**arrays, **FAST)


def test_non_finite_in_kci_test_names_z():
    rng = np.random.default_rng(0)
    x, y, z = rng.normal(size=(3, 50, 2))
    z[3, 1] = np.nan
    with pytest.raises(InvalidInputError, match="z contains NaN at row 3, column 1"):
        kci_test(x, y, z)


def test_mismatched_row_counts(data):
    states, actions, next_states = data
    with pytest.raises(InvalidInputError, match="row counts differ.*actions has 119"):
        discover_structure(states, actions[:-1], next_states, **FAST)
    with pytest.raises(InvalidInputError, match="row counts differ.*y has 40"):
        kci_test(states[:, 0], states[:40, 1])


def test_next_states_width_must_match(data):
    states, actions, next_states = data
    with pytest.raises(InvalidInputError, match=r"next_states must have one column per state dimension \(2"):
        discover_structure(states, actions, next_states[:, :1], **FAST)


@pytest.mark.parametrize("array, shape", [("states", ()), ("next_states", (120, 2, 1)), ("actions", (120, 1, 1, 1))])
def test_wrong_dimensionality(data, array, shape):
    arrays = dict(zip(["states", "actions", "next_states"], data))
    arrays[array] = np.zeros(shape) if shape else np.float64(1.0)
    with pytest.raises(InvalidInputError, match=rf"{array} must be 2-D .* got a {len(shape)}-d array"):
        discover_structure(**arrays, **FAST)


@pytest.mark.parametrize("bad", [np.array([["a", "b"]] * 120), np.zeros((120, 2), dtype=complex), None, "abc"])
def test_non_numeric_dtypes(data, bad):
    states, actions, next_states = data
    with pytest.raises(TypeError, match="states"):
        discover_structure(bad, actions, next_states, **FAST)


def test_object_arrays_are_rejected():
    with pytest.raises(TypeError, match="x must hold numbers"):
        kci_test(np.array([object()] * 20), np.zeros(20))


def test_too_few_rows(data):
    states, actions, next_states = data
    with pytest.raises(InvalidInputError, match=r"at least \d+ rows.*got 3"):
        discover_structure(states[:3], actions[:3], next_states[:3], **FAST)
    with pytest.raises(InvalidInputError, match=r"at least \d+ rows.*got 2"):
        kci_test([1.0, 2.0], [3.0, 1.0])


def test_too_large_says_so_and_suggests_max_samples(monkeypatch):
    # The memory figure is injected, so the check does not depend on the host's memory: 64 MiB
    # holds neither 6 matrices of 2000 x 2000 (183 MiB) nor a 3000-row sweep.
    monkeypatch.setenv("FOCUS_RS_MEMORY_BYTES", str(64 << 20))
    rng = np.random.default_rng(0)
    states = rng.normal(size=(3000, 2))
    with pytest.raises(
        TooLargeError, match=r"max_samples=\d+ or fewer.*FOCUS_RS_MEMORY_BYTES|FOCUS_RS_MEMORY_BYTES.*max_samples"
    ):
        discover_structure(states, None, states, max_samples=3000, **FAST)
    with pytest.raises(TooLargeError, match="memory"):
        kci_test(states[:2000, 0], states[:2000, 1], kernel_width="empirical")
    # The GP fit's pairwise arrays count too: 400 rows but a 1000-wide z need ~0.6 GiB.
    z = rng.normal(size=(400, 1000))
    monkeypatch.setenv("FOCUS_RS_MEMORY_BYTES", str(400 << 20))
    with pytest.raises(TooLargeError, match="1000 conditioning columns"):
        kci_test(states[:400, 0], states[:400, 1], z, kernel_width="gp")
    assert kci_test(states[:400, 0], states[:400, 1], z, kernel_width="empirical").pvalue > 0


@pytest.mark.parametrize(
    "option, value, error",
    [
        ("test", "pearson", InvalidOptionError),
        ("rule", "markov", InvalidOptionError),
        ("target", "previous", InvalidOptionError),
        ("kernel_width", "silverman", InvalidOptionError),
        ("kernel_width", -1.0, InvalidOptionError),
        ("kernel_width", float("nan"), InvalidOptionError),
        ("kernel_width", [1.0], TypeError),
        ("threshold", "bonferroni", InvalidOptionError),
        ("max_samples", 0, InvalidOptionError),
        ("max_samples", 100.5, TypeError),
        ("repeats", 0, InvalidOptionError),
        # Counts past their documented bounds: a named error, not OverflowError at the binding.
        ("max_samples", 2**70, InvalidOptionError),
        ("repeats", 2**70, InvalidOptionError),
        ("n_jobs", 2**70, InvalidOptionError),
        ("seed", -1, InvalidOptionError),
        ("n_jobs", 0, InvalidOptionError),
        ("n_jobs", "2", TypeError),
        ("names", ["a", "b"], InvalidOptionError),
        ("progress", "yes", TypeError),
    ],
)
def test_invalid_discover_options_are_rejected_by_name(data, option, value, error):
    kwargs = {**FAST, option: value}
    with pytest.raises(error, match=option):
        discover_structure(*data, **kwargs)


@pytest.mark.parametrize(
    "option, value, error",
    [
        ("null", "bootstrap", InvalidOptionError),
        ("epsilon", 0.0, InvalidOptionError),
        ("null_samples", 0, InvalidOptionError),
        ("null_samples", 2**40, InvalidOptionError),
        ("null_samples", 2**70, InvalidOptionError),
        ("n_jobs", 2**70, InvalidOptionError),
        ("seed", 2**64, InvalidOptionError),
        ("kernel_width", True, TypeError),
        ("n_jobs", 0, InvalidOptionError),
        ("n_jobs", 1.5, TypeError),
    ],
)
def test_invalid_kci_options_are_rejected_by_name(option, value, error):
    rng = np.random.default_rng(1)
    with pytest.raises(error, match=option):
        kci_test(rng.normal(size=30), rng.normal(size=30), **{option: value})


def test_non_contiguous_float32_and_int_arrays_are_accepted():
    rng = np.random.default_rng(2)
    wide = rng.normal(size=(80, 6))
    x = wide[:, ::3]  # strided view, 2 columns
    y = wide[:, 1] ** 2 + 0.1 * wide[:, 0]
    z = np.asfortranarray(wide[:, 4:])
    reference = kci_test(np.ascontiguousarray(x), y, np.ascontiguousarray(z), kernel_width="empirical")
    strided = kci_test(x, y, z, kernel_width="empirical")
    assert strided.pvalue == reference.pvalue and strided.statistic == reference.statistic
    as_float32 = kci_test(x.astype(np.float32), y.astype(np.float32), z.astype(np.float32), kernel_width="empirical")
    assert as_float32.pvalue == pytest.approx(reference.pvalue, abs=1e-4)
    ints = rng.integers(0, 5, size=(80, 2))
    from_int = kci_test(ints[:, 0], ints[:, 1], kernel_width="empirical")
    from_float = kci_test(ints[:, 0].astype(float), ints[:, 1].astype(float), kernel_width="empirical")
    assert from_int == from_float
    # nested lists work too
    assert kci_test(ints[:, 0].tolist(), ints[:, 1].tolist(), kernel_width="empirical") == from_float


def test_the_binding_reads_any_strides(core_hooks):
    base = np.arange(60, dtype=np.float64).reshape(6, 10)
    for view in (base, base[:, ::2], base[::2, 1:7], base.T, np.asfortranarray(base)):
        rows, cols, checksum = core_hooks._matrix_checksum(view)
        expected = float(np.sum(view * (np.arange(view.size).reshape(view.shape) + 1.0)))
        assert (rows, cols) == view.shape and checksum == expected


def test_constant_columns_give_defined_results(data):
    states, actions, next_states = data
    constant = np.full(120, 3.0)
    result = kci_test(constant, states[:, 0], kernel_width="empirical")
    assert (result.pvalue, result.statistic) == (1.0, 0.0)
    conditional = kci_test(states[:, 0], constant, states[:, 1:], kernel_width="empirical")
    assert conditional.pvalue == 1.0
    # A constant action (e.g. a logged default) and a constant next-state column: no NaN anywhere,
    # no edge into the constant target, no edge out of the constant input.
    frozen_next = next_states.copy()
    frozen_next[:, 1] = 7.0
    structure = discover_structure(states, np.full((120, 1), 0.5), frozen_next, **FAST)
    assert np.all(np.isfinite(structure.pvalues))
    np.testing.assert_array_equal(structure.pvalues[:, 1], 1.0)
    np.testing.assert_array_equal(structure.pvalues[2, :], 1.0)
    assert not structure.mask[:, 1].any() and not structure.mask[2, :].any()


def test_zero_action_columns(data):
    states, _, next_states = data
    with_empty = discover_structure(states, np.zeros((120, 0)), next_states, **FAST)
    with_none = discover_structure(states, None, next_states, **FAST)
    assert with_empty.shape == (2, 2) and with_empty.n_actions == 0
    np.testing.assert_array_equal(with_empty.pvalues, with_none.pvalues)


def test_empty_z_is_the_unconditional_test_and_numpy_scalars_are_accepted():
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(2, 60))
    plain = kci_test(x, y, kernel_width="empirical")
    assert kci_test(x, y, np.zeros((60, 0)), kernel_width="empirical") == plain
    assert kci_test(x, y, kernel_width="empirical", seed=np.uint64(0), epsilon=np.float32(1e-3)) == plain
    with pytest.raises(InvalidInputError, match="row counts differ.*z has 59"):
        kci_test(x, y, np.zeros((59, 0)))


def test_options_objects_check_every_field_when_made_and_are_frozen():
    with pytest.raises(InvalidOptionError, match="rule must be one of 'temporal', 'all', 'none', got 'markov'"):
        focus_rs.DiscoverOptions(rule="markov")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="subtract_own_state must be a bool"):
        focus_rs.DiscoverOptions(subtract_own_state=1)  # type: ignore[arg-type]
    with pytest.raises(InvalidOptionError, match="null must be one of"):
        focus_rs.KCIOptions(null="bootstrap")  # type: ignore[arg-type]
    options = focus_rs.DiscoverOptions(threshold=["fdr", 0.1], n_jobs=-1, kernel_width=2)  # type: ignore[arg-type]
    assert options.threshold == ("fdr", 0.1) and options.n_jobs is None and options.kernel_width == 2.0
    assert options.threshold_rule == ("fdr", 0.1)
    assert focus_rs.DiscoverOptions(threshold="fdr").threshold_rule == ("fdr", 0.05)
    with pytest.raises(AttributeError):
        options.test = "fisherz"  # type: ignore[misc]


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("rule", "markov", "rule must be 'temporal', 'all' or 'none'"),
        ("target", "previous", "target must be 'next' or 'delta'"),
        ("test", "pearson", "test must be 'kci' or 'fisherz'"),
        ("kernel_width", "silverman", "kernel_width must be 'auto', 'empirical', 'median', 'gp'"),
        ("threshold", "bonferroni", "threshold must be 'auto', 'gap', 'fdr' or 'alpha'"),
    ],
)
def test_the_binding_converts_the_options_once_and_refuses_what_slipped_past(data, field, value, message):
    # Python checks first; a value forced past those checks still meets the core's conversion.
    options = focus_rs.DiscoverOptions(**FAST)
    if field == "threshold":
        # The binding reads the normalised `threshold_rule`; a subclass can hand it anything.
        class Forged(focus_rs.DiscoverOptions):
            @property
            def threshold_rule(self):  # type: ignore[override]
                return (value, None)

        options = Forged(**FAST)
    else:
        object.__setattr__(options, field, value)
    with pytest.raises(InvalidOptionError, match=message):
        focus_rs._core.discover(*data, options)


def test_the_sweep_result_is_a_frozen_typed_object(data):
    result = focus_rs._core.discover(*data, focus_rs.DiscoverOptions(**FAST))
    assert isinstance(result, focus_rs._core.SweepResult)
    n_inputs, n_states = data[0].shape[1] + data[1].shape[1], data[0].shape[1]
    assert result.pvalues.shape == result.mask.shape == (n_inputs, n_states)
    assert result.repeat_pvalues.shape == (result.sweeps, n_inputs, n_states)
    assert result.mask.dtype == bool and len(result.repeat_thresholds) == result.sweeps
    with pytest.raises(AttributeError):
        result.threshold = 0.5  # type: ignore[misc]
