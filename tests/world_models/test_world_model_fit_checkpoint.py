"""The world-model fit checkpoints every epoch: a fit killed with SIGKILL and resumed from its
checkpoint ends with the weights, elites and history of an uninterrupted fit, to the bit."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from focus_rs.utils.checkpoint import load_checkpoint
from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

OBS_DIM, ACT_DIM, EPOCHS = 3, 1, 25

# The child builds the same data and model as `_model` / `_data` below and fits into the checkpoint.
CHILD = f"""
import sys
import numpy as np
from focus_rs.world_models import EnsembleDynamics, WorldModelConfig
rng = np.random.default_rng(0)
obs = rng.normal(size=(1500, {OBS_DIM})).astype(np.float32)
act = rng.uniform(-1, 1, size=(1500, {ACT_DIM})).astype(np.float32)
nxt = obs + 0.1 * np.tanh(obs) + 0.2 * act + 0.01 * rng.normal(size=obs.shape).astype(np.float32)
cfg = WorldModelConfig(ensemble_size=3, num_elites=2, hidden_dims=(16, 16), per_output_hidden_dim=8,
                       weight_decays=(2.5e-5, 5e-5, 1e-4), batch_size=32, max_epochs={EPOCHS},
                       max_epochs_since_update=1000)
mask = np.ones(({OBS_DIM + ACT_DIM}, {OBS_DIM}), dtype=bool)
mask[3, 0] = False
model = EnsembleDynamics({OBS_DIM}, {ACT_DIM}, cfg, mask=mask, seed=7)
model.fit(obs, act, nxt, obs[:, 0] - act[:, 0] ** 2, checkpoint=sys.argv[1])
"""


def _data(seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(1500, OBS_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(1500, ACT_DIM)).astype(np.float32)
    nxt = obs + 0.1 * np.tanh(obs) + 0.2 * act + 0.01 * rng.normal(size=obs.shape).astype(np.float32)
    return obs, act, nxt, obs[:, 0] - act[:, 0] ** 2


def _model(seed=7, **overrides):
    values = dict(
        ensemble_size=3,
        num_elites=2,
        hidden_dims=(16, 16),
        per_output_hidden_dim=8,
        weight_decays=(2.5e-5, 5e-5, 1e-4),
        batch_size=32,
        max_epochs=EPOCHS,
        max_epochs_since_update=1000,
    )
    values.update(overrides)
    mask = np.ones((OBS_DIM + ACT_DIM, OBS_DIM), dtype=bool)
    mask[3, 0] = False
    return EnsembleDynamics(OBS_DIM, ACT_DIM, WorldModelConfig(**values), mask=mask, seed=seed)


@pytest.fixture(scope="module")
def uninterrupted():
    model = _model()
    return model, model.fit(*_data())


def _assert_same_fit(model, report, reference_model, reference_report):
    assert report.epochs == reference_report.epochs == EPOCHS
    assert report.gradient_steps == reference_report.gradient_steps
    assert report.history == reference_report.history
    assert report.elites == reference_report.elites and report.holdout_mse == reference_report.holdout_mse
    state, reference = model.state_dict(), reference_model.state_dict()
    assert state.keys() == reference.keys()
    assert all(torch.equal(state[k], reference[k]) for k in state)


def test_checkpointing_does_not_change_the_fit(tmp_path, uninterrupted):
    model = _model()
    report = model.fit(*_data(), checkpoint=tmp_path / "fit.pt")
    _assert_same_fit(model, report, *uninterrupted)
    saved = load_checkpoint(tmp_path / "fit.pt")
    assert saved["epoch"] == EPOCHS and saved["finished"] is True
    # Resuming a finished fit trains no further epoch and gives the same model.
    again = _model()
    _assert_same_fit(again, again.fit(*_data(), checkpoint=tmp_path / "fit.pt", resume=True), *uninterrupted)


def test_a_fit_killed_mid_way_resumes_to_the_uninterrupted_weights(tmp_path, uninterrupted):
    path = tmp_path / "fit.pt"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], env=os.environ.copy())
    try:
        deadline = time.monotonic() + 300
        while not path.exists():
            assert child.poll() is None, f"the fit finished or failed (rc {child.returncode}) before a checkpoint"
            assert time.monotonic() < deadline, "no checkpoint within 300 s"
            time.sleep(0.005)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL
    killed_at = load_checkpoint(path)["epoch"]
    assert 1 <= killed_at < EPOCHS, f"the kill landed after epoch {killed_at} of {EPOCHS}: not mid-fit"
    model = _model()
    report = model.fit(*_data(), checkpoint=path, resume=True)
    _assert_same_fit(model, report, *uninterrupted)


def test_a_checkpoint_of_another_fit_is_refused_naming_what_differs(tmp_path):
    path = tmp_path / "fit.pt"
    _model(max_epochs=1).fit(*_data(), checkpoint=path)
    with pytest.raises(ValueError, match="seed"):
        _model(seed=8, max_epochs=1).fit(*_data(), checkpoint=path, resume=True)
    with pytest.raises(ValueError, match="data_sha256"):
        _model(max_epochs=1).fit(*_data(seed=1), checkpoint=path, resume=True)
    with pytest.raises(ValueError, match="learning_rate 0.001 -> 0.002"):
        _model(max_epochs=1, learning_rate=2e-3).fit(*_data(), checkpoint=path, resume=True)
    # Without resume the fit starts afresh and overwrites it.
    _model(seed=8, max_epochs=1).fit(*_data(), checkpoint=path)
    assert load_checkpoint(path)["identity"]["seed"] == 8
