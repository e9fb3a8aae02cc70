"""The normalised score: 0 = the uniform random policy, 100 = the expert (D4RL's convention)."""

from __future__ import annotations

from typing import Any

import numpy as np


def normalized_score(returns: Any, references: tuple[float, float]) -> np.ndarray:
    """100 * (R - R_random) / (R_expert - R_random), elementwise, as float64."""
    if references is None or len(references) != 2:
        raise ValueError("references must be (random_return, expert_return)")
    low, high = float(references[0]), float(references[1])
    return 100.0 * (np.asarray(returns, dtype=np.float64) - low) / (high - low)
