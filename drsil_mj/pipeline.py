"""The stages that ``reproduce`` and the benchmark suites share, on one set of settings.

Demonstrations, training, the calibration of rho and the Monte Carlo evaluation of a case,
each a cached stage of :class:`~drsil_mj.stages.StageCache` (resumable, written atomically)
whose inputs name everything its result depends on: the configurations, the seeds, and the
stage directories of the stages it builds on.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

from .config import Config
from .evaluation.cases import Case
from .io import write_json
from .stages import StageCache

__all__ = ["Experiment", "SPEED_ONLY"]

#: MujocoConfig fields that change how fast the rigid body is simulated, not its numbers (bit for bit, tested in
#: tests/test_mujoco_plant.py): left out of the evaluation stages' key, so a new --set mujoco.nthread reuses them.
SPEED_ONLY = ("nthread", "background")


class Experiment:
    """The shared stages for one set of validated settings (``presentation.settings.build``)."""

    def __init__(self, settings: Mapping[str, Config], stages: StageCache,
                 log: Callable[[str], None] = print) -> None:
        from .model import UAVModel
        from .planner.expert import ExpertPlanner

        self.cfg = settings
        self.stages = stages
        self.log = log
        uav, timing, task, expert = settings["uav"], settings["timing"], settings["task"], settings["expert"]
        self.model = UAVModel(uav, timing)
        self.task = task
        self.expert = ExpertPlanner(task, expert, timing.planner_period)
        #: Inputs of every stage: the configurations all stages depend on.
        self.common = {"uav": uav.to_dict(), "timing": timing.to_dict(), "task": task.to_dict(),
                       "expert": expert.to_dict()}

    def demos(self, seed: int) -> tuple[Any, Path, dict[str, Any]]:
        """(demonstrations, their .npz, the inputs training stages add to) for ``seed``."""
        from .demos import Demonstrations, generate_demonstrations

        cfg = self.cfg
        # TaSIL of order p = 2 matches the expert's Hessian: the demonstrations then carry it.
        demos_cfg = cfg["demos"].replace(seed=seed, hessian=cfg["demos"].hessian or cfg["train"].order == 2)
        inputs = {**self.common, "demos": demos_cfg.to_dict()}
        d = self.stages.run("demos", inputs, lambda tmp: generate_demonstrations(
            demos_cfg, uav=cfg["uav"], timing=cfg["timing"], task=self.task, expert=cfg["expert"]
        ).save(tmp / "demos.npz"))
        return Demonstrations.load(d / "demos.npz"), d / "demos.npz", inputs

    def train(self, train_cfg: Any, demos: tuple[Any, Path, dict[str, Any]], seed: int,
              name: str = "train") -> tuple[Any, Path]:
        """(policy, run directory) of ``train_cfg`` on the demonstrations of :meth:`demos`."""
        from .learning.checkpoint import load_policy
        from .learning.train import train

        data, path, demos_in = demos

        def fn(tmp: Path) -> None:
            train(train_cfg, data, seed=seed, out=tmp / "run", model=self.model, task=self.task, expert=self.expert,
                  demos_source=str(path))

        run = self.stages.run(name, {**demos_in, "train": train_cfg.to_dict(), "seed": seed}, fn) / "run"
        return load_policy(run), run

    def calibrate(self, policy: Any, run: Path, demos: tuple[Any, Path, dict[str, Any]], seed: int,
                  rho_config: Any = None) -> dict[str, Any]:
        """rho by Monte Carlo under ``policy`` (the training run ``run``): calibration.json's content.

        ``rho_config`` sizes the Monte Carlo (a :class:`~drsil_mj.evaluation.l1_bound.RhoConfig`);
        None takes the settings' ``rho`` section.
        """
        from .evaluation.l1_bound import estimate_rho

        cfg = self.cfg
        rho_cfg = cfg["rho"] if rho_config is None else rho_config
        inputs = {**demos[2], "tasil": run.parent.name, "rho": rho_cfg.to_dict(),
                  "uncertainty": cfg["uncertainty"].to_dict(), "l1": cfg["l1"].to_dict(), "seed": seed}

        def fn(tmp: Path) -> None:
            est = estimate_rho(self.model, policy, task=self.task, uncertainty=cfg["uncertainty"], l1=cfg["l1"],
                               config=rho_cfg, seed=seed)
            write_json(tmp / "calibration.json", {**est.to_dict(), "source": "Monte Carlo under the TaSIL policy"})

        return json.loads((self.stages.run("calibrate", inputs, fn) / "calibration.json").read_text())

    def evaluate(self, policy: Any, run: Path, case: Case, *, plant: str, n: int, seed: int,
                 n_bootstrap: int = 1000, name: Optional[str] = None) -> Any:
        """The :class:`~drsil_mj.evaluation.monte_carlo.Evaluation` of ``policy`` in ``case`` on ``plant``."""
        from .evaluation.monte_carlo import Evaluation, evaluate

        cfg = self.cfg
        unc = cfg["uncertainty"] if case.uncertain else None
        l1 = cfg["l1"] if case.l1 else None
        mujoco = cfg["mujoco"] if plant == "mujoco" else None
        augmentation = None
        case_key = {"name": case.name, "method": case.method, "uncertain": case.uncertain, "l1": case.l1}
        if case.augmentation is not None:  # your controller, keyed by its source (an edited file runs again)
            from .user_code import import_spec, spec_digest, spec_parts

            what = f"case {case.name}'s augmentation"
            augmentation = import_spec(case.augmentation, what)
            # its name and the digest of the source that runs, not its path: the same file from another
            # directory, or the suite moved, is the same stage
            case_key.update(augmentation=spec_parts(case.augmentation)[1],
                            augmentation_sha256=spec_digest(case.augmentation, what))
        inputs = {**self.common, "policy": run.parent.name, "plant": plant, "case": case_key,
                  "n": n, "seed": seed, "n_bootstrap": n_bootstrap,
                  "uncertainty": None if unc is None else unc.to_dict(), "l1": None if l1 is None else l1.to_dict(),
                  "mujoco": None if mujoco is None else {
                      **{k: v for k, v in mujoco.to_dict().items() if k not in SPEED_ONLY},
                      "model_sha256": mujoco.model_digest(cfg["uav"])}}  # an edited model (the MJCF or a file it
        # includes) is a new stage; the thread count and the disturbance thread are not (the same bits: tested)

        def fn(tmp: Path) -> None:
            self.log(f"  evaluating {case.name} on {plant} ({n} rollouts)")
            evaluate(policy, model=self.model, task=self.task, plant=plant, uncertainty=unc, l1=l1,
                     augmentation=augmentation, n=n, seed=seed, n_bootstrap=n_bootstrap, expert=self.expert,
                     plant_options=None if mujoco is None else {"config": mujoco},
                     progress=plant == "mujoco").save(tmp)

        return Evaluation.load(self.stages.run(name or "evaluate", inputs, fn))
