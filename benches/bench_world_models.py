"""World-model and MOPO throughput: plain vs causal epochs, batched vs looped copies, rollouts, SAC.

    OMP_NUM_THREADS=1 python benches/bench_world_models.py [--threads 1] [--repeats 5] [--json OUT.json]

Measures (medians over --repeats):
1. one world-model training epoch on car-random transitions: plain (shared 7 x 200 x 4) vs
   causal (7 x 7 per-output networks of width --width, batched);
2. one causal training step (forward + backward + Adam) and one prediction batch, batched vs a
   Python loop over the n_s + 1 per-dimension copies of the base ensemble (the paper's layout),
   and vs a loop over all E * (n_s + 1) single networks (no batching at all);
3. MOPO rollout throughput (model transitions per second, policy + model + termination);
4. SAC updates per second inside MOPO (mixed real/model batches, rollouts excluded).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class BenchConfig:
    """Settings of the benchmark.

    Attributes:
        threads: torch threads.
        repeats: timed repetitions per measurement (medians are reported).
        dataset_size: car-random transitions used for the epoch timings.
        width: hidden width of each per-output network of the causal model.
        rollout_batch: rollout start states per round.
        sac_steps: SAC updates per timing.
        seed: seed of the dataset and models.
    """

    threads: int = 1
    repeats: int = 5
    dataset_size: int = 10_000
    width: int = 48
    rollout_batch: int = 5000
    sac_steps: int = 100
    seed: int = 0


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _epoch_fn(model, x, y, batch_size=256):
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    ens = model.config.ensemble_size

    def epoch():
        boot = torch.randint(x.shape[0], (ens, x.shape[0]), generator=gen)
        for b in range(0, x.shape[0], batch_size):
            idx = boot[:, b : b + batch_size]
            loss = model._loss(x[idx], y[idx])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

    return epoch


class LoopedCopies(torch.nn.Module):
    """The paper's layout: one base ensemble (E members, batched) per output, looped in Python."""

    def __init__(self, in_dim, masks, width, layers, ensemble, seed):
        super().__init__()
        from focus_rs.world_models.layers import BatchedMLP

        self.masks = masks  # (G, n_x) float
        gen = torch.Generator().manual_seed(seed)
        self.copies = torch.nn.ModuleList()
        for _ in range(masks.shape[0]):
            net = BatchedMLP(ensemble, in_dim, (width,) * layers, 2, (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)[: layers + 1])
            net.reset_parameters(gen)
            self.copies.append(net)

    def forward(self, x):  # x (E, B, n_x) -> (E, B, G, 2)
        return torch.stack([net(x * self.masks[g]) for g, net in enumerate(self.copies)], dim=2)


class LoopedSingles(torch.nn.Module):
    """No batching at all: E x G separate torch.nn MLPs (one per member and output), looped."""

    def __init__(self, in_dim, masks, width, layers, ensemble, seed):
        super().__init__()
        torch.manual_seed(seed)  # benchmark-only module; the timing does not depend on the values
        self.masks, self.ensemble = masks, ensemble
        def mlp():
            mods, w = [], in_dim
            for _ in range(layers):
                mods += [torch.nn.Linear(w, width), torch.nn.SiLU()]
                w = width
            return torch.nn.Sequential(*mods, torch.nn.Linear(w, 2))
        self.nets = torch.nn.ModuleList(mlp() for _ in range(ensemble * masks.shape[0]))

    def forward(self, x):  # x (E, B, n_x) -> (E, B, G, 2)
        groups = self.masks.shape[0]
        rows = [torch.stack([self.nets[e * groups + g](x[e] * self.masks[g]) for g in range(groups)], dim=1) for e in range(self.ensemble)]
        return torch.stack(rows, dim=0)


def run(config: BenchConfig) -> dict[str, float]:
    torch.set_num_threads(config.threads)
    from focus_rs.algos import MOPOConfig, MOPOTrainer
    from focus_rs.data import make_dataset
    from focus_rs.envs import termination_fn, true_mask
    from focus_rs.policies import ReplayBuffer, SACAgent, SACConfig
    from focus_rs.world_models import EnsembleDynamics, WorldModelConfig

    ds = make_dataset("car", "random", size=config.dataset_size, seed=config.seed)
    obs, act = np.asarray(ds.observations, np.float32), np.asarray(ds.actions, np.float32)
    nxt, rew = np.asarray(ds.next_observations, np.float32), np.asarray(ds.rewards, np.float32)
    x = torch.from_numpy(np.concatenate([obs, act], 1))
    x = (x - x.mean(0)) / x.std(0)
    y = torch.from_numpy(np.concatenate([nxt - obs, rew[:, None]], 1))
    mask = true_mask("car")
    out: dict[str, float] = {}

    plain = EnsembleDynamics(6, 1, WorldModelConfig(), mask=None, seed=config.seed)
    causal = EnsembleDynamics(6, 1, WorldModelConfig(per_output_hidden_dim=config.width), mask=mask, seed=config.seed)
    reps = max(1, config.repeats // 2)
    out["epoch_s_plain_200"] = _median_time(_epoch_fn(plain, x, y), reps)
    out["epoch_s_causal"] = _median_time(_epoch_fn(causal, x, y), reps)
    print(f"world-model epoch ({len(x)} transitions): plain 7x200x4 {out['epoch_s_plain_200']:.2f} s, "
          f"causal 7x7x{config.width}x4 {out['epoch_s_causal']:.2f} s (ratio causal/plain {out['epoch_s_causal'] / out['epoch_s_plain_200']:.2f})")

    # Batched vs looped per-dimension copies: same function class, same widths.
    looped = LoopedCopies(7, causal.input_masks, config.width, 4, 7, config.seed)
    singles = LoopedSingles(7, causal.input_masks, config.width, 4, 7, config.seed)
    opt_s = torch.optim.Adam(singles.parameters(), lr=1e-3)
    xb = x[torch.randint(len(x), (7, 256), generator=torch.Generator().manual_seed(1))]
    yb = y[: 256].expand(7, -1, -1)
    opt_b = torch.optim.Adam(causal.parameters(), lr=1e-3)
    opt_l = torch.optim.Adam(looped.parameters(), lr=1e-3)

    def step_batched():
        loss = causal._loss(xb, yb)
        opt_b.zero_grad()
        loss.backward()
        opt_b.step()

    def step_looped():
        o = looped(xb)
        loss = (((o[..., 0] - yb) ** 2) * torch.exp(-o[..., 1]) + o[..., 1]).mean(dim=(1, 2)).sum()
        opt_l.zero_grad()
        loss.backward()
        opt_l.step()

    def step_singles():
        o = singles(xb)
        loss = (((o[..., 0] - yb) ** 2) * torch.exp(-o[..., 1]) + o[..., 1]).mean(dim=(1, 2)).sum()
        opt_s.zero_grad()
        loss.backward()
        opt_s.step()

    def timed_steps(fn, n=20):
        return lambda: [fn() for _ in range(n)]

    out["train_step_ms_batched"] = 1e3 * _median_time(timed_steps(step_batched), config.repeats) / 20
    out["train_step_ms_looped"] = 1e3 * _median_time(timed_steps(step_looped), config.repeats) / 20
    out["train_step_speedup"] = out["train_step_ms_looped"] / out["train_step_ms_batched"]
    out["train_step_ms_singles"] = 1e3 * _median_time(timed_steps(step_singles), config.repeats) / 20
    out["train_step_speedup_vs_singles"] = out["train_step_ms_singles"] / out["train_step_ms_batched"]
    xs = x[:64].unsqueeze(0).expand(7, -1, -1).contiguous()
    with torch.no_grad():
        out["predict_ms_batched_b64"] = 1e3 * _median_time(timed_steps(lambda: causal.forward_normalized(xs), 50), config.repeats) / 50
        out["predict_ms_looped_b64"] = 1e3 * _median_time(timed_steps(lambda: looped(xs), 50), config.repeats) / 50
        out["predict_ms_singles_b64"] = 1e3 * _median_time(timed_steps(lambda: singles(xs), 50), config.repeats) / 50
    out["predict_speedup_b64"] = out["predict_ms_looped_b64"] / out["predict_ms_batched_b64"]
    out["predict_speedup_vs_singles_b64"] = out["predict_ms_singles_b64"] / out["predict_ms_batched_b64"]
    print(f"causal train step (7 members x 256): batched {out['train_step_ms_batched']:.2f} ms, loop over 7 copies "
          f"{out['train_step_ms_looped']:.2f} ms -> batched {out['train_step_speedup']:.2f}x faster")
    print(f"causal train step vs a loop over all 49 single networks: {out['train_step_ms_singles']:.2f} ms "
          f"-> batched {out['train_step_speedup_vs_singles']:.2f}x faster")
    print(f"causal forward (batch 64): batched {out['predict_ms_batched_b64']:.3f} ms, looped copies {out['predict_ms_looped_b64']:.3f} ms "
          f"({out['predict_speedup_b64']:.2f}x), 49 singles {out['predict_ms_singles_b64']:.3f} ms ({out['predict_speedup_vs_singles_b64']:.2f}x)")

    real = ReplayBuffer(6, 1, len(ds), seed=0)
    real.add_batch(obs, act, rew, nxt, np.asarray(ds.terminals, np.float32))
    agent = SACAgent(6, 1, -1.0, 1.0, SACConfig(), seed=0)
    for name, model in (("causal", causal), ("plain", plain)):
        cfg = MOPOConfig(rollout_horizon=5, penalty_coef=1.0, rollout_batch_size=config.rollout_batch, rollout_freq=10**9)
        trainer = MOPOTrainer(agent, model, real, termination_fn("car"), cfg, seed=0)
        t = _median_time(trainer.rollout, max(1, config.repeats // 2))
        out[f"rollout_transitions_per_s_{name}"] = trainer.last_rollout["rollout_transitions"] / t
        print(f"rollout ({name}, {config.rollout_batch} starts x H=5): {out[f'rollout_transitions_per_s_{name}']:.0f} transitions/s")
    trainer.num_steps = 1  # rollouts are excluded from the SAC timing
    out["sac_updates_per_s_in_mopo"] = config.sac_steps / _median_time(lambda: trainer.train_steps(config.sac_steps), config.repeats)
    print(f"SAC updates inside MOPO (batch 256, 5% real): {out['sac_updates_per_s_in_mopo']:.0f} updates/s")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--width", type=int, default=48)
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()
    results = run(BenchConfig(threads=args.threads, repeats=args.repeats, width=args.width))
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(results, handle, indent=2)


if __name__ == "__main__":
    main()
