"""``drsil-mj bench SUITE``: run a benchmark suite (``benchmarks/<SUITE>.toml`` or a path)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .cli import _common

    p.add_argument("suite", nargs="?", default="paper",
                   help="suite name (benchmarks/<name>.toml: paper, uncertainty_sweep, demos_sweep, rho_sweep) "
                        "or a .toml path (default: paper)")
    _common(p, writes=True, default_out=None)
    p.add_argument("--n", type=int, help="override the suite's number of evaluation rollouts")
    p.add_argument("--cache", metavar="DIR", help="stage cache for resuming (default: <out>/../.cache/<out name>)")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from ..config import ConfigError
    from ..suites import load_suite, run_suite
    from .settings import load_settings, merge, parse_overrides

    suite = load_suite(args.suite)
    if args.n is not None:
        if args.n < 1:
            raise ConfigError(f"--n must be a positive integer, got {args.n}")
        suite = dataclasses.replace(suite, n=args.n)
    if args.seed:
        suite = dataclasses.replace(suite, eval_seed=args.seed)
    overrides = merge(load_settings(args.config), parse_overrides(args.set))
    from .settings import build

    for point in suite.points():  # validate the overrides at every point before running anything
        build(merge(suite.settings_at(point), overrides))
    run_suite(suite, out=args.out or f"results/bench/{suite.name}", cache=args.cache, overrides=overrides)
    return 0
