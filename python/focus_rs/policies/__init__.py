"""Online Soft Actor-Critic (PyTorch): the agent, its replay buffer, evaluation and the training loop.

Needs the `rl` extra (torch, gymnasium). `SACAgent.update` learns from any batch source (a dict of
float32 tensors), so offline algorithms (MOPO) reuse it on mixed real/model batches. `Policy` (and
`load_policy`) is the trained actor alone, for acting from Python, saved as tensors and plain data.
"""

from focus_rs.policies.evaluation import evaluate_policy
from focus_rs.policies.policy import Policy, PolicyFileError, load_policy
from focus_rs.policies.replay_buffer import ReplayBuffer
from focus_rs.policies.sac import BATCH_KEYS, SACAgent, SACConfig
from focus_rs.policies.training import SACRunResult, SACTrainConfig, plot_learning_curve, run_sac, train_sac

__all__ = [
    "BATCH_KEYS",
    "Policy",
    "PolicyFileError",
    "ReplayBuffer",
    "SACAgent",
    "SACConfig",
    "SACRunResult",
    "SACTrainConfig",
    "evaluate_policy",
    "load_policy",
    "plot_learning_curve",
    "run_sac",
    "train_sac",
]
