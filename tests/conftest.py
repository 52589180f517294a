import numpy as np
import pytest

from drsil_mj.model import UAVModel
from drsil_mj.planner.expert import ExpertPlanner
from drsil_mj.task import TaskConfig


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
