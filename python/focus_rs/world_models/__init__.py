"""World models: probabilistic ensembles over (delta state, reward), plain and causal (masked).

`EnsembleDynamics(obs_dim, act_dim, config, mask=None)` is the plain MOPO ensemble; with a causal
mask (n_s + n_a, n_s) it is the paper's causal structure network, batched.
"""

from focus_rs.world_models.ensemble import (
    PENALTY_SOURCES,
    EnsembleDynamics,
    FitReport,
    Prediction,
    WorldModelConfig,
    matched_per_output_width,
    ones_mask,
    uncertainty_penalty,
)

__all__ = [
    "PENALTY_SOURCES",
    "EnsembleDynamics",
    "FitReport",
    "Prediction",
    "WorldModelConfig",
    "matched_per_output_width",
    "ones_mask",
    "uncertainty_penalty",
]
