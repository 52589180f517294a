"""``drsil-mj reproduce``: the paper's Section IV on the linear model and on the rigid body.

Stages (each resumable and written atomically, see :mod:`drsil_mj.stages`):

1. ``demos``        10 x 150 expert demonstrations on the nominal model (Section II-A);
2. ``train-tasil``  TaSIL, p = 1 (eq. 3);
3. ``calibrate``    rho, the L1-DRAC bound, by Monte Carlo under the TaSIL policy
                    (:mod:`drsil_mj.evaluation.l1_bound`); rho_a (Proposition 1) is
                    estimated by the training of stage 4; rho_L = rho + rho_a;
4. ``train-drs``    distributionally robust and safe TaSIL with that rho_L (eq. 15);
5. ``evaluate``     the four cases of Fig. 1 on each plant, N seeded rollouts each;
6. report           summary.json (validated), summary.csv, the Markdown table, Fig. 1 per
                    plant, the linear-vs-rigid-body figure, the time plots, provenance.json
                    (the exact command and package versions), timings.json; and, with
                    ``video``, the 2 x 2 mosaic video.

The report is assembled in a temporary directory and moved onto ``--out`` in one rename, so
an interrupted run never leaves a half-written results directory; the stage cache (default
``<out>/../.cache/<out name>``) lets the next run resume. The same seed on the same machine
gives an identical summary.json (nothing time-dependent goes into it).
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any, Callable, Optional

from .config import Config, ConfigError, check_bool, check_choice, check_int, check_sequence
from .evaluation.cases import PAPER_CASES, PLANTS
from .evaluation.l1_bound import RhoConfig
from .evaluation.summary import markdown_table, summary_csv, validate_summary
from .io import write_json, write_text
from .stages import StageCache, provenance, write_directory

__all__ = ["ReproduceConfig", "reproduce"]


@dataclasses.dataclass(frozen=True)
class ReproduceConfig(Config):
    """What ``reproduce`` runs (the other layers' settings come from their own sections)."""

    n: int = 100
    """Evaluation rollouts per case and plant (>= 1)."""
    plants: tuple[str, ...] = PLANTS
    """Plants to evaluate on: "linear" and/or "mujoco"."""
    calibrate: bool = True
    """Estimate rho from the L1-DRAC Monte Carlo (stage 3); false uses train.rho as given."""
    rho: RhoConfig = RhoConfig(n_samples=100, n_initial=4, every=2, n_bootstrap=50)
    """Sizes of the rho Monte Carlo (smaller than RhoConfig's defaults, to keep reproduce fast)."""
    n_bootstrap: int = 1000
    """Bootstrap resamples of every metric's 95 % interval (>= 0)."""
    video: bool = False
    """Also render the 2 x 2 mosaic video of the four cases on the rigid body."""

    def __post_init__(self) -> None:
        o = type(self).__name__
        check_int(o, "n", self.n)
        if not check_sequence(o, "plants", self.plants, f"of plants ({', '.join(PLANTS)})"):
            raise ConfigError(f"{o}.plants must name at least one plant of {', '.join(PLANTS)}")
        for i, p in enumerate(self.plants):
            check_choice(o, f"plants[{i}]", p, PLANTS)
        if len(set(self.plants)) != len(self.plants):
            raise ConfigError(f"{o}.plants names a plant more than once: {list(self.plants)}")
        object.__setattr__(self, "plants", tuple(self.plants))
        check_bool(o, "calibrate", self.calibrate)
        if not isinstance(self.rho, RhoConfig):
            raise ConfigError(f"{o}.rho must be a RhoConfig")
        check_int(o, "n_bootstrap", self.n_bootstrap, minimum=0)
        check_bool(o, "video", self.video)
        if self.video and "mujoco" not in self.plants:
            raise ConfigError(f"{o}.video renders the rigid-body rollouts, so plants must include 'mujoco'; "
                              f"got {list(self.plants)}")


def reproduce(
    settings: dict[str, Config],
    *,
    out: "str | os.PathLike[str]" = "results/paper",
    seed: int = 0,
    cache: "str | os.PathLike[str] | None" = None,
    command: Optional[str] = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run every stage; write the report to ``out``; return summary.json's content."""
    from .learning.checkpoint import load_run_config
    from .learning.train import check_rho_coordinates
    from .pipeline import Experiment

    cfg: ReproduceConfig = settings["reproduce"]  # type: ignore[assignment]
    base_train = settings["train"]
    if cfg.calibrate:  # stage 4 adds the calibrated rho to train's rho_a: refused before any work if they differ
        check_rho_coordinates("reproduce.rho.coordinates", cfg.rho.coordinates, base_train.rho_a_components)
    if "mujoco" in cfg.plants:  # fail early if MuJoCo is missing or too old for the backend
        from .plant.mujoco import check_backend

        check_backend(settings["mujoco"])
    out, stages = StageCache.for_results(out, cache, "reproduce", log)
    with stages.locked():  # one run at a time on this cache (and --out)
        exp = Experiment(settings, stages, log=log)
        t_start = time.perf_counter()

        # 1. demonstrations; 2. TaSIL
        demos = exp.demos(seed)
        tasil_cfg = base_train.replace(method="tasil")
        tasil, d_tasil = exp.train(tasil_cfg, demos, seed, name="train-tasil")

        # 3. rho by Monte Carlo under the TaSIL policy (L1-DRAC on the true system vs the nominal one)
        calibration: dict[str, Any] = {"rho": base_train.rho, "source": "train.rho (calibration off)"}
        if cfg.calibrate:
            calibration = exp.calibrate(tasil, d_tasil, demos, seed, rho_config=cfg.rho)

        # 4. distributionally robust and safe TaSIL with rho_L = rho + rho_a
        drs_cfg = base_train.replace(method="drs-tasil", rho=float(calibration["rho"]))
        drs, d_drs = exp.train(drs_cfg, demos, seed, name="train-drs")
        drs_run = load_run_config(d_drs)
        policies = {"tasil": (tasil, d_tasil), "drs-tasil": (drs, d_drs)}

        # 5. the four cases on each plant
        evaluations: dict[str, dict[str, Any]] = {}
        rows = []
        for plant in cfg.plants:
            for case in PAPER_CASES:
                ev = exp.evaluate(*policies[case.method], case, plant=plant, n=cfg.n, seed=seed,
                                  n_bootstrap=cfg.n_bootstrap, name=f"evaluate-{plant}-{case.name}")
                evaluations.setdefault(plant, {})[case.name] = ev
                rows.append({"plant": plant, "case": case.name, "method": case.method, "uncertain": case.uncertain,
                             "l1": case.l1, "metrics": ev.metrics})

        summary = {
            "cases": rows,
            "config": {
                "seed": seed, "reproduce": cfg.to_dict(),
                **{k: v.to_dict() for k, v in settings.items() if k != "reproduce"},
                "demos": demos[2]["demos"],  # as generated: the run's seed (and the Hessians for p = 2)
                "train_tasil": tasil_cfg.to_dict(), "train_drs_tasil": drs_cfg.to_dict(),
                "calibration": {k: v for k, v in calibration.items()
                                if k not in ("t", "curve_max_over_initial", "curve_without_l1_max_over_initial")},
                "rho_L": drs_run.get("rho", {}),
            },
        }
        validate_summary(summary)

        # 6. the report, assembled aside and moved into place at once
        t_report = time.perf_counter()

        def report(tmp: Path) -> None:
            _write_report(tmp, summary, evaluations, exp.task, cfg, command, log)
            stages.timings["report"] = time.perf_counter() - t_report
            stages.timings["total"] = time.perf_counter() - t_start
            write_json(tmp / "timings.json", {"wall_s": stages.timings,
                                             "note": "seconds on the machine of provenance.json; 0 = reused"})

        dropped = write_directory(out, report, log, kind="reproduce")
        if not cfg.video and any(name.startswith("mosaic.") for name in dropped):
            log("  (the mosaic video is made by `drsil-mj reproduce --video`)")
        log("\n" + markdown_table(summary))
        log("\nstage wall times (s): " + ", ".join(f"{k} {v:.1f}" for k, v in stages.timings.items()))
        log(f"wrote {out}")
        return summary


def _write_report(tmp: Path, summary: dict[str, Any], evaluations: dict[str, dict[str, Any]], task: Any,
                  cfg: ReproduceConfig, command: Optional[str], log: Callable[[str], None]) -> None:
    from .presentation.figures import paper_figure, plant_comparison_figure, save, time_figure

    write_json(tmp / "summary.json", summary)
    write_text(tmp / "summary.csv", summary_csv(summary))
    write_text(tmp / "summary.md", markdown_table(summary) + "\n")
    names = {"linear": "linear model (Euler-Maruyama, eq. 8)", "mujoco": "MuJoCo rigid body"}
    for plant, evs in evaluations.items():
        save(paper_figure(evs, task, f"Fig. 1 on the {names[plant]}"), tmp / f"fig1_{plant}.png")
        save(time_figure(evs, task, names[plant]), tmp / f"time_{plant}.png")
    if len(evaluations) > 1:
        save(plant_comparison_figure(summary["cases"]), tmp / "plants.png")
    if cfg.video and "mujoco" in evaluations:
        from .presentation.figures import representative_rollout
        from .presentation.video import VideoConfig, render_mosaic

        evs = evaluations["mujoco"]
        i = representative_rollout(evs["tasil_uncertain"])  # the rollout of the time plots
        log(f"  rendering the 2 x 2 mosaic of rollout {i} (mosaic.mp4, and mosaic.gif for the README)")
        render_mosaic(evs, task, tmp / "mosaic.mp4", rollout=i, config=VideoConfig(width=320, height=240, fps=30))
        render_mosaic(evs, task, tmp / "mosaic.gif", rollout=i, config=VideoConfig(width=200, height=150, fps=10),
                      announce=None)
    write_json(tmp / "provenance.json", provenance(command))
