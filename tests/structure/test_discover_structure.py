"""discover_structure: known synthetic graphs, agreement with single tests, rules, targets,
subsample votes, determinism across thread counts, progress and Ctrl-C."""

import dataclasses
import os
import signal
import threading
import time

import numpy as np
import pytest

import focus_rs
from focus_rs import DiscoverOptions, KCIOptions, discover_structure, fisher_z_test, kci_test
from focus_rs._validation import threshold_label

# Rows = inputs (s0, s1, s2, a0), columns = s0', s1', s2'.
TRUE_MASK = np.array(
    [
        [True, True, False],
        [False, True, False],
        [False, False, True],
        [True, False, False],
    ]
)


def temporal_system(n, seed, linear=False):
    """States s_t with a policy a_t that depends on s_t (correlated inputs); known causal graph."""
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n, 3))
    states[:, 1] += 0.5 * states[:, 0]
    actions = (0.6 * np.tanh(states[:, :1] - states[:, 2:3]) + 0.5 * rng.normal(size=(n, 1))).clip(-1, 1)
    f = (lambda v: v) if linear else np.tanh
    g = (lambda v: 0.8 * v) if linear else (lambda v: np.sin(1.5 * v))
    next_states = np.column_stack(
        [
            states[:, 0] + 0.8 * f(2.0 * actions[:, 0]),
            0.7 * states[:, 1] + g(states[:, 0]),
            0.9 * states[:, 2],
        ]
    ) + 0.2 * rng.normal(size=(n, 3))
    return states, actions, next_states


@pytest.fixture(scope="module")
def system():
    return temporal_system(400, seed=3)


def test_recovers_a_known_nonlinear_graph(system):
    structure = discover_structure(*system, kernel_width="empirical", threshold="alpha")
    assert structure.shape == (4, 3)
    assert structure.mask.dtype == bool
    assert structure.accuracy(TRUE_MASK) >= 11 / 12
    assert structure.mask[TRUE_MASK].all()  # every true edge found at n = 400
    np.testing.assert_array_equal(structure.mask, structure.pvalues <= structure.threshold)
    assert structure.threshold == 0.01
    assert structure.input_names == ["s0", "s1", "s2", "a0"]
    assert structure.target_names == ["s0'", "s1'", "s2'"]


def test_default_options_run_and_are_recorded():
    # Small n: "auto" may stand for the (slower) GP-calibrated widths.
    structure = discover_structure(*temporal_system(150, seed=3))
    assert structure.options["test"] == "kci" and structure.options["rule"] == "temporal"
    auto_label = threshold_label(*focus_rs.structure.auto_threshold_rule())
    assert structure.options["threshold"] == "auto=" + auto_label
    assert structure.options["kernel_width"] == "auto=" + focus_rs.structure.auto_kernel_width_rule()
    assert structure.version == focus_rs.__version__
    assert np.all((structure.pvalues >= 0) & (structure.pvalues <= 1))


def test_calibrated_gp_widths_recover_the_graph():
    structure = discover_structure(*temporal_system(150, seed=3), kernel_width="gp", threshold="alpha")
    assert structure.accuracy(TRUE_MASK) >= 11 / 12


def test_sweep_cells_agree_with_single_tests(system):
    states, actions, next_states = system
    inputs = np.column_stack([states, actions])
    structure = discover_structure(states, actions, next_states, kernel_width="empirical", threshold="alpha")
    for i, j in [(0, 0), (1, 1), (3, 0), (2, 1), (3, 2)]:
        others = np.delete(inputs, i, axis=1)
        single = kci_test(inputs[:, i], next_states[:, j], others, kernel_width="empirical")
        # The sweep may use low-rank factors of the target kernels: p moves by < 1e-3.
        assert abs(structure.pvalues[i, j] - single.pvalue) < 1e-3
        assert structure.statistics[i, j] == pytest.approx(single.statistic, rel=1e-3)


@pytest.mark.parametrize("rule", ["none", "all"])
def test_other_conditioning_rules_match_single_tests(system, rule):
    states, actions, next_states = system
    inputs = np.column_stack([states, actions])
    structure = discover_structure(states, actions, next_states, rule=rule, kernel_width="empirical", threshold="alpha")
    for i, j in [(0, 1), (3, 0), (2, 0)]:
        if rule == "none":
            z = None
        else:
            z = np.column_stack([np.delete(inputs, i, axis=1), np.delete(next_states, j, axis=1)])
        single = kci_test(inputs[:, i], next_states[:, j], z, kernel_width="empirical")
        assert abs(structure.pvalues[i, j] - single.pvalue) < 1e-3
    if rule == "none":
        # Pairwise tests see the policy's correlation: a0 looks like a cause of s2' too.
        assert structure.mask[3, 2] or structure.mask[0, 2]


def test_delta_target_and_subtract_own_state(system):
    states, actions, next_states = system
    delta = discover_structure(
        states, actions, next_states, target="delta", kernel_width="empirical", threshold="alpha"
    )
    inputs = np.column_stack([states, actions])
    single = kci_test(inputs[:, 3], next_states[:, 0] - states[:, 0], inputs[:, :3], kernel_width="empirical")
    assert abs(delta.pvalues[3, 0] - single.pvalue) < 1e-3
    subtracted = discover_structure(*system, subtract_own_state=True, kernel_width="empirical", threshold="alpha")
    assert subtracted.options["subtract_own_state"] is True
    assert subtracted.accuracy(TRUE_MASK) >= 11 / 12
    with pytest.raises(focus_rs.InvalidOptionError, match="subtract_own_state"):
        discover_structure(*system, subtract_own_state=True, rule="none", kernel_width="empirical")


def test_fisherz_on_a_linear_system():
    states, actions, next_states = temporal_system(500, seed=4, linear=True)
    structure = discover_structure(states, actions, next_states, test="fisherz", threshold="alpha")
    assert structure.accuracy(TRUE_MASK) == 1.0
    inputs = np.column_stack([states, actions])
    single = fisher_z_test(inputs[:, 1], next_states[:, 0], np.delete(inputs, 1, axis=1))
    assert structure.pvalues[1, 0] == pytest.approx(single.pvalue, rel=1e-9, abs=1e-300)


def test_subsample_votes(system):
    states, actions, next_states = temporal_system(600, seed=5)
    structure = discover_structure(
        states, actions, next_states, max_samples=200, repeats=3, seed=9, kernel_width="empirical", threshold="alpha"
    )
    assert structure.sweeps == 3 and structure.samples_per_sweep == 200 and structure.n_samples == 600
    assert structure.repeat_pvalues.shape == (3, 4, 3)
    assert set(np.round(structure.edge_frequency.ravel() * 3).tolist()) <= {0.0, 1.0, 2.0, 3.0}
    votes = (structure.repeat_pvalues <= structure.repeat_thresholds[:, None, None]).mean(axis=0)
    np.testing.assert_allclose(structure.edge_frequency, votes)
    np.testing.assert_array_equal(structure.mask, structure.edge_frequency > 0.5)
    np.testing.assert_array_equal(structure.pvalues, np.median(structure.repeat_pvalues, axis=0))
    # The three subsamples differ, and another seed draws other subsamples.
    assert not np.array_equal(structure.repeat_pvalues[0], structure.repeat_pvalues[1])
    other = discover_structure(
        states, actions, next_states, max_samples=200, repeats=3, seed=10, kernel_width="empirical", threshold="alpha"
    )
    assert not np.array_equal(other.repeat_pvalues, structure.repeat_pvalues)
    # With n <= max_samples there is one sweep on all rows, whatever repeats says.
    single = discover_structure(states, actions, next_states, max_samples=600, repeats=3, kernel_width="empirical")
    assert single.sweeps == 1 and single.samples_per_sweep == 600


@pytest.mark.parametrize(
    "options",
    [
        {"kernel_width": "empirical"},
        {"kernel_width": "median", "max_samples": 150, "repeats": 2},
        {"kernel_width": "empirical", "rule": "all", "max_samples": 200},
        {"kernel_width": "gp", "max_samples": 120},
        {"kernel_width": "empirical", "null": "spectral", "max_samples": 150, "repeats": 2},
    ],
)
def test_n_jobs_1_and_2_are_bit_identical(system, options):
    if "null" in options:  # the spectral null draws seeded chi-squares per test (private option)
        options = dict(options)
        null = options.pop("null")
        states, actions, next_states = system
        sweep = DiscoverOptions(
            threshold=("alpha", 0.01),
            kernel_width=options["kernel_width"],
            max_samples=options["max_samples"],
            repeats=options["repeats"],
            seed=4,
        )
        kci = KCIOptions(null=null)
        run = lambda jobs: focus_rs._core.discover(  # noqa: E731
            states, actions, next_states, dataclasses.replace(sweep, n_jobs=jobs), kci=kci
        )
        one, two = run(1), run(2)
        assert one.pvalues.tobytes() == two.pvalues.tobytes()
        assert one.repeat_pvalues.tobytes() == two.repeat_pvalues.tobytes()
        gamma = focus_rs._core.discover(states, actions, next_states, sweep)
        assert gamma.pvalues.tobytes() != one.pvalues.tobytes()  # `kci` reached the sweep's tests
        return
    one = discover_structure(*system, n_jobs=1, seed=4, **options)
    two = discover_structure(*system, n_jobs=2, seed=4, **options)
    assert one.pvalues.tobytes() == two.pvalues.tobytes()
    assert one.statistics.tobytes() == two.statistics.tobytes()
    np.testing.assert_array_equal(one.mask, two.mask)


@pytest.mark.parametrize("kernel_width", ["empirical", "gp"])
def test_one_kci_test_is_bit_identical_for_n_jobs_1_and_2(kernel_width):
    # n = 600: three column / row blocks of the parallel products (block width 256).
    rng = np.random.default_rng(5)
    z = rng.normal(size=(600, 3))
    x = np.sin(z[:, 0] + z[:, 1]) + 0.3 * rng.normal(size=600)
    y = np.cos(z[:, 1] - z[:, 2]) + 0.3 * rng.normal(size=600)
    one = kci_test(x, y, z, kernel_width=kernel_width, n_jobs=1)
    two = kci_test(x, y, z, kernel_width=kernel_width, n_jobs=2)
    assert (one.pvalue, one.statistic) == (two.pvalue, two.statistic)
    assert 0.0 < one.pvalue <= 1.0


def test_progress_callback_reaches_the_total(system):
    calls = []
    discover_structure(
        *system, max_samples=200, repeats=2, kernel_width="empirical", progress=lambda d, t: calls.append((d, t))
    )
    assert calls, "the progress callback was never called"
    assert calls[-1] == (24, 24)
    done = [d for d, _ in calls]
    assert done == sorted(done)


def test_progress_bar_goes_to_stderr(system, capsys):
    discover_structure(*system, kernel_width="empirical", progress=True)
    captured = capsys.readouterr()
    assert "12/12" in captured.err
    assert captured.out == ""


def test_an_error_in_the_progress_callback_stops_the_sweep(system):
    def broken(done, total):
        raise RuntimeError("callback failed")

    with pytest.raises(RuntimeError, match="callback failed"):
        discover_structure(*system, kernel_width="empirical", progress=broken)


def send_sigint_after(seconds):
    # Python's own SIGINT handling is the precondition of these tests: another library loaded
    # earlier in the same pytest process (seen once in a full CI run, not reproduced alone) may
    # have replaced the C-level handler or blocked the signal.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
    timer = threading.Timer(seconds, os.kill, args=(os.getpid(), signal.SIGINT))
    timer.start()
    return timer


def test_ctrl_c_stops_a_long_core_call_promptly(core_hooks):
    timer = send_sigint_after(0.2)
    start = time.perf_counter()
    try:
        with pytest.raises(KeyboardInterrupt):
            core_hooks._spin_for_tests(30.0)
    finally:
        timer.cancel()
    assert time.perf_counter() - start < 2.0


def test_ctrl_c_stops_a_real_sweep():
    states, actions, next_states = temporal_system(1500, seed=6)
    timer = send_sigint_after(0.3)
    start = time.perf_counter()
    try:
        with pytest.raises(KeyboardInterrupt):
            # The generic path ("all"): 12 independent n = 1500 tests, several seconds in all.
            discover_structure(states, actions, next_states, rule="all", kernel_width="empirical", n_jobs=1)
    finally:
        timer.cancel()
    elapsed = time.perf_counter() - start
    assert elapsed < 3.0, f"took {elapsed:.2f} s to stop"
    # The interpreter and the core still work afterwards.
    assert discover_structure(states[:100], actions[:100], next_states[:100], kernel_width="empirical").shape == (4, 3)


def _stops_promptly(call, after=0.3, limit=3.0):
    timer = send_sigint_after(after)
    start = time.perf_counter()
    try:
        with pytest.raises(KeyboardInterrupt):
            call()
    finally:
        timer.cancel()
    elapsed = time.perf_counter() - start
    assert elapsed < limit, f"took {elapsed:.2f} s to stop"


def test_ctrl_c_stops_the_spectral_null_of_a_single_test():
    # 10**7 draws over a few thousand eigenvalue products: hours without polling inside the loop.
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(400, 1)), rng.normal(size=(400, 1))
    _stops_promptly(lambda: kci_test(x, y, kernel_width="empirical", null="spectral", null_samples=10**7))


def test_ctrl_c_stops_a_gp_fit():
    # One GP-calibrated test on a wide z: the optimiser runs for tens of seconds on one fit.
    rng = np.random.default_rng(1)
    z = rng.normal(size=(600, 120))
    x = np.sin(z[:, :1]) + 0.1 * rng.normal(size=(600, 1))
    y = np.cos(z[:, 1:2]) + 0.1 * rng.normal(size=(600, 1))
    _stops_promptly(lambda: kci_test(x, y, z, kernel_width="gp", n_jobs=1), after=1.0, limit=4.0)


def test_spin_hook_reports_progress(core_hooks):
    calls = []
    assert core_hooks._spin_for_tests(0.2, lambda d, t: calls.append((d, t))) == 20
    assert calls[-1] == (20, 20)
