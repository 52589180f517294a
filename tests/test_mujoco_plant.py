"""The rigid-body plant (issue 5): model patching, linearization, hover, steps, expert, pairing, batching, errors."""

import math
import re
import threading
from pathlib import Path

import mujoco
import numpy as np
import pytest
import scipy.linalg

from drsil_mj.config import ConfigError
from drsil_mj.control.l1_drac import L1Config, steady_state_gain
from drsil_mj.evaluation.metrics import per_rollout
from drsil_mj.evaluation.monte_carlo import evaluate, expert_reference
from drsil_mj.initial_conditions import EVAL_LAW, sample_initial_conditions
from drsil_mj.model import UAVModel
from drsil_mj.plant.linear import LinearPlant
from drsil_mj.plant.mujoco import (DisturbanceStream, HeadingWarning, MujocoConfig, MujocoLanes, MujocoPlant,
                                   euler_to_quat, lane_count, quat_to_euler, qpos_qvel_from_state,
                                   refine_increments, state_from_qpos_qvel)
from drsil_mj.plant.noise import BrownianIncrements
from drsil_mj.plant.quadrotor_model import DEFAULT_MODEL_PATH, QuadrotorModelError, build_quadrotor, default_model_path
from drsil_mj.plant.uav import UAVConfig
from drsil_mj.plant.uncertainty import SumOfSinusoids, Uncertainty, UncertaintyConfig
from drsil_mj.rollout import rollout
from drsil_mj.task import TaskConfig
from drsil_mj.timing import TimingConfig

ODD_UAV = UAVConfig(mass=1.3, J_x=0.012, J_y=0.011, J_z=0.021, g=9.7, psi_0=0.3)


class Hold:
    """Zero action: the reference stays d0."""

    def act(self, s):
        return np.zeros((s.shape[0], 4))


def _hover(n, d):
    """States at rest at the references d (n, 4)."""
    x0 = np.zeros((n, 12))
    x0[:, [0, 1, 2, 8]] = d
    return x0


def _run(plant, x0, U, steps):
    plant.reset(x0)
    out = np.stack([plant.step(U)[-1].copy() for _ in range(steps)], 1)
    plant.close()
    return out


def _exact_closed_loop(model, x0, U, steps):
    """The continuous-time closed loop x' = A_mu x + B_c U, sampled exactly every dt (reference held)."""
    M = np.zeros((16, 16))
    M[:12, :12], M[:12, 12:] = model.A_mu, model.B_c
    E = scipy.linalg.expm(M * model.dt)
    x, out = x0.copy(), []
    for _ in range(steps):
        x = x @ E[:12, :12].T + U @ E[:12, 12:].T
        out.append(x)
    return np.stack(out, 1)


# --- the model file ------------------------------------------------------------------------------
def test_model_is_patched_from_the_configs_and_the_file_documents_the_defaults():
    qm = build_quadrotor(ODD_UAV, thrust_to_weight=2.5, max_roll_pitch_moment=1.2, max_yaw_moment=0.7,
                         task=TaskConfig(radius=0.6, altitude=1.5))
    m = qm.model
    b = qm.body_id
    assert m.body_mass[b] == 1.3
    np.testing.assert_array_equal(m.body_inertia[b], [0.012, 0.011, 0.021])
    np.testing.assert_array_equal(m.body_ipos[b], 0.0)
    np.testing.assert_array_equal(m.opt.gravity, [0, 0, -9.7])
    np.testing.assert_allclose(qm.ctrl_range, [[0, 2.5 * 1.3 * 9.7], [-1.2, 1.2], [-1.2, 1.2], [-0.7, 0.7]])
    assert m.opt.timestep == 0.002 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.opt.density == 0.0 and m.opt.viscosity == 0.0  # no fluid drag by default
    # The body's mass is the inertial alone: every other body is the world.
    assert m.body_subtreemass[0] == 1.3
    # Markers follow the task: circle segments at radius 0.6, altitude 1.5; all collision-free.
    seg = [i for i in range(m.ngeom) if m.geom(i).name.startswith("reference_circle")]
    assert len(seg) == 64
    radii = np.hypot(m.geom_pos[seg, 0], m.geom_pos[seg, 1])
    np.testing.assert_allclose(radii, 0.6, rtol=1e-12)  # tangent segments touch the circle at their midpoints
    np.testing.assert_allclose(m.geom_pos[seg, 2], 1.5)
    for i in range(m.ngeom):
        if m.geom_group[i] in (1, 2):
            assert m.geom_contype[i] == 0 and m.geom_conaffinity[i] == 0, m.geom(i).name
    for cam in ("top_down", "chase"):
        m.camera(cam)
    # The unpatched file holds the defaults of UAVConfig and MujocoConfig, so it is truthful when viewed alone.
    raw = mujoco.MjModel.from_xml_path(str(DEFAULT_MODEL_PATH))
    u, c = UAVConfig(), MujocoConfig()
    assert raw.body("quadrotor").mass[0] == u.mass
    np.testing.assert_array_equal(raw.body("quadrotor").inertia, u.inertia)
    np.testing.assert_array_equal(raw.opt.gravity, [0, 0, -u.g])
    assert raw.opt.timestep == c.timestep
    np.testing.assert_allclose(raw.actuator_ctrlrange, build_quadrotor(u).ctrl_range, rtol=1e-12)


def test_the_model_file_is_found_with_or_without_the_source_tree(tmp_path):
    import tomllib

    # A regular install gets the file through pyproject's data-files; the entry names the repository's file.
    root = Path(__file__).resolve().parents[1]
    data_files = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["data-files"]
    assert (root / data_files["share/drsil-mj"][0]).resolve() == DEFAULT_MODEL_PATH.resolve()
    source, installed = tmp_path / "src.xml", tmp_path / "share.xml"
    assert default_model_path(source, installed) == source  # neither exists: the error names the source path
    installed.write_text("<mujoco/>")
    assert default_model_path(source, installed) == installed
    source.write_text("<mujoco/>")
    assert default_model_path(source, installed) == source


def _variant(tmp_path, *edits):
    """A copy of the shipped model file with each (old, new) edit applied in turn (old must occur once)."""
    text = DEFAULT_MODEL_PATH.read_text()
    for old, new in edits:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    p = tmp_path / f"variant{len(list(tmp_path.iterdir()))}.xml"
    p.write_text(text)
    return p


def test_bad_model_files_are_rejected_naming_what_is_missing(tmp_path):
    garbage = tmp_path / "garbage.xml"
    garbage.write_text("<mujoco><worldbody><body name='quadrotor'></worldbody>")
    with pytest.raises(QuadrotorModelError, match="garbage.xml does not parse as MJCF"):
        build_quadrotor(UAVConfig(), path=garbage)
    no_yaw = _variant(tmp_path, ('<general name="yaw" site="imu" gear="0 0 0 0 0 1" ctrlrange="-1 1"/>', ""))
    with pytest.raises(QuadrotorModelError, match="lacks the actuator 'yaw'"):
        build_quadrotor(UAVConfig(), path=no_yaw)
    no_site = _variant(tmp_path, ('<site name="imu"', '<site name="gps"'))
    with pytest.raises(QuadrotorModelError, match="lacks the site 'imu'"):
        build_quadrotor(UAVConfig(), path=no_site)
    no_body = _variant(tmp_path, ('name="quadrotor"', 'name="drone"'))
    with pytest.raises(QuadrotorModelError, match="lacks the body 'quadrotor'"):
        build_quadrotor(UAVConfig(), path=no_body)
    bad_gear = _variant(tmp_path, ('name="roll" site="imu" gear="0 0 0 1 0 0"',
                                   'name="roll" site="imu" gear="0 0 0 0 1 0"'))
    with pytest.raises(QuadrotorModelError, match="actuator 'roll' must have gear 0 0 0 1 0 0"):
        build_quadrotor(UAVConfig(), path=bad_gear)
    off_com = _variant(tmp_path, ('<site name="imu" pos="0 0 0"', '<site name="imu" pos="0.05 0 0"'))
    with pytest.raises(QuadrotorModelError, match="must sit at the centre of mass"):
        build_quadrotor(UAVConfig(), path=off_com)
    with pytest.raises(ConfigError, match="MujocoConfig.model_path = .* is not an existing file"):
        MujocoConfig(model_path=str(tmp_path / "nonesuch.xml"))
    # Through the plant and the rollout, before any step.
    with pytest.raises(QuadrotorModelError, match="lacks the actuator 'yaw'"):
        rollout(UAVModel(), Hold(), _hover(1, [[0, 0, 1, 0]]), plant="mujoco",
                plant_options={"config": MujocoConfig(model_path=str(no_yaw))})


_SITE = '<site name="imu" pos="0 0 0" size="0.01" group="4"/>'
_YAW = '<general name="yaw" site="imu" gear="0 0 0 0 0 1" ctrlrange="-1 1"/>'


@pytest.mark.parametrize("edits, message", [
    ([('<freejoint name="root"/>', '<joint name="a" type="hinge"/><joint name="b" type="slide"/>')],
     "body 'quadrotor' must have exactly one joint (a free joint), has 2"),
    ([('<freejoint name="root"/>', "")], "body 'quadrotor' must have exactly one joint (a free joint), has 0"),
    ([('<freejoint name="root"/>', '<freejoint name="base"/>')], "body 'quadrotor' must carry the free joint 'root'"),
    ([('<freejoint name="root"/>', '<joint name="root" type="ball"/>')], "must carry the free joint 'root'"),
    ([(_SITE, ""), ("<worldbody>", "<worldbody>" + _SITE)], "site 'imu' must be on body 'quadrotor'"),
    ([(_SITE, _SITE.replace("/>", ' quat="0.7071068 0 0 0.7071068"/>'))], "site 'imu' must be aligned with the body"),
    ([(_YAW, _YAW + '<general name="extra" site="imu" gear="1 0 0 0 0 0"/>')],
     "expected exactly the actuators thrust, roll, pitch, yaw; found 5"),
    ([(_SITE, _SITE + '<site name="tip" pos="0 0 0"/>'), ('name="thrust" site="imu"', 'name="thrust" site="tip"')],
     "actuator 'thrust' must act on site 'imu'"),
    ([(_YAW, _YAW.replace("/>", ' biastype="affine"/>'))], "actuator 'yaw' must be a unit-gain actuator without bias"),
    ([(_YAW, _YAW.replace("/>", ' dyntype="filter" dynprm="0.02"/>'))], "actuator 'yaw' must be a unit-gain"),
    ([(_YAW, _YAW.replace("/>", ' gainprm="2"/>'))], "actuator 'yaw' must be a unit-gain"),
])
def test_a_model_file_the_plant_cannot_drive_is_refused_saying_why(tmp_path, edits, message):
    """Each structural requirement of the plant (quadrotor_model._validate), broken alone in the shipped file."""
    with pytest.raises(QuadrotorModelError, match=re.escape(message)):
        build_quadrotor(UAVConfig(), path=_variant(tmp_path, *edits))


def test_the_file_s_own_inertial_is_replaced_by_the_uav_s(tmp_path):
    """An off-centre, non-diagonal <inertial> in the file: the compiled body has the UAVConfig's diagonal
    inertia about its origin, in the body frame (the site at the centre of mass passes its check)."""
    path = _variant(tmp_path, ('<inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.02"/>',
                               '<inertial pos="0.02 0 0.01" mass="1" fullinertia="0.01 0.012 0.02 0.001 0.0005 0"/>'))
    qm = build_quadrotor(ODD_UAV, path=path)
    m, b = qm.model, qm.body_id
    np.testing.assert_array_equal(m.body_ipos[b], 0.0)
    np.testing.assert_array_equal(m.body_iquat[b], [1, 0, 0, 0])
    np.testing.assert_array_equal(m.body_inertia[b], [0.012, 0.011, 0.021])
    assert m.body_mass[b] == 1.3


def test_actuators_declared_in_another_order_are_found_by_name_and_refused_by_the_plant(tmp_path):
    """QuadrotorModel lists ids and ranges in the input's order (thrust, roll, pitch, yaw) whatever the file's
    order; the plant, which writes ctrl as that vector, refuses a file that declares them otherwise."""
    thrust = '<general name="thrust" site="imu" gear="0 0 1 0 0 0" ctrlrange="0 19.62"/>'
    path = _variant(tmp_path, (thrust, "@"), (_YAW, thrust), ("@", _YAW))  # the two swapped
    qm = build_quadrotor(UAVConfig(), path=path)
    assert qm.actuator_ids == (3, 1, 2, 0)
    np.testing.assert_allclose(qm.ctrl_range, [[0, 2 * 9.81], [-1.4, 1.4], [-1.4, 1.4], [-1, 1]])
    with pytest.raises(ConfigError, match=r"declared in the order thrust, roll, pitch, yaw \(ids \(3, 1, 2, 0\)\)"):
        MujocoPlant(UAVModel(), 2, config=MujocoConfig(model_path=str(path)))


def test_config_is_validated_naming_the_field_and_range(model):
    cases = [
        (dict(timestep=0.02), r"MujocoConfig.timestep must lie in \(0.0, 0.01\]"),
        (dict(timestep=0.0), r"MujocoConfig.timestep must lie in"),
        (dict(integrator="verlet"), "MujocoConfig.integrator must be one of 'euler'"),
        (dict(nthread=-1), "MujocoConfig.nthread must be an integer >= 0"),
        (dict(backend="gpu"), "MujocoConfig.backend must be one of 'batch', 'serial'"),
        (dict(thrust_to_weight=0.9), r"MujocoConfig.thrust_to_weight must lie in \(1.0, 10.0\]"),
        (dict(max_yaw_moment=0.0), r"MujocoConfig.max_yaw_moment must lie in \(0.0, 100.0\]"),
        (dict(air_density=-1.0), "MujocoConfig.air_density must be >= 0"),
        (dict(external_force=(1.0, 2.0)), r"MujocoConfig.external_force must be three numbers"),
        (dict(external_torque=(0.0, math.nan, 0.0)), r"MujocoConfig.external_torque\[1\] must be finite"),
        (dict(block=0), "MujocoConfig.block must be an integer >= 1"),
        (dict(background=1), "MujocoConfig.background must be true or false"),
        (dict(lanes=0), "MujocoConfig.lanes must be an integer >= 1"),
    ]
    for kw, msg in cases:
        with pytest.raises(ConfigError, match=msg):
            MujocoConfig(**kw)
    with pytest.raises(ConfigError, match="unknown option.*'nthreads'.*allowed: model_path"):
        MujocoConfig.from_dict({"nthreads": 2})
    assert MujocoConfig.from_dict(MujocoConfig(nthread=2).to_dict()) == MujocoConfig(nthread=2)
    with pytest.raises(ConfigError, match="unknown plant option.*'nthread'"):
        rollout(model, Hold(), _hover(1, [[0, 0, 1, 0]]), plant="mujoco", plant_options={"nthread": 1})


def test_a_mujoco_without_batch_is_refused_for_the_batch_backend(model, monkeypatch, tmp_path, capsys):
    """mujoco.batch arrived in MuJoCo 3.17. On an older one the batch backend (the default) is a ConfigError
    naming the field, the version needed and the serial alternative, where the plant is made and up front in
    reproduce and bench (which train first); the serial backend and the linear plant's verbs still work."""
    from drsil_mj.plant import mujoco as mj_plant
    from drsil_mj.presentation.cli import main

    assert mj_plant.has_mujoco_batch()  # the installed one (pyproject asks for >= 3.17)
    monkeypatch.setattr(mj_plant, "has_mujoco_batch", lambda: False)
    message = r"mujoco.backend = 'batch' needs mujoco >= 3.17 .*or set mujoco.backend = 'serial'"
    with pytest.raises(ConfigError, match=message):
        rollout(model, Hold(), _hover(1, [[0, 0, 1, 0]]), plant="mujoco")
    serial = rollout(model, Hold(), _hover(1, [[0, 0, 1, 0]]), plant="mujoco",
                     plant_options={"config": MujocoConfig(backend="serial")})
    assert not serial.diverged.any()
    for verb in (["reproduce"], ["bench", "paper"]):
        assert main([*verb, "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache")]) == 2
        assert "needs mujoco >= 3.17" in capsys.readouterr().err
        assert not any(tmp_path.iterdir())  # refused before any work
    assert main(["model"]) == 0


def test_physics_timestep_must_divide_the_control_interval(model):
    with pytest.raises(ConfigError, match=r"TimingConfig.dt \(the control interval\) = 0.01 must be a positive "
                                          r"integer multiple of MujocoConfig.timestep \(the physics step\) = 0.003"):
        MujocoPlant(model, 2, config=MujocoConfig(timestep=0.003))
    with pytest.raises(ConfigError, match="must be a positive integer multiple of MujocoConfig.timestep"):
        rollout(model, Hold(), _hover(1, [[0, 0, 1, 0]]), plant="mujoco",
                plant_options={"config": {"timestep": 0.0015}})
    # 0.0025 divides 0.01: accepted, 4 physics steps per control step.
    assert MujocoPlant(model, 1, config=MujocoConfig(timestep=0.0025)).substeps == 4


def test_a_state_space_drift_is_refused_not_left_out(model):
    """Uncertainty.drift acts on the linear model's 12-state; the rigid body has no such input."""
    unc = Uncertainty(drift=lambda x, t: np.zeros_like(x), aleatoric=False)
    with pytest.raises(ConfigError, match="MuJoCo plant takes no Uncertainty.drift"):
        MujocoPlant(model, 2, unc)
    with pytest.raises(ConfigError, match="MuJoCo plant takes no Uncertainty.drift"):
        rollout(model, Hold(), _hover(2, [[0, 0, 1, 0]] * 2), plant="mujoco", uncertainty=unc)


# --- state mapping ------------------------------------------------------------------------------
def test_state_mapping_matches_mujoco_conventions(rng):
    eta = np.column_stack([rng.uniform(-1.2, 1.2, 50), rng.uniform(-1.4, 1.4, 50), rng.uniform(-3.1, 3.1, 50)])
    q = euler_to_quat(eta)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=1e-14)
    np.testing.assert_allclose(quat_to_euler(q), eta, atol=1e-12)
    # Z-Y-X: R = Rz(psi) Ry(theta) Rx(phi), against MuJoCo's own quaternion -> matrix.
    for k in range(5):
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q[k])
        ph, th, ps = eta[k]
        Rx = np.array([[1, 0, 0], [0, math.cos(ph), -math.sin(ph)], [0, math.sin(ph), math.cos(ph)]])
        Ry = np.array([[math.cos(th), 0, math.sin(th)], [0, 1, 0], [-math.sin(th), 0, math.cos(th)]])
        Rz = np.array([[math.cos(ps), -math.sin(ps), 0], [math.sin(ps), math.cos(ps), 0], [0, 0, 1]])
        np.testing.assert_allclose(R.reshape(3, 3), Rz @ Ry @ Rx, atol=1e-14)
    # qvel[3:6] of a free joint is the body rate: the Euler angles move as eta' = W(eta) omega_body.
    m = build_quadrotor(UAVConfig(), visuals=False).model
    d = mujoco.MjData(m)
    x = np.zeros(12)
    x[6:9] = [0.3, -0.2, 1.0]
    x[9:12] = [0.4, -0.7, 0.9]
    qpos, qvel = qpos_qvel_from_state(x[None])
    h = 1e-7
    qnext = qpos[0].copy()
    mujoco.mj_integratePos(m, qnext, qvel[0], h)
    rate = (quat_to_euler(qnext[3:7]) - x[6:9]) / h
    ph, th = x[6], x[7]
    W = np.array([[1, math.sin(ph) * math.tan(th), math.cos(ph) * math.tan(th)],
                  [0, math.cos(ph), -math.sin(ph)],
                  [0, math.sin(ph) / math.cos(th), math.cos(ph) / math.cos(th)]])
    np.testing.assert_allclose(rate, W @ x[9:12], rtol=1e-5)
    d.qpos[:], d.qvel[:] = qpos[0], qvel[0]
    np.testing.assert_allclose(state_from_qpos_qvel(d.qpos, d.qvel)[0], x, atol=1e-14)
    # Yaw is continuous: within pi of a reference.
    x2 = x.copy()
    x2[8] = 3.0 + 2 * math.pi
    qp, qv = qpos_qvel_from_state(x2[None])
    assert state_from_qpos_qvel(qp, qv, psi_ref=np.array([8.0]))[0, 8] == pytest.approx(x2[8], abs=1e-12)
    assert state_from_qpos_qvel(qp, qv)[0, 8] == pytest.approx(3.0, abs=1e-12)


def test_a_start_far_from_the_linearization_heading_is_warned_about():
    """The LQR is designed at psi_0: a rigid body started 0.5 rad away is warned about (it diverges there), a
    start within the tolerance is not, nor one a full turn away (the heading that matters is wrapped)."""
    import warnings

    from drsil_mj.plant.mujoco import HEADING_TOLERANCE, HeadingWarning

    plant = MujocoPlant(UAVModel(UAVConfig(psi_0=0.5)), 3)
    x0 = np.zeros((3, 12))
    x0[:, 2] = 1.0
    x0[:, 8] = [0.5, 0.5 + 2 * math.pi, 0.5 - 0.9 * HEADING_TOLERANCE]
    with warnings.catch_warnings():
        warnings.simplefilter("error", HeadingWarning)
        plant.reset(x0)
    x0[1, 8] = 0.0
    with pytest.warns(HeadingWarning, match=r"up to 0\.5 rad from uav\.psi_0 = 0\.5 rad.*set task\.yaw = uav\.psi_0"):
        plant.reset(x0)
    x0[1, 8] = 0.5 - 1.1 * HEADING_TOLERANCE
    with pytest.warns(HeadingWarning, match=r"up to 0\.11 rad"):
        plant.reset(x0)


def test_lanes_warn_about_the_start_heading_once_over_all_their_rows():
    """Two lanes: one HeadingWarning with the largest offset of all rows (each lane warned with its own before),
    attributed to the caller of reset(), as a single plant's is."""
    import warnings

    x0 = np.zeros((4, 12))
    x0[:, 2] = 1.0
    x0[:, 8] = [0.3, 0.0, 0.0, 0.5]  # one far start in each lane
    lanes = MujocoLanes(UAVModel(), 4, lanes=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lanes.reset(x0)
    lanes.close()
    heading = [w for w in caught if issubclass(w.category, HeadingWarning)]
    assert [str(w.message)[:38] for w in heading] == ["the rigid body starts up to 0.5 rad fr"]
    assert heading[0].filename == __file__
    single = MujocoPlant(UAVModel(), 4)
    with pytest.warns(HeadingWarning, match=r"up to 0\.5 rad") as record:
        single.reset(x0)
    single.close()
    assert [w.filename for w in record] == [__file__]


@pytest.mark.filterwarnings("ignore::drsil_mj.plant.mujoco.HeadingWarning")  # it starts 0.15 rad from psi_0
def test_yaw_is_unwrapped_through_pi():
    model = UAVModel(UAVConfig(psi_0=3.2))
    plant = MujocoPlant(model, 1)
    xs = _run(plant, _hover(1, [[0, 0, 1, 3.05]]), np.array([[0, 0, 1, 3.35]]), 300)
    psi = xs[0, :, 8]
    assert psi[-1] == pytest.approx(3.35, abs=1e-4) and np.abs(np.diff(psi)).max() < 0.05


@pytest.mark.filterwarnings("ignore::drsil_mj.plant.mujoco.HeadingWarning")  # it starts at yaw ~3 rad
def test_the_loops_measured_state_is_the_state_mapping_of_the_simulation(model):
    # MujocoPlant._measure is a component-major fast path of state_from_qpos_qvel: the two agree.
    n = 16
    unc = UncertaintyConfig().sample(0, n, "test")
    plant = MujocoPlant(model, n, unc, seed=0, purpose="test")
    rng = np.random.default_rng(0)
    x0 = np.zeros((n, 12))
    x0[:, 0:3] = rng.uniform(-0.5, 0.5, (n, 3)) + [0, 0, 1]
    x0[:, 6:9] = rng.uniform(-0.3, 0.3, (n, 3)) + [0, 0, 3.0]
    x0[:, 9:12] = rng.uniform(-0.5, 0.5, (n, 3))
    plant.reset(x0)
    U = x0[:, [0, 1, 2, 8]] + 0.1
    for _ in range(20):
        prev = plant.x.copy()
        states = plant.step(U)
        expected = state_from_qpos_qvel(plant._sim.qpos, plant._sim.qvel, psi_ref=states[-2, :, 8])
        np.testing.assert_allclose(states[-1], expected, rtol=0, atol=1e-12)
        assert np.abs(states[0, :, 8] - prev[:, 8]).max() < 0.1  # continuous yaw across the control step


# --- linearization -------------------------------------------------------------------------------
@pytest.mark.parametrize("uav", [UAVConfig(), ODD_UAV], ids=["paper", "odd"])
def test_transition_jacobians_at_hover_match_A_q_B_q_up_to_the_integrators_dt2_terms(uav):
    """mjd_transitionFD (Euler) at hover vs the paper's A_q, B_q in the 12-state coordinates.

    At hover the tangent coordinates of MuJoCo's free joint (position, local rotation vector,
    world velocity, body rate) equal (p, eta - eta_0, v, omega) to first order, so the 12-state
    Jacobians are the tangent ones permuted. MuJoCo's Euler integrator is semi-implicit
    (v+ = v + h a, q+ = q + h v+), so in exact arithmetic its transition matrices are
        A_h = I + h A_q + h^2 N A_q,   B_h = h B_q + h^2 N B_q,
    with N the kinematic part of A_q (p' = v, eta' = omega). The test checks (1) A_h, B_h to the
    finite differences' accuracy (centred, eps = 1e-6: ~1e-9 here, tolerance 1e-7 relative to the
    entries' scale), and (2) that the only deviation from the Euler map I + h A_q, h B_q of the
    paper is that h^2 term: max |deviation| = h^2 max|N A_q| = h^2 g max(|cos psi_0|, |sin psi_0|) (A) and
    h^2 max|N B_q| = h^2 / min(J) (B): 3.9e-5 and 4e-4 at the paper's values.
    """
    model = UAVModel(uav)
    qm = build_quadrotor(uav, visuals=False)
    m, h = qm.model, qm.timestep
    d = mujoco.MjData(m)
    x = np.zeros(12)
    x[2], x[8] = 1.0, uav.psi_0
    qpos, qvel = qpos_qvel_from_state(x[None])
    d.qpos[:], d.qvel[:] = qpos[0], qvel[0]
    d.ctrl[:] = [uav.mass * uav.g, 0, 0, 0]
    A = np.zeros((12, 12))
    B = np.zeros((12, 4))
    mujoco.mjd_transitionFD(m, d, 1e-6, True, A, B, None, None)
    perm = [0, 1, 2, 6, 7, 8, 3, 4, 5, 9, 10, 11]  # paper index -> tangent index (pos, rot, vel, angvel)
    A12, B12 = A[np.ix_(perm, perm)], B[perm]
    N = np.zeros((12, 12))
    N[0:3, 3:6] = N[6:9, 9:12] = np.eye(3)
    A_h = np.eye(12) + h * model.A_q + h * h * N @ model.A_q
    B_h = h * model.B_q + h * h * N @ model.B_q
    np.testing.assert_allclose(A12, A_h, rtol=0, atol=1e-7 * h * np.abs(model.A_q).max())
    np.testing.assert_allclose(B12, B_h, rtol=0, atol=1e-7 * h * np.abs(model.B_q).max())
    dA = np.abs(A12 - (np.eye(12) + h * model.A_q)).max()
    dB = np.abs(B12 - h * model.B_q).max()
    s, c = abs(math.sin(uav.psi_0)), abs(math.cos(uav.psi_0))
    assert dA == pytest.approx(h * h * uav.g * max(s, c), rel=1e-5)
    assert dB == pytest.approx(h * h / min(uav.J_x, uav.J_y, uav.J_z), rel=1e-5)


# --- closed-loop behaviour ---------------------------------------------------------------------
@pytest.mark.parametrize("uav", [UAVConfig(), ODD_UAV], ids=["paper", "odd"])
def test_hover_holds_position(uav):
    """No disturbance: 10 s at rest at d (any position, yaw psi_0) drifts < 1 mm.

    With the wrong mass or gravity the thrust offset would leave a steady altitude error
    Delta m g / K_z (0.29 m for 0.3 kg), so this also checks that the model follows UAVConfig.
    """
    model = UAVModel(uav)
    d = np.array([[0.0, 0.0, 1.0, uav.psi_0], [0.4, -0.7, 1.2, uav.psi_0], [-0.8, 0.0, 0.5, uav.psi_0]])
    plant = MujocoPlant(model, 3)
    xs = _run(plant, _hover(3, d), d, 1000)
    drift = np.abs(xs[:, :, 0:3] - d[:, None, 0:3]).max()
    assert drift < 1e-3
    assert np.abs(xs[:, :, 8] - uav.psi_0).max() < 1e-3
    assert sum(plant.info()["clip_counts"].values()) == 0


@pytest.mark.parametrize("plant_cls", [MujocoPlant, LinearPlant])
def test_the_reference_is_read_from_its_values_at_every_step(model, plant_cls):
    """A caller that keeps one reference buffer and writes a new d into it (a step of 0.5 m in x at 0.1 s)
    flies exactly as one that passes a new array: step(U) reads U's values each call, not its identity."""
    d0 = np.array([[0.0, 0.0, 1.0, 0.0]])
    results = []
    for in_place in (True, False):
        plant = plant_cls(model, 1)
        plant.reset(_hover(1, d0))
        U = d0.copy()
        for k in range(100):
            if k == 10:
                if in_place:
                    U[0, 0] += 0.5
                else:
                    U = U + [[0.5, 0, 0, 0]]
            x = plant.step(U)[-1].copy()
        plant.close()
        results.append(x)
    np.testing.assert_array_equal(results[0], results[1])
    assert results[0][0, 0] > 0.4  # and it did follow the step (measured 0.476 m rigid, 0.477 m linear, 0.9 s after it)


def test_small_reference_steps_give_the_same_response_on_both_plants(model):
    """2 cm steps in x, y, z and a 0.02 rad yaw step from hover, 5 s, compared every dt.

    Both plants discretize the same continuous closed loop x' = A_mu x + B_c d: the linear one
    by Euler at dt = 0.01 (the paper's), the rigid body at h = 0.002 with the LQR every step.
    The rigid body stays within 2% of the step of the exact continuous response (measured:
    0.6% in position, 1.7% altitude coupling from the thrust tilt, 1.6% in yaw), so what is
    left between the plants is the linear plant's Euler error: < 5% of the step for the
    position steps (measured 4.6%), and for the yaw step, whose closed-loop poles
    -15.8 +- 15.8j make Euler at dt = 0.01 6.6% off the continuous response, at most that
    error plus the rigid body's 2% (measured 6.1%).
    """
    size = np.array([0.02, 0.02, 0.02, 0.02])
    d0 = np.tile([0.0, 0.0, 1.0, 0.0], (4, 1))
    d1 = d0 + np.diag(size)
    x0 = _hover(4, d0)
    mj = _run(MujocoPlant(model, 4), x0, d1, 500)
    lin = _run(LinearPlant(model, 4), x0, d1, 500)
    cont = _exact_closed_loop(model, x0, d1, 500)
    ref = [0, 1, 2, 8]
    dev_lin = np.abs(mj[..., ref] - lin[..., ref]).max(axis=(1, 2)) / size
    dev_cont = np.abs(mj[..., ref] - cont[..., ref]).max(axis=(1, 2)) / size
    euler = np.abs(lin[..., ref] - cont[..., ref]).max(axis=(1, 2)) / size
    print(f"\nstep response, max deviation / step (x, y, z, yaw steps): rigid vs linear {np.round(dev_lin, 4)}, "
          f"rigid vs continuous {np.round(dev_cont, 4)}, linear (Euler) vs continuous {np.round(euler, 4)}")
    assert (dev_cont < 0.02).all()
    assert (dev_lin[:3] < 0.05).all()
    assert dev_lin[3] <= euler[3] + 0.02
    # Every step settles at its reference on both plants.
    np.testing.assert_allclose(mj[:, -1][:, ref], d1, atol=1e-5)
    # With the linear plant's Euler step as fine as the physics step (dt = 0.002), every channel,
    # yaw included, agrees within 5 % of the step: the 6 % at dt = 0.01 is the paper's discretization.
    fine = UAVModel(timing=TimingConfig(dt=0.002, planner_period=0.1, horizon=1.0))
    mj_f = _run(MujocoPlant(fine, 4), x0, d1, 2500)
    lin_f = _run(LinearPlant(fine, 4), x0, d1, 2500)
    dev_f = np.abs(mj_f[..., ref] - lin_f[..., ref]).max(axis=(1, 2)) / size
    print(f"at dt = 0.002: rigid vs linear {np.round(dev_f, 4)}")
    assert (dev_f < 0.05).all()


def test_constant_epistemic_uncertainty_is_a_reference_offset_on_the_rigid_body():
    """A constant H_mu enters as the wrench L H: thrust along body z, body moments rotated to world.

    As on the linear plant, the closed loop then settles at x = S (d + H). At yaw 0.7 rad a moment
    applied about the wrong axes (e.g. not rotated to world) would settle elsewhere. Both the fast
    path (a SumOfSinusoids with zero frequency) and the general one (any callable) are checked.
    """
    uav = UAVConfig(psi_0=0.7)
    model = UAVModel(uav)
    H = np.array([0.02, -0.03, 0.04, 0.05])
    d = np.array([[0.1, -0.2, 1.0, 0.7]] * 2)
    amp = np.zeros((2, 4, 2))
    amp[:, :, 0] = H
    sines = SumOfSinusoids(amplitude=amp, frequency=np.zeros((2, 4, 2)), phase=np.full((2, 4, 2), np.pi / 2))
    for h_mu in (sines, lambda x, t: np.tile(H, (x.shape[0], 1))):
        plant = MujocoPlant(model, 2, Uncertainty(H_mu=h_mu, aleatoric=False))
        xs = _run(plant, _hover(2, d), d, 1000)
        np.testing.assert_allclose(xs[:, -1][:, [0, 1, 2, 8]], d + H, atol=2e-4)


@pytest.mark.filterwarnings("ignore::drsil_mj.plant.mujoco.HeadingWarning")  # it starts at yaw 0.7 rad
def test_the_disturbance_thrust_acts_along_the_tilted_body_z(model):
    """At a tilted attitude the thrust part of L H acts along body z in world, R e_3, not along R^T e_3.

    (The test above settles level, where the two agree.) One physics step from the same state, with and without
    a constant H on the z channel: the control is the same in both, so the velocity difference after the step is
    the wrench's alone, h F / m R e_3 (MuJoCo's Euler step; xfrc_applied is constant over the step).
    """
    H = np.array([0.0, 0.0, 0.04, 0.0])  # the z channel: thrust only (L's third column has no moments)
    x0 = np.zeros((1, 12))
    x0[0, 0:3] = (0.1, -0.2, 1.0)
    x0[0, 6:9] = (0.3, -0.2, 0.7)
    d = x0[:, [0, 1, 2, 8]].copy()
    after = []
    for h_mu in (None, lambda x, t: np.tile(H, (x.shape[0], 1))):
        plant = MujocoPlant(model, 1, Uncertainty(H_mu=h_mu, aleatoric=False))
        plant.reset(x0)
        after.append(plant.step(d)[0, 0].copy())
    thrust = (model.L @ H)[0]
    assert thrust > 0 and np.allclose((model.L @ H)[1:], 0.0)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, euler_to_quat(x0[0, 6:9]))
    R = R.reshape(3, 3)
    assert np.linalg.norm(R[:, 2] - R[2, :]) > 0.1  # the two directions differ at this attitude
    np.testing.assert_allclose(after[1][3:6] - after[0][3:6], plant.h * thrust / model.uav.mass * R[:, 2],
                               rtol=1e-6, atol=1e-12)


def _first_noisy_step(plant_cls, model, seed=5, n=64):
    """From rest in hover at (0, 0, 1): the states after one control step under the Brownian noise alone (n, 12),
    that step's increments dW (n, 6) and the plant."""
    x0 = _hover(n, np.tile([0, 0, 1, 0], (n, 1)))
    plant = plant_cls(model, n, Uncertainty(aleatoric=True), seed=seed, purpose="test")
    x1 = _run(plant, x0, x0[:, [0, 1, 2, 8]], 1)[:, 0]
    return x1, BrownianIncrements(seed, n, 6, model.dt, "test").next(), plant


def test_aleatoric_noise_is_the_linear_plants_brownian_path(model):
    """Same seed: the rigid body's noise force integrates to the linear plant's sigma_v dW over each dt.

    From hover, over the first control step v_x and v_y change only through the noise force
    (the tilt it causes adds g theta dt ~ 1e-5 against sigma_v dW ~ 1e-2) and v_z also through the
    thrust feedback K_vz / m = 4.5 / s (a few % over 0.01 s); the linear plant's change is exactly
    sigma_v dW.
    """
    x_mj, dW, _ = _first_noisy_step(MujocoPlant, model)
    dv_mj, dv_lin = x_mj[:, 3:6], _first_noisy_step(LinearPlant, model)[0][:, 3:6]  # from rest: v is the change
    np.testing.assert_allclose(dv_lin, model.uav.sigma_v * dW[:, 0:3], rtol=1e-12)
    np.testing.assert_allclose(dv_mj[:, :2], dv_lin[:, :2], rtol=0, atol=2e-3 * np.abs(dv_lin).max())
    np.testing.assert_allclose(dv_mj[:, 2], dv_lin[:, 2], rtol=0, atol=5e-2 * np.abs(dv_lin).max())
    # A different seed gives a different path.
    other = _first_noisy_step(MujocoPlant, model, seed=6)[0][:, 3:6]
    assert np.abs(other - dv_mj).max() > 10 * np.abs(dv_mj[:, :2] - dv_lin[:, :2]).max()


def test_the_noise_force_scales_with_the_mass_and_the_noise_torque_with_sigma_eta():
    """With m = 2 and sigma_eta = 3 sigma_v (the defaults, m = 1 and sigma_v = sigma_eta, hide a missing mass or a
    swapped sigma), the first control step's velocity change is sigma_v dW as on the linear plant, and the body
    rates change by sigma_eta dW_w less what the LQR's rate feedback (K_omega / J, 26 and 32 1/s) takes back
    within the step: the bridged increments arrive over the s = 5 substeps, so on average a fraction
    (K_omega / J) dt (s - 1) / (2 s) = 0.10-0.13 of it (measured slopes 0.89, 0.94, 0.86 here)."""
    model = UAVModel(UAVConfig(mass=2.0, sigma_v=0.1, sigma_eta=0.3))
    dx, dW, plant = _first_noisy_step(MujocoPlant, model)  # from rest: its velocities and rates are the changes
    dv = model.uav.sigma_v * dW[:, 0:2]
    np.testing.assert_allclose(dx[:, 3:5], dv, rtol=0, atol=2e-3 * np.abs(dv).max())
    s = plant.substeps
    for axis in range(3):
        kept = 1.0 - model.K[1 + axis, 9 + axis] / model.uav.inertia[axis] * model.dt * (s - 1) / (2 * s)
        slope = np.polyfit(model.uav.sigma_eta * dW[:, 3 + axis], dx[:, 9 + axis], 1)[0]
        assert abs(slope - kept) < 0.08, (axis, slope, kept)


def test_state_dependent_diffusion_enters_through_the_input_channels(model):
    """H_sigma(x) dW enters as the wrench L H_sigma dW_i / h (DESIGN.md: B_c H_sigma dW on the linear plant).

    H_sigma puts 1e-3 of the Brownian component 0 into the x_d channel, i.e. a white-noise pitch moment
    1e-2 dW / h. Over the first control step the linear plant's pitch rate moves by B_c[q, x_d] dW; the
    rigid body's by the same minus what its LQR (pitch-rate gain 0.26 / J_y = 26 / s, applied every
    physics step) takes back within the step: with the rate at the start of each physics step growing
    like the bridge's partial sums, 26 h (0 + 1 + 2 + 3 + 4) / 5 = 10% on average (20% at most).
    """
    n = 64
    hs = np.zeros((n, 4, 6))
    hs[:, 0, 0] = 1e-3  # 1 mm of x_d per unit dW: pitch-rate increments ~0.1 rad/s, no actuator clipping
    unc = Uncertainty(H_mu=None, H_sigma=lambda x: hs, aleatoric=False)
    x0 = _hover(n, np.tile([0, 0, 1, 0], (n, 1)))
    U = x0[:, [0, 1, 2, 8]]
    dq_mj = _run(MujocoPlant(model, n, unc, seed=9), x0, U, 1)[:, 0, 10]
    dq_lin = _run(LinearPlant(model, n, unc, seed=9), x0, U, 1)[:, 0, 10]
    np.testing.assert_allclose(dq_lin, 1e-3 * model.B_c[10, 0] * BrownianIncrements(9, n, 6, model.dt).next()[:, 0],
                               rtol=1e-12)
    ratio = np.sum(dq_mj * dq_lin) / np.sum(dq_lin * dq_lin)
    print(f"\nH_sigma pitch-rate increment, rigid / linear: {ratio:.3f}")
    assert 0.85 < ratio < 0.95
    assert np.abs(dq_mj - ratio * dq_lin).max() < 0.2 * np.abs(dq_lin).max()
    assert np.corrcoef(dq_mj, dq_lin)[0, 1] > 0.95


def test_disturbance_stream_bridges_the_coarse_increments(model):
    n, block = 4000, 3
    unc = Uncertainty(aleatoric=True)
    s = DisturbanceStream(model, n, unc, seed=2, purpose="test", substeps=5, h=0.002, block=block,
                          external_force=np.array([0.5, 0.0, -1.0]), background=True)
    blk = s.get(0)
    coarse = BrownianIncrements(2, n, 6, model.dt, "test", chunk=block).block()
    u = model.uav
    dv = (blk.force - [0.5, 0.0, -1.0]) * (0.002 / (u.mass * u.sigma_v))  # back to dW_v,i
    dw = blk.wrench[..., 1:4] * (0.002 / (u.inertia * u.sigma_eta))  # back to dW_w,i (no epistemic part here)
    fine = np.concatenate([dv, dw], -1).reshape(block, 5, n, 6)
    np.testing.assert_allclose(fine.sum(1), coarse, rtol=0, atol=1e-15)
    # Each bridged increment is N(0, h): variance within 5 standard errors (sqrt(2 / samples)).
    var = fine.reshape(-1, 6).var(0)
    np.testing.assert_allclose(var, 0.002, rtol=5 * math.sqrt(2 / (block * 5 * n)))
    # Consecutive sub-increments of one step are uncorrelated (the bridge is the conditional law:
    # correlation -1 / (s - 1) between them given the sum, 0 unconditionally).
    a, b = fine[:, 0].ravel(), fine[:, 1].ravel()
    assert abs(np.corrcoef(a, b)[0, 1]) < 5 / math.sqrt(a.size)
    with pytest.raises(RuntimeError, match="in order"):
        s.get(2)
    s.close()
    # refine_increments itself: exact sums.
    Z = np.random.default_rng(0).normal(size=(2, 5, 7, 6))
    dW = np.random.default_rng(1).normal(size=(2, 7, 6))
    np.testing.assert_allclose(refine_increments(dW, Z).sum(1), dW, atol=1e-14)
    shift = refine_increments(dW, Z) - Z  # one correction per step, shared by its sub-increments
    np.testing.assert_allclose(shift, np.broadcast_to(shift[:, :1], shift.shape), atol=1e-14)


def test_expert_flies_the_circle_with_the_linear_plants_imitation_gap(model, task, expert):
    """Nominal (no uncertainty), 8 evaluation starts, 15 s.

    The imitation gap's reference is the expert on the nominal linear plant, so there it is 0
    by construction. On the rigid body it is the plants' difference. Stated tolerance: 2 cm in
    3-D (measured: mean 1.16 cm, max 1.32 cm), 1 cm horizontally (measured 4.5 mm) and 1 cm after
    the first 3 s (measured 7 mm).
    Where it comes from: in the first 2 s the expert's transient tilts the body up to 0.3 rad,
    and the rigid body loses 1 - cos(tilt) (up to 4%) of its vertical thrust, which the linear
    model does not have; the altitude loop (and the expert's altitude integral) turns it into a
    cm-level altitude excursion. Tracking is as good as on the linear plant (< 1 mm RMS).
    """
    x0, d0 = sample_initial_conditions(EVAL_LAW, task, 8, 0, "evaluate")
    ref = expert_reference(model, task, x0, d0)
    lin = rollout(model, expert, x0, d0, plant="linear")
    mj = rollout(model, expert, x0, d0, plant="mujoco")
    g_lin = per_rollout(lin, ref, task)
    g_mj = per_rollout(mj, ref, task)
    np.testing.assert_array_equal(g_lin.imitation_gap, 0.0)
    dp = mj.control_states[..., 0:3] - ref.control_states[..., 0:3]
    late = mj.t[:: mj.substeps] >= 3.0
    horizontal, after3 = np.linalg.norm(dp[..., :2], axis=-1).max(), np.linalg.norm(dp[:, late], axis=-1).max()
    print(f"\nexpert imitation gap, nominal: linear {g_lin.imitation_gap.max():.4g} m, rigid body mean "
          f"{g_mj.imitation_gap.mean():.4g} m, max {g_mj.imitation_gap.max():.4g} m, horizontal max "
          f"{horizontal:.3g} m, after 3 s {after3:.3g} m")
    assert g_mj.imitation_gap.max() < 0.02
    assert horizontal < 0.01 and after3 < 0.01
    assert np.sqrt(g_mj.tracking_mse.max()) < 1e-3 and np.sqrt(g_lin.tracking_mse.max()) < 1e-3
    assert task.radial_error(mj.positions[:, mj.t >= 5.0]).max() < 0.01  # DESIGN.md's expert requirement
    assert not mj.diverged.any() and sum(mj.info["clip_counts"].values()) == 0


def test_side_by_side_monte_carlo_with_uncertainty(model, task, expert):
    """The expert under the paper's uncertainty on both plants, paired seed by seed (N = 32).

    Printed: every metric with its 95% bootstrap interval on both plants. Asserted only what the
    pairing implies: the same initial conditions, no divergence, and per-rollout imitation gaps
    that move together (correlation > 0.8: the same epistemic realization and Brownian path
    drive both; unpaired draws would give ~0). How close the values are is reported, not asserted.
    """
    unc = UncertaintyConfig()
    ev = {p: evaluate(expert, model=model, task=task, plant=p, uncertainty=unc, n=32, seed=0, n_bootstrap=500)
          for p in ("linear", "mujoco")}
    lines = ["", "| metric | linear | mujoco |", "|---|---|---|"]
    for key, v in ev["linear"].metrics.items():
        if isinstance(v, dict):
            w = ev["mujoco"].metrics[key]
            lines.append(f"| {key} | {v['value']:.4g} [{v['ci95'][0]:.4g}, {v['ci95'][1]:.4g}] | "
                         f"{w['value']:.4g} [{w['ci95'][0]:.4g}, {w['ci95'][1]:.4g}] |")
    info = ev["mujoco"].trajectory.info
    lines.append(f"rigid-body clipping fraction {info['clip_fraction']}")
    print("\n".join(lines))
    a, b = ev["linear"].stats.imitation_gap, ev["mujoco"].stats.imitation_gap
    print(f"per-rollout imitation gap correlation {np.corrcoef(a, b)[0, 1]:.3f}")
    np.testing.assert_allclose(ev["mujoco"].trajectory.x[:, 0], ev["linear"].trajectory.x[:, 0], atol=1e-15)
    assert not ev["mujoco"].trajectory.diverged.any() and not ev["linear"].trajectory.diverged.any()
    assert np.corrcoef(a, b)[0, 1] > 0.8


# --- batching, bit for bit -----------------------------------------------------------------------
def test_batched_path_equals_the_single_simulation_path_bit_for_bit(task, expert):
    """mujoco.batch on 1 and 2 threads and one MjData per rollout (mj_step in a loop) give identical bits.

    Also identical: disturbances generated on a worker thread or inline, and the model with or without
    its massless, collision-free visual geoms. (Each run has the default 2 lanes of 3 rollouts.)
    """
    model = UAVModel(timing=TimingConfig(horizon=1.0))
    x0, d0 = sample_initial_conditions(EVAL_LAW, task, 6, 3, "evaluate")
    runs = {}
    for name, cfg in {"batch1": MujocoConfig(nthread=1), "batch2": MujocoConfig(nthread=2, background=True),
                      "serial": MujocoConfig(backend="serial", background=False),
                      "visuals": MujocoConfig(nthread=2, simulate_visuals=True)}.items():
        cfg = cfg.replace(external_force=(0.1, -0.2, 0.3), external_torque=(0.0, 0.01, -0.02))
        runs[name] = rollout(model, expert, x0, d0, plant="mujoco", uncertainty=UncertaintyConfig(), seed=3,
                             plant_options={"config": cfg})
    base = runs["serial"]
    assert np.isfinite(base.x).all() and np.abs(base.x[:, -1] - base.x[:, 0]).max() > 1e-3
    for name, tr in runs.items():
        np.testing.assert_array_equal(tr.x, base.x, err_msg=name)
        np.testing.assert_array_equal(tr.info["clip_counts_per_rollout"], base.info["clip_counts_per_rollout"])
    again = rollout(model, expert, x0, d0, plant="mujoco", uncertainty=UncertaintyConfig(), seed=4)
    assert not np.array_equal(again.x, base.x)


def test_lanes_run_concurrently_and_agree_with_one_batch_to_rounding(task, expert):
    """Lanes (row groups with their own simulations and closed loops) give the one-batch numbers.

    The disturbances are the same (one stream of all N rollouts, shared); only the batched products of
    other row counts round differently, so the runs agree to ~1e-15 relative, not bit for bit. A planner
    that does not declare itself row-wise sees the whole batch while the lanes are stepped in turn.
    """
    model = UAVModel(timing=TimingConfig(horizon=1.0))
    x0, d0 = sample_initial_conditions(EVAL_LAW, task, 7, 5, "evaluate")
    unc = UncertaintyConfig()
    assert lane_count(MujocoConfig(lanes=3), 7, unc.sample(5, 7, "evaluate")) == 3
    assert lane_count(MujocoConfig(lanes=3), 5, None) == 2 and lane_count(MujocoConfig(), 1, None) == 1
    assert lane_count(MujocoConfig(), 7, Uncertainty(H_mu=lambda x, t: np.zeros((x.shape[0], 4)))) == 1
    seen = set()

    class Counting:  # the expert, recording which threads act
        rowwise = True

        def act(self, s):
            seen.add(threading.current_thread().name)
            return expert.act(s)

    class Whole:  # the expert, not declared row-wise
        def act(self, s):
            assert s.shape[0] == 7
            return expert.act(s)

    runs = {}
    for name, planner, cfg in [("one", Counting(), MujocoConfig(lanes=1)), ("two", Counting(), MujocoConfig()),
                               ("three", Counting(), MujocoConfig(lanes=3, nthread=2, background=True)),
                               ("turns", Whole(), MujocoConfig(lanes=3))]:
        runs[name] = rollout(model, planner, x0, d0, plant="mujoco", uncertainty=unc, l1=L1Config(), seed=5,
                             plant_options={"config": cfg})
    assert {"rollout-lane-1", "rollout-lane-2"} <= seen  # the lanes' loops ran on their own threads
    base = runs["one"]
    assert np.abs(base.x[:, -1] - base.x[:, 0]).max() > 1e-2 and np.abs(base.u_l1).max() > 1e-3
    for name, tr in runs.items():
        np.testing.assert_allclose(tr.x, base.x, rtol=1e-12, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(tr.u_l1, base.u_l1, rtol=1e-9, atol=1e-12, err_msg=name)
        np.testing.assert_array_equal(tr.diverged, base.diverged)
        assert tr.info["clip_counts_per_rollout"].shape == (7, 4)
        assert tr.info["clip_counts"] == base.info["clip_counts"]
    # The lanes' plant steps its lanes in turn under the Plant protocol, like one plant.
    lanes = MujocoLanes(model, 7, unc.sample(5, 7, "evaluate"), seed=5, lanes=3)
    assert [r.stop - r.start for r, _ in lanes.lanes] == [2, 3, 2]
    lanes.reset(x0)
    states = lanes.step(d0)
    assert states.shape == (5, 7, 12) and np.isfinite(states).all()
    lanes.close()


def test_a_failing_lane_stops_the_others_and_its_error_is_raised(task, expert):
    model = UAVModel(timing=TimingConfig(horizon=2.0))
    x0, d0 = sample_initial_conditions(EVAL_LAW, task, 6, 5, "evaluate")

    class Breaks:
        rowwise = True

        def __init__(self):
            self.calls = 0

        def act(self, s):
            if threading.current_thread().name == "rollout-lane-1":
                self.calls += 1
                if self.calls == 3:
                    raise ArithmeticError("lane 1 failed at its third tick")
            return expert.act(s)

    for cfg in (MujocoConfig(), MujocoConfig(background=True)):
        with pytest.raises(ArithmeticError, match="third tick"):
            rollout(model, Breaks(), x0, d0, plant="mujoco", uncertainty=UncertaintyConfig(), seed=5,
                    plant_options={"config": cfg})

    class BreaksMain(Breaks):
        def act(self, s):
            if threading.current_thread() is threading.main_thread():
                raise KeyboardInterrupt
            return expert.act(s)

    with pytest.raises(KeyboardInterrupt):
        rollout(model, BreaksMain(), x0, d0, plant="mujoco", uncertainty=UncertaintyConfig(), seed=5)
    assert threading.active_count() == 1 or not any(t.name.startswith("rollout-lane") for t in threading.enumerate())


def test_a_plant_refuses_inconsistent_lane_wiring_before_any_step(model):
    """Its own MjData of another count; a shared stream's rows that are strided, or the stream's H_mu a callable
    (it would see one lane's rows only), or its physics step not the plant's: each a clear error."""
    zero = Uncertainty(aleatoric=False)

    def stream(unc=zero, h=0.002):
        return DisturbanceStream(model, 4, unc, seed=0, purpose="test", substeps=5, h=h, block=4,
                                 external_force=np.zeros(3))

    qm = MujocoConfig().build(model.uav)
    with pytest.raises(ValueError, match="the serial backend needs 2 MjData, got 3"):
        MujocoPlant(model, 2, datas=[mujoco.MjData(qm.model) for _ in range(3)], quadrotor=qm)
    with pytest.raises(ValueError, match=r"must be a contiguous range of 2 of the stream's 4 rollouts"):
        MujocoPlant(model, 2, zero, stream=stream(), rows=slice(0, 4, 2))
    callable_mu = Uncertainty(H_mu=lambda x, t: np.zeros((x.shape[0], 4)), aleatoric=False)
    with pytest.raises(ConfigError, match="lanes of a shared disturbance stream need a time-only H_mu"):
        MujocoPlant(model, 2, callable_mu, stream=stream(callable_mu), rows=slice(0, 2))
    with pytest.raises(ValueError, match="the shared disturbance stream has another physics grid"):
        MujocoPlant(model, 2, zero, stream=stream(h=0.001), rows=slice(2, 4))
    MujocoPlant(model, 2, zero, stream=stream(), rows=slice(2, 4)).close()  # the consistent wiring builds


def test_the_external_torque_acts_alike_with_and_without_a_disturbance_wrench(model):
    """MujocoConfig.external_torque is added on the path that writes the uncertainty's wrench too (a callable
    H_mu of zero takes it) and on the path without one: the same flight, to rounding."""
    cfg = MujocoConfig(external_torque=(0.02, -0.01, 0.1), backend="serial")
    x0 = _hover(2, np.array([[0.0, 0.0, 1.0, 0.0], [0.3, -0.4, 1.2, 0.0]]))
    U = np.zeros((2, 4))
    runs = []
    for unc in (Uncertainty(aleatoric=False), Uncertainty(H_mu=lambda x, t: np.zeros((x.shape[0], 4)),
                                                          aleatoric=False)):
        plant = MujocoPlant(model, 2, unc, config=cfg)
        plant.reset(x0)
        runs.append(np.concatenate([plant.step(U) for _ in range(50)]))
        plant.close()
    assert np.abs(runs[0][-1, :, 9:12]).max() > 1e-2  # the torque turned the body
    np.testing.assert_allclose(runs[1], runs[0], rtol=0, atol=1e-12)


def test_a_vertical_pitch_is_measured_not_nan(model):
    """At theta = pi/2 the rotation's R_31 = -sin(theta) rounds past -1 for some headings and rolls; the measured
    pitch is then pi/2, not arcsin's NaN. (The start is far from psi_0: the heading warning is expected.)"""
    rng = np.random.default_rng(0)
    eta = np.column_stack([rng.uniform(-3, 3, 400), np.full(400, math.pi / 2), rng.uniform(-3, 3, 400)])
    q = euler_to_quat(eta)
    r31 = 2 * (q[:, 1] * q[:, 3] - q[:, 0] * q[:, 2])
    past = np.flatnonzero(np.abs(r31) > 1)
    assert past.size >= 4, "the rounding case must be exercised"
    x0 = np.zeros((4, 12))
    x0[:, 2], x0[:, 6:9] = 1.0, eta[past[:4]]
    plant = MujocoPlant(model, 4)
    with pytest.warns(HeadingWarning):
        x = plant.reset(x0)
    np.testing.assert_allclose(x[:, 7], math.pi / 2, atol=1e-7)
    plant.close()


def test_info_before_the_first_step_reports_no_clipping():
    """Zero physics steps: clip fractions of 0, not 0 / 0."""
    plant = MujocoPlant(UAVModel(), 2)
    plant.reset(_hover(2, np.array([[0.0, 0.0, 1.0, 0.0]] * 2)))
    info = plant.info()
    assert info["clip_fraction"] == {"thrust": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}
    assert info["clip_counts"] == {"thrust": 0, "roll": 0, "pitch": 0, "yaw": 0}
    plant.close()


# --- divergence ----------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["batch", "serial"])
def test_diverging_rollouts_are_flagged_not_hidden(model, tmp_path, monkeypatch, backend):
    """A MuJoCo warning (NaN wrench: MuJoCo resets that simulation) and a runaway are flagged diverged, on either
    backend (the serial one reads each MjData's warning counters after its step)."""
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its warnings to ./MUJOCO_LOG.TXT

    def poisoned(x, t):
        H = np.zeros((x.shape[0], 4))
        if t >= 0.5:
            H[1] = np.nan  # rollout 1 only, from 0.5 s
        return H

    class Runaway:
        def act(self, s):
            a = np.zeros((s.shape[0], 4))
            a[2, 0] = 5.0  # rollout 2's reference runs away
            return a

    x0 = _hover(4, np.tile([0, 0, 1, 0], (4, 1)))
    tr = rollout(model, Runaway(), x0, plant="mujoco", uncertainty=Uncertainty(H_mu=poisoned, aleatoric=False),
                 plant_options={"config": MujocoConfig(backend=backend)})
    assert tr.n == 4 and tr.diverged.tolist() == [False, True, True, False]
    k = tr.diverged_step[1]
    assert tr.t[k] == pytest.approx(0.5 + 0.002, abs=1e-12)  # the first state after the poisoned step
    assert np.isnan(tr.x[1, k:]).all() and np.isfinite(tr.x[1, :k]).all()
    assert np.isfinite(tr.x[[0, 3]]).all() and np.abs(tr.x[[0, 3], :, 0:3] - [0, 0, 1]).max() < 1e-9
    assert tr.info["warnings"].get("mjWARN_BADQACC", 0) >= 1 and tr.info["flagged_by_mujoco"] >= 1


_COLLISION = ('<geom name="collision" type="box" size="0.17 0.17 0.03" mass="0" contype="1" conaffinity="1" '
              'group="3" rgba="0 0 0 0"/>')
_FLOOR = '<geom name="floor" type="plane" size="3 3 0.1" material="floor" contype="1" conaffinity="1"/>'
_FLOOR_VARIANTS = {  # (collision geom(s) of the body, floor), each replacing the shipped model's
    "shipped": (_COLLISION, _FLOOR),
    "rotated offset box": (_COLLISION.replace('size="0.17 0.17 0.03"', 'size="0.17 0.1 0.03" pos="0.02 0.01 -0.02" '
                                              'euler="10 20 30"'), _FLOOR),
    "sphere": (_COLLISION.replace('type="box" size="0.17 0.17 0.03"', 'type="sphere" size="0.1" pos="0.05 0 0.02"'),
               _FLOOR),
    "capsule": (_COLLISION.replace('type="box" size="0.17 0.17 0.03"', 'type="capsule" size="0.03" '
                                   'fromto="-0.15 0.05 0.01 0.15 -0.1 0.04"'), _FLOOR),
    "cylinder": (_COLLISION.replace('type="box" size="0.17 0.17 0.03"', 'type="cylinder" size="0.15 0.03"'), _FLOOR),
    "ellipsoid": (_COLLISION.replace('type="box"', 'type="ellipsoid"'), _FLOOR),
    "welded leg": (_COLLISION.replace('contype="1" conaffinity="1"', 'contype="0" conaffinity="0"')
                   + '<body name="leg" pos="0 0 -0.1" euler="0 30 0"><geom type="capsule" size="0.01 0.05" mass="0" '
                   'contype="1" conaffinity="1"/></body>', _FLOOR),
    "tilted raised floor": (_COLLISION, _FLOOR.replace('type="plane"', 'type="plane" pos="0 0 0.05" euler="15 -10 0"')),
    "floor in a static body": (_COLLISION, '<body name="ground" pos="0 0 0.1" euler="0 0 40"><geom type="plane" '
                               'size="3 3 0.1" contype="1" conaffinity="1"/></body>'),
    "margins and a gap": (_COLLISION.replace('type="box"', 'type="box" margin="0.01"'),
                          _FLOOR.replace('type="plane"', 'type="plane" margin="0.05" gap="0.02"')),
}


@pytest.mark.parametrize("variant", list(_FLOOR_VARIANTS))
def test_floor_contact_is_mujocos_own_contact_detection(variant, tmp_path):
    """FloorContact says a pose touches the floor exactly where MuJoCo's collision detection (mj_forward) has an
    active contact, over random poses near the floor (tilts up to 1.5 rad), for the shipped collision box and for
    the geoms and floors a user's model may have: each geom type, a geom on a body welded to the quadrotor, a
    tilted floor, a floor in a static body, margins and a gap (MuJoCo adds the margins; a gap only adds inactive
    contacts)."""
    from drsil_mj.plant.mujoco import FloorContact, euler_to_quat

    coll, floor = _FLOOR_VARIANTS[variant]
    xml = DEFAULT_MODEL_PATH.read_text()
    assert _COLLISION in xml and _FLOOR in xml
    path = tmp_path / "quadrotor.xml"
    path.write_text(xml.replace(_COLLISION, coll).replace(_FLOOR, floor))
    qm = MujocoConfig(model_path=str(path)).build(UAVConfig())
    contact = FloorContact(qm)
    assert len(contact.pairs) == 1
    m, d = qm.model, mujoco.MjData(qm.model)
    rng = np.random.default_rng(0)
    a, touching, agree, poses = qm.qpos_adr, 0, 0, 300
    for _ in range(poses):
        d.qpos[a:a + 3] = [rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.1, 0.4)]
        d.qpos[a + 3:a + 7] = euler_to_quat(rng.uniform(-1.5, 1.5, (1, 3)))[0]
        mujoco.mj_forward(m, d)
        active = any(c.exclude == 0 for c in d.contact[:d.ncon])
        hit = contact.touching(d.qpos[None, a:a + 3].copy(), d.xmat[qm.body_id].reshape(3, 3, 1).copy())
        agree += active == (hit is not None)
        touching += active
    assert agree == poses and 0.15 * poses < touching < 0.9 * poses  # both cases well represented


def test_a_rollout_that_hits_the_floor_is_flagged_at_its_contact_or_rests_there_if_allowed():
    """A reference that descends below the floor: the body touches the floor and is flagged diverged from that
    physics step (counted in info's floor_contacts, not as a MuJoCo warning); the other rollout flies on. With
    flag_floor_contact = false it lands and rests on its collision box (half-height 0.03 m), unflagged. A start on
    the floor is refused before the run, naming the setting."""
    model = UAVModel(UAVConfig(), TimingConfig(horizon=3.0))

    class Descend:
        def act(self, s):
            a = np.zeros((s.shape[0], 4))
            a[0, 2] = -0.2  # rollout 0's reference sinks 2 m/s
            return a

    x0 = _hover(2, np.tile([0, 0, 0.5, 0], (2, 1)))
    tr = rollout(model, Descend(), x0, plant="mujoco")
    assert tr.diverged.tolist() == [True, False] and tr.info["floor_contacts"] == 1
    assert tr.info["flagged_by_mujoco"] == 0
    k = tr.diverged_step[0]
    assert np.isnan(tr.x[0, k:]).all() and np.isfinite(tr.x[0, :k]).all()
    assert 0.03 < tr.x[0, k - 1, 2] < 0.1  # the last state recorded: just above the floor, tilted at most slightly
    assert np.isfinite(tr.x[1]).all()
    rest = rollout(model, Descend(), x0, plant="mujoco",
                   plant_options={"config": MujocoConfig(flag_floor_contact=False)})
    assert not rest.diverged.any() and rest.info["floor_contacts"] == 0
    assert rest.x[0, -1, 2] == pytest.approx(0.03, abs=2e-3)  # resting on its box
    assert rest.x[0, :, 2].min() > 0.0
    on_floor = _hover(2, np.array([[0.0, 0.0, 0.02, 0.0], [0.0, 0.0, 1.0, 0.0]]))
    with pytest.raises(ConfigError, match="x0 of rollout 0 has the body touching the floor.*flag_floor_contact"):
        rollout(model, Descend(), on_floor, plant="mujoco")
    # refused before anything restarts: a plant that ran, then was refused, cannot step on from a half-reset
    for plant in (MujocoPlant(model, 2, seed=0, purpose="test"), MujocoLanes(model, 4, seed=0, purpose="test")):
        start = _hover(plant.n, np.tile([0, 0, 1.0, 0], (plant.n, 1)))
        plant.reset(start)
        plant.step(start[:, [0, 1, 2, 8]])
        start[-1, 2] = 0.02  # the last rollout (of the second lane, for the lanes) on the floor
        with pytest.raises(ConfigError, match=f"x0 of rollout {plant.n - 1} has the body touching the floor"):
            plant.reset(start)
        with pytest.raises(RuntimeError, match="reset"):
            plant.step(start[:, [0, 1, 2, 8]])
        plant.close()
    with pytest.raises(ConfigError, match="MujocoConfig.flag_floor_contact must be"):
        MujocoConfig(flag_floor_contact=1)


def test_a_flagged_rollouts_clip_counts_stop_at_its_flag():
    """clip_counts count a diverged rollout until it was flagged (the end of its planner period): its parked
    state with the runaway reference would keep its commands clipped, and those steps are not flown."""
    model = UAVModel(UAVConfig(), TimingConfig(horizon=2.0))

    class Runaway:
        def act(self, s):
            a = np.zeros((s.shape[0], 4))
            a[0, 0] = 5.0
            return a

    x0 = _hover(2, np.tile([0, 0, 1, 0], (2, 1)))
    tr = rollout(model, Runaway(), x0, plant="mujoco")
    assert tr.diverged.tolist() == [True, False]
    per_tick = tr.steps_per_planner * tr.substeps
    flown = ((tr.diverged_step[0] - 1) // per_tick + 1) * per_tick
    per = tr.info["clip_counts_per_rollout"]
    assert 0 < per[0].max() <= flown
    assert sum(tr.info["clip_counts"].values()) == per.sum()


def test_a_quarantined_rollout_is_held_at_its_start_and_its_counts_stop(model, tmp_path, monkeypatch):
    """MujocoPlant.quarantine(mask, x0): the masked rows restart at x0 (yaw as x0 gives it, not unwrapped against
    the diverged state's wound yaw), are held there unsimulated and never reported NaN again (here rollout 0
    is also flagged by MuJoCo: a NaN wrench from 0.1 s); their clip counts stay those of the divergence, also
    when a later call's mask names them again."""
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its warnings to ./MUJOCO_LOG.TXT
    two_pi = 2 * math.pi

    def poisoned(x, t):
        H = np.zeros((x.shape[0], 4))
        if t >= 0.1:
            H[0] = np.nan
        return H

    start = _hover(2, np.array([[0.0, 0.0, 1.0, two_pi + 0.05], [0.0, 0.0, 1.0, 0.0]]))
    U = start[:, [0, 1, 2, 8]].copy()
    U[0, 0], U[1, 0] = 5.0, 0.1  # rollout 0's reference runs away (its commands clip); rollout 1 moves 10 cm
    plant = MujocoPlant(model, 2, Uncertainty(H_mu=poisoned, aleatoric=False), seed=0, purpose="test")
    plant.reset(start)
    for _ in range(20):
        out = plant.step(U)
    assert np.isnan(out[:, 0]).all() and plant.info()["flagged_by_mujoco"] == 1
    assert plant.x[0, 8] > 6.0  # its yaw is continuous from the wound start
    frozen = plant.info()["clip_counts_per_rollout"][0].copy()
    assert frozen.sum() > 0
    park = _hover(2, np.array([[0.0, 0.0, 1.0, 0.05], [0.0, 0.0, 1.0, 0.0]]))
    before = plant.x[1].copy()
    x = plant.quarantine(np.array([True, False]), park)
    np.testing.assert_allclose(x[0], park[0], atol=1e-12)
    np.testing.assert_array_equal(x[1], before)
    for _ in range(5):
        out = plant.step(U)
        np.testing.assert_allclose(out[:, 0], np.broadcast_to(park[0], out[:, 0].shape), atol=1e-12)
    assert np.abs(out[-1, 1] - before).max() > 0  # the other one flies on
    plant.quarantine(np.array([True, True]), park)
    np.testing.assert_array_equal(plant.info()["clip_counts_per_rollout"][0], frozen)
    plant.close()


def test_a_command_below_the_thrust_range_is_clipped_to_zero_thrust_and_counted(model):
    """A 3 m step down asks for a negative total thrust: the rotors give 0 N, so the body falls freely (MuJoCo's
    semi-implicit Euler: z_n = z_0 - g h^2 n (n + 1) / 2 after n physics steps) and every physics step counts as a
    clipped thrust command; the rollout that holds its hover counts none."""
    n_steps = 20
    x0 = _hover(2, np.tile([0, 0, 1, 0], (2, 1)))
    U = x0[:, [0, 1, 2, 8]].copy()
    U[1, 2] = -2.0
    plant = MujocoPlant(model, 2, Uncertainty(aleatoric=False), seed=0, purpose="test")
    z = _run(plant, x0, U, n_steps)[:, :, 2]
    j = n_steps * plant.substeps
    assert z[1, -1] == pytest.approx(1.0 - model.uav.g * plant.h**2 * j * (j + 1) / 2, abs=1e-9)
    assert plant.info()["clip_counts_per_rollout"].tolist() == [[0, 0, 0, 0], [j, 0, 0, 0]]


# --- L1-DRAC on the rigid body -------------------------------------------------------------------
def test_l1_drac_estimates_and_cancels_a_constant_external_force():
    """A payload-like constant force F_z = -2 N and yaw torque 0.1 N m through MujocoConfig, 10 s hover.

    Both are matched (they act through the thrust and yaw channels), i.e. the reference-channel
    uncertainty sigma = (0, 0, F_z / L_zz, tau_z / L_psipsi) = (0, 0, -0.2, 0.01). Without L1-DRAC
    the LQR settles at d + sigma (20 cm low). With it, U_L1 converges to -g sigma, g the
    closed-form steady-state gain of the piecewise-constant law (0.95 at the defaults), and the
    offset shrinks to (1 - g) sigma.
    """
    model = UAVModel(timing=TimingConfig(horizon=10.0))
    cfg = MujocoConfig(external_force=(0.0, 0.0, -2.0), external_torque=(0.0, 0.0, 0.1))
    x0 = _hover(2, np.array([[0.0, 0.0, 1.0, 0.0], [0.3, -0.4, 1.2, 0.0]]))
    d = x0[:, [0, 1, 2, 8]]
    sigma = np.array([0.0, 0.0, -2.0 / model.L[0, 2], 0.1 / model.L[3, 3]])
    opts = {"config": cfg}
    plain = rollout(model, Hold(), x0, plant="mujoco", plant_options=opts)
    aug = rollout(model, Hold(), x0, plant="mujoco", l1=L1Config(), plant_options=opts)
    ref = [0, 1, 2, 8]
    off_plain = plain.x[:, -1][:, ref] - d
    off_aug = aug.x[:, -1][:, ref] - d
    np.testing.assert_allclose(off_plain, np.tile(sigma, (2, 1)), atol=2e-3)
    g = steady_state_gain(L1Config(), model.dt)
    np.testing.assert_allclose(aug.u_l1[:, -1], np.tile(-g * sigma, (2, 1)), atol=0.03 * np.abs(sigma).max())
    np.testing.assert_allclose(off_aug, np.tile((1 - g) * sigma, (2, 1)), atol=0.03 * np.abs(sigma).max())
    assert np.abs(off_aug).max() < 0.1 * np.abs(off_plain).max()


# --- command line -----------------------------------------------------------------------------------
def test_cli_evaluates_on_the_rigid_body_with_its_settings_section(tmp_path, capsys):
    from drsil_mj.presentation.cli import main

    out = tmp_path / "ev"
    assert main(["evaluate", "--plant", "mujoco", "--n", "3", "--uncertain", "--out", str(out),
                 "--set", "timing.horizon=3.0", "--set", "mujoco.nthread=1", "--set", "mujoco.max_yaw_moment=0.9"]) == 0
    import json

    m = json.loads((out / "metrics.json").read_text())
    assert m["config"]["plant"] == "mujoco" and m["config"]["mujoco"]["max_yaw_moment"] == 0.9
    assert m["plant_info"]["ctrl_range"]["yaw"] == [-0.9, 0.9] and m["n_rollouts"] == 3
    assert main(["evaluate", "--plant", "mujoco", "--n", "2", "--out", str(tmp_path / "bad"),
                 "--set", "mujoco.timestep=0.003"]) == 2
    assert "multiple of the physics step mujoco.timestep" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_the_rigid_body_lanes_refuse_a_u_of_another_shape():
    """The default rigid-body plant for N >= 4 is MujocoLanes: it sliced U per lane and dropped extra rows.
    An x0 of another shape or not finite is refused by both rigid-body plants, before any lane is reset."""
    from drsil_mj.plant.mujoco import MujocoLanes

    plant = MujocoLanes(UAVModel(), 4, lanes=2)
    x0 = np.zeros((4, 12))
    x0[:, 2] = 1.0
    single = MujocoPlant(UAVModel(), 4)
    for bad, message in ((x0[:3], r"x0 must have shape \(4, 12\), got \(3, 12\)"),
                         (np.where(np.arange(4)[:, None] == 3, np.nan, x0), "x0 must be finite")):
        for p in (plant, single):
            with pytest.raises(ValueError, match=message):
                p.reset(bad)
    single.close()
    assert not plant.lanes[0][1]._ready  # the first lane was not reset before the second's rows were checked
    plant.reset(x0)
    for U in (np.zeros((5, 4)), np.zeros(4), np.zeros((4, 3))):
        with pytest.raises(ValueError, match=r"U must have shape \(4, 4\)"):
            plant.step(U)
    assert plant.step(np.tile([0.0, 0.0, 1.0, 0.0], (4, 1))).shape[1:] == (4, 12)
    plant.close()


def test_the_config_s_air_density_reaches_the_model_and_simulation_strips_both_visual_groups():
    """MujocoConfig.air_density (default 0, which hides a dropped setting) is the compiled model's density, and
    the simulation model keeps no geom of either visual group (1: body geometry, 2: task markers)."""
    from drsil_mj.plant.quadrotor_model import VISUAL_GROUPS

    u = UAVConfig()
    assert MujocoConfig(air_density=1.2).build(u).model.opt.density == 1.2
    shown, bare = MujocoConfig().build(u, visuals=True).model, MujocoConfig().build(u, visuals=False).model
    assert set(VISUAL_GROUPS) <= set(shown.geom_group.tolist())
    assert not set(VISUAL_GROUPS) & set(bare.geom_group.tolist())


def test_a_model_without_cameras_simulates(tmp_path):
    """Only rendering needs the cameras: a model file without them builds for simulation (visuals=False) and is
    refused, naming the camera, for rendering. (The air density is checked above, through MujocoConfig.)"""
    text = DEFAULT_MODEL_PATH.read_text()
    no_cameras = tmp_path / "no_cameras.xml"
    no_cameras.write_text("\n".join(line for line in text.splitlines() if "<camera " not in line))
    assert build_quadrotor(UAVConfig(), path=no_cameras, visuals=False).model.ncam == 0
    with pytest.raises(QuadrotorModelError, match="lacks the camera 'top_down'"):
        build_quadrotor(UAVConfig(), path=no_cameras)


def test_the_task_markers_are_those_of_the_task_that_runs():
    """Off the defaults (centre (0.4, -0.3), a third, oblique half-plane 2x - y <= 1 given unnormalized), the
    circle is about the task's centre and each unsafe half-plane {a . p > b} gets a wall on its boundary
    (n . p = b / |a|, n = a / |a|), turned to face n, and a floor patch from the boundary out to the floor's
    edge (3 m); the file's own markers are all replaced."""
    task = TaskConfig(radius=0.6, center=(0.4, -0.3), altitude=1.6,
                      safe_halfplanes=((1.0, 0.0, 0.8), (0.0, 1.0, 0.8), (2.0, -1.0, 1.0)))
    m = build_quadrotor(UAVConfig(), task=task).model
    seg = [i for i in range(m.ngeom) if m.geom(i).name.startswith("reference_circle")]
    assert len(seg) == 64
    np.testing.assert_allclose(np.hypot(m.geom_pos[seg, 0] - 0.4, m.geom_pos[seg, 1] + 0.3), 0.6, rtol=1e-12)
    unsafe = sorted(m.geom(i).name for i in range(m.ngeom) if m.geom(i).name.startswith("unsafe_"))
    assert unsafe == [f"unsafe_{j}_{part}" for j in range(3) for part in ("floor", "wall")]
    for j, (a_x, a_y, b) in enumerate(task.safe_halfplanes):
        n = np.array([a_x, a_y]) / math.hypot(a_x, a_y)
        off = b / math.hypot(a_x, a_y)
        wall, floor = m.geom(f"unsafe_{j}_wall"), m.geom(f"unsafe_{j}_floor")
        np.testing.assert_allclose(wall.pos, [*(off * n), 1.0], atol=1e-12)
        depth = (3.0 - off) / 2
        np.testing.assert_allclose(floor.pos[:2], (off + depth) * n, atol=1e-12)
        np.testing.assert_allclose(floor.size[0], depth, rtol=1e-12)
        for g in (wall, floor):  # the box's local x axis is the half-plane's normal
            R = np.empty(9)
            mujoco.mju_quat2Mat(R, g.quat)
            np.testing.assert_allclose(R.reshape(3, 3)[:2, 0], n, atol=1e-12)
            assert g.group == 2 and g.contype == 0 and g.conaffinity == 0


def test_the_circle_markers_close_into_a_polygon():
    """64 tangent segments of half-length R tan(pi / 64): consecutive ones meet, neither gap nor overlap."""
    m = build_quadrotor(UAVConfig(), task=TaskConfig(radius=0.6)).model
    seg = [i for i in range(m.ngeom) if m.geom(i).name.startswith("reference_circle")]
    np.testing.assert_allclose(m.geom_size[seg, 1], 0.6 * math.tan(math.pi / 64), rtol=1e-9)
