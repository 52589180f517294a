"""The rho / lambda sweep behind the safety defaults (DESIGN.md, "Learning"; README, "Learning").

For each (rho, lambda) of the grid: train drs-tasil (seed 0, every other setting at its
default) on the default demonstrations, then evaluate it from the evaluation initial
conditions on the nominal linear plant and on the true linear plant (epistemic +
aleatoric uncertainty, no L1-DRAC), and report

* the mean imitation gap and the violation rate of the true safe set;
* ``inside``: the fraction of the policy's own nominal planner states whose one-step
  prediction z = A_p s + B_p pi(s) lies inside the tightened set (eq. 14, max_j Z^j <= 0);
* the diverged rate.

tasil (the same rho_L for the tightened set) is the reference row. rho_a is the
default Monte Carlo estimate under the expert.

    python benchmarks/sweep_safety.py [--rho 0 0.02] [--lam 0.5 1 2] [--horizon 1] [--jobs 2] [--iterations 1000]
"""

from __future__ import annotations

import argparse
import itertools
from concurrent.futures import ProcessPoolExecutor

import torch


def one(job: tuple[str, float, float, int, int, int]) -> dict:
    method, rho, lam, horizon, iterations, n_eval = job
    torch.set_num_threads(1)
    from drsil_mj.demos import generate_demonstrations
    from drsil_mj.evaluation.monte_carlo import evaluate
    from drsil_mj.learning.safety import SafetyConstraints
    from drsil_mj.learning.train import TrainConfig, train
    from drsil_mj.model import UAVModel
    from drsil_mj.plant.uncertainty import UncertaintyConfig
    from drsil_mj.task import TaskConfig

    model, task = UAVModel(), TaskConfig()
    cfg = TrainConfig(method=method, rho=rho, safety_weight=lam, safety_horizon=horizon, iterations=iterations)
    res = train(cfg, generate_demonstrations(), seed=0, progress=False, model=model, task=task)
    nominal = evaluate(res.policy, model=model, task=task, n=n_eval, seed=0, n_bootstrap=0)
    true = evaluate(res.policy, model=model, task=task, n=n_eval, seed=0, n_bootstrap=0,
                    uncertainty=UncertaintyConfig())
    cons = SafetyConstraints.build(model, task, res.rho["rho_L"], cfg.delta_s, dtype=torch.float64)
    policy = res.policy.double()
    s = torch.as_tensor(nominal.trajectory.s)
    with torch.no_grad():
        inside = float((cons.values(cons.predict(policy, s))[0].amax(-1) <= 0).double().mean())
    m, t = nominal.metrics, true.metrics
    return dict(method=method, rho=rho, lam=lam, horizon=horizon, rho_L=res.rho["rho_L"], margin=float(cons.margin[0]),
                gap=m["imitation_gap_mean"]["value"], viol=m["violation_rate"]["value"], inside=inside,
                div=m["diverged_rate"]["value"], gap_true=t["imitation_gap_mean"]["value"],
                viol_true=t["violation_rate"]["value"], div_true=t["diverged_rate"]["value"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rho", type=float, nargs="+", default=[0.0, 0.02])
    ap.add_argument("--lam", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    ap.add_argument("--horizon", type=int, nargs="+", default=[1])
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--n", type=int, default=100, help="evaluation rollouts (default 100)")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    jobs = [("tasil", rho, 0.0, 1, args.iterations, args.n) for rho in args.rho]
    jobs += [("drs-tasil", rho, lam, h, args.iterations, args.n)
             for rho, lam, h in itertools.product(args.rho, args.lam, args.horizon)]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(one, jobs))
    print("| method | rho | lambda | horizon | rho_L | tightening (m) | nominal gap (m) | nominal violation | inside tightened "
          "| diverged | true gap (m) | true violation | true diverged |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['method']} | {r['rho']:g} | {r['lam']:g} | {r['horizon']} | {r['rho_L']:.4f} | {r['margin']:.3f} | {r['gap']:.4f} "
              f"| {r['viol']:.2f} | {r['inside']:.3f} | {r['div']:.2f} | {r['gap_true']:.4f} | {r['viol_true']:.2f} "
              f"| {r['div_true']:.2f} |")


if __name__ == "__main__":
    main()
