"""`per_output_capacity="match_shared"`: the causal model's networks at the plain model's parameter count."""

import json

import numpy as np
import pytest

from focus_rs.world_models import EnsembleDynamics, WorldModelConfig, matched_per_output_width


def _count(model):
    return sum(p.numel() for p in model.network.parameters())


@pytest.mark.parametrize(
    "obs_dim, act_dim, hidden", [(6, 1, (200, 200, 200, 200)), (4, 1, (200, 200, 200, 200)), (3, 2, (32, 32))]
)
def test_matched_width_is_the_widest_within_the_shared_models_parameters(obs_dim, act_dim, hidden):
    n_layers = len(hidden)
    decays = (0.0,) * (n_layers + 1)
    mask = np.ones((obs_dim + act_dim, obs_dim), dtype=bool)
    shared = EnsembleDynamics(
        obs_dim, act_dim, WorldModelConfig(ensemble_size=2, num_elites=1, hidden_dims=hidden, weight_decays=decays)
    )
    width = matched_per_output_width(obs_dim + act_dim, obs_dim + 1, hidden)
    cfg = WorldModelConfig(
        ensemble_size=2, num_elites=1, hidden_dims=hidden, weight_decays=decays, per_output_capacity="match_shared"
    )
    matched = EnsembleDynamics(obs_dim, act_dim, cfg, mask=mask)
    assert matched.per_output_width == width
    assert _count(matched) <= _count(shared)
    wider = WorldModelConfig(
        ensemble_size=2, num_elites=1, hidden_dims=hidden, weight_decays=decays, per_output_hidden_dim=width + 1
    )
    assert _count(EnsembleDynamics(obs_dim, act_dim, wider, mask=mask)) > _count(shared)


def test_car_matched_width_and_defaults():
    # The car (6 states + 1 action, 7 outputs) against MOPO's 4 x 200 network: 75 wide (the cpu preset uses 48).
    assert matched_per_output_width(7, 7, (200, 200, 200, 200)) == 75
    assert WorldModelConfig().per_output_capacity == "fixed"
    model = EnsembleDynamics(6, 1, WorldModelConfig(per_output_hidden_dim=48), mask=np.ones((7, 6), bool))
    assert model.per_output_width == 48
    with pytest.raises(ValueError, match="per_output_capacity"):
        WorldModelConfig(per_output_capacity="large")


def test_matched_model_round_trips(tmp_path):
    cfg = WorldModelConfig(
        ensemble_size=2,
        num_elites=1,
        hidden_dims=(16, 16),
        weight_decays=(0.0,) * 3,
        per_output_capacity="match_shared",
    )
    model = EnsembleDynamics(3, 1, cfg, mask=np.ones((4, 3), bool), seed=1)
    model.save(tmp_path)
    assert json.loads((tmp_path / "model.json").read_text())["config"]["per_output_capacity"] == "match_shared"
    loaded = EnsembleDynamics.load(tmp_path)
    assert loaded.per_output_width == model.per_output_width
    obs, act = np.zeros((5, 3), np.float32), np.zeros((5, 1), np.float32)
    np.testing.assert_array_equal(loaded.predict(obs, act).next_obs_mean, model.predict(obs, act).next_obs_mean)
