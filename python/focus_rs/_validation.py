"""Input and option checks shared by `kci_test`, `discover_structure` and the CLI.

Every check raises an exception that names the array or option and says what was expected:
`TypeError` for a wrong type or dtype, `InvalidInputError` (a `ValueError`) for bad data and
`InvalidOptionError` (a `ValueError`) for an option value outside its domain. The Rust core
checks again; these checks exist so that messages can name rows, columns and Python types.
"""

from __future__ import annotations

import numbers
import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from focus_rs.errors import InvalidInputError, InvalidOptionError
from focus_rs.options import (
    MAX_JOBS,
    MIN_ROWS,
    KernelWidthRuleName,
    LeveledThresholdRuleName,
    ThresholdRuleName,
    choices,
)

# The fewest rows a test accepts (the core's limit: z-scoring and the Gamma moments need spread).
MIN_SAMPLES = MIN_ROWS

# The levels a bare rule name stands for: Benjamini-Hochberg at q = 0.05, a fixed alpha = 0.01.
DEFAULT_FDR_LEVEL = 0.05
DEFAULT_ALPHA = 0.01
MAX_SEED = 2**64 - 1


def as_data_matrix(array: Any, name: str, *, allow_no_columns: bool = False) -> np.ndarray:
    """`array` as a C-contiguous float64 matrix, rows = samples, columns = variables.

    A 1-D array is one variable (one column). Integer, unsigned, boolean and any float dtype are
    converted; strided views are copied. Raises `TypeError` for non-numeric or complex data and
    `InvalidInputError` for 0-d or >= 3-d arrays, NaN/inf (naming the first bad row and column)
    and, unless `allow_no_columns`, a matrix without columns.
    """
    if array is None:
        raise TypeError(f"{name} must be a numeric array, got None")
    if isinstance(array, (str, bytes)):
        raise TypeError(f"{name} must be a numeric array, got {type(array).__name__}")
    try:
        values = np.asarray(array)
    except (ValueError, TypeError) as exc:  # ragged nested lists
        raise InvalidInputError(f"{name} could not be read as a rectangular numeric array: {exc}") from exc
    if values.dtype.kind == "c":
        raise TypeError(f"{name} must hold real numbers, got complex dtype {values.dtype}")
    if values.dtype.kind not in "biuf":
        raise TypeError(f"{name} must hold numbers (bool, int or float), got dtype {values.dtype}")
    if values.ndim == 0:
        raise InvalidInputError(
            f"{name} must be 2-D (rows = samples, columns = variables) or 1-D (one variable), "
            "got a 0-d array (a scalar)"
        )
    if values.ndim > 2:
        raise InvalidInputError(
            f"{name} must be 2-D (rows = samples, columns = variables) or 1-D (one variable), "
            f"got a {values.ndim}-d array of shape {values.shape}"
        )
    if values.ndim == 1:
        values = values.reshape(-1, 1)
    matrix = np.ascontiguousarray(values, dtype=np.float64)
    if matrix.shape[1] == 0 and not allow_no_columns:
        raise InvalidInputError(f"{name} has no columns (shape {matrix.shape}); at least one variable is needed")
    check_finite(matrix, name)
    return matrix


def check_finite(matrix: np.ndarray, name: str) -> None:
    """Raise `InvalidInputError` naming the first non-finite entry of `matrix` (row, column)."""
    finite = np.isfinite(matrix)
    if finite.all():
        return
    bad_rows, bad_cols = np.nonzero(~finite)
    row, col = int(bad_rows[0]), int(bad_cols[0])
    value = matrix[row, col]
    kind = "NaN" if np.isnan(value) else ("+inf" if value > 0 else "-inf")
    raise InvalidInputError(
        f"{name} contains {kind} at row {row}, column {col} ({bad_rows.size} non-finite "
        f"value(s) in total, in {np.unique(bad_rows).size} row(s)); drop or impute those rows first"
    )


def check_same_rows(arrays: dict[str, np.ndarray]) -> int:
    """The common row count of `arrays` (name -> matrix); `InvalidInputError` if they differ."""
    counts = {name: a.shape[0] for name, a in arrays.items()}
    distinct = set(counts.values())
    if len(distinct) > 1:
        listed = ", ".join(f"{name} has {count}" for name, count in counts.items())
        raise InvalidInputError(f"row counts differ ({listed}); every array needs one row per sample")
    return distinct.pop()


def check_min_rows(n_rows: int, usable: int = MIN_SAMPLES, *, what: str = "the test") -> None:
    """`InvalidInputError` when fewer than `usable` rows are given."""
    if n_rows < usable:
        raise InvalidInputError(f"{what} needs at least {usable} rows (samples), got {n_rows}")


def choice(name: str, value: Any, allowed: Sequence[str]) -> str:
    """`value` if it is one of the strings `allowed`, else `InvalidOptionError`/`TypeError`."""
    if not isinstance(value, str):
        raise TypeError(f"{name} must be one of {_quoted(allowed)}, got {type(value).__name__} {value!r}")
    if value not in allowed:
        raise InvalidOptionError(f"{name} must be one of {_quoted(allowed)}, got {value!r}")
    return value


def integer(name: str, value: Any, *, minimum: int, maximum: int | None = None) -> int:
    """`value` as a Python int in [minimum, maximum]; bools and floats are rejected."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    as_int = int(value)
    if as_int < minimum or (maximum is not None and as_int > maximum):
        upper = "" if maximum is None else f" and <= {maximum}"
        raise InvalidOptionError(f"{name} must be >= {minimum}{upper}, got {as_int}")
    return as_int


def _real_number(name: str, value: Any, expected: str) -> float:
    """`value` as a float, refusing bools and non-numbers with a TypeError saying what was expected."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be {expected}, got {type(value).__name__} {value!r}")
    return float(value)


def positive_float(name: str, value: Any) -> float:
    """`value` as a finite float > 0."""
    as_float = _real_number(name, value, "a positive number")
    if not (np.isfinite(as_float) and as_float > 0):
        raise InvalidOptionError(f"{name} must be a finite number > 0, got {value!r}")
    return as_float


def open_unit_float(name: str, value: Any) -> float:
    """`value` as a float strictly between 0 and 1 (a level such as alpha or q)."""
    as_float = _real_number(name, value, "a number in (0, 1)")
    if not (0.0 < as_float < 1.0):
        raise InvalidOptionError(f"{name} must be in (0, 1), got {value!r}")
    return as_float


def seed(value: Any, name: str = "seed") -> int:
    """A seed: an integer in [0, 2**64 - 1]."""
    return integer(name, value, minimum=0, maximum=MAX_SEED)


def boolean(name: str, value: Any) -> bool:
    """`value` if it is a bool (not 0/1 or a string), else `TypeError`."""
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be a bool, got {type(value).__name__}")
    return value


def kernel_width(value: Any) -> str | float:
    """`kernel_width`: one of the rule names or a positive number (the width sigma of every kernel)."""
    rules = choices(KernelWidthRuleName)
    if isinstance(value, str):
        return choice("kernel_width", value, rules)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(
            f"kernel_width must be one of {_quoted(rules)} or a positive number, got {type(value).__name__} {value!r}"
        )
    return positive_float("kernel_width", value)


def threshold(value: Any) -> tuple[str, float | None]:
    """Normalise `threshold` to `(rule, level)`.

    Accepted: "auto" (level None), "gap" (None), "fdr" (q = 0.05), "alpha" (0.01), a float alpha in
    (0, 1), or a pair ("fdr", q) / ("alpha", a).
    """
    rules = choices(ThresholdRuleName)
    if isinstance(value, str):
        rule = choice("threshold", value, rules)
        level = {"fdr": DEFAULT_FDR_LEVEL, "alpha": DEFAULT_ALPHA}.get(rule)
        return rule, level
    if isinstance(value, (tuple, list)):
        if len(value) != 2 or not isinstance(value[0], str):
            raise InvalidOptionError(
                f"threshold as a pair must be ('fdr', q) or ('alpha', level), got {tuple(value)!r}"
            )
        rule = choice("threshold rule", value[0], choices(LeveledThresholdRuleName))
        return rule, open_unit_float(f"threshold {rule} level", value[1])
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(
            f"threshold must be one of {_quoted(rules)}, a level in (0, 1) or ('fdr', q), "
            f"got {type(value).__name__} {value!r}"
        )
    return "alpha", open_unit_float("threshold", value)


def threshold_label(rule: str, level: float | None) -> str:
    """A readable name of a normalised threshold, e.g. "fdr(q=0.05)"."""
    if rule == "fdr":
        return f"fdr(q={level:g})"
    if rule == "alpha":
        return f"alpha({level:g})"
    return rule


def n_jobs(value: Any) -> int | None:
    """`n_jobs`: None (all cores), -1 (all cores) or a positive integer."""
    if value is None:
        return None
    as_int = integer("n_jobs", value, minimum=-1, maximum=MAX_JOBS)
    if as_int == 0:
        raise InvalidOptionError("n_jobs must be None, -1 (all cores) or a positive integer, got 0")
    return None if as_int == -1 else as_int


def progress(value: Any) -> Callable[[int, int], Any] | bool:
    """`progress`: a bool (True draws a tqdm bar) or a callable `progress(done, total)`."""
    if isinstance(value, bool) or callable(value):
        return value
    raise TypeError(f"progress must be a bool or a callable(done, total), got {type(value).__name__}")


def variable_names(names: Any, n_states: int, n_actions: int) -> tuple[list[str], list[str]]:
    """Input names (states then actions) and target names (states at t+1).

    `names` is None (s0.., a0..), or a sequence of n_states + n_actions strings naming the state
    dimensions then the action dimensions; a target is named after its state with a prime.
    """
    if names is None:
        state_names = [f"s{k}" for k in range(n_states)]
        action_names = [f"a{k}" for k in range(n_actions)]
    else:
        if isinstance(names, str) or not isinstance(names, Sequence):
            raise TypeError(f"names must be a sequence of strings, got {type(names).__name__}")
        if len(names) != n_states + n_actions:
            raise InvalidOptionError(
                f"names must have one entry per state then per action dimension "
                f"({n_states} + {n_actions} = {n_states + n_actions}), got {len(names)}"
            )
        for k, item in enumerate(names):
            if not isinstance(item, str) or not item:
                raise TypeError(f"names[{k}] must be a non-empty string, got {item!r}")
        if len(set(names)) != len(names):
            raise InvalidOptionError(f"names must be distinct, got {list(names)!r}")
        state_names = list(names[:n_states])
        action_names = list(names[n_states:])
    return state_names + action_names, [f"{name}'" for name in state_names]


def path(value: Any, name: str) -> str:
    """A filesystem path given as str or os.PathLike."""
    if not isinstance(value, (str, os.PathLike)):
        raise TypeError(f"{name} must be a path (str or os.PathLike), got {type(value).__name__}")
    return os.fspath(value)


def _quoted(options: Sequence[str]) -> str:
    return ", ".join(repr(option) for option in options)
