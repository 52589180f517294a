"""Time per training iteration of bc, tasil (p = 1), dr-tasil and drs-tasil (issue: learning, performance).

On the default demonstrations (10 x 150 = 1500 samples, full batch), in one run:

* ``train()``: the wall time of :func:`drsil_mj.learning.train.train` divided by its
  iterations (what ``drsil-mj train`` costs: loss, backward, AdamW step, dual update, the
  per-iteration log row with its constraint margins, and the small set-up);
* ``core``: loss + backward + optimizer step only (plus the inner maximization for the
  robust methods), the same library calls without the training loop's bookkeeping.

Ratios are to bc. Best of ``--repeat`` interleaved measurements. rho_a is fixed
(``--rho-a``) so that no Monte Carlo runs inside the timed region. The table is printed
for each torch thread count of ``--threads`` (default: 1, then torch's own choice, which
is what ``drsil-mj train`` uses unless given ``--threads``) and each mode of ``--modes``:
``eager`` (the default of ``drsil-mj train``) and ``compiled`` (``train.compile = true``,
``drsil-mj train --compile``: every method so, which leaves bc's plain forward eager), each
in a fresh process; the one-off compilation happens in the untimed warm-up. Targets (issue 3):
tasil <= 3x bc, dr-tasil <= (ascent steps + 3)x bc.

    python benchmarks/bench_training.py [--iterations 100] [--repeat 3] [--threads 1,0] [--modes eager,compiled]
                                        [--dtype float32]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import torch

from drsil_mj.demos import generate_demonstrations
from drsil_mj.learning.dr_tasil import WassersteinAdversary, dr_tasil_loss
from drsil_mj.learning.expert_data import ExpertData
from drsil_mj.learning.safety import SafetyConstraints, safe_loss, safety_penalty
from drsil_mj.learning.tasil import CompiledPolicy, tasil_loss
from drsil_mj.learning.train import TrainConfig, _flush_denormals, train
from drsil_mj.model import UAVModel
from drsil_mj.planner.policy import MLPPolicy
from drsil_mj.seeding import torch_generator
from drsil_mj.task import TaskConfig

CASES = {
    "bc": dict(method="bc"),
    "tasil (p=1)": dict(method="tasil"),
    "dr-tasil": dict(method="dr-tasil"),
    "drs-tasil": dict(method="drs-tasil"),
    "dr-tasil, value ascent": dict(method="dr-tasil", ascent_objective="value"),
}


def core_step(cfg: TrainConfig, demos, model: UAVModel, task: TaskConfig, rho_L: float):
    """A closure running one loss + backward + step of ``cfg`` with the library's loss functions."""
    data = ExpertData.from_demonstrations(demos, cfg.order, dtype=cfg.policy.torch_dtype)
    policy = MLPPolicy.from_demonstrations(cfg.policy, demos.s, torch_generator(0, "bench"))
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    adversary = (WassersteinAdversary(data, cfg.order, rho_L, steps=cfg.ascent_steps, objective=cfg.ascent_objective)
                 if cfg.robust else None)
    constraints = SafetyConstraints.build(model, task, rho_L, cfg.delta_s, dtype=cfg.policy.torch_dtype)
    net = CompiledPolicy(policy) if cfg.compile else policy

    def step() -> None:
        if adversary is not None:
            terms = dr_tasil_loss(net, data, adversary, cfg.aggregation_used, cfg.temperature)
        else:
            terms = tasil_loss(net, data, cfg.order, cfg.aggregation_used, cfg.temperature)
        loss = terms.total
        if cfg.safe:
            loss = safe_loss(loss, safety_penalty(policy, data.s, constraints), cfg.safety_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if adversary is not None:
            adversary.update_dual(terms.ascent)

    return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=100, help="iterations per timed run (default 100)")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved repeats, best taken (default 3)")
    ap.add_argument("--threads", default="1,0",
                    help="comma-separated torch intra-op thread counts, 0 = torch's choice (default 1,0)")
    ap.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    ap.add_argument("--rho-a", type=float, default=0.03, help="fixed rho_a (default 0.03)")
    ap.add_argument("--modes", default="eager,compiled",
                    help="comma-separated: eager and/or compiled (train.compile = true) (default: both)")
    args = ap.parse_args()
    try:
        thread_counts = [int(t) for t in args.threads.split(",")]
    except ValueError:
        thread_counts = []
    if not thread_counts or min(thread_counts) < 0:
        ap.error(f"--threads must be comma-separated integers >= 0, got {args.threads!r}")
    modes = args.modes.split(",")
    if not modes or not set(modes) <= {"eager", "compiled"}:
        ap.error(f"--modes must be comma-separated values of eager, compiled; got {args.modes!r}")
    if len(thread_counts) * len(modes) > 1:
        # Each in a fresh process: torch's thread pool keeps state across set_num_threads, and
        # 2 threads measured after 1 in one process were slower (tasil 3.3-3.5x vs 2.4-2.6x of bc).
        for mode in modes:
            for threads in thread_counts:
                subprocess.run([sys.executable, __file__, "--iterations", str(args.iterations), "--repeat",
                                str(args.repeat), "--threads", str(threads), "--modes", mode, "--dtype", args.dtype,
                                "--rho-a", repr(args.rho_a)], check=True)
        return
    if thread_counts[0]:
        torch.set_num_threads(thread_counts[0])
    measure(args, modes[0] == "compiled", generate_demonstrations(), UAVModel(), TaskConfig())


def measure(args: argparse.Namespace, compiled: bool, demos, model: UAVModel, task: TaskConfig) -> None:
    """Time every case at the current torch thread count and print the table."""
    configs = {name: TrainConfig.from_dict({**kw, "rho_a": args.rho_a, "compile": compiled,
                                                    "policy": {"dtype": args.dtype}})
               for name, kw in CASES.items()}
    rho_L = next(iter(configs.values())).rho + args.rho_a
    n = args.iterations

    def train_time(cfg: TrainConfig, iterations: int) -> float:
        t = time.perf_counter()
        train(cfg.replace(iterations=iterations), demos, seed=0, progress=False, model=model, task=task)
        return time.perf_counter() - t

    steps = {name: core_step(cfg, demos, model, task, rho_L) for name, cfg in configs.items()}
    best_train = {name: float("inf") for name in configs}
    best_core = {name: float("inf") for name in configs}
    for name, cfg in configs.items():  # warm-up
        train_time(cfg, 5)
        with _flush_denormals():
            for _ in range(3):
                steps[name]()
    for _ in range(args.repeat):
        for name, cfg in configs.items():
            best_train[name] = min(best_train[name], train_time(cfg, n) / n)
            with _flush_denormals():
                t = time.perf_counter()
                for _ in range(n):
                    steps[name]()
                best_core[name] = min(best_core[name], (time.perf_counter() - t) / n)

    print(f"{demos.n_samples} samples (full batch), {args.dtype}, {torch.get_num_threads()} torch threads, "
          f"{'compiled (train.compile)' if compiled else 'eager'}, "
          f"ascent steps {configs['dr-tasil'].ascent_steps}, best of {args.repeat} x {n} iterations")
    print(f"| {'method':24s} | train() ms/it | ratio to bc | core ms/it | ratio to bc |")
    print(f"|{'-' * 26}|---------------|-------------|------------|-------------|")
    for name in configs:
        print(f"| {name:24s} | {best_train[name] * 1e3:13.2f} | {best_train[name] / best_train['bc']:11.2f} | "
              f"{best_core[name] * 1e3:10.2f} | {best_core[name] / best_core['bc']:11.2f} |")
    k = configs["dr-tasil"].ascent_steps
    print(f"targets: tasil <= 3x bc; dr-tasil <= (ascent steps + 3)x = {k + 3}x bc\n")


if __name__ == "__main__":
    main()
