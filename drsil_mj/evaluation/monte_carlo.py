"""Seeded Monte Carlo evaluation of a planner on a plant (DESIGN.md, "Metrics").

N rollouts from the evaluation initial conditions (angles in the left quarter of
the circle), with or without the true system's uncertainty and L1-DRAC, and the
expert's nominal deterministic rollout from the same initial conditions as the
reference of the imitation gap. Rollout i's initial condition and epistemic
realization depend only on (seed, i), so two evaluations with the same seed, on
either plant, are paired rollout by rollout in those; the Brownian increments are
drawn per batch, from (seed, N), so they pair only evaluations of the same N
(rollout 0 of a batch of 4 and of 6 see different noise).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..config import ConfigError, check_int
from ..control.augmentation import resolve
from ..initial_conditions import EVAL_LAW, InitialConditionConfig, sample_initial_conditions
from ..io import atomic_path, write_json
from ..model import UAVModel
from ..planner.expert import ExpertPlanner
from ..plant.uncertainty import UncertaintyConfig
from ..rollout import Trajectory, rollout
from ..task import TaskConfig
from .metrics import PerRollout, per_rollout, summarize

__all__ = ["Evaluation", "evaluate", "expert_reference"]


@dataclasses.dataclass
class Evaluation:
    """Metrics, per-rollout statistics and the trajectories of one evaluation."""

    metrics: dict[str, Any]
    stats: PerRollout
    trajectory: Trajectory
    expert: Trajectory

    def save(self, directory: "str | os.PathLike[str]") -> Path:
        """metrics.json and trajectories.npz, enough to redraw every figure and video (each written atomically,
        metrics.json removed first and written last, so that the two are always one evaluation's).

        trajectories.npz: ``t`` (K+1,) physics times and ``positions`` (N, K+1, 3) at every physics
        step; ``x`` (N, C+1, 12) full states and ``expert_x`` (N, C+1, 12) at the control steps; ``s``,
        ``a`` planner inputs and outputs; ``u_l1`` (N, C, 4), ``predictor_error`` (N, C, 12) and
        ``augmentation`` (its name) if L1-DRAC or another augmentation ran; ``diverged``,
        ``diverged_step``; and the per-rollout statistics ``stat_<name>``. Stored uncompressed:
        zlib shrank these floating-point arrays by about 6% and took about 1 s per evaluation
        (most of a linear evaluation's wall time).
        """
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        # metrics.json goes first and comes last: an interrupted save never pairs new trajectories with old metrics
        (out / "metrics.json").unlink(missing_ok=True)
        tr = self.trajectory
        arrays = dict(plant=np.array(tr.plant), t=tr.t, positions=np.ascontiguousarray(tr.positions),
                      x=np.ascontiguousarray(tr.control_states), expert_x=np.ascontiguousarray(
                          self.expert.control_states), t_planner=tr.t_planner, s=np.ascontiguousarray(tr.s),
                      a=np.ascontiguousarray(tr.a), diverged=tr.diverged, diverged_step=tr.diverged_step,
                      steps_per_planner=np.array(tr.steps_per_planner), substeps=np.array(tr.substeps))
        if tr.u_l1 is not None:
            arrays["u_l1"] = np.ascontiguousarray(tr.u_l1)
        if tr.predictor_error is not None:
            arrays["predictor_error"] = np.ascontiguousarray(tr.predictor_error)
        if tr.augmentation is not None:
            arrays["augmentation"] = np.array(tr.augmentation)
        for f in dataclasses.fields(self.stats):
            arrays[f"stat_{f.name}"] = getattr(self.stats, f.name)
        with atomic_path(out / "trajectories.npz", suffix=".npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
        write_json(out / "metrics.json", self.metrics)
        return out

    @classmethod
    def load(cls, directory: "str | os.PathLike[str]") -> "Evaluation":
        """Read what :meth:`save` wrote. The trajectories come back at the control steps (x every dt), and a
        diverged rollout's ``diverged_step`` becomes the first control step of its NaN record. The expert's
        planner states and actions are not saved: they come back NaN."""
        d = Path(directory)
        metrics = json.loads((d / "metrics.json").read_text())
        with np.load(d / "trajectories.npz", allow_pickle=False) as f:
            z = {k: f[k] for k in f.files}
        sub = int(z["substeps"])
        t_ctrl = z["t"][::sub]

        def traj(x: np.ndarray, u_l1: Optional[np.ndarray], s: np.ndarray, a: np.ndarray, diverged: np.ndarray,
                 step: np.ndarray, **augmentation: Any) -> Trajectory:
            """``step``: the first control step of the NaN record (the loaded grid's physics step), -1 if none."""
            return Trajectory(plant=str(z["plant"]), t=t_ctrl, x=x, t_planner=z["t_planner"], s=s, a=a,
                              steps_per_planner=int(z["steps_per_planner"]), substeps=1, diverged=diverged,
                              diverged_step=step, u_l1=u_l1, **augmentation)

        stats = PerRollout(**{f.name: z[f"stat_{f.name}"] for f in dataclasses.fields(PerRollout)})
        step = z["diverged_step"]  # a physics step: its control step rounds up (the last one before is finite)
        policy = traj(z["x"], z.get("u_l1"), z["s"], z["a"], z["diverged"], np.where(step < 0, -1, -(-step // sub)),
                      predictor_error=z.get("predictor_error"),
                      augmentation=str(z["augmentation"]) if "augmentation" in z else None)
        ex = z["expert_x"]
        bad = ~np.isfinite(ex).all(-1)
        expert = traj(ex, None, np.full_like(z["s"], np.nan), np.full_like(z["a"], np.nan), bad.any(1),
                      np.where(bad.any(1), bad.argmax(1), -1))
        return cls(metrics=metrics, stats=stats, trajectory=policy, expert=expert)


def expert_reference(model: UAVModel, task: TaskConfig, x0: np.ndarray, d0: np.ndarray,
                     expert: Optional[ExpertPlanner] = None) -> Trajectory:
    """The expert on the nominal deterministic linear model (eq. 2) from the same initial conditions."""
    expert = expert if expert is not None else ExpertPlanner(task, planner_period=model.timing.planner_period)
    return rollout(model, expert, x0, d0, plant="linear", uncertainty=None)


def evaluate(
    planner: Any,
    *,
    model: UAVModel,
    task: TaskConfig,
    plant: Any = "linear",
    uncertainty: Optional[UncertaintyConfig] = None,
    l1: Any = None,
    augmentation: Any = None,
    n: int = 100,
    seed: int = 0,
    law: InitialConditionConfig = EVAL_LAW,
    n_bootstrap: int = 1000,
    expert: Optional[ExpertPlanner] = None,
    plant_options: Optional[dict[str, Any]] = None,
    progress: bool = False,
) -> Evaluation:
    """Run ``planner`` for N seeded rollouts and compute every metric.

    ``n_bootstrap`` (an integer >= 0) sizes the metrics' bootstrap intervals (0: [value, value]);
    ``expert`` is the imitation gaps' reference planner (default: the expert of the default
    ``ExpertConfig``; pass yours where its gains differ, built with the model's ``planner_period``:
    another one is refused). ``plant`` is a plant name (``register_plant``) or a Plant instance
    built for the ``n`` rollouts, as in :func:`~drsil_mj.rollout.rollout`; so is ``augmentation``, your own
    controller's factory in L1-DRAC's place (:mod:`drsil_mj.control.augmentation`; not with ``l1``).
    """
    if not isinstance(model, UAVModel):
        raise TypeError(f"evaluate's model must be a UAVModel (e.g. UAVModel()), got {type(model).__name__}")
    if not isinstance(task, TaskConfig):
        raise TypeError(f"evaluate's task must be a TaskConfig (e.g. TaskConfig()), got {type(task).__name__}")
    check_int("evaluate", "n", n)
    check_int("evaluate", "n_bootstrap", n_bootstrap, minimum=0)  # before the rollouts
    period = getattr(expert, "planner_period", None)  # an ExpertPlanner's; another reference planner has none
    if period is not None and abs(period - model.timing.planner_period) > 1e-12:
        raise ConfigError(f"the expert's planner_period = {period:g} s differs from the model's "
                          f"timing.planner_period = {model.timing.planner_period:g} s: its reference would rotate "
                          "at the wrong rate; build it with ExpertPlanner(task, config, "
                          "planner_period=model.timing.planner_period)")
    resolve(l1, augmentation)  # a wrong l1 / augmentation before the expert's reference runs
    x0, d0 = sample_initial_conditions(law, task, n, seed, "evaluate")
    ref = expert_reference(model, task, x0, d0, expert)
    traj = rollout(model, planner, x0, d0, plant=plant, uncertainty=uncertainty, l1=l1, augmentation=augmentation,
                   seed=seed, purpose="evaluate", plant_options=plant_options, progress=progress)
    stats = per_rollout(traj, ref, task)
    metrics = summarize(stats, seed, n_bootstrap)
    return Evaluation(metrics=metrics, stats=stats, trajectory=traj, expert=ref)
