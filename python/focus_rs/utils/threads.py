"""Pinning torch's intra-op thread count for the length of a run.

torch defaults to one thread per core; on small shared machines that oversubscribes (2-10x slower
here) and makes results depend on the machine, so each training command pins the count it was
configured with and gives the caller's setting back afterwards.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def pinned_torch_threads(threads: int) -> Iterator[None]:
    """`torch.set_num_threads(threads)` inside the block; the previous count is restored on exit."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(previous)
