"""``drsil-mj calibrate``: rho_L = rho + rho_a for training, by Monte Carlo (paper, Sections III-A/B).

rho: the L1-DRAC bound, the max over time of W2(true system + L1-DRAC, nominal stochastic
system) under the given policy (:mod:`drsil_mj.evaluation.l1_bound`); rho_a: Proposition 1,
W2(nominal stochastic, nominal deterministic) (:mod:`drsil_mj.learning.rho`), estimated as
``train`` estimates it when ``train.rho_a`` is unset: under the expert, with ``[train]``'s
rho_a sizes and the training seed (here ``--seed``), so that the printed command trains with the
rho_L that ``reproduce`` uses. Under a policy other than the expert, its own rho_a is reported
beside (``rho_a_policy``), for comparison. Both on the position by default (``[rho] coordinates``),
in the W2-distance convention. The result feeds
``drsil-mj train --method drs-tasil --set train.rho=RHO --set train.rho_a=RHO_A``, printed with this
run's ``--config``, ``--set`` overrides and ``--seed``, so that it trains under the settings rho was
calibrated for (``reproduce`` does this step itself, under its TaSIL policy).
"""

from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .cli import _common

    _common(p, writes=True, default_out="results/calibration.json")
    p.add_argument("--policy", default="expert",
                   help="'expert', a training run directory, or your planner as MODULE:NAME or FILE.py:NAME "
                        "(default: expert)")
    p.add_argument("--plant", default="linear", choices=("linear", "mujoco"), help="plant (default: linear)")


def run(args: argparse.Namespace) -> int:
    from ..io import check_output_file, write_json
    from ..user_code import is_import_spec
    from .cli import _load_planner, _seed, _settings

    seed = _seed(args.seed)  # the flags first, before the imports of torch and the rest (seconds)
    check_output_file(args.out)
    cfg = _settings(args)

    from ..evaluation.l1_bound import estimate_rho
    from ..learning.rho import estimate_rho_a
    from ..learning.train import check_rho_coordinates, demonstrations_law, resolve_rho
    from ..model import UAVModel

    rho_cfg = cfg["rho"]
    train_cfg = cfg["train"]
    check_rho_coordinates("rho.coordinates", rho_cfg.coordinates, train_cfg.rho_a_components)
    model = UAVModel(cfg["uav"], cfg["timing"])
    planner = _load_planner(args.policy, cfg)
    plant_options = {"config": cfg["mujoco"]} if args.plant == "mujoco" else None
    print(f"estimating rho ({rho_cfg.n_initial} initial conditions x {rho_cfg.n_samples} rollouts per system) ...")
    rho = estimate_rho(model, planner, task=cfg["task"], uncertainty=cfg["uncertainty"], l1=cfg["l1"],
                       config=rho_cfg, seed=seed, plant=args.plant, plant_options=plant_options)
    print("estimating rho_a (Proposition 1) under the expert, as train does ...")
    # rho_a's initial conditions: the law of the demonstrations the run was trained on (as train draws them),
    # or the settings' demonstration law for the expert
    law = cfg["demos"].initial
    run_demos = None  # the run's record of its demonstrations (None for the expert and a planner of yours)
    if args.policy != "expert" and not is_import_spec(args.policy):
        from ..learning.checkpoint import load_run_config

        run_demos = load_run_config(args.policy).get("demos", {})
        law = demonstrations_law(run_demos.get("generating_config"))
    rho_L = resolve_rho(train_cfg.replace(rho=rho.rho, rho_a=None), model, cfg["task"], _load_planner("expert", cfg),
                        seed, law)  # train's own estimate (expert, [train] sizes, the seed, the law; a diverged
    # one refused)
    extra = {}
    if args.policy != "expert":
        print(f"estimating rho_a under {args.policy}, for comparison ...")
        extra["rho_a_policy"] = estimate_rho_a(model, planner, task=cfg["task"], law=law,
                                               n_initial=train_cfg.rho_a_initial,
                                               n_noise=train_cfg.rho_a_noise, seed=seed,
                                               components=train_cfg.rho_a_components).to_dict()
    result = {"policy": args.policy, "plant": args.plant, "seed": seed, "coordinates": rho_cfg.coordinates,
              "rho": rho.rho, "rho_ci95": list(rho.ci95), "rho_bias_corrected": rho.rho_bias_corrected,
              "rho_without_l1": rho.rho_without_l1,
              "rho_floor": rho.floor, "rho_a": rho_L["rho_a"], "rho_L": rho_L["rho_L"],
              "rho_estimate": rho.to_dict(), "rho_a_estimate": rho_L["rho_a_estimate"], **extra,
              "config": {k: cfg[k].to_dict() for k in ("rho", "l1", "uncertainty", "uav", "timing", "task", "train")}}
    write_json(args.out, result)
    print(json.dumps({k: result[k] for k in ("rho", "rho_ci95", "rho_bias_corrected", "rho_without_l1", "rho_floor",
                                             "rho_a", "rho_L")},
                     indent=2))
    print(f"wrote {args.out}\nuse: {train_command(args, rho.rho, rho_L['rho_a'], demos_file(run_demos))}")
    return 0


#: The overrides the printed training command sets itself.
_SET_BY_COMMAND = ("train.rho", "train.rho_a", "train.method")


def demos_file(run_demos: "dict | None") -> "str | None":
    """The demonstrations file a training run was trained on (from its config.json's ``demos`` record), if it
    was one that is still there."""
    from pathlib import Path

    source = (run_demos or {}).get("source")
    return source if isinstance(source, str) and Path(source).is_file() else None


def train_command(args: argparse.Namespace, rho: float, rho_a: float, demos: "str | None" = None) -> str:
    """The ``drsil-mj train`` command that trains DRS-TaSIL with this calibration: this run's settings file,
    overrides and seed (rho_a was estimated with them), the calibrated policy's demonstrations file if it
    had one, then rho and rho_a."""
    import shlex

    words = ["drsil-mj", "train", "--method", "drs-tasil"]
    if demos is not None:
        words += ["--demos", demos]
    if args.config:
        words += ["--config", args.config]
    for item in args.set:
        if item.split("=", 1)[0] not in _SET_BY_COMMAND:
            words += ["--set", item]
    if args.seed:
        words += ["--seed", str(args.seed)]
    words += ["--set", f"train.rho={rho:.6g}", "--set", f"train.rho_a={rho_a:.6g}"]
    return shlex.join(words)
