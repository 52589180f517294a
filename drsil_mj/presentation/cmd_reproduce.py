"""``drsil-mj reproduce``: the whole paper on both plants into ``--out`` (see :mod:`drsil_mj.reproduce`)."""

from __future__ import annotations

import argparse
import shlex

from ..config import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .cli import _common

    _common(p, writes=True, default_out="results/paper")
    p.add_argument("--n", type=int, help="evaluation rollouts per case and plant (default 100)")
    p.add_argument("--plants", nargs="+", choices=("linear", "mujoco"), help="plants (default: both)")
    p.add_argument("--video", action="store_true", help="also render the 2 x 2 mosaic video (MuJoCo)")
    p.add_argument("--no-calibrate", action="store_true", help="use train.rho instead of the Monte Carlo estimate")
    p.add_argument("--cache", metavar="DIR", help="stage cache for resuming (default: <out>/../.cache/<out name>)")


def run(args: argparse.Namespace) -> int:
    from .cli import _seed, _settings
    from .settings import load_settings, merge, parse_overrides, refuse_unread

    seed = _seed(args.seed)  # the flags first, before the imports of torch and the rest (seconds)
    if args.out is None:
        raise ConfigError("--out must name a directory")
    layer = {k: v for k, v in dict(n=args.n, plants=args.plants, video=True if args.video else None,
                                   calibrate=False if args.no_calibrate else None).items() if v is not None}
    settings = _settings(args, reproduce=layer)
    given = merge(load_settings(args.config), parse_overrides(args.set))
    unused = {"demos.seed": "the demonstrations are drawn with the run's --seed",
              "train.method": "reproduce trains TaSIL, then DRS-TaSIL",
              "rho": "reproduce sizes its calibration with reproduce.rho (e.g. --set reproduce.rho.n_samples=50)"}
    if settings["reproduce"].calibrate:
        unused["train.rho"] = "rho is calibrated by Monte Carlo under the TaSIL policy (--no-calibrate uses train.rho)"
    refuse_unread("reproduce", given, unused)

    from ..reproduce import reproduce

    reproduce(settings, out=args.out, seed=seed, cache=args.cache,
              command="drsil-mj " + " ".join(shlex.quote(a) for a in args.argv))
    return 0
