"""The command line: verbs run on defaults, bad flags give clear errors before work starts."""

import json
import os
import shlex
from pathlib import Path

import numpy as np
import pytest

import drsil_mj
from _user_files import OBSERVER_SOURCE
from drsil_mj.config import ConfigError
from drsil_mj.control.l1_drac import L1Config
from drsil_mj.demos import Demonstrations
from drsil_mj.presentation.cli import main
from drsil_mj.plant.uncertainty import UncertaintyConfig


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


def test_demos_flags_reach_the_dataset_and_zero_sizes_are_refused(tmp_path, capsys):
    """--hessian stores the expert Hessians (TaSIL p = 2); --n-rollouts 0 and --steps 0 are the settings' range
    errors, by field, before any file is written (0 is a value given, not a flag left out)."""
    out = tmp_path / "h.npz"
    assert main(["demos", "--out", str(out), "--n-rollouts", "1", "--steps", "3", "--hessian"]) == 0
    d = Demonstrations.load(out)
    assert d.hessian is not None and d.hessian.shape[:2] == (1, 3) and d.config["demos"]["hessian"] is True
    for flag, field in (("--n-rollouts", "n_rollouts"), ("--steps", "steps")):
        assert main(["demos", "--out", str(tmp_path / "zero.npz"), flag, "0"]) == 2
        assert f"DemoConfig.{field} must be an integer >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "zero.npz").exists()


def test_evaluate_expert_nominal(tmp_path, capsys):
    assert main(["evaluate", "--n", "4", "--out", str(tmp_path / "ev"), "--set", "timing.horizon=3.0"]) == 0
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert m["n_rollouts"] == 4 and m["imitation_gap_mean"]["value"] < 1e-12
    with np.load(tmp_path / "ev" / "trajectories.npz") as f:
        assert f["positions"].shape == (4, 301, 3)


def test_evaluate_names_the_diverged_rollouts_in_its_table_and_on_stderr(tmp_path, capsys):
    """A run whose rollouts diverge (the sinusoids scaled by 100 push the linear plant past 10 m within 1 s) says
    so: an n_diverged row and a warning (its gaps are n/a, which alone hid why); a bounded run shows 0, no warning."""
    base = ["evaluate", "--n", "2", "--set", "timing.horizon=1.0"]
    assert main([*base, "--uncertain", "--set", "uncertainty.amplitude_scale=100", "--out", str(tmp_path / "a")]) == 0
    cap = capsys.readouterr()
    assert "| n_diverged | 2 | |" in cap.out.splitlines()
    assert "warning: 2 of 2 rollouts diverged" in cap.err
    assert main([*base, "--out", str(tmp_path / "b")]) == 0
    cap = capsys.readouterr()
    assert "| n_diverged | 0 | |" in cap.out.splitlines() and "diverged" not in cap.err


def test_evaluate_s_uncertain_and_l1_flags_choose_the_system_they_name(tmp_path, capsys):
    """--uncertain flies the true system (the expert's gap to its nominal self is then > 0, it is 0 without);
    --l1 adds L1-DRAC (its input is saved and the gap shrinks); both are recorded with the run (the flag's "l1" was
    overwritten by the settings' l1 section, recorded whether or not L1-DRAC ran)."""
    base = ["evaluate", "--n", "2", "--set", "timing.horizon=2.0"]
    gaps = {}
    for flags in ((), ("--uncertain",), ("--uncertain", "--l1")):
        out = tmp_path / ("ev" + "".join(flags).replace("-", "_"))
        assert main([*base, *flags, "--out", str(out)]) == 0
        m = json.loads((out / "metrics.json").read_text())
        assert m["config"]["uncertain"] == ("--uncertain" in flags)
        assert m["config"]["l1"] == (L1Config().to_dict() if "--l1" in flags else None)  # not the unused section
        assert m["config"]["uncertainty"] == (UncertaintyConfig().to_dict() if "--uncertain" in flags else None)
        with np.load(out / "trajectories.npz") as f:
            assert ("u_l1" in f.files) == ("--l1" in flags)
        gaps[flags] = m["imitation_gap_mean"]["value"]
        row = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| imitation_gap_mean |"))
        v, ci = m["imitation_gap_mean"]["value"], m["imitation_gap_mean"]["ci95"]
        assert row == f"| imitation_gap_mean | {v:.4g} | [{ci[0]:.4g}, {ci[1]:.4g}] |" and ci[0] <= ci[1]
    assert gaps[()] < 1e-12 < gaps[("--uncertain",)]
    assert gaps[("--uncertain", "--l1")] < 0.8 * gaps[("--uncertain",)]  # 7.0 cm against 10.7 cm in 2 s


def test_evaluate_warns_about_a_set_of_a_section_its_flags_leave_unused(tmp_path, capsys):
    """--set uncertainty.* without --uncertain (a nominal run) and l1.* without --l1 are named on stderr, and the
    record shows what ran (null); with the flag, the override runs and is recorded without a warning."""
    base = ["evaluate", "--n", "1", "--set", "timing.horizon=0.2", "--set", "uncertainty.amplitude_scale=2",
            "--set", "l1.omega=10"]
    assert main([*base, "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert ("warning: --set uncertainty.amplitude_scale is not used without --uncertain (the run records "
            "uncertainty as null)") in err
    assert "warning: --set l1.omega is not used without --l1 (the run records l1 as null)" in err
    c = json.loads((tmp_path / "a" / "metrics.json").read_text())["config"]
    assert c["uncertainty"] is None and c["l1"] is None
    assert main([*base, "--uncertain", "--out", str(tmp_path / "b")]) == 0
    err = capsys.readouterr().err
    assert "uncertainty.amplitude_scale is not used" not in err and "l1.omega is not used without --l1" in err
    c = json.loads((tmp_path / "b" / "metrics.json").read_text())["config"]
    assert c["uncertainty"]["amplitude_scale"] == 2.0 and c["l1"] is None


def test_demos_generates_on_the_settings_task(tmp_path):
    """The demonstrations start about the settings' circle (radius 0.6 m, centre (0.4, -0.3)), not the default."""
    out = tmp_path / "d.npz"
    assert main(["demos", "--out", str(out), "--n-rollouts", "3", "--steps", "2", "--set", "task.radius=0.6",
                 "--set", "task.center=[0.4, -0.3]", "--set", "demos.initial.radial_halfwidth=0"]) == 0
    d = Demonstrations.load(out)
    assert d.config["task"]["radius"] == 0.6
    np.testing.assert_allclose(np.hypot(d.s[:, 0, 0] - 0.4, d.s[:, 0, 1] + 0.3), 0.6, atol=1e-9)


def test_evaluate_measures_the_gap_against_the_settings_expert(tmp_path, capsys):
    """The expert evaluated against itself: a gap of 0 with other gains too (the reference was the default
    expert's, so other gains gave a gap of 1.3 cm)."""
    gains = ["--set", "expert.altitude_gain=0.6", "--set", "expert.radial_gain=0.3"]
    assert main(["evaluate", "--n", "3", "--out", str(tmp_path / "ev"), "--set", "timing.horizon=3.0", *gains]) == 0
    m = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert m["imitation_gap_mean"]["value"] < 1e-12 and m["config"]["expert"]["altitude_gain"] == 0.6


def test_bad_settings_fail_before_work(tmp_path, capsys):
    assert main(["demos", "--out", str(tmp_path / "x.npz"), "--set", "timing.dt=0.03"]) == 2
    err = capsys.readouterr().err
    assert "planner_period" in err and "multiple of" in err
    assert main(["demos", "--out", str(tmp_path / "x.npz"), "--set", "demos.bogus=1"]) == 2
    assert "unknown option" in capsys.readouterr().err
    assert main(["demos", "--out", str(tmp_path / "x.npz"), "--seed", "-1"]) == 2
    assert not (tmp_path / "x.npz").exists()
    # Constraints between sections are checked with the settings too, not by the first rollout that meets them
    # (reproduce used to train for minutes before refusing an l1.T_s that is no multiple of dt).
    for setting, message in (("l1.T_s=0.015", "l1.T_s = 0.015 must be a positive integer multiple of the control "
                                               "step timing.dt = 0.01"),
                             ("mujoco.timestep=0.003", "timing.dt = 0.01 must be a positive integer multiple of "
                                                       "the physics step mujoco.timestep = 0.003")):
        capsys.readouterr()
        assert main(["reproduce", "--out", str(tmp_path / "r"), "--cache", str(tmp_path / "c"), "--set", setting]) == 2
        assert message in capsys.readouterr().err
        assert not (tmp_path / "r").exists() and not (tmp_path / "c").exists()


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


def test_output_paths_are_refused_before_any_work(tmp_path, capsys):
    """A mistyped --out never deletes a directory that is not an earlier result, nor fails after the work."""
    precious = tmp_path / "thesis"
    precious.mkdir()
    (precious / "notes.txt").write_text("my data")
    a_file = tmp_path / "a.txt"
    a_file.write_text("x")
    reference = tmp_path / "paper"  # what the committed results/paper holds to say what made it
    reference.mkdir()
    for name in ("summary.json", "provenance.json"):
        (reference / name).write_bytes((Path(__file__).parents[1] / "results" / "paper" / name).read_bytes())
    for argv, fragment in (
        (["reproduce", "--out", str(precious)], "without a summary.json"),
        (["bench", "paper", "--out", str(precious)], "without a summary.json"),
        (["reproduce", "--out", str(a_file)], "exists and is not a directory"),
        (["reproduce", "--out", str(tmp_path / "paper"), "--cache", str(a_file)], "--cache"),
        (["reproduce", "--out", str(tmp_path / "paper"), "--cache", str(tmp_path / "paper" / "c")],
         "lies inside --out"),
        (["bench", "paper", "--out", str(tmp_path / "b"), "--cache", str(tmp_path / "b")], "lies inside --out"),
        (["reproduce", "--out", str(tmp_path / "r"), "--cache", str(precious)], "is not a stage cache"),
        (["bench", "paper", "--out", str(tmp_path / "b"), "--cache", str(precious)], "is not a stage cache"),
        (["bench", "paper", "--out", str(reference)], "holds the results of `drsil-mj reproduce`"),
        (["evaluate", "--out", str(a_file)], "exists and is not a directory"),
        (["demos", "--out", str(tmp_path)], "is a directory; name the file"),
        (["calibrate", "--out", str(tmp_path)], "is a directory; name the file"),
        (["render", "--out", str(a_file / "v.mp4")], "is a file, not a directory"),
        # train checks its run directory before the demonstrations and the training (it failed after them)
        (["train", "--out", str(a_file / "run")], "is a file, not a directory"),
        (["train", "--out", str(a_file)], "exists and is not a directory"),
    ):
        assert main(argv) == 2, argv
        assert fragment in capsys.readouterr().err, argv
    assert (precious / "notes.txt").read_text() == "my data" and sorted(p.name for p in tmp_path.iterdir()) == [
        "a.txt", "paper", "thesis"]  # nothing written, no stage cache started
    assert sorted(p.name for p in reference.iterdir()) == ["provenance.json", "summary.json"]


def test_a_settings_file_seed_is_kept_without_a_seed_flag(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[demos]\nseed = 5\nn_rollouts = 2\nsteps = 10\n")
    for name, extra in (("file.npz", []), ("flag.npz", ["--seed", "5"]), ("zero.npz", ["--seed", "0"])):
        assert main(["demos", "--config", str(cfg), "--out", str(tmp_path / name), *extra]) == 0
    a, b, c = (Demonstrations.load(tmp_path / n) for n in ("file.npz", "flag.npz", "zero.npz"))
    assert np.array_equal(a.s, b.s) and not np.array_equal(a.s, c.s)  # the flag, when given, wins


def test_more_bad_input_gets_a_message_not_a_traceback(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a verb given no --out that got past its check writes here, not into results/
    not_npz = tmp_path / "demos.json"
    not_npz.write_text("{}")
    run = tmp_path / "run"
    run.mkdir()
    yaml = tmp_path / "c.yaml"
    yaml.write_text("uav:\n  mass: 1.0\n")
    for argv, fragment in (
        (["model", "--set", "uav.Q=1"], "UAVConfig.Q must be a list, got 1"),
        (["model", "--set", "uncertainty.amplitude_ranges=[1, 2, 3, 4]"], "amplitude_ranges[0] must be a list"),
        (["model", "--set", "reproduce.plants=linear"], "ReproduceConfig.plants must be a list, got 'linear'"),
        (["reproduce", "--plants", "linear", "linear"], "names a plant more than once"),
        (["reproduce", "--plants", "linear", "--video"], "plants must include 'mujoco'"),
        (["model", "--config", str(yaml)], "is read as JSON"),
        (["model", "--config", str(run)], f"settings file (--config) {run} is a directory"),
        (["calibrate", "--set", "rho.coordinates=full", "--out", str(tmp_path / "c.json")],
         "rho.coordinates = 'full' needs train.rho_a_components = 'state'"),
        (["model", "--config", str(tmp_path / "none.toml")], "does not exist; it must be a .toml or .json file"),
        (["train", "--demos", str(not_npz), "--out", str(tmp_path / "t")], "not a zip archive"),
        (["render", "--rollout", "-1"], "--rollout indices are 0 or more"),
        (["render", "--robust-policy", "expert"], "needs --mosaic or --case drs_tasil_l1_uncertain"),
    ):
        assert main(argv) == 2, argv
        assert fragment in capsys.readouterr().err, argv
    # a policy.pt that is not a torch checkpoint
    from drsil_mj.learning.checkpoint import load_policy
    from drsil_mj.planner.policy import PolicyConfig

    (run / "config.json").write_text(json.dumps({"train": {"policy": PolicyConfig().to_dict()}}))
    (run / "policy.pt").write_bytes(b"\x80\x04 garbage")
    with pytest.raises(ValueError, match="not a readable policy checkpoint .not a torch zip archive"):
        load_policy(run)


def test_reproduce_and_bench_refuse_a_rho_on_other_coordinates_than_rho_a(tmp_path, capsys):
    """rho_L = rho + rho_a adds two W2 distances, so the calibrated rho must be on rho_a's coordinates, as
    calibrate requires; reproduce and bench accepted a velocity rho (added to a position rho_a) and trained with
    it. Both now refuse before any work: nothing is written, no stage cache is started."""
    for argv, fragment in (
        (["reproduce", "--set", "reproduce.rho.coordinates=velocity"],
         "reproduce.rho.coordinates must be one of 'position', 'full' where rho is added to rho_a"),
        (["reproduce", "--set", "reproduce.rho.coordinates=full"],
         "reproduce.rho.coordinates = 'full' needs train.rho_a_components = 'state'"),
        (["reproduce", "--set", "train.rho_a_components=state"],
         "reproduce.rho.coordinates = 'position' needs train.rho_a_components = 'position'"),
        (["bench", "paper", "--set", "rho.coordinates=full"],
         "point (no sweep): rho.coordinates = 'full' needs train.rho_a_components = 'state'"),
        (["bench", "uncertainty_sweep", "--set", "rho.coordinates=attitude"], "rho.coordinates must be one of"),
    ):
        out = tmp_path / "out"
        assert main([*argv, "--out", str(out), "--cache", str(tmp_path / "cache")]) == 2, argv
        assert fragment in capsys.readouterr().err, argv
        assert sorted(tmp_path.iterdir()) == [], argv
    # a suite that does not calibrate (rho_sweep sets train.rho) adds no estimated rho: nothing to match
    from drsil_mj.suites import check_overrides, load_suite

    check_overrides(load_suite("rho_sweep"), {"rho": {"coordinates": "attitude"}})


def test_an_unknown_mujoco_gl_is_a_message(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": "none"}
    r = subprocess.run([sys.executable, "-m", "drsil_mj", "model"], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "MUJOCO_GL" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_calibrate_gives_the_rho_a_that_training_uses(tmp_path, capsys):
    """The printed command trains with rho_L as reproduce does: rho under the given policy, rho_a under the
    expert with [train]'s sizes and the seed, exactly train's own estimate; the policy's rho_a is beside it."""
    small = ["--set", "demos.n_rollouts=2", "--set", "demos.steps=10", "--set", "train.rho_a_initial=3",
             "--set", "train.rho_a_noise=4", "--seed", "2"]
    run = tmp_path / "run"
    assert main(["train", "--out", str(run), "--iterations", "2", "--no-progress", *small]) == 0
    assert "samples; tasil does not use rho_L (rho_L = " in capsys.readouterr().out  # (it printed rho_L's terms)
    assert main(["calibrate", "--policy", str(run), "--out", str(tmp_path / "c.json"), "--set", "rho.n_initial=1",
                 "--set", "rho.n_samples=20", "--set", "rho.n_bootstrap=5", "--set", "timing.horizon=2.0",
                 *small]) == 0
    c = json.loads((tmp_path / "c.json").read_text())
    printed = capsys.readouterr().out
    drs = tmp_path / "drs"
    assert main(["train", "--method", "drs-tasil", "--out", str(drs), "--iterations", "1", "--no-progress",
                 "--set", f"train.rho={c['rho']}", "--set", "timing.horizon=2.0", *small]) == 0
    trained = json.loads((drs / "config.json").read_text())
    rho = trained["rho"]
    assert rho["rho_a_source"] == "Monte Carlo under the expert"
    assert c["rho_a"] == rho["rho_a"] and c["rho_L"] == rho["rho_L"]
    assert c["rho_a_policy"]["rho_a"] != c["rho_a"]  # the 2-iteration policy is not the expert
    # The printed command carries this run's overrides and seed, so it trains under the settings rho was
    # calibrated for (here the 2 s horizon), with rho and rho_a as printed.
    (command,) = [line[len("use: "):] for line in printed.splitlines() if line.startswith("use: ")]
    words = shlex.split(command)
    assert words[:4] == ["drsil-mj", "train", "--method", "drs-tasil"]
    assert f"--set train.rho_a={c['rho_a']:.6g}" in command and "--seed 2" in command
    printed_run = tmp_path / "printed"
    assert main([*words[1:], "--out", str(printed_run), "--iterations", "1", "--no-progress"]) == 0
    again = json.loads((printed_run / "config.json").read_text())
    assert again["timing"]["horizon"] == 2.0 and again["seed"] == 2 and again["demos"]["n_rollouts"] == 2
    assert again["rho"]["rho_a_source"] != rho["rho_a_source"]  # given, not estimated again
    assert again["rho"]["rho_L"] == pytest.approx(c["rho_L"], rel=1e-5)  # 6 significant digits each
    # A run trained on demonstrations of another law: calibrate draws rho_a's initial conditions from the law the
    # run recorded (train does), not from the settings' (it printed another rho_a than the one train used).
    other = ["--set", "demos.initial.angle_range=[2, 3]", "--set", "demos.initial.radial_halfwidth=0"]
    assert main(["demos", "--out", str(tmp_path / "d.npz"), "--n-rollouts", "2", "--steps", "10", *other]) == 0
    run2 = tmp_path / "run2"
    assert main(["train", "--demos", str(tmp_path / "d.npz"), "--out", str(run2), "--iterations", "2",
                 "--no-progress", "--set", "timing.horizon=2.0", *small]) == 0
    assert main(["calibrate", "--policy", str(run2), "--out", str(tmp_path / "c2.json"), "--set", "rho.n_initial=1",
                 "--set", "rho.n_samples=20", "--set", "rho.n_bootstrap=5", "--set", "timing.horizon=2.0",
                 *small]) == 0
    c2 = json.loads((tmp_path / "c2.json").read_text())
    trained2 = json.loads((run2 / "config.json").read_text())["rho"]
    assert c2["rho_a"] == trained2["rho_a"] != c["rho_a"]
    # its printed command trains on those demonstrations too
    assert f"use: drsil-mj train --method drs-tasil --demos {tmp_path / 'd.npz'} " in capsys.readouterr().out


def test_a_policy_evaluated_under_other_settings_than_its_training_says_so(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--out", str(run), "--iterations", "2", "--no-progress", "--set", "task.radius=1.2",
                 "--set", "demos.n_rollouts=2", "--set", "demos.steps=10"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--policy", str(run), "--n", "2", "--out", str(tmp_path / "ev"),
                 "--set", "timing.horizon=1.0"]) == 0
    err = capsys.readouterr().err
    assert "trained with task.radius = 1.2; this run uses 0.8" in err and "horizon" not in err
    assert main(["evaluate", "--policy", str(run), "--n", "2", "--out", str(tmp_path / "ev2"),
                 "--set", "timing.horizon=1.0", "--set", "task.radius=1.2"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_an_unknown_option_is_reported_with_its_verbs_usage(capsys):
    with pytest.raises(SystemExit) as e:
        main(["model", "--bogus"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "drsil-mj model: error: unrecognized arguments: --bogus" in err
    assert "usage: drsil-mj model" in err
    with pytest.raises(SystemExit):
        main(["--bogus", "model"])  # before the verb: the top level's option, and its usage
    err = capsys.readouterr().err
    assert "drsil-mj: error: unrecognized arguments: --bogus" in err and "usage: drsil-mj [-h]" in err
    with pytest.raises(SystemExit):
        main(["--n", "4", "evaluate"])  # a verb's option before it (argparse took "4" for the verb)
    err = capsys.readouterr().err
    assert "--n is an option of the verb: write it after the verb, e.g. drsil-mj evaluate --n 4" in err
    for help_flag in ("-h", "--help"):  # every verb has it too, but before the verb it is the top level's help
        with pytest.raises(SystemExit) as e:
            main([help_flag, "evaluate"])
        assert e.value.code == 0 and capsys.readouterr().out.startswith("usage: drsil-mj [-h]")
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"drsil-mj {drsil_mj.__version__}"


def test_demonstrations_made_under_other_settings_say_so(tmp_path, capsys):
    assert main(["demos", "--out", str(tmp_path / "d.npz"), "--n-rollouts", "2", "--steps", "10",
                 "--set", "expert.radial_gain=0.3"]) == 0
    capsys.readouterr()
    assert main(["train", "--demos", str(tmp_path / "d.npz"), "--out", str(tmp_path / "run"), "--iterations", "2",
                 "--no-progress"]) == 0
    assert "the demonstrations were generated with expert.radial_gain = 0.3; this run uses 0.2" in \
        capsys.readouterr().err


def test_a_nested_config_field_is_set_with_one_more_dot():
    """--set reproduce.rho.realizations=2 changes that field alone: the others keep reproduce's own sizes (which
    differ from RhoConfig's defaults), in a settings file's [reproduce.rho] table too."""
    from drsil_mj.presentation.settings import build, merge, parse_overrides
    from drsil_mj.reproduce import ReproduceConfig

    layers = merge({"reproduce": {"rho": {"n_samples": 50}}}, parse_overrides(["reproduce.rho.realizations=2"]))
    rho = build(layers)["reproduce"].rho
    assert rho == ReproduceConfig().rho.replace(n_samples=50, realizations=2)
    assert build(parse_overrides(["train.policy.dtype=float64"]))["train"].policy.dtype == "float64"
    with pytest.raises(ConfigError, match="unknown option"):
        build(parse_overrides(["reproduce.rho.colour=1"]))


def test_an_interrupt_during_an_import_and_an_os_error_are_one_line(monkeypatch, capsys):
    """Ctrl-C while mujoco initializes surfaces as an ImportError from the KeyboardInterrupt: exit 130 as for
    any Ctrl-C; an OSError in the middle of a run (a full disk) is a message and exit 1, not a traceback."""
    from drsil_mj.presentation import cli

    parser, _, help_ = cli.VERBS["model"]

    def failing(exc):
        def run(args):
            raise exc
        return run

    def interrupted_import(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise ImportError("initialization failed")

    for run, code, message in ((interrupted_import, 130, "drsil-mj model: interrupted"),
                               (failing(OSError(28, "No space left on device")), 1,
                                "drsil-mj model: error: [Errno 28] No space left on device")):
        monkeypatch.setitem(cli.VERBS, "model", (parser, run, help_))
        assert main(["model"]) == code
        assert message in capsys.readouterr().err
    monkeypatch.setitem(cli.VERBS, "model", (parser, failing(ImportError("no module named x")), help_))
    with pytest.raises(ImportError, match="no module named x"):  # a real ImportError is not taken for Ctrl-C
        main(["model"])


def _train_config(*argv):
    """The TrainConfig that ``drsil-mj train ARGV`` builds (file < flags < --set), without training."""
    from drsil_mj.presentation.cli import build_parser
    from drsil_mj.presentation.cmd_train import _train_layers
    from drsil_mj.presentation.settings import build

    return build(_train_layers(build_parser().verb_parsers["train"].parse_args(list(argv))))["train"]


def test_train_flags_name_their_fields_and_reach_them(tmp_path):
    """Every --flag is its TrainConfig field with '-' for '_' (the one exception, --lambda for safety_weight, is
    listed), a flag's value lands in that field, and a settings-file value survives when its flag is absent
    (--no-normalize not given must leave a file's normalize = false alone)."""
    from drsil_mj.presentation import cmd_train

    exceptions = {"--lambda": "safety_weight"}
    for flag, field, _, _ in cmd_train._FLAGS:
        assert field == exceptions.get(flag, flag[2:].replace("-", "_")), (flag, field)

    cfg = _train_config("--rho-a-initial", "5", "--rho-a-noise", "7", "--lambda", "0.3", "--ascent-steps", "2")
    assert (cfg.rho_a_initial, cfg.rho_a_noise, cfg.safety_weight, cfg.ascent_steps) == (5, 7, 0.3, 2)
    settings = tmp_path / "c.toml"
    settings.write_text("[train]\ncompile = false\n[train.policy]\nnormalize = false\n")
    assert _train_config("--config", str(settings)).policy.normalize is False
    assert _train_config("--no-normalize").policy.normalize is False
    assert _train_config().policy.normalize is True
    net = _train_config("--hidden", "8", "4", "--activation", "tanh", "--dtype", "float64").policy
    assert (net.hidden, net.activation, net.dtype) == ((8, 4), "tanh", "float64")
    net = _train_config("--config", str(settings), "--activation", "silu").policy  # the file's normalize stays
    assert (net.activation, net.normalize, net.hidden, net.dtype) == ("silu", False, (32, 32), "float32")


def test_a_settings_file_hessian_is_kept_without_the_flag(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[demos]\nhessian = true\nn_rollouts = 1\nsteps = 3\n")
    assert main(["demos", "--config", str(cfg), "--out", str(tmp_path / "d.npz")]) == 0
    assert Demonstrations.load(tmp_path / "d.npz").hessian is not None


def test_evaluate_takes_its_seed_and_refuses_a_bad_n(tmp_path, capsys):
    """--seed picks the evaluation initial conditions (another seed, other starts; the same, the same);
    --n 0 is refused by name before anything is written."""
    starts = {}
    for name, seed in (("a", "3"), ("b", "3"), ("c", "0")):
        assert main(["evaluate", "--n", "2", "--seed", seed, "--out", str(tmp_path / name),
                     "--set", "timing.horizon=0.2"]) == 0
        with np.load(tmp_path / name / "trajectories.npz") as f:
            starts[name] = f["positions"][:, 0]
    assert np.array_equal(starts["a"], starts["b"]) and not np.allclose(starts["a"], starts["c"])
    capsys.readouterr()
    assert main(["evaluate", "--n", "0", "--out", str(tmp_path / "zero")]) == 2
    assert "--n must be a positive integer" in capsys.readouterr().err and not (tmp_path / "zero").exists()


def test_calibrate_estimates_rho_with_its_seed_and_the_settings_uncertainty(tmp_path):
    """calibrate's rho (and rho without L1-DRAC) is estimate_rho's under the --seed and the settings' uncertainty
    law (an amplitude of 1.5x here), not under seed 0 or the default law."""
    from drsil_mj.evaluation.l1_bound import estimate_rho
    from drsil_mj.model import UAVModel
    from drsil_mj.presentation.cli import _expert
    from drsil_mj.presentation.settings import build

    layer = {"rho": {"n_initial": 1, "n_samples": 20, "n_bootstrap": 5}, "timing": {"horizon": 1.0},
             "train": {"rho_a_initial": 2, "rho_a_noise": 2}, "uncertainty": {"amplitude_scale": 1.5}}
    sets = [f"--set={s}.{f}={v}" for s, fields in layer.items() for f, v in fields.items()]
    assert main(["calibrate", "--seed", "2", "--out", str(tmp_path / "c.json"), *sets]) == 0
    c = json.loads((tmp_path / "c.json").read_text())
    cfg = build(layer)
    direct = estimate_rho(UAVModel(cfg["uav"], cfg["timing"]), _expert(cfg), task=cfg["task"],
                          uncertainty=cfg["uncertainty"], l1=cfg["l1"], config=cfg["rho"], seed=2, plant="linear")
    assert (c["rho"], c["rho_without_l1"]) == (direct.rho, direct.rho_without_l1)
    assert c["rho_without_l1"] != c["rho"]


def test_a_set_value_may_hold_an_equals_sign():
    from drsil_mj.presentation.settings import parse_overrides

    assert parse_overrides(["mujoco.model_path=/data/run=3/quad.xml", "train.policy.hidden=[8, 8]"]) == {
        "mujoco": {"model_path": "/data/run=3/quad.xml"}, "train": {"policy": {"hidden": [8, 8]}}}


def test_merge_leaves_the_layers_it_merges_unchanged():
    """One base layer merged with several points' overrides (as a sweep does) must not take up the first point's
    nested fields: merge copies a nested table before it merges into it."""
    from drsil_mj.presentation.settings import merge

    base = {"train": {"policy": {"dtype": "float64"}}}
    first = merge(base, {"train": {"policy": {"hidden": [8]}}})
    second = merge(base, {"train": {"policy": {"activation": "tanh"}}})
    assert first == {"train": {"policy": {"dtype": "float64", "hidden": [8]}}}
    assert second == {"train": {"policy": {"dtype": "float64", "activation": "tanh"}}}
    assert base == {"train": {"policy": {"dtype": "float64"}}}


def test_train_flags_left_out_keep_the_settings_file_and_set_overrides_a_flag(tmp_path):
    """Precedence: settings file < flags < --set; a flag that is not given changes nothing (--no-normalize absent
    keeps the file's normalize = false)."""
    cfg = tmp_path / "c.toml"
    cfg.write_text("[train]\nlr = 0.01\n[train.policy]\nnormalize = false\nhidden = [8]\n")
    t = _train_config("--config", str(cfg))
    assert (t.lr, t.policy.normalize, t.policy.hidden, t.compile) == (0.01, False, (8,), False)
    t = _train_config("--config", str(cfg), "--lr", "0.1", "--set", "train.lr=0.2", "--hidden", "4", "--compile")
    assert (t.lr, t.policy.normalize, t.policy.hidden, t.compile) == (0.2, False, (4,), True)


def test_calibrate_hands_its_plant_seed_and_uncertainty_to_the_rho_estimate(tmp_path, monkeypatch, capsys):
    """rho under the given plant (with its [mujoco] settings), the seed and the true system's uncertainty; the
    estimate's every number is what calibration.json records."""
    from types import SimpleNamespace

    import drsil_mj.evaluation.l1_bound as l1_bound

    seen = {}

    def fake_estimate_rho(model, planner, **kw):
        seen.update(kw)
        return SimpleNamespace(rho=0.011, ci95=(0.01, 0.012), rho_bias_corrected=0.0105, rho_without_l1=0.05,
                               floor=0.001, to_dict=lambda: {"rho": 0.011})

    monkeypatch.setattr(l1_bound, "estimate_rho", fake_estimate_rho)
    out = tmp_path / "c.json"
    assert main(["calibrate", "--plant", "mujoco", "--seed", "4", "--out", str(out),
                 "--set", "mujoco.max_yaw_moment=0.9", "--set", "train.rho_a_initial=2",
                 "--set", "train.rho_a_noise=2", "--set", "timing.horizon=1.0"]) == 0
    assert seen["seed"] == 4 and seen["plant"] == "mujoco"
    assert seen["plant_options"]["config"].max_yaw_moment == 0.9
    assert seen["uncertainty"] == UncertaintyConfig()
    c = json.loads(out.read_text())
    assert (c["rho"], c["rho_ci95"], c["rho_bias_corrected"], c["rho_without_l1"], c["rho_floor"]) == (
        0.011, [0.01, 0.012], 0.0105, 0.05, 0.001)
    assert c["rho_L"] == pytest.approx(0.011 + c["rho_a"])
    # the record says what rho was calibrated under: the run's policy, plant and seed, and every section it reads
    assert (c["policy"], c["plant"], c["seed"], c["coordinates"]) == ("expert", "mujoco", 4, "position")
    assert sorted(c["config"]) == ["l1", "rho", "task", "timing", "train", "uav", "uncertainty"]
    assert c["config"]["timing"]["horizon"] == 1.0 and c["config"]["train"]["rho_a_initial"] == 2


def test_calibrate_s_printed_command_keeps_the_run_s_settings_and_sets_rho_itself():
    import argparse

    from drsil_mj.presentation.cmd_calibrate import train_command

    args = argparse.Namespace(config="my settings.toml", seed=0,
                              set=["train.rho=1", "task.radius=0.7", "train.method=bc", "train.rho_a=2"])
    assert train_command(args, 0.0123456789, 0.5) == (
        "drsil-mj train --method drs-tasil --config 'my settings.toml' --set task.radius=0.7 "
        "--set train.rho=0.0123457 --set train.rho_a=0.5")
    args = argparse.Namespace(config=None, seed=3, set=[])
    assert train_command(args, 0.1, 0.2) == "drsil-mj train --method drs-tasil --seed 3 --set train.rho=0.1 " \
                                            "--set train.rho_a=0.2"
    assert train_command(args, 0.1, 0.2, "d.npz").startswith("drsil-mj train --method drs-tasil --demos d.npz --seed")
    args = argparse.Namespace(config="c.toml", seed=3, set=[])  # a seed beside a settings file is kept too
    assert train_command(args, 0.1, 0.2) == "drsil-mj train --method drs-tasil --config c.toml --seed 3 " \
                                            "--set train.rho=0.1 --set train.rho_a=0.2"


def test_set_values_are_json_where_they_parse_and_strings_otherwise():
    """--set parses the value as JSON: true is a bool, 3 an int, 1e-3 a float, [8, 8] a list, null None, "ABC"
    the string ABC (its case kept); what does not parse (True, float64, a path, "half) is the string as typed."""
    from drsil_mj.presentation.settings import parse_overrides

    got = parse_overrides(["demos.hessian=true", "demos.n_rollouts=3", "train.lr=1e-3", "train.policy.hidden=[8, 8]",
                           "train.rho_a=null", 'task.name="ABC"', "demos.x=True", "train.policy.dtype=float64",
                           "mujoco.model_path=/Data/Quad.xml", 'demos.y="half'])
    assert got == {"demos": {"hessian": True, "n_rollouts": 3, "x": "True", "y": '"half'},
                   "train": {"lr": 1e-3, "policy": {"hidden": [8, 8], "dtype": "float64"}, "rho_a": None},
                   "task": {"name": "ABC"}, "mujoco": {"model_path": "/Data/Quad.xml"}}
    assert type(got["demos"]["n_rollouts"]) is int and type(got["train"]["lr"]) is float


def test_settings_of_the_wrong_shape_are_refused_by_name(tmp_path):
    """A value given where a table is set into, a section that is no table, a file that holds no table of sections
    and an unknown section are ConfigErrors (not a TypeError, or silently dropped); a .TOML file is TOML."""
    from drsil_mj.presentation.settings import build, load_settings, merge, parse_overrides

    with pytest.raises(ConfigError, match="reproduce.rho was given a value, not a table"):
        parse_overrides(["reproduce.rho=1", "reproduce.rho.n_samples=2"])
    with pytest.raises(ConfigError, match="settings section 'uav' must be a table of fields"):
        merge({"uav": 1})
    listed = tmp_path / "c.json"
    listed.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="must hold a table of sections"):
        load_settings(listed)
    with pytest.raises(ConfigError, match="unknown settings section.s. 'colour'"):
        build({"colour": {}})
    upper = tmp_path / "c.TOML"
    upper.write_text("[uav]\npsi_0 = 0.25\n")
    assert load_settings(upper) == {"uav": {"psi_0": 0.25}}
    assert build(merge(load_settings(upper), parse_overrides(["uav.psi_0=0.5"])))["uav"].psi_0 == 0.5  # --set wins


def test_the_printed_train_command_names_only_a_demonstrations_file_that_is_there(tmp_path):
    from drsil_mj.presentation.cmd_calibrate import demos_file

    there = tmp_path / "d.npz"
    there.write_bytes(b"")
    assert demos_file({"source": str(there)}) == str(there)
    assert demos_file({"source": str(tmp_path / "gone.npz")}) is None  # a moved file would make the command fail
    assert demos_file({"source": str(tmp_path)}) is None and demos_file(None) is None and demos_file({}) is None


def test_the_policy_s_rho_a_is_estimated_as_train_estimates_the_expert_s(tmp_path, monkeypatch):
    """rho_a_policy, for comparison: Proposition 1 under the calibrated policy with [train]'s sizes (rho_a_initial
    initial conditions x rho_a_noise noise draws), the seed and the run's demonstration law. With the expert
    standing in for the run's policy it is exactly calibrate's rho_a, and a direct estimate_rho_a's."""
    from types import SimpleNamespace

    import drsil_mj.evaluation.l1_bound as l1_bound
    import drsil_mj.learning.checkpoint as checkpoint
    import drsil_mj.presentation.cli as cli
    from drsil_mj.initial_conditions import InitialConditionConfig
    from drsil_mj.learning.rho import estimate_rho_a
    from drsil_mj.model import UAVModel
    from drsil_mj.presentation.settings import build

    monkeypatch.setattr(l1_bound, "estimate_rho", lambda model, planner, **kw: SimpleNamespace(
        rho=0.01, ci95=(0.0, 0.02), rho_bias_corrected=0.01, rho_without_l1=0.05, floor=0.0, to_dict=dict))
    monkeypatch.setattr(cli, "_load_planner", lambda spec, cfg: cli._expert(cfg))
    initial = {"angle_range": [2.0, 3.0], "radial_halfwidth": 0.0}
    monkeypatch.setattr(checkpoint, "load_run_config",
                        lambda run: {"demos": {"generating_config": {"demos": {"initial": initial}}}})
    layer = {"train": {"rho_a_initial": 2, "rho_a_noise": 3}, "timing": {"horizon": 1.0}}
    sets = [f"--set={s}.{f}={v}" for s, fields in layer.items() for f, v in fields.items()]
    out = tmp_path / "c.json"
    assert main(["calibrate", "--policy", str(tmp_path / "run"), "--seed", "4", "--out", str(out), *sets]) == 0
    c = json.loads(out.read_text())
    cfg = build(layer)
    direct = estimate_rho_a(UAVModel(cfg["uav"], cfg["timing"]), cli._expert(cfg), task=cfg["task"],
                            law=InitialConditionConfig.from_dict(initial), n_initial=2, n_noise=3, seed=4,
                            components=cfg["train"].rho_a_components).to_dict()
    assert c["rho_a_policy"] == direct and c["rho_a_policy"]["rho_a"] == c["rho_a"]


def test_calibrate_s_expert_rho_a_is_drawn_from_the_settings_demonstration_law(tmp_path, monkeypatch):
    """Under the expert, rho_a's initial conditions follow [demos] initial, as train's own estimate does for the
    demonstrations it generates under those settings (not the default demonstration law); a train.rho_a in the
    settings is estimated all the same (the printed command sets the estimate in its place)."""
    from types import SimpleNamespace

    import drsil_mj.evaluation.l1_bound as l1_bound
    from drsil_mj.learning.rho import estimate_rho_a
    from drsil_mj.model import UAVModel
    from drsil_mj.presentation.cli import _expert
    from drsil_mj.presentation.settings import build, parse_overrides

    monkeypatch.setattr(l1_bound, "estimate_rho", lambda model, planner, **kw: SimpleNamespace(
        rho=0.01, ci95=(0.0, 0.02), rho_bias_corrected=0.01, rho_without_l1=0.05, floor=0.0, to_dict=dict))
    sets = ["train.rho_a_initial=2", "train.rho_a_noise=3", "timing.horizon=1.0", "train.rho_a=0.5",
            "demos.initial.angle_range=[2, 3]", "demos.initial.radial_halfwidth=0"]
    out = tmp_path / "c.json"
    assert main(["calibrate", "--seed", "4", "--out", str(out), *(f"--set={s}" for s in sets)]) == 0
    c = json.loads(out.read_text())
    cfg = build(parse_overrides(sets))
    direct = estimate_rho_a(UAVModel(cfg["uav"], cfg["timing"]), _expert(cfg), task=cfg["task"],
                            law=cfg["demos"].initial, n_initial=2, n_noise=3, seed=4,
                            components=cfg["train"].rho_a_components).to_dict()
    assert c["rho_a"] == direct["rho_a"] != 0.5 and c["rho_L"] == pytest.approx(0.01 + direct["rho_a"])


def test_a_closed_stdout_pipe_stops_quietly(tmp_path):
    """`drsil-mj model | head -1`: the reader leaves early; the run stops as a Unix tool does after SIGPIPE
    (exit 141), without an error line or a traceback on stderr, with standard output block-buffered (the last
    block was written at exit, outside the handler: "Exception ignored ... BrokenPipeError", exit 120) or not."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # CI sets it
    for unbuffered in ("", "1"):
        read, write = os.pipe()
        os.close(read)  # the reader is gone before the first line
        try:
            r = subprocess.run([sys.executable, "-m", "drsil_mj", "model"], stdout=write,
                               stderr=subprocess.PIPE, text=True, timeout=120, cwd=tmp_path,
                               env={**env, "PYTHONPATH": str(Path(drsil_mj.__file__).parent.parent),
                                    **({"PYTHONUNBUFFERED": "1"} if unbuffered else {})})
        finally:
            os.close(write)
        assert r.returncode == 141 and r.stderr == "", (unbuffered, r.returncode, r.stderr)


def test_a_bad_flag_is_refused_before_torch_is_imported(tmp_path):
    """A mistyped --n, --seed, --threads or --out is answered at once: each verb checks its flags before it imports
    torch and the numerical packages (which took 5-8 s before the message)."""
    import subprocess
    import sys

    script = (
        "import sys\n"
        "from drsil_mj.presentation.cli import main\n"
        "for argv in (['evaluate', '--n', '-4'], ['evaluate', '--seed', '-1'], ['demos', '--seed', '-1'],\n"
        "             ['demos', '--out', '.'], ['train', '--seed', '-1'], ['train', '--threads', '0'],\n"
        "             ['calibrate', '--seed', '-1'], ['reproduce', '--seed', '-1'],\n"
        "             ['bench', 'paper', '--seed', '-1'], ['bench', 'paper', '--n', '0']):\n"
        "    assert main(argv) == 2, argv\n"
        "print(sorted(m for m in ('torch', 'mujoco', 'ot', 'control', 'matplotlib') if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": str(Path(drsil_mj.__file__).parent.parent)})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
    assert r.stderr.count("error:") == 10


_MINE = OBSERVER_SOURCE + '''

class Hold:
    """Keeps the reference where it is."""

    rowwise = True

    def act(self, s):
        return np.zeros((s.shape[0], 4))


NOT_A_PLANNER = 3


def planner_not_controller(model, n, plant):
    return Hold()
'''


def test_evaluate_runs_your_planner_and_controller_from_a_file_or_a_module(tmp_path, capsys, monkeypatch):
    """--policy and --augmentation take FILE.py:NAME and MODULE:NAME (the current directory on the path): the run
    is the Python API's evaluate(planner, augmentation=factory), and metrics.json and trajectories.npz say what
    ran."""
    from drsil_mj.evaluation.monte_carlo import Evaluation

    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine_cli.py").write_text(_MINE)
    base = ["evaluate", "--uncertain", "--n", "2", "--set", "timing.horizon=1.0"]
    assert main(base + ["--policy", "mine_cli.py:Hold", "--augmentation", "mine_cli.py:Observer", "--out", "a"]) == 0
    assert main(base + ["--policy", "mine_cli:Hold", "--augmentation", "mine_cli:Observer", "--out", "b"]) == 0
    assert main(base + ["--policy", "mine_cli:Hold", "--out", "c"]) == 0
    capsys.readouterr()
    config = json.loads((tmp_path / "a" / "metrics.json").read_text())["config"]
    assert (config["policy"], config["augmentation"], config["l1"]) == ("mine_cli.py:Hold", "mine_cli.py:Observer",
                                                                        None)
    a, b, c = (Evaluation.load(tmp_path / d).trajectory for d in "abc")
    assert a.augmentation == b.augmentation == "mine_cli.Observer" and c.augmentation is None and c.u_l1 is None
    np.testing.assert_array_equal(a.x, b.x)  # the same code, either way it is named
    assert np.abs(a.u_l1).max() > 1e-3 and not np.array_equal(a.x, c.x)


def test_a_file_is_one_module_that_can_import_its_neighbours(tmp_path, capsys, monkeypatch):
    """FILE.py:NAME loads the file once per process (a planner and a controller from it share its module state, as
    with MODULE:NAME), with its directory on the path (it imports a neighbour); calibrate takes it too (its rho_a
    under your planner, the settings' demonstration law)."""
    monkeypatch.chdir(tmp_path)
    proj = tmp_path / "proj"
    proj.mkdir()
    (proj / "helpers_cli.py").write_text("import numpy as np\n\n\ndef zeros(n):\n    return np.zeros((n, 4))\n")
    (proj / "shared_cli.py").write_text(
        "from helpers_cli import zeros\nimport numpy as np\nTICKS = [0]\n\n\nclass Hold:\n    rowwise = True\n\n"
        "    def act(self, s):\n        TICKS[0] += 1\n        return zeros(s.shape[0])\n\n\n"
        "class Ticks:\n    def __init__(self, model, n, plant):\n        self.n = n\n\n"
        "    def reset(self, x0, mask=None):\n        pass\n\n    def input(self):\n"
        "        return np.full((self.n, 4), 1e-3 * TICKS[0])\n\n    def update(self, x_next, U_star):\n"
        "        return None\n")
    argv = ["evaluate", "--n", "2", "--set", "timing.horizon=1.0", "--policy", "proj/shared_cli.py:Hold",
            "--augmentation", "proj/shared_cli.py:Ticks", "--out", "ev"]
    assert main(argv) == 0
    from drsil_mj.evaluation.monte_carlo import Evaluation

    u = Evaluation.load(tmp_path / "ev").trajectory.u_l1
    assert u[0, -1, 0] == pytest.approx(1e-3 * 10)  # the controller saw the planner's 10 ticks of the 1 s
    small = ["--set", "timing.horizon=1.0", "--set", "rho.n_samples=4", "--set", "rho.n_initial=2", "--set",
             "rho.n_bootstrap=0", "--set", "train.rho_a_initial=2", "--set", "train.rho_a_noise=2"]
    assert main(["calibrate", "--policy", "proj/shared_cli.py:Hold", "--out", "cal.json", *small]) == 0
    cal = json.loads((tmp_path / "cal.json").read_text())
    assert cal["policy"] == "proj/shared_cli.py:Hold" and cal["rho_a_policy"]["rho_a"] >= 0
    capsys.readouterr()


def test_evaluate_says_how_many_rigid_body_rollouts_crashed_into_the_floor(tmp_path, capsys, monkeypatch):
    """A planner that sinks one rollout's reference below the floor: on the rigid body that rollout touches the floor
    and is flagged diverged; the warning says it crashed, and metrics.json's plant_info counts it."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sink.py").write_text("import numpy as np\n\n\nclass Sink:\n    def act(self, s):\n"
                                      "        a = np.zeros((s.shape[0], 4))\n        a[0, 2] = -0.3\n"
                                      "        return a\n")
    argv = ["evaluate", "--policy", "sink.py:Sink", "--plant", "mujoco", "--n", "2", "--set", "timing.horizon=4.0"]
    assert main(argv + ["--out", "ev"]) == 0
    assert "warning: 1 of 2 rollouts diverged; 1 of them touched the floor (crashed)" in capsys.readouterr().err
    assert json.loads((tmp_path / "ev" / "metrics.json").read_text())["plant_info"]["floor_contacts"] == 1


def test_evaluate_refuses_a_wrong_planner_or_controller_spec_before_work(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.py").write_text(_MINE)
    (tmp_path / "broken.py").write_text("1 / 0\n")
    for argv, fragment in (
        (["--augmentation", "mine.py:Nope"], "--augmentation mine.py:Nope: mine.py has no 'Nope' (it has: "),
        (["--augmentation", "none.py:Observer"], "--augmentation none.py:Observer: none.py is not a file"),
        (["--augmentation", "mine"], "--augmentation expects MODULE:NAME or FILE.py:NAME, got 'mine'"),
        (["--augmentation", "broken.py:X"], "importing broken.py failed: ZeroDivisionError"),
        (["--augmentation", "no_such_module:X"], "importing no_such_module failed: ModuleNotFoundError"),
        (["--augmentation", "mine.py:Hold"], "mine.py:Hold: the augmentation factory must be callable as "
                                               "factory(model, n, plant)"),
        (["--augmentation", "mine.py:planner_not_controller"], "built a Hold, which lacks reset, input, update"),
        (["--l1", "--augmentation", "mine.py:Observer"], "--l1 and --augmentation fill the same slot"),
        (["--policy", "mine.py:NOT_A_PLANNER"], "--policy mine.py:NOT_A_PLANNER is a int, not a planner"),
        (["--policy", "mine.py:Observer"], "making the planner with no arguments failed: TypeError"),
        (["--policy", "runs/bc:v2"], "no training run directory at runs/bc:v2"),  # a path, not a module
        (["--augmentation", "drsil_mj.control.l1_drac:L1DRAC"], "names L1-DRAC itself: use --l1"),
    ):
        assert main(["evaluate", "--n", "2", "--out", "ev"] + argv) == 2, argv
        assert fragment in capsys.readouterr().err, argv
        assert not (tmp_path / "ev").exists()
