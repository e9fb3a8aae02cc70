"""Golden p-values: the statistics and p-values of a spread of single tests and sweeps, recorded as
exact float64 bit patterns, must come back bit for bit. Restructuring the core must not move a
single bit; a change that means to move them regenerates the fixture on purpose with
`python3 tests/structure/test_golden_pvalues.py --write` and says why in its commit."""

import json
import pathlib
import sys

import numpy as np
import pytest

from focus_rs import discover_structure, fisher_z_test, kci_test

FIXTURE = pathlib.Path(__file__).parent / "data" / "golden_pvalues.json"


def _data(seed, n=150, d_z=2):
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, d_z))
    x = np.sin(z[:, :1] + 0.5 * z[:, 1:2]) + 0.3 * rng.normal(size=(n, 1))
    y = np.tanh(z[:, 1:2]) + 0.3 * rng.normal(size=(n, 1)) + 0.4 * x
    y_ind = np.tanh(z[:, 1:2]) + 0.3 * rng.normal(size=(n, 1))
    return x, y, y_ind, z


def _system(n, seed):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n, 3))
    states[:, 1] += 0.5 * states[:, 0]
    actions = (0.6 * np.tanh(states[:, :1] - states[:, 2:3]) + 0.5 * rng.normal(size=(n, 1))).clip(-1, 1)
    next_states = np.column_stack(
        [
            states[:, 0] + 0.8 * np.tanh(2.0 * actions[:, 0]),
            0.7 * states[:, 1] + np.sin(1.5 * states[:, 0]),
            0.9 * states[:, 2],
        ]
    ) + 0.2 * rng.normal(size=(n, 3))
    return states, actions, next_states


def _bits(value):
    return float(value).hex()


def _single(result):
    return [_bits(result.statistic), _bits(result.pvalue)]


def _structure(s):
    return {
        "pvalues": [_bits(v) for v in np.asarray(s.pvalues).ravel()],
        "statistics": [_bits(v) for v in np.asarray(s.statistics).ravel()],
        "repeat_pvalues": [_bits(v) for v in np.asarray(s.repeat_pvalues).ravel()],
        "threshold": _bits(s.threshold),
        "mask": np.asarray(s.mask).ravel().astype(int).tolist(),
    }


def _cases():
    """name -> zero-argument callable returning a JSON-able record of exact bits."""
    x, y, y_ind, z = _data(1)
    x3, _, y3, z3 = _data(2, n=120, d_z=3)
    z_const = np.column_stack([z, np.full(len(z), 2.5)])
    cases = {}
    for width in ["auto", "gp", "empirical", "median", 0.7]:
        for null in ["gamma", "spectral"]:
            kw = {"kernel_width": width, "null": null, "null_samples": 500, "seed": 3}
            cases[f"kci_uncond_{width}_{null}"] = lambda kw=kw: _single(kci_test(x, y_ind, **kw))
            cases[f"kci_cond_dep_{width}_{null}"] = lambda kw=kw: _single(kci_test(x, y, z, **kw))
            cases[f"kci_cond_ind_{width}_{null}"] = lambda kw=kw: _single(kci_test(x3, y3, z3, **kw))
    for width in ["empirical", "median"]:
        kw = {"kernel_width": width, "exact_reference": True}
        cases[f"kci_cond_exact_{width}"] = lambda kw=kw: _single(kci_test(x, y, z, **kw))
        cases[f"kci_cond_exact_{width}_spectral"] = lambda kw=kw: _single(
            kci_test(x, y, z, null="spectral", null_samples=300, **kw)
        )
    cases["kci_cond_constant_z_empirical"] = lambda: _single(kci_test(x, y, z_const, kernel_width="empirical"))
    cases["kci_multicolumn_empirical"] = lambda: _single(kci_test(np.hstack([x, y_ind]), z, kernel_width="empirical"))
    cases["fisherz_uncond"] = lambda: _single(fisher_z_test(x, y))
    cases["fisherz_cond"] = lambda: _single(fisher_z_test(x, y, z))
    cases["fisherz_cond_ind"] = lambda: _single(fisher_z_test(x3, y3, z3))
    system = _system(160, seed=4)
    for rule in ["temporal", "all", "none"]:
        for width in ["empirical", "median", "gp"]:
            if width == "gp" and rule != "temporal":
                continue
            for jobs in [1, 2]:
                kw = {"rule": rule, "kernel_width": width, "n_jobs": jobs}
                cases[f"discover_{rule}_{width}_jobs{jobs}"] = lambda kw=kw: _structure(
                    discover_structure(*system, **kw)
                )
    for jobs in [1, 2]:
        cases[f"discover_vote_jobs{jobs}"] = lambda jobs=jobs: _structure(
            discover_structure(*system, kernel_width="empirical", max_samples=100, repeats=3, seed=5, n_jobs=jobs)
        )
        cases[f"discover_vote_gap_delta_jobs{jobs}"] = lambda jobs=jobs: _structure(
            discover_structure(
                *system, kernel_width=0.9, target="delta", threshold="gap", max_samples=90, repeats=2, n_jobs=jobs
            )
        )
        cases[f"discover_subtract_own_jobs{jobs}"] = lambda jobs=jobs: _structure(
            discover_structure(*system, kernel_width="empirical", subtract_own_state=True, n_jobs=jobs)
        )
        cases[f"discover_fisherz_jobs{jobs}"] = lambda jobs=jobs: _structure(
            discover_structure(*system, test="fisherz", threshold="fdr", n_jobs=jobs)
        )
    return cases


CASES = _cases()


@pytest.fixture(scope="module")
def golden():
    return json.loads(FIXTURE.read_text())


def test_fixture_covers_every_case(golden):
    assert sorted(golden) == sorted(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_bit_identical(name, golden):
    assert CASES[name]() == golden[name]


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: test_golden_pvalues.py --write  (records the current values)")
    FIXTURE.parent.mkdir(exist_ok=True)
    FIXTURE.write_text(json.dumps({name: case() for name, case in sorted(CASES.items())}, indent=1) + "\n")
    print(f"wrote {len(CASES)} cases to {FIXTURE}")
