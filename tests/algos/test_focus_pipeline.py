"""End to end: FOCUS beats the random policy on the car; run directory; resume after kill -9; configs."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import focus_rs
from focus_rs.algos import build_config, config_from_dict, preset_values
from focus_rs.commands.demo import random_policy_returns
from focus_rs.data import make_dataset, save_dataset
from focus_rs.utils.checkpoint import CheckpointError

# Small but trained to convergence-ish: ~1500 Adam steps (fewer leave the variance near its bound).
SMALL_MODEL = {"per_output_hidden_dim": 32, "max_epochs": 80}


@pytest.fixture(scope="module")
def car_random():
    return make_dataset("car", "random", size=6000, seed=0)


def test_focus_end_to_end_beats_random_policy(car_random, tmp_path):
    import torch

    threads_before = torch.get_num_threads()
    result = focus_rs.train(
        algo="focus",
        dataset=car_random,
        seed=0,
        out=str(tmp_path / "run"),
        progress=False,
        structure={"max_samples": 800},
        world_model=SMALL_MODEL,
        mopo={"epochs": 3, "steps_per_epoch": 800, "rollout_batch_size": 1000, "eval_episodes": 10},
    )
    assert torch.get_num_threads() == threads_before  # torch_threads is pinned for the run only
    random_returns = random_policy_returns("car", 10, seed=0)
    # Measured (seeds 0 and 1): the random policy scores about -230 to -280, FOCUS about -55 after
    # 3 x 800 steps on this budget (and near the expert's +119 with a longer one).
    assert result.final_return_mean > random_returns.mean() + 100, (result.final_return_mean, random_returns.mean())
    # Measured 0.929 (3 of 42 cells wrong); an all-False mask scores 0.667 and an all-True one 0.333.
    assert result.mask_accuracy is not None and result.mask_accuracy > 0.9
    run = Path(result.run_dir)
    for name in (
        "config.json",
        "mask.json",
        "structure.json",
        "structure.png",
        "metrics.csv",
        "policy.pt",
        "learning_curve.png",
        "result.json",
        "world_model/model.json",
        "checkpoints/last.pt",
        "run.log",
        "resolved.json",
    ):
        assert (run / name).is_file(), name
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    log = (run / "run.log").read_text()
    assert "stage 2a: fitting the world model" in log and "epoch 3/3: eval return" in log
    assert {"eval_return_mean", "eval_normalized_mean", "rollout_penalty_mean"} <= set(rows[0])
    # TensorBoard scalars mirror metrics.csv (tensorboard is in the test extra).
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    assert {"eval_return_mean", "eval_normalized_mean", "rollout_penalty_mean"} <= set(events.Tags()["scalars"])
    logged = events.Scalars("eval_return_mean")
    assert [e.step for e in logged] == [int(float(r["steps"])) for r in rows]
    assert np.allclose([e.value for e in logged], [float(r["eval_return_mean"]) for r in rows], rtol=1e-5)
    # `focus-rs eval` of the saved policy, on the episodes of the run's last evaluation (epoch index 2),
    # gives that evaluation's returns: the policy file round-trips and eval measures what training did.
    from focus_rs.utils.seeding import derive_seed

    last_eval_seed = derive_seed(0, "eval", 2)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "focus_rs.cli",
            "eval",
            str(run),
            "--episodes",
            "10",
            "--seed",
            str(last_eval_seed),
            "--json",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    evaluated = json.loads(out.stdout)
    assert evaluated["episodes"] == 10
    assert np.isclose(evaluated["return_mean"], result.final_return_mean, rtol=1e-9, atol=1e-9)
    assert np.isclose(evaluated["return_std"], result.final_return_std, rtol=1e-9, atol=1e-9)


def assert_same_state(a, b, where="state"):
    """Equal nested checkpoint content: tensors and arrays bit for bit, everything else by ==."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for key in a:
            assert_same_state(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_state(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and np.array_equal(a, b), where
    else:
        assert a == b, (where, a, b)


def _write_small_toml(path: Path, dataset: Path) -> None:
    path.write_text(
        f'dataset = "{dataset}"\nalgo = "mopo"\nprogress = false\n'
        "[world_model]\nper_output_hidden_dim = 8\nhidden_dims = [16, 16, 16, 16]\nmax_epochs = 2\n"
        "[mopo]\nepochs = 4\nsteps_per_epoch = 150\nrollout_freq = 100\nrollout_batch_size = 300\neval_episodes = 2\n"
        "[sac]\nhidden_sizes = [32, 32]\n"
    )


def test_resume_after_sigkill(car_random, tmp_path):
    data_path = tmp_path / "car.npz"
    save_dataset(car_random.select(np.arange(3000)), data_path)
    toml = tmp_path / "small.toml"
    _write_small_toml(toml, data_path)
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "focus_rs.cli", "train", "--config", str(toml), "--seed", "1", "--out", str(run)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = run / "checkpoints" / "last.pt"
    deadline = time.time() + 240
    while not ckpt.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert ckpt.exists(), proc.stderr.read().decode() if proc.poll() is not None else "no checkpoint in time"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    before = list(csv.DictReader((run / "metrics.csv").open()))
    assert 1 <= len(before) < 4 and not (run / "result.json").exists()

    # Starting again without --resume refuses to overwrite the run.
    again = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert again.returncode != 0 and "--resume" in again.stderr

    done = subprocess.run(cmd + ["--resume"], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    after = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["epoch"]) for r in after] == [1, 2, 3, 4]
    # Epochs finished before the kill are kept as they were.
    assert after[: len(before)] == before
    assert json.loads((run / "result.json").read_text())["algo"] == "mopo"

    # The killed and resumed run is the uninterrupted run: the same metrics and the same weights.
    straight = tmp_path / "straight"
    uninterrupted = subprocess.run(cmd[:-1] + [str(straight)], env=env, capture_output=True, text=True)
    assert uninterrupted.returncode == 0, uninterrupted.stderr
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    assert strip(after) == strip(list(csv.DictReader((straight / "metrics.csv").open())))
    from focus_rs.utils.checkpoint import load_checkpoint

    assert_same_state(load_checkpoint(run / "policy.pt"), load_checkpoint(straight / "policy.pt"))
    resumed_ckpt, straight_ckpt = load_checkpoint(ckpt), load_checkpoint(straight / "checkpoints" / "last.pt")
    assert_same_state(resumed_ckpt["trainer"], straight_ckpt["trainer"])  # model buffer, RNG states
    assert_same_state(resumed_ckpt["agent"], straight_ckpt["agent"])  # weights and optimiser moments

    # A resume with another option is refused, naming the option.
    other = subprocess.run(cmd + ["--resume", "--algo", "focus"], env=env, capture_output=True, text=True)
    assert other.returncode != 0 and "algo = 'mopo' in the run, 'focus' requested" in other.stderr

    # A corrupted checkpoint gives a clear error.
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    broken = subprocess.run(cmd + ["--resume"], env=env, capture_output=True, text=True)
    assert broken.returncode != 0 and "corrupted" in broken.stderr


def test_corrupted_checkpoint_error_in_process(car_random, tmp_path):
    from focus_rs.algos.pipeline import run_pipeline

    config = build_config(
        "cpu",
        {
            "algo": "mopo",
            "out": str(tmp_path / "r"),
            "progress": False,
            "world_model": {"per_output_hidden_dim": 8, "max_epochs": 1},
            "mopo": {"epochs": 1, "steps_per_epoch": 5, "rollout_batch_size": 50, "eval_episodes": 1},
        },
    )
    run_pipeline(config, dataset_obj=car_random.select(np.arange(500)))
    (tmp_path / "r" / "checkpoints" / "last.pt").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="corrupted"):
        run_pipeline(config, dataset_obj=car_random.select(np.arange(500)), resume=True)


def test_reused_world_model_gives_the_run_that_fitting_gives(car_random, tmp_path):
    from focus_rs.algos.pipeline import run_pipeline

    data = car_random.select(np.arange(800))
    small = {
        "algo": "mopo",
        "seed": 3,
        "progress": False,
        "world_model": {"per_output_hidden_dim": 8, "hidden_dims": [16, 16, 16, 16], "max_epochs": 2},
        "mopo": {"epochs": 2, "steps_per_epoch": 60, "rollout_freq": 30, "rollout_batch_size": 100, "eval_episodes": 2},
        "sac": {"hidden_sizes": [16, 16]},
    }
    fitted = run_pipeline(build_config("cpu", {**small, "out": str(tmp_path / "fitted")}), dataset_obj=data)
    reused = run_pipeline(
        build_config("cpu", {**small, "out": str(tmp_path / "reused"), "world_model_from": str(tmp_path / "fitted")}),
        dataset_obj=data,
    )
    # Same seed, same model: the policy-learning stage is the same run, epoch by epoch.
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    assert strip(reused.metrics) == strip(fitted.metrics)
    assert json.loads((tmp_path / "reused" / "fit_report.json").read_text())["reused_from"].endswith("world_model")
    assert (tmp_path / "reused" / "world_model" / "weights.pt").is_file()

    source = str(tmp_path / "fitted")
    with pytest.raises(ValueError, match="model seed"):
        run_pipeline(build_config("cpu", {**small, "seed": 4, "world_model_from": source}), dataset_obj=data)
    with pytest.raises(ValueError, match="max_epochs = 2 \\(this run: 3\\)"):
        run_pipeline(
            build_config(
                "cpu", {**small, "world_model": {**small["world_model"], "max_epochs": 3}, "world_model_from": source}
            ),
            dataset_obj=data,
        )
    one_edge_off = np.ones(
        (car_random.observations.shape[1] + car_random.actions.shape[1], car_random.observations.shape[1]), dtype=int
    )
    one_edge_off[0, 1] = 0
    with pytest.raises(ValueError, match="another mask \\(1 of"):
        run_pipeline(
            build_config("cpu", {**small, "structure": {"mask": one_edge_off.tolist()}, "world_model_from": source}),
            dataset_obj=data,
        )
    with pytest.raises(FileNotFoundError, match="model.json"):
        run_pipeline(build_config("cpu", {**small, "world_model_from": str(tmp_path / "nowhere")}), dataset_obj=data)

    # The command line's flag sets the same field.
    from focus_rs.commands.train import config_from_argv

    config, resume = config_from_argv(["--out", str(tmp_path / "x"), "--world-model-from", source])
    assert config.world_model_from == source and not resume


def test_config_presets_and_errors(tmp_path):
    cpu = build_config("cpu")
    paper = build_config("paper")
    assert cpu.mopo.epochs < paper.mopo.epochs and paper.world_model.per_output_hidden_dim == 200
    assert preset_values("cpu")["preset"] == "cpu"
    assert cpu.structure.max_samples == paper.structure.max_samples == 2000 and cpu.structure.options == {}
    # The shipped config that reproduces the README's cpu-preset tables (reference widths, 1000 rows).
    import tomllib

    repo = Path(__file__).resolve().parents[2]
    with open(repo / "configs" / "reference-widths.toml", "rb") as handle:
        reference = build_config("cpu", tomllib.load(handle))
    assert reference.structure.max_samples == 1000 and reference.structure.options == {"kernel_width": "empirical"}
    assert reference.mopo == cpu.mopo and reference.world_model == cpu.world_model
    custom = build_config("cpu", {"mopo": {"epochs": 2}, "sac": {"hidden_sizes": [8]}})
    assert custom.mopo.epochs == 2 and custom.mopo.rollout_batch_size == cpu.mopo.rollout_batch_size
    with pytest.raises(ValueError, match="unknown mopo option"):
        build_config("cpu", {"mopo": {"epoch": 2}})
    with pytest.raises(ValueError, match="unknown train option"):
        config_from_dict({"algorithm": "focus"})
    with pytest.raises(ValueError, match="unknown sac option"):
        build_config("cpu", {"sac": {"lr": 1.0}})
    with pytest.raises(ValueError, match="algo must be one of"):
        build_config("cpu", {"algo": "cql"})
    with pytest.raises(ValueError, match="torch_threads must be a positive int"):
        build_config("cpu", {"torch_threads": 0})
    with pytest.raises(ValueError, match="preset must be one of"):
        build_config("gpu")
    with pytest.raises(ValueError, match="needs world_model_architecture 'per_output'"):
        build_config("cpu", {"algo": "focus", "world_model_architecture": "shared"})
    bad = tmp_path / "bad.toml"
    bad.write_text("[mopo\nepochs = 1")
    out = subprocess.run(
        [sys.executable, "-m", "focus_rs.cli", "train", "--config", str(bad), "--out", str(tmp_path / "x")],
        capture_output=True,
        text=True,
    )
    assert out.returncode != 0 and "not valid TOML" in out.stderr


# ---------------------------------------------------------------------------------------------
# reliability: one writer per run directory, the data a resume sees, refusals that name the field
TINY = {
    "algo": "mopo",
    "progress": False,
    "world_model": {"per_output_hidden_dim": 8, "hidden_dims": [16, 16, 16, 16], "max_epochs": 1},
    "mopo": {"epochs": 1, "steps_per_epoch": 5, "rollout_freq": 5, "rollout_batch_size": 50, "eval_episodes": 1},
    "sac": {"hidden_sizes": [16, 16]},
}


def test_a_second_writer_of_a_run_directory_fails_at_once(car_random, tmp_path):
    from focus_rs.algos.pipeline import run_pipeline
    from focus_rs.utils.locking import LockedError

    run = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from focus_rs.utils.locking import exclusive_lock\n"
            f"with exclusive_lock({str(run)!r}, 'run directory'):\n    print('held', flush=True); time.sleep(120)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        started = time.perf_counter()
        with pytest.raises(LockedError, match=f"pid {holder.pid}"):
            run_pipeline(build_config("cpu", {**TINY, "out": str(run)}), dataset_obj=car_random.select(np.arange(300)))
        assert time.perf_counter() - started < 5  # at once, before any stage
        assert not (run / "config.json").exists()
    finally:
        holder.kill()
        holder.wait()


def test_resume_refuses_changed_data_and_keeps_the_record(car_random, tmp_path):
    from focus_rs.algos.pipeline import run_pipeline

    data_path = tmp_path / "car.npz"
    save_dataset(car_random.select(np.arange(400)), data_path)
    config = build_config("cpu", {**TINY, "dataset": str(data_path), "out": str(tmp_path / "run")})
    run_pipeline(config)
    resolved = (tmp_path / "run" / "resolved.json").read_bytes()
    assert len(json.loads(resolved)["dataset_sha256"]) == 64
    save_dataset(car_random.select(np.arange(400, 800)), data_path, overwrite=True)  # same file, other transitions
    with pytest.raises(ValueError, match="has changed since the run started"):
        run_pipeline(config, resume=True)
    assert (tmp_path / "run" / "resolved.json").read_bytes() == resolved


def test_resume_refusal_names_the_field_and_a_fresh_run_does_not_overwrite(car_random, tmp_path):
    from focus_rs.algos.config import ConfigError
    from focus_rs.algos.pipeline import run_pipeline

    data = car_random.select(np.arange(300))
    config = build_config("cpu", {**TINY, "out": str(tmp_path / "run")})
    run_pipeline(config, dataset_obj=data)
    changed = build_config(
        "cpu", {**TINY, "out": str(tmp_path / "run"), "mopo": {**TINY["mopo"], "steps_per_epoch": 6}}
    )
    with pytest.raises(ConfigError, match=r"mopo\.steps_per_epoch = 5 in the run, 6 requested"):
        run_pipeline(changed, dataset_obj=data, resume=True)
    with pytest.raises(FileExistsError, match="--resume"):
        run_pipeline(config, dataset_obj=data)


def test_widths_that_do_not_fit_the_env_are_refused_before_the_model_fit(car_random, tmp_path, monkeypatch):
    from focus_rs.algos.pipeline import run_pipeline
    from focus_rs.data import TransitionDataset
    from focus_rs.world_models.ensemble import EnsembleDynamics

    part = car_random.select(np.arange(300))
    narrow = TransitionDataset(
        part.observations[:, :3],
        part.actions,
        part.rewards,
        part.next_observations[:, :3],
        part.terminals,
        part.timeouts,
        metadata=dict(part.metadata),
    )

    def no_fit(*args, **kwargs):
        raise AssertionError("the world model was fitted before the widths were checked")

    monkeypatch.setattr(EnsembleDynamics, "fit", no_fit)
    with pytest.raises(ValueError, match="observations of width 3 .* env focus_rs/CarDriving-v0 has 6"):
        run_pipeline(build_config("cpu", {**TINY, "out": str(tmp_path / "run")}), dataset_obj=narrow)


def test_a_dataset_that_names_no_env_needs_env_and_runs_with_it(tmp_path):
    from focus_rs.algos.pipeline import run_pipeline
    from focus_rs.data import TransitionDataset

    pendulum = make_dataset("Pendulum-v1", "random", size=300, seed=0)
    bare = TransitionDataset(
        pendulum.observations,
        pendulum.actions,
        pendulum.rewards,
        pendulum.next_observations,
        pendulum.terminals,
        pendulum.timeouts,
        metadata={},
    )
    path = tmp_path / "mine.npz"
    save_dataset(bare, path)
    config = build_config("cpu", {**TINY, "dataset": str(path)})
    # No env anywhere: refused before any work, naming the flag.
    with pytest.raises(ValueError, match=r"names no env.*--env"):
        run_pipeline(config)
    refused = tmp_path / "refused"
    with pytest.raises(ValueError, match=r"names no env"):
        run_pipeline(build_config("cpu", {**TINY, "dataset": str(path), "out": str(refused)}))
    assert not refused.exists()  # nothing recorded, so no run directory left behind
    # A contradicting env is refused too (the car has other widths as well).
    pendulum_path = tmp_path / "pendulum.npz"
    save_dataset(pendulum, pendulum_path)
    with pytest.raises(ValueError, match="was recorded in"):
        run_pipeline(build_config("cpu", {**TINY, "dataset": str(pendulum_path), "env": "car"}))
    result = run_pipeline(build_config("cpu", {**TINY, "dataset": str(path), "env": "Pendulum-v1"}))
    assert result.env_id == "Pendulum-v1" and np.isfinite(result.final_return_mean)
