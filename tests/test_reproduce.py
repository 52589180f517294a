"""reproduce: the paper's qualitative claims on both plants, the summary schema, determinism, atomicity.

The claims (paper, Section IV and Fig. 1), from one seeded run of the pipeline with N = 50 rollouts
per case and the defaults otherwise (training 1000 iterations, calibrated rho_L):

1. TaSIL on the nominal system follows the circle: a small imitation gap;
2. with uncertainty the gap grows;
3. with L1-DRAC it shrinks again;
4. DRS-TaSIL + L1-DRAC has a lower violation rate than the other two uncertain cases, below delta_s;
   and away from the unsafe corner (the bottom-left quadrant, >= 0.8 m from the unsafe set) it follows
   the circle about as closely as TaSIL + L1-DRAC: cross-track error within 2x (measured 1.5x on the linear
   plant and 1.7x on the rigid body in the reference run; 2x leaves room for the spread over rollouts at N = 50).

What does not hold, on either plant: the issue's "imitation gap away from the unsafe corner stays close to
TaSIL + L1" in its time-synchronized sense. The reference run (results/paper, N = 100) measures
imitation_gap_far_mean 0.575 vs 0.085 m on the linear plant and 0.627 vs 0.080 m on the rigid body: the
expert's phase has no restoring force, so the arc lost near the corner stays lost (README, "What does not
match, and why"). The test records that it fails (by more than 3x), so that a change that made it hold
would show here and in the README. The same claims, and the same failure, hold on the rigid body.
"""

import json
import math
from pathlib import Path

import jsonschema
import pytest

from drsil_mj.config import ConfigError
from drsil_mj.evaluation.summary import SUMMARY_SCHEMA, validate_summary
from drsil_mj.presentation.cli import main


def _cases(summary, plant):
    return {c["case"]: c["metrics"] for c in summary["cases"] if c["plant"] == plant}


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "paper"
    assert main(["reproduce", "--out", str(out), "--n", "50", "--set", "reproduce.n_bootstrap=200"]) == 0
    return out, json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("plant", ["linear", "mujoco"])
def test_the_papers_qualitative_claims(paper, plant):
    _, summary = paper
    m = _cases(summary, plant)
    v = {case: {k: m[case][k]["value"] for k in m[case] if isinstance(m[case][k], dict)} for case in m}
    print(f"\n{plant}: " + "; ".join(
        f"{case}: gap {x['imitation_gap_mean']:.4f}, violation {x['violation_rate']:.2f}, far tracking "
        f"{x['tracking_rmse_far']:.4f}, far gap {x['imitation_gap_far_mean']:.4f}" for case, x in v.items()))
    nominal, unc, l1, drs = (v[c] for c in ("tasil_nominal", "tasil_uncertain", "tasil_l1_uncertain",
                                            "drs_tasil_l1_uncertain"))
    assert all(x["diverged_rate"] == 0.0 for x in v.values())
    assert nominal["imitation_gap_mean"] < 0.03  # 1. (m)
    assert unc["imitation_gap_mean"] > 3 * nominal["imitation_gap_mean"]  # 2.
    assert l1["imitation_gap_mean"] < 0.8 * unc["imitation_gap_mean"]  # 3.
    delta_s = summary["config"]["train_drs_tasil"]["delta_s"]
    assert drs["violation_rate"] < min(unc["violation_rate"], l1["violation_rate"])  # 4.
    assert drs["violation_rate"] < delta_s
    assert drs["tracking_rmse_far"] < 2.0 * l1["tracking_rmse_far"]
    # the time-synchronized gap there does not stay close (module docstring; README): recorded, not claimed
    assert drs["imitation_gap_far_mean"] > 3.0 * l1["imitation_gap_far_mean"]


def test_summary_schema_and_report_files(paper):
    out, summary = paper
    validate_summary(summary)
    jsonschema.validate(summary, SUMMARY_SCHEMA)  # the published JSON Schema, by a standard validator
    assert {(c["plant"], c["case"]) for c in summary["cases"]} == {
        (p, c) for p in ("linear", "mujoco")
        for c in ("tasil_nominal", "tasil_uncertain", "tasil_l1_uncertain", "drs_tasil_l1_uncertain")}
    for name in ("summary.csv", "summary.md", "fig1_linear.png", "fig1_mujoco.png", "time_linear.png",
                 "time_mujoco.png", "plants.png", "provenance.json", "timings.json"):
        assert (out / name).is_file(), name
    cal = summary["config"]["calibration"]
    rho_L = summary["config"]["rho_L"]
    assert cal["rho"] > 0 and math.isclose(rho_L["rho_L"], rho_L["rho"] + rho_L["rho_a"])
    assert math.isclose(rho_L["rho"], cal["rho"])
    # the calibration ran at reproduce.rho's sizes (not the rho section's larger defaults)
    from drsil_mj.reproduce import ReproduceConfig
    (stage,) = (out.parent / ".cache" / out.name).glob("calibrate-*/stage.json")
    assert json.loads(stage.read_text())["inputs"]["rho"] == ReproduceConfig().rho.to_dict()
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["command"].startswith("drsil-mj reproduce") and "torch" in prov["versions"]
    assert not list(out.parent.glob(".paper.tmp-*"))


def test_the_committed_reference_summary_follows_the_schema():
    summary = json.loads((Path(__file__).parents[1] / "results" / "paper" / "summary.json").read_text())
    validate_summary(summary)
    jsonschema.validate(summary, SUMMARY_SCHEMA)


def test_schema_rejects_what_it_should(valid_metrics):
    good = {"cases": [{"plant": "linear", "case": "x", "metrics": valid_metrics(3, 0)}], "config": {}}
    validate_summary(good)
    jsonschema.validate(good, SUMMARY_SCHEMA)
    bad = json.loads(json.dumps(good))
    del bad["cases"][0]["metrics"]["violation_rate"]
    with pytest.raises(ValueError, match="missing metric 'violation_rate'"):
        validate_summary(bad)
    with pytest.raises(jsonschema.ValidationError, match="violation_rate"):
        jsonschema.validate(bad, SUMMARY_SCHEMA)
    bad = json.loads(json.dumps(good))
    bad["cases"][0]["plant"] = "gazebo"
    with pytest.raises(ValueError, match="plant"):
        validate_summary(bad)
    with pytest.raises(jsonschema.ValidationError, match="gazebo"):
        jsonschema.validate(bad, SUMMARY_SCHEMA)
    bad = json.loads(json.dumps(good))
    bad["cases"][0]["metrics"]["seed"] = 0.5
    with pytest.raises(ValueError, match="seed"):
        validate_summary(bad)
    with pytest.raises(jsonschema.ValidationError, match="integer"):
        jsonschema.validate(bad, SUMMARY_SCHEMA)
    bad = json.loads(json.dumps(good))
    bad["cases"][0]["metrics"]["n_diverged"] = True  # a bool is no count (Python's bool is an int)
    with pytest.raises(ValueError, match=r"n_diverged: must be an integer, got True"):
        validate_summary(bad)
    for v in (math.nan, math.inf):  # Python's json writes and reads both; JSON Schema's "number" accepts them
        bad = json.loads(json.dumps(good))
        bad["cases"][0]["metrics"]["tracking_rmse"]["value"] = v
        with pytest.raises(ValueError, match="tracking_rmse: value and ci95 must be finite numbers"):
            validate_summary(bad)
    bad = json.loads(json.dumps(good))
    bad["cases"][0]["metrics"]["tracking_rmse"]["ci95"] = [0.3, 0.1]
    with pytest.raises(ValueError, match="low > high"):
        validate_summary(bad)
    # What validate_summary refuses, the published schema refuses too (but low > high, which JSON Schema
    # cannot express): a half-null metric, an extra key in a metric, no cases, an interval of three numbers
    # (all finite and ordered), a case that is no string, a config that is no object.
    for damage in (lambda d: d["cases"][0]["metrics"]["tracking_rmse"].update(value=None),
                   lambda d: d["cases"][0]["metrics"]["tracking_rmse"].update(ci95=[None, 0.2]),
                   lambda d: d["cases"][0]["metrics"]["tracking_rmse"].update(std=0.1),
                   lambda d: d.update(cases=[]),
                   lambda d: d["cases"][0]["metrics"]["tracking_rmse"].update(ci95=[0.0, 0.1, 0.2]),
                   lambda d: d["cases"][0].update(case=3),
                   lambda d: d.update(config=[])):
        bad = json.loads(json.dumps(good))
        damage(bad)
        with pytest.raises(ValueError):
            validate_summary(bad)
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, SUMMARY_SCHEMA)
    null = json.loads(json.dumps(good))
    null["cases"][0]["metrics"]["tracking_rmse"] = {"value": None, "ci95": [None, None]}  # allowed by both
    validate_summary(null)
    jsonschema.validate(null, SUMMARY_SCHEMA)


TINY = ["--n", "6", "--plants", "linear", "--set", "train.iterations=30", "--set", "reproduce.n_bootstrap=20",
        "--set", "reproduce.rho.n_samples=20", "--set", "reproduce.rho.n_initial=1",
        "--set", "reproduce.rho.n_bootstrap=5",
        "--set", "train.rho_a_initial=2", "--set", "train.rho_a_noise=2", "--set", "timing.horizon=3.0",
        "--set", "demos.n_rollouts=2", "--set", "demos.steps=30"]


def test_same_seed_gives_an_identical_summary(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["reproduce", "--out", str(a), *TINY]) == 0
    assert main(["reproduce", "--out", str(b), "--cache", str(tmp_path / "other-cache"), *TINY]) == 0
    assert (a / "summary.json").read_bytes() == (b / "summary.json").read_bytes()
    # A rerun reuses every finished stage and writes the same summary again. It replaces the whole
    # directory, and says which files of the earlier one it did not make (a --video run's mosaic).
    (a / "mosaic.gif").write_bytes(b"from an earlier --video run")
    capsys.readouterr()
    assert main(["reproduce", "--out", str(a), *TINY]) == 0
    assert (a / "summary.json").read_bytes() == (b / "summary.json").read_bytes()
    assert not (a / "mosaic.gif").exists()
    out = capsys.readouterr().out
    assert f"replaced the earlier {a}; removed with it, as this run does not make it: mosaic.gif" in out
    assert "reproduce --video" in out


def test_an_interrupted_run_leaves_no_half_written_results(tmp_path, monkeypatch):
    out = tmp_path / "paper"
    assert main(["reproduce", "--out", str(out), *TINY]) == 0
    before = (out / "summary.json").read_bytes()
    import drsil_mj.evaluation.monte_carlo as mc

    calls = {"n": 0}
    real = mc.evaluate

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(mc, "evaluate", interrupted)
    assert main(["reproduce", "--out", str(out), "--seed", "1", *TINY]) == 130
    assert (out / "summary.json").read_bytes() == before  # the previous results are intact
    assert not [p for p in tmp_path.rglob("*") if ".tmp-" in p.name]  # no half-written stage or report
    monkeypatch.setattr(mc, "evaluate", real)
    assert main(["reproduce", "--out", str(out), "--seed", "1", *TINY]) == 0  # resumes
    config = json.loads((out / "summary.json").read_text())["config"]
    assert config["seed"] == 1 and config["demos"]["seed"] == 1  # the demonstrations as drawn (not demos.seed's 0)


def test_bad_reproduce_options_fail_before_work(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path / "x"), "--n", "0"]) == 2
    assert "n must be an integer >= 1" in capsys.readouterr().err
    assert main(["reproduce", "--out", str(tmp_path / "x"), "--set", "train.method=gail"]) == 2
    # Settings that reproduce does not read are refused (summary.json recorded them as if they had run).
    for setting, message in [("demos.seed=5", "sets demos.seed, which is not used: the demonstrations are drawn "
                                              "with the run's --seed"),
                             ("train.method=bc", "sets train.method, which is not used"),
                             ("rho.n_samples=5", "sets [rho], which is not used: reproduce sizes its calibration "
                                                 "with reproduce.rho"),
                             ("train.rho=0.05", "sets train.rho, which is not used: rho is calibrated")]:
        assert main(["reproduce", "--out", str(tmp_path / "x"), "--set", setting]) == 2
        assert message in capsys.readouterr().err, setting
    assert not (tmp_path / "x").exists()


def test_reproduce_config_validation():
    from drsil_mj.reproduce import ReproduceConfig

    with pytest.raises(ConfigError, match="plants"):
        ReproduceConfig(plants=("gazebo",))


def test_the_readme_table_is_the_committed_summary():
    """Every number of the README's results table is results/paper/summary.json's, rounded (3 decimals;
    violation rate 2; diverged as a count), so the table cannot drift from the reference it shows."""
    root = Path(__file__).parents[1]
    summary = json.loads((root / "results" / "paper" / "summary.json").read_text())
    names = {"TaSIL, nominal": "tasil_nominal", "TaSIL, uncertain": "tasil_uncertain",
             "TaSIL + L1-DRAC, uncertain": "tasil_l1_uncertain",
             "DRS-TaSIL + L1-DRAC, uncertain": "drs_tasil_l1_uncertain"}
    lines = [ln for ln in (root / "README.md").read_text().splitlines() if ln.startswith(("| linear |", "| mujoco |"))]
    assert len(lines) == 8
    for line in lines:
        cells = [c.strip().strip("*") for c in line.strip("|").split("|")]
        plant, case, gap, rate, max_v, rmse, rmse_far, diverged = cells
        m = _cases(summary, plant)[names[case]]
        value, interval = gap.split(" [")
        lo, hi = interval.rstrip("]").split(", ")
        for shown, exact, digits in ((value, m["imitation_gap_mean"]["value"], 3),
                                     (lo, m["imitation_gap_mean"]["ci95"][0], 3),
                                     (hi, m["imitation_gap_mean"]["ci95"][1], 3),
                                     (rate, m["violation_rate"]["value"], 2), (max_v, m["max_violation"]["value"], 3),
                                     (rmse, m["tracking_rmse"]["value"], 3),
                                     (rmse_far, m["tracking_rmse_far"]["value"], 3)):
            assert float(shown) == round(exact, digits), (plant, case, shown, exact)
        assert int(diverged) == m["n_diverged"]


def test_the_csv_writes_a_null_metric_as_an_empty_cell_and_numbers_exactly():
    import csv
    import io as _io

    from drsil_mj.evaluation.metrics import METRIC_KEYS
    from drsil_mj.evaluation.summary import summary_csv

    metrics = {k: {"value": 0.1 + (i + 1) / 3, "ci95": [0.05, 0.9 + i]} for i, k in enumerate(METRIC_KEYS)}
    metrics["tracking_rmse"] = {"value": None, "ci95": [None, None]}  # a horizon of 2 s or less
    d = {"cases": [{"plant": "linear", "case": "tasil_nominal", "method": "tasil", "seed": 2,
                    "metrics": {**metrics, "n_rollouts": 3, "n_diverged": 1, "seed": 0}}]}
    (row,) = csv.DictReader(_io.StringIO(summary_csv(d)))
    # a case's extra keys (a suite's method and training seed) get columns; the counts and the metrics' seed follow
    assert (row["method"], row["seed"], row["n_rollouts"], row["n_diverged"], row["eval_seed"]) == (
        "tasil", "2", "3", "1", "0")
    assert row["tracking_rmse"] == row["tracking_rmse_ci_low"] == row["tracking_rmse_ci_high"] == ""  # was "None"
    assert float(row["imitation_gap_mean"]) == metrics["imitation_gap_mean"]["value"]  # repr: every digit
    assert all(float(row[k]) == metrics[k]["value"] for k in METRIC_KEYS if k != "tracking_rmse")
    assert all((float(row[f"{k}_ci_low"]), float(row[f"{k}_ci_high"])) == tuple(metrics[k]["ci95"])
               for k in METRIC_KEYS if k != "tracking_rmse")  # low, then high


def test_the_markdown_table_shows_value_low_high_per_metric():
    from drsil_mj.evaluation.metrics import METRIC_KEYS
    from drsil_mj.evaluation.summary import markdown_table

    metrics = {k: {"value": 0.1, "ci95": [0.05, 0.2]} for k in METRIC_KEYS}
    metrics["violation_rate"] = {"value": 0.25, "ci95": [0.125, 0.5]}
    metrics["tracking_rmse"] = {"value": None, "ci95": [None, None]}
    d = {"cases": [{"plant": "mujoco", "case": "tasil_l1_uncertain", "seed": 2,
                    "metrics": {**metrics, "n_rollouts": 4, "n_diverged": 0, "seed": 0}}]}
    head, rule, row = markdown_table(d, keys=("violation_rate", "tracking_rmse", "max_violation"),
                                     columns=("seed",)).splitlines()
    assert head == "| plant | case | seed | violation_rate | tracking_rmse | max_violation |"
    assert rule == "|---|---|---|---|---|---|"  # one per header cell, or Markdown renders no table
    assert row == "| mujoco | tasil_l1_uncertain | 2 | 0.25 [0.125, 0.5] | n/a | 0.1 [0.05, 0.2] |"


def test_reproduce_accepts_no_bootstrap():
    from drsil_mj.reproduce import ReproduceConfig

    assert ReproduceConfig(n_bootstrap=0).n_bootstrap == 0  # documented ">= 0": point estimates, no intervals


def test_the_plant_comparison_is_drawn_only_for_two_plants(tmp_path, monkeypatch):
    from drsil_mj.presentation import figures
    from drsil_mj.reproduce import ReproduceConfig, _write_report

    saved = []
    for name in ("paper_figure", "time_figure", "plant_comparison_figure"):
        monkeypatch.setattr(figures, name, lambda *a, **kw: None)
    monkeypatch.setattr(figures, "save", lambda fig, path: saved.append(Path(path).name))
    summary = {"cases": [], "config": {}}
    _write_report(tmp_path, summary, {"linear": {}}, None, ReproduceConfig(plants=("linear",)), "x", print)
    assert "plants.png" not in saved and "fig1_linear.png" in saved
    saved.clear()
    _write_report(tmp_path, summary, {"linear": {}, "mujoco": {}}, None, ReproduceConfig(), "x", print)
    assert "plants.png" in saved


def test_reproduce_calibrates_with_its_rho_section_and_trains_drs_tasil_with_the_result(tmp_path, monkeypatch,
                                                                                         valid_metrics):
    """reproduce's wiring, on stand-in stages (no training): the calibration uses reproduce.rho (not the
    calibrate verb's rho section), its rho trains DRS-TaSIL, TaSIL keeps train.rho; with calibrate = false
    DRS-TaSIL gets train.rho."""
    from types import SimpleNamespace

    from drsil_mj import pipeline, reproduce as reproduce_module
    from drsil_mj.learning import checkpoint
    from drsil_mj.presentation.settings import build

    calls = []

    class Stages:
        def __init__(self, cfg, stages, log=print):
            self.cfg, self.task = cfg, cfg["task"]

        def demos(self, seed):
            return (None, None, {"demos": {"seed": seed}})

        def train(self, train_cfg, demos, seed, name="train"):
            calls.append(("train", train_cfg.method, train_cfg.rho))
            return train_cfg.method, tmp_path / name / "run"

        def calibrate(self, policy, run, demos, seed, rho_config=None):
            calls.append(("calibrate", policy, rho_config))
            return {"rho": 0.123}

        def evaluate(self, policy, run, case, *, plant, n, seed, n_bootstrap=1000, name=None):
            return SimpleNamespace(metrics=valid_metrics(n, seed))

    monkeypatch.setattr(pipeline, "Experiment", Stages)
    monkeypatch.setattr(checkpoint, "load_run_config", lambda d: {})
    monkeypatch.setattr(reproduce_module, "_write_report",
                        lambda tmp, summary, *a: (tmp / "summary.json").write_text("{}"))
    layers = {"reproduce": {"plants": ["linear"], "rho": {"n_samples": 7}}, "rho": {"n_samples": 9},
              "train": {"rho": 0.05}}
    settings = build(layers)
    summary = reproduce_module.reproduce(settings, out=tmp_path / "out", log=lambda m: None)
    assert calls == [("train", "tasil", 0.05), ("calibrate", "tasil", settings["reproduce"].rho),
                     ("train", "drs-tasil", 0.123)]
    assert settings["reproduce"].rho.n_samples == 7
    assert summary["config"]["train_drs_tasil"]["rho"] == 0.123
    calls.clear()
    layers["reproduce"]["calibrate"] = False
    reproduce_module.reproduce(build(layers), out=tmp_path / "out", log=lambda m: None)
    assert calls == [("train", "tasil", 0.05), ("train", "drs-tasil", 0.05)]


def test_the_reproduce_verb_hands_its_flags_to_reproduce(tmp_path, monkeypatch):
    """`drsil-mj reproduce`'s flags reach reproduce() (itself stood in): --n, --plants, --video and --no-calibrate
    as the [reproduce] settings, --seed, --out, --cache and the command line; with --no-calibrate, train.rho is
    the run's rho, and is accepted."""
    import drsil_mj.reproduce as rp

    calls = []
    monkeypatch.setattr(rp, "reproduce", lambda settings, **kw: calls.append((settings, kw)))
    args = ["reproduce", "--n", "7", "--plants", "mujoco", "--video", "--no-calibrate", "--seed", "4",
            "--out", str(tmp_path / "o"), "--cache", str(tmp_path / "c"), "--set", "train.rho=0.05"]
    assert main(args) == 0
    ((settings, kw),) = calls
    r = settings["reproduce"]
    assert (r.n, r.plants, r.video, r.calibrate) == (7, ("mujoco",), True, False)
    assert settings["train"].rho == 0.05
    assert kw["seed"] == 4 and kw["out"] == str(tmp_path / "o") and kw["cache"] == str(tmp_path / "c")
    assert kw["command"] == "drsil-mj " + " ".join(args)
    calls.clear()
    assert main(["reproduce"]) == 0  # the defaults: the reference run
    ((settings, kw),) = calls
    r = settings["reproduce"]
    assert (r.n, r.plants, r.video, r.calibrate) == (100, ("linear", "mujoco"), False, True)
    assert kw["seed"] == 0 and kw["out"] == "results/paper" and kw["cache"] is None


def test_reproduce_evaluates_each_case_with_its_policy_and_reports_the_runs_it_made(tmp_path, monkeypatch,
                                                                                      valid_metrics):
    """reproduce on stand-in stages: each case is evaluated with its own method's policy (the DRS-TaSIL case with
    the DRS-TaSIL run), at the run's seed, n and n_bootstrap; the summary records the demonstrations as drawn and
    the DRS-TaSIL run's rho_L (not the TaSIL run's)."""
    from types import SimpleNamespace

    from drsil_mj import pipeline, reproduce as reproduce_module
    from drsil_mj.learning import checkpoint
    from drsil_mj.presentation.settings import build

    evaluated = []

    class Stages:
        def __init__(self, cfg, stages, log=print):
            self.cfg, self.task = cfg, cfg["task"]

        def demos(self, seed):
            return (None, None, {"demos": {"seed": seed, "as": "drawn"}})

        def train(self, train_cfg, demos, seed, name="train"):
            return train_cfg.method, tmp_path / name / "run"

        def calibrate(self, policy, run, demos, seed, rho_config=None):
            return {"rho": 0.123}

        def evaluate(self, policy, run, case, *, plant, n, seed, n_bootstrap=1000, name=None):
            evaluated.append((case.name, policy, run.parent.name, plant, n, seed, n_bootstrap))
            return SimpleNamespace(metrics=valid_metrics(n, seed))

    monkeypatch.setattr(pipeline, "Experiment", Stages)
    monkeypatch.setattr(checkpoint, "load_run_config", lambda d: {"rho": {"run": d.parent.name}})
    monkeypatch.setattr(reproduce_module, "_write_report",
                        lambda tmp, summary, *a: (tmp / "summary.json").write_text("{}"))
    settings = build({"reproduce": {"plants": ["linear"], "n": 5, "n_bootstrap": 7}})
    summary = reproduce_module.reproduce(settings, out=tmp_path / "out", seed=3, log=lambda m: None)
    assert evaluated == [("tasil_nominal", "tasil", "train-tasil", "linear", 5, 3, 7),
                         ("tasil_uncertain", "tasil", "train-tasil", "linear", 5, 3, 7),
                         ("tasil_l1_uncertain", "tasil", "train-tasil", "linear", 5, 3, 7),
                         ("drs_tasil_l1_uncertain", "drs-tasil", "train-drs", "linear", 5, 3, 7)]
    assert summary["config"]["demos"] == {"seed": 3, "as": "drawn"}
    assert summary["config"]["rho_L"] == {"run": "train-drs"}


def test_reproduce_refuses_before_work_what_its_stages_could_not_run(tmp_path, monkeypatch):
    """Before any stage: a calibrated rho on other coordinates than train's rho_a (they are added), and a rigid
    body whose backend the installed MuJoCo lacks (only when the rigid body is among the plants); with
    calibration off, the coordinates are not compared."""
    from drsil_mj import pipeline, reproduce as reproduce_module
    from drsil_mj.plant import mujoco
    from drsil_mj.presentation.settings import build

    class Stages:
        def __init__(self, *a, **kw):
            raise AssertionError("no stage may run")

    def no_backend(config):
        raise ConfigError("no backend")

    monkeypatch.setattr(pipeline, "Experiment", Stages)
    monkeypatch.setattr(mujoco, "check_backend", no_backend)
    full = {"plants": ["linear"], "rho": {"coordinates": "full"}}
    with pytest.raises(ConfigError, match="reproduce.rho.coordinates = 'full' needs train.rho_a_components"):
        reproduce_module.reproduce(build({"reproduce": full}), out=tmp_path / "out", log=lambda m: None)
    with pytest.raises(ConfigError, match="no backend"):
        reproduce_module.reproduce(build({}), out=tmp_path / "out", log=lambda m: None)
    with pytest.raises(AssertionError, match="no stage may run"):  # past both checks
        reproduce_module.reproduce(build({"reproduce": {**full, "calibrate": False}}), out=tmp_path / "out",
                                   log=lambda m: None)
    assert not (tmp_path / "out").exists()
