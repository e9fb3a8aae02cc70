"""MOPO rollouts: the uncertainty penalty, the env's termination rule, the mixed batches."""

import numpy as np
import pytest

from focus_rs.algos import MOPOConfig, MOPOTrainer, penalized_reward
from focus_rs.envs import termination_fn
from focus_rs.policies import ReplayBuffer, SACAgent, SACConfig
from focus_rs.world_models import Prediction

OBS_DIM, ACT_DIM = 6, 1


def test_penalized_reward_is_reward_minus_lambda_times_max_member_std_norm():
    reward = np.array([1.0, 2.0])
    std = np.zeros((2, 2, OBS_DIM + 1))
    std[0, 0, :2], std[0, 1, 1] = (3.0, 4.0), 1.0  # member 0: norms 5, 1
    std[1, 1, :2] = (6.0, 8.0)  # member 1: norms 0, 10
    penalised, penalty = penalized_reward(reward, std, 0.5, OBS_DIM)
    np.testing.assert_allclose(penalty, [5.0, 10.0])
    np.testing.assert_allclose(penalised, [1.0 - 2.5, 2.0 - 5.0])
    np.testing.assert_allclose(penalized_reward(reward, std, 0.0, OBS_DIM)[0], reward)
    with pytest.raises(ValueError, match="member_std"):
        penalized_reward(reward, std[:, :1], 1.0, OBS_DIM)
    with pytest.raises(ValueError, match="member_std must be"):
        penalized_reward(reward, std[:, :, :-1], 1.0, OBS_DIM)


def _fitted_model(seed=0):
    from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(600, OBS_DIM)).astype(np.float32) * 3
    act = rng.uniform(-1, 1, size=(600, ACT_DIM)).astype(np.float32)
    nxt = obs + 0.1 * rng.normal(size=obs.shape).astype(np.float32)
    cfg = WorldModelConfig(
        ensemble_size=4,
        num_elites=3,
        hidden_dims=(16, 16),
        per_output_hidden_dim=8,
        weight_decays=(2.5e-5, 5e-5, 1e-4),
        max_epochs=2,
    )
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, cfg, mask=np.ones((OBS_DIM + ACT_DIM, OBS_DIM), bool), seed=seed)
    model.fit(obs, act, nxt, rng.normal(size=600).astype(np.float32))
    return model, obs


@pytest.mark.parametrize("source", ["all", "state"])
def test_the_rewards_the_trainer_writes_are_the_sampled_rewards_minus_lambda_times_the_penalty(source):
    """On a real ensemble: every reward in the model buffer is the model's sampled reward minus
    lambda times max over elites of ||std|| (over the outputs `source` names), recomputed here in
    float64 from the predictions the trainer received; for "all" the penalty is the model's own."""
    model, starts = _fitted_model()
    agent = SACAgent(OBS_DIM, ACT_DIM, -1.0, 1.0, SACConfig(hidden_sizes=(16, 16)), seed=0)
    real = ReplayBuffer(OBS_DIM, ACT_DIM, len(starts), seed=0)
    real.add_batch(starts, np.zeros((len(starts), ACT_DIM)), np.zeros(len(starts)), starts, np.zeros(len(starts)))
    lam = 1.7
    config = MOPOConfig(rollout_batch_size=200, rollout_horizon=3, penalty_coef=lam, penalty_source=source)
    trainer = MOPOTrainer(agent, model, real, termination_fn("car"), config, seed=0)
    seen = []
    original = model.predict
    model.predict = lambda obs, act: seen.append(original(obs, act)) or seen[-1]
    stats = trainer.rollout()
    written = trainer.model_buffer.ordered_arrays()["rewards"]
    columns = OBS_DIM + 1 if source == "all" else OBS_DIM
    expected, penalties = [], []
    for pred in seen:
        std = np.asarray(pred.member_std, dtype=np.float64)[:, :, :columns]
        penalty = np.sqrt((std**2).sum(axis=2)).max(axis=0)
        keep = np.isfinite(pred.next_obs).all(axis=1) & np.isfinite(pred.reward)
        expected.append((pred.reward - lam * penalty)[keep])
        penalties.append(penalty[keep])
        if source == "all":  # the trainer applies exactly the model's reported penalty
            applied = penalized_reward(pred.reward, pred.member_std, lam, OBS_DIM)[1]
            assert np.array_equal(applied, pred.penalty)
    expected_rewards, expected_penalties = np.concatenate(expected), np.concatenate(penalties)
    assert len(seen) == 3 and written.shape == expected_rewards.shape and written.size == stats["rollout_transitions"]
    assert expected_penalties.min() > 0.01  # the penalty is not vanishing, so the check has teeth
    np.testing.assert_allclose(written, expected_rewards, rtol=1e-5, atol=1e-6)
    assert stats["rollout_penalty_mean"] == pytest.approx(expected_penalties.mean(), rel=1e-5)


class ScriptedModel:
    """A stand-in world model: moves p by +1 per step, so starts near the goal arrive; fixed std."""

    def __init__(self, std=0.1):
        self.std = std
        import torch

        self.sample_generator = torch.Generator().manual_seed(0)

    def predict(self, obs, act):
        nxt = obs.copy()
        nxt[:, 4:6] += 1.0
        reward = np.full(len(obs), 2.0, dtype=np.float32)
        member_std = np.full((3, len(obs), OBS_DIM + 1), self.std, dtype=np.float32)
        penalty = np.linalg.norm(member_std, axis=2).max(axis=0)
        return Prediction(nxt, reward, nxt, reward, member_std, penalty)


def make_trainer(starts, horizon=3, penalty=2.0):
    agent = SACAgent(OBS_DIM, ACT_DIM, -1.0, 1.0, SACConfig(hidden_sizes=(16, 16)), seed=0)
    real = ReplayBuffer(OBS_DIM, ACT_DIM, len(starts), seed=0)
    n = len(starts)
    real.add_batch(starts, np.zeros((n, 1)), np.zeros(n), starts, np.zeros(n))
    config = MOPOConfig(
        rollout_batch_size=1000, rollout_horizon=horizon, penalty_coef=penalty, batch_size=32, real_ratio=0.25
    )
    return MOPOTrainer(agent, ScriptedModel(), real, termination_fn("car"), config, seed=0)


def test_rollout_stops_terminated_branches_and_penalises_reward():
    starts = np.zeros((2, OBS_DIM), dtype=np.float32)
    starts[0, 4:6] = (4.0, 4.0)  # one step: (5, 5), dist 1.41; two steps: (6, 6) -> arrival
    starts[1, 4:6] = (-10.0, -10.0)  # never arrives within 3 steps
    trainer = make_trainer(starts)
    trainer.rollout_batch = 2

    class InOrder:  # draw the two start states in a known order
        def integers(self, low, high, size):
            return np.arange(size)

    trainer.rng = InOrder()
    stats = trainer.rollout()
    data = trainer.model_buffer.ordered_arrays()
    # Start 0 runs 2 steps (terminates on arrival), start 1 runs all 3: 5 transitions.
    assert stats["rollout_transitions"] == 5 and len(trainer.model_buffer) == 5
    assert stats["rollout_terminated"] == 1
    assert data["terminals"].sum() == 1
    arrived = data["next_observations"][data["terminals"] == 1][0]
    np.testing.assert_allclose(arrived[4:6], (6.0, 6.0))
    assert np.all(termination_fn("car")(None, None, data["next_observations"]) == (data["terminals"] == 1))
    # Reward 2 minus lambda (2) times the std norm sqrt(7) * 0.1.
    np.testing.assert_allclose(data["rewards"], 2.0 - 2.0 * np.sqrt(7) * 0.1, rtol=1e-5)


def test_training_steps_mix_real_and_model_data_and_roll_out_on_schedule():
    rng = np.random.default_rng(0)
    starts = rng.normal(size=(64, OBS_DIM)).astype(np.float32)
    trainer = make_trainer(starts, horizon=2, penalty=0.0)
    trainer.config.rollout_freq = 5
    rounds = []
    original = trainer.rollout
    trainer.rollout = lambda: rounds.append(trainer.num_steps) or original()
    batch = None
    for _ in range(12):
        trainer.train_steps(1)
    assert rounds == [0, 5, 10]
    batch = trainer._mixed_batch()
    assert batch["observations"].shape == (32, OBS_DIM)
    assert trainer.agent.num_updates == 12
    # 8 of 32 rows are real (ratio 0.25): their rewards are the dataset's zeros; model rows carry 2.
    rewards = batch["rewards"].numpy()
    assert np.sum(rewards == 0.0) == 8 and np.sum(rewards == 2.0) == 24


def test_mopo_config_validation():
    with pytest.raises(ValueError, match="mopo.real_ratio"):
        MOPOConfig(real_ratio=1.5)
    with pytest.raises(ValueError, match="mopo.rollout_horizon"):
        MOPOConfig(rollout_horizon=0)
    with pytest.raises(ValueError, match="unknown mopo option"):
        MOPOConfig.from_dict({"horizon": 3})
    with pytest.raises(ValueError, match="resolved"):
        make_trainer(np.zeros((4, OBS_DIM), np.float32), horizon=None)


def test_rollout_settings_come_from_the_dataset_then_the_env_then_the_fallback(monkeypatch):
    from focus_rs.algos import DATASET_DEFAULTS
    from focus_rs.algos.pipeline import resolve_rollout_settings

    def resolved(env_id, kind, **given):
        cfg = resolve_rollout_settings(MOPOConfig(**given), env_id, kind)
        return cfg.rollout_horizon, cfg.penalty_coef

    pendulum_random = DATASET_DEFAULTS[("InvertedPendulum-v5", "random")]
    assert resolved("InvertedPendulum-v5", "random") == (
        pendulum_random["rollout_horizon"],
        pendulum_random["penalty_coef"],
    )
    # Measured on car random: H = 5, lambda = 1 (README, "Rollout horizon and penalty").
    assert resolved("focus_rs/CarDriving-v0", "random") == (5, 1.0)
    # A kind without its own entry (the mixed-X datasets are not measured) takes the env's.
    env_level = DATASET_DEFAULTS[("InvertedPendulum-v5", None)]
    assert ("InvertedPendulum-v5", "mixed-50") not in DATASET_DEFAULTS
    assert resolved("InvertedPendulum-v5", "mixed-50") == (env_level["rollout_horizon"], env_level["penalty_coef"])
    assert resolved("SomeOtherEnv-v0", None) == (5, 1.0)
    # Values given in the config win over every default.
    assert resolved("InvertedPendulum-v5", "random", rollout_horizon=2, penalty_coef=0.25) == (2, 0.25)
    # The shipped defaults are the measured values (README, "Rollout horizon and penalty").
    assert pendulum_random == {"rollout_horizon": 5, "penalty_coef": 5.0}
    assert resolved("InvertedPendulum-v5", "medium") == (5, 5.0)
    assert resolved("InvertedPendulum-v5", "medium-replay") == (5, 1.0)
    assert resolved("focus_rs/CarDriving-v0", "medium") == (5, 1.0)
    assert resolved("focus_rs/CarDriving-v0", "medium-replay") == (5, 1.0)
    # The env entry, not the random one, serves the other kinds (the shipped values are equal, so
    # tell them apart with distinct ones).
    monkeypatch.setitem(DATASET_DEFAULTS, ("InvertedPendulum-v5", None), {"rollout_horizon": 3, "penalty_coef": 7.0})
    assert resolved("InvertedPendulum-v5", "mixed-50") == (3, 7.0)
    assert resolved("InvertedPendulum-v5", "random") == (5, 5.0)


class RewardHeavyModel(ScriptedModel):
    """Scripted model whose reward head is far more uncertain than its state heads."""

    def predict(self, obs, act):
        pred = super().predict(obs, act)
        pred.member_std[..., -1] = 3.0
        pred.penalty = np.linalg.norm(pred.member_std, axis=2).max(axis=0)
        return pred


def test_penalty_source_state_ignores_the_reward_heads_std():
    from focus_rs.algos import uncertainty_penalty

    starts = np.full((4, OBS_DIM), -10.0, dtype=np.float32)  # never arrives within 1 step
    rewards = {}
    for source in ("all", "state"):
        trainer = make_trainer(starts, horizon=1, penalty=2.0)
        trainer.model = RewardHeavyModel()
        trainer.config.penalty_source = source
        stats = trainer.rollout()
        rewards[source] = trainer.model_buffer.ordered_arrays()["rewards"]
        assert stats["rollout_penalty_mean"] == pytest.approx(
            np.sqrt(6 * 0.01 + 9.0) if source == "all" else np.sqrt(6) * 0.1
        )
    np.testing.assert_allclose(rewards["all"], 2.0 - 2.0 * np.sqrt(6 * 0.01 + 9.0), rtol=1e-5)
    np.testing.assert_allclose(rewards["state"], 2.0 - 2.0 * np.sqrt(6) * 0.1, rtol=1e-5)
    std = np.zeros((2, 3, OBS_DIM + 1), np.float32)
    std[0, :, 0], std[1, :, -1] = 1.0, 5.0
    np.testing.assert_allclose(uncertainty_penalty(std, OBS_DIM, "all"), 5.0)
    np.testing.assert_allclose(uncertainty_penalty(std, OBS_DIM, "state"), 1.0)
    with pytest.raises(ValueError, match="penalty source"):
        uncertainty_penalty(std, OBS_DIM, "reward")
    with pytest.raises(ValueError, match="obs_dim"):
        uncertainty_penalty(std[:, :, :-1], OBS_DIM)


def test_penalty_source_all_is_the_models_own_penalty_and_the_default():
    from focus_rs.algos import uncertainty_penalty
    from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

    assert MOPOConfig().penalty_source == "all"
    with pytest.raises(ValueError, match="mopo.penalty_source"):
        MOPOConfig(penalty_source="reward")
    cfg = WorldModelConfig(
        ensemble_size=3, num_elites=2, hidden_dims=(8,), weight_decays=(0.0, 0.0), per_output_hidden_dim=4
    )
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, cfg, mask=np.ones((OBS_DIM + ACT_DIM, OBS_DIM), bool), seed=0)
    rng = np.random.default_rng(0)
    pred = model.predict(rng.normal(size=(50, OBS_DIM)), rng.uniform(-1, 1, (50, ACT_DIM)))
    np.testing.assert_allclose(uncertainty_penalty(pred.member_std, OBS_DIM, "all"), pred.penalty, rtol=1e-6)
    assert np.all(uncertainty_penalty(pred.member_std, OBS_DIM, "state") < pred.penalty)


def test_penalty_scale_data_median_divides_lambda_by_the_models_median_penalty_on_the_data():
    model, starts = _fitted_model()
    agent = SACAgent(OBS_DIM, ACT_DIM, -1.0, 1.0, SACConfig(hidden_sizes=(16, 16)), seed=0)
    actions = np.random.default_rng(3).uniform(-1, 1, size=(len(starts), ACT_DIM)).astype(np.float32)
    real = ReplayBuffer(OBS_DIM, ACT_DIM, len(starts), seed=0)
    real.add_batch(starts, actions, np.zeros(len(starts)), starts, np.zeros(len(starts)))
    # The data penalty measured independently: float64 norms of the elites' stds on every dataset pair.
    import torch

    with torch.no_grad():
        _, logvar = model(torch.from_numpy(starts), torch.from_numpy(actions), model.elites)
    std = np.exp(0.5 * logvar.numpy().astype(np.float64))
    median = np.median(np.sqrt((std**2).sum(axis=2)).max(axis=0))
    lam = 2.0
    config = MOPOConfig(rollout_batch_size=100, rollout_horizon=2, penalty_coef=lam, penalty_scale="data_median")
    trainer = MOPOTrainer(agent, model, real, termination_fn("car"), config, seed=0)
    assert trainer.data_penalty_median == pytest.approx(median, rel=1e-5)
    assert trainer.penalty_coef == pytest.approx(lam / median, rel=1e-5)
    seen = []
    original = model.predict
    model.predict = lambda obs, act: seen.append(original(obs, act)) or seen[-1]
    stats = trainer.rollout()
    expected = np.concatenate([pred.reward - lam / median * pred.penalty for pred in seen])
    np.testing.assert_allclose(trainer.model_buffer.ordered_arrays()["rewards"], expected, rtol=1e-5, atol=1e-5)
    assert stats["penalty_coef_applied"] == trainer.penalty_coef
    # The default leaves lambda as given.
    raw = MOPOTrainer(
        agent, model, real, termination_fn("car"), MOPOConfig(rollout_horizon=2, penalty_coef=lam), seed=0
    )
    assert raw.penalty_coef == lam and raw.data_penalty_median is None and MOPOConfig().penalty_scale == "raw"
    with pytest.raises(ValueError, match="mopo.penalty_scale"):
        MOPOConfig(penalty_scale="mean")
