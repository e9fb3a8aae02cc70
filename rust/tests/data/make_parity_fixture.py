"""Writes parity_fixture.txt: causal-learn 0.1.4.8 KCI results on data that rust/tests/parity.rs
regenerates bit-for-bit (SplitMix64 uniforms, same formulas). Run from this folder:
    OMP_NUM_THREADS=1 python3 make_parity_fixture.py
"""
import math

import numpy as np
from causallearn.utils.KCI.KCI import KCI_CInd, KCI_UInd

MASK = (1 << 64) - 1


class SplitMix:
    def __init__(self, seed):
        self.s = seed & MASK

    def next_u64(self):
        self.s = (self.s + 0x9E3779B97F4A7C15) & MASK
        z = self.s
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
        return z ^ (z >> 31)

    def uniform(self):
        return (self.next_u64() >> 11) * (1.0 / (1 << 53))


def make_case(seed, n, dx, dy, dz, dependent):
    """Columns filled row by row in the order z, noise-x, noise-y (as the Rust side)."""
    g = SplitMix(seed)
    z = np.zeros((n, dz))
    x = np.zeros((n, dx))
    y = np.zeros((n, dy))
    for r in range(n):
        for c in range(dz):
            z[r, c] = 2.0 * g.uniform() - 1.0
        zs = sum(z[r, :]) if dz else 0.0
        ex = [g.uniform() - 0.5 for _ in range(dx)]
        ey = [g.uniform() - 0.5 for _ in range(dy)]
        for c in range(dx):
            x[r, c] = math.sin(1.3 * zs + c) + 0.5 * ex[c]
        for c in range(dy):
            y[r, c] = math.cos(0.9 * zs - c) + 0.5 * ey[c] + (0.25 * ex[0] if dependent else 0.0)
    return x, y, z


CASES = [  # seed, n, dx, dy, dz, dependent
    (1, 150, 1, 1, 0, True),
    (2, 300, 2, 2, 0, False),
    (3, 1300, 1, 1, 0, False),
    (4, 150, 1, 1, 1, False),
    (5, 250, 2, 1, 2, True),
    (6, 400, 1, 2, 3, False),
    (7, 600, 1, 1, 4, True),
    (8, 800, 1, 1, 5, False),
    (9, 1000, 1, 1, 6, False),
    (10, 1300, 1, 1, 2, True),
]

with open("parity_fixture.txt", "w") as f:
    f.write("# seed n dx dy dz dependent statistic pvalue  (causal-learn 0.1.4.8, default arguments)\n")
    for seed, n, dx, dy, dz, dep in CASES:
        x, y, z = make_case(seed, n, dx, dy, dz, dep)
        if dz == 0:
            p, s = KCI_UInd().compute_pvalue(x, y)
        else:
            p, s = KCI_CInd().compute_pvalue(x, y, z)
        f.write(f"{seed} {n} {dx} {dy} {dz} {int(dep)} {float(s)!r} {float(p)!r}\n")
        print(seed, n, dz, s, p, flush=True)
