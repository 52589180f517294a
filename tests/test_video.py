"""Offscreen videos (drsil_mj.presentation.video, ``drsil-mj render``): decode, content, layout, GL backends, errors.

Renders are tiny (at most 160 x 120, a few dozen frames). They skip only when no offscreen GL
backend works AND DRSIL_MJ_REQUIRE_GL is unset; CI sets it (.ci/run), so there they run or fail.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import imageio.v2 as iio2
import imageio.v3 as iio3
import numpy as np
import pytest

from drsil_mj.config import ConfigError
from drsil_mj.evaluation.cases import PAPER_CASES
from drsil_mj.evaluation.monte_carlo import evaluate
from drsil_mj.model import UAVModel
from drsil_mj.planner.expert import ExpertPlanner
from drsil_mj.plant.mujoco import MujocoConfig
from drsil_mj.plant.uav import UAVConfig
from drsil_mj.plant.uncertainty import UncertaintyConfig
from drsil_mj.presentation import video as V
from drsil_mj.presentation.cli import main
from drsil_mj.task import TaskConfig
from drsil_mj.timing import TimingConfig

ROOT = Path(__file__).resolve().parents[1]
REQUIRE_GL = bool(os.environ.get("DRSIL_MJ_REQUIRE_GL"))
HORIZON = 3.0  # s: short rollouts (metrics need more than the 2 s before tracking is scored)


def _no_gl(reason: str) -> None:
    if REQUIRE_GL:
        pytest.fail(f"DRSIL_MJ_REQUIRE_GL is set but {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def backend() -> V.GLBackend:
    try:
        return V.select_gl_backend(announce=None)
    except V.GLBackendError as e:
        _no_gl(f"no offscreen GL backend: {e}")


@pytest.fixture(scope="session")
def task() -> TaskConfig:
    return TaskConfig()


@pytest.fixture(scope="session")
def evaluations(task):
    """Expert on the rigid body, nominal and uncertain, 2 rollouts of 3 s each (seed 0)."""
    model = UAVModel(timing=TimingConfig(horizon=HORIZON))
    expert = ExpertPlanner(task)
    nominal = evaluate(expert, model=model, task=task, plant="mujoco", n=2, seed=0)
    uncertain = evaluate(expert, model=model, task=task, plant="mujoco", uncertainty=UncertaintyConfig(), n=2, seed=0)
    return {"nominal": nominal, "uncertain": uncertain}


def _read(path: Path) -> np.ndarray:
    if path.suffix == ".gif":
        frames = iio3.imread(path, index=None)
        return frames[..., :3]
    return np.stack([f for f in iio2.get_reader(path)])


def _line_clip(p0, p1, seconds: float, h: float = 0.002) -> V.Clip:
    """A synthetic record: straight flight from p0 to p1 at constant speed, level."""
    t = np.arange(int(round(seconds / h)) + 1) * h
    s = (t / t[-1])[:, None]
    x = np.zeros((t.size, 12))
    x[:, 0:3] = (1 - s) * np.asarray(p0, float) + s * np.asarray(p1, float)
    return V.Clip(t=t, x=x)


def _red_text(strip: np.ndarray) -> int:
    """Pixels of red text in an overlay strip (the darkened scene behind it is never this red)."""
    s = strip.astype(int)
    return int(((s[..., 0] > 150) & (s[..., 0] - np.maximum(s[..., 1], s[..., 2]) > 70)).sum())


def _renderer(task, backend, **cfg) -> V.ReplayRenderer:
    qm = MujocoConfig().build(UAVConfig(), task=task, visuals=True)
    return V.ReplayRenderer(qm, task, V.VideoConfig(**cfg), backend)


def _to_pixels(xy: np.ndarray, task: TaskConfig, cfg: V.VideoConfig) -> np.ndarray:
    """Where the orthographic top-down camera puts world (x, y): (u, v) pixels."""
    scale = cfg.height / (cfg.view_span * task.radius)
    u = cfg.width / 2 + (xy[..., 0] - task.center[0]) * scale
    v = cfg.height / 2 - (xy[..., 1] - task.center[1]) * scale
    return np.stack([u, v], -1)


# --- a short render decodes, with the right frames ------------------------------------------------
@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_short_render_decodes_with_duration_times_fps_frames(tmp_path, backend, task, evaluations, suffix):
    cfg = V.VideoConfig(width=96, height=72, fps=10, duration=2.0)
    clip = V.Clip.from_trajectory(evaluations["uncertain"].trajectory, 0)
    report = V.render_video([clip], tmp_path / f"short{suffix}", task=task, config=cfg, announce=None)
    frames = _read(report.path)
    assert frames.shape == (20, 72, 96, 3) and report.frames == 20
    assert (report.width, report.height, report.backend) == (96, 72, backend.name)
    for f in frames:  # not blank: a scene with contrast, not one flat colour
        assert f.std() > 10 and f.max() - f.min() > 100
    # it is a moving picture: consecutive frames differ (the body flies at ~0.7 m/s)
    assert all(np.abs(a.astype(int) - b).mean() > 0.05 for a, b in zip(frames[:-1], frames[1:]))
    assert set(report.seconds) >= {"render", "overlay", "encode", "total"}


def test_drone_centroid_follows_recorded_xy(tmp_path, backend, task, evaluations):
    """Top-down: the body's pixel centroid is a linear map of the recorded (x, y), with the camera's scale and signs."""
    cfg = V.VideoConfig(width=160, height=120, fps=10, duration=HORIZON, trail=0.0, shadows=False, overlay=False)
    tr = evaluations["uncertain"].trajectory
    clip = V.Clip.from_trajectory(tr, 1)
    far = V.Clip(t=clip.t, x=np.where(np.arange(12) < 2, 50.0, clip.x))  # the same record, body out of view
    video = _read(V.render_video([clip], tmp_path / "v.mp4", task=task, config=cfg, announce=None).path)
    empty = _read(V.render_video([far], tmp_path / "bg.mp4", task=task, config=cfg, announce=None).path)
    body = np.abs(video.astype(int) - empty).sum(-1) > 60  # (no overlay: its numbers would differ too)
    k = V.frame_indices(clip.t, V.frame_times(len(video), cfg.fps))
    assert len(video) == len(empty) == 30
    xy = clip.x[k, 0:2]
    centroids = []
    for m in body:
        v, u = np.nonzero(m)
        assert 20 < u.size < 2000, "the body must be visible, and only the body"
        centroids.append((u.mean(), v.mean()))
    uv = np.array(centroids)
    X = np.column_stack([xy, np.ones(len(xy))])
    coef, *_ = np.linalg.lstsq(X, uv, rcond=None)
    resid = uv - X @ coef
    r2 = 1 - (resid**2).sum(0) / ((uv - uv.mean(0)) ** 2).sum(0)
    assert (r2 > 0.95).all(), r2
    scale = cfg.height / (cfg.view_span * task.radius)  # 50 px/m
    assert coef[0, 0] == pytest.approx(scale, rel=0.1) and abs(coef[1, 0]) < 0.1 * scale  # u grows with x only
    assert coef[1, 1] == pytest.approx(-scale, rel=0.1) and abs(coef[0, 1]) < 0.1 * scale  # v falls with y only
    np.testing.assert_allclose(uv, _to_pixels(xy, task, cfg), atol=3.0)  # and sits where the camera puts it
    assert np.ptp(xy, axis=0).min() > 0.3  # the record really moved in both x and y


def test_frames_sample_the_record_at_the_video_fps():
    t = np.arange(7501) * 0.002
    k = V.frame_indices(t, V.frame_times(450, 30))
    np.testing.assert_array_equal(k[:4], [0, 17, 33, 50])  # nearest physics sample to i / 30 s
    assert np.abs(t[k] - np.arange(450) / 30).max() <= 0.001 + 1e-12
    assert V.VideoConfig(fps=30).n_frames(15.0) == 450 and V.VideoConfig(fps=10, duration=2.0).n_frames(15.0) == 20
    # 4.1 s x 30 fps is 122.99999999999999 in floating point: 123 frames, not 122
    assert V.VideoConfig(fps=30, duration=4.1).n_frames(15.0) == 123 and V.VideoConfig(fps=30).n_frames(4.1) == 123
    # a frame half-way between two samples shows the earlier one
    assert V.frame_indices(np.array([0.0, 1.0, 2.0]), np.array([0.5, 1.5, 1.4999, 1.5001])).tolist() == [0, 1, 1, 2]


class _RecordingRenderer:
    """Stands in for the MuJoCo renderer: a black frame, and a note of which clip and sample it was asked for."""

    def __init__(self, config, task=None):
        self.config, self.task, self.calls = config, task, []

    def render(self, clip, k):
        self.calls.append((id(clip), k))
        return np.zeros((self.config.height, self.config.width, 3), np.uint8)


def test_each_mosaic_panel_samples_its_own_clips_time_grid():
    """Clips recorded at 100 Hz and 500 Hz, a 10 fps video: each panel shows its own clip's sample nearest to
    the frame time (0, 10, 20, ... and 0, 50, 100, ...), not the first clip's indices."""
    a = V.Clip(t=np.arange(101) * 0.01, x=np.zeros((101, 12)))
    b = V.Clip(t=np.arange(501) * 0.002, x=np.zeros((501, 12)))
    r = _RecordingRenderer(V.VideoConfig(fps=10, width=32, height=32, overlay=False))
    list(V.render_frames(r, [a, b], 11))
    assert [k for c, k in r.calls if c == id(a)] == list(range(0, 101, 10))
    assert [k for c, k in r.calls if c == id(b)] == list(range(0, 501, 50))


def test_the_overlay_shows_the_last_finite_states_distance_after_a_divergence(task):
    """A record NaN from sample 7 (0.21 s): the frame at 0.2 s, nearest to sample 7, shows the time and the
    constraint distance of sample 6, the last finite state, not NaN."""
    t = np.arange(51) * 0.03
    x = np.zeros((51, 12))
    x[:, 0], x[:, 2] = 0.8, task.altitude
    x[7:] = np.nan
    clip = V.Clip(t=t, x=x)
    frames = list(V.render_frames(_RecordingRenderer(V.VideoConfig(fps=10, width=160, height=120), task), [clip], 11))
    want = np.zeros((120, 160, 3), np.uint8)
    V._draw_overlay(want, 0.2, float(task.violation_depth(x[6, 0:3])), clip.diverged_at)
    np.testing.assert_array_equal(frames[2], want)


def test_the_top_down_view_is_centred_on_the_task_s_circle(backend):
    """With the circle centred at (1, -0.5) (the default centre, the origin, hides a camera left there), a body
    0.3 m east and 0.2 m north of the centre is drawn where the camera centred on the circle puts it."""
    task = TaskConfig(center=(1.0, -0.5), safe_halfplanes=((1.0, 0.0, 1.8), (0.0, 1.0, 0.3)))
    cfg = dict(width=160, height=120, trail=0.0, shadows=False, overlay=False)
    xy = np.array([1.3, -0.3])
    here = _line_clip((*xy, 1.0), (*xy, 1.0), 0.1)
    away = _line_clip((50.0, 50.0, 1.0), (50.0, 50.0, 1.0), 0.1)
    with _renderer(task, backend, **cfg) as r:
        body = np.abs(r.render(here, 0).astype(int) - r.render(away, 0)).sum(-1) > 60
    v, u = np.nonzero(body)
    assert 20 < u.size < 2000, "the body must be visible, and only the body"
    np.testing.assert_allclose((u.mean(), v.mean()), _to_pixels(xy, task, V.VideoConfig(**cfg)), atol=3.0)


def test_replay_shows_recorded_state_and_holds_after_divergence(backend, task):
    clip = _line_clip((-0.6, -0.2, 1.0), (0.2, 0.4, 1.0), 2.0)
    x = clip.x.copy()
    x[600:] = np.nan  # diverged at t = 1.2 s
    diverged = V.Clip(t=clip.t, x=x)
    with _renderer(task, backend, width=96, height=72, trail=0.0) as r:
        a = r.render(diverged, 599)
        b = r.render(diverged, 900)  # past the divergence: the last finite state is held
        c = r.render(clip, 900)  # the finite record really is elsewhere at that time
        again = r.render(diverged, 599)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, again)  # deterministic, no hidden state
    assert np.abs(a.astype(int) - c).sum() > 0
    with _renderer(task, backend, width=160, height=120, fps=10, trail=0.0) as r:
        frames = list(V.render_frames(r, [diverged], 15))
    strip = frames[-1][120 - V.overlay_height(120):]
    assert _red_text(strip) > 10  # "DIVERGED at 1.20 s" in red
    assert _red_text(frames[11][120 - V.overlay_height(120):]) == 0  # t = 1.1 s: before it, a green margin


def test_trail_fades_behind_the_body_and_turns_yellow_past_a_constraint(backend, task):
    clip = _line_clip((0.3, -0.3, 1.0), (1.1, -0.3, 1.0), 2.0)  # crosses x = 0.8 at t = 1.25 s
    k = clip.t.size - 1
    with _renderer(task, backend, width=160, height=120, trail=2.5, shadows=False) as r:
        with_trail = r.render(clip, k).astype(int)
    with _renderer(task, backend, width=160, height=120, trail=0.0, shadows=False) as r:
        without = r.render(clip, k).astype(int)
    cfg = V.VideoConfig(width=160, height=120)
    diff = with_trail - without
    mask = np.abs(diff).sum(-1) > 30
    v, u = np.nonzero(mask)
    path_px = _to_pixels(clip.x[::50, 0:2], task, cfg)
    near = np.min(np.hypot(u[:, None] - path_px[None, :, 0], v[:, None] - path_px[None, :, 1]), axis=1)
    assert u.size > 50 and (near < 4).all()  # trail pixels lie on the flown path only
    row = int(round(_to_pixels(np.array([0.0, -0.3]), task, cfg)[1]))
    def px(x):  # noqa: E306
        return int(round(_to_pixels(np.array([x, -0.3]), task, cfg)[0]))
    old, new = np.abs(diff[row, px(0.45)]).sum(), np.abs(diff[row, px(0.68)]).sum()
    assert 0 < old < new  # older segments are more transparent
    safe, unsafe = diff[row, px(0.7)], diff[row, px(0.95)]
    assert safe[2] > safe[0]  # blue inside the safe set
    assert unsafe[1] - unsafe[2] > 40  # yellow past x = 0.8


def test_overlay_time_and_constraint_distance_red_when_violated(backend, task):
    safe = _line_clip((0.5, 0.0, 1.0), (0.5, 0.0, 1.0), 1.0)  # margin 0.3 m
    unsafe = _line_clip((0.9, 0.0, 1.0), (0.9, 0.0, 1.0), 1.0)  # 0.1 m past x = 0.8
    cfg = dict(width=160, height=120, fps=10, trail=0.0)
    h = V.overlay_height(120)

    with _renderer(task, backend, **cfg) as r:
        s_safe, s_unsafe = ([f[120 - h:] for f in V.render_frames(r, [c], 3)] for c in (safe, unsafe))

    assert _red_text(s_unsafe[0]) > 10 and _red_text(s_safe[0]) == 0
    assert np.abs(s_safe[0][:, :60].astype(int) - s_safe[2][:, :60]).sum() > 0  # the time changes
    assert task.violation_depth(unsafe.x[0, 0:3]) == pytest.approx(0.1)


# --- mosaic -------------------------------------------------------------------------------------
def test_mosaic_layout_panels_and_captions(tmp_path, backend, task, evaluations):
    ev = evaluations
    by_case = dict(zip(V.MOSAIC_CASES, [ev["nominal"], ev["uncertain"], ev["uncertain"], ev["nominal"]]))
    cfg = V.VideoConfig(width=96, height=72, fps=5, duration=1.0)
    report = V.render_mosaic(by_case, task, tmp_path / "mosaic.gif", config=cfg, announce=None)
    lines = max(len(V.caption_lines(V.PANEL_TITLES[c], 96, 72)) for c in V.MOSAIC_CASES)
    assert lines == 2  # "DR and safe TaSIL + L1-DRAC, with uncertainty" needs two lines on a 96-pixel panel
    ch = V.caption_height(72, lines)
    frames = _read(report.path)
    assert frames.shape == (5, 2 * (72 + ch) + 2, 2 * 96 + 2, 3)
    # Panel by panel, the raw mosaic frame is the single render of that case's rollout under its caption.
    clips = [V.Clip.from_trajectory(by_case[c].trajectory, 0, caption=V.PANEL_TITLES[c]) for c in V.MOSAIC_CASES]
    with _renderer(task, backend, width=96, height=72, fps=5) as renderer:
        mosaic = next(V.render_frames(renderer, clips, 5, columns=2))
        singles = [next(V.render_frames(renderer, [V.Clip.from_trajectory(by_case[c].trajectory, 0)], 5))
                   for c in V.MOSAIC_CASES]
    bars = []
    for j, single in enumerate(singles):
        r, col = divmod(j, 2)
        y, x = r * (72 + ch + 2), col * (96 + 2)
        np.testing.assert_array_equal(mosaic[y + ch:y + ch + 72, x:x + 96], single)
        bar = mosaic[y:y + ch, x:x + 96]
        assert (bar.max(-1) > 150).sum() > 20  # caption text
        bars.append(bar)
    assert all(np.any(bars[0] != b) for b in bars[1:])  # four different captions
    np.testing.assert_array_equal(mosaic[72 + ch:72 + ch + 2], 12)  # the gutter between rows
    with pytest.raises(ConfigError, match="missing drs_tasil_l1_uncertain"):
        V.render_mosaic({c: by_case[c] for c in V.MOSAIC_CASES[:3]}, task, tmp_path / "x.gif", config=cfg)


def test_mosaic_captions_are_the_paper_figure_titles():
    assert tuple(V.PANEL_TITLES) == V.MOSAIC_CASES == tuple(c.name for c in PAPER_CASES)


# --- GL backends --------------------------------------------------------------------------------
def _cli(args, env_changes, tmp_path, timeout=300):
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env.update({k: v for k, v in env_changes.items() if v is not None})
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "drsil_mj", "render", *args], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=timeout)


TINY = ["--set", f"timing.horizon={HORIZON}", "--duration", "1", "--width", "64", "--height", "48", "--fps", "5"]


@pytest.mark.parametrize("gl", ["egl", "osmesa", None])
def test_each_gl_backend_renders(tmp_path, gl):
    """MUJOCO_GL=egl, =osmesa, and unset (auto: EGL first, printed) each give the same, correct video."""
    name = gl or "auto"
    r = _cli([*TINY, "--out", f"{name}.mp4"], {"MUJOCO_GL": gl}, tmp_path)
    if r.returncode == 3 and "no usable offscreen GL backend" in r.stderr:
        _no_gl(f"MUJOCO_GL={gl}: {r.stderr.strip()}")
    assert r.returncode == 0, r.stderr
    expected = gl or "egl"
    assert f"GL backend: {expected} (" in r.stdout
    if gl is None:
        assert "MUJOCO_GL unset: first that works of egl, osmesa" in r.stdout
    frames = _read(tmp_path / f"{name}.mp4")
    assert frames.shape == (5, 48, 64, 3) and frames.std() > 10


def test_egl_and_osmesa_draw_the_same_picture(tmp_path):
    outs = {}
    for gl in ("egl", "osmesa"):
        r = _cli([*TINY, "--out", f"{gl}.gif"], {"MUJOCO_GL": gl}, tmp_path)
        if r.returncode == 3:
            _no_gl(f"MUJOCO_GL={gl}: {r.stderr.strip()}")
        assert r.returncode == 0, r.stderr
        outs[gl] = _read(tmp_path / f"{gl}.gif").astype(int)
    assert np.abs(outs["egl"] - outs["osmesa"]).mean() < 2.0  # both Mesa: the same scene, pixel for pixel or close


def test_render_after_mujoco_was_imported_without_mujoco_gl(tmp_path, backend):
    """MuJoCo binds its default Renderer's GL platform at import (glfw when MUJOCO_GL is unset); ours still works."""
    code = ("import mujoco, numpy as np\n"
            "from mujoco.rendering.classic import gl_context\n"
            "print('bound', gl_context.GLContext.__module__)\n"
            "from drsil_mj.presentation import video as V\n"
            "t = np.arange(501) * 0.002; x = np.zeros((501, 12)); x[:, 0] = np.linspace(-0.5, 0.5, 501); x[:, 2] = 1\n"
            "r = V.render_video([V.Clip(t, x)], 'late.gif', config=V.VideoConfig(width=64, height=48, fps=5))\n"
            "print('frames', r.frames, r.backend)\n")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "bound mujoco.glfw" in r.stdout and "frames 5 " in r.stdout
    assert _read(tmp_path / "late.gif").shape == (5, 48, 64, 3)


@pytest.mark.parametrize("env,named", [
    ({"PYOPENGL_PLATFORM": "glx"}, ("tried egl (", "osmesa (")),  # auto: both backends tried, both unusable
    ({"MUJOCO_GL": "bogus"}, ("MUJOCO_GL='bogus'",)),  # forced to an unusable value
    ({"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "osmesa"}, ("tried egl (",)),
])
def test_no_usable_gl_backend_is_a_clear_error(tmp_path, env, named):
    r = _cli(["--out", "v.mp4"], env, tmp_path, timeout=120)
    assert r.returncode == 3, (r.stdout, r.stderr)
    err = r.stderr
    assert "no usable offscreen GL backend" in err and "apt-get install" in err and "libosmesa6" in err
    assert "libegl1" in err and all(s in err for s in named)
    assert "Traceback" not in err and "rollout" not in err  # failed before any work
    assert not (tmp_path / "v.mp4").exists()


# --- options and files --------------------------------------------------------------------------
@pytest.mark.parametrize("field,value,message", [
    ("camera", "side", "camera (--camera) must be one of 'top_down', 'chase'"),
    ("fps", 0, "fps (--fps) must be an integer in [1, 120]"),
    ("fps", 2.5, "fps (--fps) must be an integer"),
    ("width", 0, "width (--width) must be an integer in [16, 3840]"),
    ("height", -4, "height (--height) must be an integer in [16, 2160]"),
    ("duration", 0.0, "duration (--duration) must be > 0"),
    ("duration", -1.0, "duration (--duration) must be > 0"),
    ("trail", -1.0, "trail (--trail) must be >= 0"),
    ("antialias", 3, "antialias (--antialias) must be one of 0, 2, 4, 8"),
])
def test_bad_video_options_name_the_option_and_range(field, value, message):
    with pytest.raises(ConfigError) as e:
        V.VideoConfig(**{field: value})
    assert message in str(e.value)


@pytest.mark.parametrize("args,message", [
    (["--camera", "side"], "--camera"),
    (["--fps", "0"], "--fps"),
    (["--fps", "-3"], "--fps"),
    (["--width", "0"], "--width"),
    (["--height", "0"], "--height"),
    (["--width", "97"], "even frame size"),
    (["--duration", "0"], "--duration"),
    (["--duration", "99"], "exceeds the rollout's horizon 15 s"),
    (["--n", "0"], "--n must be a positive integer"),
    (["--rollout", "2", "--n", "2"], "--rollout index 2 is out of range for --n 2"),
    (["--rollout", "x"], "--rollout must be an integer"),
    (["--mosaic", "--rollout", "0,1", "--n", "2"], "one rollout per case"),
    (["--mosaic", "--l1"], "--mosaic shows the paper's four cases"),
    (["--case", "tasil_uncertain", "--uncertain"], "give either --case or --uncertain"),
    (["--policy", "no/such/run"], "--policy must be 'expert', an existing training run directory, or MODULE:NAME"),
    (["--seed", "-1"], "--seed"),
    (["--view-span", "0"], "view_span (--view-span) must be"),
    (["--rollout", "1,0,1", "--n", "3"], "--rollout names a rollout twice"),
    (["--mosaic", "--robust-policy", "no/such/run"], "--robust-policy must be 'expert', an existing training run"),
    (["--mosaic", "--augmentation", "mine.py:Observer"], "--augmentation runs your controller in L1-DRAC's slot"),
    (["--l1", "--augmentation", "mine.py:Observer"], "it takes no --mosaic, --case or --l1"),
])
def test_bad_cli_options_fail_before_any_work(tmp_path, capsys, monkeypatch, args, message):
    import drsil_mj.evaluation.monte_carlo as mc

    def no_work(*a, **k):
        raise AssertionError("an evaluation started despite a bad option")

    monkeypatch.setattr(mc, "evaluate", no_work)
    out = tmp_path / "v.mp4"
    assert main(["render", "--out", str(out), *args]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("fps", [30, 24, 25, 7])
def test_gif_frames_start_at_their_times_whatever_the_fps(tmp_path, fps):
    """GIF delays are whole 1/100 s: at 30 fps a fixed 30 ms delay played 10 % fast. Each frame i must start
    within half a centisecond of i / fps, so the GIF lasts exactly n / fps (to the centisecond)."""
    from PIL import Image

    n = 2 * fps + 1  # distinct frames (Pillow merges identical ones and adds their delays)
    frames = (np.full((8, 8, 3), (7 * i) % 256, np.uint8) for i in range(n))
    V.write_video(frames, tmp_path / "t.gif", fps)
    with Image.open(tmp_path / "t.gif") as im:
        delays = []
        for k in range(im.n_frames):
            im.seek(k)
            delays.append(im.info["duration"])
    assert len(delays) == n
    starts = np.concatenate([[0], np.cumsum(delays)[:-1]])
    assert np.abs(starts - 1000.0 * np.arange(n) / fps).max() <= 5.0 + 1e-9
    assert sum(delays) == 10 * round(100 * n / fps)


def test_output_suffix_must_be_mp4_or_gif(tmp_path, capsys):
    assert main(["render", "--out", str(tmp_path / "v.avi")]) == 2
    assert "must end in .mp4 or .gif" in capsys.readouterr().err


def test_a_gif_above_50_fps_is_refused_before_any_work(tmp_path, capsys):
    """GIF delays are whole centiseconds: at 120 fps gif_delay_ms gives some frames 0 cs (never shown)."""
    assert 0 in [V.gif_delay_ms(i, 120) for i in range(12)]
    assert min(V.gif_delay_ms(i, V.MAX_GIF_FPS) for i in range(100)) > 0
    assert main(["render", "--fps", "60", "--out", str(tmp_path / "v.gif")]) == 2
    assert "fps (--fps) must be in [1, 50] for a GIF, got 60" in capsys.readouterr().err
    assert V.check_output_path(tmp_path / "v.gif", V.VideoConfig(fps=50)).name == "v.gif"
    assert V.check_output_path(tmp_path / "v.mp4", V.VideoConfig(fps=120)).name == "v.mp4"
    assert list(tmp_path.iterdir()) == []


def test_an_mp4_needs_an_even_width_and_height_and_names_the_odd_one(tmp_path):
    for size, odd in (((97, 64), "width (--width) = 97 is odd"), ((64, 97), "height (--height) = 97 is odd"),
                      ((97, 65), "width (--width) = 97 and height (--height) = 65 is odd")):
        config = V.VideoConfig(width=size[0], height=size[1])
        with pytest.raises(ConfigError, match=re.escape(odd)):
            V.check_output_path(tmp_path / "v.mp4", config)
        assert V.check_output_path(tmp_path / "v.gif", config).name == "v.gif"  # a GIF takes any size


def test_captions_split_in_two_where_one_line_would_touch_the_edges():
    """Text sizes follow the frame height (9 px up to 150 px, 24 px from 432 px); a caption keeps one line only
    where it fits inside the bar's padding, and a split drops the comma it was made after."""
    assert [V._font_size(h) for h in (72, 150, 208, 216, 432, 1080)] == [9, 9, 12, 12, 24, 24]  # 208 / 18 = 11.6
    text = V.PANEL_TITLES["tasil_nominal"]
    assert text == "Standard TaSIL, no uncertainty"
    assert V.caption_lines(text, 96, 72) == ["Standard TaSIL", "no uncertainty"]
    length = V._font(V._caption_size(72)).getlength(text)
    pad = V._pad(72)
    assert V.caption_lines(text, math.ceil(length) + 2 * pad, 72) == [text]
    assert len(V.caption_lines(text, math.ceil(length) + 1, 72)) == 2  # it would fit only without the padding
    assert V.caption_lines("Expert planner nominal", 60, 72) == ["Expert planner", "nominal"]  # no comma: a space


def _lit(img: np.ndarray, threshold: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns holding text pixels (brighter than the dark bar or strip)."""
    lit = img.max(-1) > threshold
    return np.flatnonzero(lit.any(1)), np.flatnonzero(lit.any(0))


def test_grids_are_as_square_as_possible_and_wider_than_tall():
    assert [V.grid_shape(n) for n in (1, 2, 3, 4, 5, 6, 7, 9, 10)] == [
        (1, 1), (1, 2), (2, 2), (2, 2), (2, 3), (2, 3), (3, 3), (3, 3), (3, 4)]


def test_the_overlay_puts_the_time_left_and_the_status_right_red_from_the_divergence_on():
    """The status ends one padding from the right edge and the time starts one padding from the left; a frame
    at the divergence time itself already says DIVERGED; on the boundary (depth 0) is inside the safe set."""
    h, w = 120, 320
    bh, pad = V.overlay_height(h), V._pad(h)

    def strip(t, depth, diverged_at):
        frame = np.zeros((h, w, 3), np.uint8)
        V._draw_overlay(frame, t, depth, diverged_at)
        return frame[h - bh:]

    _, cols = _lit(strip(0.5, -0.2, None))
    assert pad <= cols[0] <= pad + 2 and w - pad - 3 <= cols[-1] < w - pad
    assert _red_text(strip(1.2, -0.2, 1.2)) > 10  # DIVERGED at 1.20 s
    assert _red_text(strip(1.19, -0.2, 1.2)) == 0
    assert _red_text(strip(0.5, 0.0, None)) == 0 and _red_text(strip(0.5, 1e-6, None)) > 10


def test_a_caption_is_centred_in_its_bar():
    """Both ways, to the pixel (glyph ascent and descent leave at most 1 px of asymmetry), also where a one-line
    caption sits in a two-line bar beside captions that need two."""
    title = V.PANEL_TITLES["tasil_nominal"]
    for w, h, lines, text in ((96, 72, 1, "TaSIL"), (96, 72, 2, title), (320, 240, 1, "TaSIL"), (320, 240, 2, title)):
        bar = V._caption_bar(text, w, h, lines)
        rows, cols = _lit(bar)
        assert bar.shape[:2] == (V.caption_height(h, lines), w)
        assert abs(cols[0] - (w - 1 - cols[-1])) <= 2, (w, lines, cols[0], cols[-1])
        assert abs(rows[0] - (bar.shape[0] - 1 - rows[-1])) <= 1, (w, lines, rows[0], rows[-1])


def test_a_clip_refuses_records_it_cannot_replay():
    """A NaN first state (nothing to show), times that do not increase, and a rollout index past the evaluation's
    (the last valid one is n - 1) are clear errors."""
    x = np.zeros((3, 12))
    for t, bad_x, message in ((np.array([0.0, 0.1, 0.2]), np.vstack([np.full(12, np.nan), x[1:]]),
                               "first recorded state must be finite"),
                              (np.array([0.0, 0.1, 0.1]), x, "record times must increase"),
                              (np.array([0.0, 0.2, 0.1]), x, "record times must increase")):
        with pytest.raises(ValueError, match=message):
            V.Clip(t=t, x=bad_x)
    assert V.Clip(t=np.array([0.0, 0.1, 0.2]), x=np.vstack([x[:2], np.full(12, np.nan)])).diverged_at == 0.2

    class Record:  # a Trajectory's t and x, 2 rollouts
        t, x = np.array([0.0, 0.1, 0.2]), np.zeros((2, 3, 12))

    assert V.Clip.from_trajectory(Record, 1).horizon == 0.2
    for index in (2, -1, 1.0, True):
        with pytest.raises(ConfigError, match=r"rollout index \(--rollout\) must be an integer in \[0, 1\]"):
            V.Clip.from_trajectory(Record, index)


def test_the_view_span_option_reaches_the_video_config():
    import argparse

    from drsil_mj.presentation import cmd_render

    p = argparse.ArgumentParser()
    cmd_render.add_arguments(p)
    assert cmd_render._video_config(p.parse_args(["--view-span", "1.5"])).view_span == 1.5
    assert cmd_render._video_config(p.parse_args([])).view_span == V.VideoConfig().view_span


def test_interrupted_write_leaves_no_file(tmp_path):
    def frames():
        for i in range(3):
            yield np.full((16, 16, 3), 40 * i, np.uint8)
        raise KeyboardInterrupt

    for suffix in (".mp4", ".gif"):
        with pytest.raises(KeyboardInterrupt):
            V.write_video(frames(), tmp_path / f"v{suffix}", fps=5)
    assert list(tmp_path.iterdir()) == []


def test_same_command_same_video(tmp_path, capsys, backend):
    args = ["render", *TINY, "--uncertain", "--n", "2", "--rollout", "1", "--seed", "3"]
    assert main([*args, "--out", str(tmp_path / "a.mp4")]) == 0
    out = capsys.readouterr().out
    assert "shown: rollout 1:" in out and "wrote" in out
    assert main([*args, "--out", str(tmp_path / "b.mp4")]) == 0
    assert (tmp_path / "a.mp4").read_bytes() == (tmp_path / "b.mp4").read_bytes()
    assert main([*args[:-1], "4", "--out", str(tmp_path / "c.mp4")]) == 0  # another seed, another run
    assert (tmp_path / "a.mp4").read_bytes() != (tmp_path / "c.mp4").read_bytes()


def test_render_defaults_write_results_render_video_mp4(tmp_path, monkeypatch, capsys, backend):
    """No flags but tiny sizes: the default output path and camera."""
    monkeypatch.chdir(tmp_path)
    assert main(["render", *TINY]) == 0
    frames = _read(tmp_path / "results" / "render" / "video.mp4")
    assert frames.shape == (5, 48, 64, 3)
    assert "top_down camera" in capsys.readouterr().out


def test_cli_mosaic_of_the_paper_cases(tmp_path, capsys, backend):
    out = tmp_path / "m.gif"
    assert main(["render", "--mosaic", *TINY, "--out", str(out)]) == 0
    ch = V.caption_height(48, max(len(V.caption_lines(t, 64, 48)) for t in V.PANEL_TITLES.values()))
    assert _read(out).shape == (5, 2 * (48 + ch) + 2, 2 * 64 + 2, 3)
    text = capsys.readouterr().out
    assert text.count("shown: rollout 0:") == 4 and "Expert + L1-DRAC, with uncertainty" in text


def test_l1_config_is_built_lazily():
    from drsil_mj.control.l1_drac import L1Config
    from drsil_mj.presentation.cmd_render import _l1_config

    assert isinstance(_l1_config({}), L1Config)


def test_a_diverging_shown_rollout_is_logged_not_a_crash(tmp_path, capsys, backend):
    """Every rollout diverged (the default --n 1): the gap is null, and the log line said so with a TypeError."""
    args = ["render", "--uncertain", "--set", "uncertainty.amplitude_scale=3", "--set", "timing.horizon=4",
            "--duration", "1", "--width", "64", "--height", "48", "--fps", "5", "--out", str(tmp_path / "d.gif")]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "imitation gap mean n/a m" in out and "diverged yes" in out
    assert _read(tmp_path / "d.gif").shape == (5, 48, 64, 3)


def test_a_duration_beyond_the_horizon_is_refused_and_the_horizon_itself_accepted():
    from drsil_mj.presentation.video import VideoConfig

    VideoConfig(duration=15.0).check_horizon(15.0)
    VideoConfig().check_horizon(15.0)  # no duration: the whole record
    with pytest.raises(ConfigError, match=r"duration \(--duration\) = 15.5 s exceeds the rollout's horizon 15 s"):
        VideoConfig(duration=15.5).check_horizon(15.0)


class _RenderWiring:
    """``drsil-mj render`` with its evaluation, its policies, its GL set-up and its renderer stood in: what it
    asks of each (the evaluations' conditions, policies and sizes; the clips, captions and grid it renders)."""

    def __init__(self, monkeypatch, tmp_path):
        import types

        import drsil_mj.evaluation.monte_carlo as mc
        from drsil_mj.presentation import cmd_render

        self.evaluations, self.rendered = [], []
        self.runs = {name: tmp_path / name for name in ("tasil", "drs")}
        for d in self.runs.values():
            d.mkdir()

        def evaluate(planner, **kw):
            self.evaluations.append({"planner": planner, **kw})
            n, label = kw["n"], f"trajectory {len(self.evaluations) - 1}"
            metrics = {k: {"value": 0.1} for k in ("violation_rate", "imitation_gap_mean", "max_violation",
                                                     "diverged_rate")}
            stats = types.SimpleNamespace(imitation_gap=np.zeros(n), max_violation=np.zeros(n),
                                          violation_time_fraction=np.zeros(n), diverged=np.zeros(n, bool))
            return types.SimpleNamespace(metrics=metrics, stats=stats, trajectory=label)

        def render_video(clips, out, **kw):
            self.rendered.append({"clips": clips, "out": out, **kw})
            return types.SimpleNamespace(seconds=dict(render=0.0, overlay=0.0, encode=0.0), path=out, frames=1,
                                         width=2, height=2, fps=1, backend="stand-in")

        monkeypatch.setattr(mc, "evaluate", evaluate)
        monkeypatch.setattr(cmd_render, "render_video", render_video)
        monkeypatch.setattr(cmd_render, "select_gl_backend", lambda: None)
        monkeypatch.setattr(cmd_render, "_planner", lambda spec, cfg: f"planner {Path(spec).name}")
        monkeypatch.setattr(cmd_render.Clip, "from_trajectory",
                            classmethod(lambda cls, tr, i, caption=None: (tr, i, caption)))


def test_render_evaluates_each_case_under_its_conditions_and_captions_its_panel(tmp_path, monkeypatch):
    """The mosaic: the four cases' evaluations (uncertainty, L1-DRAC, TaSIL or the robust policy, from
    CASE_CONDITIONS), each with --n, --seed, the settings' expert and MuJoCo configuration; one clip per case of
    the chosen rollout, captioned with the paper's panel title, in a 2 x 2 grid of 320 x 240 panels."""
    from drsil_mj.control.l1_drac import L1Config
    from drsil_mj.presentation.cmd_render import CASE_CONDITIONS

    w = _RenderWiring(monkeypatch, tmp_path)
    settings = ["--set", "expert.radial_gain=0.35", "--set", "mujoco.lanes=1", "--set", "l1.omega=7"]
    assert main(["render", "--mosaic", "--policy", str(w.runs["tasil"]), "--robust-policy", str(w.runs["drs"]),
                 "--n", "3", "--rollout", "2", "--seed", "5", "--out", str(tmp_path / "m.mp4"), *settings]) == 0
    assert len(w.evaluations) == 4
    for case, ev in zip(V.MOSAIC_CASES, w.evaluations):
        uncertain, l1, robust = CASE_CONDITIONS[case]
        assert ev["planner"] == ("planner drs" if robust else "planner tasil"), case
        assert (ev["uncertainty"] == UncertaintyConfig()) if uncertain else ev["uncertainty"] is None, case
        assert (ev["l1"] == L1Config(omega=7.0)) if l1 else ev["l1"] is None, case
        assert (ev["n"], ev["seed"], ev["plant"]) == (3, 5, "mujoco")
        assert ev["plant_options"] == {"config": MujocoConfig(lanes=1)}
        assert ev["expert"].config.radial_gain == 0.35
    assert [c for c, *_ in CASE_CONDITIONS.values()] == [False, True, True, True]  # all four conditions seen
    (r,) = w.rendered
    assert r["clips"] == [(f"trajectory {k}", 2, V.PANEL_TITLES[case]) for k, case in enumerate(V.MOSAIC_CASES)]
    assert r["columns"] == 2 and (r["config"].width, r["config"].height) == (320, 240)
    assert r["mujoco_config"] == MujocoConfig(lanes=1) and r["out"] == tmp_path / "m.mp4"


def test_render_without_a_robust_policy_names_what_each_panel_ran(tmp_path, monkeypatch):
    """Without --robust-policy, DRS-TaSIL's panel runs --policy: the captions say what ran, not the paper's
    titles. One case, or --uncertain / --l1: one evaluation; several rollouts are tiled, each captioned."""
    w = _RenderWiring(monkeypatch, tmp_path)
    tasil = str(w.runs["tasil"])
    assert main(["render", "--mosaic", "--policy", tasil, "--out", str(tmp_path / "m.mp4")]) == 0
    assert [ev["planner"] for ev in w.evaluations] == ["planner tasil"] * 4
    assert [c for _, _, c in w.rendered[-1]["clips"]] == [
        "tasil, no uncertainty", "tasil, with uncertainty", "tasil + L1-DRAC, with uncertainty",
        "tasil + L1-DRAC, with uncertainty"]
    w.evaluations.clear()
    assert main(["render", "--policy", tasil, "--uncertain", "--n", "3", "--rollout", "0,2",
                 "--out", str(tmp_path / "v.mp4")]) == 0
    (ev,) = w.evaluations
    assert ev["uncertainty"] == UncertaintyConfig() and ev["l1"] is None and ev["seed"] == 0
    r = w.rendered[-1]
    assert r["clips"] == [("trajectory 0", 0, "tasil, with uncertainty, rollout 0"),
                          ("trajectory 0", 2, "tasil, with uncertainty, rollout 2")]
    assert r["columns"] is None and (r["config"].width, r["config"].height) == (640, 480)
    w.evaluations.clear()
    assert main(["render", "--case", "drs_tasil_l1_uncertain", "--robust-policy", str(w.runs["drs"]),
                 "--out", str(tmp_path / "d.mp4")]) == 0
    (ev,) = w.evaluations
    assert ev["planner"] == "planner drs" and ev["l1"] is not None and ev["uncertainty"] is not None
    assert w.rendered[-1]["clips"] == [("trajectory 0", 0, None)]  # one rollout, one case: no caption
    a_file = tmp_path / "policy.pt"
    a_file.write_bytes(b"")
    assert main(["render", "--policy", str(a_file), "--out", str(tmp_path / "f.mp4")]) == 2  # a file, not a run


def test_render_shows_your_planner_from_a_file(tmp_path, monkeypatch, capsys, backend):
    """--policy FILE.py:NAME renders your planner (here one that holds the reference, so that its video differs
    from the expert's), and the log names it."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine_render.py").write_text(
        "import numpy as np\n\n\nclass Hold:\n    def act(self, s):\n        return np.zeros((s.shape[0], 4))\n\n\n"
        "class Lift:\n    def __init__(self, model, n, plant):\n        self.n = n\n\n"
        "    def reset(self, x0, mask=None):\n        pass\n\n    def input(self):\n"
        "        return np.tile([0.0, 0.0, 0.3, 0.0], (self.n, 1))\n\n    def update(self, x_next, U_star):\n"
        "        return None\n")
    assert main(["render", *TINY, "--policy", "mine_render.py:Hold", "--out", "hold.mp4"]) == 0
    assert "Hold, no uncertainty" in capsys.readouterr().out
    # with your controller in L1-DRAC's slot (it lifts the reference by 0.3 m: another video)
    assert main(["render", *TINY, "--policy", "mine_render.py:Hold", "--augmentation", "mine_render.py:Lift",
                 "--uncertain", "--out", "lift.mp4"]) == 0
    assert "Hold + Lift, with uncertainty" in capsys.readouterr().out
    assert not np.array_equal(_read(tmp_path / "lift.mp4"), _read(tmp_path / "hold.mp4"))
    assert main(["render", *TINY, "--out", "expert.mp4"]) == 0
    hold, expert = _read(tmp_path / "hold.mp4"), _read(tmp_path / "expert.mp4")
    assert hold.shape == expert.shape and not np.array_equal(hold, expert)
    # a controller that breaks the contract only once built (its input's shape): the flag's one-line error, no video
    (tmp_path / "bad_render.py").write_text((tmp_path / "mine_render.py").read_text().replace("0.3, 0.0]", "0.3]"))
    capsys.readouterr()
    assert main(["render", *TINY, "--augmentation", "bad_render.py:Lift", "--out", "bad.mp4"]) == 2
    err = capsys.readouterr().err
    assert "error: --augmentation bad_render.py:Lift: the augmentation's input() returned shape (" in err
    assert "Traceback" not in err and not (tmp_path / "bad.mp4").exists()
