"""``drsil-mj render``: an offscreen video (MP4 or GIF) of rigid-body rollouts.

    drsil-mj render                                   # expert, nominal, rollout 0, top-down, 15 s at 30 fps
    drsil-mj render --case tasil_uncertain --policy RUN_DIR --camera chase --out results/render/chase.mp4
    drsil-mj render --uncertain --l1 --n 20 --rollout 0,7,13   # three rollouts of a 20-rollout evaluation, tiled
    drsil-mj render --mosaic --policy TASIL_RUN --robust-policy DRS_TASIL_RUN --out results/render/mosaic.gif

The rollouts are those of a seeded Monte Carlo evaluation on the MuJoCo plant
(:func:`~drsil_mj.evaluation.monte_carlo.evaluate`, the same initial conditions and
uncertainty as ``drsil-mj evaluate --plant mujoco`` with the same ``--seed`` and ``--n``);
their recorded states are replayed (:mod:`drsil_mj.presentation.video`), and the metrics of
the evaluation and the statistics of each shown rollout are printed, so the picture and the
numbers are of the same runs. Every option is checked before any work starts.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any, Optional

from ..config import ConfigError
from ..evaluation.cases import PAPER_CASES
from .video import (ANTIALIAS_SAMPLES, CAMERAS, MOSAIC_CASES, PANEL_TITLES, Clip, GLBackendError, VideoConfig,
                    check_output_path, render_video, select_gl_backend)

__all__ = ["HELP", "add_arguments", "run", "CASE_CONDITIONS"]

HELP = "offscreen video (MP4 or GIF) of MuJoCo rollouts, replayed from their recorded states"
DEFAULT_OUT = "results/render/video.mp4"
DEFAULT_MOSAIC_OUT = "results/render/mosaic.mp4"

#: case -> (uncertain, L1-DRAC, uses the robust policy), from the paper's Fig. 1 (drsil_mj.evaluation.cases).
CASE_CONDITIONS = {c.name: (c.uncertain, c.l1, c.method == "drs-tasil") for c in PAPER_CASES}


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .cli import _common

    _common(p, writes=True, default_out=f"{DEFAULT_OUT}; {DEFAULT_MOSAIC_OUT} with --mosaic")
    p.set_defaults(out=None)
    p.description = (f"{HELP}. Writes --out (default {DEFAULT_OUT}, or {DEFAULT_MOSAIC_OUT} with --mosaic); "
                     "the format follows the suffix: .mp4 (H.264) or .gif.")
    g = p.add_argument_group("what to run")
    g.add_argument("--policy", default="expert",
                   help="'expert', a training run directory, or your planner as MODULE:NAME or FILE.py:NAME (the "
                        "TaSIL policy of the paper's cases; default expert)")
    g.add_argument("--robust-policy", metavar="RUN_DIR",
                   help="policy of drs_tasil_l1_uncertain (distributionally robust and safe TaSIL; default: --policy)")
    g.add_argument("--case", choices=MOSAIC_CASES,
                   help="one of the paper's cases (sets the uncertainty, L1-DRAC and which policy); "
                        "default: no uncertainty, no L1-DRAC")
    g.add_argument("--uncertain", action="store_true", help="true system: epistemic + aleatoric uncertainty")
    g.add_argument("--l1", action="store_true", help="augment the policy with L1-DRAC")
    g.add_argument("--augmentation", metavar="SPEC",
                   help="your own controller in L1-DRAC's slot instead of --l1: MODULE:NAME or FILE.py:NAME of its "
                        "factory (model, n, plant), as evaluate's")
    g.add_argument("--mosaic", action="store_true",
                   help="the paper's four cases side by side, 2 x 2 with captions (default panels 320 x 240)")
    g.add_argument("--n", type=int, default=1, help="rollouts of the evaluation (default 1)")
    g.add_argument("--rollout", default="0", metavar="INDEX[,INDEX...]",
                   help="which rollout(s) of the evaluation to show, 0 <= INDEX < --n (several: tiled; default 0)")
    v = p.add_argument_group("the picture")
    v.add_argument("--camera", default="top_down", help=f"camera: {' or '.join(CAMERAS)} (default top_down)")
    v.add_argument("--width", type=int, help="frame (panel) width in pixels (default 640; 320 with --mosaic)")
    v.add_argument("--height", type=int, help="frame (panel) height in pixels (default 480; 240 with --mosaic)")
    v.add_argument("--fps", type=int, default=30, help="frames per second (default 30)")
    v.add_argument("--duration", type=float, help="seconds to show from t = 0 (default: the whole rollout)")
    v.add_argument("--trail", type=float, default=3.0, help="seconds of fading trail (default 3; 0: none)")
    v.add_argument("--antialias", type=int, default=0,
                   help=f"multisample anti-aliasing: {', '.join(map(str, ANTIALIAS_SAMPLES))} samples (default 0)")
    v.add_argument("--view-span", type=float, default=3.0,
                   help="top-down camera: the view's height in circle radii (default 3; smaller zooms in)")
    v.add_argument("--no-overlay", action="store_true", help="no time / constraint-distance strip")
    v.add_argument("--no-shadows", action="store_true", help="no shadows (faster)")


def _parse_rollouts(text: str, n: int) -> list[int]:
    try:
        idx = [int(s) for s in str(text).split(",") if s.strip() != ""]
    except ValueError:
        raise ConfigError(f"--rollout must be an integer index or comma-separated indices, got {text!r}") from None
    if not idx:
        raise ConfigError(f"--rollout must name at least one rollout index, got {text!r}")
    if min(idx) < 0:
        raise ConfigError(f"--rollout indices are 0 or more (rollout 0 is the first), got {text!r}")
    bad = [i for i in idx if not 0 <= i < n]
    if bad:
        raise ConfigError(f"--rollout index {bad[0]} is out of range for --n {n} (allowed 0 ... {n - 1}); "
                          f"pass --n {max(idx) + 1} or more")
    if len(set(idx)) != len(idx):
        raise ConfigError(f"--rollout names a rollout twice: {text!r}")
    return idx


def _video_config(args: argparse.Namespace) -> VideoConfig:
    w_default, h_default = (320, 240) if args.mosaic else (640, 480)
    return VideoConfig(camera=args.camera, width=w_default if args.width is None else args.width,
                       height=h_default if args.height is None else args.height, fps=args.fps,
                       duration=args.duration, trail=args.trail, overlay=not args.no_overlay,
                       shadows=not args.no_shadows, antialias=args.antialias, view_span=args.view_span)


def _cases(args: argparse.Namespace) -> list[tuple[str, bool, bool, bool]]:
    """(label, uncertain, l1, robust policy) of each evaluation to run."""
    if args.mosaic:
        if args.case or args.uncertain or args.l1:
            raise ConfigError("--mosaic shows the paper's four cases; it takes no --case, --uncertain or --l1")
        return [(c, *CASE_CONDITIONS[c]) for c in MOSAIC_CASES]
    if args.case:
        if args.uncertain or args.l1:
            raise ConfigError(f"--case {args.case} sets the uncertainty and L1-DRAC itself; "
                              "give either --case or --uncertain / --l1")
        return [(args.case, *CASE_CONDITIONS[args.case])]
    return [("", args.uncertain, args.l1, False)]


def _l1_config(cfg: dict[str, Any]) -> Any:
    """The run's L1Config (the settings' [l1] section), built lazily: the L1-DRAC layer may be absent."""
    if cfg.get("l1") is not None:
        return cfg["l1"]
    try:
        from ..control.l1_drac import L1Config
    except ImportError as e:
        raise ConfigError(f"L1-DRAC was asked for, but its layer (drsil_mj.control.l1_drac) is not available: "
                          f"{e}") from e
    return L1Config()


def _check_policy(flag: str, spec: Optional[str]) -> None:
    from ..user_code import is_import_spec

    if spec is not None and spec != "expert" and not Path(spec).is_dir() and not is_import_spec(spec):
        raise ConfigError(f"{flag} must be 'expert', an existing training run directory, or MODULE:NAME / "
                          f"FILE.py:NAME of your planner; {spec!r} is none of them")


def _planner(spec: str, cfg: dict[str, Any]) -> Any:
    """The expert, or the trained policy of a run directory (the learning layer is imported only then)."""
    from .cli import _load_planner

    try:
        return _load_planner(spec, cfg)
    except ImportError as e:
        raise ConfigError(f"loading the policy {spec!r} needs the learning layer (drsil_mj.learning.checkpoint), "
                          f"which is not available: {e}") from e


def _g(value: Any, digits: int = 4) -> str:
    """A metric for the log: n/a where it is null or NaN (e.g. the gap of rollouts that all diverged)."""
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.{digits}g}"


def _describe(policy: str, uncertain: bool, l1: bool, augmentation: Optional[str] = None) -> str:
    from ..user_code import is_import_spec, spec_parts

    if policy == "expert":
        name = "Expert"
    else:
        name = spec_parts(policy)[1] if is_import_spec(policy) else Path(policy).name
    slot = " + L1-DRAC" if l1 else f" + {spec_parts(augmentation)[1]}" if augmentation else ""
    return f"{name}{slot}, {'with' if uncertain else 'no'} uncertainty"


def run(args: argparse.Namespace) -> int:
    from .cli import _positive, _seed

    # 1. Every option, before any work.
    seed = _seed(args.seed)
    _positive("--n", args.n)
    rollouts = _parse_rollouts(args.rollout, args.n)
    cases = _cases(args)
    if args.mosaic and len(rollouts) != 1:
        raise ConfigError("--mosaic shows one rollout per case; give one --rollout index")
    if args.augmentation is not None and (args.mosaic or args.case or args.l1):
        raise ConfigError("--augmentation runs your controller in L1-DRAC's slot: it takes no --mosaic, --case or --l1 "
                          "(give --uncertain for the true system)")
    if args.robust_policy is not None and not any(c[3] for c in cases):
        raise ConfigError("--robust-policy is the policy of case drs_tasil_l1_uncertain; it needs --mosaic or "
                          "--case drs_tasil_l1_uncertain (otherwise --policy is the one shown)")
    video = _video_config(args)
    _check_policy("--policy", args.policy)
    _check_policy("--robust-policy", args.robust_policy)
    out = check_output_path(args.out or (DEFAULT_MOSAIC_OUT if args.mosaic else DEFAULT_OUT), video)
    try:
        # 2. The GL backend, before MuJoCo is first imported (it binds its GL platform then).
        select_gl_backend()
    except GLBackendError as e:
        print(f"drsil-mj render: error: {e}", file=sys.stderr)
        return 3

    from ..evaluation.monte_carlo import evaluate
    from ..model import UAVModel
    from .cli import _settings

    cfg = _settings(args)
    video.check_horizon(cfg["timing"].horizon)
    l1 = _l1_config(cfg) if any(c[2] for c in cases) else None
    model = UAVModel(cfg["uav"], cfg["timing"])
    robust_spec = args.robust_policy or args.policy
    planners = {args.policy: _planner(args.policy, cfg)}
    augmentation = None
    if args.augmentation is not None:
        from .cli import load_augmentation

        augmentation = load_augmentation(args.augmentation)
    from .cli import _expert

    expert = _expert(cfg)  # the imitation gaps' reference: the settings' expert, as the evaluate verb's
    if any(c[3] for c in cases) and robust_spec not in planners:
        planners[robust_spec] = _planner(robust_spec, cfg)
    paper_captions = args.policy != "expert" and args.robust_policy is not None

    # 3. The evaluations whose rollouts the video replays.
    from .cli import augmentation_named

    clips = []
    for label, uncertain, with_l1, robust in cases:
        spec = robust_spec if robust else args.policy
        with augmentation_named(args.augmentation):
            ev = evaluate(planners[spec], model=model, task=cfg["task"], plant="mujoco",
                          uncertainty=cfg["uncertainty"] if uncertain else None, l1=l1 if with_l1 else None,
                          augmentation=augmentation, n=args.n, seed=seed, expert=expert,
                          plant_options={"config": cfg["mujoco"]}, progress=True)
        caption = (PANEL_TITLES[label] if (args.mosaic and paper_captions)
                   else _describe(spec, uncertain, with_l1, args.augmentation))
        m = ev.metrics
        print(f"{label or 'evaluation'} ({caption}; mujoco, n = {args.n}, seed {seed}): violation rate "
              f"{_g(m['violation_rate']['value'], 3)}, imitation gap mean {_g(m['imitation_gap_mean']['value'])} m, "
              f"max violation {_g(m['max_violation']['value'])} m, diverged rate {_g(m['diverged_rate']['value'], 3)}")
        st = ev.stats
        for i in rollouts:
            print(f"  shown: rollout {i}: imitation gap {_g(st.imitation_gap[i])} m, max violation "
                  f"{st.max_violation[i]:.4g} m, time outside {100 * st.violation_time_fraction[i]:.1f} %, "
                  f"diverged {'yes' if st.diverged[i] else 'no'}")
            text = caption if args.mosaic else (f"{caption}, rollout {i}" if len(rollouts) > 1 else None)
            clips.append(Clip.from_trajectory(ev.trajectory, i, caption=text))

    # 4. The video.
    report = render_video(clips, out, task=cfg["task"], config=video, uav=cfg["uav"], mujoco_config=cfg["mujoco"],
                          columns=2 if args.mosaic else None, progress=True, announce=None)
    s = report.seconds
    print(f"wrote {report.path} ({report.frames} frames of {report.width} x {report.height} at {report.fps} fps, "
          f"{video.camera} camera, GL backend {report.backend}; render {s['render']:.1f} s, "
          f"overlay {s['overlay']:.1f} s, encode {s['encode']:.1f} s)")
    return 0
