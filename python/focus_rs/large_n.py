"""The large-n routes of the structure step: tests that use every row at a cost linear in n.

`discover_structure` and `kci_test` call this module above `max_samples` rows (see
docs/LARGE_N.md for the methods, their nulls and their assumptions). Two routes:

- "residual": a weighted residual-covariance test (kernel ridge regressions of x and y features
  on z fitted out of fold, residual products weighted by functions of z, the sum of their
  squared batch-means t statistics against a Satterthwaite F null, batches long
  against the measured autocorrelation time, or whole episodes when episode_starts are given);
  opt-in until its calibration cells are in range (AUTO_RESIDUAL_ROUTE).
- "block": exact KCI statistics on disjoint row blocks, summed (opt-in: not calibrated).

The numeric work is in the Rust core; this module picks the route, checks its options, lays out
the independent units (inputs for "residual", (block, input) pairs for "block") and runs them
on the local thread pool or on Ray (`backend="ray"`).

Determinism: each unit is computed with a fixed reduction order, so the result depends on the
seed only, not on n_jobs or the backend.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypedDict

import numpy as np

from focus_rs import _core
from focus_rs import _validation as check
from focus_rs._core import InvalidInputError, InvalidOptionError
from focus_rs.options import BackendName, LargeNRoute, choices

LARGE_N_ROUTES = choices(LargeNRoute)
BACKENDS = choices(BackendName)
MIN_BLOCKS = int(_core.LARGE_N_MIN_BLOCKS)
# Default block size: cost grows as n * block_size^2, and the serial-correlation estimate wants
# many blocks; 500 rows keeps the 100,000-row car sweep near a minute on two cores.
DEFAULT_MAX_BLOCK_SIZE = 500
# Blocks the default size aims for (fewer rows per block below 50,000 rows).
DEFAULT_TARGET_BLOCKS = 100
MIN_BLOCK_SIZE = 100
# kci_test takes the block route above this many rows (the exact test costs 36 s at 5000).
KCI_TEST_EXACT_LIMIT = 5000
# Whether large_n="auto" takes the block route above max_samples (kci_test: above
# KCI_TEST_EXACT_LIMIT). Off: on the iid nonlinear null with |z| = 3 at n = 20,000 (100 blocks of
# 200 rows) the block test rejected 8 of 25 at alpha 0.05 (|z| = 1: 1 of 25). Each block's
# regression on z leaves a small bias in its statistic and the sum over B blocks amplifies it by
# sqrt(B) (docs/LARGE_N.md); until that is fixed the block route is opt-in (large_n="block").
AUTO_BLOCK_ROUTE = False


def default_block_size(n_rows: int, max_samples: int) -> int:
    """Rows per block when none is given: n / 100 clipped to [100, min(500, max_samples)]."""
    upper = min(DEFAULT_MAX_BLOCK_SIZE, max_samples)
    return int(max(min(MIN_BLOCK_SIZE, upper), min(upper, n_rows // DEFAULT_TARGET_BLOCKS)))


def default_pilot_size(n_rows: int, block_size: int) -> int:
    """Pilot rows of the GP fits: the block size, at least 400 (the GP fit's own subsample)."""
    return int(min(n_rows, max(block_size, 400)))


def check_episode_starts(episode_starts: Any, n_rows: int) -> np.ndarray | None:
    """`episode_starts` as sorted unique int64 row indices starting at 0, or None.

    Errors name `episode_starts` and say what is wrong (type, order, range).
    """
    if episode_starts is None:
        return None
    values = np.asarray(episode_starts)
    if values.ndim != 1:
        raise InvalidInputError(f"episode_starts must be a 1-D array of row indices, got shape {values.shape}")
    if values.size == 0:
        raise InvalidInputError("episode_starts must not be empty (the first episode starts at row 0)")
    if values.dtype.kind not in "iu":
        if values.dtype.kind == "f" and np.all(np.isfinite(values)) and np.all(values == np.round(values)):
            values = values.astype(np.int64)
        else:
            raise TypeError(f"episode_starts must hold integer row indices, got dtype {values.dtype}")
    values = values.astype(np.int64)
    if values[0] != 0:
        raise InvalidInputError(f"episode_starts must start with row 0, got {int(values[0])}")
    if np.any(np.diff(values) <= 0):
        bad = int(np.argmax(np.diff(values) <= 0)) + 1
        raise InvalidInputError(
            f"episode_starts must be strictly increasing; entry {bad} ({int(values[bad])}) is not "
            f"after entry {bad - 1} ({int(values[bad - 1])})"
        )
    if values[-1] >= n_rows:
        raise InvalidInputError(
            f"episode_starts holds row {int(values[-1])} but the data have {n_rows} rows (indices 0..{n_rows - 1})"
        )
    return values


@dataclass(frozen=True)
class BlockPlan:
    """The block layout of one run (what the route used)."""

    block_size: int
    pilot_size: int
    n_blocks: int
    backend: str


@dataclass(frozen=True)
class LargeNSweep:
    """The inputs of one large-n sweep (validated float64 matrices, rows aligned) and how to run it.
    The core's sweep functions read the arrays, `target` and `subtract_own_state` from it."""

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    target: str
    subtract_own_state: bool
    threshold_rule: str
    threshold_level: float | None
    seed: int
    n_jobs: int | None
    backend: str = "local"
    progress: Callable[[int, int], Any] | None = None
    # First row of each episode (checked by check_episode_starts), or None.
    episode_starts: np.ndarray | None = None

    @property
    def n_rows(self) -> int:
        return int(self.states.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.states.shape[1] + self.actions.shape[1])

    @property
    def n_outputs(self) -> int:
        return int(self.states.shape[1])


def choose_route(
    *,
    large_n: str,
    n_rows: int,
    max_samples: int,
    repeats: int,
    test: str,
    rule: str,
    kernel_width: Any,
    block_size: int | None,
) -> str:
    """ "residual", "block" or "subsample" (which also covers n <= max_samples: one sweep on all rows).

    "auto" takes the residual route when AUTO_RESIDUAL_ROUTE is on (else the block route when
    AUTO_BLOCK_ROUTE is on) above max_samples.

    "auto" takes the block route (when AUTO_BLOCK_ROUTE is on) above max_samples for the default
    calibrated test (KCI, rule "temporal", kernel_width "auto" or "gp") unless `repeats` > 1 asks
    for the subsample vote.
    "block" raises `InvalidOptionError` naming `large_n` when the route does not apply.
    """
    route = check.choice("large_n", large_n, LARGE_N_ROUTES)
    if route == "subsample":
        return route
    supported = test == "kci" and rule == "temporal" and kernel_width in ("auto", "gp")
    if route == "residual" or (route == "auto" and AUTO_RESIDUAL_ROUTE):
        if route == "auto":
            fits = supported and n_rows > max_samples and n_rows >= RESIDUAL_MIN_ROWS and repeats == 1
            return "residual" if fits else "subsample"
        if not supported:
            raise InvalidOptionError(
                "large_n='residual' needs test='kci', rule='temporal' and kernel_width 'auto' or 'gp' "
                f"(got test={test!r}, rule={rule!r}, kernel_width={kernel_width!r})"
            )
        if n_rows < RESIDUAL_MIN_ROWS:
            raise InvalidOptionError(
                f"large_n='residual' needs at least {RESIDUAL_MIN_ROWS} rows, got {n_rows}; use large_n='subsample'"
            )
        return route
    size = block_size if block_size is not None else default_block_size(n_rows, max_samples)
    enough_rows = n_rows // size >= MIN_BLOCKS
    if route == "block":
        if not supported:
            raise InvalidOptionError(
                "large_n='block' needs test='kci', rule='temporal' and kernel_width 'auto' or 'gp' "
                f"(got test={test!r}, rule={rule!r}, kernel_width={kernel_width!r})"
            )
        if not enough_rows:
            raise InvalidOptionError(
                f"large_n='block' needs at least {MIN_BLOCKS} blocks: {n_rows} rows with block_size={size} "
                f"give {n_rows // size}; use a smaller block_size or large_n='subsample'"
            )
        return route
    if AUTO_BLOCK_ROUTE and n_rows > max_samples and supported and enough_rows and repeats == 1:
        return "block"
    return "subsample"


# What threshold="auto" stands for on the large-n routes (every row used): alpha
# AUTO_LARGE_N_ALPHA * min(1, AUTO_LARGE_N_REFERENCE_ROWS / n). A null cell's p-value is uniform at
# any n, so a fixed alpha keeps its false edges per sweep as n grows, while a true edge's p-value
# falls fast once the test has power: shrinking alpha like 1 / n removes false edges at a vanishing
# cost in power. At and below 2000 rows (where alpha 0.01 was measured best) it is alpha 0.01; the
# exact and subsample routes keep the core's `auto` (alpha 0.01) at every n (docs/STRUCTURE.md).
AUTO_LARGE_N_ALPHA = 0.01
AUTO_LARGE_N_REFERENCE_ROWS = 2000


def large_n_auto_level(n_rows: int) -> float:
    """The level of threshold="auto" on a large-n route over n_rows rows."""
    return AUTO_LARGE_N_ALPHA * min(1.0, AUTO_LARGE_N_REFERENCE_ROWS / max(int(n_rows), 1))


def large_n_threshold(threshold_rule: str, threshold_level: float | None, n_rows: int) -> tuple[str, float | None]:
    """The threshold a large-n route applies: "auto" resolved to its n-aware alpha, others unchanged."""
    if threshold_rule == "auto":
        return "alpha", large_n_auto_level(n_rows)
    return threshold_rule, threshold_level


def _sweep_result(
    pvalues: np.ndarray,
    statistics: np.ndarray,
    inflation: np.ndarray,
    n_rows: int,
    threshold_rule: str,
    threshold_level: float | None,
) -> dict[str, Any]:
    """The raw result of a one-sweep large-n route (as `_core.discover`'s, plus the `inflation`
    and `effective_samples` matrices); the mask thresholds the p-values with the sweep's rule
    (`large_n_threshold`)."""
    pvalues = np.ascontiguousarray(pvalues)
    rule, level = large_n_threshold(threshold_rule, threshold_level, n_rows)
    thr = float(_core.choose_threshold(np.ascontiguousarray(pvalues.ravel()), rule, level))
    mask = pvalues <= thr
    return {
        "pvalues": pvalues,
        "statistics": np.ascontiguousarray(statistics),
        "edge_frequency": mask.astype(np.float64),
        "mask": mask,
        "threshold": thr,
        "repeat_pvalues": pvalues[None].copy(),
        "repeat_thresholds": [thr],
        "samples_per_sweep": n_rows,
        "sweeps": 1,
        "inflation": inflation,
        "effective_samples": n_rows / inflation,
    }


def block_discover(sweep: LargeNSweep, *, max_samples: int, block_size: int | None) -> tuple[dict[str, Any], BlockPlan]:
    """The block sweep; returns the raw result (as `_core.discover`'s, plus `inflation` and
    `effective_samples` matrices) and the plan."""
    n_rows = sweep.n_rows
    size = (
        check.integer("block_size", block_size, minimum=20)
        if block_size is not None
        else (default_block_size(n_rows, max_samples))
    )
    backend_name = check.choice("backend", sweep.backend, BACKENDS)
    pilot = default_pilot_size(n_rows, size)
    fits, n_blocks = _core.large_n_fit(sweep, size, pilot, sweep.seed, n_jobs=sweep.n_jobs)
    n_inputs, n_outputs = sweep.n_inputs, sweep.n_outputs
    # Units in block-major order: (block k, input i) at row k * n_inputs + i.
    units = np.stack(np.meshgrid(np.arange(n_blocks), np.arange(n_inputs), indexing="ij"), axis=-1).reshape(-1, 2)
    units = units.astype(np.int64)
    if backend_name == "ray":
        from focus_rs.distributed.ray_backend import run_units

        moments = run_units(sweep, size, fits, units)
    else:
        moments = _core.large_n_units(sweep, size, fits, units, n_jobs=sweep.n_jobs, progress=sweep.progress)
    moments = np.ascontiguousarray(moments.reshape(n_blocks, n_inputs * n_outputs, 3))
    agg = _core.large_n_aggregate(moments, n_inputs, n_outputs)
    raw = _sweep_result(
        agg["pvalues"], agg["statistics"], agg["inflation"], n_rows, sweep.threshold_rule, sweep.threshold_level
    )
    return raw, BlockPlan(block_size=size, pilot_size=pilot, n_blocks=int(n_blocks), backend=backend_name)


def block_kci_test(
    x: np.ndarray, y: np.ndarray, z: np.ndarray | None, *, block_size: int | None, seed: int, n_jobs: int | None
) -> tuple[float, float, float, int]:
    """(pvalue, statistic, inflation, n_blocks) of the block test of x and y given z."""
    n_rows = x.shape[0]
    size = (
        check.integer("block_size", block_size, minimum=20)
        if block_size is not None
        else (default_block_size(n_rows, KCI_TEST_EXACT_LIMIT))
    )
    pilot = default_pilot_size(n_rows, size)
    p, stat, inflation, n_blocks = _core.large_n_kci_test(x, y, z, size, pilot, seed, n_jobs=n_jobs)
    return float(p), float(stat), float(inflation), int(n_blocks)


def block_memory_bytes(block_size: int, workers: int) -> int:
    """Bytes of the block matrices the route holds with `workers` threads (what it checks)."""
    return int(_core.large_n_block_bytes(block_size, workers))


# Residual route defaults (docs/LARGE_N.md): Nystrom landmarks per regression, the GP pilot,
# the most batch means (the shortest batch is n / RESIDUAL_MAX_BATCHES rows) and the random
# Fourier features added to each side's own columns.
# Landmarks grow like sqrt(n): the statistic's bias is sqrt(n) times the product of the two
# regression errors, so a fixed landmark count (a fixed approximation error) inflates the test
# as n grows. RESIDUAL_LANDMARKS_PER_SQRT_ROWS * sqrt(n), within [RESIDUAL_LANDMARKS,
# RESIDUAL_MAX_LANDMARKS]; the Nystrom cost is O(n m^2) per feature column. The cap bounds
# that cost at large n (600 landmarks at 100,000 rows is 9 times the work of 200): beyond about
# 400 landmarks the regression error at 20,000 rows falls little (the rest comes from the pilot's
# GP kernel, which neither more landmarks nor a smaller ridge change).
RESIDUAL_LANDMARKS = 200
RESIDUAL_LANDMARKS_PER_SQRT_ROWS = 3.0
RESIDUAL_MAX_LANDMARKS = 600
RESIDUAL_PILOT_SIZE = 400
RESIDUAL_MAX_BATCHES = 50
# No random Fourier features by default (each is one more regression per side, for every target
# too); the tested input's own cosine (RESIDUAL_X_COSINES) is what the car needs.
RESIDUAL_EXTRA_FEATURES = 0
# The Nystrom ridge over the GP's learned noise variance.
RESIDUAL_RIDGE_SCALE = 1.0
# Optimiser iterations of each pilot GP fit.
RESIDUAL_GP_MAX_ITER = 100
# Fewest rows of the residual route (10 rows per batch mean at the most batches).
RESIDUAL_MIN_ROWS = 10 * RESIDUAL_MAX_BATCHES
# How the batch means of the product columns make one test: "sum" (the sum of the squared
# per-column t statistics against a Satterthwaite-scaled F; no inverse covariance, so a small
# regression bias along a low-variance direction of correlated columns counts only by its own
# t statistic) or "hotelling" (the mean vector weighed by the inverse batch covariance, F(p, b - p)).
# With one product column both are the same t test.
RESIDUAL_STATISTIC = "sum"
RESIDUAL_STATISTICS = ("sum", "hotelling")
# Whether every product column is also multiplied by tanh of each z column (the weighted
# generalised covariance measure): a dependence whose sign changes with z (the car's action
# turns the heading, which moves v_x' one way or the other depending on the heading in z)
# averages out of the plain product of the residuals.
RESIDUAL_Z_WEIGHTS = True
# Fixed features cos(s u), s = 1..RESIDUAL_X_COSINES, of the tested input's z-score u (x side
# only: one more regression per sweep input): an effect even in the input (the car's speed
# falls with |action|) has no covariance with the input's own residual.
RESIDUAL_X_COSINES = 1
# Whether large_n="auto" takes the residual route above max_samples (kci_test: above
# KCI_TEST_EXACT_LIMIT). Off: with these settings every null cell at 20,000 rows is in range in
# docs/LARGE_N.md (0.025-0.070 at 200 repeats, single-index included), but the 100,000-row car
# sweep finds 7 of its 14 edges (no cosine feature: only dependence in the residuals'
# covariance is seen) and the 100,000-row nulls are not measured. Turning it on changes every
# pipeline mask above max_samples rows.
AUTO_RESIDUAL_ROUTE = False


@dataclass(frozen=True)
class ResidualTest:
    """One residual test: p, statistic (the standardised sum or Hotelling's T^2), autocorrelation
    time, batches, and the product columns kept (dof)."""

    pvalue: float
    statistic: float
    autocorr_time: float
    batches: int
    dof: int


class ResidualSettings(TypedDict):
    """The residual route's settings as the core reads them (`residual_settings` builds them)."""

    landmarks: int
    pilot_size: int
    max_batches: int
    extra_features: int
    ridge_scale: float
    gp_max_iter: int
    episode_starts: list[int] | None
    statistic: str
    z_weights: bool
    x_cosines: int


# Smallest value of each integer setting (the core checks the same bounds).
_SETTING_MINIMUM = {
    "landmarks": 10,
    "pilot_size": 20,
    "max_batches": 10,
    "extra_features": 0,
    "gp_max_iter": 1,
    "x_cosines": 0,
}


def residual_landmarks(n_rows: int) -> int:
    """Nystrom landmarks of each residual-route regression at n_rows (see RESIDUAL_LANDMARKS)."""
    grown = int(round(RESIDUAL_LANDMARKS_PER_SQRT_ROWS * np.sqrt(n_rows)))
    return int(min(RESIDUAL_MAX_LANDMARKS, max(RESIDUAL_LANDMARKS, grown)))


def residual_settings(
    n_rows: int,
    episode_starts: np.ndarray | None = None,
    ridge_scale: float | None = None,
    statistic: str | None = None,
    z_weights: bool | None = None,
    **overrides: int,
) -> ResidualSettings:
    """The residual route's settings at n_rows: the defaults above, `overrides` (landmarks,
    pilot_size, max_batches, extra_features, gp_max_iter, x_cosines), `statistic` and `z_weights` checked
    here, and the checked episode starts."""
    values = {
        "landmarks": residual_landmarks(n_rows),
        "pilot_size": RESIDUAL_PILOT_SIZE,
        "max_batches": RESIDUAL_MAX_BATCHES,
        "extra_features": RESIDUAL_EXTRA_FEATURES,
        "gp_max_iter": RESIDUAL_GP_MAX_ITER,
        "x_cosines": RESIDUAL_X_COSINES,
    }
    for name, value in overrides.items():
        if name not in values:
            raise InvalidOptionError(f"unknown residual-route setting {name!r} (known: {', '.join(values)})")
        values[name] = check.integer(name, value, minimum=_SETTING_MINIMUM[name])
    return ResidualSettings(
        landmarks=values["landmarks"],
        pilot_size=values["pilot_size"],
        max_batches=values["max_batches"],
        extra_features=values["extra_features"],
        ridge_scale=RESIDUAL_RIDGE_SCALE if ridge_scale is None else check.positive_float("ridge_scale", ridge_scale),
        gp_max_iter=values["gp_max_iter"],
        episode_starts=None if episode_starts is None else [int(t) for t in episode_starts],
        statistic=RESIDUAL_STATISTIC
        if statistic is None
        else check.choice("statistic", statistic, RESIDUAL_STATISTICS),
        z_weights=RESIDUAL_Z_WEIGHTS if z_weights is None else check.boolean("z_weights", z_weights),
        x_cosines=values["x_cosines"],
    )


def residual_test(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray | None,
    *,
    seed: int,
    n_jobs: int | None = None,
    episode_starts: Any = None,
    ridge_scale: float | None = None,
    statistic: str | None = None,
    z_weights: bool | None = None,
    **overrides: int,
) -> ResidualTest:
    """The residual test of x and y given z on validated float64 (n, d) matrices (z may be None).

    `episode_starts` (first row of each episode, rows in time order) makes the batches whole
    episodes; `overrides` replace the route's settings (see `residual_settings`).
    """
    check.check_min_rows(x.shape[0], RESIDUAL_MIN_ROWS, what="the residual route")
    episodes = check_episode_starts(episode_starts, x.shape[0])
    settings = residual_settings(x.shape[0], episodes, ridge_scale, statistic, z_weights, **overrides)
    row = _core.large_n_residual_test(x, y, z, seed, settings, n_jobs=n_jobs)
    return ResidualTest(float(row[0]), float(row[1]), float(row[2]), int(row[3]), int(row[4]))


def residual_discover(sweep: LargeNSweep) -> tuple[dict[str, Any], BlockPlan]:
    """The residual sweep; returns the raw result (as `_core.discover`'s, plus `inflation` (the
    autocorrelation times) and `effective_samples` matrices) and the plan."""
    n_rows = sweep.n_rows
    check.check_min_rows(n_rows, RESIDUAL_MIN_ROWS, what="the residual route")
    backend_name = check.choice("backend", sweep.backend, BACKENDS)
    settings = residual_settings(n_rows, sweep.episode_starts)
    if backend_name == "ray":
        from focus_rs.distributed.ray_backend import run_residual_inputs

        rows = run_residual_inputs(sweep, settings)
    else:
        inputs = list(range(sweep.n_inputs))
        rows = _core.large_n_residual_sweep(
            sweep, inputs, sweep.seed, settings, n_jobs=sweep.n_jobs, progress=sweep.progress
        )
    raw = _sweep_result(
        rows[:, :, 0], rows[:, :, 1], rows[:, :, 2], n_rows, sweep.threshold_rule, sweep.threshold_level
    )
    batches = int(np.min(rows[:, :, 3][rows[:, :, 3] > 0])) if np.any(rows[:, :, 3] > 0) else 0
    return raw, BlockPlan(
        block_size=n_rows // max(batches, 1),
        pilot_size=RESIDUAL_PILOT_SIZE,
        n_blocks=batches,
        backend=backend_name,
    )


def auto_residual(n_rows: int) -> bool:
    """Whether kci_test's large_n="auto" takes the residual route at n_rows."""
    return AUTO_RESIDUAL_ROUTE and n_rows > KCI_TEST_EXACT_LIMIT
