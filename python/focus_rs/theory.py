r"""A numerical check of the spurious-variable theory behind FOCUS, in its one-dimensional linear case.

Setting
-------
One causal input x_c and one spurious input x_s predict a target y:

    y   = b x_c + e_c,           |e_c| <= eps_c, E[e_c] = 0, e_c independent of x_c
    x_s = g x_c + e_s            (training data only; Var x_c = s_c^2, Var e_s = s_s^2)

b is the true causal coefficient, g != 0 ties the spurious input to the causal one in the training
data. At test time x_s keeps its marginal distribution but is drawn independently of x_c (the
distribution shift that a behaviour policy's data hides): the coefficient a model puts on x_s
then only adds error.

Why the spurious input gets weight
----------------------------------
On the training data every predictor (b - l g) x_c + l x_s, for any l, has the same expected error
as the causal predictor b x_c up to the term l e_s, whose mean is zero: when s_s is small the
training data cannot tell them apart. Ridge regression picks one of them. With the penalty
k ||beta||^2 on the per-sample squared error, its solution is (S + k I)^{-1} c, where S is the
input covariance and c the input-target covariance:

    S = [[s_c^2, g s_c^2], [g s_c^2, g^2 s_c^2 + s_s^2]],   c = [b s_c^2, b g s_c^2].

Inverting the 2 x 2 matrix gives the weight on the spurious input, l(k):

    l(k) = s_c^2 b g k / (s_c^2 s_s^2 + s_c^2 g^2 k + s_c^2 k + s_s^2 k + k^2),

and the weight on the causal input b s_c^2 (s_s^2 + k) / det (ridge shrinks it too, so the fit is
of the form above only in its spurious part). `lambda_of_k` is this expression; it holds for any k.

The lambda lemma
----------------
Hoerl and Kennard's ridge constant is k = sigma^2 / beta^2 (noise variance over squared
coefficient); the FOCUS analysis plugs in the spurious noise variance and the causal coefficient,
k = s_s^2 / b^2 (`hoerl_kennard_k`). Substituting and dividing by s_c^2:

    l = b g / (b^2 + g^2 + 1 + (s_s^2 / s_c^2) (1 + 1 / b^2))          (`lambda_lemma`)

The smaller s_s^2 (the stronger the training correlation), the larger |l|. And |l| < 1/2: the
denominator is at least b^2 + g^2 + 1 > b^2 + g^2 >= 2 |b g|, whatever the signs of b and g.
(The half bound relies on this k; a small k chosen otherwise can give |l(k)| close to
|b g| / (g^2 + 1), which exceeds 1/2 when |b| is large.)

The classical, data-driven Hoerl-Kennard constant is k = p s^2 / ||beta_OLS||^2 with s^2 the
residual variance of the least-squares fit and p = 2 inputs (`hoerl_kennard_k_estimate`); with
it the spurious weight is l(k) of that k, not the lemma's closed form.

The prediction-error bound under the shift
------------------------------------------
Take the predictor (b - l g) x_c + l x_s of the lemma's family. Its error on any sample is

    y - y_hat = e_c - l (x_s - g x_c),   so   |y_hat - y| <= X_max |l| (|g| + 1) + eps_c

when every input satisfies |x| <= X_max. This holds sample by sample, so also in expectation on
the test distribution, where x_s - g x_c no longer shrinks to the small e_s: the excess error of
the spurious predictor over the causal one grows with |l|, hence with the training correlation.
For the ridge fit itself the causal weight is also shrunk; its error obeys the same bound plus
X_max |w_c - (b - l g)| for its causal weight w_c.

`check_spurious_theorem` simulates one setting (bounded uniform inputs and noises, seeded), fits
ridge with the lemma's k, and returns the fitted and predicted weights and the test errors beside
their bounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "SpuriousDensityPoint",
    "SpuriousCheck",
    "SpuriousSetting",
    "car_policy_evaluation_error",
    "check_spurious_theorem",
    "spurious_density",
    "hoerl_kennard_k",
    "hoerl_kennard_k_estimate",
    "lambda_lemma",
    "lambda_of_k",
    "ridge_fit",
    "simulate_spurious",
    "spurious_error_bound",
]


def lambda_of_k(k: float, beta: float, gamma: float, var_cau: float, var_spu: float) -> float:
    """Population ridge weight on the spurious input for ridge constant `k` (any k > 0)."""
    det = var_cau * var_spu + var_cau * gamma**2 * k + var_cau * k + var_spu * k + k**2
    return var_cau * beta * gamma * k / det


def hoerl_kennard_k(beta: float, var_spu: float) -> float:
    """The lemma's ridge constant: Hoerl-Kennard's sigma^2 / beta^2 with the spurious noise variance."""
    if beta == 0:
        raise ValueError("beta must be non-zero (the Hoerl-Kennard constant divides by beta^2)")
    return var_spu / beta**2


def lambda_lemma(beta: float, gamma: float, var_cau: float, var_spu: float) -> float:
    """The lambda lemma's closed form (ridge with `hoerl_kennard_k`); |value| < 1/2 always."""
    if beta == 0:
        raise ValueError("beta must be non-zero")
    return beta * gamma / (beta**2 + gamma**2 + 1.0 + (var_spu / var_cau) * (1.0 + 1.0 / beta**2))


def spurious_error_bound(lam: float, gamma: float, x_max: float, eps_cau: float) -> float:
    """The Spurious Theorem's bound on |y_hat - y| for the predictor (b - lam g) x_c + lam x_s."""
    return x_max * abs(lam) * (abs(gamma) + 1.0) + eps_cau


def ridge_fit(x: np.ndarray, y: np.ndarray, k: float) -> np.ndarray:
    """Ridge weights minimising mean((x w - y)^2) + k ||w||^2 (no intercept: the data are centred)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or y.shape != (x.shape[0],):
        raise ValueError(f"x must be (n, p) and y (n,), got {x.shape} and {y.shape}")
    if not k >= 0:
        raise ValueError(f"k must be >= 0, got {k}")
    n = x.shape[0]
    gram = x.T @ x / n + k * np.eye(x.shape[1])
    return np.linalg.solve(gram, x.T @ y / n)


def hoerl_kennard_k_estimate(x: np.ndarray, y: np.ndarray) -> float:
    """Classical Hoerl-Kennard constant p s^2 / ||w_OLS||^2 from data (per-sample penalty scale)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n, p = x.shape
    if n <= p:
        raise ValueError(f"need more rows than inputs, got {n} rows for {p} inputs")
    weights, *_ = np.linalg.lstsq(x, y, rcond=None)
    residual_variance = float(np.sum((y - x @ weights) ** 2) / (n - p))
    return p * residual_variance / float(weights @ weights)


@dataclass(frozen=True)
class SpuriousSetting:
    """One simulated case. Inputs and noises are uniform, so every value is bounded.

    beta: causal coefficient b; gamma: g in x_s = g x_c + e_s (training data).
    var_cau: Var x_c; var_spu: Var e_s (smaller = stronger training correlation).
    eps_cau: half-width of the target noise e_c (|e_c| <= eps_cau).
    n_train, n_test: sample sizes; seed: seed of the simulation.
    """

    beta: float = 1.0
    gamma: float = 1.0
    var_cau: float = 1.0
    var_spu: float = 0.05
    eps_cau: float = 0.1
    n_train: int = 20_000
    n_test: int = 20_000
    seed: int = 0

    def __post_init__(self) -> None:
        if self.beta == 0 or self.gamma == 0:
            raise ValueError("beta and gamma must be non-zero (no causal effect or no spurious tie otherwise)")
        if not (self.var_cau > 0 and self.var_spu > 0 and self.eps_cau >= 0):
            raise ValueError("var_cau and var_spu must be > 0 and eps_cau >= 0")
        if self.n_train < 3 or self.n_test < 1:
            raise ValueError("n_train must be >= 3 and n_test >= 1")

    @classmethod
    def from_correlation(
        cls, rho: float, *, beta: float = 1.0, var_cau: float = 1.0, var_x_spu: float = 1.0, **fields: Any
    ) -> SpuriousSetting:
        """The setting whose training correlation of x_c and x_s is `rho` (0 < |rho| < 1), Var x_s fixed.

        Keeping the spurious input's variance fixed makes settings of different correlation
        comparable: only the tie to x_c changes, not the scale of x_s.
        """
        if not 0.0 < abs(rho) < 1.0:
            raise ValueError(f"rho must satisfy 0 < |rho| < 1, got {rho}")
        gamma = rho * math.sqrt(var_x_spu / var_cau)
        return cls(beta=beta, gamma=gamma, var_cau=var_cau, var_spu=(1.0 - rho**2) * var_x_spu, **fields)

    @property
    def correlation(self) -> float:
        """Training correlation of x_c and x_s."""
        return self.gamma * math.sqrt(self.var_cau) / math.sqrt(self.gamma**2 * self.var_cau + self.var_spu)


def _uniform(rng: np.random.Generator, variance: float, size: int) -> np.ndarray:
    half_width = math.sqrt(3.0 * variance)  # Var U(-w, w) = w^2 / 3
    return rng.uniform(-half_width, half_width, size)


def simulate_spurious(setting: SpuriousSetting) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x_train, y_train, x_test, y_test); columns (x_c, x_s). At test time x_s is independent of x_c."""
    rng = np.random.Generator(np.random.PCG64(setting.seed))
    s = setting

    def draw(n: int, tied: bool) -> tuple[np.ndarray, np.ndarray]:
        x_cau = _uniform(rng, s.var_cau, n)
        # At test time x_s is built from an independent copy of x_c: same marginal, no tie to x_c.
        source = x_cau if tied else _uniform(rng, s.var_cau, n)
        x_spu = s.gamma * source + _uniform(rng, s.var_spu, n)
        y = s.beta * x_cau + rng.uniform(-s.eps_cau, s.eps_cau, n)
        return np.column_stack([x_cau, x_spu]), y

    x_train, y_train = draw(s.n_train, tied=True)
    x_test, y_test = draw(s.n_test, tied=False)
    return x_train, y_train, x_test, y_test


@dataclass(frozen=True)
class SpuriousCheck:
    """Outcome of `check_spurious_theorem` for one setting.

    k: the lemma's ridge constant; weights: fitted ridge weights (causal, spurious).
    lambda_fitted: the fitted spurious weight; lambda_formula: the lemma's closed form.
    x_max: largest |input| on the test set.
    lemma_predictor_max_error: max test |y_hat - y| of (b - l g) x_c + l x_s with l = lambda_fitted.
    lemma_bound: the theorem's bound for that predictor.
    ridge_max_error, ridge_bound: the same for the fitted ridge weights (bound plus the shrinkage term).
    ridge_mean_error, causal_mean_error: mean test |y_hat - y| of the ridge fit and of b x_c.
    """

    setting: SpuriousSetting
    k: float
    weights: tuple[float, float]
    lambda_fitted: float
    lambda_formula: float
    x_max: float
    lemma_predictor_max_error: float
    lemma_bound: float
    ridge_max_error: float
    ridge_bound: float
    ridge_mean_error: float
    causal_mean_error: float


def check_spurious_theorem(setting: SpuriousSetting) -> SpuriousCheck:
    """Simulate `setting`, fit ridge with the lemma's k, and compare with the lemma and the theorem."""
    s = setting
    x_train, y_train, x_test, y_test = simulate_spurious(s)
    k = hoerl_kennard_k(s.beta, s.var_spu)
    w_cau, w_spu = (float(v) for v in ridge_fit(x_train, y_train, k))
    x_max = float(np.max(np.abs(x_test)))
    lam = w_spu
    lemma_prediction = (s.beta - lam * s.gamma) * x_test[:, 0] + lam * x_test[:, 1]
    ridge_prediction = x_test @ np.array([w_cau, w_spu])
    lemma_bound = spurious_error_bound(lam, s.gamma, x_max, s.eps_cau)
    shrinkage = x_max * abs(w_cau - (s.beta - lam * s.gamma))
    return SpuriousCheck(
        setting=s,
        k=k,
        weights=(w_cau, w_spu),
        lambda_fitted=lam,
        lambda_formula=lambda_lemma(s.beta, s.gamma, s.var_cau, s.var_spu),
        x_max=x_max,
        lemma_predictor_max_error=float(np.max(np.abs(lemma_prediction - y_test))),
        lemma_bound=lemma_bound,
        ridge_max_error=float(np.max(np.abs(ridge_prediction - y_test))),
        ridge_bound=lemma_bound + shrinkage,
        ridge_mean_error=float(np.mean(np.abs(ridge_prediction - y_test))),
        causal_mean_error=float(np.mean(np.abs(s.beta * x_test[:, 0] - y_test))),
    )


# ---------------------------------------------------------------------------------------------
# The RL bound on the car: policy-evaluation error against the spurious density R_spu
def spurious_density(mask: np.ndarray, truth: np.ndarray) -> float:
    """R_spu of a mask: its inputs that are no true parent, over all n_s (n_s + n_a) input cells."""
    mask, truth = np.asarray(mask, dtype=bool), np.asarray(truth, dtype=bool)
    if mask.shape != truth.shape:
        raise ValueError(f"mask has shape {mask.shape}, the true mask {truth.shape}")
    return float((mask & ~truth).sum() / mask.size)


@dataclass(frozen=True)
class SpuriousDensityPoint:
    """One mask of the family: the true mask plus ``spurious_edges`` non-edges.

    Attributes:
        spurious_edges: k, the non-edges added to the true mask.
        r_spu: the mask's spurious density (`spurious_density`).
        mask: the mask, bool (n_s + n_a, n_s).
        model_return: the fixed policy's mean return in the world model fitted with this mask
            (the car's reward of the model's mean transitions).
        real_return: its mean return in the real car from the same start states.
        evaluation_error: |model_return - real_return|.
        one_step_error: the model's next-state MSE (summed over dimensions) on the real
            transitions of the policy, states the random data rarely visits: the theorem's
            prediction error under the shift, free of compounding.
    """

    spurious_edges: int
    r_spu: float
    mask: np.ndarray
    model_return: float
    real_return: float
    evaluation_error: float
    one_step_error: float


def car_policy_evaluation_error(
    max_spurious: int = 8,
    *,
    transitions: int = 4000,
    episodes: int = 16,
    horizon: int = 30,
    seed: int = 0,
    world_model: dict[str, Any] | None = None,
) -> list[SpuriousDensityPoint]:
    """The Spurious Theorem's RL bound on the car, measured: for k = 0..max_spurious, fit a world
    model on car random data with the true mask plus k spurious edges, evaluate a fixed policy (the
    scripted expert, which drives where the random data rarely goes) over ``horizon`` steps in the
    model (mean predictions, the car's reward and termination rule on them: the mask shapes the
    transition model, the reward is not what is tested) and in the real car from the same start
    states, and report the policy-evaluation error against R_spu, with the one-step next-state
    error on the policy's real transitions.

    The family is nested (mask k+1 is mask k plus one more non-edge, in a seeded order) and every
    model shares its seed and settings, so the masks are the only difference between the points.
    The theorem bounds the error by a term linear in R_spu; one seed shows the trend, not the bound.

    Args:
        max_spurious: K, the most non-edges added (at most the car's 28).
        transitions: rows of the random dataset (built here, seeded).
        episodes: start states (real-env resets) the policy is evaluated from.
        horizon: steps of each evaluation.
        seed: seed of the dataset, the order of the non-edges, the models and the resets.
        world_model: `WorldModelConfig` fields over a small default (3 members, width 32).
    """
    from focus_rs.data import make_dataset
    from focus_rs.envs import CAR_ENV_ID, make_env, termination_fn_for, true_mask
    from focus_rs.envs.car_driving import CarExpert
    from focus_rs.envs.car_driving import reward as car_reward
    from focus_rs.utils.seeding import derive_seed
    from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

    truth = np.asarray(true_mask("car"), dtype=bool)
    non_edges = np.argwhere(~truth)
    if not 0 <= max_spurious <= len(non_edges):
        raise ValueError(f"max_spurious must be in [0, {len(non_edges)}] (the car's non-edges), got {max_spurious}")
    for name, value in (("transitions", transitions), ("episodes", episodes), ("horizon", horizon)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    settings: dict[str, Any] = {
        "ensemble_size": 3,
        "num_elites": 2,
        "hidden_dims": (32, 32),
        "per_output_hidden_dim": 32,
        "weight_decays": (2.5e-5, 5e-5, 1e-4),
        "max_epochs": 60,
    }
    settings.update(world_model or {})
    config = WorldModelConfig(**settings)
    data = make_dataset("car", "random", size=transitions, seed=seed)
    policy = CarExpert()
    done_fn = termination_fn_for(CAR_ENV_ID)

    env = make_env("car")
    starts, real = [], []
    visited: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    try:
        for episode in range(episodes):
            obs, _ = env.reset(seed=derive_seed(seed, "theory_eval", episode))
            starts.append(np.asarray(obs, dtype=np.float64))
            total = 0.0
            for _ in range(horizon):
                action = policy.act(obs)[0]
                nxt, reward, terminated, truncated, _ = env.step(action)
                visited.append((np.asarray(obs, dtype=np.float64), np.asarray(action), np.asarray(nxt)))
                obs = nxt
                total += float(reward)
                if terminated or truncated:
                    break
            real.append(total)
    finally:
        env.close()
    real_return = float(np.mean(real))

    order = non_edges[
        np.random.Generator(np.random.PCG64(derive_seed(seed, "theory_spurious"))).permutation(len(non_edges))
    ]
    points = []
    for k in range(max_spurious + 1):
        mask = truth.copy()
        for row, column in order[:k]:
            mask[row, column] = True
        model = EnsembleDynamics(data.obs_dim, data.act_dim, config, mask=mask, seed=derive_seed(seed, "theory_model"))
        model.fit(data.observations, data.actions, data.next_observations, data.rewards)
        obs = np.stack(starts)
        alive = np.ones(len(obs), dtype=bool)
        totals = np.zeros(len(obs))
        for _ in range(horizon):
            action = policy.act(obs)
            prediction = model.predict(obs, action)
            nxt = np.asarray(prediction.next_obs_mean, dtype=np.float64)
            totals += np.where(alive, np.asarray(car_reward(obs, nxt), dtype=np.float64), 0.0)
            alive &= ~np.asarray(done_fn(obs, action, nxt), dtype=bool)
            obs = nxt
        model_return = float(totals.mean())
        v_obs, v_act, v_next = (np.stack(column) for column in zip(*visited, strict=True))
        one_step = np.asarray(model.predict(v_obs, v_act.reshape(len(v_act), -1)).next_obs_mean) - v_next
        points.append(
            SpuriousDensityPoint(
                spurious_edges=k,
                r_spu=spurious_density(mask, truth),
                mask=mask,
                model_return=model_return,
                real_return=real_return,
                evaluation_error=abs(model_return - real_return),
                one_step_error=float((one_step**2).mean(axis=0).sum()),
            )
        )
    return points
