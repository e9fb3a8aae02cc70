"""`uncertainty_penalty`'s kinds: MOPO's max aleatoric std and the elites' max pairwise difference."""

import itertools

import numpy as np
import pytest
import torch

from focus_rs.world_models import PENALTY_KINDS, EnsembleDynamics, WorldModelConfig, uncertainty_penalty

OBS_DIM, ACT_DIM = 4, 2


def _fitted_model(mask=True):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(500, OBS_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(500, ACT_DIM)).astype(np.float32)
    nxt = obs + 0.2 * np.tanh(obs[:, ::-1]) + 0.05 * rng.normal(size=obs.shape).astype(np.float32)
    cfg = WorldModelConfig(
        ensemble_size=5,
        num_elites=4,
        hidden_dims=(16, 16),
        per_output_hidden_dim=8,
        weight_decays=(2.5e-5, 5e-5, 1e-4),
        max_epochs=3,
    )
    full = np.ones((OBS_DIM + ACT_DIM, OBS_DIM), bool) if mask else None
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, cfg, mask=full, seed=3)
    model.fit(obs, act, nxt, obs[:, 0] + act[:, 0])
    return model, rng


def _pairwise_float64(mean, columns):
    mean = np.asarray(mean, dtype=np.float64)[:, :, :columns]
    gaps = [np.sqrt(((mean[i] - mean[j]) ** 2).sum(axis=1)) for i, j in itertools.combinations(range(len(mean)), 2)]
    return np.max(gaps, axis=0)


@pytest.mark.parametrize("mask", [True, False], ids=["per_output", "shared"])
@pytest.mark.parametrize("source", ["all", "state"])
def test_max_pairwise_diff_on_a_real_ensemble_matches_a_float64_recomputation(mask, source):
    model, rng = _fitted_model(mask)
    obs = 3 * rng.normal(size=(300, OBS_DIM))  # partly off the data, where the members part
    pred = model.predict(obs, rng.uniform(-1, 1, (300, ACT_DIM)))
    assert pred.member_mean.shape == pred.member_std.shape == (4, 300, OBS_DIM + 1)
    # member_mean is what the prediction's mean next state averages.
    np.testing.assert_allclose(obs + pred.member_mean.mean(0)[:, :OBS_DIM], pred.next_obs_mean, rtol=1e-5, atol=1e-5)
    columns = OBS_DIM + 1 if source == "all" else OBS_DIM
    expected = _pairwise_float64(pred.member_mean, columns)
    got = uncertainty_penalty(pred.member_std, OBS_DIM, source, "max_pairwise_diff", pred.member_mean)
    assert got.dtype == np.float32 and expected.min() > 1e-3  # the members do disagree: the check has teeth
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7)
    # Torch in, torch out, the same values.
    as_torch = uncertainty_penalty(
        torch.from_numpy(pred.member_std), OBS_DIM, source, "max_pairwise_diff", torch.from_numpy(pred.member_mean)
    )
    assert np.array_equal(as_torch.numpy(), got)


def test_max_aleatoric_is_the_default_and_mopos_penalty_bit_for_bit():
    model, rng = _fitted_model()
    pred = model.predict(rng.normal(size=(200, OBS_DIM)), rng.uniform(-1, 1, (200, ACT_DIM)))
    std = torch.from_numpy(pred.member_std)
    mopo = torch.linalg.vector_norm(std, dim=2).amax(dim=0)
    assert PENALTY_KINDS[0] == "max_aleatoric"
    assert torch.equal(uncertainty_penalty(std, OBS_DIM), mopo)
    assert torch.equal(uncertainty_penalty(std, OBS_DIM, "all", "max_aleatoric", torch.zeros_like(std)), mopo)
    assert np.array_equal(pred.penalty, mopo.numpy())
    state = torch.linalg.vector_norm(std[:, :, :OBS_DIM], dim=2).amax(dim=0)
    assert torch.equal(uncertainty_penalty(std, OBS_DIM, "state"), state)


def test_max_pairwise_diff_by_hand():
    mean = np.zeros((3, 2, OBS_DIM + 1), np.float32)
    mean[1, 0, 0], mean[2, 0, 1] = 3.0, 4.0  # row 0: pairs 3, 4, 5 apart
    mean[2, 1, -1] = 7.0  # row 1: only the reward heads disagree
    std = np.ones_like(mean)
    np.testing.assert_allclose(uncertainty_penalty(std, OBS_DIM, "all", "max_pairwise_diff", mean), [5.0, 7.0])
    np.testing.assert_allclose(uncertainty_penalty(std, OBS_DIM, "state", "max_pairwise_diff", mean), [5.0, 0.0])
    # One member never disagrees with itself.
    assert not uncertainty_penalty(std[:1], OBS_DIM, "all", "max_pairwise_diff", mean[:1]).any()


def test_penalty_kind_errors_name_the_problem():
    std = np.ones((2, 3, OBS_DIM + 1), np.float32)
    with pytest.raises(ValueError, match="penalty kind must be one of"):
        uncertainty_penalty(std, OBS_DIM, "all", "ensemble_std")
    with pytest.raises(ValueError, match="needs member_mean"):
        uncertainty_penalty(std, OBS_DIM, "all", "max_pairwise_diff")
    with pytest.raises(ValueError, match="member_mean must have member_std's shape"):
        uncertainty_penalty(std, OBS_DIM, "all", "max_pairwise_diff", std[:, :2])
