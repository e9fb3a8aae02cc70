"""The memory guard counts every allocation of a test that grows faster than the data (n x n
matrices, the GP fit's pairwise arrays, the GP index fit's d_z x d_z Gram matrix) before any work,
so a test that would not fit is refused with TooLargeError instead of aborting the interpreter.

The memory figure is injected (FOCUS_RS_MEMORY_BYTES), so the checks do not depend on the host;
the one probe under a real address-space limit runs in a subprocess.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

from focus_rs import TooLargeError, kci_test


def _budget_for(need: float) -> str:
    """An injected memory figure whose usable part (the guard keeps a fifth back) is `need` bytes."""
    return str(int(need / 0.8))


def test_the_gp_index_fit_of_a_wide_z_counts_its_gram_matrix(monkeypatch):
    # Eight rows and 6000 columns of z: the index fit's z^T z is 6000 x 6000 (288 MB), by far the
    # test's largest allocation; the n x n matrices and the fit's pairwise arrays are a few MB.
    rng = np.random.default_rng(0)
    z = rng.normal(size=(8, 6000))
    x, y = z[:, :1] + rng.normal(size=(8, 1)), rng.normal(size=(8, 1))
    monkeypatch.setenv("FOCUS_RS_MEMORY_BYTES", _budget_for(200e6))
    with pytest.raises(TooLargeError, match="6000 conditioning columns"):
        kci_test(x, y, z, kernel_width="gp")
    # The same data under a fixed width build no such matrix and fit in the same figure.
    assert 0.0 <= kci_test(x, y, z, kernel_width="empirical").pvalue <= 1.0


PEAK_CHILD = """
import os, re, numpy as np, focus_rs
rng = np.random.default_rng(1)
x, y, z = rng.normal(size=(1200, 1)), rng.normal(size=(1200, 1)), rng.normal(size=(1200, 2))
options = dict(kernel_width="empirical", exact_reference=True, n_jobs=1)
focus_rs.kci_test(x[:60], y[:60], z[:60], **options)  # the core's code and threads, before measuring


def field(name):
    return next(int(line.split()[1]) * 1024 for line in open("/proc/self/status") if line.startswith(name))


os.environ["FOCUS_RS_MEMORY_BYTES"] = "1"
try:
    focus_rs.kci_test(x, y, z, **options)
except focus_rs.TooLargeError as error:
    estimate = float(re.search(r"needs about ([0-9.]+) GiB", str(error)).group(1)) * 2**30
del os.environ["FOCUS_RS_MEMORY_BYTES"]
before = field("VmRSS:")
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")  # resets the peak resident set to the current one
focus_rs.kci_test(x, y, z, **options)
print(estimate, field("VmHWM:") - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the peak resident set through /proc")
def test_the_exact_route_needs_no_more_than_the_guard_counts():
    # The exact-reference route's explicit R, R K R products and eigen-reconstructions: the
    # growth of the peak resident set stays under the guard's figure (measured: 99 to 122 MiB
    # against 10 matrices of 1200 x 1200 and the fixed overhead, 142 MiB; the build that copied
    # R for its detached products and counted 10 matrices alone: 146 MiB against 113).
    env = {k: v for k, v in os.environ.items() if k != "FOCUS_RS_MEMORY_BYTES"}
    done = subprocess.run([sys.executable, "-c", PEAK_CHILD], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    estimate, peak = (float(v) for v in done.stdout.split())
    assert peak <= estimate, f"peak {peak / 2**20:.1f} MiB above the guard's {estimate / 2**20:.1f} MiB"


# (rows, z columns, `ulimit -v` in KiB): the GP fit's pairwise arrays of a 1000-wide z (0.6 GB),
# and the index fit's Gram matrix of an 8000-wide z (512 MB), each beyond what the limit leaves.
ADDRESS_SPACE_CASES = [(400, 1000, 500_000), (8, 8000, 600_000)]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the limit through /proc and getrlimit")
@pytest.mark.parametrize("rows, z_columns, limit_kib", ADDRESS_SPACE_CASES)
def test_an_address_space_limit_gives_too_large_instead_of_an_abort(rows, z_columns, limit_kib):
    # Under `ulimit -v` the allocation itself would fail inside the core: an abort (SIGABRT), or
    # an allocation panic turned into a vaguer TooLargeError. The guard reads RLIMIT_AS and
    # refuses first, its message naming the limit.
    script = (
        "import numpy as np, focus_rs\n"
        "rng = np.random.default_rng(0)\n"
        f"z = rng.normal(size=({rows}, {z_columns}))\n"
        "try:\n"
        f"    focus_rs.kci_test(z[:, :1], rng.normal(size=({rows}, 1)), z, kernel_width='gp')\n"
        "except focus_rs.TooLargeError as error:\n"
        "    print('TooLargeError', error)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "FOCUS_RS_MEMORY_BYTES"}
    done = subprocess.run(
        ["bash", "-c", f'ulimit -v {limit_kib} && exec {sys.executable} -c "$0"', script],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    assert "TooLargeError" in done.stdout and "ulimit -v" in done.stdout, done.stdout
