"""Small shared helpers: atomic checkpoints and explicit seeding."""

from focus_rs.utils.checkpoint import CheckpointError, atomic_save, atomic_write_bytes, load_checkpoint
from focus_rs.utils.seeding import derive_seed, numpy_generator, spawn_seeds

__all__ = [
    "CheckpointError",
    "atomic_save",
    "atomic_write_bytes",
    "derive_seed",
    "load_checkpoint",
    "numpy_generator",
    "spawn_seeds",
]
