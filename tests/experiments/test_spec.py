"""Spec validation (errors name the field) and the mapping of methods onto the pipeline."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import tomllib

from focus_rs.experiments import SpecError, load_spec, parse_spec
from focus_rs.experiments.cells import Cell, DatasetInfo, cell_plan, expand_cells, fingerprint

TINY_SPEC = Path(__file__).resolve().parents[2] / "experiments" / "tiny.toml"

CAR = DatasetInfo(env_id="focus_rs/CarDriving-v0", kind="random")
PENDULUM = DatasetInfo(env_id="InvertedPendulum-v5", kind="random")


def base() -> dict:
    return {
        "name": "t",
        "datasets": ["focus_rs/car-random-v0"],
        "methods": ["focus", "mopo"],
        "seeds": [0, 1],
    }


def with_(**changes) -> dict:
    values = base()
    values.update(copy.deepcopy(changes))
    return values


@pytest.mark.parametrize(
    ("values", "field", "problem"),
    [
        (with_(colour="red"), "colour", "unknown field"),
        (with_(name="bad name"), "name", "name"),
        (with_(kind="table"), "kind", "policy"),
        (with_(preset="gpu"), "preset", "cpu"),
        (with_(methods=["focus", "fokus"]), "methods[1]", "unknown policy method 'fokus'"),
        (with_(methods=["focus", "focus"]), "methods", "twice"),
        (with_(seeds=[0, -1]), "seeds[1]", "non-negative"),
        (with_(seeds=[3, 3]), "seeds", "twice"),
        (with_(seeds=[1.5]), "seeds[0]", "non-negative int"),
        (with_(datasets=[]), "datasets", "non-empty"),
        (with_(datasets=[{"path": "x.npz", "make": {"env": "car"}}]), "datasets[0].make", "env and kind"),
        (with_(datasets=[{"path": "x.npz", "colour": 1}]), "datasets[0].colour", "unknown field"),
        (with_(datasets=["a/car-v0", "b/car-v0"]), "datasets", "short name 'car-v0'"),
        (with_(method={"lncm": {"seeds": [0]}}), "method.lncm", "not in methods"),
        (with_(method={"focus": {"sedes": [0]}}), "method.focus.sedes", "unknown field"),
        (with_(overrides={"algo": "mopo"}), "overrides.algo", "set by the method"),
        (with_(overrides={"structure": {"mask": [[1]]}}), "overrides.structure.mask", "a method"),
        (with_(overrides={"mopo": {"epoch": 3}}), "overrides", "unknown mopo option(s) ['epoch']"),
        (with_(overrides={"mopo": {"epochs": 0}}), "overrides", "mopo.epochs must be >= 1"),
        (with_(overrides={"colour": 1}), "overrides", "unknown train option(s) ['colour']"),
        (with_(method={"mopo": {"overrides": {"seed": 3}}}), "method.mopo.overrides.seed", "set by the method"),
        (
            with_(methods=["lncm"], method={"lncm": {"lncm": {"hiden": 3}}}),
            "method.lncm.lncm.hiden",
            "unknown LNCM option",
        ),
        (with_(methods=["lncm"], method={"lncm": {"lncm": {"rounds": 0}}}), "method.lncm.lncm", "rounds must be >= 1"),
        (with_(method={"focus": {"lncm": {"rounds": 3}}}), "method.focus.lncm", "method 'lncm' only"),
        (with_(sizes=[100]), "sizes", "structure experiments only"),
        (with_(kind="structure", methods=["focus"]), "sizes", "non-empty list"),
        (with_(kind="structure", sizes=[100], methods=["mopo"]), "methods[0]", "unknown structure method 'mopo'"),
        (with_(kind="structure", methods=["focus"], sizes=[5]), "sizes[0]", ">= 10"),
        (
            with_(kind="structure", methods=["focus"], sizes=[100], overrides={"mopo": {"epochs": 1}}),
            "overrides",
            "trains no policy",
        ),
        (with_(model_error_rows=0), "model_error_rows", "positive"),
        (with_(datasets=[{"id": "focus_rs/car-random-v0", "sizes": [100]}]), "datasets[0].sizes", "structure"),
        (
            with_(model_error_datasets=[{"id": "focus_rs/car-random-v0", "sizes": [100]}]),
            "model_error_datasets[0].sizes",
            "structure experiments' datasets only",
        ),
        (
            with_(kind="structure", methods=["focus"], datasets=[{"id": "focus_rs/car-random-v0", "sizes": [5]}]),
            "datasets[0].sizes[0]",
            ">= 10",
        ),
        (
            with_(
                kind="structure",
                methods=["focus"],
                datasets=["focus_rs/car-random-v0", {"id": "a/b-v0", "sizes": [50]}],
            ),
            "sizes",
            "non-empty list",
        ),
    ],
)
def test_invalid_specs_name_the_field(values, field, problem):
    with pytest.raises(SpecError) as info:
        parse_spec(values, where="spec.toml")
    message = str(info.value)
    assert message.startswith(f"spec.toml: {field}:"), message
    assert problem in message


def test_a_method_without_seeds_is_an_error():
    values = base()
    del values["seeds"]
    with pytest.raises(SpecError, match=r"method.focus.seeds: no seeds"):
        parse_spec(values)


def test_files_missing_or_not_toml(tmp_path):
    with pytest.raises(SpecError, match="not found"):
        load_spec(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(SpecError, match=r"bad.toml: not valid TOML"):
        load_spec(bad)


def test_shipped_specs_load_with_the_required_seeds():
    root = TINY_SPEC.parent
    table2 = load_spec(root / "table2.toml")
    assert len(table2.datasets) == 6
    for method in ("focus", "mopo", "true-mask"):
        assert table2.methods[method].seeds == (100, 101, 102, 103, 104)
    for method in ("lncm", "focus-kci", "focus-condition", "mopo-shared"):
        assert len(table2.methods[method].seeds) >= 3
        assert min(table2.methods[method].seeds) >= 100  # never the tuning seeds 0-2
    table1 = load_spec(root / "table1.toml")
    assert table1.kind == "structure" and set(table1.methods) == {"focus", "lncm", "focus-kci", "focus-condition"}
    table1_large = load_spec(root / "table1_large.toml")
    assert set(table1_large.methods) == set(table1.methods) and min(table1_large.sizes) > max(table1.sizes)
    # The exact test is O(n^3): a FOCUS cell at these sizes must take a large-n route.
    assert table1_large.methods["focus"].options["large_n"] == "residual"
    assert table1_large.methods["focus-condition"].options["max_samples"] <= max(table1.sizes)
    datasets = load_spec(root / "structure_datasets.toml")
    assert datasets.methods["focus"].options["large_n"] == "residual"
    # Every dataset but car random (table1-large's), each at no more rows than it holds.
    assert {ref.source for ref in datasets.datasets} == {ref.source for ref in table2.datasets} - {
        "focus_rs/car-random-v0"
    }
    small = {ref.name: ref.sizes for ref in datasets.datasets if ref.sizes is not None}
    assert small == {"car-medium-replay-v0": (3000,), "pendulum-medium-replay-v0": (10000, 12500)}
    generalisation = load_spec(root / "generalisation.toml")
    kinds = [ref.make["kind"] for ref in generalisation.datasets]
    assert len(kinds) >= 5 and all(k.startswith("mixed-") for k in kinds)
    assert set(generalisation.methods) == {"focus", "mopo"}
    tiny = load_spec(TINY_SPEC)
    assert len(tiny.datasets) * sum(len(m.seeds) for m in tiny.methods.values()) == 2


@pytest.mark.parametrize(
    ("name", "override"),
    [
        ("remedy_data_median", {"mopo": {"penalty_scale": "data_median"}}),
        ("remedy_stratified", {"world_model": {"holdout_split": "stratified"}}),
        ("remedy_pairwise", {"mopo": {"penalty_kind": "max_pairwise_diff"}}),
    ],
)
def test_remedy_specs_pair_with_table2_and_change_one_setting(name, override):
    root = TINY_SPEC.parent
    remedy, table2 = load_spec(root / f"{name}.toml"), load_spec(root / "table2.toml")
    assert remedy.overrides == override
    assert remedy.preset == table2.preset and table2.overrides == {}
    for method, settings in remedy.methods.items():
        assert settings.seeds == table2.methods[method].seeds == (100, 101, 102, 103, 104)
        assert settings.overrides == table2.methods[method].overrides
    assert {ref.source for ref in remedy.datasets} <= {ref.source for ref in table2.datasets}


def test_a_dataset_gives_its_own_structure_sizes():
    spec = parse_spec(
        with_(
            kind="structure",
            methods=["focus"],
            seeds=[0],
            sizes=[500, 1000],
            datasets=["focus_rs/car-random-v0", {"id": "focus_rs/pendulum-random-v0", "sizes": [300]}],
        )
    )
    cells = expand_cells(spec, {"focus_rs/car-random-v0": CAR, "focus_rs/pendulum-random-v0": PENDULUM})
    assert [c.cell_id for c in cells] == [
        "focus__car-random-v0__n500__s0",
        "focus__car-random-v0__n1000__s0",
        "focus__pendulum-random-v0__n300__s0",
    ]
    # Without the spec's sizes every dataset must give its own.
    own = parse_spec(
        with_(
            kind="structure", methods=["focus"], seeds=[0], datasets=[{"id": "focus_rs/car-random-v0", "sizes": [40]}]
        )
    )
    assert own.sizes == () and [c.size for c in expand_cells(own, {"focus_rs/car-random-v0": CAR})] == [40]


def test_true_mask_is_one_cell_on_the_car_and_two_on_the_pendulum():
    spec = parse_spec(
        with_(methods=["true-mask"], datasets=["focus_rs/car-random-v0", "focus_rs/pendulum-random-v0"], seeds=[0])
    )
    cells = expand_cells(spec, {"focus_rs/car-random-v0": CAR, "focus_rs/pendulum-random-v0": PENDULUM})
    assert [c.cell_id for c in cells] == [
        "true-mask__car-random-v0__s0",
        "true-mask-exact__pendulum-random-v0__s0",
        "true-mask-effective__pendulum-random-v0__s0",
    ]


def test_methods_map_onto_the_pipeline_settings():
    from focus_rs.envs import true_mask

    methods = [
        "focus",
        "mopo",
        "mopo-shared",
        "focus-kci",
        "focus-condition",
        "lncm",
        "true-mask-exact",
        "true-mask-effective",
    ]
    spec = parse_spec(with_(methods=methods, datasets=["focus_rs/pendulum-random-v0"], seeds=[7]))
    ref = spec.datasets[0]
    plans = {m: cell_plan(spec, Cell("t", "policy", m, ref, 7), PENDULUM) for m in methods}
    train = {m: p["train"] for m, p in plans.items()}
    assert train["focus"]["algo"] == "focus" and train["focus"]["structure"]["mask"] is None
    assert train["mopo"]["algo"] == "mopo" and train["mopo"]["world_model_architecture"] == "per_output"
    assert train["mopo-shared"]["world_model_architecture"] == "shared"
    assert train["focus-kci"]["structure"]["options"] == {"test": "fisherz"}
    assert train["focus-condition"]["structure"]["options"] == {"rule": "all"}
    assert plans["lncm"]["lncm"]["rounds"] >= 1 and train["lncm"]["structure"]["mask"] is None
    for kind in ("exact", "effective"):
        given = np.array(train[f"true-mask-{kind}"]["structure"]["mask"], dtype=bool)
        assert np.array_equal(given, true_mask("InvertedPendulum-v5", kind))
    # the cpu preset, the seed and the dataset's DATASET_DEFAULTS entry (pendulum random: H 5, lambda 5)
    assert all(t["preset"] == "cpu" and t["seed"] == 7 for t in train.values())
    assert plans["focus"]["rollout_horizon"] == 5 and plans["focus"]["penalty_coef"] == 5.0
    assert len({fingerprint(p) for p in plans.values()}) == len(methods)


def test_fingerprints_follow_settings_defaults_and_seeds(monkeypatch):
    from focus_rs.algos import config as algo_config

    spec = parse_spec(with_(methods=["focus"], seeds=[0, 1], overrides={"mopo": {"epochs": 3}}))
    ref = spec.datasets[0]
    seed0, seed1 = (cell_plan(spec, Cell("t", "policy", "focus", ref, s), CAR) for s in (0, 1))
    assert fingerprint(seed0) != fingerprint(seed1)
    assert fingerprint(seed0, with_seed=False) == fingerprint(seed1, with_seed=False)
    other = parse_spec(with_(methods=["focus"], seeds=[0], overrides={"mopo": {"epochs": 4}}))
    assert fingerprint(cell_plan(other, Cell("t", "policy", "focus", ref, 0), CAR)) != fingerprint(seed0)
    # A changed default (the car random H / lambda entry) changes the plan: the result goes stale.
    changed = dict(algo_config.DATASET_DEFAULTS)
    changed[("focus_rs/CarDriving-v0", "random")] = {"rollout_horizon": 5, "penalty_coef": 2.5}
    monkeypatch.setattr(algo_config, "DATASET_DEFAULTS", changed)
    assert fingerprint(cell_plan(spec, Cell("t", "policy", "focus", ref, 0), CAR)) != fingerprint(seed0)


def test_tiny_spec_is_the_two_cell_smoke_spec():
    values = tomllib.loads(TINY_SPEC.read_text())
    assert values["methods"] == ["focus", "mopo"] and values["seeds"] == [0]
    assert values["overrides"]["mopo"]["epochs"] <= 5
