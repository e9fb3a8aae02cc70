"""focus-rs: causal structured world models for offline reinforcement learning (FOCUS).

Structure learning (`discover_structure`, `kci_test`) needs only numpy; the offline-RL stack
(world models, SAC, MOPO, environments, datasets) lives in sub-packages that need the `rl` extra.
"""

from focus_rs._core import __version__

__all__ = ["__version__"]
