"""`experiment report`: tables with rliable's IQM and probability of improvement, flags, figures."""

from __future__ import annotations

import csv

import numpy as np
import pytest

pytest.importorskip("rliable", reason="needs rliable (the `experiments` extra), which scripts/test.sh installs")

from focus_rs.experiments.code_hash import scope_for
from focus_rs.experiments.report import (
    THRESHOLD_RULES,
    iqm_interval,
    probability_of_improvement,
    write_report,
)
from focus_rs.experiments.results import RESULT_FORMAT, code_version, write_result

REFERENCES = (-250.0, 120.0)


def policy_result(dataset, method, seed, scores, kind="random", source_hash=None, settings="s", model_error=None):
    """A result file as the runner writes it, with the normalised curve ``scores``."""
    low, high = REFERENCES
    curve = [
        {
            "epoch": i + 1,
            "steps": 1000 * (i + 1),
            "normalized_mean": s,
            "normalized_std": 1.0,
            "return_mean": low + s / 100 * (high - low),
            "return_std": 1.0,
        }
        for i, s in enumerate(scores)
    ]
    final = {k: curve[-1][k] for k in ("return_mean", "return_std", "normalized_mean", "normalized_std")}
    result = {
        "format": RESULT_FORMAT,
        "experiment": "synthetic",
        "cell": f"{method}__{dataset}__s{seed}",
        "kind": "policy",
        "method": method,
        "dataset": dataset,
        "dataset_source": f"focus_rs/{dataset}",
        "env_id": "focus_rs/CarDriving-v0",
        "dataset_kind": kind,
        "seed": seed,
        "config_fingerprint": f"{settings}{method}{dataset}{seed}",
        "settings_fingerprint": f"{settings}{method}{dataset}",
        "code_version": {
            **code_version(scope_for("policy", method)),
            **({} if source_hash is None else {"source_hash": source_hash}),
        },
        "final": final,
        "curve": curve,
        "mask": [[1] * 6] * 7,
        "mask_edges": 42,
        "mask_accuracy": {"exact": 0.9, "effective": 0.9},
        "rollout_horizon": 5,
        "penalty_coef": 1.0,
        "references": list(REFERENCES),
        "seconds": 1.0,
        "host": "h",
        "worker_pid": 1,
        "finished_at": "t",
        "run_dir": "r",
    }
    if model_error is not None:
        result["model_error"] = {
            "focus_rs/car-random-v0": {
                "rows": 10,
                "next_state_mse": model_error,
                "reward_mse": 1.0,
                "mean_penalty": 0.1,
            }
        }
    return result


@pytest.fixture
def synthetic(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "results" / "synthetic"
    finals = {}
    for dataset, shift in (("car-random-v0", 0.0), ("car-medium-v0", 20.0)):
        for method, offset in (("focus", 15.0), ("mopo", 0.0), ("lncm", 5.0)):
            seeds = range(100, 105) if method != "lncm" else range(100, 103)
            for seed in seeds:
                scores = list(np.round(rng.normal(50 + shift + offset, 10, size=4), 3))
                finals.setdefault((dataset, method), []).append(scores[-1])
                write_result(
                    policy_result(dataset, method, seed, scores), folder / f"{method}__{dataset}__s{seed}.json"
                )
    return folder, finals


def test_policy_table_statistics_are_rliable_s(synthetic, tmp_path):
    from rliable import metrics
    from scipy.stats import trim_mean

    folder, finals = synthetic
    files = write_report(folder, tmp_path / "out", reps=500, seed=0)
    rows = {(r["dataset"], r["method"]): r for r in csv.DictReader((tmp_path / "out" / "synthetic.csv").open())}
    assert set(rows) == set(finals)
    for key, values in finals.items():
        row = rows[key]
        values = np.array(values)
        assert float(row["normalized_mean"]) == pytest.approx(values.mean())
        assert float(row["normalized_std"]) == pytest.approx(values.std(ddof=1))
        assert float(row["iqm"]) == pytest.approx(trim_mean(values, 0.25))
        assert float(row["iqm_low"]) <= float(row["iqm"]) <= float(row["iqm_high"])
        if key[1] != "mopo":
            base = np.array(finals[(key[0], "mopo")])
            assert float(row["poi_vs_mopo"]) == pytest.approx(
                metrics.probability_of_improvement(values[:, None], base[:, None])
            )
            assert float(row["poi_low"]) <= float(row["poi_vs_mopo"]) <= float(row["poi_high"])
        else:
            assert row["poi_vs_mopo"] == ""
    markdown = files.markdown[0].read_text()
    assert "| car-random-v0 | focus | 5 (100 101 102 103 104) |" in markdown
    assert "All datasets" in markdown  # focus and mopo have 5 seeds on both datasets: an aggregate
    assert not files.flags
    names = sorted(p.name for p in files.figures)
    assert names == ["curves_car-medium-v0.png", "curves_car-random-v0.png"]
    assert all(p.stat().st_size > 5000 for p in files.figures)


def test_intervals_are_reproducible_and_cover_a_clear_difference():
    rng = np.random.default_rng(1)
    x, y = rng.normal(80, 5, size=(10, 2)), rng.normal(20, 5, size=(10, 2))
    assert iqm_interval(x, 300, 7) == iqm_interval(x, 300, 7)
    assert iqm_interval(x, 300, 7) != iqm_interval(x, 300, 8)
    point, low, high = probability_of_improvement(x, y, 300, 0)
    assert point == 1.0 and low == pytest.approx(1.0)  # X beats Y on every pair of runs
    point, low, high = iqm_interval(rng.normal(0, 1, size=(400, 1)), 300, 0)
    assert low < 0.0 < high and high - low < 0.4
    with pytest.raises(ValueError, match="same tasks"):
        probability_of_improvement(x, y[:, :1], 100, 0)


def test_mixed_code_versions_and_settings_are_flagged(synthetic, tmp_path):
    folder, _ = synthetic
    odd = policy_result("car-random-v0", "focus", 100, [1.0, 2.0], source_hash="0" * 64)
    write_result(odd, folder / "focus__car-random-v0__s100.json")
    other = policy_result("car-medium-v0", "mopo", 101, [1.0, 2.0], settings="other")
    write_result(other, folder / "mopo__car-medium-v0__s101.json")
    files = write_report(folder, tmp_path / "out", reps=100)
    text = "\n".join(files.flags)
    assert "car-random-v0 / focus: mixed code versions; code differs from this checkout" in text
    assert "car-medium-v0 / mopo: mixed settings" in text
    assert "car-random-v0 / mopo" not in text
    assert "--only-stale" in files.markdown[0].read_text()


def test_results_on_other_data_or_libraries_are_flagged(synthetic, tmp_path):
    folder, _ = synthetic
    for seed, sha in ((100, "a" * 64), (101, "b" * 64)):
        result = policy_result("car-random-v0", "focus", seed, [1.0, 2.0])
        write_result({**result, "dataset_sha256": sha}, folder / f"focus__car-random-v0__s{seed}.json")
    result = policy_result("car-medium-v0", "mopo", 100, [1.0, 2.0])
    libraries = {**result["code_version"]["libraries"], "torch": "0.0"}
    write_result(
        {**result, "code_version": {**result["code_version"], "libraries": libraries}},
        folder / "mopo__car-medium-v0__s100.json",
    )
    # One recorded dataset hash beside unrecorded ones is not a mix.
    result = policy_result("car-random-v0", "mopo", 100, [1.0, 2.0])
    write_result({**result, "dataset_sha256": "c" * 64}, folder / "mopo__car-random-v0__s100.json")
    text = "\n".join(write_report(folder, tmp_path / "out", reps=100).flags)
    assert "car-random-v0 / focus: mixed datasets" in text
    assert "car-medium-v0 / mopo: mixed libraries" in text
    assert "car-random-v0 / mopo" not in text


def test_generalisation_figure_over_mixed_ratios(tmp_path):
    folder = tmp_path / "generalisation"
    for x in (0, 25, 50, 100):
        for method in ("focus", "mopo"):
            for seed in (100, 101):
                result = policy_result(
                    f"car-mixed-{x}-v0",
                    method,
                    seed,
                    [40.0 + x / 5 + seed - 100],
                    kind=f"mixed-{x}",
                    model_error=0.01 + x / 1e4,
                )
                write_result(result, folder / f"{result['cell']}.json")
    files = write_report(folder, reps=100)
    assert (folder / "report" / "generalisation.png") in files.figures
    assert (folder / "report" / "generalisation.png").stat().st_size > 5000


def structure_result(method, size, seed, mask, accuracy):
    return {
        "format": RESULT_FORMAT,
        "experiment": "t1",
        "cell": f"{method}__car-random-v0__n{size}__s{seed}",
        "kind": "structure",
        "method": method,
        "dataset": "car-random-v0",
        "dataset_source": "focus_rs/car-random-v0",
        "env_id": "focus_rs/CarDriving-v0",
        "dataset_kind": "random",
        "seed": seed,
        "size": size,
        "config_fingerprint": f"{method}{size}{seed}",
        "settings_fingerprint": f"{method}{size}",
        "code_version": code_version(scope_for("structure", method)),
        "mask": mask,
        "mask_edges": 14,
        "mask_accuracy": {"exact": accuracy, "effective": accuracy},
        "seconds": 2.0,
        "host": "h",
        "worker_pid": 1,
        "finished_at": "t",
        "run_dir": "r",
    }


def test_table1_accuracy_against_n(tmp_path):
    folder = tmp_path / "t1"
    for seed in range(3):
        for size in (250, 1000):
            # FOCUS: the same mask on every seed at n = 1000 (efficient there); LNCM varies.
            focus_mask = [[1, 0]] if size == 1000 else [[seed % 2, 0]]
            write_result(
                structure_result("focus", size, seed, focus_mask, 0.99 if size == 1000 else 0.9 + seed / 100),
                folder / f"focus__n{size}__s{seed}.json",
            )
            write_result(
                structure_result("lncm", size, seed, [[seed, 1]], 0.8 + seed / 50),
                folder / f"lncm__n{size}__s{seed}.json",
            )
    files = write_report(folder, reps=100)
    text = files.markdown[0].read_text()
    assert "| focus | 0.910 +- 0.008 (3) | 0.990 +- 0.000 (3) | 0.0000 | 1000 |" in text
    assert "| lncm | 0.820 +- 0.016 (3) | 0.820 +- 0.016 (3) | 0.0003 | no n |" in text
    assert [p.name for p in files.figures] == ["accuracy_car-random-v0_exact.png"]
    rows = list(csv.DictReader(files.csv[0].open()))
    assert len(rows) == 4 and {r["method"] for r in rows} == {"focus", "lncm"}


def test_threshold_rules_are_reapplied_to_the_stored_pvalues(tmp_path):
    from focus_rs.envs import true_mask

    truth = true_mask("focus_rs/CarDriving-v0")
    # True edges at p = 1e-6, one null cell at p = 0.003 (an edge at alpha 0.01 and 0.05, not at
    # 0.001, Bonferroni's 0.05 / 42 or the n-aware 0.01 x 2000 / 20000), the rest at 0.5.
    pvalues = np.where(truth, 1e-6, 0.5)
    pvalues[0, 5] = 0.003
    assert not truth[0, 5]
    folder = tmp_path / "t1"
    for seed in range(2):
        mask = (pvalues <= 0.01).astype(int).tolist()
        result = structure_result("focus", 20000, seed, mask, float(np.mean(np.asarray(mask, bool) == truth)))
        result.update({"pvalues": pvalues.tolist(), "threshold": 0.01})
        write_result(result, folder / f"{result['cell']}.json")
    lncm = structure_result("lncm", 20000, 0, truth.astype(int).tolist(), 1.0)  # no p-values: left out
    write_result(lncm, folder / f"{lncm['cell']}.json")
    files = write_report(folder, reps=100)
    text = files.markdown[0].read_text()
    one_false, exact = "0.976 +- 0.000 (F 1.0, M 0.0)", "**1.000 +- 0.000** (F 0.0, M 0.0)"
    # as run, alpha 0.05, alpha 0.01, alpha 0.001, fdr 0.05, bonferroni 0.05, n-aware
    cells = [one_false, one_false, one_false, exact, one_false, exact, exact]
    assert "| car-random-v0 | focus | 20000 | exact | 2 | " + " | ".join(cells) + " |" in text, text
    assert "| car-random-v0 | lncm |" not in text.split("## Threshold rules")[1]
    assert files.csv[1].name == "t1_threshold_rules.csv"
    rules = list(csv.DictReader(files.csv[1].open()))
    assert [r["rule"] for r in rules] == list(THRESHOLD_RULES)
    assert [float(r["false_edges_mean"]) for r in rules] == [1, 1, 1, 0, 1, 0, 0]


README = """# Project

Text before.

<!-- report:t1 -->
| an old table |
<!-- /report:t1 -->

Between.
<!-- report:other -->
kept: no such experiment here
<!-- /report:other -->
After.
"""


def write_table1(folder):
    for seed in range(2):
        for size in (250, 1000):
            write_result(
                structure_result("focus", size, seed, [[1, 0]], 0.97 if size == 1000 else 0.9 + seed / 100),
                folder / f"focus__n{size}__s{seed}.json",
            )


def test_readme_blocks_get_the_summary_and_nothing_else_changes(tmp_path):
    folder = tmp_path / "t1"
    write_table1(folder)
    readme = tmp_path / "README.md"
    readme.write_text(README)
    files = write_report(folder, reps=100, readme=readme)
    assert files.readme_blocks == ["t1"]
    text = readme.read_text()
    summary = "\n".join(files.summaries["t1"])
    assert text == README.replace("| an old table |", summary)
    assert "| car-random-v0 | exact | FOCUS | 0.905 +- 0.005 (2) | 0.970 +- 0.000 (2) | 1,000 |" in summary
    # A second run rewrites the block with the same text: the file does not change.
    write_report(folder, reps=100, readme=readme)
    assert readme.read_text() == text


@pytest.mark.parametrize(
    ("broken", "problem"),
    [
        (README.replace("<!-- /report:t1 -->\n", ""), "line 9: block 'other' begins inside block 't1'"),
        (README.replace("<!-- report:other -->\n", ""), "line 11: end of block 'other' without its begin marker"),
        (README + "<!-- report:t1 -->\n<!-- /report:t1 -->\n", "a second block 't1'"),
        (README.replace("<!-- /report:other -->\n", ""), "line 10: block 'other' has no end marker"),
    ],
)
def test_a_broken_readme_is_refused_before_anything_is_written(tmp_path, broken, problem):
    folder = tmp_path / "t1"
    write_table1(folder)
    readme = tmp_path / "README.md"
    readme.write_text(broken)
    with pytest.raises(ValueError, match=problem) as info:
        write_report(folder, reps=100, readme=readme)
    assert str(readme) in str(info.value)
    assert readme.read_text() == broken
    assert not (folder / "report").exists()


def test_report_command_updates_the_readme_and_names_missing_blocks(tmp_path, capsys):
    from focus_rs.cli import main

    results = tmp_path / "results"
    write_table1(results / "t1")
    write_table1(results / "t9")
    readme = tmp_path / "README.md"
    readme.write_text(README)
    assert main(["experiment", "report", str(results), "--readme", str(readme), "--reps", "100"]) == 0
    captured = capsys.readouterr()
    assert f"updated {readme}: t1" in captured.out
    assert f"{readme} has no block for t9" in captured.err
    assert "| an old table |" not in readme.read_text()
    readme.write_text("<!-- report:t1 -->\n")
    assert main(["experiment", "report", str(results), "--readme", str(readme), "--reps", "100"]) == 2
    assert "block 't1' has no end marker" in capsys.readouterr().err


def test_the_policy_summary_is_datasets_by_methods(tmp_path):
    folder = tmp_path / "p"
    for seed in range(3):
        for method, base in (("focus", 50.0), ("mopo", 40.0)):
            result = policy_result("car-random-v0", method, seed, [base + seed])
            write_result(result, folder / f"{result['cell']}.json")
    files = write_report(folder, reps=100)
    summary = files.summaries["p"]
    assert summary[0] == "| dataset | FOCUS | MOPO |"
    assert summary[2].startswith("| car-random-v0 | ") and summary[2].count(" (3; ") == 2
    assert "6 result files" in summary[-1]


def test_report_command_on_the_tiny_run(tiny_run, tmp_path, capsys):
    from focus_rs.cli import main

    _, _, folder = tiny_run
    assert main(["experiment", "report", str(folder), "--out", str(tmp_path / "report"), "--reps", "100"]) == 0
    out = capsys.readouterr().out
    assert "tiny.md" in out and "tiny.csv" in out and "curves_car-random-1000.png" in out
    text = (tmp_path / "report" / "tiny.md").read_text()
    assert "| car-random-1000 | focus | 1 (0) |" in text and "| car-random-1000 | mopo | 1 (0) |" in text
    assert main(["experiment", "report", str(tmp_path / "absent")]) == 2


def test_last5_column_is_the_mean_of_the_last_five_evaluations(tmp_path):
    folder = tmp_path / "last5"
    for seed, scores in ((0, [0, 10, 20, 30, 40, 50, 60]), (1, [0, 0, 0, 0, 0, 0, 100])):
        result = policy_result("car-random-v0", "focus", seed, [float(s) for s in scores])
        write_result(result, folder / f"{result['cell']}.json")
    files = write_report(folder, reps=50)
    row = next(csv.DictReader(files.csv[0].open()))
    assert float(row["last5_normalized_mean"]) == pytest.approx((40 + 20) / 2)
