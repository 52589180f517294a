"""The metrics of every evaluation (DESIGN.md, "Metrics"), with 95% bootstrap intervals.

| key                       | per rollout i                                   | over rollouts         |
|---------------------------|-------------------------------------------------|-----------------------|
| imitation_gap_mean / _p95 | g_i = max_k ||p_k - p_k^expert|| (control steps) | mean / 95th percentile|
| violation_rate            | v_i = 1 if outside the safe set at any physics step | mean              |
| violation_time_fraction   | f_i = fraction of the physics steps after t = 0 outside | mean          |
| max_violation             | m_i = largest depth outside the safe set (m)    | max                   |
| tracking_rmse             | e_i = mean of (||p_xy - c|| - R)^2 after 2 s     | sqrt(mean)            |
| diverged_rate             | 1 if flagged diverged                           | mean                  |
| tracking_rmse_far         | e_i over positions >= ``far`` from the unsafe set | sqrt(mean)          |
| imitation_gap_far_mean    | g_i over expert positions >= ``far`` from it      | mean                |

The last two are this project's additions (not in DESIGN.md's table): the paper
claims that DRS-TaSIL "closely follows the expert along the bottom-left portion
while intentionally deviating near unsafe regions". With ``far`` = R = 0.8 m the
region at least that far from the unsafe set x > 0.8 or y > 0.8 is exactly the
bottom-left quadrant x < 0, y < 0. ``tracking_rmse_far`` measures how closely the
*path* follows the circle there; ``imitation_gap_far_mean`` compares positions at
equal times there, so it also carries any lag in phase accumulated elsewhere.

v_i and m_i include t = 0 (a rollout that starts outside the safe set has violated it); f_i is a fraction of
the time flown, the K steps after t = 0, each standing for the interval dt that ends at it.

The depth outside the safe set is that of the most violated constraint, max_j (c_j^T p - d_j) / ||c_j||
(:meth:`~drsil_mj.task.TaskConfig.violation_depth`): past one edge it is the distance to the safe set;
in the corner beyond both edges (x > 0.8 and y > 0.8) the Euclidean distance is up to sqrt(2) times larger.

The imitation gap compares positions at the control steps (every dt), where the
expert's nominal deterministic rollout from the same initial condition is
defined on either plant. Diverged rollouts are never dropped: ``diverged_rate``
and ``n_diverged`` count them, and the safety metrics include them over their
finite record (they may well have left the safe set before diverging). The
imitation gap and the tracking error, whose value over a cut-short record would
flatter the policy, are taken over the rollouts that did not diverge (null when
none did). Intervals are percentile
bootstraps over rollouts from a Generator derived from the evaluation's seed. A
rate that every rollout shares (0 or 1) gets the interval [0, 0] or [1, 1]: no
resample can differ, so it does not measure the sampling error then (for 0 of N
the exact 95 % upper bound is 1 - 0.05^(1/N), about 3/N; README, Results).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import numpy as np

from ..config import check_int
from ..rollout import Trajectory
from ..seeding import KEYS, generator
from ..task import TaskConfig

__all__ = ["METRIC_KEYS", "PerRollout", "per_rollout", "summarize", "evaluate_metrics"]

METRIC_KEYS = (
    "imitation_gap_mean", "imitation_gap_p95", "violation_rate", "violation_time_fraction",
    "max_violation", "tracking_rmse", "diverged_rate", "tracking_rmse_far", "imitation_gap_far_mean",
)
#: Distance from the unsafe set (m) beyond which a position is "away from the unsafe corner".
FAR_DEFAULT = 0.8


@dataclasses.dataclass(frozen=True)
class PerRollout:
    """Per-rollout statistics behind the metrics (arrays of length N)."""

    imitation_gap: np.ndarray
    violated: np.ndarray
    violation_time_fraction: np.ndarray
    max_violation: np.ndarray
    tracking_mse: np.ndarray
    diverged: np.ndarray
    tracking_mse_far: np.ndarray
    imitation_gap_far: np.ndarray

    def take(self, idx: Any) -> "PerRollout":
        return PerRollout(**{f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self)})


def per_rollout(traj: Trajectory, expert: Trajectory, task: TaskConfig, tracking_after: float = 2.0,
                far: float = FAR_DEFAULT) -> PerRollout:
    """Per-rollout statistics of ``traj`` against the expert's nominal rollout ``expert``."""
    if expert.n != traj.n:
        raise ValueError(f"the expert reference has {expert.n} rollouts, the evaluation {traj.n}")
    p_ctrl = traj.control_states[..., 0:3]
    p_exp = expert.control_states[..., 0:3]
    if p_ctrl.shape != p_exp.shape:
        raise ValueError(f"expert reference on a different time grid: {p_exp.shape} vs {p_ctrl.shape}")
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        # A rollout that diverged early may have no finite value in a window: its statistic is NaN,
        # and the summaries below skip it for that metric (diverged_rate still counts it).
        warnings.simplefilter("ignore", RuntimeWarning)
        gap = np.nanmax(np.linalg.norm(p_ctrl - p_exp, axis=-1)[:, 1:], axis=1)
        pos = traj.positions
        finite = np.isfinite(pos).all(-1)
        depth = np.where(finite, task.violation_depth(np.nan_to_num(pos)), -np.inf)
        outside = depth > 0
        violated = outside.any(1)
        frac = outside[:, 1:].sum(1) / np.maximum(finite[:, 1:].sum(1), 1)
        max_v = np.maximum(depth.max(1), 0.0)
        late = traj.t > tracking_after
        err = task.radial_error(pos[:, late])
        mse = np.nanmean(err**2, axis=1)
        away = -depth[:, late] >= far  # positions at least `far` inside the safe set
        mse_far = np.nanmean(np.where(away, err**2, np.nan), axis=1)
        exp_away = -task.violation_depth(p_exp[:, 1:]) >= far
        gap_far = np.nanmax(np.where(exp_away, np.linalg.norm(p_ctrl - p_exp, axis=-1)[:, 1:], np.nan), axis=1)
    gap, gap_far = (np.where(traj.diverged, np.nan, v) for v in (gap, gap_far))
    mse, mse_far = (np.where(traj.diverged, np.nan, v) for v in (mse, mse_far))
    return PerRollout(imitation_gap=gap, violated=violated.astype(float), violation_time_fraction=frac,
                      max_violation=max_v, tracking_mse=mse, diverged=traj.diverged.astype(float),
                      tracking_mse_far=mse_far, imitation_gap_far=gap_far)


_STATISTICS = {
    "imitation_gap_mean": ("imitation_gap", np.mean),
    "imitation_gap_p95": ("imitation_gap", lambda v: np.percentile(v, 95)),
    "violation_rate": ("violated", np.mean),
    "violation_time_fraction": ("violation_time_fraction", np.mean),
    "max_violation": ("max_violation", np.max),
    "tracking_rmse": ("tracking_mse", lambda v: float(np.sqrt(np.mean(v)))),
    "diverged_rate": ("diverged", np.mean),
    "tracking_rmse_far": ("tracking_mse_far", lambda v: float(np.sqrt(np.mean(v)))),
    "imitation_gap_far_mean": ("imitation_gap_far", np.mean),
}


def summarize(stats: PerRollout, seed: int, n_bootstrap: int = 1000) -> dict[str, Any]:
    """Every metric as {"value", "ci95": [low, high]}, plus n_rollouts, n_diverged, seed.

    A metric no rollout has finite data for (all diverged before its window) is null. The interval is the
    percentile bootstrap over ``n_bootstrap`` resamples of the rollouts (an integer >= 0); with 0, or where
    no resample holds a rollout with data, it is the degenerate [value, value].
    """
    n_bootstrap = check_int("summarize", "n_bootstrap", n_bootstrap, minimum=0)
    n = len(stats.diverged)
    rng = generator(seed, "evaluate", KEYS["metrics_bootstrap"])
    idx = rng.integers(0, n, size=(n_bootstrap, n))
    out: dict[str, Any] = {}
    for key, (field, fn) in _STATISTICS.items():
        v = np.asarray(getattr(stats, field), dtype=float)
        finite = np.isfinite(v)
        if not finite.any():
            out[key] = {"value": None, "ci95": [None, None]}  # JSON null: no rollout has data here
            continue
        value = float(fn(v[finite]))
        boot = [fn(v[i][finite[i]]) for i in idx if finite[i].any()] or [value]
        lo, hi = np.percentile(np.array(boot), [2.5, 97.5])
        out[key] = {"value": value, "ci95": [float(lo), float(hi)]}
    out["n_rollouts"] = int(n)
    out["n_diverged"] = int(stats.diverged.sum())
    out["seed"] = int(seed)
    return out


def evaluate_metrics(traj: Trajectory, expert: Trajectory, task: TaskConfig, seed: int,
                     n_bootstrap: int = 1000, tracking_after: float = 2.0) -> dict[str, Any]:
    """per_rollout + summarize."""
    return summarize(per_rollout(traj, expert, task, tracking_after), seed, n_bootstrap)
