"""The world model's holdout split: "random" (MOPO's seeded permutation) and "stratified" (rare
terminal / far-out-reward transitions on both sides of the split in proportion)."""

import numpy as np
import pytest
import torch

import focus_rs.world_models.ensemble as ensemble
from focus_rs.world_models import EnsembleDynamics, WorldModelConfig, holdout_strata, split_holdout

OBS_DIM, ACT_DIM = 3, 1


def _config(**overrides):
    values = dict(
        ensemble_size=3,
        num_elites=2,
        hidden_dims=(8, 8),
        per_output_hidden_dim=4,
        weight_decays=(0.0, 0.0, 0.0),
        max_epochs=2,
    )
    return WorldModelConfig(**{**values, **overrides})


def _data(n, terminal_rows=(), seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, ACT_DIM)).astype(np.float32)
    nxt = obs + 0.1 * rng.normal(size=obs.shape).astype(np.float32)
    rewards = rng.uniform(-1, 1, size=n).astype(np.float32)  # bounded: no far-out reward
    terminals = np.zeros(n, dtype=np.float32)
    terminals[list(terminal_rows)] = 1.0
    return obs, act, nxt, rewards, terminals


def _held_out_rows(monkeypatch, model, data):
    """The holdout rows `fit` really used (the split function's answer, captured on the way)."""
    seen = []
    original = ensemble.split_holdout

    def spy(*args, **kwargs):
        seen.append(original(*args, **kwargs))
        return seen[-1]

    monkeypatch.setattr(ensemble, "split_holdout", spy)
    obs, act, nxt, rewards, terminals = data
    report = model.fit(obs, act, nxt, rewards, terminals=terminals)
    ((train, hold),) = seen
    assert report.holdout_size == len(hold) and report.train_size == len(train)
    return hold


@pytest.mark.parametrize("holdout_ratio, max_holdout", [(0.2, 1000), (0.2, 5000), (0.3, 5000), (0.45, 5000)])
def test_stratified_holdout_gets_round_7_times_ratio_of_7_terminal_rows_for_every_seed(holdout_ratio, max_holdout):
    n = 10_000
    rows = np.random.default_rng(7).choice(n, size=7, replace=False)
    _, _, _, rewards, terminals = _data(n, rows)
    holdout = min(int(n * holdout_ratio), max_holdout)
    expected = round(7 * holdout / n)
    random_counts = set()
    for seed in range(30):
        train, hold = split_holdout(n, holdout, seed, holdout_strata(rewards, terminals))
        assert len(hold) == holdout and len(train) == n - holdout
        assert np.array_equal(np.sort(np.concatenate([train, hold])), np.arange(n))
        assert int(terminals[hold].sum()) == expected
        random_counts.add(int(terminals[split_holdout(n, holdout, seed)[1]].sum()))
    # The random split does leave it to chance (the 7 rows fall 0, 1, 2, ... into the holdout).
    assert len(random_counts) > 1


def test_fit_with_stratified_split_holds_out_the_terminal_rows_in_proportion(monkeypatch):
    n = 10_000
    rows = np.random.default_rng(1).choice(n, size=7, replace=False)
    data = _data(n, rows)
    for seed in (100, 101, 102):
        model = EnsembleDynamics(OBS_DIM, ACT_DIM, _config(holdout_split="stratified", max_epochs=1), seed=seed)
        hold = _held_out_rows(monkeypatch, model, data)
        assert len(hold) == 1000 and int(data[4][hold].sum()) == round(7 * 1000 / n)


def test_far_out_rewards_are_a_stratum_of_their_own_even_without_terminals():
    n = 5000
    rng = np.random.default_rng(0)
    rewards = rng.uniform(-6, 4, size=n)
    arrivals = rng.choice(n, size=7, replace=False)
    rewards[arrivals] = 50 + rng.uniform(0, 3, size=7)  # the car's arrival bonus
    strata = holdout_strata(rewards)
    assert np.array_equal(np.flatnonzero(strata), np.sort(arrivals)) and set(strata[arrivals]) == {2}
    for seed in range(10):
        _, hold = split_holdout(n, 1000, seed, strata)
        assert np.isin(arrivals, hold).sum() == round(7 * 1000 / n)
    # A constant reward with rare exceptions (a pendulum's falls: 1 a step, 0 at the end).
    pendulum = np.ones(1000)
    pendulum[[3, 500]] = 0.0
    falls = np.zeros(1000)
    falls[[3, 500]] = 1
    assert np.flatnonzero(holdout_strata(pendulum, falls) == 3).tolist() == [3, 500]
    assert not holdout_strata(rng.normal(size=1000).clip(-4, 4)).any()


def test_default_random_split_is_the_seeded_permutation_and_ignores_terminals(monkeypatch):
    n, holdout, seed = 600, 120, 5
    perm = np.random.default_rng(seed).permutation(n)
    train, hold = split_holdout(n, holdout, seed)
    assert np.array_equal(train, perm[holdout:]) and np.array_equal(hold, perm[:holdout])
    # One stratum only (no rare row): the stratified split is the random one, row for row.
    train_s, hold_s = split_holdout(n, holdout, seed, np.zeros(n, dtype=np.int64))
    assert np.array_equal(train_s, train) and np.array_equal(hold_s, hold)
    # The default fit never reads the terminals: with or without them, the same model bit for bit.
    obs, act, nxt, rewards, terminals = _data(n, terminal_rows=(1, 2, 3))
    assert WorldModelConfig().holdout_split == "random"
    with_flags = EnsembleDynamics(OBS_DIM, ACT_DIM, _config(), seed=seed)
    with_flags.fit(obs, act, nxt, rewards, terminals=terminals)
    without = EnsembleDynamics(OBS_DIM, ACT_DIM, _config(), seed=seed)
    without.fit(obs, act, nxt, rewards)
    for (name, a), b in zip(with_flags.state_dict().items(), without.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    stratified = EnsembleDynamics(OBS_DIM, ACT_DIM, _config(holdout_split="stratified"), seed=seed)
    stratified.fit(obs, act, nxt, rewards, terminals=terminals)
    assert not torch.equal(stratified.input_mean, without.input_mean)  # another split, other statistics


def test_a_checkpoint_of_the_random_split_is_refused_by_a_stratified_fit(tmp_path):
    obs, act, nxt, rewards, terminals = _data(400, terminal_rows=(0, 1))
    path = tmp_path / "fit.pt"
    EnsembleDynamics(OBS_DIM, ACT_DIM, _config(max_epochs=1), seed=0).fit(
        obs, act, nxt, rewards, checkpoint=path, terminals=terminals
    )
    from focus_rs.utils.checkpoint import load_checkpoint

    # The random split stays out of the fit's identity, as in checkpoints written before it was a setting.
    assert "holdout_split" not in load_checkpoint(path, ("identity",))["identity"]["config"]
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, _config(max_epochs=1, holdout_split="stratified"), seed=0)
    with pytest.raises(ValueError, match="holdout_split 'random' -> 'stratified'"):
        model.fit(obs, act, nxt, rewards, checkpoint=path, resume=True, terminals=terminals)


def test_holdout_split_and_terminals_are_validated_by_name():
    with pytest.raises(ValueError, match="holdout_split must be one of"):
        WorldModelConfig(holdout_split="by_episode")
    obs, act, nxt, rewards, terminals = _data(100)
    model = EnsembleDynamics(OBS_DIM, ACT_DIM, _config(holdout_split="stratified"), seed=0)
    with pytest.raises(ValueError, match="terminals must have one flag per transition"):
        model.fit(obs, act, nxt, rewards, terminals=terminals[:-1])
    with pytest.raises(ValueError, match="terminals must be boolean or 0/1"):
        model.fit(obs, act, nxt, rewards, terminals=terminals + 2)
    with pytest.raises(ValueError, match="strata has 99 labels for 100 rows"):
        split_holdout(100, 10, 0, np.zeros(99))
