"""Shared test set-up: one BLAS/torch thread per process (2-core machines oversubscribe badly)."""

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

try:  # torch is an optional (rl extra) dependency
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover - structure-only installs
    pass
