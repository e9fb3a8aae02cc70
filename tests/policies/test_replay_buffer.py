"""ReplayBuffer: FIFO order with wrap-around, seeded sampling, state round trip, shape errors."""

import numpy as np
import pytest
import torch

from focus_rs.policies import ReplayBuffer


def fill(buffer: ReplayBuffer, n: int, start: int = 0) -> None:
    for i in range(start, start + n):
        buffer.add(np.full(2, i), np.full(1, -i), float(i), np.full(2, i + 1), i % 5 == 4, False)


def test_wraps_around_and_keeps_insertion_order():
    buffer = ReplayBuffer(2, 1, capacity=8, seed=0)
    fill(buffer, 11)
    assert len(buffer) == 8 and buffer.total_added == 11
    ordered = buffer.ordered_arrays()
    assert ordered["rewards"].tolist() == list(range(3, 11))
    assert ordered["observations"][:, 0].tolist() == list(range(3, 11))
    assert ordered["terminals"].tolist() == [float(i % 5 == 4) for i in range(3, 11)]


def test_add_batch_matches_add_and_checks_shapes():
    a, b = ReplayBuffer(2, 1, 6, seed=0), ReplayBuffer(2, 1, 6, seed=0)
    fill(a, 9)
    i = np.arange(9)
    b.add_batch(np.stack([i, i], 1), -i[:, None], i.astype(float), np.stack([i + 1, i + 1], 1), i % 5 == 4)
    for key in ("observations", "actions", "rewards", "next_observations", "terminals"):
        assert np.array_equal(a.ordered_arrays()[key], b.ordered_arrays()[key])
    with pytest.raises(ValueError, match="actions has shape"):
        b.add_batch(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(3), np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(2, 1, 4).sample(3)


def test_sampling_is_seeded_and_survives_a_state_round_trip():
    a, b = ReplayBuffer(2, 1, 50, seed=3), ReplayBuffer(2, 1, 50, seed=3)
    fill(a, 40)
    fill(b, 40)
    first = a.sample(16)
    assert torch.equal(first["rewards"], b.sample(16)["rewards"])
    assert first["observations"].dtype == torch.float32 and first["terminals"].shape == (16,)
    c = ReplayBuffer(2, 1, 50, seed=999)
    c.load_state_dict(a.state_dict())
    assert torch.equal(a.sample(16)["rewards"], c.sample(16)["rewards"])
    d = ReplayBuffer(2, 1, 50, seed=4)
    fill(d, 40)
    assert not torch.equal(a.sample(16)["rewards"], d.sample(16)["rewards"])
