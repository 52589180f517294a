"""``drsil-mj train``: train an imitation policy (bc, tasil, dr-tasil, drs-tasil) into a run directory.

    drsil-mj train [--method tasil] [--demos PATH] [--out results/train] [--seed 0] [--device cpu]
                   [--p 1] [--iterations 1000] [--lambda 0.6] [--rho 0] ... [--config FILE] [--set train.field=value]

Every field of :class:`drsil_mj.learning.train.TrainConfig` is a flag (``--ascent-steps``
for ``ascent_steps``, ``--lambda`` for ``safety_weight``; the network's fields are
``--hidden``, ``--activation``, ``--no-normalize``, ``--dtype``; ``compile`` is ``--compile``), a ``[train]`` table of
the settings file (``[train.policy]`` for the network) or a ``--set train.field=value``
(``--set train.policy.field=value`` for the network).
Precedence: settings file < flags < ``--set``. Without ``--demos`` the default
demonstrations (the ``[demos]`` section) are generated in-process; a ``--demos`` path
that does not exist is an error. Everything is validated before any work starts.
"""

from __future__ import annotations

import argparse
from typing import Any

from ..learning.methods import METHODS
from .settings import CONFIG_HELP, build, load_settings, merge, parse_overrides

__all__ = ["add_arguments", "run"]

#: flag -> (TrainConfig field, type, help); the network's fields go to train.policy
_FLAGS: tuple[tuple[str, str, Any, str], ...] = (
    ("--p", "p", int, "TaSIL order 0, 1 or 2 (default: 0 for bc, 1 otherwise)"),
    ("--aggregation", "aggregation", str, "over time: mean, max (eq. 3) or smooth-max (default: mean for drs-tasil, "
     "smooth-max otherwise)"),
    ("--temperature", "temperature", float, "smooth-max temperature (default 3e-3)"),
    ("--iterations", "iterations", int, "full-batch iterations (default 1000)"),
    ("--lr", "lr", float, "AdamW learning rate (default 1e-3)"),
    ("--weight-decay", "weight_decay", float, "AdamW weight decay (default 1e-2)"),
    ("--schedule", "schedule", str, "learning-rate schedule: cosine (default) or constant"),
    ("--rho", "rho", float, "rho, the L1-DRAC W2 bound in m (default 0)"),
    ("--rho-a", "rho_a", float, "rho_a of Proposition 1 in m (default: Monte Carlo under the expert)"),
    ("--rho-a-components", "rho_a_components", str, "rho_a over 'position' (default) or the whole 'state'"),
    ("--rho-a-initial", "rho_a_initial", int, "initial conditions of the rho_a Monte Carlo (default 16)"),
    ("--rho-a-noise", "rho_a_noise", int, "noise paths per initial condition of the rho_a Monte Carlo (default 16)"),
    ("--delta-s", "delta_s", float, "risk level delta_s in (0, 1) (default 0.1)"),
    ("--lambda", "safety_weight", float, "safety weight lambda >= 0 of eq. (15), drs-tasil (default 0.6)"),
    ("--penalty", "penalty", str, "penalty: relu (default), elu or softplus"),
    ("--penalty-sharpness", "penalty_sharpness", float, "sharpness (1/m) of elu / softplus (default 100)"),
    ("--safety-horizon", "safety_horizon", int, "planner steps of the penalized predictions (default 1)"),
    ("--ascent-steps", "ascent_steps", int, "gradient-ascent steps of the inner sup (default 5)"),
    ("--ascent-step-size", "ascent_step_size", float, "ascent step as a fraction of 1/(2 gamma), (0, 1] (default 1)"),
    ("--gamma", "gamma", float, "initial Lagrange multiplier gamma > 0 (default 1)"),
    ("--dual-rate", "dual_rate", float, "dual update rate of log gamma in [0, 1] (default 0.5; 0: fixed gamma)"),
    ("--gamma-mode", "gamma_mode", str, "per-state (default) or shared gamma"),
    ("--perturb", "perturb", str, "the adversary perturbs the 'state' x (default), 'all' of s, or the 'position' p"),
    ("--ascent-objective", "ascent_objective", str, "ascent on the per-state 'loss' (default) or its 'value' term"),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``drsil-mj train``."""
    p.add_argument("--config", metavar="FILE", help=CONFIG_HELP)
    p.add_argument("--set", metavar="SECTION.FIELD=VALUE", action="append", default=[],
                   help="override one setting (repeatable), e.g. --set train.safety_weight=10")
    p.add_argument("--out", metavar="RUN_DIR", default="results/train",
                   help="run directory for policy.pt, config.json, log.csv (default: results/train)")
    p.add_argument("--seed", type=int, default=0, help="the run's seed (default: 0)")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="training method (default: tasil)")
    p.add_argument("--demos", metavar="PATH",
                   help="demonstrations .npz (default: generate the default ones in-process)")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's choice)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--compile", action="store_true", default=None,
                   help="run the policy's derivatives as torch.compile graphs (faster iterations after a "
                        "one-off compilation; needs a C++ compiler on CPU)")
    for flag, field, tp, help_text in _FLAGS:
        p.add_argument(flag, dest=field, type=tp, default=None, help=help_text)
    p.add_argument("--hidden", type=int, nargs="+", help="hidden layer widths (default: 32 32)")
    p.add_argument("--activation", help="hidden activation: gelu (default), tanh, silu, elu, relu")
    p.add_argument("--no-normalize", action="store_true", help="no input normalization")
    p.add_argument("--dtype", choices=("float32", "float64"), help="network dtype (default float32)")


def _train_layers(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """File < flags < --set; the network's fields (``[train.policy]``, ``--hidden`` ..., ``--set train.policy.f=v``)
    merge field by field like any nested table (:func:`~drsil_mj.presentation.settings.merge`)."""
    flags: dict[str, Any] = {field: getattr(args, field) for _, field, _, _ in _FLAGS
                             if getattr(args, field) is not None}
    if args.method is not None:
        flags["method"] = args.method
    if args.compile:
        flags["compile"] = True
    policy_flags = {k: v for k, v in dict(hidden=args.hidden, activation=args.activation, dtype=args.dtype,
                                          normalize=False if args.no_normalize else None).items() if v is not None}
    if policy_flags:
        flags["policy"] = policy_flags
    return merge(load_settings(args.config), {"train": flags}, parse_overrides(args.set))


def run(args: argparse.Namespace) -> int:
    """Validate, load or generate the demonstrations, train, write the run directory."""
    from ..io import check_output_directory
    from .cli import _positive, _seed, warn_if_settings_differ

    # The flags first, before the imports of torch and the rest (seconds).
    _seed(args.seed)
    check_output_directory(args.out)  # before the demonstrations and the training, not after
    if args.threads is not None:
        _positive("--threads", args.threads)

    import torch

    from ..demos import Demonstrations, generate_demonstrations
    from ..learning.methods import ROBUST_METHODS
    from ..learning.train import resolve_device, train
    from ..model import UAVModel
    from ..planner.expert import ExpertPlanner

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cfg = build(_train_layers(args))
    train_cfg = cfg["train"]
    resolve_device(args.device)
    model = UAVModel(cfg["uav"], cfg["timing"])
    if args.demos is not None:
        demos = Demonstrations.load(args.demos)
        source = str(args.demos)
        warn_if_settings_differ(demos.config, cfg, "the demonstrations were generated",
                                ("uav", "task", "timing", "expert"))
    else:
        demos_cfg = cfg["demos"].replace(hessian=True) if train_cfg.order == 2 else cfg["demos"]
        demos = generate_demonstrations(demos_cfg, uav=cfg["uav"], timing=cfg["timing"], task=cfg["task"],
                                        expert=cfg["expert"])
        source = "generated in-process"
    expert = ExpertPlanner(cfg["task"], cfg["expert"], cfg["timing"].planner_period)
    result = train(train_cfg, demos, seed=args.seed, out=args.out, device=args.device, model=model,
                   task=cfg["task"], expert=expert, demos_source=source, progress=not args.no_progress)
    final = result.log[-1]
    terms = ", ".join(f"{k} {v:.4g}" for k, v in final.items() if k not in ("iteration", "lr"))
    rho_L = f"rho_L = {result.rho['rho_L']:.4g} m"
    if train_cfg.method in ROBUST_METHODS:
        rho = (f"{rho_L} (rho {result.rho['rho']:.4g} + rho_a {result.rho['rho_a']:.4g}, "
               f"{result.rho['rho_a_source']})")
    else:  # recorded in config.json all the same, for comparison
        rho = f"{train_cfg.method} does not use rho_L ({rho_L}, recorded)"
    print(f"trained {train_cfg.method} (p = {train_cfg.order}) for {train_cfg.iterations} iterations on "
          f"{demos.n_samples} samples; {rho}")
    print(f"final: {terms}")
    print(f"wrote {result.run_dir / 'policy.pt'}, config.json and log.csv")
    return 0
