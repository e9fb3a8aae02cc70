"""World models: probabilistic ensembles over (delta state, reward), plain and causal (masked).

`EnsembleDynamics(obs_dim, act_dim, config, mask=None)` is the plain MOPO ensemble; with a causal
mask (n_s + n_a, n_s) it is the paper's causal structure network, batched.
"""

from focus_rs.world_models.ensemble import (
    HOLDOUT_SPLITS,
    PENALTY_KINDS,
    PENALTY_SOURCES,
    EnsembleDynamics,
    FitReport,
    Prediction,
    WorldModelConfig,
    holdout_strata,
    matched_per_output_width,
    ones_mask,
    split_holdout,
    uncertainty_penalty,
)

__all__ = [
    "HOLDOUT_SPLITS",
    "PENALTY_KINDS",
    "PENALTY_SOURCES",
    "EnsembleDynamics",
    "FitReport",
    "Prediction",
    "WorldModelConfig",
    "holdout_strata",
    "matched_per_output_width",
    "ones_mask",
    "split_holdout",
    "uncertainty_penalty",
]
