"""The generated command line: --section.field flags, presets, config files, one-line errors, python -m."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from focus_rs.algos.config import ConfigError, build_config, config_json
from focus_rs.cli import main
from focus_rs.commands.train import config_from_argv


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "focus_rs", *args], capture_output=True, text=True, cwd=cwd)


def test_every_section_field_is_a_flag(tmp_path):
    config, resume = config_from_argv(
        [
            "--out",
            str(tmp_path / "r"),
            "--mopo.epochs",
            "3",
            "--world-model.max-epochs",
            "7",
            "--world_model.hidden_dims",
            "8",
            "8",
            "--world_model.weight_decays",
            "0",
            "0",
            "0",
            "--sac.batch-size",
            "64",
            "--structure.max-samples",
            "500",
            "--structure.mask",
            "m.json",
            "--seed",
            "4",
        ]
    )
    assert not resume and config.seed == 4 and config.out == str(tmp_path / "r")
    assert config.mopo.epochs == 3 and config.mopo.steps_per_epoch == build_config("cpu").mopo.steps_per_epoch
    assert config.world_model.max_epochs == 7 and tuple(config.world_model.hidden_dims) == (8, 8)
    assert config.structure.max_samples == 500 and config.structure.mask == "m.json"
    # The sac section stays a dict of the values given (what config.json records).
    assert config.sac == {"batch_size": 64}


def test_flags_without_overrides_give_the_preset(tmp_path):
    for preset in ("cpu", "paper", "smoke"):
        config, _ = config_from_argv(["--out", "r", "--preset", preset])
        assert config_json(config) == config_json(build_config(preset, {"out": "r"}))


def test_a_runs_config_json_is_accepted_as_config(tmp_path):
    original = build_config("smoke", {"out": "old", "seed": 5, "mopo": {"epochs": 4}, "sac": {"tau": 0.01}})
    saved = tmp_path / "config.json"
    saved.write_text(json.dumps(config_json(original)))
    again, _ = config_from_argv(["--config", str(saved), "--out", "new"])
    assert {**config_json(again), "out": "old"} == config_json(original)


def test_toml_values_are_type_checked_naming_the_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[mopo]\nepochs = "3"\n')
    with pytest.raises(ConfigError, match=r"mopo\.epochs must be an int, got '3'"):
        config_from_argv(["--config", str(bad), "--out", "r"])
    typo = tmp_path / "typo.toml"
    typo.write_text("[mopo]\nepoch = 3\n")
    with pytest.raises(ConfigError, match="did you mean 'epochs'"):
        config_from_argv(["--config", str(typo), "--out", "r"])
    with pytest.raises(ConfigError, match=r"sac\.batch_size must be an int"):
        build_config("cpu", {"sac": {"batch_size": 2.5}})
    with pytest.raises(ConfigError, match="seed must be an int"):
        build_config("cpu", {"seed": True})


def test_user_mistakes_end_in_one_line_with_the_fix(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[mopo]\nepochs = "3"\n')
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["focus-rs train: error: mopo.epochs must be an int, got '3' (str)"]
    assert main(["train", "--mopo.epochs", "1"]) == 2
    assert "pass --out DIR" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "drop --resume" in capsys.readouterr().err
    assert main(["dataset", "info", str(tmp_path / "none.npz")]) == 2
    assert capsys.readouterr().err.startswith("focus-rs dataset info: error: dataset file")
    assert main(["eval", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "not found" in err
    # --debug shows the traceback of the same mistake.
    out = run_cli("--debug", "eval", str(tmp_path / "nowhere"))
    assert out.returncode == 2 and "Traceback" in out.stderr


def test_a_misspelt_flag_names_the_close_match(tmp_path):
    out = run_cli("train", "--out", str(tmp_path / "r"), "--mopo.epoch", "3")
    assert out.returncode == 2 and "--mopo.epochs" in out.stderr and not (tmp_path / "r").exists()


def test_a_mistyped_command_or_env_names_the_close_match(tmp_path, capsys):
    assert main(["trian", "--out", str(tmp_path / "r")]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "focus-rs: error: unknown command 'trian'; did you mean 'train'? commands: "
        "sac, dataset, train, eval, demo, discover, experiment, completion"
    ]
    assert main(["sac", "--env", "Pendulm-v1", "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "did you mean 'Pendulum-v1'" in err
    assert not (tmp_path / "s").exists()  # refused before it recorded anything: no stray run directory
    assert main(["dataset", "make", "--env", "carr", "--size", "10"]) == 2
    assert "did you mean 'car'" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "command, usage",
    [
        (["eval"], "focus-rs eval [-h] [OPTIONS] RUN_DIR"),
        (["dataset", "plot"], "focus-rs dataset plot [-h] ID_OR_PATH"),
    ],
)
def test_positional_arguments_are_named_in_the_usage_line(command, usage, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--help"])
    assert exit_info.value.code == 0
    assert usage in " ".join(capsys.readouterr().out.split())


def test_output_cut_short_by_its_reader_is_not_an_error():
    # The reader of stdout is gone before the help is written (as `focus-rs eval --help | head -0`).
    proc = subprocess.Popen(
        [sys.executable, "-m", "focus_rs", "dataset", "info", "--help"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=120) in (0, 141)
    assert "Broken pipe" not in err and "error" not in err, err


def test_python_dash_m_focus_rs_runs_the_cli():
    out = run_cli("--version")
    assert out.returncode == 0 and out.stdout.startswith("focus-rs ")
    helptext = run_cli("train", "--help")
    assert helptext.returncode == 0 and "--mopo.epochs" in helptext.stdout and "--resume" in helptext.stdout


def test_import_focus_rs_does_not_import_gymnasium_and_envs_registers_the_car():
    code = (
        "import sys, focus_rs; print('gymnasium' in sys.modules); "
        "import focus_rs.envs, gymnasium; env = gymnasium.make('focus_rs/CarDriving-v0'); print(env.spec.id)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "focus_rs/CarDriving-v0"]


def test_dataset_make_refuses_an_existing_id_before_building(tmp_path, monkeypatch, capsys):
    from focus_rs import data

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    monkeypatch.setattr(data, "datasets_root", lambda: tmp_path)
    data.make_dataset("car", "random", size=100, seed=0).save("focus_rs/car-random-v0")

    def no_build(*args, **kwargs):
        raise AssertionError("the dataset was built before the id was checked")

    monkeypatch.setattr(data, "make_dataset", no_build)
    assert main(["dataset", "make", "--env", "car", "--kind", "random", "--size", "100"]) == 2
    assert "pass --overwrite" in capsys.readouterr().err
    assert main(["dataset", "make", "--env", "car", "--id", "../escape-random-v0"]) == 2
    assert "'..' part" in capsys.readouterr().err


def test_sac_into_an_existing_run_without_resume_refuses(tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "sac",
        "--env",
        "car",
        "--steps",
        "40",
        "--seed",
        "1",
        "--out",
        str(out),
        "--eval-every",
        "40",
        "--eval-episodes",
        "1",
        "--start-steps",
        "20",
        "--update-after",
        "20",
        "--sac.hidden-sizes",
        "16",
        "16",
        "--no-progress",
    ]
    assert main(args) == 0
    before = (out / "checkpoint.pt").read_bytes()
    capsys.readouterr()
    assert main([*args[:4], "80", *args[5:]]) == 2
    err = capsys.readouterr().err
    assert "already holds a SAC run" in err and "--resume" in err
    assert (out / "checkpoint.pt").read_bytes() == before
    assert (out / "run.log").is_file()


def test_progress_off_a_terminal_is_a_log_line_now_and_then(caplog):
    import logging

    from focus_rs.utils.logs import LoggedProgress, progress_bar

    bar = progress_bar(1000, "steps", interval_s=3600.0)
    assert isinstance(bar, LoggedProgress)  # pytest's stderr is not a terminal
    with caplog.at_level(logging.INFO, logger="focus_rs"):
        for _ in range(1000):
            bar.update(1)
        bar.set_postfix(ret="1.0")
        bar.close()
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["steps: 1000/1000 step (100%), ret=1.0"]
    assert not any("\r" in line for line in lines)
