"""Ctrl-C inside one large test: every long step of a single KCI test polls the interrupt, so SIGINT
stops it within a small share of the test's own time instead of after the step.

- the conditional test's two Cholesky factorisations (in panels of 128 columns) and the blocked solves
  and products of R K R;
- the eigendecompositions of the spectral null and of the exact-reference route (and its explicit R
  and R K R), which faer cannot stop from the outside: they run on a thread of their own that the
  interrupted test leaves behind;
- the kernel builds (a column at a time), here an unconditional test on wide data, and the GP rule's
  index fit on a wide z (its d_z x d_z factorisation, in panels).
"""

import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable

import pytest

# Each test runs its child's test once uninterrupted, then interrupted (tens of seconds of CPU on two
# quiet cores, the factorisation test about 1.7 GB and two minutes): in the nightly command (`-m slow`).
pytestmark = [pytest.mark.skipif(os.name != "posix", reason="sends SIGINT to a child process"), pytest.mark.slow]

CHILD = """
import signal
import sys
import time

import numpy as np

from focus_rs import kci_test

# A process started from a background job inherits SIGINT ignored, and Python then leaves it
# ignored: install the handler that raises KeyboardInterrupt whoever started the test.
signal.signal(signal.SIGINT, signal.default_int_handler)
rng = np.random.default_rng(0)
{setup}


def seconds(*data, **options):
    start = time.perf_counter()
    kci_test(*data, **options)
    return time.perf_counter() - start


{timing}
for _ in range({rounds}):
    print("start", flush=True)
    start = time.perf_counter()
    try:
        {call}
    except KeyboardInterrupt:
        print(f"interrupted {{time.perf_counter() - start:.2f}}", flush=True)
    else:
        print(f"finished {{time.perf_counter() - start:.2f}}", flush=True)
"""


def _interrupt(setup: str, timing: str, call: str, delays: list[Callable[..., float]]) -> tuple[list[float], float]:
    """Runs the child: `setup`, then `timing` (which prints `timed` and the seconds it measured, the
    uninterrupted test's last), then `call` once per delay, each interrupted by SIGINT
    `delay(timed values)` seconds after it starts. Returns the seconds from each signal to the
    child's `interrupted` line, and the uninterrupted test's seconds. Fails on a run that finished
    instead, and on a crash (exit status, a panic or abort on stderr)."""
    code = CHILD.format(
        setup=textwrap.dedent(setup).strip(), timing=textwrap.dedent(timing).strip(), call=call, rounds=len(delays)
    )
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    waits = []
    try:
        assert child.stdout is not None and child.stderr is not None
        timed = child.stdout.readline().split()
        assert timed and timed[0] == "timed", (timed, child.stderr.read())
        values = [float(v) for v in timed[1:]]
        for delay in delays:
            assert child.stdout.readline().strip() == "start", child.stderr.read()
            time.sleep(delay(*values))
            child.send_signal(signal.SIGINT)
            sent = time.perf_counter()
            line = child.stdout.readline()
            waits.append(time.perf_counter() - sent)
            assert line.startswith("interrupted"), (line, waits, child.stderr.read())
        out, err = child.communicate(timeout=600)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == 0 and "panicked" not in err and "Abort" not in err, (child.returncode, out, err)
    return waits, values[-1]


def _assert_stopped(waits: list[float], whole: float, bound: float) -> None:
    assert max(waits) < bound, (
        f"took {', '.join(f'{w:.2f}' for w in waits)} s after SIGINT to stop; the uninterrupted test "
        f"took {whole:.1f} s (bound {bound:.2f} s)"
    )


# The longest a stop may take, as a share of the uninterrupted test timed in the same child (so
# the machine's load cancels out). Between two polls lies one 128-column panel of a factorisation
# or one 256-column block of a solve or product, each under 1% of the test at n = 6000; the
# factorisations alone are about a fifth of it, so a build that does not poll inside them takes
# several times this bound when the signal lands there.
STOP_WITHIN_SHARE = 0.05


def test_sigint_inside_the_factorisations_stops_within_a_panel():
    waits, whole = _interrupt(
        """
        n = 6000
        z = rng.normal(size=(n, 3))
        x = np.sin(z[:, :1]) + 0.3 * rng.normal(size=(n, 1))
        y = np.tanh(z[:, 1:2]) + 0.3 * rng.normal(size=(n, 1))
        """,
        # The unconditional test builds two n x n kernels and nothing cubic; the conditional one
        # builds its two first (side by side), then factors them.
        """
        kernels = seconds(x, y, kernel_width="empirical")
        whole = seconds(x, y, z, kernel_width="empirical")
        print(f"timed {kernels:.4f} {whole:.4f}", flush=True)
        """,
        'kci_test(x, y, z, kernel_width="empirical")',
        # Once the two kernels are built (the unconditional test's time, which builds them one
        # after the other), the factorisations run.
        [lambda kernels, whole: kernels],
    )
    _assert_stopped(waits, whole, STOP_WITHIN_SHARE * whole)


# A stop within a tenth of the uninterrupted test (plus a quarter second for the child to raise
# KeyboardInterrupt), and never more than two seconds: the polls of the detached
# eigendecompositions and products and of the kernel columns are milliseconds apart. A build that
# runs these steps unpolled takes the rest of the step, a quarter of the test or more where the
# signal lands.
STOP_WITHIN_SECONDS = 2.0


def _bound(whole: float) -> float:
    return min(STOP_WITHIN_SECONDS, 0.1 * whole + 0.25)


# Where the signals land, as shares of the uninterrupted test: one run each. On a loaded machine a
# run's steps shift by a tenth of the test or more, so one signal could land at the end of an
# unpolled step; of three, at least one lands well inside one.
SHARES = (0.25, 0.5, 0.75)
AT_SHARES = [lambda whole, share=share: share * whole for share in SHARES]


def test_sigint_inside_the_spectral_eigendecompositions_stops_at_once():
    """The spectral null of an unconditional test on the exact-reference route: after two O(n^2)
    kernels, nearly all its time is two eigendecompositions of the n x n centred kernels (about
    half each) before a few draws."""
    waits, whole = _interrupt(
        """
        n = 2000
        x = rng.normal(size=(n, 1))
        y = np.sin(x) + 0.3 * rng.normal(size=(n, 1))
        options = dict(kernel_width="median", exact_reference=True, null="spectral", null_samples=100)
        """,
        """
        whole = seconds(x, y, **options)
        print(f"timed {whole:.4f}", flush=True)
        """,
        "kci_test(x, y, **options)",
        AT_SHARES,
    )
    _assert_stopped(waits, whole, _bound(whole))


def test_sigint_anywhere_in_the_exact_reference_route_stops_at_once():
    """The conditional test on the exact-reference route: the explicit R, the products R (K R) of A
    and B, then two eigendecompositions with vectors (A and B, truncated and rebuilt), one step
    after the other and each a sizeable share of the test."""
    waits, whole = _interrupt(
        """
        n = 1500
        z = rng.normal(size=(n, 2))
        x = np.sin(z[:, :1]) + 0.3 * rng.normal(size=(n, 1))
        y = np.tanh(z[:, 1:2]) + 0.3 * rng.normal(size=(n, 1))
        options = dict(kernel_width="empirical", exact_reference=True)
        """,
        """
        whole = seconds(x, y, z, **options)
        print(f"timed {whole:.4f}", flush=True)
        """,
        "kci_test(x, y, z, **options)",
        AT_SHARES,
    )
    _assert_stopped(waits, whole, _bound(whole))


def test_sigint_inside_a_kernel_build_stops_at_once():
    """An unconditional test on 1000 columns of x: nearly all its time is the n^2 d / 2 distances
    of x's kernel. The signal lands a third of the way in."""
    waits, whole = _interrupt(
        """
        n = 2000
        x = rng.normal(size=(n, 1000))
        y = x[:, :1] + rng.normal(size=(n, 1))
        """,
        """
        whole = seconds(x, y, kernel_width="empirical")
        print(f"timed {whole:.4f}", flush=True)
        """,
        'kci_test(x, y, kernel_width="empirical")',
        [lambda whole: whole / 3],
    )
    _assert_stopped(waits, whole, _bound(whole))


def test_sigint_inside_the_gp_index_fit_of_a_wide_z_stops_at_once():
    """The GP rule's index column is a ridge least-squares fit on z: with 5 rows and 5000 columns of
    z most of the test's time is the d_z x d_z Cholesky factorisations of that fit (one for x's side,
    one for y's)."""
    waits, whole = _interrupt(
        """
        n, d_z = 5, 5000
        z = rng.normal(size=(n, d_z))
        x = z[:, :1] + rng.normal(size=(n, 1))
        y = z[:, 1:2] + rng.normal(size=(n, 1))
        """,
        """
        whole = seconds(x, y, z, kernel_width="gp")
        print(f"timed {whole:.4f}", flush=True)
        """,
        'kci_test(x, y, z, kernel_width="gp")',
        AT_SHARES,
    )
    _assert_stopped(waits, whole, _bound(whole))


def test_sigint_inside_the_gp_target_factor_stops_at_once():
    """Under the GP rule each side's regression targets come from a pivoted-Cholesky factor of its
    kernel (up to 600 columns, each n distances on all of the side's columns), then that factor's
    Gram matrix and eigendecomposition. With 1500 columns of x and one of z, x's factor is most of
    the test: a build that does not poll inside it runs on to the end of the test (measured: 6 to
    9.5 s after the signal, of a 9 s test), this one stops within a column."""
    waits, whole = _interrupt(
        """
        n = 800
        z = rng.normal(size=(n, 1))
        x = rng.normal(size=(n, 1500))
        y = np.sin(z) + 0.3 * rng.normal(size=(n, 1))
        """,
        """
        whole = seconds(x, y, z, kernel_width="gp")
        print(f"timed {whole:.4f}", flush=True)
        """,
        'kci_test(x, y, z, kernel_width="gp")',
        [lambda whole, share=share: share * whole for share in (0.1, 0.2, 0.3)],
    )
    _assert_stopped(waits, whole, _bound(whole))


# The large-n residual route at 100,000 rows: every step of a sweep input polls (before each GP
# likelihood evaluation, every 1024-row chunk of the Nystrom normal equations and of the residual
# pass), so a stop takes a fraction of a second wherever the signal lands; a sweep that polled
# only between inputs would run on for the rest of an input (tens of seconds at this size).
RESIDUAL_STOP_SECONDS = 1.25


def test_sigint_inside_a_residual_route_sweep_stops_at_once():
    waits, _ = _interrupt(
        """
        from focus_rs import discover_structure

        n = 100_000
        s = rng.normal(size=(n, 3))
        a = rng.uniform(-1, 1, size=(n, 1))
        nxt = np.tanh(s) + 0.5 * a + 0.3 * rng.normal(size=(n, 3))
        """,
        # No uninterrupted sweep is timed (minutes at this size): the signals land 2, 4 and 7 s in,
        # inside the first input's GP fits and Nystrom passes.
        'print("timed 0", flush=True)',
        'discover_structure(s, a, nxt, large_n="residual", n_jobs=1, seed=0)',
        [lambda _: 2.0, lambda _: 4.0, lambda _: 7.0],
    )
    _assert_stopped(waits, 0.0, RESIDUAL_STOP_SECONDS)
