"""The ``drsil-mj`` command line: one verb per stage of the paper's pipeline.

    drsil-mj model      print (or --json) the matrices and gains
    drsil-mj demos      generate the expert demonstrations
    drsil-mj train      train a policy: bc, tasil, dr-tasil, drs-tasil
    drsil-mj calibrate  estimate rho (L1-DRAC bound) and rho_a (Proposition 1): rho_L for training
    drsil-mj evaluate   Monte Carlo evaluation of the expert or a trained policy
    drsil-mj reproduce  the whole paper on both plants into results/paper
    drsil-mj render     offscreen video (MP4 / GIF) of MuJoCo rollouts
    drsil-mj bench      a benchmark suite from benchmarks/

Every verb that writes takes ``--out PATH`` and ``--seed N`` and runs on its
defaults with no other flag; ``--config FILE`` (JSON/TOML) and
``--set section.field=value`` change any configuration, validated before any work.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import warnings
from typing import Any, Callable, Iterator, Optional, Sequence

import numpy as np

from .. import __version__
from ..config import ConfigError
from ..io import check_output_directory, check_output_file
from ..user_code import import_spec
from ..user_code import is_import_spec as _is_import_spec
from . import cmd_bench, cmd_calibrate, cmd_render, cmd_reproduce, cmd_train
from .settings import CONFIG_HELP, build, load_settings, merge, parse_overrides

__all__ = ["main"]

#: verb -> (add its arguments, run it, one-line help)
VERBS: dict[str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int], str]] = {}


def _common(p: argparse.ArgumentParser, *, writes: bool, default_out: Optional[str] = None,
            out_help: Optional[str] = None, seed_default: Optional[int] = 0,
            seed_help: str = "the run's seed (default: 0)") -> None:
    p.add_argument("--config", metavar="FILE", help=CONFIG_HELP)
    p.add_argument("--set", metavar="SECTION.FIELD=VALUE", action="append", default=[],
                   help="override one setting (repeatable), e.g. --set uav.psi_0=0.1")
    if writes:
        p.add_argument("--out", metavar="PATH", default=default_out,
                       help=out_help or f"output path (default: {default_out})")
        p.add_argument("--seed", type=int, default=seed_default, help=seed_help)


def _settings(args: argparse.Namespace, **cli_layer: dict[str, Any]) -> dict[str, Any]:
    layers = [load_settings(args.config), {k: v for k, v in cli_layer.items() if v}, parse_overrides(args.set)]
    return build(merge(*layers))


def _seed(value: int) -> int:
    if value < 0:
        raise ConfigError(f"--seed must be a non-negative integer, got {value}")
    return value


def _positive(flag: str, value: int) -> int:
    """A count flag's value (--n, --threads): a positive integer."""
    if value < 1:
        raise ConfigError(f"{flag} must be a positive integer, got {value}")
    return value


# --- model ---------------------------------------------------------------------------------
def _model_parser(p: argparse.ArgumentParser) -> None:
    _common(p, writes=False)
    p.add_argument("--json", action="store_true", help="print every matrix as JSON")


def _model_run(args: argparse.Namespace) -> int:
    from ..model import UAVModel

    cfg = _settings(args)
    model = UAVModel(cfg["uav"], cfg["timing"])
    if args.json:
        print(json.dumps(model.to_dict(), indent=2))
        return 0
    np.set_printoptions(precision=4, suppress=True, linewidth=160)
    print(f"UAV: {cfg['uav']}\nTiming: {cfg['timing']}")
    for name in ("A_q", "B_q", "K", "L", "A_mu", "B_c", "A_sigma", "A_p", "B_p"):
        print(f"\n{name} {getattr(model, name).shape}:\n{getattr(model, name)}")
    eig = np.linalg.eigvals(model.A_mu)
    print(f"\nA_mu eigenvalues (max real part {eig.real.max():.4f}, Hurwitz: {eig.real.max() < 0}):\n"
          f"{np.sort_complex(eig)}")
    rho = max(abs(np.linalg.eigvals(model.A)))
    print(f"Euler A = I + A_mu dt: spectral radius {rho:.6f} (Schur: {rho < 1})")
    return 0


VERBS["model"] = (_model_parser, _model_run, "print the UAV model's matrices and gains")


# --- demos ---------------------------------------------------------------------------------
def _demos_parser(p: argparse.ArgumentParser) -> None:
    _common(p, writes=True, default_out="results/demos.npz", seed_default=None,
            seed_help="the demonstrations' seed (default: the settings' demos.seed, 0)")
    p.add_argument("--n-rollouts", type=int, help="number of demonstrations (default 10)")
    p.add_argument("--steps", type=int, help="planner steps per demonstration (default 150)")
    p.add_argument("--hessian", action="store_true", help="also store the expert Hessians (TaSIL p = 2)")


def _demos_run(args: argparse.Namespace) -> int:
    demos_layer = {k: v for k, v in dict(n_rollouts=args.n_rollouts, steps=args.steps,
                                         hessian=True if args.hessian else None).items() if v is not None}
    if args.seed is not None:  # a flag overrides the settings file's [demos] seed; no flag keeps it
        demos_layer["seed"] = _seed(args.seed)
    check_output_file(args.out)
    cfg = _settings(args, demos=demos_layer)

    from ..demos import generate_demonstrations

    data = generate_demonstrations(cfg["demos"], uav=cfg["uav"], timing=cfg["timing"], task=cfg["task"],
                                   expert=cfg["expert"])
    path = data.save(args.out)
    print(f"wrote {data.n_rollouts} demonstrations x {data.steps} planner steps "
          f"({data.n_samples} samples{', with Hessians' if data.hessian is not None else ''}) to {path}")
    return 0


VERBS["demos"] = (_demos_parser, _demos_run, "generate expert demonstrations on the nominal model")


# --- evaluate ------------------------------------------------------------------------------
def _evaluate_parser(p: argparse.ArgumentParser) -> None:
    _common(p, writes=True, default_out="results/evaluate")
    p.add_argument("--policy", default="expert",
                   help="'expert', a training run directory, or your planner as MODULE:NAME or FILE.py:NAME (a "
                        "planner object, or a class or function that makes one with no arguments; default: expert)")
    p.add_argument("--plant", default="linear", choices=("linear", "mujoco"), help="plant (default: linear)")
    p.add_argument("--uncertain", action="store_true", help="true system: epistemic + aleatoric uncertainty")
    p.add_argument("--l1", action="store_true", help="augment with L1-DRAC")
    p.add_argument("--augmentation", metavar="SPEC",
                   help="your own controller in L1-DRAC's slot instead of --l1: MODULE:NAME or FILE.py:NAME of its "
                        "factory (model, n, plant), e.g. the class (drsil_mj.control.augmentation)")
    p.add_argument("--n", type=int, default=100, help="number of rollouts (default 100)")


def _expert(cfg: dict[str, Any]) -> Any:
    """The expert of the settings: the planner of ``--policy expert`` and the imitation gaps' reference."""
    from ..planner.expert import ExpertPlanner

    return ExpertPlanner(cfg["task"], cfg["expert"], cfg["timing"].planner_period)


def _load_planner(spec: str, cfg: dict[str, Any]) -> Any:
    if spec == "expert":
        return _expert(cfg)
    if _is_import_spec(spec):
        obj = import_spec(spec, "--policy")
        if isinstance(obj, type) or (callable(obj) and not hasattr(obj, "act") and not _is_module(obj)):
            try:
                obj = obj()
            except Exception as e:
                raise ConfigError(f"--policy {spec}: making the planner with no arguments failed: "
                                  f"{type(e).__name__}: {e}") from e
        if not (hasattr(obj, "act") or _is_module(obj)):
            raise ConfigError(f"--policy {spec} is a {type(obj).__name__}, not a planner: an object with act(s) or a "
                              "torch.nn.Module (README, \"Your own planner, from Python\")")
        return obj
    from ..learning.checkpoint import load_policy, load_run_config

    policy = load_policy(spec)
    warn_if_settings_differ(load_run_config(spec), cfg, "the policy was trained")
    return policy


def load_augmentation(spec: str) -> Any:
    """The factory that ``--augmentation SPEC`` names (evaluate, render), checked before any work."""
    from ..control.augmentation import from_spec

    return from_spec(spec, "--augmentation", l1_hint="use --l1 (its settings in [l1] / --set l1.*)")


@contextlib.contextmanager
def augmentation_named(spec: Optional[str]) -> Iterator[None]:
    """A contract error of the controller that ``--augmentation SPEC`` names, raised when the loop builds it or first
    calls it (evaluate, render), as a ConfigError that names the flag and the spec."""
    from ..control.augmentation import AugmentationError

    try:
        yield
    except AugmentationError as e:
        if spec is None:
            raise
        raise ConfigError(f"--augmentation {spec}: {e}") from e


def _is_module(obj: Any) -> bool:
    torch = sys.modules.get("torch")  # a torch module can only come from a process that imported torch
    return torch is not None and isinstance(obj, torch.nn.Module)


def warn_if_settings_differ(recorded: dict[str, Any], cfg: dict[str, Any], made: str,
                            sections: Sequence[str] = ("uav", "task", "timing")) -> list[str]:
    """Warn (on stderr) about each setting that a policy or a dataset was ``made`` under (its recorded
    config) and that differs from this run's, and return the lines. The horizon may differ. Running under
    other settings may be the point (a robustness test), so these are warnings, not errors."""
    out = []
    for section in sections:
        then, now = recorded.get(section), cfg[section].to_dict()
        if not isinstance(then, dict):
            continue
        for field, value in now.items():
            if (section, field) != ("timing", "horizon") and field in then and then[field] != value:
                out.append(f"{made} with {section}.{field} = {then[field]!r}; this run uses {value!r}")
    for line in out:
        print(f"warning: {line}", file=sys.stderr)
    return out


def _evaluate_run(args: argparse.Namespace) -> int:
    _positive("--n", args.n)  # the flags first, before the imports of torch and the rest (seconds)
    seed = _seed(args.seed)
    if args.l1 and args.augmentation is not None:
        raise ConfigError("--l1 and --augmentation fill the same slot (U = U* + U_a): give one of them")
    check_output_directory(args.out)
    cfg = _settings(args)

    from ..evaluation.monte_carlo import evaluate
    from ..model import UAVModel

    _warn_unused_overrides(args, {"uncertainty": ("--uncertain", args.uncertain), "l1": ("--l1", args.l1)})
    model = UAVModel(cfg["uav"], cfg["timing"])
    planner = _load_planner(args.policy, cfg)
    augmentation = None
    if args.augmentation is not None:
        from ..user_code import spec_digest

        augmentation = load_augmentation(args.augmentation)
        augmentation_sha256 = spec_digest(args.augmentation, "--augmentation")
    l1 = cfg.get("l1") if args.l1 else None
    if args.l1 and l1 is None:
        raise ConfigError("--l1 needs the L1-DRAC layer (drsil_mj.control.l1_drac)")
    plant_options = {"config": cfg["mujoco"]} if args.plant == "mujoco" and "mujoco" in cfg else None
    with augmentation_named(args.augmentation):
        ev = evaluate(planner, model=model, task=cfg["task"], plant=args.plant,
                      uncertainty=cfg["uncertainty"] if args.uncertain else None, l1=l1, augmentation=augmentation,
                      n=args.n, seed=seed, expert=_expert(cfg), plant_options=plant_options, progress=True)
    # The run's flags, then every settings section; "uncertainty" and "l1" are the configs that ran, null without
    # --uncertain / --l1 (as a pipeline evaluation records them): the sections would otherwise show settings that
    # did not run.
    ev.metrics["config"] = {"policy": args.policy, "plant": args.plant, "uncertain": args.uncertain,
                            "augmentation": args.augmentation, **{k: v.to_dict() for k, v in cfg.items()},
                            **({"augmentation_sha256": augmentation_sha256} if augmentation is not None else {}),
                            "uncertainty": cfg["uncertainty"].to_dict() if args.uncertain else None,
                            "l1": l1.to_dict() if l1 is not None else None}
    plant_info = {k: v for k, v in ev.trajectory.info.items() if not isinstance(v, np.ndarray)}
    if plant_info:  # the MuJoCo plant's actuator clipping and MuJoCo warnings
        ev.metrics["plant_info"] = plant_info
    out = ev.save(args.out)
    print(_metrics_table(ev.metrics))
    if ev.metrics["n_diverged"]:  # flagged, never dropped: say so, as the table's n/a gaps may hide it
        floor = plant_info.get("floor_contacts", 0)
        crashed = f"; {floor} of them touched the floor (crashed)" if floor else ""
        print(f"warning: {ev.metrics['n_diverged']} of {ev.metrics['n_rollouts']} rollouts diverged{crashed} (flagged "
              "in trajectories.npz's diverged and diverged_step; the imitation gap and tracking errors leave them out)",
              file=sys.stderr)
    print(f"wrote {out / 'metrics.json'} and {out / 'trajectories.npz'}")
    return 0


def _warn_unused_overrides(args: argparse.Namespace, needs: dict[str, tuple[str, bool]]) -> None:
    """Warn (on stderr) about each ``--set`` of a section that this run does not use, its flag (given or not) being
    off (e.g. ``--set uncertainty.amplitude_scale=2`` without ``--uncertain``: a nominal run). A ``--config`` file
    may hold every section for several verbs, so only the overrides of this command line are named."""
    given = parse_overrides(args.set)
    for section, (flag, on) in needs.items():
        if given.get(section) and not on:
            fields = ", ".join(f"{section}.{f}" for f in given[section])
            print(f"warning: --set {fields} is not used without {flag} (the run records {section} as null)",
                  file=sys.stderr)


def _metrics_table(m: dict[str, Any]) -> str:
    from ..evaluation.metrics import METRIC_KEYS

    rows = ["| metric | value | 95% CI |", "|---|---|---|"]
    for k in METRIC_KEYS:
        v = m[k]
        if v["value"] is None:
            rows.append(f"| {k} | n/a | |")
            continue
        rows.append(f"| {k} | {v['value']:.4g} | [{v['ci95'][0]:.4g}, {v['ci95'][1]:.4g}] |")
    rows.append(f"| n_rollouts | {m['n_rollouts']} | |")
    rows.append(f"| n_diverged | {m['n_diverged']} | |")
    return "\n".join(rows)


VERBS["evaluate"] = (_evaluate_parser, _evaluate_run,
                     "Monte Carlo evaluation of the expert, a trained policy or your own planner")
# The verbs of the other layers live in their own modules (add_arguments, run).
VERBS["train"] = (cmd_train.add_arguments, cmd_train.run, "train an imitation policy: bc, tasil, dr-tasil, drs-tasil")
VERBS["calibrate"] = (cmd_calibrate.add_arguments, cmd_calibrate.run,
                      "estimate rho (L1-DRAC bound) and rho_a (Proposition 1): rho_L for training")
VERBS["reproduce"] = (cmd_reproduce.add_arguments, cmd_reproduce.run,
                      "the whole paper on both plants: demos, training, calibration, evaluation, figures")
VERBS["render"] = (cmd_render.add_arguments, cmd_render.run, cmd_render.HELP)
VERBS["bench"] = (cmd_bench.add_arguments, cmd_bench.run, "run a benchmark suite from benchmarks/")


# --- entry point ---------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drsil-mj", description="Distributionally robust and safe imitation "
                                     "learning on a quadrotor: the paper's linear model and a MuJoCo rigid body.")
    parser.add_argument("--version", action="version", version=f"drsil-mj {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    parser.verb_parsers = {}  # type: ignore[attr-defined]  (main reports a verb's unknown option with its usage)
    for name, (add, _, help_text) in VERBS.items():
        parser.verb_parsers[name] = p = sub.add_parser(name, help=help_text, description=help_text)  # type: ignore
        add(p)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    verb_at = next((i for i, a in enumerate(argv) if a in VERBS), None)
    if verb_at is not None:  # a verb's option before the verb: argparse would take its value for the verb
        options = parser.verb_parsers[argv[verb_at]]._option_string_actions  # type: ignore[attr-defined]
        misplaced = [a for a in argv[:verb_at] if a.split("=")[0] in options and a not in ("-h", "--help")]
        if misplaced:
            parser.error(f"{misplaced[0]} is an option of the verb: write it after the verb, e.g. "
                         f"drsil-mj {argv[verb_at]} {' '.join(argv[:verb_at])} ...")
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # after the verb: said by the verb's own parser, with its usage; before it: by the top level
        before = argv[:argv.index(args.verb)] if args.verb in argv else argv
        (parser if any(u in before for u in unknown) else parser.verb_parsers[args.verb]).error(
            f"unrecognized arguments: {' '.join(unknown)}")
    args.argv = argv  # the exact command, for the provenance of results
    _, run, _ = VERBS[args.verb]
    previous = _terminate_like_ctrl_c()
    try:
        with warnings.catch_warnings():
            # a library warning (e.g. TightenedSetWarning) reads as one line of the command, not a source line
            warnings.showwarning = lambda message, category, *_, **__: print(
                f"drsil-mj {args.verb}: warning: {message} ({category.__name__})", file=sys.stderr)
            rc = run(args)
            sys.stdout.flush()  # the output's last block is written here, where a closed pipe is caught, not at exit
            return rc
    except (ConfigError, FileNotFoundError, ValueError) as e:
        print(f"drsil-mj {args.verb}: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        if "MUJOCO_GL" not in str(e):  # mujoco refuses, at import, a MUJOCO_GL it does not know
            raise
        print(f"drsil-mj {args.verb}: error: {e}; use MUJOCO_GL=egl or MUJOCO_GL=osmesa for offscreen rendering, "
              "or unset it", file=sys.stderr)
        return 2
    except BrokenPipeError as e:
        if not _stdout_gone():  # another pipe (e.g. to ffmpeg): an error like any other
            print(f"drsil-mj {args.verb}: error: {e}", file=sys.stderr)
            return 1
        return 141  # the reader of standard output left (`drsil-mj model | head`): stop quietly, as after SIGPIPE
    except OSError as e:  # e.g. a disk that filled up, or a folder on the way that is a file
        print(f"drsil-mj {args.verb}: error: {e}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ImportError) as e:
        # Ctrl-C during a C extension's initialization (mujoco's, in the first seconds) surfaces as its ImportError
        interrupt = e if isinstance(e, KeyboardInterrupt) else e.__cause__ or e.__context__
        if not isinstance(interrupt, KeyboardInterrupt):
            raise
        print(f"drsil-mj {args.verb}: {'terminated' if isinstance(interrupt, Terminated) else 'interrupted'}; no "
              "partial result file was left behind", file=sys.stderr)
        return 143 if isinstance(interrupt, Terminated) else 130
    finally:
        if previous is not _NOT_SET:
            signal.signal(signal.SIGTERM, previous)


def _stdout_gone() -> bool:
    """Whether standard output is a pipe whose reader has gone (poll says POLLERR); if so, point it at
    /dev/null, so that Python's flush at exit does not report the broken pipe once more."""
    try:
        import select

        fd = sys.stdout.fileno()
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        if not any(events & select.POLLERR for _, events in poller.poll(0)):
            return False
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # no poll (Windows), no file descriptor (a captured stream)
        return False
    return True


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the run is, so that it cleans up as after Ctrl-C (temporaries removed)."""


def _terminate_like_ctrl_c() -> Any:
    """Make SIGTERM (kill, a scheduler's time limit) unwind the run like Ctrl-C; return the handler it replaced
    (_NOT_SET where it cannot be set: not the main thread)."""
    def handler(signum: int, frame: Any) -> None:
        raise Terminated()

    try:
        if signal.getsignal(signal.SIGTERM) is signal.SIG_IGN:  # started to ignore it (nohup-like): keep that
            return _NOT_SET
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:
        return _NOT_SET
    return signal.SIG_DFL if previous is None else previous  # (None: a handler set from outside Python)


_NOT_SET = object()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
