"""Offscreen videos of recorded rollouts: MuJoCo's renderer replays the states the metrics come from.

    clip = Clip.from_trajectory(evaluation.trajectory, 0)
    render_video([clip], "video.mp4", task=task, config=VideoConfig(fps=30))
    render_mosaic(evaluations_by_case, task, "mosaic.gif")       # the paper's four cases, 2 x 2

* **Replay, never re-simulate.** A :class:`Clip` is one recorded rollout (the physics-rate
  12-states of a :class:`~drsil_mj.rollout.Trajectory`); each video frame sets the free
  joint's qpos from the recorded state nearest to the frame's time
  (:func:`~drsil_mj.plant.mujoco.qpos_qvel_from_state`), so a video always shows the run
  its numbers come from. Frames are produced at the video's fps (frame i at t = i / fps),
  not at the physics rate. A diverged rollout (NaN after its divergence step) holds its
  last finite state and says so in the overlay.
* **The picture**: the full visual model of ``assets/quadrotor.xml`` built for the run's
  task (body, arms, rotors, the reference circle, the unsafe half-planes as red floor
  patches and walls), a fading trail of the last ``trail`` seconds of the flown path
  (capsules added to the scene per frame, opacity falling with age; blue inside the safe
  set, yellow past a constraint), and an overlay strip with the time and the current
  distance to the nearest constraint (:meth:`~drsil_mj.task.TaskConfig.violation_depth`;
  red when violated). Cameras: ``top_down`` (the model's top-down camera made
  orthographic and centred on the circle, so a pixel maps linearly to (x, y) at every
  altitude and the floor patches line up with the boundaries at flight altitude) and
  ``chase`` (the model's camera that tracks the body's centre of mass).
* **Several clips** are tiled in a grid with a caption bar above each panel
  (:func:`render_mosaic`: the paper's Fig. 1 cases, 2 x 2, captioned like its panels).
* **Output** by suffix: ``.mp4`` (H.264, yuv420p, via imageio-ffmpeg; width and height
  must be even) or ``.gif`` (imageio's Pillow plugin; GIF stores frame delays in whole 1/100 s,
  so where fps does not divide 100 the delays alternate, e.g. 30, 30, 40 ms at 30 fps, and every
  frame starts within 5 ms of its time; the whole GIF is held in
  memory until it is written: prefer MP4 for long or large videos). Written atomically:
  an interrupted render never leaves a half-written file.
* **GL backend** (:func:`select_gl_backend`): ``MUJOCO_GL`` when set (``egl`` or
  ``osmesa``), else the first of EGL and OSMesa that works, each probed in a short
  subprocess (MuJoCo binds its GL platform once per process); the choice is printed,
  and when none works the error names the backends tried, why each failed, and the
  Debian packages that provide them. The renderer owns its GL context (MuJoCo's
  ``mujoco.egl`` / ``mujoco.osmesa`` context classes) and draws with MuJoCo's own
  ``mjv_updateScene`` / ``mjr_render``, so it works whatever backend MuJoCo's default
  ``Renderer`` was bound to when ``mujoco`` was first imported.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import importlib
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Optional, Sequence

import numpy as np

from ..config import Config, ConfigError, check_bool, check_choice, check_int, check_nonnegative, check_positive
from ..evaluation.cases import PANEL_TITLES, PAPER_CASES
from ..io import atomic_path, check_output_file
from ..task import TaskConfig

__all__ = [
    "GL_BACKENDS", "CAMERAS", "FORMATS", "GLBackend", "GLBackendError", "select_gl_backend",
    "VideoConfig", "Clip", "ReplayRenderer", "VideoReport", "frame_times", "frame_indices",
    "render_frames", "write_video", "render_video", "render_mosaic", "check_output_path",
    "overlay_height", "caption_height", "caption_lines", "grid_shape", "PANEL_TITLES", "MOSAIC_CASES",
]

GL_BACKENDS = ("egl", "osmesa")
"""Offscreen OpenGL backends, in the order they are tried when ``MUJOCO_GL`` is unset."""
GL_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0",
    "osmesa": "libosmesa6",
}
"""Debian / Ubuntu packages of each backend (EGL: Mesa's software renderer; a GPU driver's EGL also works)."""
CAMERAS = ("top_down", "chase")
FORMATS = (".mp4", ".gif")
MAX_WIDTH, MAX_HEIGHT = 3840, 2160  # the renderer sizes the model's offscreen framebuffer to the frame
MAX_GIF_FPS = 50  # GIF delays are whole centiseconds: above 50 fps, gif_delay_ms gives some frames 0 cs
ANTIALIAS_SAMPLES = (0, 2, 4, 8)

MOSAIC_CASES = tuple(c.name for c in PAPER_CASES)
"""The paper's four cases in Fig. 1's panel order."""


# --- GL backend ----------------------------------------------------------------------------------
class GLBackendError(RuntimeError):
    """No usable offscreen OpenGL backend (the message names the backends tried and how to install one)."""


@dataclasses.dataclass(frozen=True)
class GLBackend:
    """The offscreen OpenGL backend in use."""

    name: str
    """"egl" or "osmesa"."""
    renderer: str
    """The OpenGL renderer string it reported (e.g. Mesa's "llvmpipe (...)" for software rendering)."""
    how: str
    """Why this one: from ``MUJOCO_GL`` or chosen automatically."""

    def context_class(self) -> type:
        """MuJoCo's GL context class of this backend (``mujoco.egl.GLContext`` or ``mujoco.osmesa.GLContext``)."""
        try:
            return importlib.import_module(f"mujoco.{self.name}").GLContext
        except Exception as e:  # ImportError (PYOPENGL_PLATFORM set for another one), OSError (library missing)
            raise GLBackendError(
                f"the {self.name} GL backend cannot be used in this process: {e}. Set MUJOCO_GL={self.name} "
                f"(and no other PYOPENGL_PLATFORM) before anything imports OpenGL") from e


_PROBE = r"""
import importlib, sys
import mujoco
import numpy as np
ctx = importlib.import_module("mujoco." + sys.argv[1]).GLContext(32, 32)
ctx.make_current()
from OpenGL import GL
m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><light pos='0 0 2'/><geom size='0.5'/></worldbody></mujoco>")
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_100)
mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
scn = mujoco.MjvScene(m, 100)
cam = mujoco.MjvCamera()
mujoco.mjv_defaultFreeCamera(m, cam)
mujoco.mjv_updateScene(m, d, mujoco.MjvOption(), None, cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
rect = mujoco.MjrRect(0, 0, 32, 32)
mujoco.mjr_render(rect, scn, con)
px = np.zeros((32, 32, 3), np.uint8)
mujoco.mjr_readPixels(px, None, rect, con)
assert px.any(), "rendered an all-black frame"
name = GL.glGetString(GL.GL_RENDERER)
print((name or b"unknown").decode(errors="replace"))
con.free()
ctx.free()
"""
_PROBE_TIMEOUT_S = 120.0
_selected: Optional[GLBackend] = None


def _probe(name: str) -> tuple[Optional[str], str]:
    """(renderer string, "") if backend ``name`` renders in a fresh process, else (None, why not)."""
    env = dict(os.environ, MUJOCO_GL=name)
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE, name], env=env, capture_output=True, text=True,
                           timeout=_PROBE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return None, f"no answer within {_PROBE_TIMEOUT_S:.0f} s"
    if r.returncode == 0:
        return (r.stdout.strip().splitlines() or ["unknown"])[-1], ""
    lines = [ln.strip() for ln in r.stderr.strip().splitlines() if ln.strip()]
    why = lines[-1] if lines else f"exit status {r.returncode}"
    return None, why[:300]


def _install_hint() -> str:
    return ("Install one (Debian/Ubuntu): " + "; or ".join(
        f"apt-get install {GL_PACKAGES[b]} ({b})" for b in GL_BACKENDS)
        + ". Then rerun, or pick one with MUJOCO_GL=egl or MUJOCO_GL=osmesa.")


def select_gl_backend(announce: Optional[Callable[[str], None]] = print) -> GLBackend:
    """The offscreen GL backend to render with; checked to work before any rendering starts.

    ``MUJOCO_GL`` set: that backend (it must be ``egl`` or ``osmesa`` and must work).
    Unset: EGL, then OSMesa, each probed in a short subprocess (a failed GL start-up can
    poison the process that tried it); ``MUJOCO_GL`` is then set to the choice, so that a
    ``mujoco`` or ``dm_control`` imported later in this process agrees. The result is cached
    while ``MUJOCO_GL`` stays the same, and ``announce``-d (printed) when chosen.

    Raises:
      GLBackendError: naming the backends tried, why each failed, and the packages to install.
    """
    global _selected
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    if _selected is not None and requested == _selected.name:
        return _selected
    if requested:
        if requested not in GL_BACKENDS:
            raise GLBackendError(
                f"no usable offscreen GL backend: tried MUJOCO_GL={requested!r} (from the environment), which is "
                f"not an offscreen backend; use MUJOCO_GL=egl or MUJOCO_GL=osmesa, or unset MUJOCO_GL to choose "
                f"automatically ({', then '.join(GL_BACKENDS)}). {_install_hint()}")
        candidates, how = (requested,), "MUJOCO_GL from the environment"
    else:
        candidates, how = GL_BACKENDS, f"MUJOCO_GL unset: first that works of {', '.join(GL_BACKENDS)}"
    failures = []
    for name in candidates:
        renderer, why = _probe(name)
        if renderer is not None:
            if not requested:
                os.environ["MUJOCO_GL"] = name
            backend = _selected = GLBackend(name=name, renderer=renderer, how=how)
            if announce is not None:
                announce(f"GL backend: {name} ({how}); OpenGL renderer: {renderer}")
            return backend
        failures.append(f"{name} ({why})")
    raise GLBackendError(f"no usable offscreen GL backend for MuJoCo: tried {'; '.join(failures)}. "
                         f"{_install_hint()}")


# --- options -------------------------------------------------------------------------------------
def _flag(field: str) -> str:
    return f"{field} (--{field.replace('_', '-')})"


@dataclasses.dataclass(frozen=True)
class VideoConfig(Config):
    """How a video looks and is sampled (validated on construction: a bad value fails before any work)."""

    camera: str = "top_down"
    """Camera: "top_down" (orthographic map view centred on the circle) or "chase" (follows the body)."""
    width: int = 640
    """Frame (panel) width in pixels, in [16, 3840]; even for MP4 (H.264, yuv420p)."""
    height: int = 480
    """Frame (panel) height in pixels, in [16, 2160]; even for MP4."""
    fps: int = 30
    """Frames per second, an integer in [1, 120] (at most 50 for a GIF, whose delays are whole 1/100 s);
    frame i shows the recorded state nearest to t = i / fps."""
    duration: Optional[float] = None
    """Seconds of the rollout to show from t = 0 (> 0; at most the recorded horizon); None: the whole rollout.
    The video has round(duration * fps) frames."""
    trail: float = 3.0
    """Seconds of flown path drawn behind the body as a fading trail (>= 0; 0: no trail)."""
    overlay: bool = True
    """Draw the strip with the time and the distance to the nearest constraint."""
    shadows: bool = True
    """Shadows of the directional light (the body's shadow on the floor shows its height; with software rendering
    they cost up to half of the frame time). The shadow map is sized to the frame (a power of two >= max(width,
    height), at least 512, at most the model's ``shadowsize``)."""
    antialias: int = 0
    """Multisample anti-aliasing samples: 0, 2, 4 or 8 (0: off; 4 roughly halves software-rendering speed)."""
    view_span: float = 3.0
    """Top-down camera: the view's height in units of the circle radius (> 0; 3: the circle and 0.7 R around it)."""

    def __post_init__(self) -> None:
        check_choice("", _flag("camera"), self.camera, CAMERAS)
        for name, hi in (("width", MAX_WIDTH), ("height", MAX_HEIGHT)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 16 <= v <= hi:
                raise ConfigError(f"{_flag(name)} must be an integer in [16, {hi}] pixels, got {v!r}")
        if isinstance(self.fps, bool) or not isinstance(self.fps, int) or not 1 <= self.fps <= 120:
            raise ConfigError(f"{_flag('fps')} must be an integer in [1, 120], got {self.fps!r}")
        if self.duration is not None:
            object.__setattr__(self, "duration", check_positive("", _flag("duration"), self.duration))
            if round(self.duration * self.fps) < 1:
                raise ConfigError(f"{_flag('duration')} = {self.duration} s gives no frame at {self.fps} fps; "
                                  f"it must be at least 1 / fps = {1.0 / self.fps:.4g} s")
        object.__setattr__(self, "trail", check_nonnegative("", _flag("trail"), self.trail))
        for name in ("overlay", "shadows"):
            check_bool("", name, getattr(self, name))
        check_choice("", _flag("antialias"), self.antialias, ANTIALIAS_SAMPLES)
        object.__setattr__(self, "view_span", check_positive("", _flag("view_span"), self.view_span))

    def n_frames(self, horizon: float) -> int:
        """Frames of a video of a rollout recorded over [0, horizon] s."""
        duration = horizon if self.duration is None else self.duration
        return max(1, int(round(duration * self.fps)))

    def check_horizon(self, horizon: float) -> None:
        """Reject a duration longer than the recorded horizon (before any work)."""
        if self.duration is not None and self.duration > horizon + 1e-9:
            raise ConfigError(f"{_flag('duration')} = {self.duration} s exceeds the rollout's horizon "
                              f"{horizon:g} s; pass at most {horizon:g} (or set timing.horizon)")


def check_output_path(path: "str | os.PathLike[str]", config: VideoConfig) -> Path:
    """The output path, after checking its suffix and (for MP4) that the frame size is even."""
    p = check_output_file(path)
    suffix = p.suffix.lower()
    if suffix not in FORMATS:
        raise ConfigError(f"the video path (--out) must end in {' or '.join(FORMATS)} (H.264 MP4 or GIF); "
                          f"got {str(p)!r}")
    if suffix == ".gif" and config.fps > MAX_GIF_FPS:
        raise ConfigError(f"{_flag('fps')} must be in [1, {MAX_GIF_FPS}] for a GIF, got {config.fps}: GIF stores "
                          f"delays in whole 1/100 s, so above {MAX_GIF_FPS} fps some frames get a 0 delay and are "
                          f"never shown. Pass --fps {MAX_GIF_FPS} or less, or write an .mp4")
    if suffix == ".mp4":
        odd = [f"{_flag(n)} = {getattr(config, n)}" for n in ("width", "height") if getattr(config, n) % 2]
        if odd:
            raise ConfigError(f"H.264 MP4 needs an even frame size (yuv420p); {' and '.join(odd)} is odd. "
                              f"Pass an even value, or write a .gif")
    return p


# --- what a video shows --------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class Clip:
    """One recorded rollout to replay: physics-rate times and 12-states, and an optional caption."""

    t: np.ndarray
    """(K + 1,) increasing record times in s, from 0."""
    x: np.ndarray
    """(K + 1, 12) recorded states (the paper's 12-state); NaN after a divergence."""
    caption: Optional[str] = None
    """Text of the caption bar above the panel (None: no bar)."""

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        x = np.asarray(self.x, dtype=float)
        if t.ndim != 1 or t.size < 1 or x.shape != (t.size, 12):
            raise ValueError(f"a clip needs t (K + 1,) and x (K + 1, 12); got t {t.shape} and x {x.shape}")
        if not np.isfinite(x[0]).all():
            raise ValueError("a clip's first recorded state must be finite")
        if t.size > 1 and not (np.diff(t) > 0).all():
            raise ValueError("a clip's record times must increase")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "x", x)

    @classmethod
    def from_trajectory(cls, trajectory: Any, index: int = 0, caption: Optional[str] = None) -> "Clip":
        """Rollout ``index`` of a :class:`~drsil_mj.rollout.Trajectory` (or of an Evaluation: its ``trajectory``)."""
        trajectory = _trajectory_of(trajectory)
        if not (hasattr(trajectory, "t") and hasattr(trajectory, "x")):
            raise TypeError("Clip.from_trajectory needs a Trajectory or an Evaluation, got "
                            f"{type(trajectory).__name__}")
        n = trajectory.x.shape[0]
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < n:
            raise ConfigError(f"rollout index (--rollout) must be an integer in [0, {n - 1}] for an evaluation of "
                              f"{n} rollout(s), got {index!r}")
        return cls(t=trajectory.t, x=trajectory.x[int(index)], caption=caption)

    @property
    def horizon(self) -> float:
        return float(self.t[-1])

    @functools.cached_property
    def last_finite(self) -> np.ndarray:
        """(K + 1,) index of the last finite state at or before each record index."""
        finite = np.isfinite(self.x).all(axis=1)
        idx = np.where(finite, np.arange(finite.size), 0)
        return np.maximum.accumulate(idx)

    @functools.cached_property
    def diverged_at(self) -> Optional[float]:
        """Time of the first non-finite state, None if the record is finite throughout."""
        bad = ~np.isfinite(self.x).all(axis=1)
        return float(self.t[np.argmax(bad)]) if bad.any() else None


def frame_times(n_frames: int, fps: int) -> np.ndarray:
    """Video frame i shows t = i / fps."""
    return np.arange(n_frames) / float(fps)


def frame_indices(t_record: np.ndarray, t_frames: np.ndarray) -> np.ndarray:
    """Index of the recorded sample nearest to each frame time (ties to the earlier one)."""
    t_record = np.asarray(t_record, dtype=float)
    if t_record.size == 1:
        return np.zeros(len(t_frames), dtype=np.int64)
    mid = 0.5 * (t_record[1:] + t_record[:-1])
    return np.searchsorted(mid, t_frames, side="left").astype(np.int64)


# --- frame layout (Pillow) -----------------------------------------------------------------------
@functools.lru_cache(maxsize=32)
def _font(size: int) -> Any:
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def _fit_font(text: str, size: int, width: int) -> Any:
    """The largest font of at most ``size`` px whose rendering of ``text`` fits ``width`` px."""
    while size > 6 and _font(size).getlength(text) > width:
        size -= 1
    return _font(size)


def _font_size(height: int) -> int:
    """Overlay text size in pixels for frames of ``height`` pixels (9 px at 150 and below, 24 px from 432)."""
    return int(min(24, max(9, round(height / 18))))


def _pad(height: int) -> int:
    """Text padding in pixels of the overlay strip and the caption bar, for frames of ``height`` pixels."""
    return max(2, _font_size(height) // 4)


def overlay_height(height: int) -> int:
    """Height in pixels of the overlay strip at the bottom of a frame of ``height`` pixels."""
    return _font_size(height) + 2 * _pad(height)


def _caption_size(height: int) -> int:
    return int(round(1.25 * _font_size(height)))


def caption_lines(text: str, width: int, height: int) -> list[str]:
    """The caption in one line, or in two (split after a comma or space) when one line would need a smaller font."""
    pad = _pad(height)
    font = _font(_caption_size(height))
    if font.getlength(text) <= width - 2 * pad:
        return [text]
    splits = [i + 1 for i, ch in enumerate(text) if ch in ", "]
    if not splits:
        return [text]
    best = min(splits, key=lambda i: max(font.getlength(text[:i].strip()), font.getlength(text[i:].strip())))
    return [text[:best].strip().rstrip(","), text[best:].strip()]


def caption_height(height: int, lines: int = 1) -> int:
    """Height in pixels (even) of a caption bar of ``lines`` lines above panels of ``height`` pixels."""
    size = _caption_size(height)
    h = lines * int(math.ceil(1.15 * size)) + 2 * _pad(height)
    return h + h % 2


_WHITE, _RED, _GREEN = (255, 255, 255), (255, 70, 60), (150, 235, 150)


def _draw_overlay(frame: np.ndarray, t: float, depth: float, diverged_at: Optional[float]) -> None:
    """Time, and the distance to the nearest constraint (red when violated), on a dark strip at the bottom."""
    from PIL import Image, ImageDraw

    h, w, _ = frame.shape
    bh = overlay_height(h)
    strip = frame[h - bh:]
    strip[...] = (strip.astype(np.uint16) * 2 // 5).astype(np.uint8)  # darken: text stays readable on any scene
    img = Image.fromarray(strip)
    draw = ImageDraw.Draw(img)
    pad = _pad(h)
    left = f"t {t:5.2f} s"
    if diverged_at is not None and t >= diverged_at:
        right, colour = f"DIVERGED at {diverged_at:.2f} s", _RED
    elif depth > 0:
        right, colour = f"VIOLATION {depth:.3f} m", _RED
    else:
        right, colour = f"margin {-depth:.3f} m", _GREEN
    font = _fit_font(left + "    " + right, _font_size(h), w - 2 * pad)
    draw.text((pad, pad), left, font=font, fill=_WHITE)
    draw.text((w - pad - font.getlength(right), pad), right, font=font, fill=colour)
    strip[...] = np.asarray(img)


def _caption_bar(text: str, width: int, panel_height: int, lines: int) -> np.ndarray:
    """A dark bar of ``lines`` lines' height with the caption centred (font shrunk only if a line still overflows)."""
    from PIL import Image, ImageDraw

    bh = caption_height(panel_height, lines)
    img = Image.new("RGB", (width, bh), (24, 26, 30))
    pad = _pad(panel_height)
    rows = caption_lines(text, width, panel_height)
    font = _fit_font(max(rows, key=len), _caption_size(panel_height), width - 2 * pad)
    draw = ImageDraw.Draw(img)
    step = int(math.ceil(1.15 * _caption_size(panel_height)))
    top = (bh - step * len(rows)) / 2
    for i, row in enumerate(rows):
        x0, y0, x1, y1 = draw.textbbox((0, 0), row, font=font)
        draw.text(((width - (x1 - x0)) / 2 - x0, top + i * step + (step - (y1 - y0)) / 2 - y0), row, font=font,
                  fill=_WHITE)
    return np.asarray(img)


_GUTTER = 2  # pixels between panels


def grid_shape(n: int) -> tuple[int, int]:
    """(rows, columns) of a grid of n panels: as square as possible, wider than tall."""
    cols = int(math.ceil(math.sqrt(n)))
    return int(math.ceil(n / cols)), cols


# --- the renderer --------------------------------------------------------------------------------
class ReplayRenderer:
    """Frames of recorded 12-states on the full visual quadrotor model, offscreen.

    Owns a GL context of the selected backend, an MjrContext, one MjData and one MjvScene;
    ``render(clip, k)`` sets the body to the clip's recorded state k (never steps physics),
    adds the trail and returns the (height, width, 3) uint8 frame without overlay.
    """

    #: Trail: one segment every this many seconds of record (20 Hz), radius in m, peak opacity.
    TRAIL_SPACING_S = 0.05
    TRAIL_RADIUS = 0.012
    TRAIL_ALPHA = 0.9
    _TRAIL_SAFE = (0.15, 0.55, 1.0)
    _TRAIL_UNSAFE = (1.0, 0.85, 0.1)

    def __init__(self, quadrotor: Any, task: TaskConfig, config: VideoConfig,
                 backend: Optional[GLBackend] = None) -> None:
        import mujoco

        from ..plant.mujoco import qpos_qvel_from_state

        self._mj, self._to_qpos = mujoco, qpos_qvel_from_state
        self.config, self.task, self.quadrotor = config, task, quadrotor
        self.backend = backend if backend is not None else select_gl_backend()
        m = copy.copy(quadrotor.model)  # the camera and buffer settings below stay this renderer's own
        self.model = m
        self._data = mujoco.MjData(m)
        cam_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, config.camera)
        if cam_id < 0:
            raise ConfigError(f"the quadrotor model lacks the camera {config.camera!r}")
        if config.camera == "top_down":
            # A map view: orthographic, centred on the circle, spanning view_span radii vertically.
            m.cam_projection[cam_id] = mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC
            m.cam_fovy[cam_id] = config.view_span * task.radius
            m.cam_pos[cam_id, 0:2] = task.center
        m.vis.quality.offsamples = config.antialias
        m.vis.global_.offwidth, m.vis.global_.offheight = config.width, config.height
        m.vis.quality.shadowsize = min(int(m.vis.quality.shadowsize),
                                       max(512, 1 << (max(config.width, config.height) - 1).bit_length()))
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = cam_id
        self._option = mujoco.MjvOption()
        self._trail_stride = 1
        self._trail_segments = 0
        self._ctx = None
        self._con = None
        w, h = config.width, config.height
        ctx = self.backend.context_class()(w, h)
        try:
            ctx.make_current()
            self._con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_100)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        except Exception:
            ctx.free()
            raise
        self._ctx = ctx
        self._rect = mujoco.MjrRect(0, 0, w, h)
        self._rgb = np.empty((h, w, 3), dtype=np.uint8)
        self._scene: Any = None
        self._qpos_adr = quadrotor.qpos_adr
        self.seconds = 0.0  # time spent in scene update, GL rendering and read-back

    # -- trail --
    def _ensure_scene(self, dt_record: float) -> None:
        stride = max(1, int(round(self.TRAIL_SPACING_S / dt_record)))
        segments = int(math.ceil(self.config.trail / (stride * dt_record))) if self.config.trail > 0 else 0
        if self._scene is None or stride != self._trail_stride or segments > self._trail_segments:
            self._trail_stride, self._trail_segments = stride, segments
            self._scene = self._mj.MjvScene(self.model, maxgeom=self.model.ngeom + segments + 16)
            flags = self._scene.flags
            flags[self._mj.mjtRndFlag.mjRND_SHADOW] = self.config.shadows
            flags[self._mj.mjtRndFlag.mjRND_REFLECTION] = False
            flags[self._mj.mjtRndFlag.mjRND_SKYBOX] = self.config.camera != "top_down"  # the floor fills that view

    def _add_trail(self, clip: Clip, k: int) -> None:
        mj, scn = self._mj, self._scene
        if self.config.trail <= 0 or k == 0:
            return
        start = max(0, k - self._trail_segments * self._trail_stride)
        idx = np.arange(k, start - 1, -self._trail_stride)  # newest first; oldest may not reach `start` exactly
        if idx[-1] != start:
            idx = np.append(idx, start)
        p = clip.x[idx, 0:3]
        age = clip.t[k] - clip.t[idx]
        depth = self.task.violation_depth(np.nan_to_num(p))
        eye = np.eye(3).ravel()
        zero = np.zeros(3)
        for j in range(len(idx) - 1):
            a, b = p[j], p[j + 1]
            if not (np.isfinite(a).all() and np.isfinite(b).all()) or scn.ngeom >= scn.maxgeom:
                continue
            alpha = self.TRAIL_ALPHA * max(0.0, 1.0 - age[j + 1] / self.config.trail)
            if alpha <= 0.01:
                continue
            colour = self._TRAIL_UNSAFE if max(depth[j], depth[j + 1]) > 0 else self._TRAIL_SAFE
            g = scn.geoms[scn.ngeom]
            mj.mjv_initGeom(g, mj.mjtGeom.mjGEOM_CAPSULE, zero, zero, eye,
                            np.array([*colour, alpha], dtype=np.float32))
            mj.mjv_connector(g, mj.mjtGeom.mjGEOM_CAPSULE, self.TRAIL_RADIUS, a, b)
            g.category = mj.mjtCatBit.mjCAT_DECOR
            g.emission = 0.4
            scn.ngeom += 1

    # -- one frame --
    def render(self, clip: Clip, k: int) -> np.ndarray:
        """The frame of the clip's recorded state k (its last finite state if k is past a divergence)."""
        mj = self._mj
        t0 = time.perf_counter()
        self._ensure_scene(float(clip.t[1] - clip.t[0]) if clip.t.size > 1 else 1.0)
        kf = int(clip.last_finite[k])
        qpos, _ = self._to_qpos(clip.x[kf])
        d = self._data
        d.qpos[self._qpos_adr:self._qpos_adr + 7] = qpos[0]
        mj.mj_kinematics(self.model, d)
        mj.mj_comPos(self.model, d)
        mj.mj_camlight(self.model, d)
        mj.mjv_updateScene(self.model, d, self._option, None, self._camera, mj.mjtCatBit.mjCAT_ALL, self._scene)
        self._add_trail(clip, kf)
        self._ctx.make_current()
        mj.mjr_render(self._rect, self._scene, self._con)
        mj.mjr_readPixels(self._rgb, None, self._rect, self._con)
        frame = np.flipud(self._rgb).copy()
        self.seconds += time.perf_counter() - t0
        return frame

    def close(self) -> None:
        if self._con is not None:
            if self._ctx is not None:
                self._ctx.make_current()
            self._con.free()
            self._con = None
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None

    def __enter__(self) -> "ReplayRenderer":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort; close() is the contract
        try:
            self.close()
        except Exception:
            pass


def render_frames(renderer: ReplayRenderer, clips: Sequence[Clip], n_frames: int,
                  columns: Optional[int] = None, timings: Optional[dict[str, float]] = None) -> Iterator[np.ndarray]:
    """The video's frames: each clip's panel (3D frame + overlay), tiled with captions when there are several."""
    cfg = renderer.config
    if not clips:
        raise ValueError("nothing to render: no clips")
    for c in clips:
        if n_frames > 1 and (n_frames - 1) / cfg.fps > c.horizon + 1e-9:
            raise ConfigError(f"{_flag('duration')}: {n_frames} frames at {cfg.fps} fps need "
                              f"{(n_frames - 1) / cfg.fps:.3f} s of record; a clip has {c.horizon:g} s")
    rows, cols = grid_shape(len(clips)) if columns is None else (int(math.ceil(len(clips) / columns)), columns)
    tf = frame_times(n_frames, cfg.fps)
    indices = [frame_indices(c.t, tf) for c in clips]
    lines = max((len(caption_lines(c.caption, cfg.width, cfg.height)) for c in clips if c.caption is not None),
                default=0)
    captions = [None if c.caption is None else _caption_bar(c.caption, cfg.width, cfg.height, lines) for c in clips]
    any_caption = lines > 0
    ch = caption_height(cfg.height, lines) if any_caption else 0
    ph, pw = cfg.height + ch, cfg.width
    single = len(clips) == 1 and not any_caption
    H = ph if single else rows * ph + (rows - 1) * _GUTTER
    W = pw if single else cols * pw + (cols - 1) * _GUTTER
    timings = timings if timings is not None else {}
    timings.setdefault("overlay", 0.0)
    for i, t in enumerate(tf):
        canvas = None if single else np.full((H, W, 3), 12, dtype=np.uint8)
        for j, clip in enumerate(clips):
            k = int(indices[j][i])
            frame = renderer.render(clip, k)
            t0 = time.perf_counter()
            if cfg.overlay:
                kf = int(clip.last_finite[k])
                depth = float(renderer.task.violation_depth(clip.x[kf, 0:3]))
                _draw_overlay(frame, float(t), depth, clip.diverged_at)
            if single:
                canvas = frame
            else:
                r, c = divmod(j, cols)
                y, x = r * (ph + _GUTTER), c * (pw + _GUTTER)
                if captions[j] is not None:
                    canvas[y:y + ch, x:x + pw] = captions[j]
                canvas[y + ch:y + ph, x:x + pw] = frame
            timings["overlay"] += time.perf_counter() - t0
        yield canvas


# --- encoding ------------------------------------------------------------------------------------
def gif_delay_ms(i: int, fps: int) -> int:
    """Frame i's GIF delay (ms): it ends at round(100 (i + 1) / fps) centiseconds.

    GIF stores a frame's delay in whole 1/100 s, so a fixed delay of round(100 / fps) cs makes an fps that
    does not divide 100 play at the wrong speed (30 fps: 3 cs per frame, 10 % fast). These delays alternate
    (3, 3, 4 cs at 30 fps), frame i starts within 5 ms of i / fps, and the whole GIF lasts its duration.
    """
    return 10 * (round(100 * (i + 1) / fps) - round(100 * i / fps))


def write_video(frames: Iterable[np.ndarray], path: "str | os.PathLike[str]", fps: int, *,
                progress: Optional[Any] = None,
                timings: Optional[dict[str, float]] = None) -> tuple[Path, int, tuple[int, ...]]:
    """Encode frames to ``path`` (MP4: H.264 yuv420p; GIF) atomically; returns (path, frames written, frame shape).

    ``timings["encode"]`` accumulates the seconds spent handing frames to the encoder and finishing the file
    (for MP4 the encoder is an ffmpeg process fed through a pipe, so this includes waiting for it).
    """
    import imageio.v2 as iio2
    import imageio.v3 as iio3

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise ConfigError(f"the video path must end in {' or '.join(FORMATS)}; got {str(path)!r}")
    timings = timings if timings is not None else {}
    timings.setdefault("encode", 0.0)
    n, shape = 0, ()
    with atomic_path(path, suffix=suffix) as tmp:
        if suffix == ".mp4":
            writer = iio2.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=None,
                                     pixelformat="yuv420p", macro_block_size=2, ffmpeg_log_level="error",
                                     output_params=["-preset", "veryfast", "-crf", "20", "-threads", "2"])
            append, finish = writer.append_data, writer.close
        else:
            writer = iio3.imopen(tmp, "w", plugin="pillow", extension=".gif")
            delays: list[int] = []

            def append(frame: np.ndarray) -> None:
                delays.append(gif_delay_ms(len(delays), fps))
                # the plugin keeps the last call's keywords for the whole file: the list, one entry per frame
                writer.write(frame, duration=delays, loop=0)

            finish = writer.close
        try:
            for frame in frames:
                t0 = time.perf_counter()
                if n == 0:
                    shape = frame.shape
                elif frame.shape != shape:
                    raise ValueError(f"frame {n} has shape {frame.shape}, the first had {shape}")
                append(frame)
                n += 1
                timings["encode"] += time.perf_counter() - t0
                if progress is not None:
                    progress.update(1)
        except BaseException:
            try:
                finish()
            except Exception:
                pass
            raise
        t0 = time.perf_counter()
        finish()
        timings["encode"] += time.perf_counter() - t0
    return path, n, tuple(shape)


@dataclasses.dataclass(frozen=True)
class VideoReport:
    """What a render wrote, and where its time went."""

    path: Path
    frames: int
    width: int
    height: int
    fps: int
    backend: str
    seconds: dict[str, float]
    """Wall seconds: "render" (scene, GL, read-back), "overlay" (text, captions, tiling), "encode", "total"."""

    @property
    def frames_per_second(self) -> float:
        """Rendered frames (of the whole canvas) per wall second of rendering alone."""
        return self.frames / max(self.seconds.get("render", 0.0), 1e-12)


def render_video(
    clips: Sequence[Clip],
    path: "str | os.PathLike[str]",
    *,
    task: Optional[TaskConfig] = None,
    config: Optional[VideoConfig] = None,
    uav: Any = None,
    mujoco_config: Any = None,
    columns: Optional[int] = None,
    progress: bool = False,
    announce: Optional[Callable[[str], None]] = print,
) -> VideoReport:
    """Replay ``clips`` (one panel each; several are tiled) into the video file ``path``.

    Args:
      clips: the recorded rollouts (:meth:`Clip.from_trajectory`).
      path: ``.mp4`` or ``.gif``.
      task: the task whose markers (circle, unsafe half-planes) and constraint distance are shown.
      config: camera, size, fps, duration, trail, overlay ... (:class:`VideoConfig`).
      uav, mujoco_config: build the visual model as the plant built the simulated one
        (:class:`~drsil_mj.plant.uav.UAVConfig`, :class:`~drsil_mj.plant.mujoco.MujocoConfig`; defaults if None).
      columns: panels per row (default: as square as possible).
      progress: a progress bar over frames.
      announce: where the chosen GL backend is reported (None: silent).
    """
    from ..plant.mujoco import MujocoConfig
    from ..plant.uav import UAVConfig

    task = task if task is not None else TaskConfig()
    config = config if config is not None else VideoConfig()
    clips = list(clips)
    if not clips:
        raise ValueError("nothing to render: no clips")
    wrong = sorted({type(c).__name__ for c in clips if not isinstance(c, Clip)})
    if wrong:
        raise TypeError(f"render_video takes Clips, got {', '.join(wrong)}: make one per rollout with "
                        "Clip.from_trajectory(trajectory_or_evaluation, index)")
    if columns is not None:
        check_int("", "columns", columns)
    path = check_output_path(path, config)
    horizon = min(c.horizon for c in clips)
    config.check_horizon(horizon)
    n_frames = config.n_frames(horizon)
    backend = select_gl_backend(announce)
    t_start = time.perf_counter()
    qm = (mujoco_config if mujoco_config is not None else MujocoConfig()).build(
        uav if uav is not None else UAVConfig(), task=task, visuals=True)
    timings: dict[str, float] = {}
    bar = None
    if progress:
        from ..progress import progress_bar

        bar = progress_bar(total=n_frames, desc="render", unit="frame", leave=False)
    try:
        with ReplayRenderer(qm, task, config, backend) as renderer:
            frames = render_frames(renderer, clips, n_frames, columns=columns, timings=timings)
            out, n, shape = write_video(frames, path, config.fps, progress=bar, timings=timings)
            timings["render"] = renderer.seconds
    finally:
        if bar is not None:
            bar.close()
    timings["total"] = time.perf_counter() - t_start
    return VideoReport(path=out, frames=n, width=int(shape[1]), height=int(shape[0]), fps=config.fps,
                       backend=backend.name, seconds=timings)


def _trajectory_of(value: Any) -> Any:
    """An Evaluation's trajectory, or the Trajectory itself."""
    return getattr(value, "trajectory", value)


def render_mosaic(
    evaluations_by_case: Mapping[str, Any],
    task: TaskConfig,
    path: "str | os.PathLike[str]",
    *,
    rollout: int = 0,
    captions: Optional[Mapping[str, str]] = None,
    config: Optional[VideoConfig] = None,
    uav: Any = None,
    mujoco_config: Any = None,
    progress: bool = False,
    announce: Optional[Callable[[str], None]] = print,
) -> VideoReport:
    """The paper's four cases side by side, 2 x 2 in Fig. 1's order, each panel captioned (``reproduce --video``).

    Args:
      evaluations_by_case: case name (:data:`MOSAIC_CASES`) -> the case's
        :class:`~drsil_mj.evaluation.monte_carlo.Evaluation` (or its Trajectory); rollout
        ``rollout`` of each is replayed, i.e. the same rollouts its metrics come from.
      task: the evaluations' task.
      path: ``.mp4`` or ``.gif``.
      rollout: which rollout of each evaluation (the same index in all four: paired initial conditions).
      captions: case -> caption (default: the paper's panel titles, :data:`PANEL_TITLES`).
      config, uav, mujoco_config, progress, announce: as in :func:`render_video`. The default
        config is 320 x 240 panels, so the mosaic is 642 x 2 (240 + caption) + 2 pixels.
    """
    missing = [c for c in MOSAIC_CASES if c not in evaluations_by_case]
    unknown = sorted(set(evaluations_by_case) - set(MOSAIC_CASES))
    if missing or unknown:
        raise ConfigError(f"the mosaic needs exactly the four cases {', '.join(MOSAIC_CASES)}"
                          + (f"; missing {', '.join(missing)}" if missing else "")
                          + (f"; unknown {', '.join(unknown)}" if unknown else ""))
    titles = dict(PANEL_TITLES if captions is None else captions)
    clips = [Clip.from_trajectory(_trajectory_of(evaluations_by_case[c]), rollout, caption=titles.get(c, c))
             for c in MOSAIC_CASES]
    config = config if config is not None else VideoConfig(width=320, height=240)
    return render_video(clips, path, task=task, config=config, uav=uav, mujoco_config=mujoco_config, columns=2,
                        progress=progress, announce=announce)
