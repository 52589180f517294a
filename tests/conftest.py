import os

# Headless rendering for the dm_control environment's tests (EGL; OSMesa also works where installed).
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from drsil_mj.model import UAVModel  # noqa: E402
from drsil_mj.planner.expert import ExpertPlanner  # noqa: E402
from drsil_mj.task import TaskConfig  # noqa: E402


@pytest.fixture(scope="session")
def model() -> UAVModel:
    return UAVModel()


@pytest.fixture(scope="session")
def task() -> TaskConfig:
    return TaskConfig()


@pytest.fixture(scope="session")
def expert(task) -> ExpertPlanner:
    return ExpertPlanner(task)


@pytest.fixture(scope="session")
def p2_demos():
    """Small demonstrations with expert Hessians (3 x 20), for the TaSIL and DR-TaSIL loss tests."""
    from drsil_mj.demos import DemoConfig, generate_demonstrations

    return generate_demonstrations(DemoConfig(n_rollouts=3, steps=20, hessian=True))


@pytest.fixture(scope="session")
def p2_data(p2_demos):
    """Those demonstrations as float64 expert data for orders up to p = 2."""
    import torch

    from drsil_mj.learning.expert_data import ExpertData

    return ExpertData.from_demonstrations(p2_demos, 2, dtype=torch.float64)


@pytest.fixture(scope="session")
def p2_policy(p2_demos):
    """A float64 policy with a random (non-zero) output layer, so every derivative is non-trivial."""
    from drsil_mj.planner.policy import MLPPolicy, PolicyConfig
    from drsil_mj.seeding import torch_generator

    return MLPPolicy.from_demonstrations(PolicyConfig(dtype="float64", zero_output=False), p2_demos.s,
                                         torch_generator(7))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def valid_metrics():
    """A builder of one case's metrics that summary.json's schema accepts (every metric 0.1 in [0, 0.2])."""
    from drsil_mj.evaluation.metrics import METRIC_KEYS

    def build(n_rollouts: int = 3, seed: int = 0) -> dict:
        return {**{k: {"value": 0.1, "ci95": [0.0, 0.2]} for k in METRIC_KEYS}, "n_rollouts": n_rollouts,
                "n_diverged": 0, "seed": seed}

    return build
