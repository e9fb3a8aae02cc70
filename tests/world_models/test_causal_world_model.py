"""The causal world model respects its mask exactly (gradients) and equals per-dimension copies."""

import numpy as np
import pytest
import torch

from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

OBS_DIM, ACT_DIM = 6, 1
IN_DIM = OBS_DIM + ACT_DIM


def small_config(**kw):
    base = dict(
        ensemble_size=3, num_elites=2, hidden_dims=(16, 16), per_output_hidden_dim=8, weight_decays=(1e-5, 1e-5, 1e-5)
    )
    base.update(kw)
    return WorldModelConfig(**base)


def random_mask(seed):
    rng = np.random.default_rng(seed)
    mask = rng.random((IN_DIM, OBS_DIM)) < 0.4
    mask[:, 0] = False  # an output with no parent at all except itself
    return mask


def input_gradients(model, x, output, member):
    """d(sum over batch of mean and logvar of `output` of `member`) / d(input), shape (B, n_x)."""
    x = x.clone().requires_grad_(True)
    mean, logvar = model.forward_normalized(x.unsqueeze(0).expand(model.config.ensemble_size, -1, -1))
    (mean[member, :, output].sum() + logvar[member, :, output].sum()).backward()
    return x.grad


@pytest.mark.parametrize("seed", [0, 1])
def test_masked_inputs_have_exactly_zero_gradient_for_every_member(seed):
    mask = random_mask(seed)
    reward_mask = np.ones(IN_DIM, dtype=bool)
    reward_mask[2] = False
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, small_config(), mask=mask, reward_mask=reward_mask, seed=seed)
    x = torch.randn(32, IN_DIM, generator=torch.Generator().manual_seed(seed))
    allowed = mask.copy()
    allowed[np.arange(OBS_DIM), np.arange(OBS_DIM)] = True  # delta targets keep s_j for output j
    allowed = np.concatenate([allowed, reward_mask[:, None]], axis=1)  # last output: reward
    for member in range(model.config.ensemble_size):
        for output in range(OBS_DIM + 1):
            grad = input_gradients(model, x, output, member)
            for i in range(IN_DIM):
                if allowed[i, output]:
                    assert grad[:, i].abs().max() > 0, (member, output, i)
                else:
                    assert torch.all(grad[:, i] == 0), (member, output, i)


def test_plain_model_depends_on_every_input():
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, small_config(), mask=None, seed=0)
    x = torch.randn(16, IN_DIM, generator=torch.Generator().manual_seed(0))
    for output in range(OBS_DIM + 1):
        assert torch.all(input_gradients(model, x, output, member=1).abs().amax(0) > 0)


def copy_forward(model, x, member, output):
    """The paper's per-dimension copy: a standalone MLP on the masked input, with network (member, output)'s weights."""
    groups = OBS_DIM + 1
    net = member * groups + output
    h = x * model.input_masks[output]
    layers = model.network.layers
    for k, layer in enumerate(layers):
        h = h @ layer.weight[net] + layer.bias[net, 0]
        if k < len(layers) - 1:
            h = torch.nn.functional.silu(h)
    mean, logvar = h[:, 0], h[:, 1]
    logvar = model.max_logvar[output] - torch.nn.functional.softplus(model.max_logvar[output] - logvar)
    logvar = model.min_logvar[output] + torch.nn.functional.softplus(logvar - model.min_logvar[output])
    return mean, logvar


def test_batched_model_equals_a_loop_over_per_dimension_copies():
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, small_config(), mask=random_mask(3), seed=3)
    x = torch.randn(20, IN_DIM, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        mean, logvar = model.forward_normalized(x.unsqueeze(0).expand(3, -1, -1))
        for member in range(3):
            for output in range(OBS_DIM + 1):
                m, lv = copy_forward(model, x, member, output)
                torch.testing.assert_close(mean[member, :, output], m, rtol=1e-5, atol=1e-6)
                torch.testing.assert_close(logvar[member, :, output], lv, rtol=1e-5, atol=1e-6)


def test_elite_subset_forward_matches_full_forward():
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, small_config(), mask=random_mask(4), seed=4)
    obs, act = torch.randn(10, OBS_DIM), torch.randn(10, ACT_DIM)
    members = torch.tensor([2, 0])
    with torch.no_grad():
        full_mean, full_logvar = model(obs, act)
        sub_mean, sub_logvar = model(obs, act, members)
    torch.testing.assert_close(sub_mean, full_mean[members])
    torch.testing.assert_close(sub_logvar, full_logvar[members])


def test_learned_logvar_bounds_clamp_the_variance():
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, small_config(), mask=random_mask(5), seed=5)
    with torch.no_grad():
        _, logvar = model.forward_normalized(1e3 * torch.randn(3, 50, IN_DIM))
    # The two-sided soft clamp can overshoot the upper bound by at most log(1 + e^-(max - min)).
    overshoot = float(torch.log1p(torch.exp(-(model.max_logvar - model.min_logvar).detach())).max())
    assert torch.all(logvar <= model.max_logvar + overshoot + 1e-6)
    assert torch.all(logvar >= model.min_logvar - 1e-6)
    assert float(logvar.max()) > 0.4 and float(logvar.min()) < -9.0  # both bounds are reached


def test_mask_of_wrong_shape_or_values_is_rejected():
    with pytest.raises(ValueError, match="mask must have shape"):
        EnsembleDynamics(OBS_DIM, ACT_DIM, small_config(), mask=np.ones((OBS_DIM, OBS_DIM), bool))
    with pytest.raises(ValueError, match="boolean or 0/1"):
        EnsembleDynamics(OBS_DIM, ACT_DIM, small_config(), mask=np.full((IN_DIM, OBS_DIM), 2))
    with pytest.raises(ValueError, match="reward_mask needs a causal mask"):
        EnsembleDynamics(OBS_DIM, ACT_DIM, small_config(), mask=None, reward_mask=np.ones(IN_DIM, bool))
    with pytest.raises(ValueError, match="num_elites"):
        small_config(num_elites=5)
