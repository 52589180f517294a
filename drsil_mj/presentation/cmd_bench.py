"""``drsil-mj bench SUITE``: run a benchmark suite (``benchmarks/<SUITE>.toml`` or a path)."""

from __future__ import annotations

import argparse
import shlex


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .cli import _common

    p.add_argument("suite", nargs="?", default="paper",
                   help="suite name (benchmarks/<name>.toml: paper, uncertainty_sweep, demos_sweep, rho_sweep) "
                        "or a .toml path (default: paper)")
    _common(p, writes=True, default_out=None, out_help="output directory (default: results/bench/<suite name>)",
            seed_default=None, seed_help="evaluation seed (default: the suite's eval_seed; the training seeds are "
                                         "the suite's training_seeds)")
    p.add_argument("--n", type=int, help="override the suite's number of evaluation rollouts")
    p.add_argument("--cache", metavar="DIR", help="stage cache for resuming (default: <out>/../.cache/<out name>)")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from .cli import _positive, _seed
    from .settings import load_settings, merge, parse_overrides

    # The flags first, before the imports of torch and the rest (seconds).
    if args.n is not None:
        _positive("--n", args.n)
    seed = _seed(args.seed) if args.seed is not None else None

    from ..suites import load_suite, run_suite

    suite = load_suite(args.suite)
    if args.n is not None:
        suite = dataclasses.replace(suite, n=args.n)
    if seed is not None:
        suite = dataclasses.replace(suite, eval_seed=seed)
    overrides = merge(load_settings(args.config), parse_overrides(args.set))  # run_suite checks them first
    run_suite(suite, out=args.out or f"results/bench/{suite.name}", cache=args.cache, overrides=overrides,
              command="drsil-mj " + " ".join(shlex.quote(a) for a in args.argv))
    return 0
