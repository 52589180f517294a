"""Batched linear true-plant rollouts vs a bare numpy loop, and the cost of L1-DRAC.

N = 1000 rollouts x 15 s (1500 steps of dt = 0.01): the full closed loop (expert
planner every 0.1 s, sum-of-sinusoids H_mu, Euler-Maruyama noise, recording of
every state) against a bare numpy loop that only does x = x A^T + u B^T for the
same N and steps, in the same process; then the same full rollout with L1-DRAC on.
Best of --repeat rounds after a warm-up, the cases interleaved in each round (a slow spell of
the machine then slows every case alike).

Where the full rollout's time goes (printed last): the linear plant computes each block of
H_mu(t_k) and dW_k on a background thread while the loop runs. The two sides are timed
apart: that thread's work alone (every block of a rollout, on this thread), and the loop
alone (the full rollout with the blocks left as they are instead of recomputed: the loop's
own cost; its numbers are not a real rollout's). A 3x target needs both under 3x the bare loop.
Last, the full rollout with and without numpy's BLAS held to one thread during the loop (what
rollout() does), interleaved: what that setting buys on this machine.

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


def best_of(fns: dict, repeat: int, check=None) -> dict:
    """Best wall time of each function over ``repeat`` rounds, the functions interleaved in each round.

    Interleaving makes each ratio compare runs of the same moments: a slow spell of the machine
    (common on shared VMs) then slows every case alike instead of one case's whole series.
    ``check(name, result)`` sees each function's warm-up result, so a broken path is never timed.
    """
    for name, fn in fns.items():
        result = fn()  # warm-up (first touches of memory are slow on some VMs)
        if check is not None:
            check(name, result)
    times = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return {name: min(ts) for name, ts in times.items()}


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
        return x

    def run(unc, l1=None):
        return lambda: rollout(model, expert, x0, d0, uncertainty=unc, l1=l1, seed=0, purpose="bench")

    full = "full (noise + sinusoids + expert)"
    cases = {
        full: UncertaintyConfig(),
        "noise only": UncertaintyConfig.aleatoric_only(),
        "sinusoids only": UncertaintyConfig(aleatoric=False),
        "nominal (expert only)": None,
    }
    fns = {"bare": bare, **{name: run(unc) for name, unc in cases.items()},
           "full + L1-DRAC": run(cases[full], L1Config())}
    times = best_of(fns, args.repeat, check=verified)
    t_bare, t_full, t_l1 = times["bare"], times[full], times["full + L1-DRAC"]
    print(f"N = {args.n} rollouts x {model.timing.horizon:g} s ({steps} steps), best of {args.repeat} "
          "interleaved rounds")
    print(f"{'bare numpy loop (2 matmuls/step)':44s} {t_bare * 1e3:8.1f} ms   1.00x")
    for name in list(cases) + ["full + L1-DRAC"]:
        print(f"{'rollout, ' + name:44s} {times[name] * 1e3:8.1f} ms  {times[name] / t_bare:5.2f}x")
    print(f"\nfull rollout / bare loop: {t_full / t_bare:.2f}x (target <= 3x)")
    print(f"full + L1-DRAC / full:    {t_l1 / t_full:.2f}x (target <= 1.5x)")
    breakdown(model, expert, x0, d0, args.n, args.repeat, bare)
    blas_threads(run(cases[full]), args.repeat)


def verified(name: str, result) -> None:
    """What a timed case computes is a real result: finite, no rollout diverged, and, with L1-DRAC on,
    an adaptive input that acts (it cancels the matched uncertainty: not identically zero)."""
    import numpy as np

    if name == "bare":
        ok = np.isfinite(result).all()
    else:
        ok = np.isfinite(result.x).all() and not result.diverged.any()
        if "L1-DRAC" in name:
            ok = ok and np.abs(result.u_l1).max() > 1e-3
    if not ok:
        raise SystemExit(f"benchmark case {name!r} did not produce a valid result (non-finite, diverged, or an "
                         "L1-DRAC input that never acts): its time would mean nothing")


def breakdown(model, expert, x0, d0, n: int, repeat: int, bare) -> None:
    """The full rollout's two threads timed apart (module docstring), interleaved with the bare loop."""
    unc = UncertaintyConfig()
    # The plant's own block work, inline (no background thread): every block of one rollout.
    plant = LinearPlant(model, n, unc.sample(0, n, "bench"), seed=0, purpose="bench", background=False)
    block = plant._block
    blocks = -(-model.timing.control_steps // block)

    def background_work():
        plant.reset(x0)
        for b in range(blocks):
            plant._fill(b)

    fill = LinearPlant._fill

    def loop_alone():
        LinearPlant._fill = lambda self, b, noise=True: self._blocks[b % 2]  # the blocks as they are: no work
        try:
            rollout(model, expert, x0, d0, uncertainty=unc, seed=0, purpose="bench")
        finally:
            LinearPlant._fill = fill

    times = best_of({"bare": bare, "background": background_work, "loop": loop_alone}, repeat)
    t_bare, t_bg, t_loop = times["bare"], times["background"], times["loop"]
    print(f"\nwhere the full rollout's time goes ({blocks} blocks of {block} steps; bare loop {t_bare * 1e3:.1f} ms "
          "in these rounds):")
    print(f"  background thread's work alone (H_mu + dW blocks)   {t_bg * 1e3:8.1f} ms  {t_bg / t_bare:5.2f}x")
    print(f"  the loop alone (blocks not recomputed)              {t_loop * 1e3:8.1f} ms  {t_loop / t_bare:5.2f}x")


def blas_threads(full, repeat: int) -> None:
    """The full rollout as rollout() runs it (numpy's BLAS on one thread) vs with OpenBLAS's default threads."""
    import contextlib

    from drsil_mj import rollout as rollout_module
    from threadpoolctl import threadpool_info

    one = rollout_module._one_blas_thread

    def default_threads():
        rollout_module._one_blas_thread = contextlib.nullcontext
        try:
            return full()
        finally:
            rollout_module._one_blas_thread = one

    threads = sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})
    times = best_of({"one": full, "default": default_threads}, repeat)
    print(f"\nnumpy's BLAS during the loop (full rollout): one thread {times['one'] * 1e3:.1f} ms, "
          f"its default ({'/'.join(map(str, threads))} threads) {times['default'] * 1e3:.1f} ms: "
          f"{times['default'] / times['one']:.2f}x")


if __name__ == "__main__":
    main()
