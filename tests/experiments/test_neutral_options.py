"""Options added after results were stored: at their neutral value they neither refuse a resume nor
change a cell's fingerprint, so committed results stay comparable."""

import json
from pathlib import Path

from focus_rs.algos.config import NEUTRAL_VALUES, config_differences
from focus_rs.algos.pipeline import build_config, config_json
from focus_rs.experiments import load_spec, parse_spec
from focus_rs.experiments.cells import Cell, DatasetInfo, cell_plan, fingerprint

REPO = Path(__file__).resolve().parents[2]
CAR_RANDOM = DatasetInfo(env_id="focus_rs/CarDriving-v0", kind="random")


def _without(values, dotted):
    section, field = dotted.split(".")
    values = json.loads(json.dumps(values))
    del values[section][field]
    return values


def test_a_saved_config_without_a_new_option_resumes_only_at_its_neutral_value():
    wanted = config_json(build_config("smoke", {"out": "r"}))
    for dotted in NEUTRAL_VALUES:
        saved = _without(wanted, dotted)
        assert config_differences(saved, wanted) == []
    changed = config_json(build_config("smoke", {"out": "r", "mopo": {"penalty_scale": "data_median"}}))
    assert config_differences(_without(wanted, "mopo.penalty_scale"), changed) == ["mopo.penalty_scale"]


def _fingerprint(overrides):
    values = {"name": "t", "datasets": ["focus_rs/car-random-v0"], "methods": ["focus"], "seeds": [0]}
    spec = parse_spec({**values, "overrides": overrides})
    return fingerprint(cell_plan(spec, Cell("t", "policy", "focus", spec.datasets[0], 0), CAR_RANDOM))


def test_a_new_option_is_fingerprinted_only_away_from_its_neutral_value():
    plain = _fingerprint({})
    assert _fingerprint({"mopo": {"penalty_scale": "raw"}}) == plain
    assert _fingerprint({"mopo": {"penalty_scale": "data_median"}}) != plain


def test_the_committed_table2_results_match_the_spec_as_it_is_today():
    # A change to a default or a new fingerprinted option stales every committed result of the
    # table; this says so here rather than in a report days later.
    spec_path = REPO / "experiments" / "table2.toml"
    results = sorted((REPO / "results" / "table2").glob("*__car-random-v0__*.json"))
    assert results, "no committed car random result of table2"
    spec = load_spec(spec_path)
    checked = 0
    for path in results:
        stored = json.loads(path.read_text())
        dataset = next(d for d in spec.datasets if d.source == stored["dataset_source"])
        cell = Cell("table2", "policy", stored["method"], dataset, stored["seed"])
        assert fingerprint(cell_plan(spec, cell, CAR_RANDOM)) == stored["config_fingerprint"], path.name
        checked += 1
    assert checked == len(results)
