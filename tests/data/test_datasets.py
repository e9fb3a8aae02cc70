"""Datasets: builders, determinism, episode ends, mixing arithmetic, storage round trips, errors."""

import json

import numpy as np
import pytest

from focus_rs.data import (
    DatasetValidationError,
    MediumSourceConfig,
    TransitionDataset,
    load_dataset,
    make_dataset,
    mix_datasets,
    parse_kind,
    plot_density,
    save_dataset,
)
from focus_rs.data.dataset import ARRAY_KEYS, METADATA_KEYS

# A SAC run that reaches "medium" at its first evaluation (threshold far below any return), tiny nets.
TINY_SOURCE = MediumSourceConfig(
    score_threshold=-1e9,
    max_steps=400,
    eval_every=150,
    eval_episodes=1,
    start_steps=100,
    update_after=100,
    sac={"hidden_sizes": (16, 16), "batch_size": 16},
)


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def synthetic(n_episodes: int, length: int, offset: float = 0.0) -> TransitionDataset:
    """Episodes whose observations encode (episode, step); every episode ends with a timeout."""
    obs, nxt = [], []
    for e in range(n_episodes):
        for t in range(length):
            obs.append([offset + e, t])
            nxt.append([offset + e, t + 1])
    n = n_episodes * length
    timeouts = np.zeros(n, bool)
    timeouts[length - 1 :: length] = True
    return TransitionDataset(
        observations=np.array(obs, np.float32),
        actions=np.zeros((n, 1), np.float32),
        rewards=np.ones(n, np.float32),
        next_observations=np.array(nxt, np.float32),
        terminals=np.zeros(n, bool),
        timeouts=timeouts,
        metadata={"kind": "synthetic"},
    )


def test_random_car_dataset_layout_metadata_and_episode_ends():
    ds = make_dataset("car", "random", size=450, seed=0)
    assert len(ds) == 450 and ds.obs_dim == 6 and ds.act_dim == 1
    assert ds.observations.dtype == np.float32 and ds.rewards.dtype == np.float32
    assert set(METADATA_KEYS) <= set(ds.metadata)
    assert ds.metadata["env_id"] == "focus_rs/CarDriving-v0" and ds.metadata["spec_version"] == "car-v0"
    assert ds.metadata["random_return"] < ds.metadata["expert_return"]
    assert np.all(np.abs(ds.actions) <= 1.0) and ds.actions.std() > 0.4  # uniform on [-1, 1]
    # 100-step episodes: 4 time-limit ends and the size cut at the end.
    assert np.flatnonzero(ds.timeouts).tolist() == [99, 199, 299, 399, 449]
    # p' = p + v_x (+ noise 0.01) holds on EVERY row, episode ends included: the next observation at
    # an episode end is the real last one, not the next episode's start at the origin.
    residual = ds.next_observations[:, 4:6] - ds.observations[:, 4:6] - ds.observations[:, 2:4]
    assert np.abs(residual).max() < 0.08
    assert np.all(np.linalg.norm(ds.next_observations[[99, 199, 299, 399], 4:6], axis=1) > 0.05)
    assert np.allclose(ds.observations[[100, 200, 300, 400], 4:6], 0.0)


def test_same_seed_same_bytes_other_seed_other_bytes():
    a = make_dataset("car", "random", size=300, seed=5)
    b = make_dataset("car", "random", size=300, seed=5)
    c = make_dataset("car", "random", size=300, seed=6)
    assert a.content_equal(b)
    assert all(getattr(a, k).tobytes() == getattr(b, k).tobytes() for k in ARRAY_KEYS)
    assert not np.array_equal(a.observations, c.observations)


def test_medium_replay_and_mixed_from_one_cached_sac_run(tmp_path):
    cache = tmp_path / "cache"
    replay = make_dataset("car", "medium-replay", size=10, seed=1, source_config=TINY_SOURCE, cache_dir=cache)
    assert len(replay) == 150 == replay.metadata["sac_step"]  # the buffer when the first eval passed
    assert replay.timeouts[-1] and len(list(cache.iterdir())) == 1
    medium = make_dataset("car", "medium", size=120, seed=1, source_config=TINY_SOURCE, cache_dir=cache)
    assert len(medium) == 120 and medium.metadata["kind"] == "medium"
    assert medium.metadata["sac_eval"]["step"] == 150
    # Sampled (stochastic) actions, not the deterministic mean.
    assert len(np.unique(medium.actions)) > 100
    mixed = make_dataset("car", "mixed-20", size=120, seed=1, source_config=TINY_SOURCE, cache_dir=cache)
    assert len(mixed) == 120 + 30 and mixed.metadata["replay_size"] == 30
    assert mixed.content_equal(
        make_dataset("car", "mixed-20", size=120, seed=1, source_config=TINY_SOURCE, cache_dir=cache)
    )
    assert np.array_equal(mixed.observations[:120], medium.observations)
    # The SAC run itself is reproducible: no cache, same bytes.
    again = make_dataset("car", "medium-replay", size=10, seed=1, source_config=TINY_SOURCE)
    assert again.content_equal(replay)


def test_medium_threshold_never_reached_is_a_clear_error():
    never = MediumSourceConfig(
        score_threshold=1e9,
        max_steps=120,
        eval_every=60,
        eval_episodes=1,
        start_steps=50,
        update_after=50,
        sac={"hidden_sizes": (8,), "batch_size": 8},
    )
    with pytest.raises(ValueError, match="did not reach the medium threshold"):
        make_dataset("car", "medium", size=10, seed=0, source_config=never)


@pytest.mark.parametrize("percent, expected_replay", [(0, 0), (10, 20), (20, 40), (50, 100), (100, 200), (12.5, 25)])
def test_mixing_arithmetic(percent, expected_replay):
    medium = synthetic(5, 10)
    replay = synthetic(20, 10, offset=100.0)
    mixed = mix_datasets(medium, replay, percent, seed=0)
    assert len(mixed) == 50 + expected_replay
    assert mixed.metadata["replay_size"] == expected_replay and mixed.metadata["mix_percent"] == percent
    assert np.array_equal(mixed.observations[:50], medium.observations)
    part = mixed.observations[50:]
    assert np.all(part[:, 0] >= 100.0)  # only replay rows after the medium part
    assert len({tuple(r) for r in part}) == expected_replay  # no row twice
    if percent == 100:
        assert sorted(map(tuple, part)) == sorted(map(tuple, replay.observations))


def test_mixing_is_seeded_and_keeps_whole_episodes():
    medium, replay = synthetic(2, 10), synthetic(20, 10, offset=100.0)
    a, b, c = (mix_datasets(medium, replay, 50, seed=s) for s in (3, 3, 4))
    assert a.content_equal(b) and not np.array_equal(a.observations, c.observations)
    # Episodes taken whole (steps 0..9 in order), in a shuffled episode order.
    steps = a.observations[20:, 1].reshape(-1, 10)
    assert np.all(steps == np.arange(10))
    episode_order = a.observations[20::10, 0]
    assert not np.all(np.diff(episode_order) > 0)


def test_round_trips_npz_hdf5_minari(tmp_path, minari_root):
    ds = make_dataset("car", "random", size=250, seed=2)
    for target in (tmp_path / "d.npz", tmp_path / "d.hdf5", "focus_rs/car-random-v0"):
        save_dataset(ds, target)
        back = load_dataset(target)
        assert back.content_equal(ds), target
    assert (minari_root / "focus_rs" / "car-random-v0" / "data").is_dir()
    with pytest.raises(FileExistsError, match="already exists"):
        save_dataset(ds, "focus_rs/car-random-v0")
    other = make_dataset("car", "random", size=120, seed=3)
    save_dataset(other, "focus_rs/car-random-v0", overwrite=True)
    assert load_dataset("focus_rs/car-random-v0").content_equal(other)
    assert not [p for p in minari_root.iterdir() if p.name.startswith(".focus-rs-tmp")]


@pytest.mark.filterwarnings("ignore::UserWarning")  # Minari nags about unset optional fields
def test_loads_a_foreign_local_minari_dataset(minari_root):
    import gymnasium
    import minari
    from minari.data_collector import EpisodeBuffer

    env = gymnasium.make("focus_rs/CarDriving-v0")
    rng = np.random.default_rng(0)
    episodes = []
    for i, steps in enumerate((5, 7)):
        episodes.append(
            EpisodeBuffer(
                id=i,
                observations=rng.normal(size=(steps + 1, 6)),
                actions=rng.uniform(-1, 1, (steps, 1)),
                rewards=rng.normal(size=steps),
                terminations=np.r_[np.zeros(steps - 1, bool), True],
                truncations=np.zeros(steps, bool),
            )
        )
    minari.create_dataset_from_buffers("someone/car-test-v0", episodes, env=env)
    ds = load_dataset("someone/car-test-v0")
    assert len(ds) == 12 and ds.metadata["kind"] == "minari" and ds.terminals.sum() == 2
    assert np.allclose(ds.next_observations[4], episodes[0].observations[5])


def test_failed_writes_leave_nothing_half_written(tmp_path, minari_root, monkeypatch):
    ds = make_dataset("car", "random", size=100, seed=0)
    npz = tmp_path / "d.npz"
    save_dataset(ds, npz)
    old = npz.read_bytes()
    monkeypatch.setattr(np, "savez", lambda *a, **k: (_ for _ in ()).throw(OSError("disk full (simulated)")))
    with pytest.raises(OSError, match="simulated"):
        save_dataset(make_dataset("car", "random", size=100, seed=1), npz, overwrite=True)
    monkeypatch.undo()
    assert npz.read_bytes() == old and sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["d.npz"]

    import focus_rs.data.storage as storage

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    real = storage._episode_buffers

    def half_then_crash(d):
        buffers = real(d)
        raise RuntimeError("crash while writing episodes (simulated)") if buffers else None

    monkeypatch.setattr(storage, "_episode_buffers", half_then_crash)
    with pytest.raises(RuntimeError, match="simulated"):
        save_dataset(ds, "focus_rs/car-crash-v0")
    assert not (minari_root / "focus_rs" / "car-crash-v0").exists()
    assert not [p for p in minari_root.iterdir() if p.name.startswith(".focus-rs-tmp")]


def test_validation_names_the_array_and_first_index():
    good = synthetic(3, 4).arrays()

    def with_(**changes):
        return {**{k: v.copy() for k, v in good.items()}, **changes}

    rewards = good["rewards"].copy()
    rewards[[7, 9]] = np.nan
    with pytest.raises(DatasetValidationError, match=r"rewards has a non-finite value at index 7"):
        TransitionDataset(**with_(rewards=rewards))
    obs = good["observations"].copy()
    obs[5, 1] = np.inf
    with pytest.raises(DatasetValidationError, match=r"observations has a non-finite value at index 5"):
        TransitionDataset(**with_(observations=obs))
    broken = good["next_observations"].copy()
    broken[1, 0] = 42.0
    with pytest.raises(DatasetValidationError, match=r"next_observations\[1\] differs from observations\[2\]"):
        TransitionDataset(**with_(next_observations=broken))
    with pytest.raises(DatasetValidationError, match="rewards must have dtype float32, got float64"):
        TransitionDataset(**with_(rewards=good["rewards"].astype(np.float64)))
    with pytest.raises(DatasetValidationError, match=r"actions must have shape \(12, act_dim\)"):
        TransitionDataset(**with_(actions=good["actions"][:5]))
    flags = good["terminals"].astype(np.int64)
    flags[3] = 2
    with pytest.raises(DatasetValidationError, match=r"terminals must hold only 0/1, got 2 at index 3"):
        TransitionDataset.from_arrays(with_(terminals=flags))
    with pytest.raises(DatasetValidationError, match=r"lacks arrays \['timeouts'\]"):
        TransitionDataset.from_arrays({k: v for k, v in good.items() if k != "timeouts"})


def test_loading_bad_files_names_the_problem(tmp_path):
    arrays = synthetic(2, 3).arrays()
    np.savez(tmp_path / "missing.npz", **{k: v for k, v in arrays.items() if k != "next_observations"})
    with pytest.raises(DatasetValidationError, match=r"lacks arrays \['next_observations'\]"):
        load_dataset(tmp_path / "missing.npz")
    bad = dict(arrays, rewards=np.r_[arrays["rewards"][:4], np.nan, arrays["rewards"][5:]])
    np.savez(tmp_path / "nan.npz", **bad)
    with pytest.raises(DatasetValidationError, match=r"nan.npz: rewards has a non-finite value at index 4"):
        load_dataset(tmp_path / "nan.npz")
    # float64 D4RL-style arrays and 0/1 float flags are converted.
    converted = {k: v.astype(np.float64) for k, v in arrays.items()}
    np.savez(tmp_path / "f64.npz", **converted)
    assert load_dataset(tmp_path / "f64.npz").terminals.dtype == np.bool_
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_dataset(tmp_path / "nope.hdf5")
    with pytest.raises(FileNotFoundError, match="no local Minari dataset"):
        load_dataset("focus_rs/none-v0")


def test_parse_kind_and_size_errors():
    assert parse_kind("mixed-50") == ("mixed", 50.0) and parse_kind("medium-replay") == ("medium-replay", None)
    for bad in ("expert", "mixed-150", "mixed-x"):
        with pytest.raises(ValueError, match="kind"):
            parse_kind(bad)
    with pytest.raises(ValueError, match="size must be a positive int"):
        make_dataset("car", "random", size=0)
    with pytest.raises(ValueError, match="unknown env"):
        make_dataset("no-such-env", "random", size=10)


def test_density_plot_and_normalised_score(tmp_path):
    ds = make_dataset("car", "random", size=200, seed=0)
    out = plot_density(ds, tmp_path / "density.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    low, high = ds.metadata["random_return"], ds.metadata["expert_return"]
    assert np.allclose(ds.normalized_score([low, high]), [0.0, 100.0])


def test_cli_dataset_make_list_info_plot(tmp_path, capsys, minari_root):
    from focus_rs.cli import main

    assert (
        main(
            [
                "dataset",
                "make",
                "--env",
                "car",
                "--kind",
                "random",
                "--size",
                "150",
                "--seed",
                "4",
                "--npz",
                str(tmp_path / "c.npz"),
                "--no-progress",
            ]
        )
        == 0
    )
    made = json.loads(capsys.readouterr().out)
    assert made["id"] == "focus_rs/car-random-v0" and made["transitions"] == 150
    assert main(["dataset", "list"]) == 0
    assert "focus_rs/car-random-v0" in capsys.readouterr().out
    assert main(["dataset", "info", str(tmp_path / "c.npz")]) == 0
    assert json.loads(capsys.readouterr().out)["metadata"]["seed"] == 4
    assert main(["dataset", "plot", "focus_rs/car-random-v0", "--out", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").is_file()
