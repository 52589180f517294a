"""The benchmark scripts run (tiny sizes; their timings are printed, never asserted)."""

import runpy
import sys
from pathlib import Path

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
