"""`focus-rs experiment run | report | verify`: flags generated from one config dataclass per action,
every documented command line still valid, bad values refused naming the flag before any work."""

from __future__ import annotations

import dataclasses
import inspect
import re
import shlex
import typing
from pathlib import Path

import pytest

from focus_rs.cli import UsageError, main, parse_generated
from focus_rs.commands.experiment import (
    ACTIONS,
    COMMAND,
    ExperimentReportConfig,
    ExperimentRunConfig,
    ExperimentVerifyConfig,
    report_command,
    run_command,
    verify_command,
)

REPO = Path(__file__).resolve().parents[2]
TINY_SPEC = REPO / "experiments" / "tiny.toml"
POSITIONAL_METAVARS = {"spec": "SPEC.toml", "results_dir": "RESULTS_DIR"}


def _help_text(action: str, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main(["experiment", action, "--help"])
    assert exit_info.value.code == 0
    # tyro draws boxes and wraps lines: compare the words only.
    return " ".join(capsys.readouterr().out.replace("│", " ").split())


def _documented_help(cls: type) -> dict[str, str]:
    """Each field's help as the class docstring's Attributes section words it (one line per field)."""
    doc = inspect.cleandoc(cls.__doc__ or "")
    return dict(re.findall(r"^ {4}(\w+): (.+)$", doc, flags=re.MULTILINE))


@pytest.mark.parametrize("action", list(ACTIONS))
def test_help_lists_every_field_with_its_help_and_default(action, capsys):
    text = _help_text(action, capsys)
    cls = ACTIONS[action]
    described = _documented_help(cls)
    assert set(described) == {f.name for f in dataclasses.fields(cls)}, "every field has a line in Attributes"
    for field in dataclasses.fields(cls):
        flag = POSITIONAL_METAVARS.get(field.name, f"--{field.name.replace('_', '-')}")
        assert flag in text, (action, flag)
        assert " ".join(described[field.name].split()[:4]) in text, (action, field.name)
        if field.default is not dataclasses.MISSING:
            assert f"(default: {field.default})" in text, (action, field.name)


def test_every_flag_keeps_its_spelling():
    run = parse_generated(
        COMMAND,
        "run s.toml --workers 3 --backend ray --address h:1 --only-stale --results R --runs U".split(),
    )
    assert run == ExperimentRunConfig("s.toml", 3, "ray", "h:1", True, "R", "U")
    verify = parse_generated(COMMAND, "verify s.toml --cells 4 --epochs 5 --workers 2 --results R --runs U".split())
    assert verify == ExperimentVerifyConfig("s.toml", 4, 5, 2, "R", "U")
    report = parse_generated(COMMAND, "report results/t --out o --reps 100 --seed 7".split())
    assert report == ExperimentReportConfig("results/t", "o", 100, 7)


def test_the_defaults_are_the_library_defaults():
    from focus_rs.experiments import run_experiment, verify_experiment, write_report
    from focus_rs.experiments.runner import BACKENDS, DEFAULT_RESULTS, DEFAULT_RUNS

    assert typing.get_args(typing.get_type_hints(ExperimentRunConfig)["backend"]) == BACKENDS
    for cls in (ExperimentRunConfig, ExperimentVerifyConfig):
        assert Path(cls.results) == DEFAULT_RESULTS and Path(cls.runs) == DEFAULT_RUNS
    for cls, function in (
        (ExperimentRunConfig, run_experiment),
        (ExperimentVerifyConfig, verify_experiment),
        (ExperimentReportConfig, write_report),
    ):
        for name, parameter in inspect.signature(function).parameters.items():
            if name in cls.__dataclass_fields__ and parameter.default is not inspect.Parameter.empty:
                assert getattr(cls, name) == parameter.default, (cls.__name__, name)


# Where the project writes `focus-rs experiment ...` for a reader to copy (the package: in messages).
DOCUMENTED = [
    "README.md",
    "docs/*.md",
    "experiments/*.md",
    "experiments/*.toml",
    "scripts/**/*.sh",
    "python/focus_rs/**/*.py",
]
COMMAND_LINE = re.compile(r"focus-rs experiment (run|report|verify)((?:[ \t]+[^\s`'\"#|]+)*)")
# Counts the prose writes as letters (`--cells K --epochs E`).
PLACEHOLDERS = {"K": "2", "E": "2", "N": "2"}


def documented_command_lines() -> list[tuple[str, list[str]]]:
    found = []
    for pattern in DOCUMENTED:
        for path in sorted(REPO.glob(pattern)):
            for match in COMMAND_LINE.finditer(path.read_text()):
                argv = [match.group(1)] + [PLACEHOLDERS.get(a, a) for a in shlex.split(match.group(2))]
                if len(argv) == 1:
                    continue  # the action named in prose ("`focus-rs experiment report` gives ..."), no line to run
                found.append((f"{path.relative_to(REPO)}: {match.group(0).strip()}", argv))
    return found


def test_every_documented_command_line_parses_and_passes_the_checks():
    lines = documented_command_lines()
    assert len(lines) >= 15 and {argv[0] for _, argv in lines} == set(ACTIONS), lines
    for where, argv in lines:
        config = parse_generated(COMMAND, argv)
        assert isinstance(config, ACTIONS[argv[0]]), where
        config.check()


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", str(TINY_SPEC), "--workers", "0"], "run: error: --workers must be an int >= 1, got 0"),
        (["run", str(TINY_SPEC), "--address", "h:6379"], "run: error: --address applies to --backend ray only"),
        (["verify", str(TINY_SPEC), "--epochs", "0"], "verify: error: --epochs must be an int >= 1, got 0"),
        (["verify", str(TINY_SPEC), "--workers", "-1"], "verify: error: --workers must be an int >= 1, got -1"),
        (["report", ".", "--reps", "5"], "report: error: --reps must be an int >= 10, got 5"),
    ],
)
def test_a_bad_value_is_one_line_naming_the_flag_before_any_work(argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["experiment", *argv]) == 2
    assert _one_error_line(capsys).startswith(f"focus-rs experiment {message}")
    assert list(tmp_path.iterdir()) == []  # no dataset built, no run directory, no report


def test_a_bad_choice_or_type_names_the_flag(capsys):
    for argv, words in (
        (["run", "s.toml", "--backend", "slurm"], ("--backend", "slurm")),
        (["verify", "s.toml", "--cells", "two"], ("--cells", "two")),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main(["experiment", *argv])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert all(word in err for word in words), err


def test_a_missing_spec_is_one_line_naming_the_file(tmp_path, capsys):
    spec = tmp_path / "absent.toml"
    assert main(["experiment", "run", str(spec)]) == 2
    assert _one_error_line(capsys) == f"focus-rs experiment run: error: experiment spec {spec} not found"


def test_the_python_entry_points_check_the_config_first(tmp_path):
    with pytest.raises(UsageError, match=r"--workers must be an int >= 1, got True"):
        run_command(ExperimentRunConfig(spec=str(tmp_path / "absent.toml"), workers=True))
    with pytest.raises(UsageError, match=r"--backend must be local or ray, got 'slurm'"):
        run_command(ExperimentRunConfig(spec=str(tmp_path / "absent.toml"), backend="slurm"))  # type: ignore[arg-type]
    with pytest.raises(UsageError, match=r"--cells must be an int >= 1, got 0"):
        verify_command(ExperimentVerifyConfig(spec=str(tmp_path / "absent.toml"), cells=0))
    with pytest.raises(UsageError, match=r"--reps must be an int >= 10, got 2\.5"):
        report_command(ExperimentReportConfig(results_dir=str(tmp_path), reps=2.5))  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []
