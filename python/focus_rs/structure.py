"""Causal structure discovery for FOCUS: `kci_test`, `discover_structure`, `CausalStructure`.

The numerics run in the Rust core (`focus_rs._core`); this module checks inputs, names things and
stores results. numpy only (matplotlib is imported by `CausalStructure.plot` when it is called).

Constant columns (documented behaviour): a constant column carries no information. It is z-scored
to zeros, so a constant x or y gives a kernel that is identically zero after centring, statistic
0 and p-value 1 (no evidence of dependence, hence no edge); a constant conditioning column simply
drops out of z. No NaN p-value is ever returned.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from focus_rs import _core
from focus_rs import _validation as check
from focus_rs.errors import InvalidInputError, InvalidOptionError
from focus_rs.options import (
    BackendName,
    CITestName,
    ConditioningRuleName,
    DiscoverOptions,
    KCIOptions,
    KernelWidth,
    LargeNRoute,
    NullName,
    TargetName,
    Threshold,
    choices,
)

__all__ = [
    "DiscoverOptions",
    "KCIOptions",
    "KCIResult",
    "CausalStructure",
    "kci_test",
    "fisher_z_test",
    "discover_structure",
    "choose_threshold",
    "structure_accuracy",
    "auto_threshold_rule",
    "auto_kernel_width_rule",
]

# Tag and version of the JSON written by `CausalStructure.save`; `load` refuses anything else.
STRUCTURE_FORMAT = "focus-rs/causal-structure"
STRUCTURE_FORMAT_VERSION = 1

# The options' defaults, written once (in the options classes), for the keyword arguments below.
_KCI_DEFAULTS = KCIOptions()
_DISCOVER_DEFAULTS = DiscoverOptions()


@dataclass(frozen=True)
class KCIResult:
    """Outcome of one independence test.

    Attributes:
        pvalue: probability under the null of a statistic at least as large (in [0, 1], never NaN).
        statistic: the test statistic (KCI/HSIC V-statistic; |Fisher z| for the linear test).
        null: the null distribution used ("gamma" or "spectral").
        kernel_width: the width rule or number the test was run with.
        n_samples: rows used.
    """

    pvalue: float
    statistic: float
    null: str
    kernel_width: str | float
    n_samples: int


def _test_arrays(x: Any, y: Any, z: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int]:
    """x, y and the optional z of one test as validated float64 matrices, and their common row count."""
    arrays = {"x": check.as_data_matrix(x, "x"), "y": check.as_data_matrix(y, "y")}
    if z is not None:
        arrays["z"] = check.as_data_matrix(z, "z", allow_no_columns=True)
    n_rows = check.check_same_rows(arrays)
    return arrays["x"], arrays["y"], arrays.get("z"), n_rows


def kci_test(
    x: Any,
    y: Any,
    z: Any = None,
    *,
    kernel_width: KernelWidth = _KCI_DEFAULTS.kernel_width,
    null: NullName = _KCI_DEFAULTS.null,
    epsilon: float = _KCI_DEFAULTS.epsilon,
    null_samples: int = _KCI_DEFAULTS.null_samples,
    seed: int = _KCI_DEFAULTS.seed,
    exact_reference: bool = _KCI_DEFAULTS.exact_reference,
    n_jobs: int | None = None,
    large_n: LargeNRoute = "auto",
    block_size: int | None = None,
    episode_starts: Any = None,
) -> KCIResult:
    """Kernel (conditional) independence test of x and y given z.

    Args:
        x, y: (n, d) arrays (a 1-D array is one variable).
        z: (n, d_z) conditioning set, or None for the unconditional test (HSIC). A z with zero
            columns is the unconditional test too.
        kernel_width, null, epsilon, null_samples, seed, exact_reference: the test's options,
            documented in `focus_rs.KCIOptions` (one is made from them and checked).
        n_jobs: threads for the test's independent blocks (the z and x factorisations, column
            blocks of the solves, row blocks of R K R; None or -1: all cores). The blocks are
            fixed, so the result is bit-identical for any n_jobs.
        large_n: "auto" (the exact test; above 5000 rows the block test once
            `focus_rs.large_n.AUTO_BLOCK_ROUTE` is on, docs/LARGE_N.md), "block" (the block KCI
            test over every row, kernel_width "auto"/"gp", Gamma null), "residual" (the
            cross-fitted residual test with a batch-means F null, >= 500 rows) or "subsample" (exact).
        block_size: rows per block of the block test (None: n / 100 within [100, 500]).
        episode_starts: first row of each episode (sorted, starting at 0), when the rows are
            time steps of episodes laid end to end: the residual test then makes its batch means
            of whole episodes. Only the residual route reads them (the exact and block tests
            assume independent rows), so another route with episode_starts is an error.

    With `kernel_width="empirical", null="gamma"` this reproduces causal-learn 0.1.4.8's
    `KCI_CInd().compute_pvalue(x, y, z)` (`KCI_UInd` when z is None), except that p comes from
    the survival function instead of `1 - cdf` and so does not underflow to 0.
    """
    x_matrix, y_matrix, z_matrix, n_rows = _test_arrays(x, y, z)
    if z_matrix is not None and z_matrix.shape[1] == 0:
        z_matrix = None
    check.check_min_rows(n_rows, what="kci_test")
    options = KCIOptions(
        kernel_width=kernel_width,
        null=null,
        epsilon=epsilon,
        null_samples=null_samples,
        seed=seed,
        exact_reference=exact_reference,
    )
    jobs = check.n_jobs(n_jobs)
    from focus_rs import large_n as _large_n

    route = check.choice("large_n", large_n, choices(LargeNRoute))
    block_ok = options.kernel_width in ("auto", "gp") and options.null == "gamma" and not options.exact_reference
    if route == "block" and not block_ok:
        raise InvalidOptionError(
            "large_n='block' needs kernel_width 'auto' or 'gp', null='gamma' and exact_reference=False"
        )
    auto_block = _large_n.AUTO_BLOCK_ROUTE and n_rows > _large_n.KCI_TEST_EXACT_LIMIT
    if route == "residual" and not block_ok:
        raise InvalidOptionError(
            "large_n='residual' needs kernel_width 'auto' or 'gp', null='gamma' and exact_reference=False"
        )
    episodes = _large_n.check_episode_starts(episode_starts, n_rows)
    takes_residual = route == "residual" or (route == "auto" and block_ok and _large_n.auto_residual(n_rows))
    takes_block = route == "block" or (route == "auto" and block_ok and auto_block)
    if episodes is not None and not takes_residual:
        raise InvalidOptionError(
            "episode_starts is read by the residual test only (large_n='residual'); the "
            f"{'block' if takes_block else 'exact'} test this call takes assumes independent rows"
        )
    if takes_residual:
        res = _large_n.residual_test(
            x_matrix, y_matrix, z_matrix, seed=options.seed, n_jobs=jobs, episode_starts=episodes
        )
        return KCIResult(
            pvalue=res.pvalue, statistic=res.statistic, null="F", kernel_width=options.kernel_width, n_samples=n_rows
        )
    if takes_block:
        pvalue, statistic, _, _ = _large_n.block_kci_test(
            x_matrix, y_matrix, z_matrix, block_size=block_size, seed=options.seed, n_jobs=jobs
        )
        return KCIResult(
            pvalue=pvalue,
            statistic=statistic,
            null=options.null,
            kernel_width=options.kernel_width,
            n_samples=n_rows,
        )
    pvalue, statistic = _core.kci_test(x_matrix, y_matrix, z_matrix, options, jobs)
    return KCIResult(
        pvalue=float(pvalue),
        statistic=float(statistic),
        null=options.null,
        kernel_width=options.kernel_width,
        n_samples=n_rows,
    )


def fisher_z_test(x: Any, y: Any, z: Any = None) -> KCIResult:
    """Fisher-z partial-correlation test of one column x against one column y given z (linear).

    The statistic is sqrt(n - |z| - 3) |atanh r| with r the partial correlation; the p-value is
    two-sided normal. causal-learn's `fisherz` semantics.
    """
    x_matrix, y_matrix, z_matrix, n_rows = _test_arrays(x, y, z)
    for name, matrix in (("x", x_matrix), ("y", y_matrix)):
        if matrix.shape[1] != 1:
            raise InvalidInputError(f"fisher_z_test needs one column in {name}, got {matrix.shape[1]}")
    check.check_min_rows(n_rows, what="fisher_z_test")
    pvalue, statistic = _core.fisher_z_test(x_matrix, y_matrix, z_matrix)
    return KCIResult(
        pvalue=float(pvalue), statistic=float(statistic), null="normal", kernel_width="linear", n_samples=n_rows
    )


def auto_threshold_rule() -> tuple[str, float | None]:
    """What `threshold="auto"` currently stands for on the exact and subsample routes, as (rule,
    level), e.g. ("alpha", 0.01). The large-n routes resolve it with the row count n:
    `focus_rs.large_n.large_n_auto_level(n)`."""
    rule, level = _core.auto_threshold_rule()
    return str(rule), (None if level is None else float(level))


def auto_kernel_width_rule() -> str:
    """What `kernel_width="auto"` currently stands for ("empirical", "gp", ...)."""
    rule, _ = _core.auto_width_rule()
    return str(rule)


def choose_threshold(pvalues: Any, threshold: Threshold = "auto") -> float:
    """p* of a threshold rule for a list (or matrix) of p-values: edge iff p <= p*.

    `threshold` as in `discover_structure`. The rules (`gap` the paper's, `fdr` Benjamini-Hochberg,
    `alpha` a fixed level, `auto` the project default) are documented in the Rust core
    (`rust/src/threshold.rs`), ties and degenerate lists included.
    """
    if _is_non_numeric(pvalues):
        raise TypeError(f"pvalues must be numeric, got {type(pvalues).__name__}")
    rule, level = check.threshold(threshold)
    flat = np.ascontiguousarray(np.asarray(pvalues, dtype=np.float64).ravel())
    return float(_core.choose_threshold(flat, rule, level))


def _is_non_numeric(values: Any) -> bool:
    try:
        return np.asarray(values).dtype.kind not in "biuf"
    except (TypeError, ValueError):
        return True


def discover_structure(
    states: Any,
    actions: Any,
    next_states: Any,
    *,
    test: CITestName = _DISCOVER_DEFAULTS.test,
    rule: ConditioningRuleName = _DISCOVER_DEFAULTS.rule,
    threshold: Threshold = _DISCOVER_DEFAULTS.threshold,
    target: TargetName = _DISCOVER_DEFAULTS.target,
    kernel_width: KernelWidth = _DISCOVER_DEFAULTS.kernel_width,
    max_samples: int = _DISCOVER_DEFAULTS.max_samples,
    repeats: int = _DISCOVER_DEFAULTS.repeats,
    seed: int = _DISCOVER_DEFAULTS.seed,
    n_jobs: int | None = _DISCOVER_DEFAULTS.n_jobs,
    names: Sequence[str] | None = None,
    progress: bool | Callable[[int, int], Any] = False,
    subtract_own_state: bool | None = _DISCOVER_DEFAULTS.subtract_own_state,
    large_n: LargeNRoute = _DISCOVER_DEFAULTS.large_n,
    block_size: int | None = _DISCOVER_DEFAULTS.block_size,
    episode_starts: Any = None,
    backend: BackendName = _DISCOVER_DEFAULTS.backend,
) -> CausalStructure:
    """Learn the FOCUS causal mask: which time-t inputs (states, actions) cause which t+1 states.

    Args:
        states: (n, n_s) states s_t.
        actions: (n, n_a) actions a_t; n_a may be 0 (autonomous systems), or None for no actions.
        next_states: (n, n_s) states s_{t+1} (same width as `states`).
        test, rule, threshold, target, kernel_width, max_samples, repeats, seed, n_jobs,
            subtract_own_state, large_n, block_size, backend: the sweep's options, documented in
            `focus_rs.DiscoverOptions` (one is made from them and checked before any work).
        names: n_s + n_a variable names (states then actions); targets get a prime.
        progress: True draws a tqdm progress bar; a callable is called as progress(done, total).
        episode_starts: first row of each episode (sorted, starting at 0), when the rows are
            time steps of episodes laid end to end; checked and recorded. The residual route
            makes its batch means of whole episodes when there are enough of them; the block
            route's serial-dependence correction needs rows in time order within episodes.

    Returns:
        A `CausalStructure` with p-values and mask of shape (n_s + n_a, n_s).
    """
    state_matrix = check.as_data_matrix(states, "states")
    n_rows_states = state_matrix.shape[0]
    if actions is None:
        action_matrix = np.zeros((n_rows_states, 0))
    else:
        action_matrix = check.as_data_matrix(actions, "actions", allow_no_columns=True)
    next_matrix = check.as_data_matrix(next_states, "next_states")
    n_rows = check.check_same_rows({"states": state_matrix, "actions": action_matrix, "next_states": next_matrix})
    n_states, n_actions = state_matrix.shape[1], action_matrix.shape[1]
    if next_matrix.shape[1] != n_states:
        raise InvalidInputError(
            f"next_states must have one column per state dimension ({n_states}, the width of "
            f"states), got {next_matrix.shape[1]}"
        )
    options = DiscoverOptions(
        test=test,
        rule=rule,
        threshold=threshold,
        target=target,
        kernel_width=kernel_width,
        max_samples=max_samples,
        repeats=repeats,
        seed=seed,
        n_jobs=n_jobs,
        subtract_own_state=subtract_own_state,
        large_n=large_n,
        block_size=block_size,
        backend=backend,
    )
    record = _options_record(options)
    input_names, target_names = check.variable_names(names, n_states, n_actions)
    report = check.progress(progress)
    check.check_min_rows(min(n_rows, options.max_samples), what="discover_structure")
    from focus_rs import large_n as _large_n

    episodes = _large_n.check_episode_starts(episode_starts, n_rows)
    route = _large_n.choose_route(
        large_n=options.large_n,
        n_rows=n_rows,
        max_samples=options.max_samples,
        repeats=options.repeats,
        test=options.test,
        rule=options.rule,
        kernel_width=options.kernel_width,
        block_size=options.block_size,
    )
    if options.backend == "ray" and route not in ("block", "residual"):
        raise InvalidOptionError(
            "backend='ray' runs the large-n routes only; use large_n='residual' or 'block' "
            "(or 'auto' above max_samples)"
        )
    record["large_n"] = route
    subtract = options.subtract_own_state
    if subtract is None:
        subtract = route == "residual" and options.target == "next" and options.rule in ("temporal", "all")
        options = dataclasses.replace(options, subtract_own_state=subtract)
        record["subtract_own_state"] = subtract
    if route in ("block", "residual") and options.threshold_rule[0] == "auto":
        # The large-n routes resolve "auto" with the row count; the record says what was applied.
        record["threshold"] = "auto=" + check.threshold_label(*_large_n.large_n_threshold("auto", None, n_rows))

    bar = None
    callback: Callable[[int, int], Any] | None = None
    if report is True:
        from tqdm.auto import tqdm

        tty = sys.stderr.isatty()
        # Off a terminal (a log file, CI): a redraw at most every 30 s, and the final count kept.
        bar = tqdm(total=None, desc="CI tests", unit="test", leave=not tty, mininterval=0.1 if tty else 30.0)

        def callback(done: int, total: int) -> None:
            if bar.total != total:
                bar.total = total
            bar.update(done - bar.n)  # update, not refresh: honours mininterval

    elif callable(report):
        callback = report
    try:
        threshold_rule, threshold_level = options.threshold_rule
        request = _large_n.LargeNSweep(
            state_matrix,
            action_matrix,
            next_matrix,
            target=options.target,
            subtract_own_state=subtract,
            threshold_rule=threshold_rule,
            threshold_level=threshold_level,
            seed=options.seed,
            n_jobs=options.n_jobs,
            backend=options.backend,
            progress=callback,
            episode_starts=episodes,
        )
        if route == "block":
            raw, plan = _large_n.block_discover(request, max_samples=options.max_samples, block_size=options.block_size)
            record.update(block_size=plan.block_size, pilot_size=plan.pilot_size, blocks=plan.n_blocks)
            sweep = _Sweep.from_block_route(raw)
        elif route == "residual":
            raw, plan = _large_n.residual_discover(request)
            record.update(pilot_size=plan.pilot_size, batches=plan.n_blocks)
            sweep = _Sweep.from_block_route(raw)
        else:
            sweep = _Sweep.from_core(_core.discover(state_matrix, action_matrix, next_matrix, options, callback))
    finally:
        if bar is not None:
            bar.close()
    structure = CausalStructure(
        pvalues=sweep.pvalues,
        mask=sweep.mask,
        threshold=sweep.threshold,
        edge_frequency=sweep.edge_frequency,
        statistics=sweep.statistics,
        repeat_pvalues=sweep.repeat_pvalues,
        repeat_thresholds=sweep.repeat_thresholds,
        input_names=input_names,
        target_names=target_names,
        n_states=n_states,
        n_actions=n_actions,
        n_samples=n_rows,
        samples_per_sweep=sweep.samples_per_sweep,
        sweeps=sweep.sweeps,
        options=record,
        version=_core.__version__,
    )
    # Rows the p-values are worth: n / (serial-dependence inflation) of the least informed test
    # on the block route; elsewhere the rows each sweep used (no serial correction is made).
    if sweep.effective_samples is not None:
        structure.effective_samples = float(np.min(sweep.effective_samples))
        structure.effective_samples_matrix = sweep.effective_samples
    else:
        structure.effective_samples = float(structure.samples_per_sweep)
        structure.effective_samples_matrix = np.full(structure.shape, float(structure.samples_per_sweep))
    structure.episode_starts = episodes
    return structure


def _options_record(options: DiscoverOptions) -> dict[str, Any]:
    """The options as `CausalStructure.options` records them: readable labels, and what the "auto"
    defaults stood for, so a saved structure says what was run."""
    threshold_rule, threshold_level = options.threshold_rule
    threshold = check.threshold_label(threshold_rule, threshold_level)
    if threshold_rule == "auto":
        threshold = "auto=" + check.threshold_label(*auto_threshold_rule())
    kernel_width: str | float = options.kernel_width
    if kernel_width == "auto" and options.test == "kci":
        kernel_width = "auto=" + auto_kernel_width_rule()
    return {
        "test": options.test,
        "rule": options.rule,
        "threshold": threshold,
        "target": options.target,
        "kernel_width": kernel_width,
        "max_samples": options.max_samples,
        "repeats": options.repeats,
        "seed": options.seed,
        "subtract_own_state": options.subtract_own_state,
    }


@dataclass(frozen=True)
class _Sweep:
    """The arrays of one route's sweep, as `CausalStructure` takes them."""

    pvalues: np.ndarray
    statistics: np.ndarray
    edge_frequency: np.ndarray
    mask: np.ndarray
    threshold: float
    repeat_pvalues: np.ndarray
    repeat_thresholds: Sequence[float]
    samples_per_sweep: int
    sweeps: int
    # Rows each p-value is worth (the block route's serial-dependence correction), or None.
    effective_samples: np.ndarray | None = None

    @classmethod
    def from_core(cls, result: _core.SweepResult) -> _Sweep:
        return cls(
            pvalues=result.pvalues,
            statistics=result.statistics,
            edge_frequency=result.edge_frequency,
            mask=result.mask,
            threshold=result.threshold,
            repeat_pvalues=result.repeat_pvalues,
            repeat_thresholds=result.repeat_thresholds,
            samples_per_sweep=result.samples_per_sweep,
            sweeps=result.sweeps,
        )

    @classmethod
    def from_block_route(cls, raw: dict[str, Any]) -> _Sweep:
        """The block route's dict: the fields of `_core.SweepResult` plus `effective_samples`."""
        return cls(
            pvalues=raw["pvalues"],
            statistics=raw["statistics"],
            edge_frequency=raw["edge_frequency"],
            mask=raw["mask"],
            threshold=float(raw["threshold"]),
            repeat_pvalues=raw["repeat_pvalues"],
            repeat_thresholds=raw["repeat_thresholds"],
            samples_per_sweep=int(raw["samples_per_sweep"]),
            sweeps=int(raw["sweeps"]),
            effective_samples=np.asarray(raw["effective_samples"]),
        )


def structure_accuracy(mask: Any, true_mask: Any) -> float:
    """Share of the n_x * n_s cells where `mask` equals `true_mask` (the paper's accuracy).

    Both must be bool (or 0/1) arrays of the same shape; anything else is an error naming
    `true_mask`.
    """
    mask = np.asarray(mask)
    truth = np.asarray(true_mask)
    if truth.dtype.kind not in "biu":
        raise TypeError(f"true_mask must be a bool (or 0/1) array, got dtype {truth.dtype}")
    if truth.shape != mask.shape:
        raise InvalidInputError(f"true_mask must have shape {mask.shape}, got {truth.shape}")
    if truth.dtype.kind != "b" and not np.isin(truth, (0, 1)).all():
        raise InvalidInputError("true_mask must hold only 0/1 (or booleans)")
    return float(np.mean(mask.astype(bool) == truth.astype(bool)))


class CausalStructure:
    """A learned (inputs at t) x (states at t+1) causal structure.

    Attributes:
        pvalues: (n_s + n_a, n_s) p-values; rows = inputs at t (states then actions), columns =
            states at t+1. With several subsample sweeps: the median over sweeps.
        mask: bool array of the same shape; edge (i, j) means input i causes state j at t+1.
            One sweep: `pvalues <= threshold`. Several: the majority vote of the sweeps
            (`edge_frequency > 0.5`).
        threshold: p* of the threshold rule (median over sweeps when there are several).
        edge_frequency: share of sweeps that kept each edge (0 or 1 with one sweep).
        statistics: test statistics, same shape (median over sweeps).
        repeat_pvalues: (sweeps, n_s + n_a, n_s) p-values of each sweep.
        repeat_thresholds: p* of each sweep.
        input_names, target_names: row and column names.
        n_states, n_actions: n_s, n_a.
        n_samples: rows given; samples_per_sweep: rows each sweep used; sweeps: how many sweeps.
        options: the discover_structure options (test, rule, threshold, target, kernel_width,
            max_samples, repeats, seed).
        version: focus-rs version that produced it.
    """

    # Set by discover_structure after construction (rows the p-values are worth; episode boundaries).
    effective_samples: float
    effective_samples_matrix: np.ndarray
    episode_starts: np.ndarray | None

    def __init__(
        self,
        *,
        pvalues: Any,
        mask: Any,
        threshold: float,
        edge_frequency: Any,
        statistics: Any,
        repeat_pvalues: Any,
        repeat_thresholds: Sequence[float],
        input_names: Sequence[str],
        target_names: Sequence[str],
        n_states: int,
        n_actions: int,
        n_samples: int,
        samples_per_sweep: int,
        sweeps: int,
        options: dict[str, Any],
        version: str,
    ) -> None:
        self.n_states = check.integer("n_states", n_states, minimum=1)
        self.n_actions = check.integer("n_actions", n_actions, minimum=0)
        shape = (self.n_states + self.n_actions, self.n_states)
        self.pvalues = _matrix_of_shape(pvalues, "pvalues", shape, np.float64)
        if np.any((self.pvalues < 0) | (self.pvalues > 1)) or not np.all(np.isfinite(self.pvalues)):
            raise InvalidInputError("pvalues must all be probabilities in [0, 1]")
        self.mask = _matrix_of_shape(mask, "mask", shape, bool)
        self.edge_frequency = _matrix_of_shape(edge_frequency, "edge_frequency", shape, np.float64)
        if np.any((self.edge_frequency < 0) | (self.edge_frequency > 1)):
            raise InvalidInputError("edge_frequency must lie in [0, 1]")
        self.statistics = _matrix_of_shape(statistics, "statistics", shape, np.float64)
        self.sweeps = check.integer("sweeps", sweeps, minimum=1)
        self.repeat_pvalues = _matrix_of_shape(repeat_pvalues, "repeat_pvalues", (self.sweeps, *shape), np.float64)
        if np.any((self.repeat_pvalues < 0) | (self.repeat_pvalues > 1)):
            raise InvalidInputError("repeat_pvalues must all be probabilities in [0, 1]")
        self.repeat_thresholds = _matrix_of_shape(repeat_thresholds, "repeat_thresholds", (self.sweeps,), np.float64)
        threshold_value = float(threshold)
        if not (0.0 <= threshold_value <= 1.0):
            raise InvalidInputError(f"threshold must be a p-value level in [0, 1], got {threshold!r}")
        self.threshold = threshold_value
        self.input_names = [str(name) for name in input_names]
        self.target_names = [str(name) for name in target_names]
        if len(self.input_names) != shape[0] or len(self.target_names) != shape[1]:
            raise InvalidInputError(
                f"expected {shape[0]} input names and {shape[1]} target names, got "
                f"{len(self.input_names)} and {len(self.target_names)}"
            )
        self.n_samples = check.integer("n_samples", n_samples, minimum=1)
        self.samples_per_sweep = check.integer("samples_per_sweep", samples_per_sweep, minimum=1)
        self.options = dict(options)
        self.version = str(version)

    @property
    def shape(self) -> tuple[int, int]:
        """(n_s + n_a, n_s)."""
        return self.pvalues.shape

    @property
    def n_edges(self) -> int:
        """Number of edges in the mask."""
        return int(self.mask.sum())

    def accuracy(self, true_mask: Any) -> float:
        """Share of the n_x * n_s cells where the mask equals `true_mask` (the paper's accuracy)."""
        return structure_accuracy(self.mask, true_mask)

    def format_matrix(self, *, values: Literal["pvalues", "edge_frequency"] = "pvalues") -> str:
        """The p-value (or edge-frequency) matrix as text, an asterisk marking each edge.

        Columns are as wide as their widest entry, so rows stay aligned for names of any length.
        """
        from focus_rs.graph import format_matrix_text

        matrix = {"pvalues": self.pvalues, "edge_frequency": self.edge_frequency}.get(values)
        if matrix is None:
            raise InvalidOptionError(f"values must be 'pvalues' or 'edge_frequency', got {values!r}")
        cells = [
            [f"{matrix[i, j]:.2e}" if values == "pvalues" else f"{matrix[i, j]:.2f}" for j in range(self.n_states)]
            for i in range(len(self.input_names))
        ]
        lines = format_matrix_text(self.input_names, self.target_names, cells, self.mask)
        lines.append(
            f"* = edge ({self.n_edges} of {self.mask.size}); threshold {self.options.get('threshold')} "
            f"-> p* = {self.threshold:.3g}"
        )
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (
            f"CausalStructure({self.shape[0]} inputs x {self.shape[1]} targets, {self.n_edges} edges, "
            f"p* = {self.threshold:.3g}, n = {self.n_samples})"
        )

    def plot(self, path: str | os.PathLike[str], names: Sequence[str] | None = None, *, true_mask: Any = None) -> str:
        """Save a figure: -log10 p-value heat map (left) and the mask with edge frequencies (right).

        `names` overrides the input names (n_s + n_a of them, states then actions); the targets
        are then named after the states with a prime. `true_mask` (where the truth is known):
        the mask panel outlines false edges (learned, not true) in red and missing edges (true,
        not learned) in orange, and its title counts them. Returns the path written.
        """
        target = check.path(path, "path")
        truth = None
        if true_mask is not None:
            structure_accuracy(self.mask, true_mask)  # validates shape and dtype before drawing
            truth = np.asarray(true_mask).astype(bool)
        if names is None:
            input_names, target_names = self.input_names, self.target_names
        else:
            input_names, target_names = check.variable_names(names, self.n_states, self.n_actions)
        # The object-oriented API with an Agg canvas: no pyplot state, no GUI backend.
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        n_inputs, n_targets = self.shape
        figure = Figure(figsize=(3.0 + 1.8 * n_targets, 1.5 + 0.45 * n_inputs), layout="constrained")
        FigureCanvasAgg(figure)
        heat_axes, mask_axes = figure.subplots(1, 2)
        # -log10 p with p clipped at 1e-16 so p = 0 (underflow) stays finite.
        strength = -np.log10(np.clip(self.pvalues, 1e-16, 1.0))
        image = heat_axes.imshow(strength, cmap="viridis", aspect="auto", vmin=0.0)
        figure.colorbar(image, ax=heat_axes, label="-log10 p (capped at 16)")
        heat_axes.set_title("p-values")
        # Dark text on the bright (strong) end of viridis, light text elsewhere.
        bright = strength > 0.6 * max(float(strength.max()), 1e-12)
        for i in range(n_inputs):
            for j in range(n_targets):
                heat_axes.text(
                    j,
                    i,
                    f"{self.pvalues[i, j]:.1e}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="k" if bright[i, j] else "w",
                )
        mask_axes.imshow(self.mask.astype(float), cmap="Greys", vmin=0.0, vmax=1.0, aspect="auto")
        mask_axes.set_title(f"mask ({self.n_edges} edges, p* = {self.threshold:.2g})")
        if truth is not None:
            from focus_rs.graph import mark_mask_errors

            mark_mask_errors(mask_axes, self.mask, truth)
        for i in range(n_inputs):
            for j in range(n_targets):
                mask_axes.text(
                    j,
                    i,
                    f"{self.edge_frequency[i, j]:.2f}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="w" if self.mask[i, j] else "k",
                )
        for axes in (heat_axes, mask_axes):
            axes.set_xticks(range(n_targets), target_names, rotation=45, ha="right")
            axes.set_yticks(range(n_inputs), input_names)
            axes.set_xlabel("state at t+1")
            axes.set_ylabel("input at t")
        figure.savefig(target, dpi=110)
        return target

    def to_dict(self) -> dict[str, Any]:
        """Everything as JSON-compatible Python objects (see `save`)."""
        return {
            "format": STRUCTURE_FORMAT,
            "format_version": STRUCTURE_FORMAT_VERSION,
            "version": self.version,
            "n_states": self.n_states,
            "n_actions": self.n_actions,
            "input_names": self.input_names,
            "target_names": self.target_names,
            "pvalues": self.pvalues.tolist(),
            "mask": self.mask.tolist(),
            "threshold": self.threshold,
            "edge_frequency": self.edge_frequency.tolist(),
            "statistics": self.statistics.tolist(),
            "repeat_pvalues": self.repeat_pvalues.tolist(),
            "repeat_thresholds": self.repeat_thresholds.tolist(),
            "n_samples": self.n_samples,
            "samples_per_sweep": self.samples_per_sweep,
            "sweeps": self.sweeps,
            "options": self.options,
        }

    def save(self, path: str | os.PathLike[str]) -> str:
        """Write the structure as JSON (all arrays, names, options and version). Returns the path."""
        target = check.path(path, "path")
        # Floats are written with repr precision, so load(save(s)) reproduces the arrays exactly.
        text = json.dumps(self.to_dict(), indent=1, allow_nan=False)
        # A hidden temporary file in the same folder, removed on any failure; one left by a killed
        # process is hidden and never read as a structure.
        from focus_rs.utils.checkpoint import atomic_write_bytes

        atomic_write_bytes(text.encode("utf-8"), target)
        return target

    @classmethod
    def from_dict(cls, data: Any, *, source: str = "structure") -> CausalStructure:
        """Rebuild from `to_dict` output, validating every field."""
        if not isinstance(data, dict):
            raise InvalidInputError(f"{source}: expected a JSON object, got {type(data).__name__}")
        if data.get("format") != STRUCTURE_FORMAT:
            raise InvalidInputError(f"{source}: not a focus-rs causal structure (format {data.get('format')!r})")
        if data.get("format_version") != STRUCTURE_FORMAT_VERSION:
            raise InvalidInputError(
                f"{source}: format_version {data.get('format_version')!r} is not supported "
                f"(this focus-rs reads {STRUCTURE_FORMAT_VERSION})"
            )
        required = (
            "version n_states n_actions input_names target_names pvalues mask threshold edge_frequency "
            "statistics repeat_pvalues repeat_thresholds n_samples samples_per_sweep sweeps options"
        ).split()
        missing = [key for key in required if key not in data]
        if missing:
            raise InvalidInputError(f"{source}: missing field(s) {', '.join(missing)}")
        if not isinstance(data["options"], dict):
            raise InvalidInputError(f"{source}: options must be an object")
        try:
            return cls(**{key: data[key] for key in required})
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{source}: invalid content: {exc}") from exc

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> CausalStructure:
        """Read a structure written by `save`; raises `InvalidInputError` on any inconsistency."""
        source = check.path(path, "path")
        with open(source, encoding="utf-8") as handle:
            try:
                data = json.load(handle)
            except json.JSONDecodeError as exc:
                raise InvalidInputError(f"{source}: not valid JSON ({exc})") from exc
            except UnicodeDecodeError as exc:
                raise InvalidInputError(f"{source}: not UTF-8 text, so not a structure file ({exc})") from exc
        return cls.from_dict(data, source=source)

    # ---------------------------------------------------------------- exports (focus_rs.graph)
    def __str__(self) -> str:
        """The summary line, then one line per edge (strongest first)."""
        from focus_rs.graph import edge_lines

        return "\n".join([repr(self), *("  " + line for line in edge_lines(self))])

    def with_names(self, names: Sequence[str]) -> CausalStructure:
        """A copy whose inputs are `names` (n_s + n_a: states then actions); targets get a prime.

        For a shipped env: `structure.with_names(focus_rs.graph.env_variable_names("car"))`.
        """
        input_names, target_names = check.variable_names(names, self.n_states, self.n_actions)
        data = self.to_dict()
        data.update(input_names=input_names, target_names=target_names)
        return CausalStructure.from_dict(data, source="with_names")

    def to_pandas(self, values: Literal["pvalues", "mask", "edge_frequency", "statistics", "edges"] = "pvalues") -> Any:
        """A matrix as a pandas DataFrame named by variables, or the long edge table (see focus_rs.graph)."""
        from focus_rs.graph import to_pandas

        return to_pandas(self, values)

    def to_networkx(self, *, include_non_edges: bool = False) -> Any:
        """A networkx DiGraph with pvalue/frequency/statistic edge attributes (see focus_rs.graph)."""
        from focus_rs.graph import to_networkx

        return to_networkx(self, include_non_edges=include_non_edges)

    def to_tigramite(self) -> dict[str, Any]:
        """Tigramite-style lagged graph arrays (graph, p_matrix, val_matrix, var_names)."""
        from focus_rs.graph import to_tigramite

        return to_tigramite(self)


def _matrix_of_shape(values: Any, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    """`values` as a fresh array of `dtype` and exactly `shape` (used when building/loading)."""
    try:
        array = np.array(values)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} is not a rectangular array: {exc}") from exc
    if array.shape != shape:
        raise InvalidInputError(f"{name} must have shape {shape}, got {array.shape}")
    if dtype is bool:
        if array.dtype.kind != "b":
            raise InvalidInputError(f"{name} must hold booleans, got dtype {array.dtype}")
        return array.astype(bool)
    if array.dtype.kind not in "iuf":
        raise InvalidInputError(f"{name} must hold numbers, got dtype {array.dtype}")
    converted: np.ndarray = array.astype(dtype)
    if not np.all(np.isfinite(converted)):
        raise InvalidInputError(f"{name} contains non-finite values")
    return converted
