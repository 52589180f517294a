"""The benchmark scripts run (tiny sizes; their timings are printed, never asserted)."""

import runpy
import sys
from pathlib import Path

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
