"""The command line: verbs run on defaults, bad flags give clear errors before work starts."""

import json

import numpy as np

from drsil_mj.demos import Demonstrations
from drsil_mj.presentation.cli import main


def test_model_json(capsys):
    assert main(["model", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert len(d["matrices"]["K"]) == 4 and len(d["matrices"]["K"][0]) == 12


def test_model_text_and_overrides(capsys):
    assert main(["model", "--set", "uav.psi_0=0.2"]) == 0
    out = capsys.readouterr().out
    assert "Hurwitz: True" in out and "psi_0=0.2" in out


def test_demos_writes_dataset(tmp_path, capsys):
    out = tmp_path / "demos.npz"
    assert main(["demos", "--out", str(out), "--seed", "2", "--n-rollouts", "2", "--steps", "10"]) == 0
    d = Demonstrations.load(out)
    assert d.s.shape == (2, 10, 16) and d.config["demos"]["seed"] == 2


def test_evaluate_expert_nominal(tmp_path, capsys):
    assert main(["evaluate", "--n", "4", "--out", str(tmp_path / "ev"), "--set", "timing.horizon=3.0"]) == 0
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert m["n_rollouts"] == 4 and m["imitation_gap_mean"]["value"] < 1e-12
    with np.load(tmp_path / "ev" / "trajectories.npz") as f:
        assert f["positions"].shape == (4, 301, 3)


def test_bad_settings_fail_before_work(tmp_path, capsys):
    assert main(["demos", "--out", str(tmp_path / "x.npz"), "--set", "timing.dt=0.03"]) == 2
    err = capsys.readouterr().err
    assert "planner_period" in err and "multiple of" in err
    assert main(["demos", "--out", str(tmp_path / "x.npz"), "--set", "demos.bogus=1"]) == 2
    assert "unknown option" in capsys.readouterr().err
    assert main(["demos", "--out", str(tmp_path / "x.npz"), "--seed", "-1"]) == 2
    assert not (tmp_path / "x.npz").exists()


def test_train_help_states_the_true_defaults():
    """Every number a `drsil-mj train` flag's help gives as its default is TrainConfig's default."""
    import re

    from drsil_mj.learning.train import TrainConfig
    from drsil_mj.presentation.cmd_train import _FLAGS

    defaults, checked = TrainConfig(), 0
    for flag, field, _, help_text in _FLAGS:
        m = re.search(r"\(default:? ([-+0-9.e]+)[;)]", help_text)
        if m:
            assert float(m.group(1)) == getattr(defaults, field), (flag, help_text, getattr(defaults, field))
            checked += 1
    assert checked >= 10
