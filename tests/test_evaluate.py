"""Closed-loop evaluation: controllers, success / failure, push search, timing, CLI.

CPU budget: three graphs compile once each, all in the `shared` fixture's evaluate()
of 8 episodes x 0.3 s: the perturbation of the starts, the estimator controller's
rollout (with records; zero PD gains give the zero-torque run in the same graph, and
the history, batched-vs-looped, recompile and push tests reuse it) and the expert's
rollout. Networks are tiny and randomly initialised."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from centroidal.gaits import get_gait
from learning import actions, cli, collect, networks, timing
from learning import controllers as C
from learning import evaluate as E
from learning import perturb as P
from learning import push as PU
from learning.normalize import Normalizer
from mjx_solo import parallel

H = 3  # measurement history of the tiny networks
N_STEPS = 300  # 0.3 s rollouts of the shared graph


def predictor(name, space="pd", seed=0, out_mean=None, zero_out=False):
    net, d_in, d_out = networks.make_network(name, space, H, policy_hidden=(16, 16),
                                             estimator_hidden=(16,))
    v = networks.init_variables(net, d_in, jax.random.PRNGKey(seed))
    if zero_out:  # output = out_norm.mean whatever the input
        v = jax.tree_util.tree_map_with_path(
            lambda p, a: jnp.zeros_like(a) if "out" in jax.tree_util.keystr(p) else a, v)
    out = Normalizer.identity(d_out)
    if out_mean is not None:
        out = Normalizer(jnp.asarray(out_mean, jnp.float32), out.std * 0.01)
    return networks.Predictor(net, v, Normalizer.identity(d_in), out)


def record(s, meas, carry, tau):
    return dict(meas=meas, hist=carry["hist"], tau=tau)


@pytest.fixture(scope="module")
def points(env):
    # the trot's start at t = 0 (q0, all four feet in stance): the nominal's first point
    return dict(t=np.zeros(1, np.float32), q=np.asarray(env.q0, np.float32)[None],
                v=np.zeros((1, 18), np.float32), contact=np.ones((1, 4), np.float32),
                tau=np.zeros((1, 12), np.float32))


@pytest.fixture(scope="module")
def shared(env, points):
    """One evaluate() of 8 episodes x 0.3 s: an estimator controller with records, the
    same controller with zero PD gains (zero torque: the same compiled rollout) and the
    expert. The estimator graph is then reused by the history, batched-vs-looped,
    recompile and push tests."""
    cfg = E.EvalConfig(episodes=8, seconds=0.3, scale=2.0)
    ctrl = C.make_controller(env, "trot", "estimator", "pd", policy=predictor("policy"),
                             estimator=predictor("estimator", seed=1))
    zero = C.with_gains(ctrl, pd=actions.PDGains(0.0, 0.0))
    res = E.evaluate(env, {"est": ctrl, "zero": zero}, cfg, points=points,
                     progress=lambda s: None, record=record)

    def run(c, st):
        return E.run_controller(c, st, 0.3, record=record)

    fn = C.batched_rollout(env, N_STEPS, 10, parallel.batch_mesh(), record)
    return dict(fn=fn, run=run, ctrl=ctrl, starts=res["starts"], res=res,
                out=(res["logs"]["est"], res["records"]["est"]))


def test_mixed_batch_equals_one_rollout_per_controller(shared):
    """Two hold-pose PD controllers (other gains: other motions) as one batch give each
    its own episodes, those of one rollout each (the graphs differ, so float rounding
    does; the robots stand, so it does not grow as in a fall); mixing refuses
    controllers of two gaits, and records."""
    starts = shared["starts"]
    hold = shared["ctrl"].replace(policy=predictor("policy", out_mean=shared["ctrl"].env.q0[7:],
                                                   zero_out=True))
    ctrls = {"soft": C.with_gains(hold, pd=actions.PDGains(2.0, 0.05)), "hold": hold}
    logs = E.run_mixed(ctrls, starts, 0.3)
    for name, c in ctrls.items():
        one = shared["run"](c, starts)[0]
        assert logs[name].q.shape == one.q.shape == (8, 30, 19)
        np.testing.assert_allclose(logs[name].q, one.q, atol=1e-4)
        np.testing.assert_allclose(logs[name].t, one.t, atol=1e-6)
        np.testing.assert_array_equal(logs[name].failed, one.failed)
    assert np.abs(logs["soft"].q - logs["hold"].q).max() > 1e-3  # each its own torques
    bound = C.make_controller(hold.env, "bound", "estimator", "pd", policy=predictor("policy"),
                              estimator=predictor("estimator"))
    with pytest.raises(ValueError, match="one gait"):
        C.mixed([hold, bound])
    with pytest.raises(ValueError, match="mixed"):
        E.evaluate(hold.env, ctrls, E.EvalConfig(episodes=8, seconds=0.3), points={},
                   record=record, mixed=True)


def test_closed_loop_history_equals_measurement_history(shared):
    log, rec = shared["out"]
    assert rec["meas"].shape == (8, N_STEPS, 33) and log.q.shape == (8, N_STEPS // 10, 19)
    np.testing.assert_array_equal(rec["hist"], networks.measurement_history(rec["meas"], H))
    assert np.isfinite(log.q).all()
    np.testing.assert_allclose(log.t[:, -1] - shared["starts"]["t0"], 0.3, atol=1e-5)


def test_batched_equals_looped(shared):
    log, rec = shared["out"]
    ctrl = shared["ctrl"]
    for i in (0, 5):  # episode i alone (8 copies) gives the batched row i
        one = {k: np.repeat(np.asarray(a)[i:i + 1], 8, 0) for k, a in shared["starts"].items()}
        log1, rec1 = shared["run"](ctrl, one)
        np.testing.assert_allclose(log1.q[0], log.q[i], atol=1e-5)
        np.testing.assert_allclose(log1.q[7], log.q[i], atol=1e-5)
    # the unbatched controller on episode 3's recorded measurements gives its torques
    def replay(meas, phase):
        def step(carry, x):
            tau, carry = ctrl.act_core(carry, jnp.zeros(43), x[0], x[1], x[0][6:18], x[0][18:])
            return carry, tau
        return jax.lax.scan(step, ctrl.init(None, 0.0), (meas, phase))[1]

    period = get_gait("trot").period
    t = shared["starts"]["t0"][3] + np.arange(N_STEPS) * 1e-3
    taus = jax.jit(replay)(rec["meas"][3], jnp.asarray(np.mod(t, period) / period, jnp.float32))
    np.testing.assert_allclose(taus, rec["tau"][3], atol=1e-4)


def test_evaluate_again_with_other_values_does_not_recompile(shared, env, points):
    cfg = E.EvalConfig(episodes=8, seconds=0.3, scale=3.0, seed=5)
    fn_e = E.expert_rollout(E.expert_for(env, "trot"), 6, 10, parallel.batch_mesh())
    sizes = (fn_e._cache_size(), shared["fn"]._cache_size())
    other = shared["ctrl"].replace(estimator=predictor("estimator", seed=9))
    res = E.evaluate(env, {"est": other}, cfg, points=points, progress=lambda s: None,
                     record=record)
    assert (fn_e._cache_size(), shared["fn"]._cache_size()) == sizes == (1, 1)
    assert np.abs(res["starts"]["q"] - shared["starts"]["q"]).max() > 1e-3


def test_evaluation_perturbs_at_the_collection_scale(env, points):
    """scale 1 is the data collection's perturbation (CollectConfig.scale x the public
    sigmas), not the public sigmas themselves (10x larger: a third of the starts then
    pushed a foot into the floor)."""
    cfg = E.EvalConfig(episodes=2, seconds=0.05, scale=1.0, seed=3)
    starts = E.perturbed_starts(env, points, cfg)
    k_p, _ = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(3), 0))
    q1, v1, _ = P.perturbed_start(E.kinematics(env), k_p, jnp.asarray(points["q"][0]),
                                  jnp.asarray(points["v"][0]), jnp.asarray(points["contact"][0]),
                                  collect.CollectConfig(gait="trot").perturb_scales(), 1.0)
    np.testing.assert_allclose(starts["q"][0], q1, atol=1e-5)
    np.testing.assert_allclose(starts["v"][0], v1, atol=1e-5)
    assert np.abs(starts["v"][0]).max() > 1e-4  # it did perturb


def test_no_recompile_with_other_weights_and_starts(shared, env):
    fn = shared["fn"]
    assert C.batched_rollout(env, N_STEPS, 10, parallel.batch_mesh(), record) is fn
    n = fn._cache_size()
    other = shared["ctrl"].replace(policy=predictor("policy", seed=7))
    starts = dict(shared["starts"], t0=shared["starts"]["t0"] + 0.05)
    log, _ = shared["run"](other, starts)
    assert fn._cache_size() == n
    assert np.abs(log.q - shared["out"][0].q).max() > 1e-4  # other values did run


def test_bisection_finds_a_synthetic_threshold():
    thr = np.array([700.0, 1234.0, 2999.0, 400.0, 3100.0])
    lo, hi, ok = PU.bisect(lambda f: f <= thr, 5, 500.0, 3000.0, 8)
    res = 2500.0 / 2 ** 8
    np.testing.assert_allclose(hi - lo, res)
    inside = (thr >= 500) & (thr < 3000)
    assert np.all((lo[inside] <= thr[inside]) & (thr[inside] < hi[inside]))
    assert lo[3] == 500.0 and not ok[3]  # below the range: unverified bottom
    assert hi[4] == 3000.0 and lo[4] == 3000.0 - res  # above: the top to the resolution
    assert ok[[0, 1, 2, 4]].all()


def test_grid_search_equals_bisection_where_survival_is_monotone():
    thr = np.array([700.0, 1234.0, 2999.0, 400.0, 3100.0, 1750.0])
    calls = []

    def survive(f):
        calls.append(f.shape)
        return f <= np.tile(thr, len(f) // len(thr))

    for iters in (1, 3, 6):
        want = PU.bisect(lambda f: f <= thr, 6, 500.0, 3000.0, iters)
        calls.clear()
        got = PU.grid(survive, 6, 500.0, 3000.0, iters)
        assert calls == [((2 ** iters - 1) * 6,)]  # one call, every level at once
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a, b)
    # not monotone: a survived level above a fall does not count (the lower answer)
    lo, hi, ok = PU.grid(lambda f: np.isin(f, [500 + 625.0, 500 + 1875.0]), 1, 500.0,
                         3000.0, 2)
    assert (lo[0], hi[0], ok[0]) == (1125.0, 1750.0, True)


def test_push_recovery_grid_and_bisection_agree_on_a_synthetic_robot():
    """push_recovery's rows and forces through both methods: a robot that survives pushes
    up to a threshold that depends on the direction (the run sees the wrench)."""
    starts = dict(t0=np.zeros(2, np.float32), yaw0=np.zeros(2, np.float32),
                  wrench=np.zeros((2, 6), np.float32), t_push=np.full(2, np.inf, np.float32))
    thr = 600.0 + 300.0 * np.arange(8)  # N, by direction 0, 45, ..., 315 deg

    def run(rows):
        f = rows["wrench"][:, :2]
        ang = np.round(np.rad2deg(np.arctan2(f[:, 1], f[:, 0])) % 360 / 45).astype(int) % 8
        failed = np.linalg.norm(f, axis=1) > thr[ang]
        return C.Log(t=None, q=None, v=None, failed=np.repeat(failed[:, None], 3, 1))

    out = {}
    for method in PU.METHODS:
        cfg = PU.PushConfig(episodes=2, iters=5, method=method)
        out[method] = PU.push_recovery(run, starts, cfg, 1e-3)
    for k in ("force_n", "verified", "max_impulse_ns", "verified_fraction"):
        np.testing.assert_array_equal(out["grid"][k], out["bisect"][k])
    step = 2500.0 / 2 ** 5
    want = np.maximum(500.0, 500.0 + np.floor((thr - 500.0) / step) * step) * 1e-3
    np.testing.assert_allclose(out["grid"]["max_impulse_ns"], want, atol=1e-9)
    with pytest.raises(ValueError, match="search method"):
        PU.PushConfig(method="random").validate()


def test_push_search_and_push_is_one_ms_in_the_right_direction(shared, env):
    # hold-pose PD controller: the policy outputs q0's joints whatever the input
    hold = shared["ctrl"].replace(policy=predictor("policy", out_mean=env.q0[7:],
                                                   zero_out=True))
    cfg = PU.PushConfig(directions=8, episodes=1, push_time=0.1, after=0.2, iters=2)
    run = lambda rows: shared["run"](hold, rows)[0]  # noqa: E731
    r = PU.push_recovery(run, shared["starts"], cfg, env.dt)
    assert r["max_impulse_ns"].shape == (8,) and r["direction_deg"][1] == 45.0
    assert np.all((r["max_impulse_ns"] >= 0.5) & (r["max_impulse_ns"] <= 3.0))
    assert set(np.round(r["force_n"], 3)) <= {500.0, 1125.0, 1750.0, 2375.0}
    # a 3000 N push for 1 ms changes the base velocity by about 3 N s / mass
    rows = PU.push_starts(shared["starts"], cfg)
    pushed = run(PU.with_force(rows, np.full(8, 3000.0)))
    free = run(PU.with_force(rows, np.zeros(8)))
    k = 10  # the row logged at t0 + 0.11 s, 10 ms after the push
    dv = pushed.v[:, k, :2] - free.v[:, k, :2]
    np.testing.assert_allclose(dv, rows["direction"] * 3.0 / env.mass, atol=0.35 * 3 / env.mass)
    np.testing.assert_allclose(pushed.v[:, 8], free.v[:, 8], atol=1e-5)  # none before


def test_zero_torque_fails_and_expert_succeeds(shared, env):
    res = shared["res"]
    assert res["starts"]["valid"].all() and res["zero"]["n"] == 8
    m = res["metrics"]
    assert np.abs(res["records"]["zero"]["tau"]).max() == 0.0
    assert (m["zero"]["min_height"] < 0.15).all()  # it does collapse within 0.3 s
    assert res["zero"]["success_rate"] == 0.0 and res["zero"]["velocity_error"] is None
    assert res["expert"]["success_rate"] == 1.0
    assert (m["expert"]["min_height"] > 0.15).all()
    assert ((m["zero"]["fall_time"] > 0) & (m["zero"]["fall_time"] <= 0.3)).all()
    assert np.isnan(m["expert"]["fall_time"]).all() and res["expert"]["fall_time_s"] is None
    lo, mid, hi = res["zero"]["fall_time_s"]
    assert 0 < lo <= mid <= hi <= 0.3
    assert 0.0 < res["expert"]["v_forward"] < 0.8 and res["expert"]["velocity_error"] < 0.5
    assert res["logs"]["expert"].q.shape == res["logs"]["zero"].q.shape == (8, 30, 19)
    # the zero-torque kind itself
    z = C.make_controller(env, "trot", "zero")
    tau, _ = z.act_core(z.init(None, 0.0), jnp.ones(43), jnp.ones(33), 0.1, jnp.ones(12),
                        jnp.ones(12))
    assert np.all(np.asarray(tau) == 0)


def test_fall_time_is_the_first_failed_entry():
    """Two episodes of 5 log entries every 10 ms from t0 = 1 s: the second fails at its
    fourth entry (and stays failed), the first never."""
    t = np.tile(1.0 + 0.01 * np.arange(1, 6), (2, 1))
    q = np.zeros((2, 5, 19))
    q[..., 2], q[..., 3] = 0.2, 1.0
    failed = np.zeros((2, 5), bool)
    failed[1, 3:] = True
    log = C.Log(t=t, q=q, v=np.zeros((2, 5, 18)), failed=failed)
    m = E.episode_metrics(log, np.ones(2), 0.05, 0.0)
    assert np.isnan(m["fall_time"][0]) and m["fall_time"][1] == pytest.approx(0.04)
    assert list(m["success"]) == [True, False]
    s = E.summarize(m, np.ones(2, bool))
    assert s["success_rate"] == 0.5 and s["fall_time_s"] == [0.04, 0.04, 0.04]
    assert E.summarize(m, np.array([True, False]))["fall_time_s"] is None
    # per episode, invalid starts left out: which start fell, and when
    starts = dict(valid=np.array([True, True]), point=np.array([4, 0]))
    rows = E.episode_rows(m, starts)
    assert [(r["episode"], r["point"], r["success"], r["fall_time_s"]) for r in rows] == \
        [(0, 4, True, None), (1, 0, False, 0.04)]
    assert rows[1]["min_height"] == 0.2 and json.loads(json.dumps(rows)) == rows
    starts["valid"] = np.array([False, True])
    assert [r["episode"] for r in E.episode_rows(m, starts)] == [1]


def test_pd_and_structured_policies_give_the_known_torque(env):
    rng = np.random.default_rng(0)
    q, v = rng.normal(0, 0.3, 12).astype(np.float32), rng.normal(0, 1, 12).astype(np.float32)
    tau = rng.uniform(-2, 2, 12).astype(np.float32)
    target = actions.pd_target(tau, q, v)
    pol = predictor("policy", out_mean=target, zero_out=True)
    c = C.make_controller(env, "trot", "state", "pd", policy=pol)
    carry = c.init(None, 0.0)
    got, _ = jax.jit(C.Controller.act_core)(c, carry, jnp.zeros(43), jnp.zeros(33), 0.2, q, v)
    np.testing.assert_allclose(got, tau, atol=1e-4)
    g = get_gait("trot")
    tff, qd, vd = (rng.normal(0, s, 12).astype(np.float32) for s in (0.5, 0.3, 1.0))
    c = C.make_controller(env, "trot", "state", "structured",
                          policy=predictor("policy", "structured",
                                           out_mean=np.concatenate([tff, qd, vd]), zero_out=True))
    got, _ = c.act_core(c.init(None, 0.0), jnp.zeros(43), jnp.zeros(33), 0.2, q, v)
    want = np.clip(tff + g.kp * (qd - q) + g.kd * (vd - v), -env.torque_limit, env.torque_limit)
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_with_estimated_and_measured_components(env):
    rng = np.random.default_rng(1)
    state = jnp.asarray(rng.normal(0, 0.5, 43), jnp.float32)
    meas = jnp.asarray(rng.normal(0, 0.5, 33), jnp.float32)
    pol = predictor("policy")
    est_c = C.make_controller(env, "trot", "estimator", "pd", policy=pol,
                              estimator=predictor("estimator", seed=1))
    st_c = C.make_controller(env, "trot", "state", "pd", policy=pol)
    carry = est_c.init(None, 0.0)
    tau_est, out = est_c.act_core(carry, state, meas, 0.2, None, None)
    estimate = out["estimate"]

    def on_state(x):  # the state policy on x, acting through the encoders as est_c does
        return st_c.act_core(st_c.init(None, 0.0), x, meas, 0.2, meas[6:18], meas[18:30])[0]

    tau_none, out_none = C.with_estimated(est_c, []).act_core(carry, state, meas, 0.2, None, None)
    np.testing.assert_allclose(tau_none, on_state(state), atol=1e-5)
    np.testing.assert_allclose(out_none["estimate"], estimate, atol=1e-6)  # still runs
    tau_all, _ = C.with_estimated(est_c, np.ones(43, bool)).act_core(carry, state, meas, 0.2,
                                                                     None, None)
    np.testing.assert_allclose(tau_all, tau_est, atol=1e-5)
    tau_vel, _ = C.with_estimated(est_c, range(5, 8)).act_core(carry, state, meas, 0.2,
                                                               None, None)
    np.testing.assert_allclose(tau_vel, on_state(state.at[5:8].set(estimate[5:8])), atol=1e-5)
    assert not np.allclose(tau_vel, tau_none, atol=1e-3)
    # measured=True takes the gyro and encoders from the measurement
    sens = C.make_controller(env, "trot", "estimator", "pd", policy=pol,
                             estimator=predictor("estimator", seed=1), measured=True)
    sens_est = sens.act_core(carry, state, meas, 0.2, None, None)[1]["estimate"]
    np.testing.assert_allclose(sens_est[8:35], meas[3:30])
    np.testing.assert_allclose(sens_est[:8], estimate[:8], atol=1e-6)
    np.testing.assert_allclose(sens_est[35:], estimate[35:], atol=1e-6)
    assert not np.allclose(estimate[8:35], meas[3:30], atol=1e-2)
    with pytest.raises(ValueError, match="needs an 'estimator' controller"):
        C.with_estimated(st_c, [0])
    with pytest.raises(ValueError, match=r"must be in \[0, 43\)"):
        C.with_estimated(est_c, [43])
    with pytest.raises(ValueError, match=r"mask must be \(43,\)"):
        C.with_estimated(est_c, np.ones(3, bool))


def test_end_to_end_step_and_timing(env):
    c = C.make_controller(env, "trot", "end_to_end", "pd", end_to_end=predictor("end_to_end"))
    assert c.n_hist == H
    us = timing.controller_us(c, n=20)
    assert 0 < us < 1e5


def test_block_median_ignores_a_slow_period():
    t = np.r_[np.full(40, 2e-5), np.full(60, 5e-5)]  # the machine slowed after 40 calls
    assert timing.block_median_us(t, 5) == pytest.approx(20.0)
    assert timing.block_median_us(t, 1) == pytest.approx(50.0)  # the plain median
    assert timing.block_median_us(t[:3], 5) == pytest.approx(20.0)  # fewer calls than blocks


def test_bad_inputs_raise(env, tmp_path):
    pol, est = predictor("policy"), predictor("estimator")
    with pytest.raises(ValueError, match="unknown gait"):
        C.make_controller(env, "hop", "state", policy=pol)
    with pytest.raises(ValueError, match="unknown controller kind"):
        C.make_controller(env, "trot", "mpc", policy=pol)
    with pytest.raises(ValueError, match="maps 44 -> 12, but a structured"):
        C.make_controller(env, "trot", "state", "structured", policy=pol)
    with pytest.raises(ValueError, match="policy network maps 100 -> 43"):
        C.make_controller(env, "trot", "state", policy=est)
    with pytest.raises(ValueError, match="is it a state policy"):
        C.make_controller(env, "trot", "end_to_end", end_to_end=pol)
    with pytest.raises(ValueError, match="needs an estimator"):
        C.make_controller(env, "trot", "estimator", policy=pol)
    with pytest.raises(ValueError, match="multiple of 0.05"):
        E.EvalConfig(seconds=0.33).resolved()
    with pytest.raises(ValueError, match="start_torque must be one of"):
        E.EvalConfig(start_torque="limp").resolved()
    no_tau = dict(t=np.zeros(1), q=np.asarray(env.q0)[None], v=np.zeros((1, 18)),
                  contact=np.ones((1, 4)))
    with pytest.raises(ValueError, match="hold no torques"):
        E.perturbed_starts(env, no_tau, E.EvalConfig(episodes=2))
    assert E.perturbed_starts(env, no_tau, E.EvalConfig(episodes=2, start_torque="zero")
                              )["tau0"].shape == (2, 12)
    with pytest.raises(ValueError, match="unknown gait"):
        E.EvalConfig(gait="hop").resolved()
    with pytest.raises(ValueError, match="force_range"):
        PU.PushConfig(force_range=(3000.0, 500.0)).validate()
    with pytest.raises(SystemExit, match="no such training run.*finished"):
        cli.load_network(tmp_path / "missing", "policy")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text("{not json")
    (tmp_path / "bad" / "normalizers.json").write_text("{}")
    with pytest.raises(SystemExit, match="damaged: retrain"):
        cli.load_network(tmp_path / "bad", "policy")
    with pytest.raises(SystemExit, match="unknown gait 'hop'"):
        cli.main(["evaluate", "--gait", "hop", "--policy", str(tmp_path)])
    with pytest.raises(SystemExit, match="--estimator needs --policy"):
        cli.build_controllers(env, "trot", estimator=str(tmp_path))
    with pytest.raises(SystemExit, match="--no-state leaves the policy out"):
        cli.build_controllers(env, "trot", policy=str(tmp_path), with_state=False)


def test_merge_rows_keeps_other_keys(tmp_path):
    cli.merge_rows("eval_success", [dict(gait="trot", input="state", success_rate=1.0,
                                         device=_dev())], ("gait", "input"),
                   tmp_path)
    cli.merge_rows("eval_success", [dict(gait="jump", input="state", success_rate=0.5,
                                         device=_dev())], ("gait", "input"), tmp_path)
    rows = json.loads((tmp_path / "eval_success.json").read_text())["rows"]
    assert sorted(r["gait"] for r in rows) == ["jump", "trot"]


def _dev():
    from experiments.results_io import device_name

    return device_name()


def test_invalid_starts_are_redrawn(env, monkeypatch):
    """With redraw (the default) every one of the N episodes starts valid: an invalid
    draw (a foot more than 2 mm in the floor) is replaced by the next one, the valid
    draws kept in order are the same starts as without redraw, and the count of the
    replaced draws is kept. Too few valid draws is an error. The point: the robot 8 mm
    above the floor in flight (no foot held), so perturbations push feet into it."""
    q = np.asarray(env.q0, np.float32).copy()
    q[2] += 0.008
    points = dict(t=np.zeros(1, np.float32), q=q[None], v=np.zeros((1, 18), np.float32),
                  contact=np.zeros((1, 4), np.float32), tau=np.zeros((1, 12), np.float32))
    cfg = E.EvalConfig(episodes=8, seconds=0.05, scale=1.0, seed=5)
    old = E.perturbed_starts(env, points, E.EvalConfig(**{**cfg.__dict__, "redraw": False}))
    assert (~old["valid"]).any() and E.n_redrawn(old) == 0  # the scale makes invalid draws
    new = E.perturbed_starts(env, points, cfg)
    assert new["valid"].all() and len(new["q"]) == 8
    kept = np.flatnonzero(old["valid"])
    np.testing.assert_array_equal(new["draw"][:len(kept)], kept)
    np.testing.assert_array_equal(new["q"][:len(kept)], old["q"][kept])
    assert E.n_redrawn(new) == new["draw"][-1] + 1 - 8 >= (~old["valid"]).sum()
    assert all(len(a) == 8 for a in new.values())  # per start, as push_starts tiles them
    assert len(PU.push_starts(new, PU.PushConfig(episodes=2))["q"]) == 2 * 8
    np.testing.assert_array_equal(new["point"], new["draw"] % len(points["t"]))
    s = E.summarize(dict(success=np.ones(8, bool), velocity_error=np.zeros(8),
                         v_forward=np.zeros(8), height=np.zeros(8),
                         fall_time=np.full(8, np.nan)), new["valid"], None, E.n_redrawn(new))
    assert (s["n"], s["n_invalid"], s["n_redrawn"]) == (8, 0, E.n_redrawn(new)) != (8, 0, 0)
    monkeypatch.setattr(E, "MAX_DRAW_ROUNDS", 1)  # one round of 8 draws holds too few
    with pytest.raises(ValueError, match="lower EvalConfig.scale"):
        E.perturbed_starts(env, points, cfg)
