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


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
