"""LNCM (Ke et al. 2019, "Learning Neural Causal Models from Unknown Interventions") adapted to
offline transitions, the structure-learning baseline of the FOCUS paper's Table 1.

The graph is the bipartite (n_x x n_s) graph from the time-t inputs X_t = (s_t, a_t) to the t+1
states (the LNCM baseline of the paper's Table 1 and 2). Each edge (i, j) has a Bernoulli logit
gamma[i, j]. Training alternates two phases, as in Ke et al.:

1. Functional phase: one small MLP per output j (run as one batched computation) is fitted by
   Gaussian maximum likelihood on training rows, each row with its own mask drawn from
   Bernoulli(sigmoid(gamma)). A masked input is set to 0 (inputs are z-scored, so 0 is the mean)
   and the mask itself is also fed to the network, so that it can tell "absent" from "zero".
2. Structural phase: K masks are drawn; the held-out mean log-likelihood of every output j under
   each mask is the score. Because the graph is bipartite, the likelihood of output j depends only
   on column j of the mask, so column j's logits get the score-function (REINFORCE) gradient
   E[(L_j - b_j) (M_ij - sigmoid(gamma_ij))] of its own likelihood L_j, with a leave-one-out
   baseline b_j, minus a sparsity penalty `sparsity * sigmoid(gamma)` per edge.

The edge probability is sigmoid(gamma); an edge is kept where it exceeds `threshold` (0.5).
Ke et al.'s acyclicity penalty is not needed: edges only run from t to t+1. Their interventional
data is replaced by the offline transitions (held-out rows play the role of the scored data).

torch is imported here only (the `rl` extra); everything is seeded per call (torch.Generator and
numpy Generator), nothing touches a global RNG.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from focus_rs import _validation as check
from focus_rs.errors import InvalidInputError, InvalidOptionError
from focus_rs.structure import structure_accuracy

__all__ = ["LNCMConfig", "LNCMResult", "learn_structure_lncm"]

# Bounds of the predicted log-variance (z-scored targets): keeps the likelihood finite when a
# target is almost an exact function of its inputs.
_LOG_VAR_MIN, _LOG_VAR_MAX = -8.0, 4.0


@dataclass(frozen=True)
class LNCMConfig:
    """Options of `learn_structure_lncm`.

    Attributes:
        hidden: width of both hidden layers of each output's MLP.
        warmup_steps: functional steps before the first structural update (nets first learn to
            predict under random masks, otherwise the early scores are noise).
        rounds: alternations of (functional phase, structural phase).
        functional_steps: Adam steps on the MLPs per round.
        structural_steps: logit updates per round.
        graph_samples: masks K drawn per structural step (>= 2, for the leave-one-out baseline).
        batch_size: training rows per functional step.
        holdout_batch: held-out rows scored per structural step (all held-out rows if fewer).
        functional_lr: Adam learning rate of the MLPs.
        structure_lr: Adam learning rate of the edge logits.
        sparsity: penalty per expected edge, in nats per held-out sample (the score is a mean
            log-likelihood of z-scored targets), so an edge is kept when it improves the held-out
            likelihood of its target by more than this.
        holdout_fraction: share of rows held out for the structural score.
        max_samples: rows used at most (a seeded random subsample when more are given).
        threshold: an edge is kept where its probability exceeds this.
    """

    hidden: int = 32
    warmup_steps: int = 300
    rounds: int = 60
    functional_steps: int = 10
    structural_steps: int = 5
    graph_samples: int = 16
    batch_size: int = 256
    holdout_batch: int = 256
    functional_lr: float = 3e-3
    structure_lr: float = 5e-2
    sparsity: float = 0.03
    holdout_fraction: float = 0.2
    max_samples: int = 20_000
    threshold: float = 0.5

    def __post_init__(self) -> None:
        minimums = {
            "hidden": 1,
            "warmup_steps": 0,
            "rounds": 1,
            "functional_steps": 1,
            "structural_steps": 1,
            "graph_samples": 2,
            "batch_size": 1,
            "holdout_batch": 1,
            "max_samples": 10,
        }
        for name, minimum in minimums.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise TypeError(f"LNCMConfig.{name} must be an int, got {type(value).__name__}")
            if value < minimum:
                raise InvalidOptionError(f"LNCMConfig.{name} must be >= {minimum}, got {value}")
        for name in ("functional_lr", "structure_lr"):
            value = getattr(self, name)
            if not _is_real(value) or not value > 0 or not math.isfinite(value):
                raise InvalidOptionError(f"LNCMConfig.{name} must be a positive finite number, got {value!r}")
        if not _is_real(self.sparsity) or not math.isfinite(self.sparsity) or self.sparsity < 0:
            raise InvalidOptionError(f"LNCMConfig.sparsity must be a finite number >= 0, got {self.sparsity!r}")
        for name in ("holdout_fraction", "threshold"):
            value = getattr(self, name)
            if not _is_real(value) or not 0.0 < value < 1.0:
                raise InvalidOptionError(f"LNCMConfig.{name} must lie strictly between 0 and 1, got {value!r}")


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


@dataclass
class LNCMResult:
    """A structure learned by LNCM.

    Attributes:
        edge_probability: (n_x, n_s) sigmoid of the final edge logits; rows = inputs at t
            (states then actions), columns = states at t+1.
        mask: bool array of the same shape, `edge_probability > config.threshold`.
        logits: the final edge logits gamma.
        config: the options used; seed: the seed used.
        n_samples: rows used (after any subsample); n_train, n_holdout: the split.
        score_history: per round, the mean held-out log-likelihood (nats per sample and target)
            of the masks drawn in that round's last structural step.
    """

    edge_probability: np.ndarray
    mask: np.ndarray
    logits: np.ndarray
    config: LNCMConfig
    seed: int
    n_samples: int
    n_train: int
    n_holdout: int
    score_history: list[float] = field(default_factory=list)

    @property
    def shape(self) -> tuple[int, int]:
        """(n_x, n_s)."""
        return self.mask.shape

    @property
    def n_edges(self) -> int:
        """Number of edges in the mask."""
        return int(self.mask.sum())

    def accuracy(self, true_mask: Any) -> float:
        """Share of the n_x * n_s cells where the mask equals `true_mask` (the paper's accuracy)."""
        return structure_accuracy(self.mask, true_mask)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python summary (lists), e.g. for JSON."""
        return {
            "edge_probability": self.edge_probability.tolist(),
            "mask": self.mask.tolist(),
            "config": asdict(self.config),
            "seed": self.seed,
            "n_samples": self.n_samples,
        }


class _MaskedMLPs(torch.nn.Module):
    """n_s MLPs run as one batched computation; output j sees (x * m_j, m_j) and predicts a
    Gaussian (mean, log-variance) for target j."""

    def __init__(self, n_inputs: int, n_outputs: int, hidden: int, generator: torch.Generator) -> None:
        super().__init__()
        width_in = 2 * n_inputs

        def weight(fan_in: int, *shape: int) -> torch.nn.Parameter:
            bound = 1.0 / math.sqrt(fan_in)  # PyTorch's default Linear initialisation range
            return torch.nn.Parameter((torch.rand(*shape, generator=generator) * 2 - 1) * bound)

        self.w1 = weight(width_in, n_outputs, width_in, hidden)
        self.b1 = weight(width_in, n_outputs, hidden)
        self.w2 = weight(hidden, n_outputs, hidden, hidden)
        self.b2 = weight(hidden, n_outputs, hidden)
        self.w3 = weight(hidden, n_outputs, hidden, 2)
        self.b3 = weight(hidden, n_outputs, 2)

    def log_likelihood(self, inputs: torch.Tensor, masks: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """Gaussian log-density of each target.

        inputs (..., n_x), masks (..., n_x, n_s) in {0, 1}, targets (..., n_s) -> (..., n_s).
        """
        per_output_mask = masks.transpose(-1, -2)  # (..., n_s, n_x)
        masked = inputs.unsqueeze(-2) * per_output_mask
        features = torch.cat([masked, per_output_mask.expand_as(masked)], dim=-1)  # (..., n_s, 2 n_x)
        hidden = torch.nn.functional.silu(torch.einsum("...ji,jih->...jh", features, self.w1) + self.b1)
        hidden = torch.nn.functional.silu(torch.einsum("...ji,jih->...jh", hidden, self.w2) + self.b2)
        out = torch.einsum("...ji,jih->...jh", hidden, self.w3) + self.b3
        mean = out[..., 0]
        log_var = out[..., 1].clamp(_LOG_VAR_MIN, _LOG_VAR_MAX)
        return -0.5 * (log_var + (targets - mean) ** 2 / log_var.exp() + math.log(2 * math.pi))


def _as_inputs(states: Any, actions: Any, next_states: Any) -> tuple[np.ndarray, np.ndarray]:
    """Validated (X_t = [states, actions], next_states) as float64 matrices."""
    state_matrix = check.as_data_matrix(states, "states")
    if actions is None:
        action_matrix = np.zeros((state_matrix.shape[0], 0))
    else:
        action_matrix = check.as_data_matrix(actions, "actions", allow_no_columns=True)
    next_matrix = check.as_data_matrix(next_states, "next_states")
    check.check_same_rows({"states": state_matrix, "actions": action_matrix, "next_states": next_matrix})
    if next_matrix.shape[1] != state_matrix.shape[1]:
        raise InvalidInputError(
            f"next_states must have one column per state dimension ({state_matrix.shape[1]}, the "
            f"width of states), got {next_matrix.shape[1]}"
        )
    return np.hstack([state_matrix, action_matrix]), next_matrix


def _zscore(train: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """z-score both with the training rows' statistics (a constant column becomes zeros)."""
    mean = train.mean(axis=0)
    std = train.std(axis=0)
    std = np.where(std > 1e-12, std, 1.0)
    return (train - mean) / std, (other - mean) / std


def learn_structure_lncm(
    states: Any,
    actions: Any,
    next_states: Any,
    config: LNCMConfig | None = None,
    seed: int = 0,
) -> LNCMResult:
    """Learn the (n_x x n_s) causal mask of transitions with LNCM (see the module docstring).

    Args:
        states: (n, n_s) states s_t.
        actions: (n, n_a) actions a_t (n_a may be 0, or None for no actions).
        next_states: (n, n_s) states s_{t+1}.
        config: the options (`LNCMConfig()` if None).
        seed: seed of the subsample, the split, the initialisation and every mask draw.

    Returns:
        An `LNCMResult` (edge probabilities, mask, `accuracy(true_mask)`).
    """
    if config is None:
        config = LNCMConfig()
    if not isinstance(config, LNCMConfig):
        raise TypeError(f"config must be an LNCMConfig, got {type(config).__name__}")
    seed_value = check.seed(seed)
    inputs, targets = _as_inputs(states, actions, next_states)
    rng = np.random.default_rng(seed_value)
    n_rows = inputs.shape[0]
    if n_rows > config.max_samples:
        keep = rng.choice(n_rows, size=config.max_samples, replace=False)
        inputs, targets = inputs[keep], targets[keep]
        n_rows = config.max_samples
    n_holdout = int(round(config.holdout_fraction * n_rows))
    n_train = n_rows - n_holdout
    if n_holdout < 2 or n_train < 2:
        raise InvalidInputError(
            f"learn_structure_lncm needs at least 2 training and 2 held-out rows; {n_rows} rows with "
            f"holdout_fraction={config.holdout_fraction} give {n_train} and {n_holdout}"
        )
    order = rng.permutation(n_rows)
    train_idx, holdout_idx = order[:n_train], order[n_train:]
    x_train, x_holdout = _zscore(inputs[train_idx], inputs[holdout_idx])
    y_train, y_holdout = _zscore(targets[train_idx], targets[holdout_idx])
    n_x, n_s = inputs.shape[1], targets.shape[1]

    generator = torch.Generator().manual_seed(seed_value % 2**63)
    to_tensor = lambda array: torch.as_tensor(array, dtype=torch.float32)  # noqa: E731
    x_train_t, y_train_t = to_tensor(x_train), to_tensor(y_train)
    x_holdout_t, y_holdout_t = to_tensor(x_holdout), to_tensor(y_holdout)

    model = _MaskedMLPs(n_x, n_s, config.hidden, generator)
    logits = torch.zeros(n_x, n_s)  # probability 0.5: no prior preference for any edge
    model_optimizer = torch.optim.Adam(model.parameters(), lr=config.functional_lr)
    logits_param = torch.nn.Parameter(logits)
    structure_optimizer = torch.optim.Adam([logits_param], lr=config.structure_lr)
    batch = min(config.batch_size, n_train)
    scored = min(config.holdout_batch, n_holdout)

    def functional_step() -> None:
        rows = torch.randint(0, n_train, (batch,), generator=generator)
        probability = torch.sigmoid(logits_param.detach())
        # One mask per row: the nets learn to predict under every graph the logits may propose.
        masks = torch.bernoulli(probability.expand(batch, n_x, n_s), generator=generator)
        loss = -model.log_likelihood(x_train_t[rows], masks, y_train_t[rows]).mean()
        model_optimizer.zero_grad()
        loss.backward()
        model_optimizer.step()

    def structural_step() -> float:
        if scored < n_holdout:
            rows = torch.randperm(n_holdout, generator=generator)[:scored]
            x_score, y_score = x_holdout_t[rows], y_holdout_t[rows]
        else:
            x_score, y_score = x_holdout_t, y_holdout_t
        probability = torch.sigmoid(logits_param.detach())
        k = config.graph_samples
        masks = torch.bernoulli(probability.expand(k, n_x, n_s), generator=generator)
        with torch.no_grad():
            # (K, rows, n_s) -> (K, n_s): held-out mean log-likelihood of each target per mask.
            scores = model.log_likelihood(x_score.unsqueeze(0), masks.unsqueeze(1), y_score.unsqueeze(0)).mean(dim=1)
        baseline = (scores.sum(dim=0, keepdim=True) - scores) / (k - 1)  # leave-one-out
        advantage = (scores - baseline).unsqueeze(1)  # (K, 1, n_s): column j scored by L_j only
        score_gradient = (advantage * (masks - probability)).mean(dim=0)
        sparsity_gradient = config.sparsity * probability * (1 - probability)
        structure_optimizer.zero_grad()
        logits_param.grad = -(score_gradient - sparsity_gradient)  # ascent on score - penalty
        structure_optimizer.step()
        return float(scores.mean())

    for _ in range(config.warmup_steps):
        functional_step()
    history: list[float] = []
    for _ in range(config.rounds):
        for _ in range(config.functional_steps):
            functional_step()
        last_score = math.nan
        for _ in range(config.structural_steps):
            last_score = structural_step()
        history.append(last_score)

    final_logits = logits_param.detach().to(torch.float64).numpy().copy()
    probability = 1.0 / (1.0 + np.exp(-final_logits))
    return LNCMResult(
        edge_probability=probability,
        mask=probability > config.threshold,
        logits=final_logits,
        config=config,
        seed=seed_value,
        n_samples=n_rows,
        n_train=n_train,
        n_holdout=n_holdout,
        score_history=history,
    )
