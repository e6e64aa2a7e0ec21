"""The MJX environment: agreement with MuJoCo C, standing, pushes, batching, errors."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from centroidal.kinematics import quat_mul
from mjx_solo.env import N_STATE, pd_torque, quat_to_mat, quat_without_yaw, quat_yaw

KP, KD = 5.0, 0.2
N = 500


def _targets(env, t, xp=jnp):
    """A joint target that moves (2 Hz, 0.1 rad) so the comparison is not static."""
    return xp.asarray(env.q0[7:]) + 0.1 * xp.sin(4 * xp.pi * t)


def _pd(env, q, v, t, xp=jnp):
    return xp.clip(KP * (_targets(env, t, xp) - q[7:]) - KD * v[6:], -2.7, 2.7)


@pytest.fixture(scope="module")
def rollout(env):
    """One compiled 500-step PD rollout, reused by every test of this module."""

    def body(s, _):
        s = env.step(s, _pd(env, s.data.qpos, s.data.qvel, s.t))
        return s, (s.data.qpos, s.data.qvel, s.data.sensordata, env.failure(s))

    return jax.jit(lambda s: jax.lax.scan(body, s, None, length=N))


def _start(env):
    q = env.q0.copy()
    q[2] += 0.01  # dropped from 1 cm: the comparison includes impacts
    q[7:] += 0.05 * np.sin(np.arange(12))
    return q


@pytest.fixture(scope="module")
def mujoco_c_reference(env):
    """(qpos, qvel, sensordata) per step of the same PD run in MuJoCo C (float64)."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = _start(env)
    mujoco.mj_forward(m, d)
    out = []
    for _ in range(N):
        d.ctrl[:] = _pd(env, d.qpos, d.qvel, d.time, np)
        mujoco.mj_step(m, d)
        out.append((d.qpos.copy(), d.qvel.copy(), d.sensordata.copy()))
    return tuple(np.array(x) for x in zip(*out))


def test_mjx_float64_equals_mujoco_c(env, mujoco_c_reference):
    """In float64, MJX reproduces MuJoCo C step for step (measured: 1e-14)."""
    from mujoco import mjx

    ref_q, ref_v, ref_s = mujoco_c_reference
    with jax.enable_x64(True):
        mx = mjx.put_model(env.mj_model)
        d0 = mjx.make_data(env.mj_model).replace(qpos=jnp.asarray(_start(env)))

        def body(d, _):
            d = mjx.step(mx, d.replace(ctrl=_pd(env, d.qpos, d.qvel, d.time)))
            return d, (d.qpos, d.qvel, d.sensordata)

        # the forward pass inside the jit: eagerly it dispatches op by op (slow)
        _, (q, v, s) = jax.jit(lambda d: jax.lax.scan(body, mjx.forward(mx, d), None,
                                                      length=N))(d0)
        assert q.dtype == jnp.float64
    np.testing.assert_allclose(q, ref_q, atol=1e-9)
    np.testing.assert_allclose(v, ref_v, atol=1e-7)
    np.testing.assert_allclose(s, ref_s, atol=1e-6)


def test_mjx_float32_tracks_mujoco_c(env, rollout, mujoco_c_reference):
    """The environment itself (float32) against MuJoCo C over 500 steps.

    Stated tolerances, about 5-10x what was measured: base position 5e-5 m,
    quaternion 5e-5, joint positions 2e-3 rad; velocities and sensors by the RMS error
    of their 10 ms means relative to the RMS signal: 1%. Step by step, float32
    round-off makes a stance foot's contact chatter with these stiff contacts (5 ms):
    on a 2-core AMD EPYC from step ~300 the FR knee velocity jumps by up to 0.8 rad/s
    for single steps, so the per-step RMS errors are 3.0% (velocities), 1.3%
    (accelerometer) and 1.5% (all sensors), while they stayed under 1% on the CPU this
    test was first written on (presumably: XLA compiles for the host's instruction set). The chatter
    averages out: the 10 ms means are within 0.26%, 0.10% and 0.16% (measured here).
    Exactness is checked in float64 (test_mjx_float64_equals_mujoco_c).
    """
    ref_q, ref_v, ref_s = mujoco_c_reference
    _, (q, v, s, fail) = rollout(env.reset(jax.random.PRNGKey(0), q=_start(env)))
    q, v, s = map(np.asarray, (q, v, s))
    np.testing.assert_allclose(q[:, :3], ref_q[:, :3], atol=5e-5)
    np.testing.assert_allclose(q[:, 3:7], ref_q[:, 3:7], atol=5e-5)
    np.testing.assert_allclose(q[:, 7:], ref_q[:, 7:], atol=2e-3)

    def rel_rms(a, b, window=10):  # of the means over `window` steps (10 ms)
        a, b = (x.reshape(-1, window, x.shape[-1]).mean(1) for x in (a, b))
        return np.sqrt(((a - b) ** 2).mean()) / np.sqrt((b ** 2).mean())

    assert rel_rms(v, ref_v) < 0.01
    acc = env.ids.acc_adr
    assert np.abs(ref_s[:, acc:acc + 3]).max() > 5.0  # the comparison saw real impacts
    assert rel_rms(s[:, acc:acc + 3], ref_s[:, acc:acc + 3]) < 0.01
    assert rel_rms(s, ref_s) < 0.01
    assert not np.asarray(fail).any()


def test_pd_holds_standing_5s(env):
    def body(s, _):
        tau = pd_torque(jnp.asarray(env.q0[7:]), 0.0, s.data.qpos[7:], s.data.qvel[6:], KP, KD)
        s = env.step(s, tau)
        return s, (s.data.qpos[2], env.failure(s))

    s, (z, fail) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=5000))(
        env.reset(jax.random.PRNGKey(1)))
    assert not np.asarray(fail).any()
    assert float(s.t) == pytest.approx(5.0, abs=1e-3)
    assert 0.19 < float(z[-1]) < 0.24  # PD alone sags a few cm (no feedforward)
    assert np.std(np.asarray(z[-1000:])) < 1e-3  # at rest


def test_push_changes_momentum_by_impulse(env):
    """A 1 ms, 600 N lateral push (0.6 N·s) changes the CoM velocity by J / m."""
    def run(s, n):
        def body(s, _):
            tau = pd_torque(jnp.asarray(env.q0[7:]), 0.0, s.data.qpos[7:], s.data.qvel[6:], KP, KD)
            return env.step(s, tau), None
        return jax.lax.scan(body, s, None, length=n)[0]

    @jax.jit
    def com_velocity_change(s):
        s = run(s, 500)  # settle
        before = s.data.qvel
        s = env.with_push(s, jnp.array([0.0, 600.0, 0.0, 0.0, 0.0, 0.0]), s.t, 0.001)
        s = run(s, 1)
        return before, s.data.qvel, s

    from mujoco import mjx
    before, after, s = com_velocity_change(env.reset(jax.random.PRNGKey(2), q=env.q0))
    # Linear momentum of the whole robot is the free joint's rows of M v (the mass
    # matrix barely changes over the 1 ms push).
    mat = np.asarray(mjx.full_m(env.mjx_model, s.data))
    dp = mat[1] @ (np.asarray(after) - np.asarray(before))
    impulse = 600.0 * 0.001
    assert abs(mat[1] @ np.asarray(before)) < 0.02 * impulse  # at rest before the push
    assert dp / env.mass == pytest.approx(impulse / env.mass, rel=0.05)


def test_batched_equals_looped_and_no_recompile(env, rollout):
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    states = [env.reset(k) for k in keys]
    looped = [np.asarray(rollout(s)[1][0][-1]) for s in states]
    traces = []

    def counted(s):
        traces.append(1)
        return rollout(s)[1][0][-1]

    batched_fn = jax.jit(jax.vmap(counted))
    batch = jax.tree.map(lambda *x: jnp.stack(x), *states)
    out = np.asarray(batched_fn(batch))
    np.testing.assert_allclose(out, np.stack(looped), atol=1e-5)
    other = [env.reset(k) for k in jax.random.split(jax.random.PRNGKey(4), 3)]
    batched_fn(jax.tree.map(lambda *x: jnp.stack(x), *other))
    assert len(traces) == 1  # second call with new values: no retrace / recompile


def test_state_vector_at_q0(env):
    s = env.reset(jax.random.PRNGKey(0), q=env.q0)
    x = np.asarray(env.state_vector(s))
    assert x.shape == (N_STATE,)
    assert x[0] == pytest.approx(env.q0[2], abs=1e-6)
    np.testing.assert_allclose(x[1:5], [1, 0, 0, 0], atol=1e-7)
    np.testing.assert_allclose(x[5:11], 0, atol=1e-7)
    np.testing.assert_allclose(x[11:23], env.q0[7:], atol=1e-7)
    feet = x[35:].reshape(4, 2)
    assert (feet[:2, 0] > 0).all() and (feet[2:, 0] < 0).all()  # front / hind
    assert feet[0, 1] > 0 and feet[1, 1] < 0  # left / right
    # Rotating the robot in yaw leaves the heading-frame foot positions unchanged.
    q = env.q0.copy()
    q[3:7] = [np.cos(0.4), 0, 0, np.sin(0.4)]
    x_yaw = np.asarray(env.state_vector(env.reset(jax.random.PRNGKey(0), q=q)))
    np.testing.assert_allclose(x_yaw[35:], x[35:], atol=1e-6)


def test_state_is_invariant_to_yaw_and_keeps_roll_and_pitch(env):
    """The whole state (orientation without yaw, base-frame velocities, heading-frame
    feet) is the same after turning the robot, and its velocities with it, about world z."""
    rng = np.random.default_rng(0)
    roll, pitch = 0.2, -0.15
    q_rp = np.array([np.cos(pitch / 2), 0, np.sin(pitch / 2), 0])  # R_y(pitch) R_x(roll)
    q_r = np.array([np.cos(roll / 2), np.sin(roll / 2), 0, 0])
    quat_rp = np.asarray(quat_mul(jnp.asarray(q_rp), jnp.asarray(q_r)))
    q = env.q0.copy()
    q[7:] += rng.uniform(-0.2, 0.2, 12)
    v = rng.normal(0, 0.5, 18)
    states = []
    for yaw in (0.0, 0.7, -2.5, 3.1):
        q_y = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        qq = q.copy()
        qq[3:7] = np.asarray(quat_mul(jnp.asarray(q_y), jnp.asarray(quat_rp)))
        qq[:2] = [1.3 * yaw, -0.4]  # anywhere on the floor
        vv = v.copy()
        c, s = np.cos(yaw), np.sin(yaw)
        vv[:3] = [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]  # world-frame base velocity
        states.append(np.asarray(env.state_vector(env.reset(jax.random.PRNGKey(0), q=qq, v=vv))))
    for x in states[1:]:
        np.testing.assert_allclose(x, states[0], atol=2e-5)
    np.testing.assert_allclose(states[0][1:5], quat_rp, atol=1e-6)  # roll, pitch kept
    for quat in ([0.0, 0.3, 0.1, -0.95], [-0.9, 0.1, 0.0, 0.42]):
        quat = jnp.asarray(quat) / jnp.linalg.norm(jnp.asarray(quat))
        r = np.asarray(quat_without_yaw(quat))
        assert r[0] >= 0 and abs(float(quat_yaw(jnp.asarray(r)))) < 1e-6
        # the same rotation up to a turn about world z
        tilt = np.asarray(quat_to_mat(quat))[2], np.asarray(quat_to_mat(jnp.asarray(r)))[2]
        np.testing.assert_allclose(*tilt, atol=1e-6)


def test_failure_detection(env):
    fail = jax.jit(env.failure)
    assert not bool(fail(env.reset(jax.random.PRNGKey(0), q=env.q0)))
    tilted = env.q0.copy()
    tilted[3:7] = [np.cos(np.deg2rad(20)), np.sin(np.deg2rad(20)), 0, 0]  # 40 deg roll
    tilted[2] = 0.4
    assert bool(fail(env.reset(jax.random.PRNGKey(0), q=tilted)))
    low = env.q0.copy()
    low[2] = 0.1
    assert bool(fail(env.reset(jax.random.PRNGKey(0), q=low)))
    # Base resting on the floor with legs folded up: body contact.
    belly = env.q0.copy()
    belly[2], belly[7:] = 0.025, np.tile([0.0, 1.6, -3.0], 4) * np.repeat([1, 1, -1, -1], 3)
    s = env.reset(jax.random.PRNGKey(0), q=belly)
    assert bool(jax.jit(env.body_contact)(s)) and bool(fail(s))


def test_bad_inputs(env):
    s = env.reset(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"tau must have shape \(12,\)"):
        env.step(s, jnp.zeros(13))
    bad = env.q0.copy()
    bad[9] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        env.reset(jax.random.PRNGKey(0), q=bad)
    with pytest.raises(ValueError, match=r"v must have shape \(18,\)"):
        env.reset(jax.random.PRNGKey(0), v=jnp.zeros(12))
    # Inside jit a NaN torque cannot raise: the state is flagged as failed instead.
    s_nan = jax.jit(lambda s, t: env.step(s, t))(s, jnp.full(12, jnp.nan))
    assert bool(jax.jit(env.failure)(s_nan))
