"""`verify`: stale results rerun for their first epochs under the running code, hashes linked only
on a bit-for-bit match."""

from __future__ import annotations

import importlib.metadata
import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("torch", reason="needs torch (the `rl` extra), which scripts/test.sh installs")

from focus_rs.experiments import load_spec
from focus_rs.experiments.results import (
    EQUIVALENCES,
    NUMERIC_LIBRARIES,
    code_version,
    libraries_difference,
    library_versions,
    read_result,
    result_status,
    write_result,
)
from focus_rs.experiments.verify import compare_results, dataset_difference, verify_experiment

CELLS = ("focus__car-random-1000__s0", "mopo__car-random-1000__s0")


def _copy_results(folder, root, cells, source_hash):
    """The tiny run's results of ``cells`` under ``root``, recorded as made by code ``source_hash``."""
    (root / "tiny").mkdir(parents=True)
    for cell in cells:
        result = read_result(folder / f"{cell}.json")
        result["code_version"] = {**result["code_version"], "source_hash": source_hash}
        write_result(result, root / "tiny" / f"{cell}.json")
    return root / "tiny"


def _verify_two_epochs(spec_path, tmp_path, cells):
    """verify_experiment on ``tmp_path``'s results, reruns of 2 epochs under ``tmp_path / "runs"``:
    (groups, the lines it logged)."""
    lines: list[str] = []
    groups = verify_experiment(
        load_spec(spec_path),
        cells=cells,
        epochs=2,
        results_dir=tmp_path / "results",
        runs_dir=tmp_path / "runs",
        log=lines.append,
    )
    return groups, lines


def test_a_shortened_rerun_reproduces_the_first_epochs_and_links_the_hashes(
    tiny_run, tiny_spec_path, tmp_path, monkeypatch
):
    workdir, _, folder = tiny_run
    monkeypatch.chdir(workdir)
    results = _copy_results(folder, tmp_path / "results", CELLS, "f" * 64)
    fingerprints = {c: read_result(results / f"{c}.json")["config_fingerprint"] for c in CELLS}
    assert all(result_status(results / f"{c}.json", fingerprints[c])[0] == "stale" for c in CELLS)

    # The tiny spec trains 3 epochs; the reruns train 2, and must equal the stored first 2.
    groups, lines = _verify_two_epochs(tiny_spec_path, tmp_path, cells=2)
    assert len(groups) == 1, lines
    group = groups[0]
    assert group.scope == "policy" and sorted(group.rerun) == sorted(CELLS)
    assert group.differences == {} and group.linked, lines
    metrics = (tmp_path / "runs" / "verify" / "tiny" / CELLS[0] / "metrics.csv").read_text().strip().splitlines()
    assert len(metrics) == 1 + 2  # a header and 2 epochs: the rerun really was cut short
    links = json.loads((results / EQUIVALENCES).read_text())["links"]
    assert [link["hashes"][0] for link in links] == ["f" * 64]
    assert links[0]["epochs"] == 2 and sorted(links[0]["cells"]) == sorted(CELLS) and links[0]["host"]
    for cell in CELLS:
        status, why = result_status(results / f"{cell}.json", fingerprints[cell])
        assert status == "fresh" and "equivalent" in why
    # Nothing is left to verify.
    assert verify_experiment(load_spec(tiny_spec_path), results_dir=tmp_path / "results", log=lines.append) == []


def test_a_result_the_code_does_not_reproduce_is_not_linked(tiny_run, tiny_spec_path, tmp_path, monkeypatch):
    workdir, _, folder = tiny_run
    monkeypatch.chdir(workdir)
    results = _copy_results(folder, tmp_path / "results", CELLS[1:], "e" * 64)
    path = results / f"{CELLS[1]}.json"
    result = read_result(path)
    result["curve"][1]["return_mean"] = result["curve"][1]["return_mean"] + 1e-9  # one ulp-scale change
    result["code_version"]["libraries"] = {**result["code_version"]["libraries"], "torch": "0.0"}
    data_now = result["dataset_sha256"]
    assert len(data_now) == 64 and int(data_now, 16) >= 0
    result["dataset_sha256"] = "0" * 64  # as if the dataset had been remade since
    write_result(result, path)
    groups, lines = _verify_two_epochs(tiny_spec_path, tmp_path, cells=1)
    assert len(groups) == 1 and not groups[0].linked
    assert any("curve epoch 2: return_mean" in d for d in groups[0].differences[CELLS[1]])
    assert not (results / EQUIVALENCES).exists()
    assert result_status(path, result["config_fingerprint"])[0] == "stale"
    assert any("not linked" in line for line in lines)
    # The one library version that differs is named beside the refusal, as the likely cause.
    torch_now = library_versions()["torch"]
    assert f"  the libraries differ from the stored run's: torch 0.0 -> {torch_now}" in lines, lines
    expected = f"  the dataset differs from the stored run's: content sha256 {'0' * 12}... then, {data_now[:12]}... now"
    assert expected in lines, lines


def test_dataset_difference_names_a_remade_or_unrecorded_dataset():
    rerun = {"dataset_sha256": "a" * 64}
    assert dataset_difference({"dataset_sha256": "a" * 64}, rerun) == ""
    remade = dataset_difference({"dataset_sha256": "b" * 64}, rerun)
    assert remade == f"content sha256 {'b' * 12}... then, {'a' * 12}... now"
    assert "records no dataset hash" in dataset_difference({}, rerun)
    assert dataset_difference({}, RuntimeError("the rerun failed")) == ""


def test_the_code_version_records_the_numeric_libraries():
    versions = code_version("policy")["libraries"]
    assert set(versions) == {"python", *NUMERIC_LIBRARIES}
    assert versions["torch"] == importlib.metadata.version("torch") and versions["python"].count(".") == 2
    same = {"libraries": dict(versions)}
    assert libraries_difference(same, {"libraries": versions}) == ""
    assert libraries_difference({"libraries": {**versions, "numpy": "1.0"}}, {"libraries": versions}) == (
        f"numpy 1.0 -> {versions['numpy']}"
    )
    assert "records no library versions" in libraries_difference({}, {"libraries": versions})


def test_the_run_directory_scores_the_mask_against_both_kinds(tiny_run):
    _, _, folder = tiny_run
    result = read_result(folder / f"{CELLS[0]}.json")
    saved = json.loads((Path(result["run_dir"]) / "mask.json").read_text())
    assert saved["accuracy_vs_true_mask_by_kind"] == result["mask_accuracy"]
    assert saved["accuracy_vs_true_mask"] == result["mask_accuracy"]["exact"]


def test_compare_results_names_what_differs():
    curve = [{"epoch": 1, "steps": 10, "return_mean": 1.0, "return_std": 0.0, "normalized_mean": 5.0}]
    stored = {"kind": "policy", "mask": [[1]], "curve": curve}
    assert compare_results(stored, {"kind": "policy", "mask": [[1]], "curve": curve}, 1) == []
    assert compare_results(stored, {"mask": [[0]], "curve": curve}, 1) == ["mask"]
    assert compare_results(stored, {"mask": [[1]], "curve": []}, 1) == [
        "curve: 1 stored and 0 rerun evaluations, 1 wanted"
    ]
    structure = {"kind": "structure", "mask": [[1]], "pvalues": [[0.01]], "threshold": 0.05}
    assert compare_results(structure, {**structure, "pvalues": [[0.010000001]]}, None) == ["pvalues"]


def test_verify_validates_its_counts(tiny_spec_path):
    with pytest.raises(ValueError, match="cells must be an int >= 1"):
        verify_experiment(load_spec(tiny_spec_path), cells=0)
    with pytest.raises(ValueError, match="epochs must be an int >= 1"):
        verify_experiment(load_spec(tiny_spec_path), epochs=True)


def test_verify_command(tiny_run, tiny_spec_path, tmp_path, monkeypatch, capsys):
    from focus_rs.cli import main

    workdir, _, folder = tiny_run
    monkeypatch.chdir(workdir)
    shutil.copytree(folder, tmp_path / "results" / "tiny")
    code = main(["experiment", "verify", str(tiny_spec_path), "--results", str(tmp_path / "results")])
    assert code == 0
    assert "no stale result" in capsys.readouterr().out
    code = main(["experiment", "verify", str(tiny_spec_path), "--cells", "0"])
    assert code == 2 and "cells must be an int >= 1" in capsys.readouterr().err
