"""Training (holdout, elites, early stopping), prediction, and save/load round trips of the ensemble."""

import json
import os

import numpy as np
import pytest
import torch

from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

OBS_DIM, ACT_DIM = 3, 1


def synthetic(n=1200, seed=0):
    """next = obs + 0.1 * tanh(obs @ A) + 0.2 * act, reward = obs_0 - act^2, small noise."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, ACT_DIM)).astype(np.float32)
    a = rng.normal(size=(OBS_DIM, OBS_DIM))
    nxt = obs + 0.1 * np.tanh(obs @ a) + 0.2 * act + 0.01 * rng.normal(size=obs.shape)
    rew = obs[:, 0] - act[:, 0] ** 2 + 0.01 * rng.normal(size=n)
    return obs, act, nxt.astype(np.float32), rew.astype(np.float32)


def config(**kw):
    base = dict(
        ensemble_size=4,
        num_elites=3,
        hidden_dims=(32, 32),
        per_output_hidden_dim=16,
        weight_decays=(2.5e-5, 5e-5, 1e-4),
        max_epochs=15,
    )
    base.update(kw)
    return WorldModelConfig(**base)


@pytest.fixture(scope="module")
def fitted():
    obs, act, nxt, rew = synthetic()
    mask = np.ones((OBS_DIM + ACT_DIM, OBS_DIM), dtype=bool)
    mask[3, 1] = False
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, config(), mask=mask, seed=0)
    before = model.predict(obs[:200], act[:200]).next_obs_mean
    report = model.fit(obs, act, nxt, rew)
    return model, report, (obs, act, nxt, rew), before


def test_fit_learns_and_picks_elites_on_holdout(fitted):
    model, report, (obs, act, nxt, rew), before = fitted
    assert report.holdout_size == min(int(0.2 * len(obs)), 1000)
    assert report.train_size == len(obs) - report.holdout_size
    assert len(report.elites) == 3 and len(set(report.elites)) == 3
    # Elites are the members with the lowest holdout error.
    assert sorted(report.elites) == sorted(np.argsort(report.holdout_mse)[:3].tolist())
    after = model.predict(obs[:200], act[:200]).next_obs_mean
    err_before = np.mean((before - nxt[:200]) ** 2)
    err_after = np.mean((after - nxt[:200]) ** 2)
    # The untrained model predicts almost no change (a fair baseline here); training must halve its error.
    assert err_after < 0.5 * err_before
    assert report.history[-1]["holdout_mse"] < report.history[0]["holdout_mse"]


def test_early_stopping_stops_without_improvement():
    obs, act, nxt, rew = synthetic(n=400, seed=1)
    model = EnsembleDynamics(
        OBS_DIM, ACT_DIM, config(max_epochs=500, improvement_threshold=0.9, max_epochs_since_update=2), seed=1
    )
    report = model.fit(obs, act, nxt, rew)
    # A 90% relative improvement per epoch cannot last: training stops long before 500 epochs.
    assert report.epochs < 30


def test_gradient_step_cap_bounds_the_same_work_for_any_dataset_size():
    # Early stopping cannot fire (no epoch may go without a 1e-9 relative improvement for 1000
    # epochs), so only the step cap ends training, after the epoch in which it is reached.
    never_stop = dict(max_epochs=None, max_epochs_since_update=1000, improvement_threshold=1e-9, batch_size=32)
    for n, steps_per_epoch in ((300, 8), (1200, 30)):  # train rows 240 and 960; ceil(rows / 32)
        obs, act, nxt, rew = synthetic(n=n, seed=3)
        model = EnsembleDynamics(OBS_DIM, ACT_DIM, config(**never_stop, max_gradient_steps=100), seed=0)
        report = model.fit(obs, act, nxt, rew)
        assert report.gradient_steps == report.epochs * steps_per_epoch
        assert report.gradient_steps >= 100 > report.gradient_steps - steps_per_epoch
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="max_gradient_steps must be a positive integer or None"):
            config(max_gradient_steps=bad)


def test_prediction_shapes_and_penalty(fitted):
    model, *_ = fitted
    obs, act, *_ = synthetic(n=50, seed=2)
    pred = model.predict(obs, act)
    assert pred.next_obs.shape == (50, OBS_DIM) and pred.reward.shape == (50,)
    assert pred.member_std.shape == (3, 50, OBS_DIM + 1)
    np.testing.assert_allclose(pred.penalty, np.linalg.norm(pred.member_std, axis=2).max(axis=0), rtol=1e-5)
    assert np.all(pred.member_std > 0)
    # Sampled predictions scatter around the mean; the means are deterministic.
    again = model.predict(obs, act)
    np.testing.assert_allclose(again.next_obs_mean, pred.next_obs_mean, rtol=1e-6)
    assert not np.allclose(again.next_obs, pred.next_obs)
    torch_pred = model.predict(torch.as_tensor(obs), torch.as_tensor(act))
    assert isinstance(torch_pred.next_obs, torch.Tensor)


def test_save_load_round_trip(fitted, tmp_path):
    model, *_ = fitted
    model.save(tmp_path / "wm")
    meta = json.loads((tmp_path / "wm" / "model.json").read_text())
    assert meta["mask"][3][1] == 0 and meta["architecture"] == "per_output"
    loaded = EnsembleDynamics.load(tmp_path / "wm")
    np.testing.assert_array_equal(loaded.mask, model.mask)
    assert loaded.elites.tolist() == model.elites.tolist()
    obs, act, *_ = synthetic(n=30, seed=3)
    a, b = model.predict(obs, act), loaded.predict(obs, act)
    np.testing.assert_array_equal(a.next_obs_mean, b.next_obs_mean)
    np.testing.assert_array_equal(a.member_std, b.member_std)


def test_plain_model_round_trip(tmp_path):
    obs, act, nxt, rew = synthetic(n=300)
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, config(max_epochs=2), seed=0)
    model.fit(obs, act, nxt, rew)
    model.save(tmp_path / "plain")
    loaded = EnsembleDynamics.load(tmp_path / "plain")
    assert loaded.architecture == "shared" and loaded.mask is None
    np.testing.assert_array_equal(model.predict(obs, act).reward_mean, loaded.predict(obs, act).reward_mean)


def test_load_reports_mismatches(fitted, tmp_path):
    model, *_ = fitted
    model.save(tmp_path / "wm")
    meta_path = tmp_path / "wm" / "model.json"
    meta = json.loads(meta_path.read_text())
    meta["config"]["per_output_hidden_dim"] = 24
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"network\.layers\.0\.weight: saved \(16, 4, 16\), model \(16, 4, 24\)"):
        EnsembleDynamics.load(tmp_path / "wm")
    other = EnsembleDynamics(OBS_DIM + 1, ACT_DIM, config(), mask=np.ones((5, 4), bool))
    with pytest.raises(ValueError, match="does not match this world model"):
        other.load_weights(model.state_dict())


def test_load_rejects_corrupt_or_missing_files(fitted, tmp_path):
    model, *_ = fitted
    model.save(tmp_path / "wm")
    (tmp_path / "wm" / "weights.pt").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="could not be read"):
        EnsembleDynamics.load(tmp_path / "wm")
    (tmp_path / "wm" / "model.json").write_text("{broken")
    with pytest.raises(ValueError, match="not valid JSON"):
        EnsembleDynamics.load(tmp_path / "wm")
    with pytest.raises(FileNotFoundError, match="model.json"):
        EnsembleDynamics.load(tmp_path / "nowhere")


def test_fit_rejects_bad_input():
    obs, act, nxt, rew = synthetic(n=100)
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, config(max_epochs=1))
    with pytest.raises(ValueError, match="actions must have 1 columns"):
        model.fit(obs, np.zeros((100, 2)), nxt, rew)
    with pytest.raises(ValueError, match="same length"):
        model.fit(obs, act, nxt[:50], rew)
    bad = nxt.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="next_observations contains non-finite"):
        model.fit(obs, act, bad, rew)
    with pytest.raises(ValueError, match="observations must be 2-D"):
        model.fit(obs[:, 0], act, nxt, rew)
    with pytest.raises(ValueError, match="unknown world_model option"):
        WorldModelConfig.from_dict({"hiden_dims": [3]})


def test_saved_files_get_the_permissions_of_a_plain_open(fitted, tmp_path):
    model, *_ = fitted
    old = os.umask(0o022)
    try:
        model.save(tmp_path / "wm")
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in (tmp_path / "wm").iterdir()}
    assert modes == {"weights.pt": 0o644, "model.json": 0o644}
