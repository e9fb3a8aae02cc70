"""Ray backend of the large-n routes: the (block, input) units or the inputs as Ray tasks.

Each task computes a contiguous chunk of units with the same core function as the local
backend, on one thread; the chunks are put back in unit order, so the moments (and therefore
the p-values and the mask) are bit-identical to the local backend for the same seed.
The caller owns the Ray instance: `ray.init(...)` (or `ray.init(address=...)`) before the call;
when Ray is not initialised, a local instance is started with Ray's defaults.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# Units per task: enough work per task (a few seconds) to hide Ray's scheduling cost.
UNITS_PER_TASK = 16


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("backend='ray' needs Ray: pip install 'focus-rs[distributed]' (or pip install ray)") from exc
    return ray


def _units_task(
    arrays: tuple[np.ndarray, np.ndarray, np.ndarray],
    target: str,
    subtract_own_state: bool,
    block_size: int,
    fits: np.ndarray,
    units: np.ndarray,
) -> np.ndarray:
    from focus_rs import _core

    return _core.large_n_units(*arrays, target, subtract_own_state, block_size, fits, units, n_jobs=1)


def run_units(
    arrays: tuple[np.ndarray, np.ndarray, np.ndarray],
    target: str,
    subtract_own_state: bool,
    block_size: int,
    fits: np.ndarray,
    units: np.ndarray,
    *,
    units_per_task: int = UNITS_PER_TASK,
) -> np.ndarray:
    """Block moments of `units` (rows: block, input) computed as Ray tasks, in unit order."""
    ray = _import_ray()
    if not ray.is_initialized():
        ray.init()
    remote = ray.remote(num_cpus=1)(_units_task)
    # The data and fits go to the object store once; every task reads the same copy.
    arrays_ref = ray.put(arrays)
    fits_ref = ray.put(fits)
    chunks = [units[start : start + units_per_task] for start in range(0, len(units), units_per_task)]
    futures = [remote.remote(arrays_ref, target, subtract_own_state, block_size, fits_ref, c) for c in chunks]
    return np.concatenate(ray.get(futures), axis=0)


def _residual_task(
    arrays: tuple[np.ndarray, np.ndarray, np.ndarray],
    target: str,
    subtract_own_state: bool,
    seed: int,
    settings: dict[str, int],
    inputs: list[int],
) -> np.ndarray:
    from focus_rs import _core

    return _core.large_n_residual_sweep(
        *arrays,
        target,
        subtract_own_state,
        inputs,
        seed,
        landmarks=settings["landmarks"],
        pilot_size=settings["pilot_size"],
        max_batches=settings["max_batches"],
        extra_features=settings["extra_features"],
        n_jobs=1,
    )


def run_residual_inputs(
    arrays: tuple[np.ndarray, np.ndarray, np.ndarray],
    target: str,
    subtract_own_state: bool,
    seed: int,
    settings: dict[str, int],
    n_inputs: int,
) -> np.ndarray:
    """Residual tests of every input (one Ray task per input), stacked in input order."""
    ray = _import_ray()
    if not ray.is_initialized():
        ray.init()
    remote = ray.remote(num_cpus=1)(_residual_task)
    arrays_ref = ray.put(arrays)
    futures = [remote.remote(arrays_ref, target, subtract_own_state, seed, settings, [i]) for i in range(n_inputs)]
    return np.concatenate(ray.get(futures), axis=0)
