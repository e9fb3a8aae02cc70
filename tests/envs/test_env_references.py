"""The stored reference returns equal a recomputation by the documented procedure."""

from __future__ import annotations

import numpy as np
import pytest

from focus_rs.envs import reference_returns
from focus_rs.envs import references as refs


@pytest.mark.parametrize("env_id", sorted(refs.STORED_REFERENCES))
def test_stored_references_recompute(env_id: str) -> None:
    recomputed = refs.compute_reference_returns(env_id, refs.REFERENCE_EPISODES, refs.REFERENCE_SEED)
    stored = refs.STORED_REFERENCES[env_id]
    for key in ("random", "random_std", "expert", "expert_std"):
        assert recomputed[key] == pytest.approx(stored[key], rel=1e-9, abs=1e-9), key
    assert reference_returns(env_id) == (stored["random"], stored["expert"])


def test_reference_values_are_sensible() -> None:
    car_random, car_expert = reference_returns("car")
    # The expert arrives (50 bonus plus about 10 x 7.9 of progress, minus 0.5 per step).
    assert 100 < car_expert < 135 and car_random < -100
    pend_random, pend_expert = reference_returns("pendulum")
    assert pend_expert == refs.PENDULUM_MAX_RETURN and 1 < pend_random < 20


def test_pendulum_pd_expert_reaches_max_return() -> None:
    returns = refs.rollout_returns("InvertedPendulum-v5", refs.pendulum_pd_expert, 2, 0)
    np.testing.assert_array_equal(returns, [1000.0, 1000.0])


def test_reference_errors() -> None:
    with pytest.raises(ValueError, match="no reference"):
        refs.stored_reference_returns("Hopper-v5")
    with pytest.raises(ValueError, match="episodes"):
        refs.rollout_returns("InvertedPendulum-v5", None, 0, 0)
