"""Ctrl-C inside one large exact test: the block linear algebra of a single n = 6000 conditional KCI
test (the z factorisation, the blocked solves and products of R K R) polls the interrupt between
row and column blocks, so SIGINT stops it within seconds instead of after the whole n^3 product."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

# About 1.7 GB and a minute of CPU on two quiet cores: in the nightly command (`-m slow`).
pytestmark = [pytest.mark.skipif(os.name != "posix", reason="sends SIGINT to a child process"), pytest.mark.slow]

CHILD = textwrap.dedent(
    """
    import sys
    import time

    import numpy as np

    from focus_rs import kci_test

    rng = np.random.default_rng(0)
    n = 6000
    z = rng.normal(size=(n, 3))
    x = np.sin(z[:, :1]) + 0.3 * rng.normal(size=(n, 1))
    y = np.tanh(z[:, 1:2]) + 0.3 * rng.normal(size=(n, 1))
    print("ready", flush=True)
    start = time.perf_counter()
    try:
        kci_test(x, y, z, kernel_width="empirical")
    except KeyboardInterrupt:
        print(f"interrupted {time.perf_counter() - start:.2f}", flush=True)
        sys.exit(0)
    print(f"finished {time.perf_counter() - start:.2f}", flush=True)
    """
)

# Seconds between the start of the test and SIGINT: past the kernels, inside the n^3 work
# (the uninterrupted test takes tens of seconds on two cores).
SIGNAL_AFTER = 3.0
# The longest wait from SIGINT to the exit on two quiet cores: one block of a solve, or one
# Cholesky factorisation of an n x n kernel (a single faer call, not split into polled blocks).
STOP_WITHIN = 8.0


def _stop_bound():
    """STOP_WITHIN stretched by the share of a core this process gets on a loaded machine."""
    return STOP_WITHIN * max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))


def test_sigint_stops_one_large_exact_test_within_seconds():
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        time.sleep(SIGNAL_AFTER)
        child.send_signal(signal.SIGINT)
        sent = time.perf_counter()
        out, err = child.communicate(timeout=600)
        waited = time.perf_counter() - sent
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert out.startswith("interrupted"), (out, err)
    bound = _stop_bound()
    assert waited < bound, f"took {waited:.1f} s after SIGINT to stop (bound {bound:.0f} s; {out.strip()})"
