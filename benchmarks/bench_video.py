"""Offscreen video: renderer frames per second at 640 x 480, and where a video's time goes (issue 7, performance).

1. Renderer throughput: ``ReplayRenderer.render`` (scene update, trail, GL render, read-back) of
   recorded states of a MuJoCo rollout at 640 x 480, per camera, with and without shadows:
   wall frames per second, and CPU milliseconds per frame (all threads of this process, Mesa's
   rasterizer threads included: less sensitive than wall time to other load on the machine).
2. The target: a 15 s, 30 fps (450 frames) top-down 640 x 480 MP4 of one rigid-body rollout
   with uncertainty, stage by stage: physics (the seeded rollout of ``evaluate``), rendering,
   overlay, encoding (time blocked handing frames to ffmpeg and finishing the file; ffmpeg
   itself runs concurrently in its own process), and the share of each in the total.
3. The same video through the command line, ``drsil-mj render`` in a fresh process (imports,
   GL probe, rollout, render, encode: what a user waits for). Target: under 60 s.

    python benchmarks/bench_video.py [--frames 60] [--no-cli]

The GL backend follows MUJOCO_GL (unset: EGL, then OSMesa) and is printed.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 60.0


def renderer_fps(traj, task, backend, frames: int, camera: str, shadows: bool) -> tuple[float, float]:
    """(wall frames per second, CPU ms per frame) of ReplayRenderer at 640 x 480."""
    from drsil_mj.plant.mujoco import MujocoConfig
    from drsil_mj.plant.uav import UAVConfig
    from drsil_mj.presentation.video import Clip, ReplayRenderer, VideoConfig

    clip = Clip.from_trajectory(traj, 0)
    cfg = VideoConfig(camera=camera, width=640, height=480, shadows=shadows)
    qm = MujocoConfig().build(UAVConfig(), task=task, visuals=True)
    ks = np.linspace(0, clip.t.size - 1, frames + 1).astype(int)
    with ReplayRenderer(qm, task, cfg, backend) as r:
        r.render(clip, ks[0])  # warm-up: shader compilation, first allocations
        c0, w0 = time.process_time(), time.perf_counter()
        for k in ks[1:]:
            r.render(clip, int(k))
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return frames / wall, 1e3 * cpu / frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60, help="frames per renderer-throughput measurement")
    ap.add_argument("--no-cli", action="store_true", help="skip the end-to-end command-line run")
    args = ap.parse_args()

    from drsil_mj.presentation.video import VideoConfig, Clip, render_video, select_gl_backend

    backend = select_gl_backend(announce=None)
    print(f"GL backend: {backend.name} ({backend.how}); OpenGL renderer: {backend.renderer}; "
          f"{os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.2f} at start")

    from drsil_mj.evaluation.monte_carlo import evaluate
    from drsil_mj.model import UAVModel
    from drsil_mj.planner.expert import ExpertPlanner
    from drsil_mj.plant.uncertainty import UncertaintyConfig
    from drsil_mj.task import TaskConfig

    model, task = UAVModel(), TaskConfig()
    expert = ExpertPlanner(task)

    # 2 first (its rollout feeds 1): physics of the video's rollout.
    t0 = time.perf_counter()
    ev = evaluate(expert, model=model, task=task, plant="mujoco", uncertainty=UncertaintyConfig(), n=1, seed=0)
    physics = time.perf_counter() - t0

    print(f"\n1. renderer, 640 x 480, {args.frames} frames each (after one warm-up frame)")
    print(f"   {'camera':10s} {'shadows':8s} {'frames/s':>9s} {'CPU ms/frame':>13s}")
    for camera in ("top_down", "chase"):
        for shadows in (True, False):
            fps, cpu = renderer_fps(ev.trajectory, task, backend, args.frames, camera, shadows)
            print(f"   {camera:10s} {str(shadows):8s} {fps:9.1f} {cpu:13.1f}")

    print("\n2. a 15 s, 30 fps top-down 640 x 480 MP4 of one rollout (expert, with uncertainty), in process")
    with tempfile.TemporaryDirectory() as tmp:
        report = render_video([Clip.from_trajectory(ev.trajectory, 0)], Path(tmp) / "bench.mp4", task=task,
                              config=VideoConfig(), announce=None)
        size = (Path(tmp) / "bench.mp4").stat().st_size
    expected = VideoConfig().n_frames(model.timing.horizon)
    if report.frames != expected:
        raise SystemExit(f"the video has {report.frames} frames, not the {expected} of 15 s at 30 fps")
    s = report.seconds
    total = physics + s["total"]
    other = s["total"] - s["render"] - s["overlay"] - s["encode"]
    print(f"   {report.frames} frames, {size / 1e6:.2f} MB")
    for name, sec in (("physics (rollout)", physics), ("rendering", s["render"]), ("overlay", s["overlay"]),
                      ("encoding", s["encode"]), ("other (model build, GL start)", other)):
        print(f"   {name:30s} {sec:7.2f} s  {100 * sec / total:5.1f} %")
    print(f"   {'total':30s} {total:7.2f} s   renderer {report.frames / s['render']:.1f} frames/s in this video")

    if not args.no_cli:
        print("\n3. the same video from the command line: drsil-mj render --uncertain (fresh process)")
        with tempfile.TemporaryDirectory() as tmp:
            env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "drsil_mj", "render", "--uncertain", "--out",
                                str(Path(tmp) / "cli.mp4")], env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t0
        if r.returncode != 0:
            print(r.stdout + r.stderr)
            raise SystemExit(f"drsil-mj render failed with exit status {r.returncode}")
        print("   " + [ln for ln in r.stdout.splitlines() if ln.startswith("wrote")][-1])
        print(f"   wall time {wall:.1f} s (target < {TARGET_S:.0f} s): {'met' if wall < TARGET_S else 'NOT met'}")
    print(f"\ntarget: 15 s x 30 fps top-down video in under {TARGET_S:.0f} s; in-process total {total:.1f} s "
          f"({'met' if total < TARGET_S else 'NOT met'}); load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
