"""`focus-rs demo` end to end on a small budget (its own flags, no special mode), in a subprocess: the
files it writes, the mask table and accuracy it prints against the structure it saved, and the
summary against the two run directories. The demo's defaults differ only in size."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from focus_rs import CausalStructure
from focus_rs.envs import true_mask

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
# Measured at load 14 on 2 cores: 20 s of CPU, 2.5 min wall; the structure step is most of it.
SMALL = [
    "--dataset-size", "1500", "--structure-samples", "200", "--per-output-hidden-dim", "8",
    "--model-max-epochs", "2", "--epochs", "1", "--steps-per-epoch", "30", "--rollout-batch-size", "50",
    "--eval-episodes", "2", "--no-progress",
]  # fmt: skip
NAMES = ["d", "v", "v_x", "v_y", "p_x", "p_y", "a"]


def demo(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "focus_rs.cli", "demo", *args], env=ENV, capture_output=True, text=True, timeout=900
    )


def printed_masks(stdout: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(learned, true, marked-as-different) from the side-by-side table the demo prints."""
    learned, truth, marked = [], [], []
    for name in NAMES:
        line = next(row for row in stdout.splitlines() if row.split()[:1] == [name])
        cells = line.split()[1:]
        assert len(cells) == 12, line
        learned.append([c == "1" for c in cells[:6]])
        truth.append([c.rstrip("!") == "1" for c in cells[6:]])
        marked.append([c.endswith("!") for c in cells[6:]])
    return np.array(learned), np.array(truth), np.array(marked)


@pytest.fixture(scope="module")
def small_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "focus-demo"
    done = demo("--out", str(out), *SMALL)
    assert done.returncode == 0, done.stderr[-3000:]
    return out, done.stdout


def test_demo_writes_its_files(small_demo):
    out, _ = small_demo
    for name in ("structure.json", "structure.png", "learning_curves.png", "summary.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for algo in ("focus", "mopo"):
        for name in ("result.json", "mask.json", "policy.pt", "metrics.csv", "world_model/weights.pt"):
            assert (out / algo / name).is_file(), f"{algo}/{name}"
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png


def test_printed_mask_and_accuracy_are_those_of_the_saved_structure(small_demo):
    out, stdout = small_demo
    structure = CausalStructure.load(out / "structure.json")
    mask = np.asarray(structure.mask, dtype=bool)
    truth = np.asarray(true_mask("car"), dtype=bool)
    learned, printed_truth, marked = printed_masks(stdout)
    assert np.array_equal(learned, mask)
    assert np.array_equal(printed_truth, truth)
    assert np.array_equal(marked, mask != truth)
    accuracy = float(np.mean(mask == truth))
    line = re.search(r"structure accuracy ([\d.]+)% \((\d+) edges learned, (\d+) true\)", stdout)
    assert line is not None, stdout
    assert float(line.group(1)) == round(100 * accuracy, 1)
    assert (int(line.group(2)), int(line.group(3))) == (int(mask.sum()), int(truth.sum()))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["structure_accuracy"] == pytest.approx(accuracy, abs=1e-12)
    assert np.array_equal(np.array(summary["learned_mask"], dtype=bool), mask)
    # A structure worth the name on the car: well above an empty mask's 2/3.
    assert accuracy > 0.75, accuracy


def test_summary_and_table_match_the_two_runs(small_demo):
    out, stdout = small_demo
    summary = json.loads((out / "summary.json").read_text())
    structure_mask = np.asarray(CausalStructure.load(out / "structure.json").mask, dtype=bool)
    for algo, label in (("focus", "FOCUS"), ("mopo", "MOPO")):
        result = json.loads((out / algo / "result.json").read_text())
        assert result["algo"] == algo
        assert summary[f"{algo}_final_return_mean"] == result["final_return_mean"]
        assert summary[f"{algo}_final_return_std"] == result["final_return_std"]
        assert summary[f"{algo}_final_normalized_mean"] == result["final_normalized_mean"]
        row = re.search(rf"^{label}\s+(-?[\d.]+) \+- ([\d.]+)\s+(-?[\d.]+)$", stdout, re.MULTILINE)
        assert row is not None, stdout
        assert float(row.group(1)) == round(result["final_return_mean"], 1)
        assert float(row.group(3)) == round(result["final_normalized_mean"], 1)
        used = np.array(json.loads((out / algo / "mask.json").read_text())["mask"], dtype=bool)
        # FOCUS trains on the discovered mask, MOPO on the all-ones mask.
        assert np.array_equal(used, structure_mask if algo == "focus" else np.ones_like(structure_mask))
    assert summary["config"]["epochs"] == 1 and summary["config"]["dataset_size"] == 1500


def test_bad_demo_arguments_fail_at_once_naming_the_flag(tmp_path):
    out = tmp_path / "never"
    zero = demo("--out", str(out), "--epochs", "0")
    assert zero.returncode == 2 and "epochs must be >= 1, got 0" in zero.stderr, zero.stderr
    typo = demo("--out", str(out), "--epoch", "2")
    assert typo.returncode == 2 and "--epoch" in typo.stderr and "--epochs" in typo.stderr, typo.stderr
    assert not out.exists()  # refused before any work
    helped = demo("--help")
    assert helped.returncode == 0
    for flag in ("--dataset-size", "--structure-samples", "--epochs", "--steps-per-epoch", "--out"):
        assert flag in helped.stdout, flag
