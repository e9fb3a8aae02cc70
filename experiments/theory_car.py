"""The Spurious Theorem's RL bound on the car: policy-evaluation error against R_spu.

For k = 0..K the world model is fitted on car random data with the true mask plus k spurious
edges (`focus_rs.theory.car_policy_evaluation_error`); the scripted expert is evaluated in each
model and in the real car from the same start states. Writes a CSV and a figure of the error
against R_spu, one line per seed.

    python experiments/theory_car.py --max-spurious 8 --seeds 0 1 2 --out results/theory
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-spurious", type=int, default=8, help="K, the most spurious edges added")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--transitions", type=int, default=4000)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--out", default="results/theory", help="folder of theory_car.csv and theory_car.png")
    args = parser.parse_args(argv)

    from focus_rs.theory import car_policy_evaluation_error

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        for point in car_policy_evaluation_error(
            args.max_spurious, transitions=args.transitions, episodes=args.episodes, horizon=args.horizon, seed=seed
        ):
            rows.append(
                {
                    "seed": seed,
                    "spurious_edges": point.spurious_edges,
                    "r_spu": point.r_spu,
                    "model_return": point.model_return,
                    "real_return": point.real_return,
                    "evaluation_error": point.evaluation_error,
                    "one_step_error": point.one_step_error,
                }
            )
            print(
                f"seed {seed}, k = {point.spurious_edges} (R_spu {point.r_spu:.3f}): model {point.model_return:.2f}, "
                f"real {point.real_return:.2f}, error {point.evaluation_error:.2f}, "
                f"one-step MSE {point.one_step_error:.4f}",
                flush=True,
            )
    with (out / "theory_car.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, label in (
        (axes[0], "evaluation_error", f"|J_model - J_real| over {args.horizon} steps"),
        (axes[1], "one_step_error", "one-step next-state MSE on the expert's real transitions"),
    ):
        for seed in args.seeds:
            picked = [r for r in rows if r["seed"] == seed]
            ax.plot([r["r_spu"] for r in picked], [r[key] for r in picked], marker="o", label=f"seed {seed}")
        values = np.array([[r[key] for r in rows if r["seed"] == s] for s in args.seeds])
        ax.plot([r["r_spu"] for r in rows if r["seed"] == args.seeds[0]], values.mean(axis=0), "k--", label="mean")
        ax.set_xlabel("spurious density R_spu")
        ax.set_ylabel(label, fontsize=8)
        ax.legend(fontsize=8)
    fig.suptitle("car: the expert evaluated in world models with k spurious edges")
    fig.tight_layout()
    fig.savefig(out / "theory_car.png", dpi=110)
    print(f"wrote {out / 'theory_car.csv'} and {out / 'theory_car.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
