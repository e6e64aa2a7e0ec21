"""The NMPC expert in closed loop (short horizons: CI runs this on 2 CPU cores)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from centroidal import ilqr
from centroidal import mpc as MPC

N_REPLANS = 6  # 0.3 s


@pytest.fixture(scope="module")
def trot(env):
    expert = MPC.Expert(env, "trot")
    rng = np.random.default_rng(0)
    q = np.stack([env.q0] * 2).astype(np.float32)
    q[:, 7:] += rng.uniform(-0.05, 0.05, size=(2, 12)).astype(np.float32)
    states = jax.vmap(lambda k, q: env.reset(k, q=q))(jax.random.split(jax.random.PRNGKey(0), 2),
                                                     jnp.asarray(q))
    cmd = jnp.array([[0.3, 0.0, 0.0], [0.2, 0.0, 0.1]])

    def run(s, c):  # the first replan of the rollout is the cold solve
        return expert.rollout(s, expert.blank(s, c), c, N_REPLANS, 10)

    roll = jax.jit(jax.vmap(run))
    out = roll(states, cmd)
    return dict(env=env, expert=expert, states=states, cmd=cmd, run=run, roll=roll, out=out)


def test_short_closed_loop_trot_runs_and_moves_forward(trot):
    state, mpc, traj = trot["out"]
    assert traj.q.shape == (2, N_REPLANS * 5, 19) and traj.plan_f.shape == (2, N_REPLANS, 4, 3)
    assert not np.asarray(traj.failed).any()
    assert np.isfinite(np.asarray(traj.q)).all()
    z = np.asarray(traj.q[:, :, 2])
    assert (z > 0.18).all() and (z < 0.3).all()
    assert (np.asarray(state.data.qpos[:, 0]) > 0.02).all()  # it walked forward
    assert np.abs(np.asarray(traj.tau)).max() <= trot["env"].torque_limit + 1e-6
    assert np.asarray(traj.admm_converged).all()
    assert (np.asarray(traj.ilqr_iters) <= trot["expert"].config.ilqr.max_iters).all()
    # the planned forces of the trot: stance feet carry the weight, swing feet none
    f, c = np.asarray(traj.plan_f), np.asarray(traj.plan_contact)
    assert np.all(f[c == 0] == 0)
    np.testing.assert_allclose(f[..., 2].sum(-1).mean(), trot["env"].mass * 9.81, rtol=0.2)


def test_batched_equals_looped_cold_start_equals_init_and_no_recompile(trot):
    expert = trot["expert"]
    one = jax.tree.map(lambda a: a[1], trot["states"])
    cmd = trot["cmd"][1]
    _, _, traj = jax.jit(trot["run"])(one, cmd)
    np.testing.assert_allclose(traj.q, trot["out"][2].q[1], atol=2e-3)
    # the blank state's first replan is the same cold solve as init
    mpc = jax.jit(expert.init)(one, cmd)
    np.testing.assert_allclose(traj.plan_f[0], mpc.plan.f[0], atol=1e-3)
    # the same iterations, plus the periodic start's trial iteration (admm.solve_from),
    # which a rollout's replans spend even when no period-old solution exists yet
    np.testing.assert_allclose(traj.admm_iters[0], mpc.admm_iters + (expert.period_knots > 0))
    # a second call with other values reuses the compiled rollout
    trot["roll"](trot["states"], trot["cmd"] * 0.5)
    assert trot["roll"]._cache_size() == 1


@pytest.fixture(scope="module")
def kinematic_solve(trot):
    """Jitted centroidal + kinematic solve at (t, q, v), iLQR from zero accelerations
    (rest=False) or from Expert's cold start (rest=True); one compile for both."""
    expert, cmd = trot["expert"], trot["cmd"][0]

    @jax.jit
    def solve(t, q, v, rest):
        from centroidal import admm

        plan, problem = expert._problem(t, q, v, cmd)
        sol = admm.replan(problem, expert.ccfg)
        u0 = jnp.where(rest, expert._rest_controls(plan, v), 0.0)
        ks, _ = expert._kinematic(plan, problem, sol, q, v, u0)
        return ks

    return solve


def test_kinematic_ilqr_cost_never_increases(trot, kinematic_solve):
    one = jax.tree.map(lambda a: a[0], trot["states"])
    ks = kinematic_solve(one.t, one.data.qpos, one.data.qvel, False)
    costs = np.asarray(ks.costs)[: int(ks.iters) + 1]
    assert np.isfinite(costs).all() and len(costs) >= 2
    assert np.all(np.diff(costs) <= 1e-6 * costs[0])
    assert costs[-1] < 0.5 * costs[0]


# The nominal trot (0.5 m/s) at t = 0.65 s, 0.15 s into a half period: FL and HR at
# mid-swing with joint velocities up to 7.7 rad/s.
MID_SWING_Q = [0.2379, -0.0016, 0.2074, 0.9907, 0.1335, -0.0174, -0.0213, -0.3155, 0.7826,
               -1.6407, -0.274, 1.2146, -2.1106, -0.377, -0.7169, 1.7483, -0.242, -1.235, 2.0523]
MID_SWING_V = [0.3654, 0.0542, 0.0393, -0.5433, -0.1144, 0.1538, 0.0821, 1.7243, -0.1881,
               -3.0122, -7.7176, -5.6327, 0.0123, -6.6678, 0.9366, 0.3047, 2.2336, 0.1086]


def test_cold_start_mid_swing_stays_near_the_measured_configuration(kinematic_solve):
    """Expert's cold start (every joint stopped in the first interval) converges to a
    plan near the measured joints. From zero accelerations the linearisation point
    carried the swing velocities over the horizon and iLQR settled in another local
    minimum (joints 2.3 rad off, cost 1.6x); every cold start there fell."""
    q, v = jnp.asarray(MID_SWING_Q), jnp.asarray(MID_SWING_V)
    q = q.at[3:7].set(q[3:7] / jnp.linalg.norm(q[3:7]))
    cold = kinematic_solve(jnp.float32(0.65), q, v, True)
    zero = kinematic_solve(jnp.float32(0.65), q, v, False)
    assert bool(cold.converged)
    assert np.abs(np.asarray(cold.x[:, 7:19]) - np.asarray(q[7:])).max() < 1.0
    assert float(cold.cost) <= float(zero.cost) * (1 + 1e-4)


def test_bad_inputs_raise_clear_errors(env):
    with pytest.raises(ValueError, match="unknown gait"):
        MPC.Expert(env, "hop")
    with pytest.raises(ValueError, match="delay_ms"):
        MPC.Expert(env, MPC.ExpertConfig(delay_ms=50))
    with pytest.raises(ValueError, match="max_iters"):
        MPC.Expert(env, MPC.ExpertConfig(ilqr=ilqr.ILQRConfig(max_iters=0)))
    with pytest.raises(ValueError, match="push_off"):
        MPC.Expert(env, MPC.ExpertConfig(push_off="none"))


def test_knee_limit_penalises_knees_near_straight_or_flipped(env):
    """The jump's kinematic cost term: zero while every knee bends by >= the margin on
    its own side (front negative, hind positive), growing linearly past it."""
    from centroidal import wholebody as W

    q = jnp.asarray(env.q0, jnp.float32)  # knees -1.35 / +1.35 rad
    np.testing.assert_array_equal(W.knee_violation(q, 0.3), 0.0)
    q2 = q.at[W.KNEES].set(jnp.array([-0.1, 0.5, 0.2, -0.4]))
    np.testing.assert_allclose(W.knee_violation(q2, 0.3), [0.2, 0.8, 0.1, 0.7], atol=1e-6)
    assert W.default_weights("jump").knee_limit > 0 and W.default_weights("trot").knee_limit == 0


def test_periodic_start_defaults_to_the_gaits_setting(env):
    """On for the trot only (it cost the jump expert robustness); an explicit value wins;
    the dataset manifest records it (Expert.parameters)."""
    on = {g: MPC.Expert(env, g).periodic_start for g in ("trot", "jump", "bound", "walk")}
    assert on == {"trot": True, "jump": False, "bound": False, "walk": False}
    jump = MPC.Expert(env, MPC.ExpertConfig(gait="jump", periodic_start=True))
    assert jump.periodic_start and jump.period_knots > 0
    trot = MPC.Expert(env, MPC.ExpertConfig(gait="trot", periodic_start=False))
    assert trot.period_knots == 0 and trot.parameters()["periodic_start"] is False
    assert MPC.Expert(env, "jump").period_knots == 0
