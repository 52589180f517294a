"""Figures: the paper's Fig. 1, linear vs rigid body, time plots, and the benchmark sweeps.

Every figure is drawn headless (matplotlib's Agg backend) and written atomically.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..evaluation.cases import PANEL_TITLES  # noqa: E402
from ..evaluation.metrics import METRIC_KEYS  # noqa: E402
from ..io import atomic_path  # noqa: E402
from ..task import TaskConfig  # noqa: E402

__all__ = ["PANEL_TITLES", "paper_figure", "plant_comparison_figure", "time_figure", "sweep_figure", "seeds_figure",
           "tradeoff_figure", "save"]

_COLORS = {"linear": "tab:blue", "mujoco": "tab:orange"}


def _v(metric: Mapping[str, Any]) -> float:
    """A metric's value, NaN where it is null (no rollout had data for it)."""
    v = metric["value"]
    return float("nan") if v is None else float(v)


def _diverged(row: Mapping[str, Any]) -> float:
    """A row's diverged rate (0 where the row does not report it; NaN where it is null)."""
    return _v(row["metrics"].get("diverged_rate", {"value": 0.0}))


def _with_divergence(metrics: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """``metrics``, with a ``diverged_rate`` panel added where any row's rollouts diverged (unless asked for
    already): the safety metrics count a diverged rollout only over its finite record and the gap and tracking
    metrics leave it out, so without that panel a diverging case would look benign."""
    if "diverged_rate" not in metrics and any(_diverged(r) > 0 for r in rows):
        return [*metrics, "diverged_rate"]
    return list(metrics)


def save(fig: plt.Figure, path: "str | os.PathLike[str]", dpi: int = 130) -> Path:
    """Write a figure atomically (format from the suffix) and close it."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    return path


def _unsafe_grid(task: TaskConfig, xlim: tuple[float, float], ylim: tuple[float, float]) -> tuple[np.ndarray, ...]:
    """(X, Y, depth): the violation depth on a 400 x 400 grid over the window ``xlim`` x ``ylim``."""
    X, Y = np.meshgrid(np.linspace(*xlim, 400), np.linspace(*ylim, 400))
    return X, Y, task.violation_depth(np.stack([X, Y], -1))


def _unsafe_region(ax: plt.Axes, X: np.ndarray, Y: np.ndarray, depth: np.ndarray) -> None:
    """Shade {c_j^T p > b_j for some j} (depth > 0) and draw its boundary, from :func:`_unsafe_grid`."""
    ax.contourf(X, Y, depth > 0, levels=[0.5, 1.5], colors=["tab:red"], alpha=0.18)
    ax.contour(X, Y, depth, levels=[0.0], colors=["tab:red"], linewidths=0.8)


def _circle(ax: plt.Axes, task: TaskConfig) -> None:
    a = np.linspace(0, 2 * np.pi, 300)
    ax.plot(task.center[0] + task.radius * np.cos(a), task.center[1] + task.radius * np.sin(a),
            color="0.35", lw=0.8, ls=":", zorder=1)


def paper_figure(evaluations: Mapping[str, Any], task: TaskConfig, title: str = "",
                 max_rollouts: int = 100) -> plt.Figure:
    """Fig. 1: a 2 x 2 grid of x-y trajectories, one panel per case.

    Rollouts are thin lines, the expert (nominal, from the same initial conditions) dashed, the
    unsafe region shaded and the reference circle dotted; each panel shows the square of half-width
    1.45 R about the circle's centre. ``evaluations`` maps a case name of :data:`PANEL_TITLES` to an
    :class:`~drsil_mj.evaluation.monte_carlo.Evaluation`.
    """
    fig, axes = plt.subplots(2, 2, figsize=(10, 10), sharex=True, sharey=True)
    lim = task.radius * 1.45
    xlim, ylim = ((c - lim, c + lim) for c in task.center)
    grid = _unsafe_grid(task, xlim, ylim)  # the same in every panel
    for ax, (case, caption) in zip(axes.ravel(), PANEL_TITLES.items()):
        _unsafe_region(ax, *grid)
        _circle(ax, task)
        ev = evaluations.get(case)
        if ev is not None:
            tr = ev.trajectory
            pos = tr.control_states[:max_rollouts, :, :2]
            for p in pos:
                ax.plot(p[:, 0], p[:, 1], lw=0.5, alpha=0.45, color="tab:blue")
            exp = ev.expert.control_states[:max_rollouts, :, :2]
            for p in exp[: min(10, len(exp))]:
                ax.plot(p[:, 0], p[:, 1], lw=1.0, ls="--", color="k", alpha=0.8)
            m = ev.metrics
            gap = m["imitation_gap_mean"]["value"]
            ax.text(0.02, 0.02, f"violation rate {m['violation_rate']['value']:.2f}\n"
                    + (f"imitation gap {gap * 100:.1f} cm" if gap is not None else "imitation gap n/a")
                    + (f"\ndiverged {m['n_diverged']}/{m['n_rollouts']}" if m.get("n_diverged") else ""),
                    transform=ax.transAxes, fontsize=9, va="bottom",
                    bbox=dict(facecolor="white", alpha=0.7, edgecolor="none"))
        else:
            ax.text(0.5, 0.5, "not run", ha="center", transform=ax.transAxes)
        ax.set_title(caption, fontsize=11)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_aspect("equal")
        ax.grid(alpha=0.2)
    for ax in axes[1]:
        ax.set_xlabel("x (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("y (m)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def _bar_positions(n_cases: int, j: int, n_series: int, width: float) -> np.ndarray:
    """x of series j's bars when n_series bars of ``width`` stand side by side at each case 0..n_cases-1."""
    return np.arange(n_cases) + (j - (n_series - 1) / 2) * width


def _label_case_axis(ax: plt.Axes, cases: Sequence[str], title: str) -> None:
    """One tick per case (its name broken at underscores), the metric as title, a light y grid."""
    ax.set_xticks(np.arange(len(cases)))
    ax.set_xticklabels([c.replace("_", "\n") for c in cases], fontsize=8)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)


def plant_comparison_figure(cases: Sequence[Mapping[str, Any]],
                            metrics: Sequence[str] = ("imitation_gap_mean", "violation_rate", "max_violation",
                                                      "tracking_rmse")) -> plt.Figure:
    """Per case, the two plants' metrics side by side with their 95 % intervals.

    ``cases``: summary.json's list of {"plant", "case", "metrics"}. Where any rollout diverged, a
    ``diverged_rate`` panel is added (unless asked for already), as in :func:`sweep_figure`.
    """
    metrics = _with_divergence(metrics, cases)
    names = list(dict.fromkeys(c["case"] for c in cases))
    plants = list(dict.fromkeys(c["plant"] for c in cases))
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 4.2))
    width = 0.8 / max(len(plants), 1)
    for ax, key in zip(np.atleast_1d(axes), metrics):
        for j, plant in enumerate(plants):
            vals, lo, hi = [], [], []
            for name in names:
                m = next((c["metrics"] for c in cases if c["case"] == name and c["plant"] == plant), None)
                v = m[key] if m and m[key]["value"] is not None else {"value": np.nan, "ci95": [np.nan, np.nan]}
                vals.append(v["value"])
                lo.append(v["value"] - v["ci95"][0])
                hi.append(v["ci95"][1] - v["value"])
            x = _bar_positions(len(names), j, len(plants), width)
            ax.bar(x, vals, width, yerr=[lo, hi], capsize=3, label=plant, color=_COLORS.get(plant))
        _label_case_axis(ax, names, key)
    np.atleast_1d(axes)[0].legend()
    fig.suptitle("Linear model vs rigid body (95 % bootstrap intervals)")
    fig.tight_layout()
    return fig


def representative_rollout(ev: Any) -> int:
    """The rollout whose imitation gap is the median of its evaluation."""
    gap = np.nan_to_num(ev.stats.imitation_gap, nan=np.inf)
    return int(np.argsort(gap)[len(gap) // 2])


def time_figure(evaluations: Mapping[str, Any], task: TaskConfig, title: str = "") -> plt.Figure:
    """Distance to the nearest constraint and U_L1 over time for one representative rollout.

    The same rollout index in every case (the initial conditions and disturbances are paired by
    seed): the median-imitation-gap rollout of the first uncertain case present.
    """
    fig, (ax_d, ax_u) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    ref = next((evaluations[c] for c in ("tasil_uncertain", "tasil_l1_uncertain", "drs_tasil_l1_uncertain",
                                         "tasil_nominal") if c in evaluations), None)
    i = representative_rollout(ref) if ref is not None else 0
    for case, caption in PANEL_TITLES.items():
        ev = evaluations.get(case)
        if ev is None:
            continue
        tr = ev.trajectory
        dist = -task.violation_depth(tr.positions[i])  # > 0 inside the safe set
        line, = ax_d.plot(tr.t, dist, lw=1.0, label=caption)
        if tr.u_l1 is not None:
            t_ctrl = np.arange(tr.u_l1.shape[1]) * (tr.t[tr.substeps] - tr.t[0])
            u = tr.u_l1[i]
            ax_u.plot(t_ctrl, np.linalg.norm(u[:, :2], axis=1), lw=1.0, color=line.get_color(),
                      label=f"{caption}: |U_L1 (x, y)|")
            ax_u.plot(t_ctrl, u[:, 2], lw=0.8, ls="--", color=line.get_color(), label=f"{caption}: U_L1 z")
    ax_d.axhline(0.0, color="tab:red", lw=0.8)
    ax_d.set_ylabel("distance to nearest constraint (m)\n(< 0: unsafe)")
    ax_d.legend(fontsize=8)
    ax_d.grid(alpha=0.3)
    ax_u.set_ylabel("L1-DRAC input (m)")
    ax_u.set_xlabel("time (s)")
    ax_u.grid(alpha=0.3)
    if ax_u.lines:
        ax_u.legend(fontsize=8)
    fig.suptitle(f"{title + ': ' if title else ''}rollout {i} (median imitation gap)")
    fig.tight_layout()
    return fig


def _hashable(value: Any) -> Any:
    """A swept value as a set member: a TOML list (e.g. a swept mujoco.external_force) as a tuple."""
    return tuple(_hashable(v) for v in value) if isinstance(value, list) else value


def _over_seeds(values: Sequence[float]) -> tuple[float, float, float]:
    """(mean, min, max) of the seeds' values that exist (a null metric, e.g. where every rollout diverged, is
    left out: the diverged_rate panel shows it); NaN where none does."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return (float(v.mean()), float(v.min()), float(v.max())) if v.size else (math.nan,) * 3


def sweep_figure(rows: Sequence[Mapping[str, Any]], x_key: str, metrics: Sequence[str], group_key: str = "method",
                 x_label: Optional[str] = None, title: str = "", logx: bool = False,
                 group_keys: Sequence[str] = ()) -> plt.Figure:
    """Metric vs a swept parameter, one line per (method, other swept values, plant), spread over training seeds.

    ``rows``: one per run, with keys x_key, group_key, the ``group_keys`` (the other swept parameters),
    "plant", "seed" and "metrics". The line is the mean over seeds; the band spans the seeds' minimum and
    maximum (both over the seeds with a value). Where any rollout diverged, a ``diverged_rate`` panel
    is added (unless asked for already; :func:`_with_divergence`), so that a sweep into divergence does
    not look benign.
    """
    unknown = [m for m in metrics if m not in METRIC_KEYS]
    if unknown:
        raise ValueError(f"unknown metric(s) {unknown}; allowed: {', '.join(METRIC_KEYS)}")
    metrics = _with_divergence(metrics, rows)
    fig, axes = plt.subplots(1, len(metrics), figsize=(5 * len(metrics), 4))

    def group(r: Mapping[str, Any]) -> tuple[Any, ...]:
        return (r[group_key], *(_hashable(r.get(k)) for k in group_keys))

    groups = sorted({(group(r), r["plant"]) for r in rows}, key=str)
    # One colour per group, one line style per plant (solid: linear, dashed: the rigid body).
    colours = {g: f"C{i % 10}" for i, g in enumerate(sorted({g for g, _ in groups}, key=str))}
    for ax, key in zip(np.atleast_1d(axes), metrics):
        for g, plant in groups:
            sel = [r for r in rows if group(r) == g and r["plant"] == plant]
            xs = sorted({_hashable(r[x_key]) for r in sel})
            mean, lo, hi = zip(*(_over_seeds([_v(r["metrics"][key]) for r in sel if _hashable(r[x_key]) == x])
                                 for x in xs))
            ls = "-" if plant == "linear" else "--"
            name = ", ".join([str(g[0]), *(f"{k.split('.')[-1]}={v}" for k, v in zip(group_keys, g[1:]))])
            ax.plot(xs, mean, marker="o", ls=ls, color=colours[g], label=f"{name} ({plant})")
            ax.fill_between(xs, lo, hi, alpha=0.12, color=colours[g])
        ax.set_xlabel(x_label or x_key)
        ax.set_title(key)
        if logx:
            ax.set_xscale("log")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def seeds_figure(rows: Sequence[Mapping[str, Any]], metrics: Sequence[str], title: str = "") -> plt.Figure:
    """Per case and plant, each training seed's value (dots) and their mean (bar); a ``diverged_rate`` panel
    where any rollout diverged (:func:`_with_divergence`)."""
    metrics = _with_divergence(metrics, rows)
    cases = list(dict.fromkeys(r["case"] for r in rows))
    plants = list(dict.fromkeys(r["plant"] for r in rows))
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.6 * len(metrics), 4.2))
    width = 0.8 / max(len(plants), 1)
    for ax, key in zip(np.atleast_1d(axes), metrics):
        for j, plant in enumerate(plants):
            x0 = _bar_positions(len(cases), j, len(plants), width)
            for i, case in enumerate(cases):
                vals = [_v(r["metrics"][key]) for r in rows if r["case"] == case and r["plant"] == plant]
                if not vals:
                    continue
                ax.bar(x0[i], np.mean(vals), width, color=_COLORS.get(plant), alpha=0.5,
                       label=plant if i == 0 else None)
                ax.plot(np.full(len(vals), x0[i]), vals, "k.", ms=5)
        _label_case_axis(ax, cases, key)
    np.atleast_1d(axes)[0].legend()
    fig.suptitle(f"{title + ': ' if title else ''}mean over training seeds (bars), each seed (dots)")
    fig.tight_layout()
    return fig


def tradeoff_figure(rows: Sequence[Mapping[str, Any]], metric_x: str, metric_y: str, group_keys: Sequence[str],
                    label_key: str, title: str = "") -> plt.Figure:
    """The safety/performance trade-off: metric_y vs metric_x, one line per case, group and plant.

    Points along a line follow ``label_key`` (e.g. rho), lines differ in ``group_keys`` (e.g. lambda) and
    case (method and condition); each point is the mean over training seeds, with the seeds' range as
    error bars (both over the seeds with a value). A point whose rollouts diverged says so in its label
    (the mean diverged rate over its seeds): its safety metrics count those rollouts only over their finite
    record, so it would otherwise look safer than it is. A point with no value to draw (e.g. an imitation gap
    where every rollout diverged) is named in a note in the corner instead of vanishing.
    """
    fig, ax = plt.subplots(figsize=(6.5, 5))
    missing = []
    groups = sorted({(tuple(_hashable(r.get(k)) for k in group_keys), r["plant"], r["case"]) for r in rows}, key=str)
    for g, plant, case in groups:
        sel = [r for r in rows if tuple(_hashable(r.get(k)) for k in group_keys) == g and r["plant"] == plant
               and r["case"] == case]
        labels = sorted({r[label_key] for r in sel})
        xs, ys, xe, ye, div = [], [], [], [], []
        for lab in labels:
            div.append(_over_seeds([_diverged(r) for r in sel if r[label_key] == lab])[0])
            mx, lx, hx = _over_seeds([_v(r["metrics"][metric_x]) for r in sel if r[label_key] == lab])
            my, ly, hy = _over_seeds([_v(r["metrics"][metric_y]) for r in sel if r[label_key] == lab])
            xs.append(mx)
            ys.append(my)
            xe.append([mx - lx, hx - mx])
            ye.append([my - ly, hy - my])
        name = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in zip(group_keys, g))
        series = " ".join(part for part in (case, name, f"({plant})") if part)  # no group keys: no empty gap
        line = ax.errorbar(xs, ys, xerr=np.array(xe).T, yerr=np.array(ye).T, marker="o",
                           ls="-" if plant == "linear" else "--", capsize=2,
                           label=series)
        for x, y, lab, dv in zip(xs, ys, labels, div):
            text = f"{label_key.split('.')[-1]}={lab:g}" + (f", diverged {dv:.0%}" if dv > 0 else "")
            if np.isfinite(x) and np.isfinite(y):
                ax.annotate(text, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points",
                            color=line.lines[0].get_color())
            else:
                missing.append(f"{series}: {text}")
    if missing:
        ax.text(0.01, 0.01, "not drawn (no value of a metric):\n" + "\n".join(missing), transform=ax.transAxes,
                fontsize=7, va="bottom", color="tab:red")
    ax.set_xlabel(metric_x)
    ax.set_ylabel(metric_y)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig
