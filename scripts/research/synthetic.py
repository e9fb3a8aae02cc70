"""Seeded synthetic data for the calibration and structure-accuracy scripts, and a NumPy
prototype of the conditional KCI variants that were compared when choosing the default.

Everything takes an explicit ``numpy.random.Generator``; nothing touches global RNG state.

Two kinds of data:

* ``ci_triple``: one (x, y, z) conditional-independence problem with a correlated,
  nonlinearly acting z (null: x and y independent given z; alternative: y also depends on x).
* ``temporal_system``: a seeded FOCUS-style transition system with a known (n_x x n_s) causal
  graph, nonlinear transitions, near-identity targets (p' = p + v dt) and a policy whose action
  depends on the state (so the inputs are correlated).

The prototype (``prototype_kci``) is NOT the shipped test (that is ``focus_rs.kci_test``); it
exists so the variants could be measured before the Rust binding existed, and so a variant the
core does not offer can still be reproduced.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg as sla
from scipy import optimize, stats

# ---------------------------------------------------------------------------------------------
# Conditional-independence triples
# ---------------------------------------------------------------------------------------------


def correlated_normal(rng: np.random.Generator, n: int, d: int, rho: float = 0.5) -> np.ndarray:
    """n draws of a d-dimensional standard normal with Toeplitz correlation rho^|i-j|."""
    cov = rho ** np.abs(np.subtract.outer(np.arange(d), np.arange(d)))
    return rng.standard_normal((n, d)) @ np.linalg.cholesky(cov).T


def ci_triple(
    rng: np.random.Generator, n: int, d_z: int, *, dependence: float = 0.0, scenario: str = "nonlinear"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One conditional-independence problem; x and y are (n, 1), z is (n, d_z).

    scenario "nonlinear": x and y are different nonlinear functions of several (correlated)
    coordinates of z plus noise; every z column matters to at least one of them.
    scenario "identity": y = z_0 + small noise (the Toy-Car p' = p + v case: a target that is
    nearly a copy of a wide-range conditioning variable), x a nonlinear function of z.
    dependence > 0 adds dependence * sin(2 x) to y (the alternative).
    """
    if scenario not in ("nonlinear", "identity"):
        raise ValueError(f"scenario must be 'nonlinear' or 'identity', got {scenario!r}")
    z = correlated_normal(rng, n, d_z, 0.5)
    w_x = rng.normal(size=d_z) / np.sqrt(d_z)
    w_y = rng.normal(size=d_z) / np.sqrt(d_z)
    x = np.sin(1.5 * z @ w_x) + 0.5 * np.tanh(z[:, -1]) + 0.3 * rng.standard_normal(n)
    if scenario == "nonlinear":
        y = np.cos(1.2 * z @ w_y) + 0.3 * z[:, 0] ** 2 + 0.3 * rng.standard_normal(n)
    else:
        y = 3.0 * z[:, 0] + 0.1 * np.sin(z[:, min(1, d_z - 1)]) + 0.05 * rng.standard_normal(n)
    y = y + dependence * np.sin(2.0 * x)
    return x[:, None], y[:, None], z


# ---------------------------------------------------------------------------------------------
# Temporal systems with known graphs
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TemporalSystem:
    """Transitions of a synthetic system and its true (n_s + n_a, n_s) mask."""

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    true_mask: np.ndarray
    name: str


def _rollout(rng, n, n_s, n_a, reset, step, policy, horizon):
    states = np.empty((n, n_s))
    actions = np.empty((n, n_a))
    next_states = np.empty((n, n_s))
    s = reset(rng)
    t = 0
    for k in range(n):
        if t >= horizon:
            s, t = reset(rng), 0
        a = policy(rng, s)
        s_next = step(rng, s, a)
        states[k], actions[k], next_states[k] = s, a, s_next
        s, t = s_next, t + 1
    return states, actions, next_states


def temporal_system(rng: np.random.Generator, n: int, kind: str = "vehicle") -> TemporalSystem:
    """A seeded transition system with a known graph.

    kind "vehicle" (n_s = 5, n_a = 2), a small Toy-Car-like point mass:
      state (p_x, p_y, v_x, v_y, h), action (thrust, turn);
      p' = p + dt v (near identities, wide range), v' = 0.9 v + thrust * (cos h, sin h) * dt
      + noise, h' = h + turn * dt + noise; the policy steers towards the origin from (p, h)
      plus noise, so actions are correlated with the state.
    kind "chain" (n_s = 4, n_a = 1): sparse nonlinear couplings
      s0' = 0.8 s0 + 0.5 tanh(s1) + a, s1' = 0.7 s1 + 0.4 sin(s2), s2' = 0.9 s2 + 0.3 a s0 (clipped),
      s3' = 0.5 s3 + 0.5 s2^2 / (1 + s2^2), noise 0.1 each; policy a = -0.5 tanh(s0 + s3) + noise.
    """
    if kind == "vehicle":
        dt = 0.1
        n_s, n_a = 5, 2

        def reset(r):
            return np.array([r.uniform(-5, 5), r.uniform(-5, 5), r.normal(0, 0.5), r.normal(0, 0.5), r.uniform(-np.pi, np.pi)])

        def policy(r, s):
            goal_heading = np.arctan2(-s[1], -s[0])
            turn = np.clip(np.sin(goal_heading - s[4]) + r.normal(0, 0.7), -2, 2)
            thrust = np.clip(0.3 * np.hypot(s[0], s[1]) / 5 + r.normal(0, 0.8), -1.5, 1.5)
            return np.array([thrust, turn])

        def step(r, s, a):
            p = s[:2] + dt * s[2:4]
            v = 0.9 * s[2:4] + a[0] * dt * 3 * np.array([np.cos(s[4]), np.sin(s[4])]) + r.normal(0, 0.05, 2)
            h = s[4] + a[1] * dt * 3 + r.normal(0, 0.05)
            return np.array([p[0], p[1], v[0], v[1], h])

        mask = np.zeros((n_s + n_a, n_s), dtype=bool)
        mask[0, 0] = mask[2, 0] = True  # p_x' <- p_x, v_x
        mask[1, 1] = mask[3, 1] = True  # p_y' <- p_y, v_y
        mask[2, 2] = mask[4, 2] = mask[5, 2] = True  # v_x' <- v_x, h, thrust
        mask[3, 3] = mask[4, 3] = mask[5, 3] = True  # v_y' <- v_y, h, thrust
        mask[4, 4] = mask[6, 4] = True  # h' <- h, turn
        s, a, s2 = _rollout(rng, n, n_s, n_a, reset, step, policy, horizon=100)
        return TemporalSystem(s, a, s2, mask, "vehicle")
    if kind == "chain":
        n_s, n_a = 4, 1

        def reset(r):
            return r.normal(0, 1, n_s)

        def policy(r, s):
            return np.array([-0.5 * np.tanh(s[0] + s[3]) + r.normal(0, 0.5)])

        def step(r, s, a):
            e = r.normal(0, 0.1, n_s)
            return np.array([
                0.8 * s[0] + 0.5 * np.tanh(s[1]) + a[0] + e[0],
                0.7 * s[1] + 0.4 * np.sin(2 * s[2]) + e[1],
                0.9 * s[2] + 0.3 * np.clip(a[0] * s[0], -3, 3) + e[2],
                0.5 * s[3] + 0.5 * s[2] ** 2 / (1 + s[2] ** 2) + e[3],
            ])

        mask = np.zeros((n_s + n_a, n_s), dtype=bool)
        mask[0, 0] = mask[1, 0] = mask[4, 0] = True
        mask[1, 1] = mask[2, 1] = True
        mask[2, 2] = mask[0, 2] = mask[4, 2] = True
        mask[3, 3] = mask[2, 3] = True
        s, a, s2 = _rollout(rng, n, n_s, n_a, reset, step, policy, horizon=50)
        return TemporalSystem(s, a, s2, mask, "chain")
    raise ValueError(f"kind must be 'vehicle' or 'chain', got {kind!r}")


# ---------------------------------------------------------------------------------------------
# NumPy prototype of the conditional KCI variants
# ---------------------------------------------------------------------------------------------


def zscore(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    sd = a.std(axis=0, ddof=1)
    out = (a - a.mean(axis=0)) / np.where(sd > 0, sd, 1.0)
    out[:, sd == 0] = 0.0
    return out


def sqdist(a: np.ndarray) -> np.ndarray:
    g = a @ a.T
    d = np.diag(g)
    return np.maximum(d[:, None] + d[None, :] - 2 * g, 0.0)


def center(k: np.ndarray) -> np.ndarray:
    return k - k.mean(0)[None, :] - k.mean(1)[:, None] + k.mean()


def _gp_nll(theta, sq_dims, y):
    """Scaled GP NLL and gradient, the same model as rust/src/gp.rs."""
    d_z = sq_dims.shape[0]
    n, d = y.shape
    inv_ls2 = np.exp(-2 * theta[:d_z])
    signal, noise = np.exp(theta[d_z]), np.exp(theta[d_z + 1])
    e = np.exp(-0.5 * np.tensordot(inv_ls2, sq_dims, axes=1))
    k = signal * e + (noise + 1e-10) * np.eye(n)
    try:
        c = sla.cho_factor(k, lower=True)
    except np.linalg.LinAlgError:
        return np.inf, np.zeros_like(theta)
    alpha = sla.cho_solve(c, y)
    logdet = 2 * np.log(np.diag(c[0])).sum()
    f = 0.5 * d * logdet + 0.5 * np.sum(y * alpha) + 0.5 * n * d * np.log(2 * np.pi)
    kinv = sla.cho_solve(c, np.eye(n))
    w = d * kinv - alpha @ alpha.T
    we = w * e
    g = np.empty_like(theta)
    g[:d_z] = 0.5 * signal * np.tensordot(sq_dims, we, axes=([1, 2], [0, 1])) * inv_ls2
    g[d_z] = 0.5 * signal * we.sum()
    g[d_z + 1] = 0.5 * noise * np.trace(w)
    return f / (n * d), g / (n * d)


def gp_fit(z: np.ndarray, targets: np.ndarray, *, max_fit: int, seed: int) -> tuple[np.ndarray, float, float]:
    """ARD GP hyperparameters (lengthscales, signal, noise) in target units; mirrors gp.rs."""
    n, d_z = z.shape
    rows = np.sort(np.random.default_rng(seed).choice(n, max_fit, replace=False)) if n > max_fit else np.arange(n)
    zs = z[rows]
    y = targets[rows] - targets[rows].mean(0)
    scale = np.mean(y**2)
    if scale <= 1e-300:
        return np.full(d_z, 1e2), 1e-3, 1e-10
    y = y / np.sqrt(scale)
    sq_dims = (zs[None, :, :] - zs[:, None, :]).transpose(2, 0, 1) ** 2
    md = np.median(np.sqrt(sq_dims.sum(0))[np.triu_indices(len(rows), 1)])
    bounds = [(np.log(1e-2), np.log(1e2))] * d_z + [(np.log(1e-3), np.log(1e3)), (np.log(1e-10), np.log(10))]
    best = None
    for ls, noise in ((md, 0.1), (0.25 * md, 0.01)):
        x0 = np.r_[np.full(d_z, np.log(max(ls, 1e-2))), 0.0, np.log(noise)]
        res = optimize.minimize(_gp_nll, x0, args=(sq_dims, y), jac=True, method="L-BFGS-B", bounds=bounds,
                                options={"maxiter": 100})
        if best is None or res.fun < best.fun:
            best = res
    th = best.x
    return np.exp(th[:d_z]), float(np.exp(th[d_z]) * scale), float(np.exp(th[d_z + 1]) * scale)


def kpca_targets(kc: np.ndarray, max_targets: int | None = None) -> np.ndarray:
    """causal-learn's GP targets: top eigenvectors of the centred kernel, scaled."""
    n = kc.shape[0]
    w, v = np.linalg.eigh(0.5 * (kc + kc.T))
    idx = np.argsort(-w)[: int(min(400, n // 4, max_targets or n))]
    w, v = w[idx], v[:, idx]
    keep = w > w.max() * 1e-5
    w, v = w[keep], v[:, keep]
    return 2 * np.sqrt(n) * v * np.sqrt(w) / np.sqrt(w[0])


def ard_kernel(z, ls, signal):
    zs = z / ls
    return signal * np.exp(-0.5 * sqdist(zs))


def empirical_theta(n: int, d_z: int) -> float:
    w = 1.2 if n < 200 else (0.7 if n < 1200 else 0.4)
    return 1.0 / (w**2 * d_z)


def gamma_pvalue(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    stat = float(np.sum(a * b))
    mean = float(np.sum(np.diag(a) * np.diag(b)))
    var = 2.0 * float(np.sum((a * b) ** 2))
    return float(stats.gamma.sf(stat, mean**2 / var, scale=var / mean)), stat


def prototype_kci(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, *, method: str = "empirical", max_fit: int = 400, seed: int = 0,
    noise_floor: float = 0.0, max_targets: int | None = None, verbose: bool = False,
) -> float:
    """Gamma p-value of a conditional KCI variant.

    method:
      "empirical"  the reference (causal-learn's rule): fixed widths, centred Kz, epsilon = 1e-3.
      "gp_cl"      causal-learn use_gp semantics: GP on z fitted to the kernel-PCA targets of
                   Kx (on [x, z/2]) and of Ky separately; R = eps (Kz + eps I)^-1, Kz uncentred.
      "gp_raw"     GP fitted to the raw z-scored x and y columns (x alone, not [x, z/2]),
                   one GP per side; widths of Kx, Ky empirical.
      "gp_raw_x"   as gp_raw but Kx is on x alone (no z/2 augmentation).
    noise_floor: lower bound on the learned eps as a fraction of the target variance.
    """
    x, y, z = zscore(x), zscore(y), zscore(z)
    n, d_z = z.shape
    th = empirical_theta(n, d_z)
    xaug = np.hstack([x, 0.5 * z])
    kx = center(np.exp(-0.5 * th * sqdist(xaug if method != "gp_raw_x" else x)))
    ky = center(np.exp(-0.5 * th * sqdist(y)))
    eye = np.eye(n)

    def residual_op(kz, eps):
        c = sla.cho_factor(kz + eps * eye, lower=True)
        return eps * sla.cho_solve(c, eye)

    if method == "empirical":
        r = residual_op(center(np.exp(-0.5 * th * sqdist(z))), 1e-3)
        return gamma_pvalue(r @ kx @ r, r @ ky @ r)[0]
    ops = []
    for side, kc in (("x", kx), ("y", ky)):
        if method == "gp_cl":
            targets = kpca_targets(kc, max_targets)
        else:
            targets = x if side == "x" else y
        ls, signal, noise = gp_fit(z, targets, max_fit=max_fit, seed=seed)
        tvar = float(np.mean((targets - targets.mean(0)) ** 2))
        eps = max(noise, noise_floor * tvar)
        if verbose:
            print(side, "targets", targets.shape[1], "ls", np.round(ls, 3), "signal/tvar", round(signal / tvar, 4),
                  "noise/tvar", round(noise / tvar, 5))
        ops.append(residual_op(ard_kernel(z, ls, signal), eps))
    rx, ry = ops
    return gamma_pvalue(rx @ kx @ rx, ry @ ky @ ry)[0]
