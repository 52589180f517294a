"""Training: bad input is rejected before any work, runs are reproducible, run directories load back,
and the trained policies do what the paper says (BC vs TaSIL; DRS-TaSIL vs TaSIL on the tightened set).

The trained-policy tests share one training per configuration (module-scoped fixtures), on one torch
thread so that a busy machine does not stall the intra-op thread pool.
"""

import copy
import csv
import json
import math
import warnings

import numpy as np
import pytest
import torch

from drsil_mj.config import ConfigError
from drsil_mj.demos import DemoConfig, Demonstrations, generate_demonstrations
from drsil_mj.evaluation.monte_carlo import evaluate
from drsil_mj.learning.checkpoint import load_policy
from drsil_mj.learning.safety import SafetyConstraints
from drsil_mj.learning.train import TightenedSetWarning, TrainConfig, TrainingDiverged, _check_compiler, train
from drsil_mj.planner.policy import PolicyConfig
from drsil_mj.presentation.cli import main

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def demos():
    """The paper's demonstrations: 10 rollouts x 150 planner steps."""
    return generate_demonstrations(DemoConfig())


@pytest.fixture(scope="module")
def small_demos():
    return generate_demonstrations(DemoConfig(n_rollouts=2, steps=15))


# --- bad input: clear errors before training starts ---------------------------------------------
@pytest.mark.parametrize("kw, message", [
    (dict(method="gail"), "TrainConfig.method must be one of 'bc', 'tasil', 'dr-tasil', 'drs-tasil'"),
    (dict(p=3), "TrainConfig.p must be one of 0, 1, 2"),
    (dict(p=-1), "TrainConfig.p must be one of 0, 1, 2"),
    (dict(p=1.0), "TrainConfig.p must be one of 0, 1, 2"),
    (dict(method="bc", p=1), "BC is TaSIL of order 0"),
    (dict(delta_s=0.0), r"TrainConfig.delta_s must lie in \(0.0, 1.0\)"),
    (dict(delta_s=1.0), r"TrainConfig.delta_s must lie in \(0.0, 1.0\)"),
    (dict(rho=-0.01), "TrainConfig.rho must be >= 0"),
    (dict(rho_a=-0.01), "TrainConfig.rho_a must be >= 0"),
    (dict(safety_weight=-1.0), r"TrainConfig.safety_weight \(lambda\) must be >= 0"),
    (dict(iterations=0), "TrainConfig.iterations"),
    (dict(aggregation="sum"), "TrainConfig.aggregation"),
    (dict(ascent_steps=0), "TrainConfig.ascent_steps"),
    (dict(dual_rate=2.0), "TrainConfig.dual_rate"),
    (dict(gamma=1e12), r"TrainConfig.gamma must lie in \[1e-06, 1000000000.0\]"),
    (dict(gamma=1e-7), r"TrainConfig.gamma must lie in \[1e-06, 1000000000.0\]"),
    (dict(compile="yes"), "TrainConfig.compile"),
    (dict(p=2, compile=True), r"TrainConfig.compile = true supports p = 0 and 1 only"),
])
def test_bad_config_is_rejected_with_the_field_and_range(kw, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig(**kw)


def test_numpy_scalars_in_a_config_are_written_as_plain_numbers(small_demos, tmp_path):
    """A config built from numpy values (e.g. a sweep's np.arange) trains and writes its config.json: the run
    is not lost at the last write because JSON has no int64."""
    cfg = TrainConfig(method="tasil", p=np.int64(1), iterations=np.int64(2), lr=np.float32(1e-3), rho_a=0.01)
    data = cfg.to_dict()
    assert type(data["iterations"]) is int and type(data["p"]) is int and type(data["lr"]) is float
    train(cfg, small_demos, seed=0, out=tmp_path / "run", progress=False)
    meta = json.loads((tmp_path / "run" / "config.json").read_text())
    assert meta["train"]["iterations"] == 2 and meta["order"] == 1


def test_demonstrations_of_another_type_are_refused_with_what_to_pass(small_demos):
    with pytest.raises(TypeError, match=r"demos must be a Demonstrations \(drsil_mj.demos.generate_demonstrations"):
        train(TrainConfig(method="bc", iterations=1, rho_a=0.01), small_demos.s, progress=False)


def test_a_run_trained_in_memory_saves_the_same_run_directory_later(small_demos, tmp_path):
    """train() without out=, then result.save(dir), writes what train(out=dir) writes: the same policy.pt
    tensors, log.csv and config.json (with rho_a under the trained policy), loadable by load_policy."""
    from drsil_mj.learning.checkpoint import load_policy

    cfg = TrainConfig(method="tasil", iterations=3, rho_a=0.01)
    direct = train(cfg, small_demos, seed=4, out=tmp_path / "direct", progress=False)
    later = train(cfg, small_demos, seed=4, progress=False)
    assert later.run_dir is None and "rho_a_trained_policy" not in later.rho
    assert later.save(tmp_path / "later") == tmp_path / "later" == later.run_dir
    for name in ("log.csv", "config.json"):
        assert (tmp_path / "later" / name).read_text() == (tmp_path / "direct" / name).read_text(), name
    a, b = (torch.load(tmp_path / d / "policy.pt", weights_only=True) for d in ("direct", "later"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    s = torch.zeros(3, 16, dtype=torch.float64)
    assert torch.equal(load_policy(tmp_path / "later")(s.float()), load_policy(tmp_path / "direct")(s.float()))
    assert direct.rho == later.rho
    (tmp_path / "file").write_text("")
    with pytest.raises(ConfigError, match="exists and is not a directory"):
        later.save(tmp_path / "file")


@pytest.mark.parametrize("flushing", [True, False])
def test_training_leaves_the_callers_flush_denormal_mode_as_it_was(small_demos, flushing):
    subnormal = lambda: float(torch.tensor([1e-39]) * 1.0)  # noqa: E731  (0.0 while flushing)
    if not torch.set_flush_denormal(flushing):
        pytest.skip("this CPU has no flush-denormal mode")
    try:
        train(TrainConfig(method="bc", iterations=1, rho_a=0.01), small_demos, seed=0, progress=False)
        assert (subnormal() == 0.0) is flushing
    finally:
        torch.set_flush_denormal(False)


def test_a_diverging_training_says_where_and_what_to_change(small_demos, tmp_path, capsys):
    cfg = TrainConfig(method="bc", iterations=50, lr=1e3, schedule="constant", rho_a=0.01)
    with pytest.raises(TrainingDiverged, match=r"training diverged at iteration \d+: loss = (inf|nan) \(loss at "
                                               r"iterations .*\); try a smaller learning rate than train.lr = 1000"):
        train(cfg, small_demos, seed=0, out=tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
    code = main(["train", "--method", "bc", "--lr", "1e3", "--schedule", "constant", "--iterations", "50",
                 "--rho-a", "0.01", "--set", "demos.n_rollouts=2", "--set", "demos.steps=15", "--no-progress",
                 "--out", str(tmp_path / "cli")])
    assert code == 2 and "drsil-mj train: error: training diverged" in capsys.readouterr().err  # one line


def test_bad_datasets_are_rejected_before_training(small_demos, tmp_path):
    with pytest.raises(ValueError, match="'a' must have shape"):
        Demonstrations(s=small_demos.s, a=small_demos.a[:, :3], jacobian=small_demos.jacobian, x=small_demos.x,
                       t=small_demos.t, config={})
    with pytest.raises(ValueError, match="'s' must have shape"):
        Demonstrations(s=small_demos.s[..., :12], a=small_demos.a, jacobian=small_demos.jacobian,
                       x=small_demos.x, t=small_demos.t, config={})
    partial = tmp_path / "partial.npz"
    np.savez(partial, format=np.array("drsil-mj/demonstrations/v1"), s=small_demos.s, a=small_demos.a)
    with pytest.raises(ValueError, match="lacks the demonstrations field"):
        Demonstrations.load(partial)
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match="'hessian'"):  # p = 2 needs the expert Hessians
        train(TrainConfig(p=2, rho_a=0.0), small_demos, out=out, progress=False)
    assert not out.exists()
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            train(TrainConfig(rho_a=0.0), small_demos, device="cuda", progress=False)


def test_cli_rejects_bad_flags_before_work(tmp_path, capsys, monkeypatch):
    """Each bad flag is refused before the demonstrations are generated (train() also checks its seed and device,
    but only after that work)."""
    import drsil_mj.demos

    def no_work(*args, **kwargs):
        raise AssertionError("the demonstrations were generated before the flags were checked")

    monkeypatch.setattr(drsil_mj.demos, "generate_demonstrations", no_work)
    out = tmp_path / "run"
    with pytest.raises(SystemExit):
        main(["train", "--method", "gail", "--out", str(out)])
    for flags, message in [(["--p", "3"], "p must be one of 0, 1, 2"),
                           (["--seed", "-1"], "--seed must be a non-negative integer, got -1"),
                           (["--delta-s", "1.5"], "delta_s must lie in (0.0, 1.0)"),
                           (["--lambda", "-1"], "safety_weight (lambda) must be >= 0"),
                           (["--rho", "-0.1"], "rho must be >= 0"),
                           (["--demos", str(tmp_path / "missing.npz")], "no demonstrations file"),
                           (["--set", "train.bogus=1"], "unknown option"),
                           (["--device", "tpu"], "device must be cpu or cuda"),
                           (["--compile", "--p", "2"], "compile = true supports p = 0 and 1 only")]:
        assert main(["train", "--out", str(out), "--no-progress", *flags]) == 2, flags
        assert message in capsys.readouterr().err, flags
    assert not out.exists()


# --- reproducibility, run directory, checkpoints ---------------------------------------------------
def test_the_optimizer_schedule_and_the_logged_loss_are_the_configured_ones(small_demos, monkeypatch):
    """AdamW with train.weight_decay; the logged lr (the one each step used) follows the cosine schedule
    lr_0 (1 + cos(pi (i - 1) / T)) / 2 from lr_0 at iteration 1 (torch computes it recursively: equal to
    rounding); the logged loss is the sum of the order terms, plus lambda times the safety penalty for
    drs-tasil (eq. 15; its terms are float32 sums, hence 1e-5) and without it for tasil, which only logs it."""
    seen = {}
    adamw = torch.optim.AdamW

    class Spy(adamw):
        def __init__(self, params, **kw):
            seen.update(kw)
            super().__init__(params, **kw)

    monkeypatch.setattr(torch.optim, "AdamW", Spy)
    run = train(TrainConfig(method="tasil", iterations=12, lr=2e-3, weight_decay=0.037, rho_a=0.01), small_demos,
                seed=0, progress=False)
    assert seen == {"lr": 2e-3, "weight_decay": 0.037}
    lr = np.array([row["lr"] for row in run.log])
    i = np.arange(1, 13)
    assert lr[0] == 2e-3
    np.testing.assert_allclose(lr, 2e-3 * (1 + np.cos(np.pi * (i - 1) / 12)) / 2, rtol=1e-9, atol=1e-15)
    for row in run.log:
        assert row["loss"] == pytest.approx(row["order_0"] + row["order_1"], rel=1e-5) and row["safety_penalty"] > 0
    run = train(TrainConfig(method="drs-tasil", iterations=3, rho_a=0.01, safety_weight=0.6), small_demos, seed=0,
                progress=False)
    for row in run.log:
        assert row["loss"] == pytest.approx(row["order_0"] + row["order_1"] + 0.6 * row["safety_penalty"], rel=1e-5)


def test_the_dual_variable_is_updated_once_per_iteration(small_demos, monkeypatch):
    from drsil_mj.learning import dr_tasil

    calls = []
    update = dr_tasil.WassersteinAdversary.update_dual
    monkeypatch.setattr(dr_tasil.WassersteinAdversary, "update_dual",
                        lambda self, result: (calls.append(1), update(self, result))[1])
    train(TrainConfig(method="dr-tasil", iterations=6, rho_a=0.01), small_demos, seed=0, progress=False)
    assert len(calls) == 6


def test_same_seed_same_numbers(small_demos):
    cfg = TrainConfig(method="dr-tasil", iterations=15, rho_a=0.01)
    a = train(cfg, small_demos, seed=4, progress=False)
    b = train(cfg, small_demos, seed=4, progress=False)
    c = train(cfg, small_demos, seed=5, progress=False)
    assert a.log == b.log and a.log != c.log
    for (k, va), vb in zip(a.policy.state_dict().items(), b.policy.state_dict().values()):
        assert torch.equal(va, vb), k


@pytest.mark.parametrize("method, aggregation, gamma_mode, perturb, objective", [
    ("tasil", "smooth-max", None, None, None),
    ("dr-tasil", "smooth-max", "shared", "all", "value"),
    ("drs-tasil", "mean", "per-state", "position", "loss"),
])
def test_each_logged_iteration_is_the_configured_loop_recomputed(small_demos, method, aggregation, gamma_mode,
                                                                  perturb, objective):
    """Three iterations replayed from the loop's parts (float64, so to rounding): the initial weights of
    torch_generator(seed, "train"), AdamW at a constant lr, the loss of eq. (3) / (10) / (15) with the configured
    aggregation (unset: the default of aggregation_used) and temperature, the adversary with the configured
    non-default settings at rho_L = rho + rho_a, the dual update after the step, the safety penalty at the expert
    states (in the loss for drs-tasil only): every logged column and the final weights agree; the lr stays
    train.lr; the returned policy is in eval mode."""
    from drsil_mj.learning.dr_tasil import WassersteinAdversary, dr_tasil_loss
    from drsil_mj.learning.expert_data import ExpertData
    from drsil_mj.learning.safety import safety_penalty
    from drsil_mj.learning.tasil import tasil_loss
    from drsil_mj.model import UAVModel
    from drsil_mj.planner.policy import MLPPolicy
    from drsil_mj.seeding import torch_generator
    from drsil_mj.task import TaskConfig

    robust = {"ascent_steps": 3, "ascent_step_size": 0.5, "gamma": 5.0, "dual_rate": 0.3, "gamma_mode": gamma_mode,
              "perturb": perturb, "ascent_objective": objective} if gamma_mode else {}
    cfg = TrainConfig(method=method, iterations=3, lr=3e-3, schedule="constant", temperature=0.02, rho=0.004,
                      rho_a=0.006, policy=PolicyConfig(dtype="float64"), **robust)
    run = train(cfg, small_demos, seed=3, progress=False)
    assert run.rho["rho_L"] == pytest.approx(0.01, rel=1e-12) and not run.policy.training
    data = ExpertData.from_demonstrations(small_demos, 1, dtype=torch.float64)
    policy = MLPPolicy.from_demonstrations(cfg.policy, small_demos.s, torch_generator(3, "train"))
    optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-3, weight_decay=cfg.weight_decay)
    adversary = None
    if gamma_mode:
        adversary = WassersteinAdversary(data, 1, 0.01, steps=3, step_size=0.5, gamma=5.0, dual_rate=0.3,
                                         gamma_mode=gamma_mode, perturb=perturb, objective=objective)
    constraints = SafetyConstraints.build(UAVModel(), TaskConfig(), 0.01, cfg.delta_s, dtype=torch.float64)
    for row in run.log:
        if adversary is None:
            terms = tasil_loss(policy, data, 1, aggregation, 0.02)
        else:
            terms = dr_tasil_loss(policy, data, adversary, aggregation, 0.02)
        safety = safety_penalty(policy, data.s, constraints)
        loss = terms.total + (cfg.safety_weight * safety.penalty if method == "drs-tasil" else 0.0)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        order_0, order_1 = terms.per_order.detach().tolist()
        expected = {"lr": 3e-3, "loss": float(loss.detach()), "order_0": order_0, "order_1": order_1,
                    "safety_penalty": float(safety.penalty.detach()),
                    "margin_max": safety.worst_margin, "violation_fraction": safety.violation_fraction}
        if adversary is not None:
            adversary.update_dual(terms.ascent)
            expected.update(transport=float(terms.ascent.transport), gamma_median=float(adversary.gamma.median()),
                            inner_gain=float(terms.ascent.inner_end - terms.ascent.inner_start))
            assert expected["inner_gain"] > 0.0
        assert set(row) == {"iteration", *expected}
        for key, value in expected.items():  # measured: bit-equal; 1e-9 leaves room for other kernels
            assert row[key] == pytest.approx(value, rel=1e-9, abs=1e-15), (row["iteration"], key)
    for (k, w), w_replay in zip(run.policy.state_dict().items(), policy.state_dict().values()):
        torch.testing.assert_close(w, w_replay, rtol=1e-9, atol=1e-15, msg=k)


def _has_cpp_compiler() -> bool:
    """train()'s own check (train.compile = true on CPU) passes."""
    try:
        _check_compiler(torch.device("cpu"))
    except ConfigError:
        return False
    return True


@pytest.mark.skipif(not _has_cpp_compiler(), reason="torch.compile on CPU needs a C++ compiler (CI installs g++)")
@pytest.mark.parametrize("method", ["tasil", "drs-tasil"])
def test_compiled_derivatives_train_like_eager(small_demos, method):
    """train.compile = true runs the same iterations as eager (float64: agreement to rounding), reproducibly.

    drs-tasil exercises every compiled graph: the ascent's step (gradient in the states, weights frozen),
    the derivatives with gradients in the weights, and their no-grad evaluation; tasil the second alone.
    """
    cfg = TrainConfig(method=method, iterations=4, rho_a=0.02, policy=PolicyConfig(dtype="float64"))
    eager = train(cfg, small_demos, seed=3, progress=False)
    compiled = train(cfg.replace(compile=True), small_demos, seed=3, progress=False)
    again = train(cfg.replace(compile=True), small_demos, seed=3, progress=False)
    assert compiled.log == again.log
    assert list(compiled.log[-1]) == list(eager.log[-1])
    for rc, re in zip(compiled.log, eager.log):
        for key, value in re.items():  # measured: <= 2e-16 relative; 1e-10 leaves room for other CPUs' kernels
            assert rc[key] == pytest.approx(value, rel=1e-10, abs=1e-14), (rc["iteration"], key)
    assert all(w.requires_grad for w in compiled.policy.parameters())  # the ascent's freeze was undone
    for (k, w), w_eager in zip(compiled.policy.state_dict().items(), eager.policy.state_dict().values()):
        torch.testing.assert_close(w, w_eager, rtol=1e-10, atol=1e-13, msg=k)


def test_compile_without_a_cpp_compiler_is_a_clear_error(small_demos, monkeypatch, tmp_path):
    from torch._inductor import config as inductor_config

    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(inductor_config.cpp, "cxx", (None, "no-such-compiler++"))
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match="train.compile = true needs a C\\+\\+ compiler"):
        train(TrainConfig(compile=True, rho_a=0.0), small_demos, out=out, progress=False)
    assert not out.exists()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, small_demos):
    out = tmp_path_factory.mktemp("train") / "run"
    result = train(TrainConfig(method="drs-tasil", iterations=12), small_demos, seed=2, out=out, progress=False)
    return out, result


def test_run_directory_holds_weights_config_and_log(run_dir):
    out, result = run_dir
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "log.csv", "policy.pt"]
    meta = json.loads((out / "config.json").read_text())
    assert meta["train"] == result.config.to_dict() and meta["seed"] == 2 and meta["order"] == 1
    assert meta["rho"]["rho_L"] == pytest.approx(meta["rho"]["rho"] + meta["rho"]["rho_a"])
    assert meta["rho"]["rho_a_source"] == "Monte Carlo under the expert"
    assert meta["rho"]["rho_a_trained_policy"]["convention"].startswith("W2 distance")
    with open(out / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 12 and [int(r["iteration"]) for r in rows] == list(range(1, 13))
    for column in ("loss", "order_0", "order_1", "safety_penalty", "transport", "gamma_median", "margin_max",
                   "violation_fraction"):
        assert column in rows[0], column
    assert float(rows[-1]["loss"]) == pytest.approx(result.log[-1]["loss"], rel=1e-8)
    assert not list(out.glob(".*"))  # atomic writes leave no temporary behind


def test_load_policy_round_trip_and_evaluate_cli(run_dir, tmp_path, capsys):
    out, result = run_dir
    policy = load_policy(out)
    s = torch.randn(5, 16, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(policy(s), result.policy(s), rtol=0, atol=0)
    assert not policy.training
    code = main(["evaluate", "--policy", str(out), "--n", "3", "--out", str(tmp_path / "ev"),
                 "--set", "timing.horizon=2.0"])
    assert code == 0 and json.loads((tmp_path / "ev" / "metrics.json").read_text())["n_rollouts"] == 3


def test_corrupted_or_missing_checkpoints_are_clear_errors(run_dir, tmp_path):
    out, _ = run_dir
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text((out / "config.json").read_text())
    with pytest.raises(FileNotFoundError, match="lacks the checkpoint policy.pt"):
        load_policy(bad)
    data = (out / "policy.pt").read_bytes()
    (bad / "policy.pt").write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(ValueError, match="not a readable policy checkpoint"):
        load_policy(bad)
    (bad / "policy.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a readable policy checkpoint"):
        load_policy(bad)
    torch.save({"net.0.weight": torch.zeros(3, 3)}, bad / "policy.pt")  # wrong architecture
    with pytest.raises(ValueError, match="does not fit the architecture"):
        load_policy(bad)
    # Right shapes, but the input normalization missing, or a key the architecture lacks: refused (a lenient
    # load would fly the policy with default normalization).
    state = torch.load(out / "policy.pt", weights_only=True)
    assert {"input_mean", "input_std"} <= set(state)
    for damaged in ({k: v for k, v in state.items() if k not in ("input_mean", "input_std")},
                    {**state, "extra.weight": torch.zeros(1)}):
        torch.save(damaged, bad / "policy.pt")
        with pytest.raises(ValueError, match="does not fit the architecture"):
            load_policy(bad)
    torch.save({k: v.double() for k, v in state.items()}, bad / "policy.pt")  # float64 for a float32 policy
    with pytest.raises(ValueError, match=r"another dtype than config.json's train.policy.dtype = 'float32': "
                                         r"input_mean \(float64\)"):
        load_policy(bad)
    # A NaN weight or a zero input_std (the policy's own constructor refuses it) loaded and flew NaN actions.
    nan_weight = {k: (torch.full_like(v, math.nan) if k.endswith("weight") else v) for k, v in state.items()}
    for damaged, name in ((nan_weight, "net.0.weight"), ({**state, "input_std": torch.zeros_like(state["input_std"])},
                                                          "input_std (not > 0)")):
        torch.save(damaged, bad / "policy.pt")
        with pytest.raises(ValueError, match="non-finite or invalid tensors: ") as e:
            load_policy(bad)
        assert name in str(e.value)
    torch.save({"policy": Exploit()}, bad / "policy.pt")  # an arbitrary pickled object
    with pytest.raises(ValueError, match="not a readable policy checkpoint"):
        load_policy(bad)
    for not_tensors in ({**state, "input_std": [1.0] * 16}, list(state.values())):  # plain data weights_only reads
        torch.save(not_tensors, bad / "policy.pt")
        with pytest.raises(ValueError, match="does not hold a state_dict of tensors"):
            load_policy(bad)
    torch.save(state, bad / "policy.pt")
    for meta in ({"train": {"method": "tasil"}}, {"train": {"policy": [32, 32]}}, {"uav": {}}, [1]):
        (bad / "config.json").write_text(json.dumps(meta))
        with pytest.raises(ValueError, match="lacks the train.policy table that describes the network"):
            load_policy(bad)
    (bad / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupted"):
        load_policy(bad)
    with pytest.raises(FileNotFoundError, match="no training run directory"):
        load_policy(tmp_path / "nowhere")


class Exploit:
    """Stands for an arbitrary object in a pickle; weights_only loading must refuse it."""


def test_cli_train_writes_a_run(tmp_path, capsys):
    out = tmp_path / "cli"
    code = main(["train", "--method", "dr-tasil", "--iterations", "5", "--ascent-steps", "2", "--rho-a", "0.01",
                 "--set", "demos.n_rollouts=2", "--set", "demos.steps=10", "--hidden", "16", "16",
                 "--set", "train.policy.activation=tanh",
                 "--out", str(out), "--seed", "3", "--no-progress"])
    assert code == 0
    meta = json.loads((out / "config.json").read_text())
    assert meta["train"]["method"] == "dr-tasil" and meta["train"]["ascent_steps"] == 2
    assert meta["train"]["policy"]["hidden"] == [16, 16] and meta["train"]["policy"]["activation"] == "tanh"
    assert meta["seed"] == 3
    assert meta["demos"]["source"] == "generated in-process" and meta["demos"]["n_rollouts"] == 2
    assert "rho_L = 0.01 m (rho 0 + rho_a 0.01, config)" in capsys.readouterr().out
    assert load_policy(out).net[0].out_features == 16


def test_cli_train_of_order_2_generates_the_hessians_it_matches(tmp_path, capsys):
    """Without --demos, train --p 2 generates demonstrations that carry the expert's Hessian (the settings'
    demos.hessian = false is not enough for p = 2); --threads 0 is refused before any work."""
    argv = ["train", "--method", "tasil", "--p", "2", "--iterations", "2", "--set", "demos.n_rollouts=1",
            "--set", "demos.steps=5", "--no-progress", "--seed", "0"]
    assert main([*argv, "--out", str(tmp_path / "p2")]) == 0
    out = capsys.readouterr().out
    assert "(p = 2)" in out
    (final,) = [line for line in out.splitlines() if line.startswith("final: ")]  # the loss terms, not the lr
    assert final.startswith("final: loss ") and "order_2 " in final and "lr" not in final and "iteration" not in final
    assert main([*argv, "--out", str(tmp_path / "t0"), "--threads", "0"]) == 2
    assert "--threads must be a positive integer, got 0" in capsys.readouterr().err
    assert not (tmp_path / "t0").exists()


def test_cli_train_hands_train_the_runs_settings(tmp_path, monkeypatch):
    """What drsil-mj train hands train() (stood in): the progress bar unless --no-progress, the seed, and the
    expert, model and task of the settings (a planner period of 0.2 s here, not the default 0.1 s)."""
    import drsil_mj.learning.train as train_module

    calls = []

    def recording(cfg, demos, **kwargs):
        calls.append(kwargs)
        raise ConfigError("stood in")

    monkeypatch.setattr(train_module, "train", recording)
    argv = ["train", "--iterations", "1", "--set", "demos.n_rollouts=1", "--set", "demos.steps=3", "--seed", "4",
            "--set", "timing.planner_period=0.2", "--set", "task.radius=0.7", "--out", str(tmp_path / "run")]
    assert main(argv) == 2 and main([*argv, "--no-progress"]) == 2
    assert [c["progress"] for c in calls] == [True, False]
    (kw, _) = calls
    assert kw["seed"] == 4 and kw["expert"].planner_period == 0.2 and kw["model"].timing.planner_period == 0.2
    assert kw["task"].radius == 0.7 and kw["expert"].task.radius == 0.7


def test_cli_train_threads_sets_torchs_intra_op_threads(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(torch, "set_num_threads", calls.append)  # (the module runs on one thread: left alone)
    assert main(["train", "--iterations", "1", "--set", "demos.n_rollouts=1", "--set", "demos.steps=3",
                 "--no-progress", "--threads", "3", "--out", str(tmp_path / "run")]) == 0
    assert calls == [3]


# --- what the trained policies do -------------------------------------------------------------------
@pytest.fixture(scope="module")
def trained(demos, model, task):
    """BC and TaSIL (p = 1, paper defaults), 3 training seeds each, evaluated on the nominal linear plant."""
    out = {}
    for method in ("bc", "tasil"):
        for seed in SEEDS:
            res = train(TrainConfig(method=method), demos, seed=seed, progress=False, model=model, task=task)
            ev = evaluate(res.policy, model=model, task=task, n=100, seed=0, n_bootstrap=0)
            out[method, seed] = (res, ev)
    return out


def test_tasil_imitates_within_3_cm_and_bc_is_worse(trained):
    gaps = {k: ev.metrics["imitation_gap_mean"]["value"] for k, (_, ev) in trained.items()}
    tasil = [gaps["tasil", s] for s in SEEDS]
    bc = [gaps["bc", s] for s in SEEDS]
    print(f"\nmean imitation gap (m), nominal linear plant, 100 evaluation rollouts, training seeds {SEEDS}:"
          f"\n  tasil {np.round(tasil, 4).tolist()} mean {np.mean(tasil):.4f}"
          f"\n  bc    {np.round(bc, 4).tolist()} mean {np.mean(bc):.4f}")
    assert max(tasil) < 0.03
    assert np.mean(bc) > np.mean(tasil)
    assert all(trained[k][1].metrics["diverged_rate"]["value"] == 0.0 for k in trained)


def test_dual_update_meets_rho_L_during_training(demos, model, task):
    res = train(TrainConfig(method="dr-tasil", iterations=60), demos, seed=0, progress=False, model=model, task=task)
    rho_L = res.rho["rho_L"]
    for row in res.log[-10:]:
        assert row["transport"] == pytest.approx(rho_L, rel=0.10)
    assert all(row["inner_gain"] >= 0 for row in res.log)


def test_drs_tasil_keeps_its_predictions_inside_the_tightened_set_more_often(trained, demos, model, task):
    """On its own nominal rollouts, the fraction of planner states whose one-step prediction
    z = A_p s + B_p pi(s) satisfies every tightened constraint (eq. 14), DRS-TaSIL vs TaSIL."""
    tasil_res, tasil_ev = trained["tasil", 0]
    drs_res = train(TrainConfig(method="drs-tasil"), demos, seed=0, progress=False, model=model, task=task)
    drs_ev = evaluate(drs_res.policy, model=model, task=task, n=100, seed=0, n_bootstrap=0)
    rho_L = drs_res.rho["rho_L"]
    assert tasil_res.rho["rho_L"] == rho_L  # the same tightened set for both
    cons = SafetyConstraints.build(model, task, rho_L, TrainConfig().delta_s, dtype=torch.float64)

    def inside(res, ev):
        s = torch.as_tensor(ev.trajectory.s)
        with torch.no_grad():
            Z = cons.values(cons.predict(copy.deepcopy(res.policy).double(), s))[0]
        return float((Z.amax(-1) <= 0).double().mean())

    f_drs, f_tasil = inside(drs_res, drs_ev), inside(tasil_res, tasil_ev)
    m_drs, m_tasil = drs_ev.metrics, tasil_ev.metrics
    print(f"\nrho_L = {rho_L:.4f} m, tightening {float(cons.margin[0]):.4f} m; one-step predictions inside the "
          f"tightened set: drs-tasil {f_drs:.3f}, tasil {f_tasil:.3f}; nominal violation rate drs-tasil "
          f"{m_drs['violation_rate']['value']:.2f}, tasil {m_tasil['violation_rate']['value']:.2f}; mean "
          f"imitation gap drs-tasil {m_drs['imitation_gap_mean']['value']:.4f}, "
          f"tasil {m_tasil['imitation_gap_mean']['value']:.4f}")
    assert f_drs > f_tasil
    assert m_drs["diverged_rate"]["value"] == 0.0


def test_a_tightened_set_that_excludes_every_demonstration_is_warned_about(small_demos):
    """rho_L = 1 m tightens x <= 0.8 and y <= 0.8 by 4.47 m: no expert prediction can meet that."""
    with pytest.warns(TightenedSetWarning, match=r"rho_L = 1 tightens each safety constraint by 4\.47"):
        res = train(TrainConfig(method="drs-tasil", iterations=2, rho=1.0, rho_a=0.0), small_demos, progress=False)
    assert res.rho["expert_inside_tightened_set"] == 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", TightenedSetWarning)  # the defaults leave the demonstrations room
        res = train(TrainConfig(method="drs-tasil", iterations=2, rho=0.01, rho_a=0.0), small_demos, progress=False)
    assert 0.0 < res.rho["expert_inside_tightened_set"] <= 1.0


def test_the_command_line_says_the_warning_in_one_line(tmp_path, capsys):
    assert main(["train", "--method", "drs-tasil", "--iterations", "2", "--rho", "1", "--rho-a", "0",
                 "--set", "demos.n_rollouts=2", "--set", "demos.steps=15", "--out", str(tmp_path / "r"),
                 "--no-progress"]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "warning" in ln.lower() or ".py" in ln]
    assert len(lines) == 1 and lines[0].startswith("drsil-mj train: warning: rho_L = 1 tightens"), lines
    assert lines[0].endswith("(TightenedSetWarning)")


def test_rho_a_is_estimated_over_the_demonstrations_law():
    """rho.py says the estimate uses the demonstrations' law: train drew rho_a's initial conditions from the
    default law whatever law the demonstrations came from."""
    from drsil_mj.initial_conditions import DEMO_LAW, InitialConditionConfig
    from drsil_mj.learning.rho import estimate_rho_a
    from drsil_mj.model import UAVModel
    from drsil_mj.planner.expert import ExpertPlanner
    from drsil_mj.task import TaskConfig

    law = InitialConditionConfig(radial_halfwidth=0.0, angle_range=(2.0, 3.0))
    demos = generate_demonstrations(DemoConfig(n_rollouts=2, steps=10, initial=law))
    res = train(TrainConfig(method="tasil", iterations=1, rho_a_initial=3, rho_a_noise=4), demos, seed=0)
    sizes = dict(n_initial=3, n_noise=4, seed=0, components="position")
    expert = ExpertPlanner(TaskConfig())
    assert res.rho["rho_a"] == estimate_rho_a(UAVModel(), expert, law=law, **sizes).value
    assert res.rho["rho_a"] != estimate_rho_a(UAVModel(), expert, law=DEMO_LAW, **sizes).value
