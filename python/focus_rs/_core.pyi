"""Type stubs for the private Rust extension `focus_rs._core` (use `focus_rs.structure` instead:
it validates inputs and gives named errors; these functions expect float64 2-D arrays)."""

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

__version__: str
MIN_ROWS: int
MAX_NULL_SAMPLES: int
MAX_SAMPLES: int
MAX_REPEATS: int
MAX_JOBS: int

class FocusError(Exception): ...
class InvalidInputError(FocusError, ValueError): ...
class InvalidOptionError(FocusError, ValueError): ...
class TooLargeError(FocusError, MemoryError): ...
class NumericalError(FocusError, ArithmeticError): ...

def kci_test(
    x: npt.NDArray[np.float64],
    y: npt.NDArray[np.float64],
    z: npt.NDArray[np.float64] | None,
    kernel_width: str | float,
    null: str,
    epsilon: float,
    null_samples: int,
    seed: int,
    exact_reference: bool,
    n_jobs: int | None = None,
) -> tuple[float, float]:
    """(pvalue, statistic) of one KCI test on `n_jobs` threads (None: all cores)."""

def fisher_z_test(
    x: npt.NDArray[np.float64], y: npt.NDArray[np.float64], z: npt.NDArray[np.float64] | None
) -> tuple[float, float]:
    """(pvalue, statistic) of one Fisher-z partial-correlation test."""

def choose_threshold(pvalues: npt.NDArray[np.float64], rule: str, level: float | None) -> float:
    """p* of a threshold rule ("auto", "gap", "alpha", "fdr")."""

def auto_threshold_rule() -> tuple[str, float | None]: ...
def auto_width_rule() -> tuple[str, float | None]: ...
def discover(
    states: npt.NDArray[np.float64],
    actions: npt.NDArray[np.float64],
    next_states: npt.NDArray[np.float64],
    test: str,
    rule: str,
    target: str,
    threshold_rule: str,
    threshold_level: float | None,
    kernel_width: str | float,
    max_samples: int,
    repeats: int,
    seed: int,
    n_jobs: int | None,
    progress: Callable[[int, int], Any] | None,
    subtract_own_state: bool = False,
    null: str = "gamma",
    null_samples: int = 5000,
    epsilon: float = 1e-3,
    exact_reference: bool = False,
) -> dict[str, Any]:
    """The FOCUS sweep: pvalues, statistics, edge_frequency, mask, threshold, repeat_pvalues,
    repeat_thresholds, samples_per_sweep, sweeps."""

# Test hooks (not API).
# Present only in a build with the `test-hooks` cargo feature (scripts/test.sh).
def _panic_for_tests() -> None: ...
def _spin_for_tests(seconds: float, progress: Callable[[int, int], Any] | None = None) -> int: ...
def _raise_for_tests(variant: str) -> None: ...
def _matrix_checksum(array: npt.NDArray[np.float64]) -> tuple[int, int, float]: ...
