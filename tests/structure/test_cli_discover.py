"""`focus-rs discover DATA.npz` end to end on a small file."""

import subprocess
import sys

import numpy as np
import pytest

from focus_rs import CausalStructure, DiscoverOptions
from focus_rs.cli import main, parse_generated
from focus_rs.commands.discover import COMMAND, DiscoverConfig, discover


def write_npz(path, n=300, seed=0, with_actions=True):
    rng = np.random.default_rng(seed)
    observations = rng.normal(size=(n, 2))
    actions = rng.uniform(-1, 1, size=(n, 1))
    next_observations = np.column_stack(
        [observations[:, 0] + 0.8 * np.tanh(2 * actions[:, 0]), 0.9 * observations[:, 1] + np.sin(observations[:, 0])]
    ) + 0.1 * rng.normal(size=(n, 2))
    arrays = {"observations": observations, "next_observations": next_observations}
    if with_actions:
        arrays["actions"] = actions
    np.savez(path, **arrays)
    return path


def test_discover_prints_the_matrix_and_writes_json_and_plot(tmp_path, capsys):
    data = write_npz(tmp_path / "data.npz")
    out, plot = tmp_path / "structure.json", tmp_path / "structure.png"
    code = main(
        [
            "discover",
            str(data),
            "--out",
            str(out),
            "--plot",
            str(plot),
            "--names",
            "x,v,throttle",
            "--kernel-width",
            "empirical",
            "--threshold",
            "fdr",
            "0.1",
            "--no-progress",
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    lines = printed.splitlines()
    header = next(line for line in lines if "x'" in line)
    assert header.split() == ["x'", "v'"]
    rows = {line.split()[0]: line for line in lines if line.split() and line.split()[0] in {"x", "v", "throttle"}}
    assert set(rows) == {"x", "v", "throttle"}
    assert rows["throttle"].split()[1].endswith("*")  # throttle -> x' found
    structure = CausalStructure.load(out)
    assert structure.input_names == ["x", "v", "throttle"]
    assert structure.options["threshold"] == "fdr(q=0.1)"
    assert structure.mask[2, 0] and structure.mask[0, 1]
    assert plot.read_bytes()[:4] == b"\x89PNG"


def test_discover_without_actions_and_with_repeats(tmp_path, capsys):
    data = write_npz(tmp_path / "data.npz", n=400, with_actions=False)
    options = DiscoverOptions(max_samples=150, repeats=3, kernel_width="empirical")
    config = DiscoverConfig(data=str(data), options=options, progress=False)
    structure = discover(config)
    assert structure.shape == (2, 2) and structure.sweeps == 3


def test_console_script_with_progress_bar(tmp_path):
    data = write_npz(tmp_path / "data.npz", n=150)
    completed = subprocess.run(
        [sys.executable, "-m", "focus_rs.cli", "discover", str(data), "--kernel-width", "empirical"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert completed.returncode == 0, completed.stderr
    assert "s0'" in completed.stdout and "a0" in completed.stdout
    assert "6/6" in completed.stderr  # tqdm bar on stderr: 3 inputs x 2 targets


def test_bad_files_exit_with_a_message(tmp_path, capsys):
    np.savez(tmp_path / "partial.npz", observations=np.zeros((20, 2)))
    assert main(["discover", str(tmp_path / "partial.npz"), "--no-progress"]) == 2
    assert "missing array(s) next_observations" in capsys.readouterr().err
    assert main(["discover", str(tmp_path / "absent.npz"), "--no-progress"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["discover", str(tmp_path / "data.npz"), "--max-samples", "2", "--no-progress"]) == 2
    assert "max_samples must be >= " in capsys.readouterr().err


def test_a_value_outside_the_choices_is_refused_by_the_parser(tmp_path, capsys):
    # tyro checks the options' Literal choices while parsing: usage error, exit code 2.
    bad = write_npz(tmp_path / "data.npz")
    with pytest.raises(SystemExit) as exited:
        main(["discover", str(bad), "--threshold", "bonferroni", "--no-progress"])
    assert exited.value.code == 2
    assert "--threshold" in capsys.readouterr().err


@pytest.mark.parametrize(
    "words, parsed",
    [
        (["auto"], "auto"),
        (["0.05"], 0.05),
        (["fdr", "0.2"], ("fdr", 0.2)),
        (["alpha", "0.001"], ("alpha", 0.001)),
    ],
)
def test_threshold_flag_spellings(words, parsed):
    config = parse_generated(COMMAND, ["data.npz", "--threshold", *words])
    assert config.options.threshold == parsed


def test_every_option_is_a_flag_with_its_default():
    config = parse_generated(COMMAND, ["data.npz"])
    assert config.options == DiscoverOptions() and config.progress and config.data == "data.npz"
    given = parse_generated(
        COMMAND,
        ["data.npz", "--test", "fisherz", "--rule", "all", "--target", "delta", "--kernel-width", "2.5"]
        + ["--max-samples", "300", "--repeats", "2", "--seed", "7", "--n-jobs", "1", "--subtract-own-state", "True"]
        + ["--large-n", "subsample", "--block-size", "200", "--backend", "ray", "--names", "x,v,throttle"],
    )
    assert given.options == DiscoverOptions(
        test="fisherz",
        rule="all",
        target="delta",
        kernel_width=2.5,
        max_samples=300,
        repeats=2,
        seed=7,
        n_jobs=1,
        subtract_own_state=True,
        large_n="subsample",
        block_size=200,
        backend="ray",
    )
    assert given.variable_names() == ["x", "v", "throttle"]


@pytest.mark.parametrize("kind", ["hdf5", "minari-id"])
def test_discover_reads_every_dataset_format_and_names_the_env_variables(tmp_path, monkeypatch, capsys, kind):
    pytest.importorskip("h5py", reason="needs h5py (the `rl` extra), which scripts/test.sh installs")
    pytest.importorskip("minari", reason="needs minari (the `rl` extra), which scripts/test.sh installs")
    from focus_rs.data import make_dataset

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ds = make_dataset("car", "random", size=400, seed=0)
    target = str(tmp_path / "car.hdf5") if kind == "hdf5" else "tests/car-random-v0"
    ds.save(target)
    code = main(["discover", target, "--kernel-width", "empirical", "--no-progress", "--max-samples", "400"])
    assert code == 0
    printed = capsys.readouterr().out
    assert printed.startswith("400 transitions")
    # The car's own variable names label the rows and the primed columns.
    assert "p_x'" in printed and any(line.startswith("a ") for line in printed.splitlines())


def test_discover_names_a_mistyped_dataset_id(tmp_path, monkeypatch, capsys):
    pytest.importorskip("minari", reason="needs minari (the `rl` extra), which scripts/test.sh installs")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    assert main(["discover", "focus_rs/car-randm-v0", "--no-progress"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("focus-rs discover: error:") and "car-randm-v0" in error and len(error.splitlines()) == 1
