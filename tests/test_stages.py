"""The stage cache: reuse only of intact stages, one run at a time, and what killed runs leave is cleared."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from drsil_mj.config import ConfigError
from drsil_mj.stages import StageCache, replace_directory


def _stage(cache: StageCache, calls: list, value: str = "1"):
    def fn(tmp):
        calls.append(1)
        (tmp / "metrics.json").write_text(json.dumps({"value": value}))
        (tmp / "sub").mkdir()
        (tmp / "sub" / "data.bin").write_bytes(b"\0" * 100)

    return cache.run("evaluate", {"n": 4}, fn)


@pytest.mark.parametrize("damage", ["edit", "truncate", "delete", "add", "stage.json"])
def test_a_damaged_stage_is_computed_again_not_reused(tmp_path, damage):
    log, calls = [], []
    cache = StageCache(tmp_path, log=log.append)
    d = _stage(cache, calls)
    assert _stage(cache, calls) == d and len(calls) == 1 and "reusing" in log[-1]  # intact: reused
    if damage == "edit":  # valid JSON, another number: only the digest can tell
        (d / "metrics.json").write_text(json.dumps({"value": "2"}))
    elif damage == "truncate":
        (d / "sub" / "data.bin").write_bytes(b"\0" * 10)
    elif damage == "delete":
        (d / "metrics.json").unlink()
    elif damage == "add":
        (d / "stray.txt").write_text("x")
    else:
        (d / "stage.json").write_text("garbage")
    assert _stage(cache, calls) == d and len(calls) == 2
    assert "not reusing" in log[-2] and "computing it again" in log[-2]
    assert json.loads((d / "metrics.json").read_text()) == {"value": "1"} and not (d / "stray.txt").exists()
    assert _stage(cache, calls) == d and len(calls) == 2  # and the recomputed one is reused


def test_a_second_run_on_the_same_cache_is_refused_while_the_first_holds_it(tmp_path):
    cache = StageCache(tmp_path / "c")
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\nfrom drsil_mj.stages import StageCache\n"
        f"with StageCache({str(tmp_path / 'c')!r}).locked():\n    print('held', flush=True)\n    time.sleep(30)\n")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ConfigError, match="another drsil-mj run is using the stage cache"):
            with cache.locked():
                pass
    finally:
        holder.kill()
        holder.wait()
    with cache.locked():  # free again once that run is gone
        with pytest.raises(ConfigError):  # and one run holds it at a time, in this process too
            with StageCache(tmp_path / "c").locked():
                pass


def _outcomes(log: list[str], stage: str) -> list[str]:
    """What the cache said of each run of ``stage``, in order: "done" (computed) or "reusing"."""
    return [m.split()[1] for m in log if m.startswith(f"[{stage}]")]


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_what_a_killed_run_left_is_swept_and_a_moved_result_put_back(tmp_path):
    """Under the lock, before the run makes anything: temporaries of dead processes (and of this pid: a
    container's runs all have the same) go, a result moved aside is put back; nothing else is touched."""
    dead, log = _dead_pid(), []
    cache = tmp_path / "cache"
    cache.mkdir()
    (tmp_path / f".paper.tmp-{dead}").mkdir()  # a half-built report
    (tmp_path / f".paper.old-{dead}").mkdir()  # the earlier result, moved aside between the two renames
    (tmp_path / f".paper.old-{dead}" / "summary.json").write_text("{}")
    (tmp_path / f".paper.tmp-{os.getpid()}").mkdir()  # an earlier container's, same pid
    (tmp_path / ".other.tmp-1").mkdir()  # another output's: not this sweep's
    (cache / f".evaluate-0123456789abcdef.tmp-{dead}").mkdir()  # a stage being computed
    (cache / f".notes.tmp-{dead}").write_text("not a stage's")  # a --cache ~/.cache holds others' files too
    (cache / f".train-0123456789abcdef.tmp-{dead}").write_text("")  # a file in a temporary's name goes too
    stages = StageCache(cache, log=log.append)
    stages.out = tmp_path / "paper"
    with stages.locked():
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.tmp-1", "cache", "paper"]
    assert sorted(p.name for p in cache.iterdir()) == [".lock", f".notes.tmp-{dead}"]
    assert (tmp_path / "paper" / "summary.json").is_file() and "put back" in log[0]
    (tmp_path / f".paper.old-{dead}").mkdir()  # with the result there again, a stale backup just goes
    with stages.locked():
        pass
    assert not (tmp_path / f".paper.old-{dead}").exists() and len(log) == 1


def test_a_filesystem_without_flock_runs_unlocked_and_says_so(tmp_path, monkeypatch):
    import errno
    import fcntl

    def no_flock(fd, op):
        raise OSError(errno.ENOSYS, "Function not implemented")

    monkeypatch.setattr(fcntl, "flock", no_flock)
    log = []
    with StageCache(tmp_path, log=log.append).locked():
        pass
    assert "is not locked (Function not implemented)" in log[0]


def test_a_backup_left_under_this_pid_does_not_fail_the_replacement(tmp_path):
    old, new = tmp_path / "paper", tmp_path / "new"
    for d, text in ((old, "old"), (new, "new"), (tmp_path / f".paper.old-{os.getpid()}", "older")):
        d.mkdir()
        (d / "summary.json").write_text(text)
    replace_directory(new, old)
    assert (old / "summary.json").read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["paper"]


def test_an_interrupt_between_the_two_renames_puts_the_old_directory_back(tmp_path, monkeypatch):
    old, new = tmp_path / "paper", tmp_path / "new"
    old.mkdir()
    (old / "summary.json").write_text("old")
    new.mkdir()
    (new / "summary.json").write_text("new")
    replace = os.replace

    def interrupted_second(src, dst):
        if src == new:
            raise KeyboardInterrupt
        replace(src, dst)

    monkeypatch.setattr(os, "replace", interrupted_second)
    with pytest.raises(KeyboardInterrupt):
        replace_directory(new, old)
    monkeypatch.setattr(os, "replace", replace)
    assert (old / "summary.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new", "paper"]


def test_sigterm_unwinds_a_run_like_ctrl_c(tmp_path):
    """kill (SIGTERM) during a stage: exit 143, no temporaries beside --out or in the cache, and the stages
    already done kept (resuming from them is test_reproduce's)."""
    argv = [sys.executable, "-u", "-m", "drsil_mj", "reproduce", "--n", "4", "--plants", "linear", "--out",
            str(tmp_path / "p"), "--set", "train.iterations=400", "--set", "demos.n_rollouts=2"]
    run = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in run.stdout:
        if "[demos] done" in line:  # now training: a stage in progress
            run.terminate()
            break
    _, err = run.communicate(timeout=120)
    assert run.returncode == 143 and "terminated; no partial result file was left behind" in err, err
    left = [p.name for p in tmp_path.iterdir()] + [p.name for p in (tmp_path / ".cache" / "p").iterdir()]
    assert not [n for n in left if ".tmp-" in n or ".old-" in n], left
    assert len(list((tmp_path / ".cache" / "p").glob("demos-*/stage.json"))) == 1  # kept for the rerun


def test_a_rigid_body_stage_is_keyed_on_the_model_files_content(tmp_path):
    """Editing the MJCF (same path, same settings) makes the MuJoCo evaluation a new stage, not a stale reuse."""
    import shutil

    from drsil_mj.evaluation.cases import PAPER_CASES
    from drsil_mj.pipeline import Experiment
    from drsil_mj.plant.quadrotor_model import DEFAULT_MODEL_PATH
    from drsil_mj.presentation.settings import build

    xml = tmp_path / "quadrotor.xml"
    shutil.copy(DEFAULT_MODEL_PATH, xml)
    log = []
    exp = Experiment(build({"timing": {"horizon": 0.5}, "mujoco": {"model_path": str(xml)}}),
                     StageCache(tmp_path / "cache", log=log.append), log=log.append)
    run = tmp_path / "expert" / "run"  # the policy's run directory names the stage's input only
    case = PAPER_CASES[0]

    def evaluate():
        exp.evaluate(exp.expert, run, case, plant="mujoco", n=2, seed=0, n_bootstrap=10)
        return [ln for ln in log if ln.startswith("[evaluate]")][-1]

    assert "done" in evaluate() and "reusing" in evaluate()
    xml.write_text(xml.read_text().replace('<freejoint name="root"/>',
                                           '<joint name="root" type="free" damping="0.5"/>'))
    assert "done" in evaluate()
    xml.write_text("<!-- a comment changes no physics -->\n" + xml.read_text())
    assert "reusing" in evaluate()


def test_a_rigid_body_stage_is_keyed_on_the_files_the_model_includes(tmp_path):
    """The key is the compiled model, so an edit in an <include>d file is a new stage although the MJCF's own
    bytes are unchanged; the same model from another directory compiles to the same key."""
    import shutil

    from drsil_mj.evaluation.cases import PAPER_CASES
    from drsil_mj.pipeline import Experiment
    from drsil_mj.plant.mujoco import MujocoConfig
    from drsil_mj.plant.quadrotor_model import DEFAULT_MODEL_PATH
    from drsil_mj.plant.uav import UAVConfig
    from drsil_mj.presentation.settings import build

    part = tmp_path / "a" / "floor.xml"
    part.parent.mkdir()
    part.write_text('<mujoco><worldbody><geom name="bump" type="box" size="0.1 0.1 0.05" pos="1 1 0"/>'
                    '</worldbody></mujoco>')
    xml = tmp_path / "a" / "q.xml"
    xml.write_text(DEFAULT_MODEL_PATH.read_text().replace("</worldbody>", '</worldbody>\n<include file="floor.xml"/>'))
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    uav = UAVConfig()
    digests = [MujocoConfig(model_path=str(tmp_path / d / "q.xml")).model_digest(uav) for d in ("a", "b")]
    assert digests[0] == digests[1] != MujocoConfig().model_digest(uav)

    log = []
    exp = Experiment(build({"timing": {"horizon": 0.5}, "mujoco": {"model_path": str(xml)}}),
                     StageCache(tmp_path / "cache", log=log.append), log=log.append)

    def evaluate():
        exp.evaluate(exp.expert, tmp_path / "expert" / "run", PAPER_CASES[0], plant="mujoco", n=2, seed=0,
                     n_bootstrap=10)
        return [ln for ln in log if ln.startswith("[evaluate]")][-1]

    assert "done" in evaluate() and "reusing" in evaluate()
    part.write_text(part.read_text().replace("0.05", "0.08"))
    assert "done" in evaluate()


def test_an_interrupted_train_or_evaluate_never_pairs_new_files_with_old_ones(tmp_path, monkeypatch):
    """The file that makes the directory a result (config.json of a run, metrics.json of an evaluation) is
    removed first and written last: interrupted after the first new file, the directory is no result at all."""
    import numpy as np
    import torch

    from drsil_mj.evaluation.monte_carlo import Evaluation
    from drsil_mj.learning.checkpoint import load_policy
    from drsil_mj.presentation.cli import main

    run, ev = tmp_path / "run", tmp_path / "ev"
    small = ["--set", "demos.n_rollouts=2", "--set", "demos.steps=10", "--set", "timing.horizon=1.0"]
    assert main(["train", "--out", str(run), "--iterations", "2", "--no-progress", *small]) == 0
    assert main(["evaluate", "--n", "2", "--out", str(ev), *small]) == 0

    def interrupted(*args, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", interrupted)  # after policy.pt / once metrics.json is gone
    assert main(["evaluate", "--n", "3", "--out", str(ev), *small]) == 130
    assert not (ev / "metrics.json").exists() and (ev / "trajectories.npz").is_file()  # the old one, unpaired
    with pytest.raises(FileNotFoundError, match="metrics.json"):
        Evaluation.load(ev)
    monkeypatch.undo()
    monkeypatch.setattr("drsil_mj.learning.train.write_text", interrupted)  # log.csv, after the new policy.pt
    assert main(["train", "--method", "bc", "--out", str(run), "--iterations", "2", "--no-progress", *small]) == 130
    assert (run / "policy.pt").is_file() and not (run / "config.json").exists()
    with pytest.raises((FileNotFoundError, ValueError), match="config.json"):
        load_policy(run)
    assert torch.load(run / "policy.pt", weights_only=True)  # (the new policy, complete on its own)


def test_tasil_of_order_2_gets_demonstrations_with_the_expert_hessians(tmp_path):
    """reproduce and bench train from Experiment.demos: with train.p = 2 they must carry the Hessians (they
    were generated without, and training then failed after the demos stage, advising `demos --hessian`)."""
    from drsil_mj.pipeline import Experiment
    from drsil_mj.presentation.settings import build

    small = {"demos": {"n_rollouts": 1, "steps": 3}}
    for p, hessian in ((2, True), (1, False)):
        exp = Experiment(build({**small, "train": {"p": p}}), StageCache(tmp_path / "c", log=lambda m: None),
                         log=lambda m: None)
        data, _, inputs = exp.demos(0)
        assert (data.hessian is not None) is hessian and inputs["demos"]["hessian"] is hessian
        if hessian:
            assert data.hessian.shape == (1, 3, 4, 16, 16)


def test_an_out_that_is_a_symbolic_link_replaces_the_directory_it_points_to(tmp_path):
    """The replacement renames by name: a link was itself moved aside, then rmtree refused it (after the new
    results were written), leaving the old results in the target and a dangling backup link."""
    from drsil_mj.stages import write_directory

    real, link = tmp_path / "real", tmp_path / "link"
    real.mkdir()
    (real / "summary.json").write_text("{}")
    (real / "old.txt").write_text("from an earlier run")
    link.symlink_to(real, target_is_directory=True)
    dropped = write_directory(link, lambda tmp: (tmp / "summary.json").write_text('{"new": 1}'), log=lambda m: None)
    assert dropped == ["old.txt"]
    assert link.is_symlink() and link.resolve() == real.resolve()
    assert (real / "summary.json").read_text() == '{"new": 1}' and not (real / "old.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "real"]  # no backup or temporary left
    out, stages = StageCache.for_results(link, None, "reproduce", log=lambda m: None)
    assert out == real.resolve() and stages.root == tmp_path / ".cache" / "link"  # the default, beside --out


def test_the_key_changes_with_the_computing_packages_versions_not_with_the_thread_count(tmp_path, monkeypatch):
    """After an upgrade a stage is computed again (provenance.json would name versions that did not compute
    it); a new thread count, which gives the same bits, reuses the rigid-body evaluations."""
    from drsil_mj import stages as stages_mod
    from drsil_mj.evaluation.cases import PAPER_CASES
    from drsil_mj.pipeline import Experiment
    from drsil_mj.presentation.settings import build

    cache = StageCache(tmp_path / "c", log=lambda m: None)
    key = cache.key("evaluate", {"n": 1})
    upgraded = {**stages_mod.computing_versions(), "torch": "99.0"}
    monkeypatch.setattr(stages_mod, "computing_versions", lambda: upgraded)
    assert cache.key("evaluate", {"n": 1}) != key
    monkeypatch.undo()
    assert cache.key("evaluate", {"n": 1}) == key
    monkeypatch.setattr(stages_mod, "code_version", lambda: "0.0.0+edited")  # the package's source changed
    assert cache.key("evaluate", {"n": 1}) != key
    monkeypatch.undo()
    # the key is of the inputs' content, not of their order
    assert cache.key("t", {"a": 1, "b": {"x": 1, "y": 2}}) == cache.key("t", {"b": {"y": 2, "x": 1}, "a": 1})

    log: list[str] = []
    small = {"timing": {"horizon": 0.2}}
    for nthread, background in ((1, False), (2, True)):
        exp = Experiment(build({**small, "mujoco": {"nthread": nthread, "background": background}}),
                         StageCache(tmp_path / "c", log=log.append), log=lambda m: None)
        exp.evaluate(exp.expert, tmp_path / "expert" / "run", PAPER_CASES[0], plant="mujoco", n=2, seed=0,
                     n_bootstrap=0)
    assert _outcomes(log, "evaluate") == ["done", "reusing"]
    exp = Experiment(build({**small, "mujoco": {"block": 7}}), StageCache(tmp_path / "c", log=log.append),
                     log=lambda m: None)
    exp.evaluate(exp.expert, tmp_path / "expert" / "run", PAPER_CASES[0], plant="mujoco", n=2, seed=0, n_bootstrap=0)
    assert log[-1].split()[1] == "done"  # a setting that may change the numbers is a new stage


def test_the_paper_cases_are_design_md_s_table():
    """The four cases of DESIGN.md ("The four cases"): the test below follows whatever PAPER_CASES declares, so
    the declarations themselves are pinned here."""
    from drsil_mj.evaluation.cases import PAPER_CASES

    assert [(c.name, c.method, c.uncertain, c.l1) for c in PAPER_CASES] == [
        ("tasil_nominal", "tasil", False, False), ("tasil_uncertain", "tasil", True, False),
        ("tasil_l1_uncertain", "tasil", True, True), ("drs_tasil_l1_uncertain", "drs-tasil", True, True)]


def test_each_case_evaluates_its_own_system_and_each_seed_is_its_own_stage(tmp_path):
    """The stage behind every figure: a nominal case runs the nominal deterministic system (no L1-DRAC, the
    expert's own reference to the bit), an uncertain one the true system, with L1-DRAC exactly where the case
    says; another seed is another stage with other numbers, the same seed a reuse."""
    import numpy as np

    from drsil_mj.evaluation.cases import PAPER_CASES
    from drsil_mj.pipeline import Experiment
    from drsil_mj.presentation.settings import build

    log: list[str] = []
    exp = Experiment(build({"timing": {"horizon": 0.5}}), StageCache(tmp_path / "c", log=log.append),
                     log=lambda m: None)
    run = tmp_path / "expert" / "run"
    evs = {c.name: exp.evaluate(exp.expert, run, c, plant="linear", n=2, seed=0, n_bootstrap=0) for c in PAPER_CASES}
    for case in PAPER_CASES:
        ev = evs[case.name]
        assert (ev.trajectory.u_l1 is not None) == case.l1, case.name
        same_as_expert = np.array_equal(ev.trajectory.x, ev.expert.x)
        assert same_as_expert == (not case.uncertain), case.name  # the expert, on the nominal system, is its reference
    again = exp.evaluate(exp.expert, run, PAPER_CASES[1], plant="linear", n=2, seed=0, n_bootstrap=0)
    other = exp.evaluate(exp.expert, run, PAPER_CASES[1], plant="linear", n=2, seed=1, n_bootstrap=0)
    assert _outcomes(log, "evaluate") == ["done"] * 4 + ["reusing", "done"]
    np.testing.assert_array_equal(again.trajectory.x, evs[PAPER_CASES[1].name].trajectory.x)
    assert not np.array_equal(other.trajectory.x, again.trajectory.x)


def test_an_evaluation_stage_is_keyed_on_its_bootstrap_size_and_the_expert_s_gains(tmp_path):
    """Another n_bootstrap (other intervals) or other expert gains (another reference, another gap) is another
    stage; the same inputs again, a reuse."""
    from drsil_mj.evaluation.cases import PAPER_CASES
    from drsil_mj.pipeline import Experiment
    from drsil_mj.presentation.settings import build

    log: list[str] = []
    cache = StageCache(tmp_path / "c", log=log.append)
    run = tmp_path / "expert" / "run"
    plain = Experiment(build({"timing": {"horizon": 0.5}}), cache, log=lambda m: None)
    gains = Experiment(build({"timing": {"horizon": 0.5}, "expert": {"radial_gain": 0.3}}), cache, log=lambda m: None)
    for exp, n_bootstrap in ((plain, 0), (plain, 0), (plain, 20), (gains, 0)):
        exp.evaluate(exp.expert, run, PAPER_CASES[1], plant="linear", n=2, seed=0, n_bootstrap=n_bootstrap)
    assert _outcomes(log, "evaluate") == ["done", "reusing", "done", "done"]


def test_an_interrupt_just_after_the_second_rename_keeps_the_new_directory(tmp_path, monkeypatch):
    """Ctrl-C delivered once the new directory is in place: it stays (the old one is not put back over it)."""
    old, new = tmp_path / "paper", tmp_path / "new"
    for d, text in ((old, "old"), (new, "new")):
        d.mkdir()
        (d / "summary.json").write_text(text)
    replace = os.replace

    def interrupted_after(src, dst):
        replace(src, dst)
        if Path(src) == new:
            raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted_after)
    with pytest.raises(KeyboardInterrupt):
        replace_directory(new, old)
    monkeypatch.setattr(os, "replace", replace)
    assert (old / "summary.json").read_text() == "new"


def test_the_temporaries_of_another_users_running_process_are_left_alone(tmp_path, monkeypatch):
    """os.kill(pid, 0) raising PermissionError means the process is alive (another user's): not ours to clear."""
    other = 999_999_999

    def kill(pid, sig):
        if pid == other:
            raise PermissionError(1, "Operation not permitted")
        raise ProcessLookupError

    (tmp_path / f".paper.tmp-{other}").mkdir()
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / f".evaluate-0123456789abcdef.tmp-{other}").mkdir()
    stages = StageCache(tmp_path / "cache", log=lambda m: None)
    stages.out = tmp_path / "paper"
    monkeypatch.setattr(os, "kill", kill)
    with stages.locked():
        pass
    assert (tmp_path / f".paper.tmp-{other}").is_dir()
    assert (tmp_path / "cache" / f".evaluate-0123456789abcdef.tmp-{other}").is_dir()


def test_the_calibration_is_keyed_on_the_tasil_run_it_measures(tmp_path, monkeypatch):
    """rho is a Monte Carlo under one TaSIL policy: another policy (a sweep point's train.lr) is another stage."""
    from drsil_mj.evaluation import l1_bound
    from drsil_mj.pipeline import Experiment
    from drsil_mj.presentation.settings import build

    configs = []

    def estimate_rho(*a, config, **kw):
        configs.append(config)
        return SimpleNamespace(to_dict=lambda: {"rho": 0.1})

    monkeypatch.setattr(l1_bound, "estimate_rho", estimate_rho)
    log: list[str] = []
    exp = Experiment(build({}), StageCache(tmp_path / "c", log=log.append), log=lambda m: None)
    demos = (None, None, {"demos": {"seed": 0}})
    for run in ("train-tasil-aaaa", "train-tasil-aaaa", "train-tasil-bbbb"):
        assert exp.calibrate(None, tmp_path / run / "run", demos, 0)["rho"] == 0.1
    # a rho_config given (reproduce's own rho section) sizes the Monte Carlo, and is another stage
    smaller = l1_bound.RhoConfig(n_samples=7)
    exp.calibrate(None, tmp_path / "train-tasil-aaaa" / "run", demos, 0, rho_config=smaller)
    assert _outcomes(log, "calibrate") == ["done", "reusing", "done", "done"]
    assert configs == [exp.cfg["rho"], exp.cfg["rho"], smaller]


class _FakeEvaluation:
    """A stand-in for monte_carlo.Evaluation that saves and loads only the plant it ran on."""

    def __init__(self, plant):
        self.plant = plant

    def save(self, d):
        (d / "plant").write_text(self.plant)

    @classmethod
    def load(cls, d):
        return cls((d / "plant").read_text())


def _fake_evaluations(monkeypatch):
    """Experiment.evaluate's stages without a Monte Carlo: each writes a _FakeEvaluation of its plant."""
    from drsil_mj.evaluation import monte_carlo

    monkeypatch.setattr(monte_carlo, "evaluate", lambda policy, *, plant, **kw: _FakeEvaluation(plant))
    monkeypatch.setattr(monte_carlo, "Evaluation", _FakeEvaluation)


def test_a_training_stage_is_keyed_on_its_seed_and_an_evaluation_on_its_plant(tmp_path, monkeypatch):
    """Another training seed is another training run (it initializes the weights; in bench it also reaches
    the demonstrations, but train's key must not rely on that), and another plant another evaluation."""
    from drsil_mj.evaluation.cases import PAPER_CASES
    from drsil_mj.learning import checkpoint
    from drsil_mj.learning import train as train_module
    from drsil_mj.pipeline import Experiment
    from drsil_mj.presentation.settings import build

    def fake_train(cfg, data, *, seed, out, **kw):
        out.mkdir(parents=True)
        (out / "seed").write_text(str(seed))

    monkeypatch.setattr(train_module, "train", fake_train)
    monkeypatch.setattr(checkpoint, "load_policy", lambda run: (run / "seed").read_text())
    _fake_evaluations(monkeypatch)
    log: list[str] = []
    exp = Experiment(build({}), StageCache(tmp_path / "c", log=log.append), log=lambda m: None)
    demos = (None, tmp_path / "demos.npz", {"demos": {"seed": 0}})
    cfg = exp.cfg["train"]
    assert [exp.train(cfg, demos, seed)[0] for seed in (0, 0, 1)] == ["0", "0", "1"]
    assert _outcomes(log, "train") == ["done", "reusing", "done"]
    # another training configuration (the method, lambda, the network) is another run too
    for other in (cfg.replace(method="drs-tasil"), cfg.replace(safety_weight=2.0),
                  cfg.replace(policy=cfg.policy.replace(hidden=(8,)))):
        exp.train(other, demos, 0)
    assert _outcomes(log, "train")[3:] == ["done"] * 3
    run = tmp_path / "train-x" / "run"
    # "mine": a plant of register_plant's, with no mujoco section in the key to tell it from the linear one
    plants = ("linear", "mujoco", "mine")
    assert [exp.evaluate(None, run, PAPER_CASES[0], plant=p, n=2, seed=0).plant for p in plants] == list(plants)
    assert _outcomes(log, "evaluate") == ["done"] * 3


def test_the_stages_hand_their_work_the_experiments_settings(tmp_path, monkeypatch):
    """What each stage asks of train(), estimate_rho() and evaluate() (stood in): the demonstrations file as the
    run's demos source; the calibration's seed, sizes and laws; the settings' expert as the imitation gap's
    reference, the rigid body's config, and a progress bar on the rigid body only."""
    from drsil_mj.evaluation import l1_bound, monte_carlo
    from drsil_mj.evaluation.cases import CASES_BY_NAME
    from drsil_mj.learning import checkpoint
    from drsil_mj.learning import train as train_module
    from drsil_mj.pipeline import Experiment
    from drsil_mj.presentation.settings import build

    calls: dict[str, list] = {"train": [], "rho": [], "evaluate": []}

    def fake_train(cfg, data, *, seed, out, **kw):
        calls["train"].append(kw)
        out.mkdir(parents=True)

    def fake_rho(model, policy, **kw):
        calls["rho"].append(kw)
        return SimpleNamespace(to_dict=lambda: {"rho": 0.1})

    def fake_evaluate(policy, **kw):
        calls["evaluate"].append(kw)
        return _FakeEvaluation(kw["plant"])

    monkeypatch.setattr(train_module, "train", fake_train)
    monkeypatch.setattr(checkpoint, "load_policy", lambda run: "policy")
    monkeypatch.setattr(l1_bound, "estimate_rho", fake_rho)
    monkeypatch.setattr(monte_carlo, "evaluate", fake_evaluate)
    monkeypatch.setattr(monte_carlo, "Evaluation", _FakeEvaluation)
    exp = Experiment(build({"expert": {"radial_gain": 0.3}, "rho": {"n_samples": 7}, "mujoco": {"nthread": 1}}),
                     StageCache(tmp_path / "c", log=lambda m: None), log=lambda m: None)
    demos = (None, tmp_path / "demos.npz", {"demos": {"seed": 0}})
    _, run = exp.train(exp.cfg["train"], demos, 0)
    (kw,) = calls["train"]
    assert kw["demos_source"] == str(tmp_path / "demos.npz") and kw["expert"] is exp.expert
    exp.calibrate("policy", run, demos, 3)
    (kw,) = calls["rho"]
    assert kw["seed"] == 3 and kw["config"].n_samples == 7
    assert kw["uncertainty"] == exp.cfg["uncertainty"] and kw["l1"] == exp.cfg["l1"]
    case = CASES_BY_NAME["tasil_l1_uncertain"]
    for plant in ("linear", "mujoco"):
        exp.evaluate("policy", run, case, plant=plant, n=4, seed=2, n_bootstrap=9)
    linear, rigid = calls["evaluate"]
    assert linear["expert"] is exp.expert and exp.expert.config.radial_gain == 0.3
    assert (linear["n"], linear["seed"], linear["n_bootstrap"]) == (4, 2, 9)
    assert linear["uncertainty"] == exp.cfg["uncertainty"] and linear["l1"] == exp.cfg["l1"]
    assert (linear["progress"], rigid["progress"]) == (False, True)
    assert linear["plant_options"] is None and rigid["plant_options"]["config"].nthread == 1


def test_an_evaluation_is_keyed_on_its_policy_case_l1_and_timestep_and_a_calibration_on_its_laws(tmp_path,
                                                                                                  monkeypatch):
    """Everything that changes an evaluation's numbers is in its key: the policy's run, whether L1-DRAC runs (a
    case of the same name without it), the L1-DRAC parameters and the rigid body's timestep; rho's Monte Carlo
    is keyed on the uncertainty law and the L1-DRAC parameters it runs under. The same inputs again are a reuse."""
    from drsil_mj.evaluation import l1_bound
    from drsil_mj.evaluation.cases import CASES_BY_NAME, Case
    from drsil_mj.pipeline import Experiment
    from drsil_mj.presentation.settings import build

    _fake_evaluations(monkeypatch)
    monkeypatch.setattr(l1_bound, "estimate_rho", lambda *a, **kw: SimpleNamespace(to_dict=lambda: {"rho": 0.1}))
    log: list[str] = []
    cache = StageCache(tmp_path / "c", log=log.append)

    def exp(**sections):
        return Experiment(build(sections), cache, log=lambda m: None)

    case = CASES_BY_NAME["tasil_l1_uncertain"]
    a, b = tmp_path / "train-a" / "run", tmp_path / "train-b" / "run"
    for e, run, c, plant in ((exp(), a, case, "linear"), (exp(), a, case, "linear"), (exp(), b, case, "linear"),
                             (exp(), a, Case(case.name, case.method, uncertain=True, l1=False), "linear"),
                             (exp(l1={"omega": 10.0}), a, case, "linear"),
                             (exp(), a, case, "mujoco"), (exp(mujoco={"timestep": 0.001}), a, case, "mujoco")):
        e.evaluate(None, run, c, plant=plant, n=2, seed=0, n_bootstrap=0)
    assert _outcomes(log, "evaluate") == ["done", "reusing"] + ["done"] * 5
    demos = (None, None, {"demos": {"seed": 0}})
    for e in (exp(), exp(), exp(uncertainty={"amplitude_scale": 2.0}), exp(l1={"omega": 10.0})):
        e.calibrate(None, a, demos, 0)
    assert _outcomes(log, "calibrate") == ["done", "reusing", "done", "done"]


def test_a_calibration_is_keyed_on_its_seed_an_evaluation_on_its_n_and_a_training_on_its_demonstrations(
        tmp_path, monkeypatch):
    """Another seed of rho's Monte Carlo is another calibration; another number of rollouts another evaluation;
    other demonstrations (another demos stage's inputs) another training run. The same inputs again, a reuse."""
    from drsil_mj.evaluation import l1_bound
    from drsil_mj.evaluation.cases import PAPER_CASES
    from drsil_mj.learning import checkpoint
    from drsil_mj.learning import train as train_module
    from drsil_mj.pipeline import Experiment
    from drsil_mj.presentation.settings import build

    _fake_evaluations(monkeypatch)
    monkeypatch.setattr(l1_bound, "estimate_rho", lambda *a, **kw: SimpleNamespace(to_dict=lambda: {"rho": 0.1}))
    monkeypatch.setattr(train_module, "train", lambda cfg, data, *, seed, out, **kw: out.mkdir(parents=True))
    monkeypatch.setattr(checkpoint, "load_policy", lambda run: "policy")
    log: list[str] = []
    exp = Experiment(build({}), StageCache(tmp_path / "c", log=log.append), log=lambda m: None)
    run = tmp_path / "train-a" / "run"
    demos = (None, tmp_path / "demos.npz", {"demos": {"seed": 0}})
    for seed in (0, 0, 1):
        exp.calibrate(None, run, demos, seed)
    assert _outcomes(log, "calibrate") == ["done", "reusing", "done"]
    for n in (2, 2, 3):
        exp.evaluate(None, run, PAPER_CASES[0], plant="linear", n=n, seed=0, n_bootstrap=0)
    assert _outcomes(log, "evaluate") == ["done", "reusing", "done"]
    for d in (demos, demos, (None, tmp_path / "demos.npz", {"demos": {"seed": 1}})):
        exp.train(exp.cfg["train"], d, 0)
    assert _outcomes(log, "train") == ["done", "reusing", "done"]
    # the demonstrations are drawn with the training seed asked for (not demos.seed's default)
    small = Experiment(build({"demos": {"n_rollouts": 1, "steps": 3}}), StageCache(tmp_path / "d", log=log.append),
                       log=lambda m: None)
    assert small.demos(3)[2]["demos"]["seed"] == 3 and small.cfg["demos"].seed != 3


def test_timings_sum_the_stages_of_one_name(tmp_path, monkeypatch):
    """bench runs many stages named "train" and "evaluate": its timings.json must hold their total wall time,
    not the last one's (a reused stage adds nothing). The clock is stood in: each stage takes 1, 2, 3 s."""
    import drsil_mj.stages as stages

    ticks = iter([0.0, 1.0, 10.0, 12.0, 20.0, 23.0])
    monkeypatch.setattr(stages, "time", SimpleNamespace(perf_counter=lambda: next(ticks)))  # the stages' clock only
    cache = StageCache(tmp_path, log=lambda m: None)
    for n in (1, 2, 3):
        cache.run("evaluate", {"n": n}, lambda tmp: (tmp / "x").write_text("x"))
    cache.run("evaluate", {"n": 1}, lambda tmp: (tmp / "x").write_text("x"))  # reused: no clock read, adds 0
    assert cache.timings == {"evaluate": 6.0}
