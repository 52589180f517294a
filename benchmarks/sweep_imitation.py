"""The aggregation / initialization sweep behind the TaSIL defaults (README, "Learning").

Trains BC and TaSIL (p = 1) with the paper's and DESIGN.md's fixed settings (2 x 32 GELU,
1000 full-batch iterations, AdamW lr 1e-3, weight decay 1e-2, cosine decay, 10
demonstrations) for each aggregation over time (mean, max, smooth-max at several
temperatures) and output-layer initialization (zero or PyTorch's default), over
training seeds, and reports the mean imitation gap on the nominal linear plant from
the evaluation initial conditions (100 rollouts).

    python benchmarks/sweep_imitation.py [--seeds 0 1 2] [--jobs 2] [--methods tasil bc]
"""

from __future__ import annotations

import argparse
import itertools
from concurrent.futures import ProcessPoolExecutor

import numpy as np

VARIANTS = [("mean", None), ("max", None), ("smooth-max", 1e-3), ("smooth-max", 3e-3), ("smooth-max", 1e-2)]


def one(job: tuple[str, str, float | None, bool, int]) -> tuple[tuple, float]:
    method, aggregation, temperature, zero_output, seed = job
    import torch

    torch.set_num_threads(1)
    from drsil_mj.demos import generate_demonstrations
    from drsil_mj.evaluation.monte_carlo import evaluate
    from drsil_mj.learning.train import TrainConfig, train
    from drsil_mj.model import UAVModel
    from drsil_mj.task import TaskConfig

    model, task = UAVModel(), TaskConfig()
    kw = dict(method=method, aggregation=aggregation, policy={"zero_output": zero_output}, rho_a=0.03)
    if temperature is not None:
        kw["temperature"] = temperature
    res = train(TrainConfig.from_dict(kw), generate_demonstrations(), seed=seed, progress=False)
    ev = evaluate(res.policy, model=model, task=task, n=100, seed=0, n_bootstrap=0)
    return job, ev.metrics["imitation_gap_mean"]["value"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--methods", nargs="+", default=["tasil", "bc"])
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    jobs = [(m, agg, tau, zero, seed) for m, (agg, tau), zero, seed
            in itertools.product(args.methods, VARIANTS, (True, False), args.seeds)]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        gaps = dict(pool.map(one, jobs))
    print("| method | aggregation | temperature | output layer init | mean imitation gap (m) per seed | mean |")
    print("|---|---|---|---|---|---|")
    for m, (agg, tau), zero in itertools.product(args.methods, VARIANTS, (True, False)):
        g = [gaps[m, agg, tau, zero, s] for s in args.seeds]
        print(f"| {m} | {agg} | {tau if tau is not None else '-'} | {'zero' if zero else 'default'} "
              f"| {', '.join(f'{v:.4f}' for v in g)} | {np.mean(g):.4f} |")


if __name__ == "__main__":
    main()
