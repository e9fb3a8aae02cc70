"""Explicit seeding helpers: every random stream in the project derives from one integer seed.

Nothing here touches a global RNG; callers get their own `numpy.random.Generator` (or an integer
seed for `env.reset(seed=...)` / `torch.Generator.manual_seed`) derived from a root seed and a
purpose label, so adding a new stream never shifts the others.
"""

from __future__ import annotations

import zlib

import numpy as np


def _check_seed(seed: int, name: str = "seed") -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(seed).__name__}")
    if seed < 0:
        raise ValueError(f"{name} must be >= 0, got {seed}")
    return int(seed)


def derive_seed(seed: int, *labels: str | int) -> int:
    """A 31-bit integer seed derived from `seed` and a path of labels (stable across runs and machines).

    Example: `derive_seed(0, "eval", 3)` is the reset seed of the fourth evaluation round.
    """
    seed = _check_seed(seed)
    words = [seed] + [zlib.crc32(str(label).encode()) for label in labels]
    state = np.random.SeedSequence(words).generate_state(1, dtype=np.uint32)[0]
    return int(state) & 0x7FFFFFFF


def numpy_generator(seed: int, *labels: str | int) -> np.random.Generator:
    """A PCG64 generator for the stream named by `labels` under the root `seed`."""
    return np.random.Generator(np.random.PCG64(derive_seed(seed, *labels)))


def spawn_seeds(seed: int, count: int, *labels: str | int) -> list[int]:
    """`count` distinct-stream integer seeds (e.g. one `reset(seed=...)` per episode)."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    return [derive_seed(seed, *labels, i) for i in range(count)]
