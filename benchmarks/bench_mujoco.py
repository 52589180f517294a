"""Closed-loop MuJoCo Monte Carlo vs open-loop mujoco.rollout of the same model (issue 5, performance).

N = 256 rollouts x 15 s (7500 physics steps of 0.002 s each): the full closed loop
(rollout(plant="mujoco"): the expert planner every 0.1 s, L1-DRAC every 0.01 s when
drsil_mj.control.l1_drac is importable, the LQR, clipping and the disturbance wrench
every physics step, the paper's uncertainty, every state recorded) against open-loop
``mujoco.rollout`` of the same compiled model, N and thread count, recording the full
physics state at every step, with two inputs:

* **replay** (the target's baseline): the very controls and ``xfrc_applied`` wrenches
  the closed loop applied, captured in one untimed closed-loop run (the benchmark wraps
  the batch backend's step to copy them; (N, steps, nu + 6 nbody) doubles, 246 MB at the
  defaults). The open loop then simulates the same motion without the loop, and the
  script checks that it ends in the closed loop's final states;
* **hover**: a constant hover thrust, no wrench. The bodies start level and at rest, so
  they never rotate, and a non-rotating step is cheaper: this baseline underrates the
  physics that the closed loop has to do, and is printed for comparison.

All are timed alternately in the same process, best of --repeat after a short warm-up,
and so is the linear plant's closed loop (same N, horizon, uncertainty, planner, L1)
for the per-simulated-second comparison of issue 6.

The closed loop runs in MujocoConfig's default 2 lanes (row groups with their own simulations and
closed loops on their own threads); ``--lanes 1`` measures one batch of all N.

    python benchmarks/bench_mujoco.py [--n 256] [--horizon 15] [--repeat 3] [--nthread 0] [--lanes 2] [--no-l1]
                                      [--out F.json]

Target: closed loop >= 0.5x the replayed open loop's physics steps per second.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from drsil_mj.initial_conditions import EVAL_LAW, sample_initial_conditions
from drsil_mj.io import write_json
from drsil_mj.model import UAVModel
from drsil_mj.planner.expert import ExpertPlanner
from drsil_mj.plant.mujoco import MujocoConfig, lane_count, qpos_qvel_from_state, state_from_qpos_qvel
from drsil_mj.plant.uncertainty import UncertaintyConfig
from drsil_mj.rollout import rollout
from drsil_mj.task import TaskConfig
from drsil_mj.timing import TimingConfig


INPUTS = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED
CHUNK = 500  # physics steps per mujoco.rollout call of the open loop
REPLAY_TOLERANCE = 1e-9  # the replay and the lanes agree with the captured run to rounding (measured 2.2e-16, 1.7e-14)


def capture_inputs(run, n: int, nstep: int, nu: int):
    """(inputs, trajectory): the (n, nstep, nu + 6 nbody) controls and xfrc_applied that ``run()`` (a
    one-lane closed loop) applied, and the trajectory it returned."""
    from drsil_mj.plant import mujoco as plant_mujoco

    backend = plant_mujoco._BatchBackend
    inputs, k, step = None, 0, backend.step

    def recording(self, ids=None):
        nonlocal inputs, k
        if inputs is None:
            inputs = np.empty((n, nstep, nu + self.xfrc[0].size))
        inputs[:, k, :nu] = self.ctrl
        inputs[:, k, nu:] = self.xfrc.reshape(n, -1)
        k += 1
        return step(self, ids)

    backend.step = recording
    try:
        tr = run()
    finally:
        backend.step = step
    if k != nstep:
        raise RuntimeError(f"captured {k} physics steps, expected {nstep}")
    return inputs, tr


def chunked(inputs: np.ndarray) -> list[np.ndarray]:
    """(N, nstep, w) inputs as contiguous (N, CHUNK, w) pieces (made before any timing)."""
    return [np.ascontiguousarray(inputs[:, a:a + CHUNK]) for a in range(0, inputs.shape[1], CHUNK)]


def open_loop(qm, x0: np.ndarray, nstep: int, nthread: int, inputs: list[np.ndarray] | None = None) -> np.ndarray:
    """mujoco.rollout of the same model from the same states, CHUNK steps per call; the final states.

    ``inputs``: the controls and xfrc_applied per step, as :func:`chunked` pieces (None: a constant
    hover thrust).
    """
    m = qm.model
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    d = datas[0]
    qpos, qvel = qpos_qvel_from_state(x0)
    state = np.empty((x0.shape[0], mujoco.mj_stateSize(m, spec)))
    for i in range(x0.shape[0]):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
        mujoco.mj_getState(m, d, state[i], spec)
    ctrl = np.zeros((1, 1, m.nu))
    ctrl[..., 0] = qm.model.body_mass[qm.body_id] * -m.opt.gravity[2]
    bufs: dict[int, np.ndarray] = {}
    with mj_rollout.Rollout(nthread=nthread if nthread > 1 else 0) as r:
        done = 0
        while done < nstep:
            k = min(CHUNK, nstep - done)
            buf = bufs.setdefault(k, np.empty((x0.shape[0], k, state.shape[1])))
            if inputs is None:
                r.rollout(m, datas, state, ctrl, nstep=k, state=buf)
            else:
                r.rollout(m, datas, state, inputs[done // CHUNK], control_spec=INPUTS, nstep=k, state=buf)
            state = np.ascontiguousarray(buf[:, -1])
            done += k
    return state


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--horizon", type=float, default=15.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--nthread", type=int, default=0, help="threads (0: all CPUs), the same for both")
    ap.add_argument("--lanes", type=int, default=MujocoConfig.lanes,
                    help=f"MujocoConfig.lanes of the closed loop (default {MujocoConfig.lanes})")
    ap.add_argument("--no-l1", action="store_true", help="leave L1-DRAC out of the closed loop")
    ap.add_argument("--out", help="also write the figures as JSON (atomically)")
    args = ap.parse_args()
    nthread = args.nthread or os.cpu_count() or 1
    model = UAVModel(timing=TimingConfig(horizon=args.horizon))
    task = TaskConfig()
    expert = ExpertPlanner(task)
    cfg = MujocoConfig(nthread=nthread, lanes=args.lanes)
    qm = cfg.build(model.uav)
    x0, d0 = sample_initial_conditions(EVAL_LAW, task, args.n, 0, "bench")
    unc = UncertaintyConfig()
    l1 = None
    if not args.no_l1:
        try:
            from drsil_mj.control.l1_drac import L1Config

            l1 = L1Config()
        except ImportError:
            print("(drsil_mj.control.l1_drac not importable: L1-DRAC left out of the closed loop)")
    sub = round(model.dt / cfg.timestep)
    nstep = model.timing.control_steps * sub
    physics_steps = args.n * nstep

    def closed(m=model):
        return rollout(m, expert, x0, d0, plant="mujoco", uncertainty=unc, l1=l1, seed=0, purpose="bench",
                       plant_options={"config": cfg})

    def linear():
        return rollout(model, expert, x0, d0, plant="linear", uncertainty=unc, l1=l1, seed=0, purpose="bench")

    # The closed loop's inputs, from one untimed run in one lane (the same inputs up to rounding).
    inputs, tr_one = capture_inputs(lambda: rollout(model, expert, x0, d0, plant="mujoco", uncertainty=unc, l1=l1,
                                                    seed=0, purpose="bench",
                                                    plant_options={"config": cfg.replace(lanes=1)}),
                                    args.n, nstep, qm.model.nu)
    inputs = chunked(inputs)
    final = open_loop(qm, x0, nstep, nthread, inputs)
    d = mujoco.MjData(qm.model)
    x_end = np.empty((args.n, 12))
    for i in range(args.n):
        mujoco.mj_setState(qm.model, d, final[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
        x_end[i] = state_from_qpos_qvel(d.qpos, d.qvel, psi_ref=tr_one.x[i, -1:, 8])[0]
    replay_error = float(np.abs(x_end - tr_one.x[:, -1]).max())
    if not (replay_error <= REPLAY_TOLERANCE and np.isfinite(tr_one.x).all() and not tr_one.diverged.any()):
        raise SystemExit(f"the open-loop replay ends {replay_error:.3g} from the closed loop's final states (tolerance "
                         f"{REPLAY_TOLERANCE:g}; {int(tr_one.diverged.sum())} diverged): the captured inputs are not "
                         "the ones applied, so the two would not simulate the same motion")
    x_one_end = tr_one.x[:, -1].copy()
    del tr_one
    # Warm-up: short runs (imports, thread pools, first touches of memory).
    short = UAVModel(timing=TimingConfig(horizon=model.timing.planner_period * 5))
    closed(short)
    open_loop(qm, x0, 50 * sub, nthread)
    linear()
    t_closed, t_replay, t_open, t_lin = [], [], [], []
    info = {}
    for _ in range(args.repeat):
        t = time.perf_counter()
        tr = closed()
        t_closed.append(time.perf_counter() - t)
        info = tr.info
        lanes_error = float(np.abs(tr.x[:, -1] - x_one_end).max())  # the timed run (lanes) is the captured one
        if not lanes_error <= REPLAY_TOLERANCE:
            raise SystemExit(f"the timed closed loop ends {lanes_error:.3g} from the untimed one-lane run")
        del tr
        t = time.perf_counter()
        open_loop(qm, x0, nstep, nthread, inputs)
        t_replay.append(time.perf_counter() - t)
        t = time.perf_counter()
        open_loop(qm, x0, nstep, nthread)
        t_open.append(time.perf_counter() - t)
        t = time.perf_counter()
        linear()
        t_lin.append(time.perf_counter() - t)
    tc, tr_, to, tl = min(t_closed), min(t_replay), min(t_open), min(t_lin)
    sim_seconds = args.n * args.horizon
    res = {
        "n_rollouts": args.n, "horizon_s": args.horizon, "physics_timestep_s": cfg.timestep, "nthread": nthread,
        "lanes": lane_count(cfg, args.n, unc.sample(0, args.n, "bench")),
        "l1_in_loop": l1 is not None, "physics_steps": physics_steps,
        "closed_loop_s": tc, "open_loop_replay_s": tr_, "open_loop_hover_s": to, "linear_closed_loop_s": tl,
        "closed_loop_steps_per_s": physics_steps / tc, "open_loop_replay_steps_per_s": physics_steps / tr_,
        "open_loop_hover_steps_per_s": physics_steps / to,
        "closed_over_open_replay": tr_ / tc, "closed_over_open_hover": to / tc,
        "replay_final_state_error": replay_error,
        "real_time_factor_all_rollouts": sim_seconds / tc, "real_time_factor_per_rollout": args.horizon / tc,
        "mujoco_over_linear_wall_time": tc / tl,
        "clip_fraction": info.get("clip_fraction"), "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "mujoco": mujoco.__version__,
    }
    print(f"N = {args.n} rollouts x {args.horizon:g} s, {sub} physics steps of {cfg.timestep:g} s per control step "
          f"({physics_steps:,} physics steps), {nthread} thread(s), {res['lanes']} lane(s), best of {args.repeat}; "
          f"L1-DRAC {'in' if l1 is not None else 'not in'} the loop; {res['machine']}, mujoco {mujoco.__version__}")
    print(f"{'open loop, mujoco.rollout, replayed inputs':48s} {tr_:7.2f} s  {physics_steps / tr_ / 1e6:6.3f} M steps/s"
          f"  (ends {replay_error:.1e} from the closed loop's final states)")
    print(f"{'open loop, mujoco.rollout, hover thrust':48s} {to:7.2f} s  {physics_steps / to / 1e6:6.3f} M steps/s"
          f"  (never rotates: cheaper steps)")
    print(f"{'closed loop, rollout(plant=mujoco)':48s} {tc:7.2f} s  {physics_steps / tc / 1e6:6.3f} M steps/s  "
          f"{tr_ / tc:5.2f}x of the replayed open loop (target >= 0.5x), {to / tc:.2f}x of hover")
    print(f"real-time factor: {sim_seconds / tc:,.1f} simulated s per wall s over all rollouts "
          f"({args.horizon / tc:.2f} per rollout batch)")
    print(f"{'linear plant, same closed loop':48s} {tl:7.2f} s  -> MuJoCo takes {tc / tl:.1f}x the linear plant's "
          f"wall time per simulated second")
    print(f"actuator clipping (fraction of physics steps): {info.get('clip_fraction')}")
    if args.out:
        write_json(args.out, res)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
