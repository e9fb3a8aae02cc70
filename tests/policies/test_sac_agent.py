"""SACAgent: shapes, bounds, determinism, batch checks, learning a one-step bandit, state round trip."""

import numpy as np
import pytest
import torch

from focus_rs.policies import SACAgent, SACConfig

SMALL = SACConfig(hidden_sizes=(32, 32), batch_size=64)


def make_batch(n: int, obs_dim: int, act_dim: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "observations": torch.randn(n, obs_dim, generator=g),
        "actions": torch.rand(n, act_dim, generator=g) * 2 - 1,
        "rewards": torch.randn(n, generator=g),
        "next_observations": torch.randn(n, obs_dim, generator=g),
        "terminals": (torch.rand(n, generator=g) < 0.1).float(),
    }


def params(agent: SACAgent) -> torch.Tensor:
    return torch.cat(
        [p.detach().flatten() for m in (agent.actor, agent.critic, agent.critic_target) for p in m.parameters()]
    )


def test_act_shapes_and_bounds():
    agent = SACAgent(3, 2, action_low=[-3.0, 0.0], action_high=[3.0, 0.5], config=SMALL, seed=1)
    single = agent.act(np.zeros(3))
    assert single.shape == (2,)
    batch = agent.act(np.random.default_rng(0).normal(size=(500, 3)) * 10)
    assert batch.shape == (500, 2)
    assert np.all(batch[:, 0] >= -3.0) and np.all(batch[:, 0] <= 3.0)
    assert np.all(batch[:, 1] >= 0.0) and np.all(batch[:, 1] <= 0.5)
    # Sampled actions spread over the scaled range, not just [-1, 1].
    assert batch[:, 0].max() - batch[:, 0].min() > 1.0
    det = agent.act(np.ones((4, 3)), deterministic=True)
    assert np.allclose(det, det[0])
    with pytest.raises(ValueError, match="obs must have shape"):
        agent.act(np.zeros(4))


def test_update_returns_finite_diagnostics_and_changes_parameters():
    agent = SACAgent(4, 1, -1.0, 1.0, SMALL, seed=0)
    before = params(agent).clone()
    info = agent.update(make_batch(64, 4, 1, 0))
    assert set(info) == {"critic_loss", "actor_loss", "alpha_loss", "alpha", "q_mean", "entropy"}
    assert all(np.isfinite(v) for v in info.values())
    assert agent.num_updates == 1
    assert not torch.equal(before, params(agent))
    assert info["alpha"] < 1.0  # the temperature moved (log-prob above the target entropy -|A|)


def test_same_seed_same_batches_gives_identical_parameters():
    a = SACAgent(4, 2, -1.0, 1.0, SMALL, seed=7)
    b = SACAgent(4, 2, -1.0, 1.0, SMALL, seed=7)
    c = SACAgent(4, 2, -1.0, 1.0, SMALL, seed=8)
    assert torch.equal(params(a), params(b))
    assert not torch.equal(params(a), params(c))
    for i in range(5):
        batch = make_batch(64, 4, 2, i)
        a.update(batch)
        b.update(batch)
    assert torch.equal(params(a), params(b))
    assert np.array_equal(a.act(np.zeros(4)), b.act(np.zeros(4)))


def test_agent_does_not_touch_the_global_torch_rng():
    state = torch.random.get_rng_state()
    agent = SACAgent(4, 1, -1.0, 1.0, SMALL, seed=3)
    agent.update(make_batch(32, 4, 1, 0))
    agent.act(np.zeros(4))
    assert torch.equal(state, torch.random.get_rng_state())


def test_bad_batches_name_the_key():
    agent = SACAgent(4, 1, -1.0, 1.0, SMALL, seed=0)
    batch = make_batch(16, 4, 1, 0)
    with pytest.raises(ValueError, match="terminals"):
        agent.update({k: v for k, v in batch.items() if k != "terminals"})
    with pytest.raises(ValueError, match=r"rewards.*\(16,\)"):
        agent.update({**batch, "rewards": batch["rewards"][:, None]})
    with pytest.raises(TypeError, match="actions"):
        agent.update({**batch, "actions": batch["actions"].numpy()})
    with pytest.raises(ValueError, match="action_high must exceed"):
        SACAgent(4, 1, 1.0, -1.0)


def test_learns_a_one_step_bandit_from_an_external_batch_source():
    """Reward 1 - (a - 0.5)^2, every episode one step long: Q(a) must fit it, the policy move to 0.5."""
    agent = SACAgent(1, 1, -1.0, 1.0, SACConfig(hidden_sizes=(64, 64)), seed=0)
    rng = np.random.default_rng(0)
    grid = torch.linspace(-1, 1, 21)[:, None]
    obs_grid = torch.zeros(21, 1)
    true_q = 1.0 - (grid[:, 0] - 0.5) ** 2

    def q_error() -> float:
        with torch.no_grad():
            q1, q2 = agent.critic(obs_grid, grid)
        return float(((q1 - true_q) ** 2).mean() + ((q2 - true_q) ** 2).mean())

    error_before = q_error()
    for _ in range(400):
        actions = rng.uniform(-1, 1, size=(128, 1)).astype(np.float32)
        batch = {
            "observations": torch.zeros(128, 1),
            "actions": torch.as_tensor(actions),
            "rewards": torch.as_tensor(1.0 - (actions[:, 0] - 0.5) ** 2),
            "next_observations": torch.zeros(128, 1),
            "terminals": torch.ones(128),
        }
        agent.update(batch)
    error_after = q_error()
    assert error_after < 0.05 < error_before
    assert abs(float(agent.act(np.zeros(1), deterministic=True)[0]) - 0.5) < 0.2


def test_state_dict_round_trip_continues_identically():
    a = SACAgent(4, 1, -2.0, 2.0, SMALL, seed=5)
    for i in range(3):
        a.update(make_batch(64, 4, 1, i))
    b = SACAgent.from_state_dict(a.state_dict())
    assert torch.equal(params(a), params(b))
    batch = make_batch(64, 4, 1, 99)
    info_a, info_b = a.update(batch), b.update(batch)
    assert info_a == info_b
    assert torch.equal(params(a), params(b))
    assert np.array_equal(a.act(np.ones(4)), b.act(np.ones(4)))
    with pytest.raises(ValueError, match="obs_dim"):
        SACAgent(5, 1, -2.0, 2.0, SMALL).load_state_dict(a.state_dict())
