"""Epoch scalars: TensorBoard and Weights & Biases receive the same values; W&B is optional and said so."""

import sys
import types

import numpy as np
import pytest

import focus_rs
from focus_rs.algos.config import ConfigError, build_config, config_differences, config_json
from focus_rs.cli import main
from focus_rs.data import make_dataset
from focus_rs.utils.logs import LoggingSettings, ScalarLogs, epoch_scalars


class StandInRun:
    def __init__(self, init_kwargs):
        self.init_kwargs = init_kwargs
        self.logged: list[tuple[int, dict[str, float]]] = []
        self.finished = False

    def log(self, values, step=None):
        assert not self.finished, "logged after finish()"
        self.logged.append((step, dict(values)))

    def finish(self):
        self.finished = True


def stand_in_wandb() -> types.ModuleType:
    """A module named wandb that records what a run logs instead of sending it anywhere."""
    module = types.ModuleType("wandb")
    module.runs = []

    def init(**kwargs):
        run = StandInRun(kwargs)
        module.runs.append(run)
        return run

    module.init = init
    return module


def tensorboard_scalars(folder) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder))
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def test_a_run_logs_to_wandb_the_scalars_it_logs_to_tensorboard(tmp_path, monkeypatch):
    pytest.importorskip("tensorboard", reason="needs tensorboard (the `rl` extra), which scripts/test.sh installs")
    wandb = stand_in_wandb()
    monkeypatch.setitem(sys.modules, "wandb", wandb)
    ds = make_dataset("car", "random", size=400, seed=0)
    out = tmp_path / "run"
    result = focus_rs.train(
        algo="mopo",
        dataset=ds,
        seed=0,
        out=str(out),
        progress=False,
        world_model={"max_gradient_steps": 5},
        mopo={"epochs": 2, "steps_per_epoch": 20, "rollout_freq": 20, "rollout_batch_size": 100, "eval_episodes": 1},
        logging={"wandb": True, "wandb_project": "focus-test", "wandb_mode": "offline"},
    )
    (run,) = wandb.runs
    assert run.finished
    assert run.init_kwargs["project"] == "focus-test" and run.init_kwargs["mode"] == "offline"
    assert run.init_kwargs["dir"] == str(out) and run.init_kwargs["name"] == "run"
    assert run.init_kwargs["config"]["mopo"]["epochs"] == 2 and run.init_kwargs["config"]["algo"] == "mopo"
    # One W&B step per epoch, at the SAC step count, with every metrics.csv column but the steps.
    assert [step for step, _ in run.logged] == [int(row["steps"]) for row in result.metrics]
    for (_, values), row in zip(run.logged, result.metrics, strict=True):
        assert values == {k: float(v) for k, v in row.items() if k != "steps"}
        assert {"eval_return_mean", "eval_normalized_mean", "epoch", "wall_s"} <= set(values)
    # TensorBoard got the same scalars at the same steps (events store float32).
    events = tensorboard_scalars(out / "tensorboard")
    wandb_series: dict[str, list[tuple[int, float]]] = {}
    for step, values in run.logged:
        for key, value in values.items():
            wandb_series.setdefault(key, []).append((step, value))
    assert set(events) == set(wandb_series)
    for key, series in wandb_series.items():
        assert [s for s, _ in events[key]] == [s for s, _ in series]
        np.testing.assert_allclose([v for _, v in events[key]], [v for _, v in series], rtol=1e-6, err_msg=key)


def test_non_finite_values_and_the_step_count_are_not_scalars():
    assert epoch_scalars({"steps": 40, "epoch": 2, "loss": float("nan"), "ret": 1.5}) == {"epoch": 2.0, "ret": 1.5}


def test_tensorboard_off_and_no_run_dir_log_nowhere(tmp_path):
    assert ScalarLogs.for_run(LoggingSettings(tensorboard=False), tmp_path).logs == []
    assert ScalarLogs.for_run(LoggingSettings(), None).logs == []
    assert not (tmp_path / "tensorboard").exists()


def test_without_wandb_installed_the_error_names_the_extra_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` raises ImportError
    with pytest.raises(ConfigError, match=r"pip install 'focus-rs\[wandb\]'"):
        build_config("smoke", {"logging": {"wandb": True}})
    with pytest.raises(ConfigError, match="logging.wandb must be true or false"):
        build_config("smoke", {"logging": {"wandb": "yes"}})
    assert main(["train", "--out", str(tmp_path / "r"), "--preset", "smoke", "--logging.wandb"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "focus-rs[wandb]" in err and "--logging.wandb" in err
    assert not (tmp_path / "r").exists()
    # Off (the default), nothing needs the package.
    assert build_config("smoke").logging == LoggingSettings()


def test_where_a_run_logs_may_change_on_resume():
    saved = config_json(build_config("smoke", {"out": "r"}))
    wanted = config_json(build_config("smoke", {"out": "r", "logging": {"tensorboard": False}}))
    assert config_differences(saved, wanted) == []
    other = config_json(build_config("smoke", {"out": "r", "mopo": {"epochs": 9}}))
    assert config_differences(saved, other) == ["mopo.epochs"]


def test_where_a_run_logs_leaves_an_experiment_cells_fingerprint_alone():
    from focus_rs.experiments import parse_spec
    from focus_rs.experiments.cells import Cell, DatasetInfo, cell_plan, fingerprint

    car = DatasetInfo(env_id="focus_rs/CarDriving-v0", kind="random")

    def cell_fingerprint(overrides):
        values = {"name": "t", "datasets": ["focus_rs/car-random-v0"], "methods": ["focus"], "seeds": [0]}
        spec = parse_spec({**values, "overrides": overrides})
        return fingerprint(cell_plan(spec, Cell("t", "policy", "focus", spec.datasets[0], 0), car))

    plain = cell_fingerprint({})
    assert cell_fingerprint({"logging": {"tensorboard": False, "wandb_project": "other"}}) == plain
    assert cell_fingerprint({"mopo": {"epochs": 3}}) != plain
