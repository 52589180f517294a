"""Batched linear true-plant rollouts vs a bare numpy loop, and the cost of L1-DRAC.

N = 1000 rollouts x 15 s (1500 steps of dt = 0.01): the full closed loop (expert
planner every 0.1 s, sum-of-sinusoids H_mu, Euler-Maruyama noise, recording of
every state) against a bare numpy loop that only does x = x A^T + u B^T for the
same N and steps, in the same process; then the same full rollout with L1-DRAC on.
Best of --repeat runs after a warm-up.

Where the full rollout's time goes (printed last): the linear plant computes each block of
H_mu(t_k) and dW_k on a background thread while the loop runs. The two sides are timed
apart: that thread's work alone (every block of a rollout, on this thread), and the loop
alone (the full rollout with the blocks left as they are instead of recomputed: the loop's
own cost; its numbers are not a real rollout's). A 3x target needs both under 3x the bare loop.

    python benchmarks/bench_linear_rollout.py [--n 1000] [--repeat 7]
"""

from __future__ import annotations

import argparse
import time

from drsil_mj.control.l1_drac import L1Config
from drsil_mj.initial_conditions import DEMO_LAW, sample_initial_conditions
from drsil_mj.model import UAVModel
from drsil_mj.planner.expert import ExpertPlanner
from drsil_mj.plant.linear import LinearPlant
from drsil_mj.plant.uncertainty import UncertaintyConfig
from drsil_mj.rollout import rollout
from drsil_mj.task import TaskConfig


def best_of(fn, repeat: int) -> float:
    fn()  # warm-up (first touches of memory are slow on some VMs)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    model, task = UAVModel(), TaskConfig()
    expert = ExpertPlanner(task)
    x0, d0 = sample_initial_conditions(DEMO_LAW, task, args.n, 0, "bench")
    steps = model.timing.control_steps
    A, B = model.A, model.B

    def bare():
        x, u = x0.copy(), d0.copy()
        for _ in range(steps):
            x = x @ A.T + u @ B.T

    cases = {
        "full (noise + sinusoids + expert)": UncertaintyConfig(),
        "noise only": UncertaintyConfig.aleatoric_only(),
        "sinusoids only": UncertaintyConfig(aleatoric=False),
        "nominal (expert only)": None,
    }
    t_bare = best_of(bare, args.repeat)
    print(f"N = {args.n} rollouts x {model.timing.horizon:g} s ({steps} steps), best of {args.repeat}")
    print(f"{'bare numpy loop (2 matmuls/step)':44s} {t_bare * 1e3:8.1f} ms   1.00x")
    times = {}
    for name, unc in cases.items():
        times[name] = t = best_of(lambda: rollout(model, expert, x0, d0, uncertainty=unc, seed=0, purpose="bench"),
                                  args.repeat)
        print(f"{'rollout, ' + name:44s} {t * 1e3:8.1f} ms  {t / t_bare:5.2f}x")
    t_l1 = best_of(lambda: rollout(model, expert, x0, d0, uncertainty=cases["full (noise + sinusoids + expert)"],
                                   l1=L1Config(), seed=0, purpose="bench"), args.repeat)
    t_full = times["full (noise + sinusoids + expert)"]
    print(f"{'rollout, full + L1-DRAC':44s} {t_l1 * 1e3:8.1f} ms  {t_l1 / t_bare:5.2f}x")
    print(f"\nfull rollout / bare loop: {t_full / t_bare:.2f}x (target <= 3x)")
    print(f"full + L1-DRAC / full:    {t_l1 / t_full:.2f}x (target <= 1.5x)")
    breakdown(model, expert, x0, d0, args.n, args.repeat, t_bare)


def breakdown(model, expert, x0, d0, n: int, repeat: int, t_bare: float) -> None:
    """The full rollout's two threads timed apart (module docstring)."""
    unc = UncertaintyConfig()
    # The plant's own block work, inline (no background thread): every block of one rollout.
    plant = LinearPlant(model, n, unc.sample(0, n, "bench"), seed=0, purpose="bench", background=False)
    block = plant._block
    blocks = -(-model.timing.control_steps // block)

    def background_work():
        plant.reset(x0)
        for b in range(blocks):
            plant._fill(b)

    t_bg = best_of(background_work, repeat)
    fill = LinearPlant._fill
    LinearPlant._fill = lambda self, b: self._blocks[b % 2]  # the blocks as they are: no work
    try:
        t_loop = best_of(lambda: rollout(model, expert, x0, d0, uncertainty=unc, seed=0, purpose="bench"), repeat)
    finally:
        LinearPlant._fill = fill
    print(f"\nwhere the full rollout's time goes ({blocks} blocks of {block} steps):")
    print(f"  background thread's work alone (H_mu + dW blocks)   {t_bg * 1e3:8.1f} ms  {t_bg / t_bare:5.2f}x")
    print(f"  the loop alone (blocks not recomputed)              {t_loop * 1e3:8.1f} ms  {t_loop / t_bare:5.2f}x")


if __name__ == "__main__":
    main()
