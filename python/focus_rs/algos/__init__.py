"""Offline model-based RL: MOPO and FOCUS (MOPO with a causal world model).

`train(algo="focus" | "mopo", dataset=..., seed=..., **config)` runs the whole pipeline; see
`focus_rs.algos.pipeline` (composition), `focus_rs.algos.config` (settings) and
`focus_rs.algos.run_dir` (the run directory it writes).
"""

from focus_rs.algos.mopo import PENALTY_SOURCES, MOPOConfig, MOPOTrainer, penalized_reward, uncertainty_penalty
from focus_rs.algos.pipeline import (
    DATASET_DEFAULTS,
    StructureSettings,
    TrainConfig,
    TrainResult,
    build_config,
    config_from_dict,
    mask_accuracy,
    normalized,
    preset_values,
    run_pipeline,
    train,
    training_arrays,
    world_model_dir,
)

__all__ = [
    "DATASET_DEFAULTS",
    "MOPOConfig",
    "PENALTY_SOURCES",
    "MOPOTrainer",
    "StructureSettings",
    "TrainConfig",
    "TrainResult",
    "build_config",
    "config_from_dict",
    "mask_accuracy",
    "normalized",
    "penalized_reward",
    "preset_values",
    "run_pipeline",
    "train",
    "training_arrays",
    "uncertainty_penalty",
    "world_model_dir",
]
