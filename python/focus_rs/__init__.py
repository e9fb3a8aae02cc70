"""focus-rs: causal structured world models for offline reinforcement learning (FOCUS).

Structure learning (`discover_structure`, `kci_test`, `CausalStructure`; their typed options
`DiscoverOptions`, `KCIOptions`) needs only numpy and the compiled core; the offline-RL stack (world
models, SAC, MOPO, environments, datasets) lives in sub-packages that need the `rl` extra.
`focus_rs.train`, `focus_rs.load_policy` and `focus_rs.Policy` are imported on first use, and
``focus_rs/CarDriving-v0`` is registered with gymnasium when `focus_rs.envs` is first imported
(``import focus_rs.envs`` before ``gymnasium.make("focus_rs/CarDriving-v0")``, or
``gymnasium.make("focus_rs.envs:focus_rs/CarDriving-v0")``), so ``import focus_rs`` never imports gymnasium.
"""

from __future__ import annotations

import importlib
import types
from typing import TYPE_CHECKING, Any

from focus_rs._core import __version__
from focus_rs.errors import FocusError, InvalidInputError, InvalidOptionError, NumericalError, TooLargeError
from focus_rs.options import DiscoverOptions, KCIOptions
from focus_rs.structure import (
    CausalStructure,
    KCIResult,
    choose_threshold,
    discover_structure,
    fisher_z_test,
    kci_test,
    structure_accuracy,
)

if TYPE_CHECKING:  # type checkers see the real signatures; at run time they stay lazy (torch)
    from focus_rs.policies.policy import Policy, load_policy

__all__ = [
    "__version__",
    "kci_test",
    "fisher_z_test",
    "discover_structure",
    "choose_threshold",
    "structure_accuracy",
    "CausalStructure",
    "DiscoverOptions",
    "KCIOptions",
    "KCIResult",
    "FocusError",
    "InvalidInputError",
    "InvalidOptionError",
    "TooLargeError",
    "NumericalError",
    "train",
    "load_policy",
    "Policy",
]

# Attributes resolved on first access because they import torch: name -> (package, attribute).
_LAZY_ATTRIBUTES = {
    "train": ("focus_rs.algos", "train"),
    "load_policy": ("focus_rs.policies.policy", "load_policy"),
    "Policy": ("focus_rs.policies.policy", "Policy"),
}


def __getattr__(name: str) -> Any:
    """`focus_rs.train`, `focus_rs.load_policy` and `focus_rs.Policy` (they need torch), imported on first use."""
    if name in _LAZY_ATTRIBUTES:
        package, attribute = _LAZY_ATTRIBUTES[name]
        value = getattr(importlib.import_module(package), attribute)
        if isinstance(value, types.ModuleType):  # a submodule of that name shadows the function
            value = getattr(value, attribute)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'focus_rs' has no attribute {name!r}")


def __dir__() -> list[str]:
    """The module's names, the lazy ones included (so tab completion and `dir` list them)."""
    return sorted(set(globals()) | set(_LAZY_ATTRIBUTES))
