"""Progress bars are drawn on a terminal, never into a redirected log."""

from __future__ import annotations

import io

import numpy as np

from drsil_mj import progress
from drsil_mj.model import UAVModel
from drsil_mj.planner.expert import ExpertPlanner
from drsil_mj.rollout import rollout
from drsil_mj.task import TaskConfig
from drsil_mj.timing import TimingConfig


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _rollout_stderr(monkeypatch, stream: io.StringIO) -> str:
    monkeypatch.setattr("sys.stderr", stream)
    model = UAVModel(timing=TimingConfig(horizon=1.0))
    x0 = np.zeros((2, 12))
    x0[:, 0], x0[:, 2] = -0.8, 1.0
    rollout(model, ExpertPlanner(TaskConfig()), x0, progress=True)
    return stream.getvalue()


def test_a_bar_is_drawn_on_a_terminal(monkeypatch):
    out = _rollout_stderr(monkeypatch, _Terminal())
    assert "rollout (linear)" in out and "tick" in out


def test_no_bar_goes_into_a_file_or_pipe(monkeypatch):
    assert _rollout_stderr(monkeypatch, io.StringIO()) == ""
    assert progress.progress_bar(range(3), disable=False).disable is False  # an explicit choice is kept


def test_a_notebook_gets_its_progress_widget_without_a_terminal(monkeypatch):
    """In an IPython kernel tqdm.autonotebook picks its widget class: the bar is shown though stderr is no tty."""
    import tqdm.autonotebook

    monkeypatch.setattr(tqdm.autonotebook, "tqdm", type("NotebookTqdm", (), {}))
    monkeypatch.setattr("sys.stderr", io.StringIO())
    assert progress.progress_bar(range(3)).disable is False


def test_a_bar_asked_to_be_disabled_stays_disabled_on_a_terminal(monkeypatch):
    """disable=True (e.g. --no-progress) wins over a terminal; only the default follows where stderr goes."""
    monkeypatch.setattr("sys.stderr", _Terminal())
    assert progress.progress_bar(range(3), disable=True).disable is True
    assert progress.progress_bar(range(3)).disable is False


def test_the_bar_follows_stderr_not_stdout(monkeypatch):
    """The bar is drawn on standard error: stdout on a terminal with stderr redirected to a log draws none."""
    monkeypatch.setattr("sys.stdout", _Terminal())
    assert _rollout_stderr(monkeypatch, io.StringIO()) == ""
    assert progress.progress_bar(range(3)).disable is True
