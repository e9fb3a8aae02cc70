"""Ray backend of the large-n routes: the (block, input) units or the inputs as Ray tasks.

Each task computes a contiguous chunk of units with the same core function as the local
backend, on one thread; the chunks are put back in unit order, so the moments (and therefore
the p-values and the mask) are bit-identical to the local backend for the same seed.
The caller owns the Ray instance: `ray.init(...)` (or `ray.init(address=...)`) before the call;
when Ray is not initialised, a local instance is started with Ray's defaults.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from focus_rs.large_n import LargeNSweep, ResidualSettings

# Units per task: enough work per task (a few seconds) to hide Ray's scheduling cost.
UNITS_PER_TASK = 16


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("backend='ray' needs Ray: pip install 'focus-rs[distributed]' (or pip install ray)") from exc
    return ray


def _remote_tasks(function: Any) -> tuple[Any, Any]:
    """(ray, `function` as a one-CPU Ray task); starts a local Ray when none is initialised."""
    ray = _import_ray()
    if not ray.is_initialized():
        ray.init()
    return ray, ray.remote(num_cpus=1)(function)


def _without_progress(sweep: LargeNSweep) -> LargeNSweep:
    """The sweep as the tasks get it: the progress callback stays local (tasks report nothing)."""
    return replace(sweep, progress=None)


def _units_task(sweep: LargeNSweep, block_size: int, fits: np.ndarray, units: np.ndarray) -> np.ndarray:
    from focus_rs import _core

    return _core.large_n_units(sweep, block_size, fits, units, n_jobs=1)


def run_units(
    sweep: LargeNSweep,
    block_size: int,
    fits: np.ndarray,
    units: np.ndarray,
    *,
    units_per_task: int = UNITS_PER_TASK,
) -> np.ndarray:
    """Block moments of `units` (rows: block, input) computed as Ray tasks, in unit order."""
    ray, remote = _remote_tasks(_units_task)
    # The data and fits go to the object store once; every task reads the same copy.
    sweep_ref = ray.put(_without_progress(sweep))
    fits_ref = ray.put(fits)
    chunks = [units[start : start + units_per_task] for start in range(0, len(units), units_per_task)]
    futures = [remote.remote(sweep_ref, block_size, fits_ref, c) for c in chunks]
    return np.concatenate(ray.get(futures), axis=0)


def _residual_task(sweep: LargeNSweep, settings: ResidualSettings, inputs: list[int]) -> np.ndarray:
    from focus_rs import _core

    return _core.large_n_residual_sweep(sweep, inputs, sweep.seed, settings, n_jobs=1)


def run_residual_inputs(sweep: LargeNSweep, settings: ResidualSettings) -> np.ndarray:
    """Residual tests of every input (one Ray task per input), stacked in input order."""
    ray, remote = _remote_tasks(_residual_task)
    sweep_ref = ray.put(_without_progress(sweep))
    futures = [remote.remote(sweep_ref, settings, [i]) for i in range(sweep.n_inputs)]
    return np.concatenate(ray.get(futures), axis=0)
