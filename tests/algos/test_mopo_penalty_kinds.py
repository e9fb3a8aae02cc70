"""mopo.penalty_kind: the trainer's rollouts, the "data_median" scale and the model-based return all
apply the chosen kind; the default ("max_aleatoric") is MOPO's penalty bit for bit."""

import itertools

import numpy as np
import pytest
import torch

from focus_rs.algos import MOPOConfig, MOPOTrainer
from focus_rs.algos.config import ConfigError, build_config
from focus_rs.algos.diagnostics import model_based_return
from focus_rs.envs import termination_fn
from focus_rs.policies import ReplayBuffer, SACAgent, SACConfig
from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

OBS_DIM, ACT_DIM = 6, 1


def _fitted_model(num_elites=3):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(600, OBS_DIM)).astype(np.float32) * 3
    act = rng.uniform(-1, 1, size=(600, ACT_DIM)).astype(np.float32)
    nxt = obs + 0.1 * rng.normal(size=obs.shape).astype(np.float32)
    cfg = WorldModelConfig(
        ensemble_size=4,
        num_elites=num_elites,
        hidden_dims=(16, 16),
        per_output_hidden_dim=8,
        weight_decays=(2.5e-5, 5e-5, 1e-4),
        max_epochs=2,
    )
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, cfg, mask=np.ones((OBS_DIM + ACT_DIM, OBS_DIM), bool), seed=0)
    model.fit(obs, act, nxt, rng.normal(size=600).astype(np.float32))
    return model, obs, act


def _pairwise_float64(mean, columns):
    mean = np.asarray(mean, dtype=np.float64)[:, :, :columns]
    pairs = itertools.combinations(range(len(mean)), 2)
    return np.max([np.sqrt(((mean[i] - mean[j]) ** 2).sum(axis=1)) for i, j in pairs], axis=0)


def _trainer(model, obs, act, **mopo):
    agent = SACAgent(OBS_DIM, ACT_DIM, -1.0, 1.0, SACConfig(hidden_sizes=(16, 16)), seed=0)
    real = ReplayBuffer(OBS_DIM, ACT_DIM, len(obs), seed=0)
    real.add_batch(obs, act, np.zeros(len(obs)), obs, np.zeros(len(obs)))
    config = MOPOConfig(rollout_batch_size=200, rollout_horizon=3, **mopo)
    return MOPOTrainer(agent, model, real, termination_fn("car"), config, seed=0)


def _recorded_rollout(trainer):
    seen = []
    original = trainer.model.predict
    trainer.model.predict = lambda obs, act: seen.append(original(obs, act)) or seen[-1]
    stats = trainer.rollout()
    return stats, seen, trainer.model_buffer.ordered_arrays()["rewards"]


@pytest.mark.parametrize("source", ["all", "state"])
def test_the_trainer_writes_rewards_less_lambda_times_the_elites_max_pairwise_difference(source):
    model, obs, act = _fitted_model()
    lam = 1.3
    trainer = _trainer(model, obs, act, penalty_coef=lam, penalty_source=source, penalty_kind="max_pairwise_diff")
    stats, seen, written = _recorded_rollout(trainer)
    columns = OBS_DIM + 1 if source == "all" else OBS_DIM
    expected, penalties = [], []
    for pred in seen:
        penalty = _pairwise_float64(pred.member_mean, columns)
        keep = np.isfinite(pred.next_obs).all(axis=1) & np.isfinite(pred.reward)
        expected.append((pred.reward - lam * penalty)[keep])
        penalties.append(penalty[keep])
        # Not MOPO's penalty: the check below would fail with the predicted stds' norm.
        assert not np.allclose(penalty, pred.penalty, rtol=0.1)
    assert len(seen) == 3 and np.concatenate(penalties).min() > 1e-4
    np.testing.assert_allclose(written, np.concatenate(expected), rtol=1e-5, atol=1e-6)
    assert stats["rollout_penalty_mean"] == pytest.approx(np.concatenate(penalties).mean(), rel=1e-5)


def test_the_default_kind_writes_mopos_penalised_rewards_bit_for_bit():
    model, obs, act = _fitted_model()
    lam = 1.7
    trainer = _trainer(model, obs, act, penalty_coef=lam)
    assert trainer.config.penalty_kind == "max_aleatoric"
    _, seen, written = _recorded_rollout(trainer)
    # MOPO's formula as the trainer computed it before the kinds existed: r - lambda * max_e ||std_e||.
    expected = []
    for pred in seen:
        penalty = torch.linalg.vector_norm(torch.from_numpy(pred.member_std), dim=2).amax(dim=0).numpy()
        keep = np.isfinite(pred.next_obs).all(axis=1) & np.isfinite(pred.reward)
        expected.append((pred.reward - lam * penalty)[keep])
    assert np.array_equal(written, np.concatenate(expected))


def test_data_median_normalises_the_pairwise_difference_by_its_own_median_on_the_data():
    model, obs, act = _fitted_model()
    with torch.no_grad():
        mean, _ = model(torch.from_numpy(obs), torch.from_numpy(act), model.elites)
    penalties = np.sort(_pairwise_float64(mean.numpy(), OBS_DIM + 1))
    median = float(penalties[(len(penalties) - 1) // 2])  # torch.median: the lower of the middle two
    lam = 2.0
    trainer = _trainer(model, obs, act, penalty_coef=lam, penalty_kind="max_pairwise_diff", penalty_scale="data_median")
    assert trainer.data_penalty_median == pytest.approx(median, rel=1e-5)
    assert trainer.penalty_coef == pytest.approx(lam / median, rel=1e-5)
    aleatoric = _trainer(model, obs, act, penalty_coef=lam, penalty_scale="data_median")
    assert aleatoric.data_penalty_median != pytest.approx(median, rel=0.1)  # each kind its own median
    stats, seen, written = _recorded_rollout(trainer)
    expected = np.concatenate([p.reward - lam / median * _pairwise_float64(p.member_mean, OBS_DIM + 1) for p in seen])
    np.testing.assert_allclose(written, expected, rtol=1e-5, atol=1e-5)
    assert stats["penalty_coef_applied"] == trainer.penalty_coef


def test_model_based_return_penalises_with_the_runs_kind():
    model, obs, act = _fitted_model()
    starts = obs[:50]

    def policy(o):
        return np.full((len(o), ACT_DIM), 0.25, np.float32)

    def never(o, a, n):
        return np.zeros(len(o), bool)

    result = model_based_return(policy, model, starts, never, 0.5, "state", horizon=1, penalty_kind="max_pairwise_diff")
    with torch.no_grad():
        mean, _ = model(torch.from_numpy(starts), torch.from_numpy(policy(starts)), model.elites)
    penalty = _pairwise_float64(mean.numpy(), OBS_DIM)
    reward = mean.numpy().astype(np.float64).mean(0)[:, -1]
    assert result["model_penalty_mean"] == pytest.approx(penalty.mean(), rel=1e-5)
    assert result["model_return_penalized"] == pytest.approx((reward - 0.5 * penalty).mean(), rel=1e-5, abs=1e-6)
    default = model_based_return(policy, model, starts, never, 0.5, "state", horizon=1)
    assert default["model_penalty_mean"] != pytest.approx(penalty.mean(), rel=0.1)
    assert default["model_return"] == result["model_return"]


def test_penalty_kind_is_validated_with_the_field_named():
    with pytest.raises(ValueError, match="mopo.penalty_kind must be one of"):
        MOPOConfig(penalty_kind="ensemble_std")
    with pytest.raises(ConfigError, match="mopo.penalty_kind must be one of"):
        build_config("smoke", {"mopo": {"penalty_kind": "lompo"}})
    with pytest.raises(ConfigError, match="world_model.num_elites >= 2"):
        build_config("smoke", {"mopo": {"penalty_kind": "max_pairwise_diff"}, "world_model": {"num_elites": 1}})
    model, obs, act = _fitted_model(num_elites=1)
    with pytest.raises(ValueError, match="at least 2 elites"):
        _trainer(model, obs, act, penalty_coef=1.0, penalty_kind="max_pairwise_diff")
    with pytest.raises(ConfigError, match="world_model.holdout_split must be one of"):
        build_config("smoke", {"world_model": {"holdout_split": "episodes"}})


def test_the_options_are_flags_of_focus_rs_train(capsys):
    from focus_rs.cli import main
    from focus_rs.commands.train import config_from_argv

    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--help"])
    assert exit_info.value.code == 0
    helptext = capsys.readouterr().out
    assert "--mopo.penalty-kind {max_aleatoric,max_pairwise_diff}" in helptext
    assert "--world-model.holdout-split {random,stratified}" in helptext
    flags = ["--mopo.penalty-kind", "max_pairwise_diff", "--world-model.holdout-split", "stratified"]
    config, _ = config_from_argv(["--preset", "smoke", "--out", "r", *flags])
    assert (config.mopo.penalty_kind, config.world_model.holdout_split) == ("max_pairwise_diff", "stratified")
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--mopo.penalty-kind", "ensemble_std"])
    assert exit_info.value.code == 2 and "penalty-kind" in capsys.readouterr().err
