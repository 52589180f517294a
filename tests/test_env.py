"""The dm_control environment (issue 5): dm_env contract, full episodes, pairing with the rollout, errors."""

import math
import os

import numpy as np
import pytest
from absl.testing import absltest
from dm_control.rl import control
from dm_env import test_utils

from drsil_mj import env as drsil_env
from drsil_mj import seeding
from drsil_mj.config import ConfigError
from drsil_mj.control.l1_drac import L1Config
from drsil_mj.initial_conditions import EVAL_LAW, sample_initial_conditions
from drsil_mj.model import UAVModel
from drsil_mj.plant.mujoco import MujocoConfig
from drsil_mj.plant.uncertainty import UncertaintyConfig
from drsil_mj.planner.base import as_planner
from drsil_mj.rollout import RolloutConfig, rollout
from drsil_mj.task import TaskConfig


class EnvironmentContractTest(test_utils.EnvironmentTestMixin, absltest.TestCase):
    """dm_env's own conformance tests: specs, FIRST/MID/LAST, reward/discount, reset semantics.

    Episodes of 1 s (10 steps) so that the 25 random actions cross episode ends.
    """

    def make_object_under_test(self):
        return drsil_env.load(uncertainty=UncertaintyConfig(), seed=4, time_limit=1.0)

    def make_action_sequence(self):
        rng = np.random.default_rng(0)
        for _ in range(25):
            yield rng.normal(scale=0.02, size=4)


def test_full_episode_with_random_actions_follows_the_dm_env_spec():
    env = drsil_env.load(uncertainty=UncertaintyConfig(), seed=1)
    assert isinstance(env, control.Environment)
    assert env.control_timestep() == pytest.approx(0.1)
    obs_spec, act_spec = env.observation_spec(), env.action_spec()
    assert list(obs_spec) == ["state", "reference"] and act_spec.shape == (4,)
    rng = np.random.default_rng(7)
    ts = env.reset()
    assert ts.first() and ts.reward is None and ts.discount is None
    steps = [ts]
    while not ts.last():
        ts = env.step(rng.normal(scale=0.02, size=4))
        steps.append(ts)
    assert len(steps) == 151  # FIRST + 150 planner steps of 0.1 s = the 15 s horizon
    assert env.physics.time() == pytest.approx(15.0)
    assert all(s.mid() for s in steps[1:-1]) and steps[-1].last()
    assert all(s.discount == 1.0 for s in steps[1:])  # truncation at the horizon keeps discount 1
    for s in steps:
        for key, spec in obs_spec.items():
            spec.validate(s.observation[key])
            assert np.isfinite(s.observation[key]).all()
    rewards = np.array([s.reward for s in steps[1:]])
    assert np.isfinite(rewards).all() and (rewards <= 0).all()
    for s in steps[1:]:
        env.reward_spec().validate(s.reward)
        env.discount_spec().validate(s.discount)
    # The reference accumulates the actions, and the body follows it: position and yaw within 0.3 of the
    # reference at every planner step (measured: at most 0.15, in z, where random reference steps outrun the lag).
    lag = np.array([np.abs(s.observation["state"][[0, 1, 2, 8]] - s.observation["reference"]) for s in steps[1:]])
    assert lag.max() < 0.3, lag.max(0)
    # After LAST, step() starts the next episode (another initial condition).
    nxt = env.step(np.zeros(4))
    assert nxt.first()
    assert not np.allclose(nxt.observation["state"], steps[0].observation["state"])


def _episode_states(env, act):
    """The states of one episode (a reset, then the planner ``act`` until the last step), (steps + 1, 12)."""
    ts = env.reset()
    states = [ts.observation["state"]]
    while not ts.last():
        s = np.concatenate([ts.observation["state"], ts.observation["reference"]])
        ts = env.step(act(s[None])[0])
        states.append(ts.observation["state"])
    return np.array(states)


def test_episode_e_is_rollout_e_of_an_evaluation_with_the_same_seed(expert):
    """Same initial condition and epistemic realization; without noise, the same trajectory as rollout()."""
    unc = UncertaintyConfig(aleatoric=False)
    env = drsil_env.load(uncertainty=unc, seed=2, time_limit=2.0)
    model = UAVModel()
    x0, d0 = sample_initial_conditions(EVAL_LAW, env.task.task, 3, 2, "evaluate")
    tr = rollout(model, expert, x0, d0, plant="mujoco", uncertainty=unc, seed=2)
    act = as_planner(expert).act
    for e in range(3):
        states = _episode_states(env, act)
        np.testing.assert_allclose(states[0], tr.s[e, 0, :12], rtol=0, atol=1e-15)
        np.testing.assert_allclose(states[:-1], tr.s[e, :20, :12], rtol=0, atol=1e-9)


def test_with_l1_drac_episode_e_is_still_rollout_e(expert):
    """L1-DRAC starts from the episode's x0 as in rollout(): without noise, the same trajectory."""
    unc = UncertaintyConfig(aleatoric=False)
    env = drsil_env.load(uncertainty=unc, l1=L1Config(), seed=2, time_limit=1.0)
    x0, d0 = sample_initial_conditions(EVAL_LAW, env.task.task, 1, 2, "evaluate")
    tr = rollout(UAVModel(), expert, x0, d0, plant="mujoco", uncertainty=unc, l1=L1Config(), seed=2)
    act = as_planner(expert).act
    np.testing.assert_allclose(_episode_states(env, act)[:-1], tr.s[0, :10, :12], rtol=0, atol=1e-9)


class _Integral:
    """A user's controller: integral action on the position error against the reference (x, y, z)."""

    def __init__(self, model, n, plant):
        self.n, self.k = n, 0.02

    def reset(self, x0, mask=None):
        self.u = np.zeros((self.n, 4))

    def input(self):
        return self.u

    def update(self, x_next, U_star):
        self.u[:, :3] -= self.k * (x_next[:, :3] - U_star[:, :3])
        return None


def test_with_your_augmentation_episode_e_is_still_rollout_e(expert):
    """augmentation= in the environment is the closed loop's: without noise, episode 0 is rollout 0 of
    rollout(..., augmentation=) on the rigid body; both l1= and augmentation= are refused."""
    unc = UncertaintyConfig(aleatoric=False)
    env = drsil_env.load(uncertainty=unc, augmentation=_Integral, seed=2, time_limit=1.0)
    x0, d0 = sample_initial_conditions(EVAL_LAW, env.task.task, 1, 2, "evaluate")
    tr = rollout(UAVModel(), expert, x0, d0, plant="mujoco", uncertainty=unc, augmentation=_Integral, seed=2)
    plain = rollout(UAVModel(), expert, x0, d0, plant="mujoco", uncertainty=unc, seed=2)
    act = as_planner(expert).act
    np.testing.assert_allclose(_episode_states(env, act)[:-1], tr.s[0, :10, :12], rtol=0, atol=1e-9)
    assert np.abs(tr.s[0, :10, :12] - plain.s[0, :10, :12]).max() > 1e-4  # it acts
    with pytest.raises(ConfigError, match="not both"):
        drsil_env.load(l1=L1Config(), augmentation=_Integral)


def test_each_episode_draws_its_own_brownian_path(monkeypatch):
    seeds = []
    plant_cls = drsil_env.MujocoPlant

    class Recording(plant_cls):
        def __init__(self, *args, **kwargs):
            seeds.append(kwargs["seed"])
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(drsil_env, "MujocoPlant", Recording)
    env = drsil_env.load(uncertainty=UncertaintyConfig(), seed=5, time_limit=0.5)
    for _ in range(3):
        env.reset()
    assert len(seeds) == 3 and len(set(seeds)) == 3, seeds
    # Under purpose "calibrate" too, episode 0's noise is not drawn from the stream of rho's bootstrap (its key
    # was the same, 3_000_000 + 0), nor from the metrics' bootstrap under "evaluate".
    from drsil_mj.seeding import KEYS, generator

    seeds.clear()
    drsil_env.load(seed=5, time_limit=0.5, purpose="calibrate").reset()
    drsil_env.load(seed=5, time_limit=0.5).reset()
    assert seeds[0] != int(generator(5, "calibrate", KEYS["rho_bootstrap"]).integers(0, 2**62))
    assert seeds[1] != int(generator(5, "evaluate", KEYS["metrics_bootstrap"]).integers(0, 2**62))


def test_flat_observation_is_the_planner_state():
    env = drsil_env.load(flat_observation=True, seed=0, time_limit=0.5)
    ts = env.reset()
    (key,) = ts.observation
    assert ts.observation[key].shape == (16,)
    np.testing.assert_array_equal(ts.observation[key][12:], ts.observation[key][[0, 1, 2, 8]])


def test_divergence_terminates_with_discount_zero_and_finite_observations():
    env = drsil_env.load(seed=0)
    ts = env.reset()
    n = 0
    while not ts.last():
        ts = env.step(np.array([3.0, 0.0, 0.0, 0.0]))  # the reference runs away: 3 m per 0.1 s
        n += 1
    assert n < 150 and ts.discount == 0.0
    assert all(np.isfinite(v).all() for v in ts.observation.values())
    assert env.physics.diverged
    assert env.task.get_termination(env.physics) == 0.0  # the task's own answer, whatever wraps it
    # Stepping the physics itself after the divergence changes nothing: it stays at the last finite state.
    t, x = env.physics.time(), env.physics.state.copy()
    env.physics.step()
    assert env.physics.time() == t and np.array_equal(env.physics.state, x)
    assert env.step(np.zeros(4)).first()  # a new episode, not stuck


@pytest.mark.parametrize("task", [None, TaskConfig(center=(0.5, -0.2), altitude=2.0)])
def test_the_reward_is_minus_the_distance_to_the_circle_with_the_altitude_error(task):
    """On the circle but 0.5 m above its altitude the reward is -0.5 (not 0: the altitude error counts), for the
    paper's task and for one whose centre and altitude differ from the defaults."""
    env = drsil_env.load(seed=0, time_limit=0.5, task=task)
    env.reset()
    task = env.task.task
    x = np.zeros((1, 12))
    x[0, 0], x[0, 1], x[0, 2] = task.center[0] + task.radius, task.center[1], task.altitude + 0.5
    env.physics._x = x  # the state the task reads (physics.state), set directly
    assert env.task.get_reward(env.physics) == pytest.approx(-0.5, abs=1e-12)


def test_a_divergence_on_the_last_step_is_a_termination_not_a_truncation():
    """dm_control checks the time limit first: the subclass gives discount 0 when the last step diverged."""
    env = drsil_env.load(seed=0, time_limit=0.2)  # 2 planner steps; the runaway reference diverges at the 2nd
    ts = env.reset()
    ts = env.step(np.array([3.0, 0.0, 0.0, 0.0]))
    assert ts.mid() and not env.physics.diverged
    ts = env.step(np.array([3.0, 0.0, 0.0, 0.0]))
    assert ts.last() and env.physics.diverged and ts.discount == 0.0
    ts = env.reset()
    for _ in range(2):
        ts = env.step(np.zeros(4))
    assert ts.last() and not env.physics.diverged and ts.discount == 1.0  # the horizon: truncation


def test_late_episodes_draw_their_rollout_directly(monkeypatch):
    """Episode e's initial condition and realization are rollout e's, drawn from its own streams only."""
    unc = UncertaintyConfig()
    x_all, d_all = sample_initial_conditions(EVAL_LAW, TaskConfig(), 1001, 3, "evaluate")
    x_one, d_one = sample_initial_conditions(EVAL_LAW, TaskConfig(), 1, 3, "evaluate", start=1000)
    np.testing.assert_array_equal(x_one, x_all[1000:])
    np.testing.assert_array_equal(d_one, d_all[1000:])
    full, one = unc.sample(3, 1001, "evaluate").H_mu, unc.sample(3, 1, "evaluate", start=1000).H_mu
    for field in ("amplitude", "frequency", "phase"):
        np.testing.assert_array_equal(getattr(one, field), getattr(full, field)[1000:])
    env = drsil_env.load(uncertainty=unc, seed=3, time_limit=0.5)
    env.task.episode = 999  # the next reset starts episode 1000
    drawn = []

    def counting(seed, n, *args, **kwargs):
        drawn.append(n)
        return seeding.rollout_uniforms(seed, n, *args, **kwargs)

    monkeypatch.setattr("drsil_mj.initial_conditions.rollout_uniforms", counting)
    monkeypatch.setattr("drsil_mj.plant.uncertainty.rollout_uniforms", counting)
    ts = env.reset()
    assert drawn == [1, 1]  # one rollout's draws per stream: a reset costs the same at every episode
    np.testing.assert_allclose(ts.observation["state"], x_all[1000], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(env.physics.plant.uncertainty.H_mu.amplitude, full.amplitude[1000:])
    with pytest.raises(ConfigError, match="start .* must be a non-negative integer"):
        sample_initial_conditions(EVAL_LAW, TaskConfig(), 1, 3, "evaluate", start=-1)


def test_the_physics_cannot_be_snapshotted_and_steps_one_control_step_by_default():
    env = drsil_env.load(seed=0, time_limit=1.0)
    env.reset()
    saved = env.physics.get_state()  # MjData's state only: restoring it would not restore the loop
    with pytest.raises(NotImplementedError, match="replay the actions"):
        env.physics.set_state(saved)
    with pytest.raises(NotImplementedError, match="replay the actions"):
        env.physics.set_state(saved, sig=0)
    with pytest.raises(NotImplementedError, match="not in MjData"):
        env.physics.copy()
    import copy
    import pickle

    for snapshot in (copy.copy, copy.deepcopy, pickle.dumps):  # dm_control's __getstate__ keeps MjData alone
        with pytest.raises(NotImplementedError, match="not in MjData"):
            snapshot(env.physics)
    env.physics.step()
    assert env.physics.time() == pytest.approx(UAVModel().dt)
    for bad in (3, 0, -5, 5.0):
        with pytest.raises(ValueError, match="must be a positive integer multiple of the 5 physics steps"):
            env.physics.step(bad)


def test_every_physics_step_is_checked_for_divergence_as_in_rollout():
    """A state out of bounds at a physics step inside a control step (here the 3rd of 5, then back in
    bounds) ends the episode, as rollout() flags it: not only the control step's last state is checked."""
    env = drsil_env.load(seed=0)
    env.reset()
    plant = env.physics.plant
    step, calls = plant.step, []

    def excursion(U, out=None):
        states = step(U, out)
        calls.append(len(calls))
        if len(calls) == 3:
            states = states.copy()
            states[2, 0, 0] = 2 * RolloutConfig().position_bound
        return states

    plant.step = excursion
    ts = env.step(np.zeros(4))
    assert ts.last() and ts.discount == 0.0 and env.physics.diverged
    assert len(calls) == 3  # it stopped at the control step of the excursion


def test_bad_actions_and_configs_are_rejected_clearly():
    env = drsil_env.load(seed=0, time_limit=1.0)
    env.reset()
    with pytest.raises(ValueError, match=r"action must be Delta d of shape \(4,\).*got shape \(3,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match=r"action must be Delta d of shape \(4,\).*got shape \(1, 4\)"):
        env.step(np.zeros((1, 4)))
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(np.array([0.0, math.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(np.array([0.0, 0.0, math.inf, 0.0]))
    with pytest.raises(ValueError, match="action must be real numbers"):
        env.step(np.array(["a", "b", "c", "d"]))
    assert env.step(np.zeros(4)).mid()  # the bad calls changed nothing
    with pytest.raises(ConfigError, match="must be a positive integer multiple of MujocoConfig.timestep"):
        drsil_env.load(mujoco_config=MujocoConfig(timestep=0.003))
    with pytest.raises(ConfigError, match="time_limit = 1.05 must be a positive integer multiple"):
        drsil_env.load(time_limit=1.05)
    with pytest.raises(ConfigError, match="uncertainty must be an UncertaintyConfig"):
        drsil_env.load(uncertainty="yes")
    with pytest.raises(ConfigError, match="seed must be a non-negative integer"):
        drsil_env.load(seed=-1)
    with pytest.raises(ConfigError, match="law must be an InitialConditionConfig, got str"):
        drsil_env.load(law="uniform")
    with pytest.raises(ConfigError, match="task must be a TaskConfig, got str"):
        drsil_env.load(task="circle")
    with pytest.raises(ConfigError, match="flat_observation must be True or False, got 'no'"):
        drsil_env.load(flat_observation="no")


def test_l1_option_runs_in_the_environment():
    env = drsil_env.load(uncertainty=UncertaintyConfig(), l1=L1Config(), seed=0, time_limit=1.0)
    ts = env.reset()
    while not ts.last():
        ts = env.step(np.zeros(4))
    assert ts.discount == 1.0 and np.isfinite(ts.observation["state"]).all()
    assert np.abs(env.physics.l1.input()).max() > 0  # the adaptation is running
    with pytest.raises(ConfigError, match="l1 must be an L1Config"):
        drsil_env.load(l1={"omega": 5})


@pytest.mark.parametrize("camera", ["top_down", "chase"])
def test_renders_through_physics_render(camera):
    from drsil_mj.presentation.video import GLBackendError, select_gl_backend

    try:  # only a missing GL backend skips (and not where CI requires one); any rendering error fails
        select_gl_backend(announce=None)
    except GLBackendError as e:
        if os.environ.get("DRSIL_MJ_REQUIRE_GL"):
            pytest.fail(f"DRSIL_MJ_REQUIRE_GL is set but there is no offscreen GL backend: {e}")
        pytest.skip(f"no offscreen GL backend: {e}")
    env = drsil_env.load(seed=0, time_limit=0.5)
    env.reset()
    env.step(np.zeros(4))
    frame = env.physics.render(48, 64, camera_id=camera)
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # not blank


def test_the_rendered_kinematics_are_those_of_the_current_state():
    """After a reset and after each step, MjData's body and camera poses (the chase camera tracks the body) are
    those of the current qpos, as mj_forward computes them: mj_step leaves them one physics step behind."""
    import mujoco

    env = drsil_env.load(seed=0, time_limit=0.5)
    m, d = env.physics.model.ptr, env.physics.data.ptr
    fresh = mujoco.MjData(m)
    env.reset()
    for k in range(3):
        if k:
            env.step(np.array([0.05, 0.0, 0.02, 0.0]))
        fresh.qpos[:], fresh.qvel[:] = d.qpos, d.qvel
        mujoco.mj_forward(m, fresh)
        for field in ("xpos", "xmat", "cam_xpos", "cam_xmat"):
            np.testing.assert_allclose(getattr(d, field), getattr(fresh, field), rtol=0, atol=1e-12, err_msg=field)


def test_a_new_episode_drops_the_last_ones_loop():
    """Each episode builds its own loop: the last episode's disturbance worker thread is stopped (not one more
    thread per reset), and a Physics reused for an episode without L1-DRAC drops the last one's L1-DRAC."""
    import threading

    from drsil_mj.plant.uncertainty import Uncertainty

    def workers():
        return sum(t.name == "mujoco-disturbance" and t.is_alive() for t in threading.enumerate())

    before = workers()
    env = drsil_env.load(uncertainty=UncertaintyConfig(), l1=L1Config(), seed=0, time_limit=0.5,
                         mujoco_config=MujocoConfig(background=True))
    for _ in range(3):
        env.reset()
        env.step(np.zeros(4))
        assert workers() == before + 1
    assert env.physics.l1 is not None
    env.physics.start_episode(env.physics.state, env.physics.reference, Uncertainty(aleatoric=False), None, 0,
                              "evaluate")
    assert env.physics.l1 is None and workers() == before
    env.physics.plant.close()


def test_the_readmes_snippet_runs_as_written(tmp_path):
    """The README's environment example, verbatim, in a fresh interpreter (it sets MUJOCO_GL itself): a whole
    episode under the paper's uncertainty, and a frame."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    from drsil_mj.presentation.video import GLBackendError, select_gl_backend

    try:
        select_gl_backend(announce=None)
    except GLBackendError as e:
        if os.environ.get("DRSIL_MJ_REQUIRE_GL"):
            pytest.fail(f"DRSIL_MJ_REQUIRE_GL is set but there is no offscreen GL backend: {e}")
        pytest.skip(f"no offscreen GL backend: {e}")
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    (snippet,) = [b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "drsil_mj.env" in b]
    check = ("\nassert ts.last() and frame.shape == (240, 320, 3) and frame.std() > 5"
             "\nprint('episode', env.physics.time())\n")
    r = subprocess.run([sys.executable, "-c", snippet + check], capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "GLFW" not in r.stderr and r.stdout.startswith("episode")
