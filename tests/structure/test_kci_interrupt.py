"""Ctrl-C inside one large exact test: every cubic step of a single n = 6000 conditional KCI test (the
two Cholesky factorisations, in panels of 128 columns, and the blocked solves and products of R K R)
polls the interrupt, so SIGINT stops it within a small share of the test's own time instead of after
the factorisation or the whole n^3 product."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

# About 1.7 GB and two minutes of CPU on two quiet cores: in the nightly command (`-m slow`).
pytestmark = [pytest.mark.skipif(os.name != "posix", reason="sends SIGINT to a child process"), pytest.mark.slow]

CHILD = textwrap.dedent(
    """
    import signal
    import sys
    import time

    import numpy as np

    from focus_rs import kci_test

    # A process started from a background job inherits SIGINT ignored, and Python then leaves it
    # ignored: install the handler that raises KeyboardInterrupt whoever started the test.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    rng = np.random.default_rng(0)
    n = 6000
    z = rng.normal(size=(n, 3))
    x = np.sin(z[:, :1]) + 0.3 * rng.normal(size=(n, 1))
    y = np.tanh(z[:, 1:2]) + 0.3 * rng.normal(size=(n, 1))


    def seconds(*data):
        start = time.perf_counter()
        kci_test(*data, kernel_width="empirical")
        return time.perf_counter() - start


    # The unconditional test builds two n x n kernels and nothing cubic; the conditional one
    # builds its two first (side by side), then factors them.
    kernels = seconds(x, y)
    whole = seconds(x, y, z)
    print(f"timed {kernels:.4f} {whole:.4f}", flush=True)
    start = time.perf_counter()
    try:
        kci_test(x, y, z, kernel_width="empirical")
    except KeyboardInterrupt:
        print(f"interrupted {time.perf_counter() - start:.2f}", flush=True)
        sys.exit(0)
    print(f"finished {time.perf_counter() - start:.2f}", flush=True)
    """
)

# The longest a stop may take, as a share of the uninterrupted test timed in the same child (so
# the machine's load cancels out). Between two polls lies one 128-column panel of a factorisation
# or one 256-column block of a solve or product, each under 1% of the test at n = 6000; the
# factorisations alone are about a fifth of it, so a build that does not poll inside them takes
# several times this bound when the signal lands there.
STOP_WITHIN_SHARE = 0.05


def test_sigint_inside_the_factorisations_stops_within_a_panel():
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    try:
        assert child.stdout is not None
        timed = child.stdout.readline().split()
        assert timed and timed[0] == "timed", (timed, child.stderr.read() if child.stderr else "")
        kernels, whole = float(timed[1]), float(timed[2])
        # Once the two kernels are built (the unconditional test's time, which builds them one
        # after the other), the factorisations run.
        time.sleep(kernels)
        child.send_signal(signal.SIGINT)
        sent = time.perf_counter()
        out, err = child.communicate(timeout=600)
        waited = time.perf_counter() - sent
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert out.startswith("interrupted"), (out, err)
    assert waited < STOP_WITHIN_SHARE * whole, (
        f"took {waited:.2f} s after SIGINT to stop, {waited / whole:.1%} of the uninterrupted test's {whole:.1f} s "
        f"(bound {STOP_WITHIN_SHARE:.0%}; kernels {kernels:.1f} s; {out.strip()})"
    )
