"""The default-off remedies (mopo.penalty_kind, world_model.holdout_split) at their defaults leave
every committed Table 2 cell's fingerprint and every saved config's resume as they were."""

import json
from dataclasses import replace
from pathlib import Path

import pytest

from focus_rs.algos.config import NEUTRAL_VALUES, build_config, config_differences, config_json
from focus_rs.experiments import load_spec
from focus_rs.experiments.cells import Cell, DatasetInfo, cell_plan, fingerprint

REPO = Path(__file__).resolve().parents[2]
NEW_OPTIONS = {"mopo.penalty_kind": "max_pairwise_diff", "world_model.holdout_split": "stratified"}


def _cells():
    spec = load_spec(REPO / "experiments" / "table2.toml")
    for path in sorted((REPO / "results" / "table2").glob("*__*__s*.json")):
        stored = json.loads(path.read_text())
        dataset = next(d for d in spec.datasets if d.source == stored["dataset_source"])
        cell = Cell("table2", "policy", stored["method"], dataset, stored["seed"])
        yield path.name, spec, cell, DatasetInfo(env_id=stored["env_id"], kind=stored["dataset_kind"]), stored


def test_every_committed_table2_cell_keeps_its_fingerprint_with_the_new_options_at_their_defaults():
    cells = list(_cells())
    assert len(cells) >= 10 and len({c[3] for c in cells}) >= 2  # several datasets, not one file
    for name, spec, cell, info, stored in cells:
        plan = cell_plan(spec, cell, info)
        assert fingerprint(plan) == stored["config_fingerprint"], name
        # The options exist and are at their defaults in the run's config; only the plan leaves them out.
        config = config_json(build_config(spec.preset, {"dataset": cell.dataset.source}))
        for dotted in NEW_OPTIONS:
            section, field = dotted.split(".")
            assert config[section][field] == NEUTRAL_VALUES[dotted]
            assert field not in plan["train"][section], (name, dotted)


@pytest.mark.parametrize("dotted, value", sorted(NEW_OPTIONS.items()))
def test_a_new_option_away_from_its_default_changes_the_fingerprint_and_refuses_a_resume(dotted, value):
    name, spec, cell, info, stored = next(_cells())
    section, field = dotted.split(".")
    overrides = {**spec.overrides, section: {**spec.overrides.get(section, {}), field: value}}
    assert fingerprint(cell_plan(spec, cell, info)) == stored["config_fingerprint"]
    assert fingerprint(cell_plan(replace(spec, overrides=overrides), cell, info)) != stored["config_fingerprint"]
    # A run saved before the option existed lacks it: it resumes at the default, not away from it.
    saved = config_json(build_config("smoke", {"out": "r"}))
    del saved[section][field]
    assert config_differences(saved, config_json(build_config("smoke", {"out": "r"}))) == []
    changed = config_json(build_config("smoke", {"out": "r", section: {field: value}}))
    assert config_differences(saved, changed) == [dotted]
