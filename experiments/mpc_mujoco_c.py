"""The NMPC expert against plain MuJoCo (C, not MJX): does the same controller work?

    python -m experiments.mpc_mujoco_c --runs trot:0.5 bound:0.3 --seconds 10

The planner (contact plan, ADMM, iLQR) and the controller of eq. 3 are the JAX ones,
jitted for one robot; the physics is mujoco.mj_step on the same MjModel (same XML,
1 ms step, same solver options). Every 50 ms the expert replans from the C state;
every 1 ms it computes the torque from the plan and the C state. Failure is checked
as SoloEnv.failure does (height, tilt, non-foot contact). Rows {gait, velocity,
simulator, survived, first_failure_s, velocity_error, height_error} go to
experiments/results/mpc_mujoco_c.json, beside the MJX run of the same episode.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="*", default=["trot:0.5", "bound:0.3"])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--no-write", action="store_true")
    return p.parse_args()


def c_failed(env, d) -> bool:
    import numpy as np

    f = env.config.failure
    z = d.qpos[2]
    w, x, y, _ = d.qpos[3:7]
    up = 1 - 2 * (x * x + y * y)
    body = set(env.ids.body_contact_geoms)
    touch = any((c.geom1 in body or c.geom2 in body) and c.dist < 0
                for c in d.contact[: d.ncon])
    return bool(z < f.min_height or z > f.max_height or up < np.cos(np.deg2rad(f.max_tilt_deg))
                or touch or not np.isfinite(d.qpos).all())


def run_c(env, expert, vel: float, seconds: float) -> dict:
    """One episode in MuJoCo C from q0; returns summary numbers."""
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    from mjx_solo.env import quat_yaw

    cmd = jnp.array([vel, 0.0, 0.0], jnp.float32)
    state0 = env.reset(jax.random.PRNGKey(0), q=jnp.asarray(env.q0, jnp.float32))

    def as_state(q, v, t):  # an EnvState holding the C state (the expert reads q, v, t)
        return state0.replace(data=state0.data.replace(qpos=q, qvel=v), t=t)

    replan = jax.jit(lambda m, q, v, t: expert.replan(m, as_state(q, v, t), cmd)[0])
    torque = jax.jit(lambda plan, q, v, t: expert.torque(plan, as_state(q, v, t)))
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env.q0
    mujoco.mj_forward(m, d)
    mpc = expert.blank(state0, cmd)
    n_rep, steps = int(round(seconds / 0.05)), expert.steps_per_replan
    log_t, log_v, log_z, failed_at = [], [], [], None
    for r in range(n_rep):
        t = np.float32(r * 0.05)
        mpc = replan(mpc, d.qpos.astype(np.float32), d.qvel.astype(np.float32), t)
        for i in range(steps):
            tk = np.float32((r * steps + i) * env.dt)
            d.ctrl[:] = np.asarray(torque(mpc.plan, d.qpos.astype(np.float32),
                                          d.qvel.astype(np.float32), tk))
            mujoco.mj_step(m, d)
            if c_failed(env, d):
                failed_at = float(d.time)
                break
        yaw = float(quat_yaw(d.qpos[3:7]))
        log_t.append(d.time)
        log_v.append(np.cos(yaw) * d.qvel[0] + np.sin(yaw) * d.qvel[1])
        log_z.append(d.qpos[2])
        if failed_at is not None:
            break
    t, v, z = map(np.asarray, (log_t, log_v, log_z))
    late = t >= seconds / 2 - 1e-9
    return dict(survived=failed_at is None, first_failure_s=failed_at,
                v_forward=float(v[late].mean()) if late.any() else None,
                height=float(z[late].mean()) if late.any() else None)


def _fmt(x) -> str:
    return "     -" if x is None else f"{x:6.3f}"


def main() -> None:
    args = parse()
    from centroidal import mpc as MPC
    from centroidal.ocp import robot_inertia
    from experiments.results_io import device_name, write_results
    from mjx_solo.env import SoloEnv

    env, dev = SoloEnv(), device_name()
    com_off = -float(robot_inertia().com_offset[2])
    rows = []
    print(f"{'gait':>6} {'v cmd':>5} {'survived':>8} {'fail s':>7} {'v err':>6} {'h err':>6} "
          f"{'wall s':>7}")
    for run in args.runs:
        name, vel = run.split(":")
        vel = float(vel)
        expert = MPC.Expert(env, name)
        t0 = time.perf_counter()
        out = run_c(env, expert, vel, args.seconds)
        wall = time.perf_counter() - t0
        h_nom = expert.gait.nominal_height + com_off
        v_err = None if out["v_forward"] is None else abs(out["v_forward"] - vel)
        h_err = None if out["height"] is None else out["height"] - h_nom
        rows.append(dict(device=dev, gait=name, velocity=vel, simulator="mujoco C",
                         seconds=args.seconds, survived=out["survived"],
                         first_failure_s=out["first_failure_s"],
                         velocity_error=v_err, height_error=h_err, wall_s=round(wall, 1)))
        print(f"{name:>6} {vel:>5.2f} {str(out['survived']):>8} "
              f"{out['first_failure_s'] or 0:>7.2f} {_fmt(v_err)} {_fmt(h_err)} {wall:>7.1f}",
              flush=True)
    if not args.no_write:
        print("wrote", write_results("mpc_mujoco_c", rows))


if __name__ == "__main__":
    main()
