"""Peak memory of single tests and sweeps against the memory guard's estimate.

Each case runs in a fresh subprocess: the peak resident set is reset (``/proc/self/clear_refs``)
after the data are made, the call runs, and the growth of the peak over the resident set before
the call is its measured peak. The guard's estimate comes from the same call under
``FOCUS_RS_MEMORY_BYTES=1``, whose TooLargeError states the bytes it needs. The estimate must
be an upper bound of the measured peak.

    PYTHONPATH=python python3 benches/bench_memory_guard.py
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

CASES: dict[str, str] = {
    "exact empirical n=1500 d_z=2": (
        "x, y, z = r.normal(size=(1500, 1)), r.normal(size=(1500, 1)), r.normal(size=(1500, 2))\n"
        "call = lambda: focus_rs.kci_test(x, y, z, kernel_width='empirical', exact_reference=True, n_jobs=1)\n"
    ),
    "exact spectral n=1200 d_z=2": (
        "x, y, z = r.normal(size=(1200, 1)), r.normal(size=(1200, 1)), r.normal(size=(1200, 2))\n"
        "call = lambda: focus_rs.kci_test(x, y, z, kernel_width='empirical', exact_reference=True,"
        " null='spectral', null_samples=1000, n_jobs=1)\n"
    ),
    "default n=1500 d_z=3": (
        "x, y, z = r.normal(size=(1500, 1)), r.normal(size=(1500, 1)), r.normal(size=(1500, 3))\n"
        "call = lambda: focus_rs.kci_test(x, y, z, n_jobs=1)\n"
    ),
    "gp n=1500 d_z=3": (
        "x, y, z = r.normal(size=(1500, 1)), r.normal(size=(1500, 1)), r.normal(size=(1500, 3))\n"
        "call = lambda: focus_rs.kci_test(x, y, z, kernel_width='gp', n_jobs=1)\n"
    ),
    "gp n=400 d_z=1000": (
        "x, y, z = r.normal(size=(400, 1)), r.normal(size=(400, 1)), r.normal(size=(400, 1000))\n"
        "call = lambda: focus_rs.kci_test(x, y, z, kernel_width='gp', n_jobs=1)\n"
    ),
    "gp n=8 d_z=6000": (
        "x, y, z = r.normal(size=(8, 1)), r.normal(size=(8, 1)), r.normal(size=(8, 6000))\n"
        "call = lambda: focus_rs.kci_test(x, y, z, kernel_width='gp', n_jobs=1)\n"
    ),
    "spectral unconditional n=1500": (
        "x, y = r.normal(size=(1500, 1)), r.normal(size=(1500, 1))\n"
        "call = lambda: focus_rs.kci_test(x, y, null='spectral', null_samples=1000, n_jobs=1)\n"
    ),
    "spectral n=1500 d_z=2": (
        "x, y, z = r.normal(size=(1500, 1)), r.normal(size=(1500, 1)), r.normal(size=(1500, 2))\n"
        "call = lambda: focus_rs.kci_test(x, y, z, kernel_width='empirical', null='spectral',"
        " null_samples=1000, n_jobs=1)\n"
    ),
    "discover exact n=1000 3+1 columns, 1 job": (
        "s, a = r.normal(size=(1000, 3)), r.normal(size=(1000, 1))\n"
        "ns = s + 0.1 * r.normal(size=(1000, 3))\n"
        "opts = focus_rs.DiscoverOptions(n_jobs=1, kernel_width='empirical')\n"
        "call = lambda: focus_rs._core.discover(s, a, ns, opts, None, focus_rs.KCIOptions(exact_reference=True))\n"
    ),
    "discover n=600 3+1 columns, 1 job": (
        "s, a = r.normal(size=(600, 3)), r.normal(size=(600, 1))\n"
        "call = lambda: focus_rs.discover_structure(s, a, s + 0.1 * r.normal(size=(600, 3)), n_jobs=1)\n"
    ),
}

RUN = """
import os, resource, numpy as np, focus_rs
r = np.random.default_rng(0)
{case}
# Load the core's code and start its thread pools before measuring: a small call of each kind.
w = r.normal(size=(60, 3))
focus_rs.kci_test(w[:, 0], w[:, 1], w[:, 2], n_jobs=1)
focus_rs.discover_structure(w[:, :2], w[:, 2:], w[:, :2], n_jobs=1)
if "BENCH_MEMORY_FIGURE" in os.environ:
    os.environ["FOCUS_RS_MEMORY_BYTES"] = os.environ["BENCH_MEMORY_FIGURE"]


def field(name):
    for line in open('/proc/self/status'):
        if line.startswith(name):
            return int(line.split()[1]) * 1024
before = field('VmRSS:')
with open('/proc/self/clear_refs', 'w') as f:
    f.write('5')
try:
    call()
    print('PEAK', field('VmHWM:') - before)
except focus_rs.TooLargeError as error:
    print('TOOLARGE', error)
"""


def run(case: str, memory: str | None) -> str:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.pop("FOCUS_RS_MEMORY_BYTES", None)
    if memory is not None:
        env["BENCH_MEMORY_FIGURE"] = memory
    done = subprocess.run(
        [sys.executable, "-c", RUN.format(case=case)], capture_output=True, text=True, env=env, timeout=900
    )
    if done.returncode != 0:
        raise RuntimeError(done.stderr[-2000:])
    return done.stdout


def main() -> None:
    rows = []
    for name, case in CASES.items():
        estimate_text = run(case, "1")
        found = re.search(r"needs about ([0-9.]+) GiB", estimate_text)
        estimate = float(found.group(1)) * (1 << 30) if found else float("nan")
        peak = int(re.search(r"PEAK (\d+)", run(case, None)).group(1))  # type: ignore[union-attr]
        rows.append({"case": name, "peak_mib": peak / 2**20, "estimate_mib": estimate / 2**20})
        print(f"{name:40s} peak {peak / 2**20:9.1f} MiB  estimate {estimate / 2**20:9.1f} MiB", flush=True)
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
