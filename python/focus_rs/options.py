"""The options of the structure step, typed: `DiscoverOptions`, `KCIOptions` and their choices.

Each choice is a `Literal` type, written here once: type checkers catch a mistyped option
(``discover_structure(..., test="kcii")``), the run-time checks and the command line take their
allowed values from the same types, and the compiled core converts the options object once, at
the call. An options object checks every field when it is made, with an error naming the field,
so one that exists holds valid values. The limits (`MAX_SAMPLES`, ...) are the core's.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Any, Literal

from focus_rs import _core

__all__ = [
    "DiscoverOptions",
    "KCIOptions",
    "CITestName",
    "ConditioningRuleName",
    "TargetName",
    "ThresholdRuleName",
    "Threshold",
    "KernelWidthRuleName",
    "KernelWidth",
    "NullName",
    "LargeNRoute",
    "BackendName",
    "choices",
    "MIN_ROWS",
    "MAX_SAMPLES",
    "MAX_REPEATS",
    "MAX_JOBS",
    "MAX_NULL_SAMPLES",
]

CITestName = Literal["kci", "fisherz"]
"""The conditional-independence test: the kernel test, or linear partial correlation (FOCUS(-KCI))."""
ConditioningRuleName = Literal["temporal", "all", "none"]
"""The conditioning set of test (input i, target j)."""
TargetName = Literal["next", "delta"]
"""The t+1 quantity tested: s_{t+1} or s_{t+1} - s_t."""
ThresholdRuleName = Literal["auto", "gap", "fdr", "alpha"]
"""The rule that picks p* (edge iff p <= p*)."""
LeveledThresholdRuleName = Literal["fdr", "alpha"]
Threshold = ThresholdRuleName | float | tuple[LeveledThresholdRuleName, float]
"""A rule name, a fixed level alpha in (0, 1), or a rule with its level: ("fdr", q) / ("alpha", a)."""
KernelWidthRuleName = Literal["auto", "empirical", "median", "gp"]
"""A kernel-width rule of the KCI test."""
KernelWidth = KernelWidthRuleName | float
"""A width rule, or the width sigma (theta = 1 / sigma^2) of every kernel."""
NullName = Literal["gamma", "spectral"]
"""The null distribution of the KCI statistic."""
LargeNRoute = Literal["auto", "block", "residual", "subsample"]
"""How many rows the tests see above `max_samples`: the block or the residual test over every row, or subsamples."""
BackendName = Literal["local", "ray"]
"""Where the large-n routes' units run: threads here, or Ray tasks."""

# The fewest rows a test accepts (z-scoring and the Gamma moments need spread) and the core's
# upper bounds on the options.
MIN_ROWS: int = _core.MIN_ROWS
MAX_SAMPLES: int = _core.MAX_SAMPLES
MAX_REPEATS: int = _core.MAX_REPEATS
MAX_JOBS: int = _core.MAX_JOBS
MAX_NULL_SAMPLES: int = _core.MAX_NULL_SAMPLES


def choices(literal: Any) -> tuple[str, ...]:
    """The values of a `Literal` choice type, in order: ``choices(CITestName) == ("kci", "fisherz")``."""
    return tuple(typing.get_args(literal))


@dataclass(frozen=True)
class KCIOptions:
    """The options of one KCI test (`focus_rs.kci_test` fills one from its keyword arguments).

    Attributes:
        kernel_width: "empirical" (causal-learn's fixed widths), "median" (median heuristic),
            "gp" (z-kernel learned by Gaussian-process marginal likelihood), "auto" (the
            calibrated default: "gp" when z is given, "empirical" otherwise) or a positive
            number, the width sigma (theta = 1 / sigma^2) of every kernel.
        null: "gamma" (Gamma approximation, survival function) or "spectral" (eigenvalue null
            with `null_samples` seeded chi-square draws).
        epsilon: ridge of the kernel regression on z (reference 1e-3; learned with "gp").
        null_samples: draws of the spectral null (1 .. `MAX_NULL_SAMPLES`).
        seed: seed of the spectral draws and of any subsample (median rule, GP fit).
        exact_reference: reproduce causal-learn's eigen-truncated Gamma moments exactly instead
            of the fast untruncated trace identities (which move p by about 1e-5).
    """

    kernel_width: KernelWidth = "auto"
    null: NullName = "gamma"
    epsilon: float = 1e-3
    null_samples: int = 5000
    seed: int = 0
    exact_reference: bool = False

    def __post_init__(self) -> None:
        # Imported here: the checks read this module's choices and limits.
        from focus_rs import _validation as check

        _set(self, "kernel_width", check.kernel_width(self.kernel_width))
        _set(self, "null", check.choice("null", self.null, choices(NullName)))
        _set(self, "epsilon", check.positive_float("epsilon", self.epsilon))
        _set(
            self, "null_samples", check.integer("null_samples", self.null_samples, minimum=1, maximum=MAX_NULL_SAMPLES)
        )
        _set(self, "seed", check.seed(self.seed))
        check.boolean("exact_reference", self.exact_reference)


@dataclass(frozen=True)
class DiscoverOptions:
    """The options of the FOCUS sweep (`focus_rs.discover_structure` fills one from its keyword
    arguments; `focus-rs discover` takes each as a flag).

    Attributes:
        test: "kci" (kernel test) or "fisherz" (linear partial correlation: FOCUS(-KCI)).
        rule: conditioning set of the test (input i, target j): "temporal" (FOCUS: all other
            time-t inputs), "all" (also the other t+1 targets: FOCUS(-CONDITION)) or "none".
        threshold: "auto" (the project default), "gap" (the paper's rule), "fdr"
            (Benjamini-Hochberg, q = 0.05), "alpha" (0.01), a level alpha in (0, 1), or
            ("fdr", q) / ("alpha", a).
        target: "next" (s_{t+1}) or "delta" (s_{t+1} - s_t).
        kernel_width: the KCI tests' width rule: "auto" (the calibrated default, the GP-learned
            z-kernel), "empirical", "median", "gp", or the width sigma of every kernel (see
            `KCIOptions`).
        max_samples: rows per sweep; with more rows, `repeats` seeded subsamples of this size
            are swept and each edge gets the share of subsamples that kept it.
        repeats: subsamples when there are more than `max_samples` rows (ignored otherwise: one
            sweep on all rows).
        seed: seed of the subsamples and of any random draws.
        n_jobs: worker threads (None or -1: all cores, kept as None). Results do not depend on it.
        subtract_own_state: for i != j test s'_j - s_j instead of s'_j (the same hypothesis when
            s_j is conditioned on, an easier regression). Needs target "next" and rule
            "temporal" or "all". None (the default): on for the residual large-n route, whose
            regressions of the target on z must be accurate to a fraction of the target's noise
            (the car's positions move by 1/1000 of their spread per step: with s'_j itself the
            route keeps false edges between them), off elsewhere (the exact test's results as
            they were). The structure's options record what was applied.
        large_n: "auto" (the subsample vote; the block route above max_samples once
            `focus_rs.large_n.AUTO_BLOCK_ROUTE` is on), "block" (the block KCI test over every
            row; an error where it does not apply) or "subsample".
        block_size: rows per block of the block route (None: n / 100 within [100, 500]).
        backend: "local" (threads) or "ray" (the block route's units as Ray tasks; the
            `distributed` extra). Results are bit-identical between backends.
    """

    test: CITestName = "kci"
    rule: ConditioningRuleName = "temporal"
    threshold: Threshold = "auto"
    target: TargetName = "next"
    kernel_width: KernelWidth = "auto"
    max_samples: int = 2000
    repeats: int = 1
    seed: int = 0
    n_jobs: int | None = None
    subtract_own_state: bool | None = None
    large_n: LargeNRoute = "auto"
    block_size: int | None = None
    backend: BackendName = "local"

    def __post_init__(self) -> None:
        # Imported here: the checks read this module's choices and limits.
        from focus_rs import _validation as check

        _set(self, "test", check.choice("test", self.test, choices(CITestName)))
        _set(self, "rule", check.choice("rule", self.rule, choices(ConditioningRuleName)))
        check.threshold(self.threshold)
        if isinstance(self.threshold, list):  # a pair given as a list (JSON, TOML): frozen as a tuple
            _set(self, "threshold", tuple(self.threshold))
        _set(self, "target", check.choice("target", self.target, choices(TargetName)))
        _set(self, "kernel_width", check.kernel_width(self.kernel_width))
        _set(
            self,
            "max_samples",
            check.integer("max_samples", self.max_samples, minimum=MIN_ROWS, maximum=MAX_SAMPLES),
        )
        _set(self, "repeats", check.integer("repeats", self.repeats, minimum=1, maximum=MAX_REPEATS))
        _set(self, "seed", check.seed(self.seed))
        _set(self, "n_jobs", check.n_jobs(self.n_jobs))
        if self.subtract_own_state is not None:
            check.boolean("subtract_own_state", self.subtract_own_state)
        _set(self, "large_n", check.choice("large_n", self.large_n, choices(LargeNRoute)))
        if self.block_size is not None:
            _set(self, "block_size", check.integer("block_size", self.block_size, minimum=1))
        _set(self, "backend", check.choice("backend", self.backend, choices(BackendName)))

    @property
    def threshold_rule(self) -> tuple[ThresholdRuleName, float | None]:
        """The threshold as (rule, level): level None for "auto" and "gap", the default level of
        a bare "fdr" / "alpha", ("alpha", a) for a number. This is the form the core converts."""
        from focus_rs import _validation as check

        rule, level = check.threshold(self.threshold)
        return typing.cast(ThresholdRuleName, rule), level

    def keywords(self) -> dict[str, Any]:
        """The options as `discover_structure` keyword arguments."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def _set(options: Any, name: str, value: Any) -> None:
    """Stores the checked (normalised) value of a field of a frozen options object."""
    object.__setattr__(options, name, value)
