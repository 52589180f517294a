"""Figures draw from summary rows, including metrics that are null (every rollout diverged)."""

import imageio.v3 as iio3
import numpy as np
import pytest

from drsil_mj.evaluation.metrics import METRIC_KEYS
from drsil_mj.presentation.figures import plant_comparison_figure, save, seeds_figure, sweep_figure, tradeoff_figure


def _rows():
    rows = []
    for plant in ("linear", "mujoco"):
        for seed in (0, 1):
            for rho in (0.0, 0.04):
                for lam in (0.45, 0.6):
                    null = rho == 0.04 and lam == 0.6 and seed == 1
                    metrics = {k: ({"value": None, "ci95": [None, None]} if null and k != "violation_rate" else
                                   {"value": 0.1 + rho + seed * 0.01, "ci95": [0.05, 0.2]}) for k in METRIC_KEYS}
                    rows.append({"plant": plant, "case": f"drs_{lam}", "method": "drs-tasil", "seed": seed,
                                 "train.rho": rho, "train.safety_weight": lam,
                                 "metrics": {**metrics, "n_rollouts": 4, "n_diverged": 4 if null else 0, "seed": 0}})
    return rows


@pytest.mark.parametrize("draw", [
    lambda r: sweep_figure(r, "train.rho", ["imitation_gap_mean", "violation_rate"]),
    lambda r: tradeoff_figure(r, "imitation_gap_mean", "violation_rate", ["train.safety_weight"], "train.rho"),
    lambda r: seeds_figure(r, ["imitation_gap_mean"]),
    lambda r: plant_comparison_figure(r),
])
def test_figures_accept_null_metrics(tmp_path, draw):
    path = save(draw(_rows()), tmp_path / "f.png")
    image = iio3.imread(path)
    # a real picture: several hundred pixels a side, and more than a blank canvas
    colours = np.unique(image.reshape(-1, image.shape[-1]), axis=0)
    assert image.ndim == 3 and min(image.shape[:2]) > 200 and len(colours) > 10


def test_unknown_metric_is_an_error():
    with pytest.raises(ValueError, match="unknown metric"):
        sweep_figure(_rows(), "train.rho", ["speed"])


def test_a_sweep_into_divergence_shows_the_divergence():
    rows = _rows()
    calm = [{**r, "metrics": {**r["metrics"], "diverged_rate": {"value": 0.0, "ci95": [0.0, 0.0]}}} for r in rows]
    assert len(sweep_figure(calm, "train.rho", ["violation_rate"]).axes) == 1
    rows[0]["metrics"]["diverged_rate"] = {"value": 0.5, "ci95": [0.2, 0.8]}
    calm[0] = rows[0]
    fig = sweep_figure(calm, "train.rho", ["violation_rate"])
    assert [ax.get_title() for ax in fig.axes] == ["violation_rate", "diverged_rate"]
