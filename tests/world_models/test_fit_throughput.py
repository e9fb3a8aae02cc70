"""The world-model fit with multi-tensor Adam and one loss transfer per epoch equals the per-tensor
fit to the bit (weights, elites, holdout errors, loss history), so the speed-up moves no result."""

import numpy as np
import torch

from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

OBS_DIM, ACT_DIM = 3, 1


def _data(n=900, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, ACT_DIM)).astype(np.float32)
    nxt = obs + 0.1 * np.tanh(obs) + 0.2 * act + 0.01 * rng.normal(size=obs.shape).astype(np.float32)
    return obs, act, nxt, obs[:, 0] - act[:, 0] ** 2


def _fit(mask):
    cfg = WorldModelConfig(
        ensemble_size=4,
        num_elites=2,
        hidden_dims=(24, 24),
        per_output_hidden_dim=12,
        weight_decays=(2.5e-5, 5e-5, 1e-4),
        max_epochs=6,
    )
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, cfg, mask=mask, seed=4)
    report = model.fit(*_data())
    return model, report


def test_fit_equals_the_per_tensor_adam_fit_bitwise(monkeypatch):
    mask = np.ones((OBS_DIM + ACT_DIM, OBS_DIM), dtype=bool)
    mask[3, 0] = False
    for use_mask in (mask, None):
        fast_model, fast_report = _fit(use_mask)
        per_tensor = torch.optim.Adam
        with monkeypatch.context() as patch:
            patch.setattr(
                torch.optim, "Adam", lambda params, adam=per_tensor, **kw: adam(params, **{**kw, "foreach": False})
            )
            slow_model, slow_report = _fit(use_mask)
        assert fast_report.elites == slow_report.elites
        assert fast_report.holdout_mse == slow_report.holdout_mse
        assert fast_report.history == slow_report.history
        assert fast_report.gradient_steps == slow_report.gradient_steps > 0
        fast_state, slow_state = fast_model.state_dict(), slow_model.state_dict()
        assert all(torch.equal(fast_state[k], slow_state[k]) for k in fast_state)


def _out_of_place_forward(self, x, index=None):
    """The reference layer: the product and a new tensor for the sum, `bmm(x, weight) + bias`.

    torch's `baddbmm(bias, x, weight)` gave these floats too on the torch of the earlier results
    (its version unrecorded), but 2.16.0 rounds outputs narrower than about 12 columns
    differently (up to 2e-6 at widths 1 and 8), so it is no longer the same arithmetic."""
    if index is None:
        return torch.bmm(x, self.weight) + self.bias
    return torch.bmm(x, self.weight[index]) + self.bias[index]


def test_in_place_bias_layers_equal_out_of_place_layers_bitwise(monkeypatch):
    from focus_rs.world_models.layers import BatchedLinear

    mask = np.ones((OBS_DIM + ACT_DIM, OBS_DIM), dtype=bool)
    mask[3, 0] = False
    obs, act = _data(n=300, seed=1)[:2]
    for use_mask in (mask, None):
        fast_model, fast_report = _fit(use_mask)
        fast_pred = fast_model.predict(obs, act)
        with monkeypatch.context() as patch:
            patch.setattr(BatchedLinear, "forward", _out_of_place_forward)
            slow_model, slow_report = _fit(use_mask)
            slow_pred = slow_model.predict(obs, act)
        assert fast_report.history == slow_report.history and fast_report.elites == slow_report.elites
        fast_state, slow_state = fast_model.state_dict(), slow_model.state_dict()
        assert all(torch.equal(fast_state[k], slow_state[k]) for k in fast_state)
        for name in ("next_obs", "reward", "member_std", "penalty"):
            assert np.array_equal(getattr(fast_pred, name), getattr(slow_pred, name)), name
