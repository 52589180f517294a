"""Benchmark suites: validation before anything runs, a tiny end-to-end run, the shipped files."""

import json
import re
import sys
import tomllib
from pathlib import Path
from types import SimpleNamespace

import pytest

from _user_files import OBSERVER_SOURCE

from drsil_mj.config import ConfigError
from drsil_mj.presentation.cli import main
from drsil_mj.suites import SUITES_DIR, load_suite, suites_dir


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("name", ["paper", "uncertainty_sweep", "demos_sweep", "rho_sweep"])
def test_shipped_suites_validate(name):
    suite = load_suite(name)
    assert suite.name == name and suite.plants == ("linear", "mujoco") and len(suite.training_seeds) == 3
    assert suite.points()


@pytest.mark.parametrize(
    "text, fragment",
    [
        ('name = "x"\npolicies = ["tasil"]\ncolour = 1\n', "unknown key(s) 'colour'"),
        ('name = "x"\npolicies = ["gail"]\n', "unknown policy 'gail'"),
        ('name = "x"\n', "needs 'policies'"),
        ('name = "x"\npolicies = ["tasil"]\nn = 0\n', "n: must be a positive integer"),
        ('name = "x"\npolicies = ["tasil"]\nn = -5\n', "n: must be a positive integer"),
        ('name = "x"\ncases = ["tasil_sunny"]\n', "unknown case 'tasil_sunny'"),
        ('name = "x"\npolicies = ["tasil"]\nconditions = ["windy"]\n', "unknown condition 'windy'"),
        ('name = "x"\npolicies = ["tasil"]\n[sweep]\n"uncertainty.amplitude_scale" = []\n', "non-empty list"),
        ('name = "x"\npolicies = ["tasil"]\n[sweep]\n"uncertainty.amplitude_scale" = [-1.0]\n', "amplitude_scale"),
        ('name = "x"\npolicies = ["tasil"]\n[sweep]\n"train.bogus" = [1]\n', "unknown option(s) 'bogus'"),
        ('name = "x"\npolicies = ["tasil"]\n[figure]\nmetrics = ["speed"]\n', "unknown metric 'speed'"),
        ('name = "x"\npolicies = ["tasil"]\nplants = ["gazebo"]\n', "plants"),
        ('name = "x"\npolicies = ["tasil"\n', "does not parse"),
        ('name = "x"\npolicies = ["tasil"]\nplants = "linear"\n', "must be a non-empty list of plant names"),
        ('name = "x"\ncases = "tasil_nominal"\n', "must be a non-empty list of case names"),
        ('name = "x"\ncases = ["tasil_nominal", "tasil_nominal"]\n', "names 'tasil_nominal' more than once"),
        ('name = "x"\npolicies = ["tasil"]\nfigure = 3\n', "figure: must be a table"),
        ('name = "x"\npolicies = ["tasil"]\n[figure]\nx = "train.lr"\n', "has no [sweep]"),
        ('name = "x"\npolicies = ["tasil"]\n[sweep]\n"train.lr" = [1e-3]\n[figure]\nkind = "tradeoff"\n'
         'metrics = ["violation_rate"]\n', "a tradeoff figure plots two metrics"),
        # The suite's name names its figure file inside --out: no path.
        ('name = "../../escaped"\npolicies = ["tasil"]\n', "name: must be letters, digits"),
        ('name = "/tmp/escaped"\npolicies = ["tasil"]\n', "name: must be letters, digits"),
        ('name = ".hidden"\npolicies = ["tasil"]\n', "name: must be letters, digits"),
        ('name = "ok/../../escaped"\npolicies = ["tasil"]\n', "name: must be letters, digits"),  # the whole name
        # A repeated seed or sweep value would be trained twice and counted twice in the means over seeds.
        ('name = "x"\npolicies = ["tasil"]\ntraining_seeds = [0, 0]\n', "training_seeds: lists 0 more than once"),
        ('name = "x"\npolicies = ["tasil"]\ntraining_seeds = [0, 1, 0]\n', "training_seeds: lists 0 more than once"),
        ('name = "x"\npolicies = ["tasil"]\neval_seed = true\n', "eval_seed: must be a non-negative integer"),
        ('name = "x"\ncases = ["tasil_nominal"]\npolicies = ["tasil"]\n', "give either 'cases' or 'policies'"),
        ('name = "x"\ncases = ["tasil_nominal"]\nconditions = ["nominal"]\n', "give either 'cases' or 'policies'"),
        ('name = "x"\npolicies = ["tasil"]\n[sweep]\n"train.policy.hidden" = [[8]]\n', "must be 'section.field'"),
        ('name = "x"\npolicies = ["tasil"]\n[sweep]\n"train.lr" = [1e-3]\n[figure]\nx = "train.weight_decay"\n',
         "figure.x: must be one of the swept parameters train.lr"),
        ('name = "x"\npolicies = ["tasil"]\n[sweep]\n"train.safety_weight" = [0.3, 0.3]\n',
         "sweep.train.safety_weight: lists 0.3 more than once"),
        # The method is the policies' (or cases'); a calibrating suite computes rho itself.
        ('name = "x"\npolicies = ["tasil"]\n[sweep]\n"train.method" = ["bc", "drs-tasil"]\n',
         "[sweep] sets train.method"),
        ('name = "x"\npolicies = ["tasil"]\n[settings]\ntrain = { method = "bc" }\n', "[settings] sets train.method"),
        ('name = "x"\npolicies = ["drs-tasil"]\n[settings]\ntrain = { rho = 0.05 }\n',
         "[settings] sets train.rho, which is not used: calibrate = true computes it"),
        ('name = "x"\npolicies = ["drs-tasil"]\n[sweep]\n"train.safety_weight" = [0.5]\n"train.rho" = [0.0, 0.1]\n',
         "[sweep] sets train.rho, which is not used: calibrate = true computes it"),
        # Nor the demonstrations' seed (each training seed's) or reproduce's section: rows labelled 0 and 1
        # had the same demonstrations, and the same number of rollouts whatever reproduce.n said.
        ('name = "x"\npolicies = ["tasil"]\n[sweep]\n"demos.seed" = [0, 1]\n', "[sweep] sets demos.seed, which is not used"),
        ('name = "x"\npolicies = ["tasil"]\n[sweep]\n"reproduce.n" = [1, 2]\n', "[sweep] sets [reproduce], which is not used"),
        ('name = "x"\npolicies = ["tasil"]\n[settings]\ndemos = { seed = 4 }\n', "[settings] sets demos.seed"),
        # figure.x names one swept parameter (a list crashed with "unhashable type")
        ('name = "x"\npolicies = ["tasil"]\n[sweep]\n"train.lr" = [1e-3, 2e-3]\n[figure]\nx = ["train.lr"]\n',
         "figure.x: must be the name of one swept parameter (a string), got ['train.lr']"),
    ],
)
def test_bad_suites_are_rejected_before_anything_runs(tmp_path, text, fragment):
    with pytest.raises(ConfigError) as e:
        load_suite(_write(tmp_path, text))
    assert fragment in str(e.value)


def test_suite_defaults_and_figure_axis(tmp_path):
    """Policies alone run under uncertainty with L1-DRAC; figure.x, when given, is kept (the first swept key
    only by default); a suite of non-robust methods may set train.rho (only a calibrating robust run computes
    it, and only there is a hand-set value unused)."""
    suite = load_suite(_write(tmp_path, 'name = "x"\npolicies = ["tasil", "bc"]\n'))
    assert [r.name for r in suite.runs] == ["tasil_uncertain_l1", "bc_uncertain_l1"]
    assert all(r.uncertain and r.l1 for r in suite.runs)
    sweep = '[sweep]\n"train.lr" = [1e-3, 2e-3]\n"train.weight_decay" = [0.0, 1e-2]\n'
    assert load_suite(_write(tmp_path, f'name = "x"\npolicies = ["tasil"]\n{sweep}')).figure["x"] == "train.lr"
    given = load_suite(_write(tmp_path, f'name = "x"\npolicies = ["tasil"]\n{sweep}[figure]\nx = "train.weight_decay"\n'))
    assert given.figure["x"] == "train.weight_decay"
    plain = load_suite(_write(tmp_path, 'name = "x"\npolicies = ["tasil"]\n[settings]\ntrain = { rho = 0.05 }\n'))
    assert plain.settings["train"]["rho"] == 0.05


def test_a_sweep_is_the_full_grid_of_its_values(tmp_path):
    """Two swept keys of 2 and 3 values: 6 points, each pair once, and each point's settings carry its values."""
    import itertools

    (tmp_path / "s.toml").write_text('name = "x"\npolicies = ["tasil"]\n[sweep]\n"train.lr" = [1e-3, 2e-3]\n'
                                     '"uncertainty.amplitude_scale" = [0.5, 1.0, 1.5]\n')
    suite = load_suite(tmp_path / "s.toml")
    points = suite.points()
    assert len(points) == 6
    assert {(p["train.lr"], p["uncertainty.amplitude_scale"]) for p in points} == set(
        itertools.product([1e-3, 2e-3], [0.5, 1.0, 1.5]))
    for p in points:
        settings = suite.settings_at(p)
        assert (settings["train"]["lr"], settings["uncertainty"]["amplitude_scale"]) == (
            p["train.lr"], p["uncertainty.amplitude_scale"])


def test_unknown_suite_name_lists_the_known_ones():
    with pytest.raises(ConfigError, match="known: .*paper"):
        load_suite("no_such_suite")


def test_bench_cli_errors_before_work(tmp_path, capsys):
    p = _write(tmp_path, 'name = "x"\npolicies = ["tasil"]\nn = 0\n')
    assert main(["bench", str(p), "--out", str(tmp_path / "out")]) == 2
    assert "positive integer" in capsys.readouterr().err and not (tmp_path / "out").exists()
    assert main(["bench", "paper", "--out", str(tmp_path / "out"), "--n", "0"]) == 2
    assert "--n must be a positive integer, got 0" in capsys.readouterr().err
    assert main(["bench", "paper", "--out", str(tmp_path / "out"), "--set", "train.lr=-1"]) == 2
    assert main(["bench", "paper", "--out", str(tmp_path / "out"), "--seed", "-1"]) == 2
    assert "--seed must be a non-negative integer" in capsys.readouterr().err
    # a setting on top of the suite must not replace a swept parameter (every row would be mislabelled)
    assert main(["bench", "uncertainty_sweep", "--out", str(tmp_path / "out"),
                 "--set", "uncertainty.amplitude_scale=1.0"]) == 2
    assert "which the suite sweeps" in capsys.readouterr().err
    # nor the method, nor the rho that the paper suite calibrates (the summary would record a value that did not run)
    assert main(["bench", "paper", "--out", str(tmp_path / "out"), "--set", "train.rho=0.05"]) == 2
    assert "sets train.rho, which is not used: calibrate = true computes it" in capsys.readouterr().err
    assert main(["bench", "paper", "--out", str(tmp_path / "out"), "--set", "train.method=bc"]) == 2
    assert "sets train.method" in capsys.readouterr().err
    assert main(["bench", "paper", "--out", str(tmp_path / "out"), "--set", "demos.seed=5"]) == 2
    assert "--set / --config sets demos.seed, which is not used" in capsys.readouterr().err
    assert main(["bench", "paper", "--out", str(tmp_path / "out"), "--set", "reproduce.n=5"]) == 2
    assert "sets [reproduce], which is not used" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_tiny_sweep_runs_end_to_end(tmp_path, monkeypatch):
    p = _write(tmp_path, """
name = "tiny"
plants = ["linear"]
n = 4
training_seeds = [0, 1]
policies = ["bc", "tasil"]
conditions = ["nominal", "uncertain_l1"]
calibrate = false
eval_seed = 3
[sweep]
"uncertainty.amplitude_scale" = [0.5, 2.0]
[figure]
metrics = ["violation_rate", "imitation_gap_mean"]
[settings]
train = { iterations = 20, rho_a = 0.03 }
timing = { horizon = 2.0 }
demos = { n_rollouts = 2, steps = 20 }
""")
    out = tmp_path / "out"
    from drsil_mj.presentation import figures

    drawn = []
    real = figures.sweep_figure
    monkeypatch.setattr(figures, "sweep_figure", lambda rows, x, m, **kw: drawn.append(kw) or real(rows, x, m, **kw))
    assert main(["bench", str(p), "--out", str(out), "--seed", "0", "--n", "3", "--set", "train.lr=0.002"]) == 0
    assert drawn[0]["group_key"] == "case"  # two conditions: a line per (method, condition), not one per method
    summary = json.loads((out / "summary.json").read_text())
    rows = summary["cases"]
    assert len(rows) == 2 * 2 * 2 * 2  # points x seeds x (method, condition) pairs x plants(1)
    assert {r["uncertainty.amplitude_scale"] for r in rows} == {0.5, 2.0} and {r["seed"] for r in rows} == {0, 1}
    assert {r["metrics"]["seed"] for r in rows} == {0}  # --seed 0 replaced the suite's eval_seed = 3
    assert {r["metrics"]["n_rollouts"] for r in rows} == {3}  # and --n 3 the suite's n = 4
    assert summary["config"]["eval_seed"] == 0 and summary["config"]["overrides"] == {"train": {"lr": 0.002}}
    command = json.loads((out / "provenance.json").read_text())["command"]
    assert command.startswith("drsil-mj bench ") and command.endswith("--seed 0 --n 3 --set train.lr=0.002")
    assert (out / "tiny.png").is_file() and (out / "summary.csv").is_file()
    # Each table row says which training seed and sweep point it is; the CSV's columns are unique.
    head = (out / "summary.md").read_text().splitlines()[0]
    assert head.startswith("| plant | case | seed | uncertainty.amplitude_scale | ")
    cols = (out / "summary.csv").read_text().splitlines()[0].split(",")
    assert len(cols) == len(set(cols)) and "eval_seed" in cols and "seed" in cols
    # Training is shared by the evaluation-only sweep: one run per method and seed.
    stages = [d.name for d in (tmp_path / ".cache" / "out").iterdir()]
    assert sum(n.startswith("train-") for n in stages) == 2 * 2


def test_the_suites_live_in_benchmarks_and_ship_with_an_install(tmp_path):
    assert SUITES_DIR.name == "benchmarks" and (SUITES_DIR / "paper.toml").is_file()
    # a regular install (no source tree) finds the copies that pyproject's data-files put under <prefix>/share
    source, installed = tmp_path / "src" / "benchmarks", tmp_path / "share" / "drsil-mj" / "benchmarks"
    assert suites_dir(source, installed) == source  # neither exists: the source path, for the error to name
    installed.mkdir(parents=True)
    assert suites_dir(source, installed) == installed
    source.mkdir(parents=True)
    (source / "paper.toml").write_text("")
    assert suites_dir(source, installed) == source
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    shipped = pyproject["tool"]["setuptools"]["data-files"]["share/drsil-mj/benchmarks"]
    assert sorted(shipped) == sorted(f"benchmarks/{f.name}" for f in SUITES_DIR.glob("*.toml"))


def test_a_tiny_tradeoff_suite(tmp_path):
    p = _write(tmp_path, """
name = "tiny_rho"
plants = ["linear"]
n = 4
training_seeds = [0]
policies = ["drs-tasil"]
conditions = ["uncertain_l1"]
calibrate = false
[sweep]
"train.rho" = [0.0, 0.04]
"train.safety_weight" = [0.3, 0.6]
[figure]
x = "train.rho"
kind = "tradeoff"
metrics = ["imitation_gap_mean", "violation_rate"]
[settings]
train = { iterations = 10, rho_a = 0.03 }
timing = { horizon = 2.0 }
demos = { n_rollouts = 2, steps = 20 }
""")
    out = tmp_path / "out"
    assert main(["bench", str(p), "--out", str(out)]) == 0
    rows = json.loads((out / "summary.json").read_text())["cases"]
    assert {(r["train.rho"], r["train.safety_weight"]) for r in rows} == {(a, b) for a in (0.0, 0.04) for b in (0.3, 0.6)}
    assert {round(r["rho_L"], 6) for r in rows} == {0.03, 0.07}
    assert (out / "tiny_rho.png").is_file()


def test_an_interrupted_bench_leaves_the_earlier_results_whole(tmp_path, monkeypatch):
    p = _write(tmp_path, """
name = "tiny_stop"
plants = ["linear"]
n = 3
training_seeds = [0]
policies = ["bc"]
conditions = ["nominal"]
calibrate = false
[settings]
train = { iterations = 5 }
timing = { horizon = 2.0 }
demos = { n_rollouts = 2, steps = 20 }
""")
    out = tmp_path / "out"
    assert main(["bench", str(p), "--out", str(out)]) == 0
    before = (out / "summary.json").read_bytes()
    from drsil_mj.presentation import figures

    def interrupted(*args, **kwargs):  # Ctrl-C while the new report is being written
        raise KeyboardInterrupt

    monkeypatch.setattr(figures, "save", interrupted)
    assert main(["bench", str(p), "--out", str(out), "--seed", "1"]) == 130
    assert (out / "summary.json").read_bytes() == before  # the earlier results, whole
    assert not [q for q in tmp_path.rglob("*") if ".tmp-" in q.name or ".old-" in q.name]


def test_a_sweep_point_leaves_the_suite_s_settings_alone_and_a_suite_file_needs_no_suffix(tmp_path):
    """settings_at copies each section before setting the point's value (else the first point's value would be in
    the suite's own [settings] for every later point); a suite file is found by its path without '.toml' too."""
    text = 'name = "x"\npolicies = ["tasil"]\n[settings]\ntrain = { lr = 2e-3 }\n[sweep]\n"train.weight_decay" = [0.0, 0.1]\n'
    suite = load_suite(_write(tmp_path, text, name="my_suite"))
    first, second = (suite.settings_at(p) for p in suite.points())
    assert first["train"] == {"lr": 2e-3, "weight_decay": 0.0} and second["train"] == {"lr": 2e-3, "weight_decay": 0.1}
    assert suite.settings == {"train": {"lr": 2e-3}}


def test_overrides_of_other_fields_of_a_swept_section_are_accepted(tmp_path):
    """Only the swept parameter itself may not be overridden: another field of its section may."""
    from drsil_mj.suites import check_overrides

    suite = load_suite(_write(tmp_path, 'name = "x"\npolicies = ["tasil"]\nplants = ["linear"]\n[sweep]\n'
                                        '"uncertainty.amplitude_scale" = [0.5, 2.0]\n'))
    check_overrides(suite, {"uncertainty": {"n_sinusoids": 3}})
    with pytest.raises(ConfigError, match="which the suite sweeps"):
        check_overrides(suite, {"uncertainty": {"amplitude_scale": 1.0}})


def test_bench_trains_the_robust_methods_with_each_seeds_calibrated_rho(tmp_path, monkeypatch, valid_metrics):
    """run_suite's orchestration, on stand-in stages (no training): each training seed's TaSIL is calibrated,
    its rho goes to the robust methods only, and the paper figure shows the first training seed's policies."""
    from drsil_mj import pipeline, suites
    from drsil_mj.learning import checkpoint
    from drsil_mj.learning.train import TrainConfig

    trained, figures = [], {}

    class Stages:  # Experiment's interface, recording what run_suite asks of it
        def __init__(self, cfg, stages, log=print):
            self.cfg = cfg

        def demos(self, seed):
            return ("demos", seed)

        def train(self, train_cfg, demos, seed, name="train"):
            assert demos == ("demos", seed)
            trained.append((train_cfg.method, train_cfg.rho, seed))
            return f"{train_cfg.method}@{seed}", tmp_path / f"{train_cfg.method}-{seed}" / "run"

        def calibrate(self, policy, run, demos, seed, rho_config=None):
            assert policy == f"tasil@{seed}"
            return {"rho": 0.1 * (seed + 1)}

        def evaluate(self, policy, run, case, *, plant, n, seed, **kw):
            return SimpleNamespace(policy=policy, metrics=valid_metrics(n, seed))

    monkeypatch.setattr(pipeline, "Experiment", Stages)
    monkeypatch.setattr(checkpoint, "load_run_config", lambda d: {})
    monkeypatch.setattr(suites, "_suite_figures", lambda tmp, suite, rows, first, task: figures.update(first))
    p = _write(tmp_path, 'name = "x"\nplants = ["linear"]\nn = 2\ntraining_seeds = [0, 1]\n'
                         'policies = ["tasil", "drs-tasil"]\nconditions = ["uncertain_l1"]\n')
    summary = suites.run_suite(load_suite(p), out=tmp_path / "out", log=lambda m: None, command="drsil-mj bench x")
    rho = TrainConfig().rho
    assert trained == [("tasil", rho, 0), ("tasil", rho, 0), ("drs-tasil", 0.1, 0),  # the calibration's TaSIL first
                       ("tasil", rho, 1), ("tasil", rho, 1), ("drs-tasil", 0.2, 1)]
    assert [(r["case"], r["seed"]) for r in summary["cases"]] == [
        ("tasil_uncertain_l1", 0), ("drs-tasil_uncertain_l1", 0), ("tasil_uncertain_l1", 1),
        ("drs-tasil_uncertain_l1", 1)]
    assert {case: ev.policy for case, ev in figures["linear"].items()} == {  # Fig. 1's, under the paper's names
        "tasil_l1_uncertain": "tasil@0", "drs_tasil_l1_uncertain": "drs-tasil@0"}
    assert json.loads((tmp_path / "out" / "summary.json").read_text()) == summary


def test_a_sweep_over_one_condition_draws_a_line_per_method(tmp_path, monkeypatch):
    """Several methods under one condition: the lines are grouped by method (by case only with several conditions)."""
    from drsil_mj.presentation import figures
    from drsil_mj.suites import _suite_figures

    drawn = []
    monkeypatch.setattr(figures, "sweep_figure", lambda rows, x, metrics, **kw: drawn.append(kw))
    monkeypatch.setattr(figures, "save", lambda fig, path: None)
    text = ('name = "x"\nplants = ["linear"]\npolicies = ["bc", "tasil"]\nconditions = ["uncertain_l1"{}]\n'
            '[sweep]\n"uncertainty.amplitude_scale" = [0.5, 2.0]\n')
    _suite_figures(tmp_path, load_suite(_write(tmp_path, text.format(""))), [], {}, None)
    _suite_figures(tmp_path, load_suite(_write(tmp_path, text.format(', "uncertain"'))), [], {}, None)
    assert [kw["group_key"] for kw in drawn] == ["method", "case"]


def test_the_bench_verb_hands_its_flags_to_run_suite(tmp_path, monkeypatch):
    """`drsil-mj bench`'s flags reach run_suite() (itself stood in): --n and --seed replace the suite's n and
    eval_seed, --config and --set are merged into its overrides, --out defaults to results/bench/<suite name>,
    --cache and the command line are passed on."""
    import drsil_mj.suites as su

    calls = []
    monkeypatch.setattr(su, "run_suite", lambda suite, **kw: calls.append((suite, kw)))
    cfg = tmp_path / "s.toml"
    cfg.write_text("[train]\nlr = 0.002\n[timing]\nhorizon = 2.0\n")
    args = ["bench", "paper", "--n", "3", "--seed", "9", "--config", str(cfg), "--set", "timing.horizon=3.0",
            "--cache", str(tmp_path / "c")]
    assert main(args) == 0
    ((suite, kw),) = calls
    assert suite.name == "paper" and (suite.n, suite.eval_seed) == (3, 9)
    assert kw["overrides"] == {"train": {"lr": 0.002}, "timing": {"horizon": 3.0}}  # --set over --config
    assert kw["out"] == "results/bench/paper" and kw["cache"] == str(tmp_path / "c")
    assert kw["command"] == "drsil-mj " + " ".join(args)
    calls.clear()
    assert main(["bench", "rho_sweep", "--out", str(tmp_path / "o")]) == 0
    ((suite, kw),) = calls
    assert suite == su.load_suite("rho_sweep") and kw["out"] == str(tmp_path / "o") and kw["cache"] is None


def test_bench_merges_overrides_over_the_suite_and_runs_each_row_on_its_plant_and_condition(tmp_path, monkeypatch,
                                                                                              valid_metrics):
    """run_suite on stand-in stages: --set / --config win over the suite's [settings]; each row is evaluated on
    its own plant and under its own condition ("uncertain" without L1-DRAC); a suite of non-robust methods
    calibrates nothing (and so accepts a train.rho given on top)."""
    from drsil_mj import pipeline, suites
    from drsil_mj.learning import checkpoint

    built, calls = [], []

    class Stages:
        def __init__(self, cfg, stages, log=print):
            self.cfg = cfg
            built.append(cfg)

        def demos(self, seed):
            return ("demos", seed)

        def train(self, train_cfg, demos, seed, name="train"):
            calls.append(("train", train_cfg.method, train_cfg.iterations, train_cfg.rho))
            return train_cfg.method, tmp_path / train_cfg.method / "run"

        def calibrate(self, *a, **kw):
            calls.append(("calibrate",))
            return {"rho": 0.5}

        def evaluate(self, policy, run, case, *, plant, n, seed, **kw):
            calls.append(("evaluate", policy, case.name, case.uncertain, case.l1, plant))
            return SimpleNamespace(metrics=valid_metrics(n, seed))

    monkeypatch.setattr(pipeline, "Experiment", Stages)
    monkeypatch.setattr(checkpoint, "load_run_config", lambda d: {})
    monkeypatch.setattr(suites, "_suite_figures", lambda *a: None)
    p = _write(tmp_path, 'name = "x"\nplants = ["linear", "mujoco"]\nn = 2\ntraining_seeds = [0]\n'
                         'policies = ["tasil"]\nconditions = ["nominal", "uncertain"]\n'
                         '[settings]\ntrain = { iterations = 20, lr = 2e-3 }\n')
    suite = load_suite(p)
    assert [(r.name, r.uncertain, r.l1) for r in suite.runs] == [("tasil_nominal", False, False),
                                                                  ("tasil_uncertain", True, False)]
    summary = suites.run_suite(suite, out=tmp_path / "out", log=lambda m: None,
                               overrides={"train": {"iterations": 5, "rho": 0.07}})
    (cfg,) = built
    assert (cfg["train"].iterations, cfg["train"].lr, cfg["train"].rho) == (5, 2e-3, 0.07)  # --set over [settings]
    assert calls == [("train", "tasil", 5, 0.07), ("evaluate", "tasil", "tasil_nominal", False, False, "linear"),
                     ("evaluate", "tasil", "tasil_nominal", False, False, "mujoco"),
                     ("train", "tasil", 5, 0.07), ("evaluate", "tasil", "tasil_uncertain", True, False, "linear"),
                     ("evaluate", "tasil", "tasil_uncertain", True, False, "mujoco")]  # no calibration
    assert [(r["case"], r["plant"]) for r in summary["cases"]] == [
        ("tasil_nominal", "linear"), ("tasil_nominal", "mujoco"), ("tasil_uncertain", "linear"),
        ("tasil_uncertain", "mujoco")]
    # each row names its condition in its own keys, and so does the CSV (one column per key)
    assert [(r["method"], r["uncertain"], r["l1"], r["augmentation"]) for r in summary["cases"]] == \
        [("tasil", False, False, None)] * 2 + [("tasil", True, False, None)] * 2
    header, *lines = (tmp_path / "out" / "summary.csv").read_text().splitlines()
    cols = header.split(",")
    assert [dict(zip(cols, ln.split(",")))["uncertain"] for ln in lines] == ["False", "False", "True", "True"]
    assert {dict(zip(cols, ln.split(",")))["augmentation"] for ln in lines} == {""}


def test_overrides_are_checked_where_they_run(tmp_path, monkeypatch):
    """check_overrides: a calibrating robust suite refuses a rho.coordinates that train's rho_a cannot be added
    to; a suite of non-robust methods calibrates nothing and takes train.rho; the rigid body's backend is checked
    (before any work) only for a suite that runs it."""
    from drsil_mj.plant import mujoco
    from drsil_mj.suites import check_overrides

    robust = load_suite(_write(tmp_path, 'name = "x"\nplants = ["linear"]\npolicies = ["drs-tasil"]\n'))
    with pytest.raises(ConfigError, match="rho.coordinates = 'full' needs train.rho_a_components"):
        check_overrides(robust, {"rho": {"coordinates": "full"}})
    check_overrides(robust, {"rho": {"coordinates": "full"}, "train": {"rho_a_components": "state"}})
    plain = load_suite(_write(tmp_path, 'name = "x"\nplants = ["linear"]\npolicies = ["bc", "tasil"]\n'))
    check_overrides(plain, {"train": {"rho": 0.05}, "rho": {"coordinates": "full"}})

    def no_backend(config):
        raise ConfigError("no backend")

    monkeypatch.setattr(mujoco, "check_backend", no_backend)
    check_overrides(plain, {})
    rigid = load_suite(_write(tmp_path, 'name = "x"\nplants = ["mujoco"]\npolicies = ["tasil"]\n'))
    with pytest.raises(ConfigError, match="no backend"):
        check_overrides(rigid, {})


def test_the_figures_of_a_suite_group_by_the_other_swept_keys_and_fig1_needs_a_paper_case(tmp_path, monkeypatch):
    """A two-key sweep's lines are split by the key not on the x axis; without a sweep, Fig. 1 is drawn only
    for a suite that runs one of the paper's cases."""
    from drsil_mj.presentation import figures
    from drsil_mj.suites import _suite_figures

    drawn, saved = [], []
    monkeypatch.setattr(figures, "sweep_figure", lambda rows, x, metrics, **kw: drawn.append(kw))
    monkeypatch.setattr(figures, "seeds_figure", lambda *a, **kw: None)
    monkeypatch.setattr(figures, "paper_figure", lambda *a, **kw: None)
    monkeypatch.setattr(figures, "save", lambda fig, path: saved.append(Path(path).name))
    two = load_suite(_write(tmp_path, 'name = "x"\nplants = ["linear"]\npolicies = ["tasil"]\n[sweep]\n'
                                      '"train.lr" = [1e-3, 2e-3]\n"train.weight_decay" = [0.0, 1e-2]\n'))
    _suite_figures(tmp_path, two, [], {}, None)
    assert drawn[0]["group_keys"] == ["train.weight_decay"]
    for runs, names in (('policies = ["bc"]\nconditions = ["nominal"]', ["x.png"]),
                        ('cases = ["tasil_nominal"]', ["x.png", "fig1_linear.png"])):
        saved.clear()
        suite = load_suite(_write(tmp_path, f'name = "x"\nplants = ["linear"]\n{runs}\n'))
        _suite_figures(tmp_path, suite, [], {"linear": {r.name: None for r in suite.runs}}, None)
        assert saved == names


def test_a_directory_named_like_a_shipped_suite_does_not_hide_it(tmp_path, monkeypatch):
    """`drsil-mj bench paper` from a folder that holds a `paper/` directory (e.g. `results/`, where reproduce
    writes `results/paper/`) runs the shipped suite; a directory is never read as a suite file."""
    (tmp_path / "paper").mkdir()
    (tmp_path / "mine").mkdir()
    (tmp_path / "dir.toml").mkdir()
    monkeypatch.chdir(tmp_path)
    assert load_suite("paper").path == SUITES_DIR / "paper.toml"
    with pytest.raises(ConfigError, match=r"unknown suite 'mine' \(mine is a directory, not a suite file\); known"):
        load_suite("mine")
    with pytest.raises(ConfigError, match="dir.toml is a directory, not a file"):
        load_suite("dir.toml")


_OBSERVER = OBSERVER_SOURCE


def test_a_suite_runs_your_controller_as_a_condition_beside_l1_drac(tmp_path):
    """[augmentations] names a controller (a FILE.py relative to the suite file); its conditions run beside
    L1-DRAC's on the same trained policy, the rows named by case; its evaluations are cached under its source's
    sha256 (a rerun reuses them, an edit of the file runs them again)."""
    from drsil_mj import user_code
    from drsil_mj.suites import load_suite, run_suite

    (tmp_path / "ctl").mkdir()
    (tmp_path / "ctl" / "observer_suite.py").write_text(_OBSERVER)
    p = _write(tmp_path, """
name = "mine"
plants = ["linear"]
n = 3
training_seeds = [0]
policies = ["bc"]
conditions = ["uncertain", "uncertain_l1", "uncertain_observer"]
calibrate = false
[augmentations]
observer = "ctl/observer_suite.py:Observer"
[settings]
train = { iterations = 20, rho_a = 0.03 }
timing = { horizon = 2.0 }
demos = { n_rollouts = 2, steps = 20 }
""")
    suite = load_suite(p)
    assert [(r.name, r.l1, r.augmentation) for r in suite.runs] == [
        ("bc_uncertain", False, None), ("bc_uncertain_l1", True, None),
        ("bc_uncertain_observer", False, f"{(tmp_path / 'ctl' / 'observer_suite.py').resolve()}:Observer")]
    logs = []
    kw = dict(out=tmp_path / "out", cache=tmp_path / "cache", log=logs.append)
    summary = run_suite(suite, **kw)
    gap = {r["case"]: r["metrics"]["imitation_gap_mean"]["value"] for r in summary["cases"]}
    assert {r["case"]: (r["l1"], r["augmentation"]) for r in summary["cases"]} == {
        "bc_uncertain": (False, None), "bc_uncertain_l1": (True, None),
        "bc_uncertain_observer": (False, "Observer")}  # by its NAME, as the pipeline keys its stages
    (recorded,) = summary["config"]["augmentations"].items()
    assert recorded[0] == "bc_uncertain_observer" and recorded[1]["spec"] == suite.runs[2].augmentation
    assert len(recorded[1]["sha256"]) == 64
    # measured: uncertain 0.816, L1-DRAC 0.790, observer 0.774 m (a BC policy of 20 iterations)
    assert gap["bc_uncertain_observer"] < gap["bc_uncertain"] and gap["bc_uncertain_l1"] < gap["bc_uncertain"]
    assert sum("evaluating" in line for line in logs) == 3
    logs.clear()
    again = run_suite(suite, **kw)["cases"]
    assert not any("evaluating" in line for line in logs)  # every stage reused
    assert {r["case"]: r["metrics"]["imitation_gap_mean"]["value"] for r in again} == gap
    # the suite and its controller moved elsewhere (or run from another directory): the same stages, keyed by the
    # controller's name and source, not its path
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(tmp_path / "ctl", moved / "ctl")
    shutil.copy(p, moved / "s.toml")
    logs.clear()
    assert {r["case"]: r["metrics"]["imitation_gap_mean"]["value"]
            for r in run_suite(load_suite(moved / "s.toml"), **kw)["cases"]} == gap
    assert not any("evaluating" in line for line in logs)
    src = tmp_path / "ctl" / "observer_suite.py"
    src.write_text(src.read_text().replace("GAIN_A = 0.9", "GAIN_A = 0.5"))
    user_code._USER_FILES.clear()  # as a new process, which loads the edited file
    del sys.modules["observer_suite"]
    logs.clear()
    edited = {r["case"]: r["metrics"]["imitation_gap_mean"]["value"] for r in run_suite(suite, **kw)["cases"]}
    assert [ln for ln in logs if "evaluating" in ln] == ["  evaluating bc_uncertain_observer on linear (3 rollouts)"]
    assert edited["bc_uncertain_observer"] != gap["bc_uncertain_observer"]
    assert edited["bc_uncertain"] == gap["bc_uncertain"]


@pytest.mark.parametrize("table, conditions, fragment", [
    ('observer = "nope.py:Observer"', '["uncertain_observer"]', "nope.py is not a file"),
    ('observer = "ctl.py:Missing"', '["uncertain_observer"]', "has no 'Missing'"),
    ('observer = "ctl.py:NOT_A_FACTORY"', '["uncertain_observer"]', "augmentation must be a factory"),
    ('observer = 3', '["uncertain_observer"]', 'must be "FILE.py:NAME" or "MODULE:NAME", got 3'),
    ('l1 = "ctl.py:Observer"', '["uncertain_l1"]', "and not begin with 'l1'"),
    ('l1_fast = "ctl.py:Observer"', '["uncertain_l1_fast"]', "and not begin with 'l1'"),
    ('a = "ctl.py:Observer"\nb = "./ctl.py:Observer"', '["uncertain_a", "uncertain_b"]',
     "names the controller of augmentations.a again"),
    ('a = "ctl.py:Observer"\nb = "ctl.py:NotCtl"', '["uncertain_a", "uncertain_b"]',
     "NotCtl lacks reset, input, update"),
    ('a = "ctl.py:Observer"\nb = "ctl.py:Observer2"', '["uncertain_a"]', "'b' run in no condition"),
    ('observer = "ctl.py:Observer"', '["uncertain_l1"]', "'observer' run in no condition"),
    ('observer = "ctl.py:Observer"', '["uncertain_other"]', "unknown condition 'uncertain_other'"),
])
def test_a_suite_refuses_a_wrong_controller_before_any_work(tmp_path, table, conditions, fragment):
    from drsil_mj.suites import load_suite

    (tmp_path / "ctl.py").write_text(_OBSERVER + "\nNOT_A_FACTORY = 3\nObserver2 = Observer\n\n\nclass NotCtl:\n"
                                                 "    def __init__(self, model, n, plant):\n        pass\n")
    p = _write(tmp_path, f"""
name = "bad"
policies = ["bc"]
conditions = {conditions}
[augmentations]
{table}
""")
    with pytest.raises(ConfigError, match=re.escape(fragment)):
        load_suite(p)


def test_a_suites_paper_conditions_draw_fig1_under_the_papers_names(tmp_path, monkeypatch):
    """policies = ["tasil"] with conditions uncertain and uncertain_l1 are the paper's tasil_uncertain and
    tasil_l1_uncertain: Fig. 1 gets them under those names (its L1-DRAC panel was left "not run")."""
    from drsil_mj.presentation import figures
    from drsil_mj.suites import load_suite, run_suite

    p = _write(tmp_path, """
name = "fig"
plants = ["linear"]
n = 2
training_seeds = [0]
policies = ["tasil"]
conditions = ["uncertain", "uncertain_l1"]
calibrate = false
[settings]
train = { iterations = 5, rho_a = 0.03 }
timing = { horizon = 1.0 }
demos = { n_rollouts = 2, steps = 10 }
""")
    drawn = []
    real = figures.paper_figure
    monkeypatch.setattr(figures, "paper_figure", lambda evs, *a, **kw: drawn.append(sorted(evs)) or real(evs, *a, **kw))
    run_suite(load_suite(p), out=tmp_path / "out", cache=tmp_path / "cache", log=lambda line: None)
    assert drawn == [["tasil_l1_uncertain", "tasil_uncertain"]]
