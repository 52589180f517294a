"""The benchmark scripts run (tiny sizes; their timings are printed, never asserted)."""

import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from drsil_mj.plant.linear import LinearPlant

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def test_linear_rollout_benchmark_runs_and_puts_the_plant_back(capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["bench_linear_rollout.py", "--n", "8", "--repeat", "1"])
    fill = LinearPlant._fill
    runpy.run_path(str(BENCHMARKS / "bench_linear_rollout.py"), run_name="__main__")
    out = capsys.readouterr().out
    for line in ("full rollout / bare loop", "full + L1-DRAC / full", "background thread's work alone",
                 "the loop alone"):
        assert line in out
    assert LinearPlant._fill is fill  # the breakdown's stand-in is removed again


def test_training_benchmark_prints_every_method(capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["bench_training.py", "--iterations", "2", "--repeat", "1", "--threads", "1",
                                      "--modes", "eager"])
    before = torch.get_num_threads()
    try:
        runpy.run_path(str(BENCHMARKS / "bench_training.py"), run_name="__main__")
    finally:
        torch.set_num_threads(before)
    out = capsys.readouterr().out
    assert "1 torch threads, eager" in out
    for method in ("| bc ", "| tasil (p=1) ", "| dr-tasil ", "| drs-tasil ", "| dr-tasil, value ascent "):
        assert method in out
    assert "dr-tasil <= (ascent steps + 3)x = 8x bc" in out


def test_mujoco_benchmark_checks_that_its_replay_simulates_the_closed_loops_motion(capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["bench_mujoco.py", "--n", "4", "--horizon", "0.5", "--repeat", "1"])
    bench = runpy.run_path(str(BENCHMARKS / "bench_mujoco.py"), run_name="bench")  # its functions, not run yet
    bench["main"]()
    out = capsys.readouterr().out
    error = float(out.split("(ends ")[1].split(" from the closed loop")[0])
    assert error <= bench["REPLAY_TOLERANCE"]
    assert "x of the replayed open loop (target >= 0.5x)" in out and "the linear plant's wall time" in out
    # inputs that are not the ones the closed loop applied: the benchmark refuses to time anything
    capture = bench["capture_inputs"]

    def wrong(*args):
        inputs, tr = capture(*args)
        inputs[:, :, 0] *= 1.01  # 1 % more thrust than was applied
        return inputs, tr

    bench["main"].__globals__["capture_inputs"] = wrong  # (run_path returned a copy of the module's globals)
    with pytest.raises(SystemExit, match="the captured inputs are not the ones applied"):
        bench["main"]()


def test_linear_benchmark_times_only_valid_results():
    bench = runpy.run_path(str(BENCHMARKS / "bench_linear_rollout.py"), run_name="bench")
    verified = bench["verified"]
    verified("bare", np.zeros((2, 12)))
    with pytest.raises(SystemExit, match="'bare' did not produce a valid result"):
        verified("bare", np.full((2, 12), np.nan))

    class Run:
        x = np.zeros((2, 3, 12))
        diverged = np.array([False, True])
        u_l1 = np.zeros((2, 3, 4))

    with pytest.raises(SystemExit, match="'full' did not produce"):
        verified("full", Run())
    Run.diverged = np.array([False, False])
    verified("full", Run())
    with pytest.raises(SystemExit, match="L1-DRAC input that never acts"):
        verified("full + L1-DRAC", Run())
