"""Figures draw from summary rows, including metrics that are null (every rollout diverged)."""

import imageio.v3 as iio3
import matplotlib.pyplot as plt
import numpy as np
import pytest

from drsil_mj.evaluation.metrics import METRIC_KEYS
from drsil_mj.presentation.figures import plant_comparison_figure, save, seeds_figure, sweep_figure, tradeoff_figure


@pytest.fixture(autouse=True)
def _close_figures():
    """Each test's figures closed after it (pyplot keeps them open; a file of tests would pile up past 20)."""
    yield
    plt.close("all")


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


@pytest.mark.parametrize("draw", [
    lambda r: sweep_figure(r, "train.rho", ["violation_rate"]),
    lambda r: seeds_figure(r, ["violation_rate"]),
    lambda r: plant_comparison_figure(r, metrics=("violation_rate",)),
], ids=["sweep", "seeds", "plants"])
def test_a_run_into_divergence_shows_the_divergence(draw):
    """A diverged rollout counts in the safety metrics only over its finite record: a case whose rollouts
    diverge gets a diverged_rate panel beside them, in every figure of rows; a calm one does not."""
    rows = _rows()
    calm = [{**r, "metrics": {**r["metrics"], "diverged_rate": {"value": 0.0, "ci95": [0.0, 0.0]}}} for r in rows]
    assert [ax.get_title() for ax in draw(calm).axes] == ["violation_rate"]
    rows[0]["metrics"]["diverged_rate"] = {"value": 0.5, "ci95": [0.2, 0.8]}
    calm[0] = rows[0]
    assert [ax.get_title() for ax in draw(calm).axes] == ["violation_rate", "diverged_rate"]


def test_the_tradeoff_figure_labels_a_point_whose_rollouts_diverged():
    rows = [{**r, "metrics": {**r["metrics"], "diverged_rate": {"value": 0.0, "ci95": [0.0, 0.0]}}} for r in _rows()]
    for r in rows:  # both training seeds of one point: 0.5 and 0.25 of their rollouts
        if (r["plant"], r["case"], r["train.rho"]) == ("linear", "drs_0.45", 0.04):
            r["metrics"]["diverged_rate"] = {"value": 0.5 - 0.25 * r["seed"], "ci95": [0.0, 1.0]}
    fig = tradeoff_figure(rows, "imitation_gap_mean", "violation_rate", ["train.safety_weight"], "train.rho")
    labels = sorted(a.get_text() for a in fig.axes[0].texts)
    assert labels.count("rho=0.04, diverged 38%") == 1
    assert labels.count("rho=0.04") == 3 and labels.count("rho=0") == 4 and len(labels) == 8


def test_the_tradeoff_figure_names_a_point_it_cannot_draw():
    """Every rollout of both training seeds diverged: no imitation gap, so no point; a note names it."""
    rows = [{**r, "metrics": {**r["metrics"], "diverged_rate": {"value": 0.0, "ci95": [0.0, 0.0]}}} for r in _rows()]
    for r in rows:
        if (r["plant"], r["case"], r["train.rho"]) == ("mujoco", "drs_0.45", 0.04):
            r["metrics"]["diverged_rate"] = {"value": 1.0, "ci95": [1.0, 1.0]}
            r["metrics"]["imitation_gap_mean"] = {"value": None, "ci95": [None, None]}
    fig = tradeoff_figure(rows, "imitation_gap_mean", "violation_rate", ["train.safety_weight"], "train.rho")
    texts = [a.get_text() for a in fig.axes[0].texts]
    assert len(texts) == 8  # 7 points labelled, 1 note
    assert "not drawn (no value of a metric):\ndrs_0.45 safety_weight=0.45 (mujoco): rho=0.04, diverged 100%" in texts


# --- what the figures show ----------------------------------------------------------------------
def _pixel(fig, ax, xy):
    """The RGB (0..255) of data point ``xy`` of ``ax`` in the drawn figure."""
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())
    px, py = ax.transData.transform(xy)
    return image[int(round(image.shape[0] - py)), int(round(px)), :3].astype(int)


def test_the_paper_figure_shows_each_case_in_its_panel_with_the_unsafe_region_shaded():
    from types import SimpleNamespace

    from drsil_mj.presentation.figures import PANEL_TITLES, paper_figure
    from drsil_mj.task import TaskConfig

    task = TaskConfig()
    angle = np.linspace(np.pi, 1.5 * np.pi, 30)  # the bottom-left quarter of the circle, away from the unsafe set
    metrics = {k: {"value": 0.1, "ci95": [0.05, 0.2]} for k in METRIC_KEYS}

    def evaluation(radius):
        x = np.zeros((3, angle.size, 12))
        x[..., 0], x[..., 1] = radius * np.cos(angle), radius * np.sin(angle)
        traj = SimpleNamespace(control_states=x)
        expert = SimpleNamespace(control_states=x * (0.8 / radius))
        return SimpleNamespace(trajectory=traj, expert=expert, metrics=metrics)

    radii = dict(zip(PANEL_TITLES, (0.5, 0.6, 0.7, 0.9)))  # each case's rollouts at their own radius
    fig = paper_figure({case: evaluation(r) for case, r in radii.items()}, task)
    assert [ax.get_title() for ax in fig.axes] == list(PANEL_TITLES.values())  # the paper's panel order
    for ax, radius in zip(fig.axes, radii.values()):
        lines = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == angle.size]
        solid = [ln for ln in lines if ln.get_linestyle() == "-"]
        dashed = [ln for ln in lines if ln.get_linestyle() == "--"]
        assert len(solid) == 3 and len(dashed) == 3  # the rollouts thin and solid, the expert dashed
        assert np.hypot(solid[0].get_xdata(), solid[0].get_ydata()) == pytest.approx(radius)
        assert np.hypot(dashed[0].get_xdata(), dashed[0].get_ydata()) == pytest.approx(0.8)
        # Shaded where x > 0.8 or y > 0.8 (the unsafe region), white where both are below.
        for unsafe in ((1.05, -0.3), (-0.3, 1.05), (1.05, 1.1)):  # off the grid lines (at 0.5 steps)
            r, g, b = _pixel(fig, ax, unsafe)
            assert r > g + 20 and r > b + 20, (unsafe, (r, g, b))
        for safe in ((0.6, -0.3), (-0.3, 0.6), (0.3, 0.3)):
            assert (_pixel(fig, ax, safe) > 240).all(), safe


def test_the_plant_figure_draws_each_stored_interval():
    cases = [{"plant": plant, "case": case,
              "metrics": {k: {"value": v, "ci95": [v - 0.01 * (1 + i), v + 0.02 * (1 + i)]} for k in METRIC_KEYS}}
             for i, (plant, case, v) in enumerate([("linear", "a", 0.1), ("linear", "b", 0.3),
                                                   ("mujoco", "a", 0.2), ("mujoco", "b", 0.4)])]
    fig = plant_comparison_figure(cases, metrics=("imitation_gap_mean",))
    ax = fig.axes[0]
    bars = [c for c in ax.containers if hasattr(c, "errorbar")]
    assert [c.get_label() for c in bars] == ["linear", "mujoco"]
    for container, plant in zip(bars, ("linear", "mujoco")):
        stored = [c["metrics"]["imitation_gap_mean"] for c in cases if c["plant"] == plant]
        heights = [rect.get_height() for rect in container.patches]
        assert heights == pytest.approx([m["value"] for m in stored])
        segments = container.errorbar.lines[2][0].get_segments()
        assert [sorted(s[:, 1]) for s in segments] == [pytest.approx(m["ci95"]) for m in stored]


def _line(fig, label_part):
    (line,) = [ln for ln in fig.axes[0].get_lines() if label_part in ln.get_label()]
    return line


def test_a_lines_sweep_draws_one_line_per_other_swept_value_and_skips_null_seeds():
    """Two swept keys: train.rho on x, one line per safety weight (they were averaged into one line). A
    null metric of one seed leaves that seed out of the mean and the band (the band broke off where the
    null seed came first, since min/max of a list holding NaN depend on its order)."""
    rows = [r for r in _rows() if r["plant"] == "linear"]
    fig = sweep_figure(rows, "train.rho", ["imitation_gap_mean"], group_keys=["train.safety_weight"])
    labels = sorted(ln.get_label() for ln in fig.axes[0].get_lines())
    assert labels == ["drs-tasil, safety_weight=0.45 (linear)", "drs-tasil, safety_weight=0.6 (linear)"]
    # safety weight 0.6, rho 0.04: seed 1 is null, so the point is seed 0's value 0.14 (not NaN)
    np.testing.assert_allclose(_line(fig, "=0.6").get_ydata(), [0.105, 0.14])
    np.testing.assert_allclose(_line(fig, "=0.45").get_ydata(), [0.105, 0.145])
    band = [c for c in fig.axes[0].collections][1].get_paths()[0].vertices
    assert np.isfinite(band).all() and band[:, 0].max() == pytest.approx(0.04)
    reordered = sweep_figure(rows[::-1], "train.rho", ["imitation_gap_mean"], group_keys=["train.safety_weight"])
    np.testing.assert_allclose(_line(reordered, "=0.6").get_ydata(), [0.105, 0.14])


def test_the_tradeoff_figure_labels_its_lines_with_or_without_group_keys():
    """Each line's legend entry names its case, group and plant, one space apart (no group keys: no gap)."""
    rows = [r for r in _rows() if r["train.safety_weight"] == 0.45]
    grouped = tradeoff_figure(rows, "imitation_gap_mean", "violation_rate", ["train.safety_weight"], "train.rho")
    assert sorted(t.get_text() for t in grouped.axes[0].get_legend().get_texts()) == [
        "drs_0.45 safety_weight=0.45 (linear)", "drs_0.45 safety_weight=0.45 (mujoco)"]
    plain = tradeoff_figure(rows, "imitation_gap_mean", "violation_rate", [], "train.rho")
    assert sorted(t.get_text() for t in plain.axes[0].get_legend().get_texts()) == [
        "drs_0.45 (linear)", "drs_0.45 (mujoco)"]


def test_the_tradeoff_figure_keeps_conditions_apart():
    rows = [r for r in _rows() if r["plant"] == "linear" and r["train.safety_weight"] == 0.45]
    other = [{**r, "case": "drs_l1", "metrics": {**r["metrics"], "imitation_gap_mean": {"value": 1.0, "ci95": [1, 1]}}}
             for r in rows]
    fig = tradeoff_figure(rows + other, "imitation_gap_mean", "violation_rate", ["train.safety_weight"], "train.rho")
    data = [c.lines[0] for c in fig.axes[0].containers]  # each errorbar's data line
    xs = sorted(tuple(np.round(np.asarray(ln.get_xdata(), float), 6)) for ln in data)
    assert xs == [(0.105, 0.145), (1.0, 1.0)]  # two lines, not the average of the two conditions


def test_a_swept_list_value_is_a_group_of_its_own():
    """A swept tuple field (a TOML list, e.g. mujoco.external_force) grouped lines with an unhashable list."""
    rows = [{**r, "mujoco.external_force": [0.0, 0.0, float(r["train.safety_weight"] == 0.6)]}
            for r in _rows() if r["plant"] == "linear"]
    fig = sweep_figure(rows, "train.rho", ["imitation_gap_mean"], group_keys=["mujoco.external_force"])
    assert len(fig.axes[0].get_lines()) == 2


def test_the_time_figure_follows_the_median_rollout_of_the_first_uncertain_case():
    """Rollout r sits at x = 0.1 r, y = -0.5: its distance to the nearest constraint is 0.8 - 0.1 r (> 0, safe).
    TaSIL uncertain's gaps put its median (NaN last) at rollout 3, TaSIL + L1-DRAC's at 2: the figure draws
    rollout 3 in every case, with a positive distance."""
    from types import SimpleNamespace

    from drsil_mj.presentation.figures import representative_rollout, time_figure
    from drsil_mj.task import TaskConfig

    n, t = 5, np.arange(4) * 0.1
    positions = np.zeros((n, t.size, 3))
    positions[..., 0] = 0.1 * np.arange(n)[:, None]
    positions[..., 1] = -0.5

    def evaluation(gaps, l1):
        traj = SimpleNamespace(positions=positions, t=t, substeps=1, u_l1=np.zeros((n, 3, 4)) if l1 else None)
        return SimpleNamespace(trajectory=traj, stats=SimpleNamespace(imitation_gap=np.array(gaps)))

    evs = {"tasil_uncertain": evaluation([0.5, np.nan, 0.1, 0.3, 0.2], False),
           "tasil_l1_uncertain": evaluation([0.1, 0.2, 0.3, 0.4, 0.5], True)}
    assert representative_rollout(evs["tasil_uncertain"]) == 3
    fig = time_figure(evs, TaskConfig())
    assert "rollout 3 " in fig.get_suptitle()
    distance_lines = fig.axes[0].get_lines()[:2]  # one per case, before the zero line
    for line in distance_lines:
        np.testing.assert_allclose(line.get_ydata(), 0.5, atol=1e-12)


def test_the_paper_figure_is_centred_on_the_task_s_circle():
    """A circle centred at (2, -1) with its unsafe set moved along (x > 2.8 or y > -0.2): each panel is the square
    of half-width 1.45 R about the centre (it was about the origin, which left this circle off the picture), the
    dotted circle is drawn there, and the shading follows the moved half-planes."""
    from types import SimpleNamespace

    from drsil_mj.presentation.figures import paper_figure
    from drsil_mj.task import TaskConfig

    cx, cy = 2.0, -1.0
    task = TaskConfig(center=(cx, cy), safe_halfplanes=((1.0, 0.0, cx + 0.8), (0.0, 1.0, cy + 0.8)))
    x = np.zeros((1, 5, 12))
    x[..., 0], x[..., 1] = cx - 0.8, cy
    metrics = {k: {"value": 0.1, "ci95": [0.05, 0.2]} for k in METRIC_KEYS}
    ev = SimpleNamespace(trajectory=SimpleNamespace(control_states=x), expert=SimpleNamespace(control_states=x),
                         metrics=metrics)
    fig = paper_figure({"tasil_nominal": ev}, task)
    lim = 1.45 * task.radius
    for ax in fig.axes:
        assert ax.get_xlim() == pytest.approx((cx - lim, cx + lim))
        assert ax.get_ylim() == pytest.approx((cy - lim, cy + lim))
        (circle,) = [ln for ln in ax.get_lines() if ln.get_linestyle() == ":"]
        assert np.hypot(circle.get_xdata() - cx, circle.get_ydata() - cy) == pytest.approx(task.radius)
    ax = fig.axes[0]
    for unsafe in ((cx + 1.05, cy - 0.3), (cx - 0.3, cy + 1.05)):
        r, g, b = _pixel(fig, ax, unsafe)
        assert r > g + 20 and r > b + 20, (unsafe, (r, g, b))
    for safe in ((cx + 0.6, cy - 0.3), (cx - 0.3, cy + 0.6)):
        assert (_pixel(fig, ax, safe) > 240).all(), safe


def test_the_paper_figure_states_the_violation_rate_and_the_gap_in_cm():
    from types import SimpleNamespace

    from drsil_mj.presentation.figures import paper_figure
    from drsil_mj.task import TaskConfig

    x = np.zeros((2, 5, 12))
    metrics = {k: {"value": 0.5, "ci95": [0.4, 0.6]} for k in METRIC_KEYS}
    metrics["violation_rate"] = {"value": 0.25, "ci95": [0.1, 0.4]}
    metrics["imitation_gap_mean"] = {"value": 0.034, "ci95": [0.03, 0.04]}
    ev = SimpleNamespace(trajectory=SimpleNamespace(control_states=x), expert=SimpleNamespace(control_states=x),
                         metrics=metrics)
    fig = paper_figure({"tasil_nominal": ev}, TaskConfig())
    assert [t.get_text() for t in fig.axes[0].texts] == ["violation rate 0.25\nimitation gap 3.4 cm"]
    assert [t.get_text() for t in fig.axes[1].texts] == ["not run"]


def test_the_plant_bars_stand_side_by_side_around_their_case():
    cases = [{"plant": plant, "case": case, "metrics": {k: {"value": 0.1, "ci95": [0.05, 0.2]} for k in METRIC_KEYS}}
             for plant in ("linear", "mujoco") for case in ("a", "b")]
    fig = plant_comparison_figure(cases, metrics=("imitation_gap_mean",))
    ax = fig.axes[0]
    bars = [c for c in ax.containers if hasattr(c, "errorbar")]
    centres = [[r.get_x() + r.get_width() / 2 for r in c.patches] for c in bars]
    assert centres == [pytest.approx([-0.2, 0.8]), pytest.approx([0.2, 1.2])]  # width 0.4 each, ticks at 0 and 1
    assert list(ax.get_xticks()) == [0, 1]


def test_the_seeds_figure_bar_is_the_mean_over_seeds_and_a_dot_per_seed():
    rows = [{"plant": "linear", "case": "a", "seed": s,
             "metrics": {k: {"value": v, "ci95": [v, v]} for k in METRIC_KEYS}} for s, v in ((0, 0.1), (1, 0.3))]
    ax = seeds_figure(rows, ["imitation_gap_mean"]).axes[0]
    assert [p.get_height() for p in ax.patches] == pytest.approx([0.2])
    (dots,) = [ln for ln in ax.get_lines() if ln.get_marker() == "."]
    assert sorted(dots.get_ydata()) == pytest.approx([0.1, 0.3])


def test_the_tradeoff_error_bars_span_the_seeds_minimum_to_maximum():
    rows = [{"plant": "linear", "case": "c", "seed": s, "train.rho": 0.0, "train.safety_weight": 0.6,
             "metrics": {"imitation_gap_mean": {"value": x, "ci95": [x, x]},
                         "violation_rate": {"value": 0.5, "ci95": [0.5, 0.5]}}}
            for s, x in enumerate((0.1, 0.2, 0.6))]
    fig = tradeoff_figure(rows, "imitation_gap_mean", "violation_rate", ["train.safety_weight"], "train.rho")
    (c,) = fig.axes[0].containers
    assert list(c.lines[0].get_xdata()) == pytest.approx([0.3])  # the mean
    (x_bar,) = c.lines[2][0].get_segments()  # the x error bar: from the seeds' minimum to their maximum
    assert sorted(x_bar[:, 0]) == pytest.approx([0.1, 0.6])


def test_a_sweep_draws_the_linear_plant_solid_and_the_rigid_body_dashed():
    fig = sweep_figure(_rows(), "train.rho", ["imitation_gap_mean"], group_keys=["train.safety_weight"])
    styles = {(ln.get_label().rsplit("(", 1)[1].rstrip(")"), ln.get_linestyle()) for ln in fig.axes[0].get_lines()}
    assert styles == {("linear", "-"), ("mujoco", "--")}
