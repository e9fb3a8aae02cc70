"""Type stubs for the private Rust extension `focus_rs._core` (use `focus_rs.structure` instead:
it validates inputs and gives named errors; these functions expect float64 2-D arrays)."""

from collections.abc import Callable
from typing import Any, final

import numpy as np
import numpy.typing as npt

from focus_rs.large_n import LargeNSweep, ResidualSettings
from focus_rs.options import DiscoverOptions, KCIOptions

__version__: str
MIN_ROWS: int
MAX_NULL_SAMPLES: int
MAX_SAMPLES: int
MAX_REPEATS: int
MAX_JOBS: int
LARGE_N_MIN_BLOCKS: int

class FocusError(Exception): ...
class InvalidInputError(FocusError, ValueError): ...
class InvalidOptionError(FocusError, ValueError): ...
class TooLargeError(FocusError, MemoryError): ...
class NumericalError(FocusError, ArithmeticError): ...

@final
class SweepResult:
    """The outcome of `discover`, read-only; matrices are (n_s + n_a, n_s)."""

    @property
    def pvalues(self) -> npt.NDArray[np.float64]: ...
    @property
    def statistics(self) -> npt.NDArray[np.float64]: ...
    @property
    def edge_frequency(self) -> npt.NDArray[np.float64]: ...
    @property
    def mask(self) -> npt.NDArray[np.bool_]: ...
    @property
    def threshold(self) -> float: ...
    @property
    def repeat_pvalues(self) -> npt.NDArray[np.float64]: ...
    @property
    def repeat_thresholds(self) -> list[float]: ...
    @property
    def samples_per_sweep(self) -> int: ...
    @property
    def sweeps(self) -> int: ...

def kci_test(
    x: npt.NDArray[np.float64],
    y: npt.NDArray[np.float64],
    z: npt.NDArray[np.float64] | None,
    options: KCIOptions,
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
    options: DiscoverOptions,
    progress: Callable[[int, int], Any] | None = None,
    kci: KCIOptions | None = None,
) -> SweepResult:
    """The FOCUS sweep under `options`; `progress(done, total)` is called as tests finish.
    `kci` sets the null distribution, ridge and exactness of its KCI tests (not width or seed)."""

# The large-n block route (focus_rs.large_n): per-block GP fits, per-unit moments, aggregation.
# The sweep functions read states, actions, next_states, target and subtract_own_state from `sweep`.
def large_n_fit(
    sweep: LargeNSweep,
    block_size: int,
    pilot_size: int,
    seed: int,
    gp_max_iter: int = 100,
    n_jobs: int | None = None,
) -> tuple[npt.NDArray[np.float64], int]:
    """(encoded per-problem fits, number of blocks)."""

def large_n_units(
    sweep: LargeNSweep,
    block_size: int,
    fits: npt.NDArray[np.float64],
    units: npt.NDArray[np.int64],
    n_jobs: int | None = None,
    progress: Callable[[int, int], Any] | None = None,
) -> npt.NDArray[np.float64]:
    """Moments of shape (len(units), n_outputs, 3) for the (block, input) units."""

def large_n_aggregate(
    moments: npt.NDArray[np.float64], n_inputs: int, n_outputs: int
) -> dict[str, npt.NDArray[np.float64]]:
    """pvalues, statistics and inflation matrices (n_inputs, n_outputs) from per-block moments."""

def large_n_kci_test(
    x: npt.NDArray[np.float64],
    y: npt.NDArray[np.float64],
    z: npt.NDArray[np.float64] | None,
    block_size: int,
    pilot_size: int,
    seed: int,
    gp_max_iter: int = 100,
    n_jobs: int | None = None,
) -> tuple[float, float, float, int]:
    """(pvalue, statistic, inflation, number of blocks) of one block KCI test."""

def large_n_block_bytes(block_size: int, workers: int) -> int:
    """Memory of the block matrices for `workers` workers, in bytes."""

# The large-n residual route (focus_rs.large_n): rows [pvalue, statistic, autocorrelation time,
# batches, F numerator degrees of freedom].
def large_n_residual_test(
    x: npt.NDArray[np.float64],
    y: npt.NDArray[np.float64],
    z: npt.NDArray[np.float64] | None,
    seed: int,
    settings: ResidualSettings,
    n_jobs: int | None = None,
) -> list[float]:
    """[pvalue, statistic, autocorrelation time, batches, dof] of one residual test."""

def large_n_residual_sweep(
    sweep: LargeNSweep,
    inputs: list[int],
    seed: int,
    settings: ResidualSettings,
    n_jobs: int | None = None,
    progress: Callable[[int, int], Any] | None = None,
) -> npt.NDArray[np.float64]:
    """Results of shape (len(inputs), n_outputs, 5) for the listed sweep inputs."""

# Test hooks (not API).
# Present only in a build with the `test-hooks` cargo feature (scripts/test.sh).
def _panic_for_tests() -> None: ...
def _spin_for_tests(seconds: float, progress: Callable[[int, int], Any] | None = None) -> int: ...
def _raise_for_tests(variant: str) -> None: ...
def _matrix_checksum(array: npt.NDArray[np.float64]) -> tuple[int, int, float]: ...
def _gp_nll_for_tests(
    z: npt.NDArray[np.float64],
    targets: npt.NDArray[np.float64],
    lengthscales: list[float],
    signal_variance: float,
    noise_variance: float,
) -> tuple[float, list[float]]: ...
def _large_n_residual_side_for_tests(
    u: npt.NDArray[np.float64], z: npt.NDArray[np.float64], seed: int, tag: int, settings: ResidualSettings
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
