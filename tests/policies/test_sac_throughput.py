"""The fast SAC update (multi-tensor Adam and target update, one diagnostics transfer) against the
plain per-tensor implementation, to the bit: parameters, optimiser state, returned diagnostics,
and a whole MOPO loop (rollouts, mixed batches, updates) on a tiny budget."""

import math

import numpy as np
import torch

from focus_rs.algos import MOPOConfig, MOPOTrainer
from focus_rs.envs import termination_fn
from focus_rs.policies import ReplayBuffer, SACAgent, SACConfig
from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

OBS_DIM, ACT_DIM = 6, 1


def reference_update(agent: SACAgent, batch: dict) -> dict:
    """One SAC step written the plain way: per-parameter loops and one .item() per diagnostic."""
    b = {k: v.to(torch.float32) for k, v in batch.items()}
    cfg = agent.config
    alpha = agent.log_alpha.exp().detach()
    with torch.no_grad():
        next_action, next_log_prob = agent.sample_action_and_log_prob(b["next_observations"])
        tq1, tq2 = agent.critic_target(b["next_observations"], next_action)
        next_value = torch.min(tq1, tq2) - alpha * next_log_prob
        target_q = b["rewards"] + cfg.gamma * (1.0 - b["terminals"]) * next_value
    q1, q2 = agent.critic(b["observations"], b["actions"])
    critic_loss = 0.5 * ((q1 - target_q).pow(2).mean() + (q2 - target_q).pow(2).mean())
    agent.critic_optimizer.zero_grad(set_to_none=True)
    critic_loss.backward()
    agent.critic_optimizer.step()
    agent.critic.requires_grad_(False)
    action, log_prob = agent.sample_action_and_log_prob(b["observations"])
    pq1, pq2 = agent.critic(b["observations"], action)
    actor_loss = (alpha * log_prob - torch.min(pq1, pq2)).mean()
    agent.actor_optimizer.zero_grad(set_to_none=True)
    actor_loss.backward()
    agent.actor_optimizer.step()
    agent.critic.requires_grad_(True)
    alpha_loss = -(agent.log_alpha * (log_prob.detach() + agent.target_entropy)).mean()
    agent.alpha_optimizer.zero_grad(set_to_none=True)
    alpha_loss.backward()
    agent.alpha_optimizer.step()
    with torch.no_grad():
        for target, online in zip(agent.critic_target.parameters(), agent.critic.parameters()):
            target.mul_(1.0 - cfg.tau).add_(online, alpha=cfg.tau)
    agent.num_updates += 1
    return {
        "critic_loss": float(critic_loss.item()),
        "actor_loss": float(actor_loss.item()),
        "alpha_loss": float(alpha_loss.item()),
        "alpha": float(agent.log_alpha.exp().item()),
        "q_mean": float(q1.mean().item()),
        "entropy": float(-log_prob.mean().item()),
    }


def reference_agent(config: SACConfig, seed: int) -> SACAgent:
    """Same seed and networks, per-tensor Adam, and `update` replaced by `reference_update`."""
    agent = SACAgent(OBS_DIM, ACT_DIM, -1.0, 1.0, config, seed=seed)
    agent.actor_optimizer = torch.optim.Adam(agent.actor.parameters(), lr=config.actor_lr, foreach=False)
    agent.critic_optimizer = torch.optim.Adam(agent.critic.parameters(), lr=config.critic_lr, foreach=False)
    agent.alpha_optimizer = torch.optim.Adam([agent.log_alpha], lr=config.alpha_lr, foreach=False)
    agent.update = lambda batch: reference_update(agent, batch)
    return agent


def tensors(agent: SACAgent) -> list[torch.Tensor]:
    out = [p.detach() for m in (agent.actor, agent.critic, agent.critic_target) for p in m.parameters()]
    out.append(agent.log_alpha.detach())
    for optimizer in (agent.actor_optimizer, agent.critic_optimizer, agent.alpha_optimizer):
        for state in optimizer.state.values():
            out += [state["exp_avg"], state["exp_avg_sq"], torch.as_tensor(state["step"])]
    return out


def assert_bitwise_equal(a: list[torch.Tensor], b: list[torch.Tensor]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_fast_update_equals_the_per_tensor_reference_bitwise():
    config = SACConfig(hidden_sizes=(64, 64))
    fast, slow = SACAgent(OBS_DIM, ACT_DIM, -1.0, 1.0, config, seed=3), reference_agent(config, seed=3)
    g = torch.Generator().manual_seed(0)
    for step in range(40):
        batch = {
            "observations": torch.randn(128, OBS_DIM, generator=g),
            "actions": torch.rand(128, ACT_DIM, generator=g) * 2 - 1,
            "rewards": torch.randn(128, generator=g) * 5,
            "next_observations": torch.randn(128, OBS_DIM, generator=g),
            "terminals": (torch.rand(128, generator=g) < 0.1).float(),
        }
        info_fast, info_slow = fast.update(batch), slow.update(batch)
        assert info_fast == info_slow, f"step {step}: {info_fast} != {info_slow}"
        assert all(math.isfinite(v) for v in info_fast.values())
    assert_bitwise_equal(tensors(fast), tensors(slow))


def test_state_round_trip_keeps_the_multi_tensor_optimisers():
    agent = SACAgent(OBS_DIM, ACT_DIM, -1.0, 1.0, SACConfig(hidden_sizes=(16, 16)), seed=0)
    state = agent.state_dict()
    for optimizer_state in (state["actor_optimizer"], state["critic_optimizer"]):
        for group in optimizer_state["param_groups"]:
            group["foreach"] = None  # as written by a per-tensor optimiser
    agent.load_state_dict(state)
    assert all(g["foreach"] for o in (agent.actor_optimizer, agent.critic_optimizer) for g in o.param_groups)


def _trainer(agent: SACAgent, seed: int) -> MOPOTrainer:
    rng = np.random.default_rng(seed)
    n = 400
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32) * 3
    act = rng.uniform(-1, 1, size=(n, ACT_DIM)).astype(np.float32)
    nxt = obs + 0.1 * rng.normal(size=obs.shape).astype(np.float32)
    rew = rng.normal(size=n).astype(np.float32)
    cfg = WorldModelConfig(
        ensemble_size=3,
        num_elites=2,
        hidden_dims=(16, 16),
        per_output_hidden_dim=8,
        weight_decays=(2.5e-5, 5e-5, 1e-4),
        max_gradient_steps=6,
    )
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, cfg, mask=np.ones((OBS_DIM + ACT_DIM, OBS_DIM), bool), seed=seed)
    model.fit(obs, act, nxt, rew)
    real = ReplayBuffer(OBS_DIM, ACT_DIM, n, seed=seed)
    real.add_batch(obs, act, rew, nxt, np.zeros(n))
    mopo = MOPOConfig(rollout_batch_size=100, rollout_horizon=3, penalty_coef=1.0, rollout_freq=10, batch_size=64)
    return MOPOTrainer(agent, model, real, termination_fn("car"), mopo, seed=seed)


def test_mopo_loop_with_the_fast_agent_equals_the_reference_loop_bitwise():
    config = SACConfig(hidden_sizes=(32, 32))
    fast = _trainer(SACAgent(OBS_DIM, ACT_DIM, -1.0, 1.0, config, seed=1), seed=5)
    slow = _trainer(reference_agent(config, seed=1), seed=5)
    for _ in range(3):
        assert fast.train_steps(15) == slow.train_steps(15)
    assert_bitwise_equal(tensors(fast.agent), tensors(slow.agent))
    a, b = fast.model_buffer.ordered_arrays(), slow.model_buffer.ordered_arrays()
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def _out_of_place_forward(self, x, index=None):
    """The reference layer: the product and a new tensor for the sum, `bmm(x, weight) + bias`.

    torch's `baddbmm(bias, x, weight)` gave these floats too on the torch of the earlier results
    (its version unrecorded), but 2.16.0 rounds outputs narrower than about 12 columns
    differently (up to 2e-6 at widths 1 and 8), so it is no longer the same arithmetic."""
    if index is None:
        return torch.bmm(x, self.weight) + self.bias
    return torch.bmm(x, self.weight[index]) + self.bias[index]


def test_a_shortened_run_with_the_fast_paths_equals_the_reference_run_bitwise(monkeypatch):
    """A short FOCUS run (true mask, real world-model fit, rollouts, SAC, evaluation) with the fast
    world-model layers and SAC update against the reference ones: the same per-epoch metrics and
    the same final policy tensors, to the bit."""
    import focus_rs
    from focus_rs.data import make_dataset
    from focus_rs.envs import true_mask
    from focus_rs.world_models.layers import BatchedLinear

    dataset = make_dataset("car", "random", size=1500, seed=0)
    mask = true_mask("focus_rs/CarDriving-v0").astype(int).tolist()

    def run():
        return focus_rs.train(
            algo="focus",
            dataset=dataset,
            seed=3,
            out=None,
            preset="smoke",
            progress=False,
            structure={"mask": mask},
            world_model={"max_epochs": 2},
            mopo={"epochs": 2, "steps_per_epoch": 30, "rollout_freq": 15, "rollout_batch_size": 200},
        )

    fast = run()
    with monkeypatch.context() as patch:
        patch.setattr(BatchedLinear, "forward", _out_of_place_forward)
        patch.setattr(SACAgent, "update", lambda agent, batch: reference_update(agent, batch))
        reference = run()
    drop_wall = [{k: v for k, v in row.items() if k != "wall_s"} for row in fast.metrics]
    assert drop_wall == [{k: v for k, v in row.items() if k != "wall_s"} for row in reference.metrics]
    assert len(drop_wall) == 2 and all(math.isfinite(row["eval_return_mean"]) for row in drop_wall)
    fast_actor, reference_actor = fast.policy.to_state()["actor"], reference.policy.to_state()["actor"]
    assert fast_actor.keys() == reference_actor.keys() and len(fast_actor) > 0
    assert all(torch.equal(fast_actor[k], reference_actor[k]) for k in fast_actor)
