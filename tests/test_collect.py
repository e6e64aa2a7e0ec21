"""Batched data collection: actions consistent with eq. 3-5, resume, devices, errors.

Tiny sizes (0.2 s episodes, batches of 2 over the two CPU test devices): one graph of
the expert rollout compiles once per module and is shared through the fixture."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from learning import actions, store
from learning.collect import CollectConfig, Collector, collect
from mjx_solo import parallel

CFG = CollectConfig(gait="trot", skip_s=0.05, nominal_s=0.1, episode_s=0.2, batch=2)


@pytest.fixture(scope="module")
def col(env):
    assert jax.local_device_count() == 2
    c = Collector(CFG, env)
    c.nominal()
    return c


@pytest.fixture(scope="module")
def full(col, tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    man = collect(CFG, out, samples=3 * 2 * 200, progress=False, collector=col)
    return out, man


def test_recorded_actions_reproduce_the_torque_through_eq_3_and_4(col, full):
    d = store.load(full[0])
    qj, vj = d["q"][..., 7:], d["v"][..., 6:]
    # eq. 4 with the PD target of eq. 5 gives back the applied torque
    tau4 = actions.pd_torque(d["pd_target"], qj, vj, CFG.pd_gains)
    np.testing.assert_allclose(tau4, d["tau"], atol=2e-5 * np.abs(d["tau"]).max())
    # eq. 3 with the structured action and the gait's gains (clipped as applied)
    g, lim = col.expert.gait, col.env.torque_limit
    ex = store.read_manifest(full[0])["expert"]  # the expert's gains, as recorded
    assert (ex["gait"]["kp"], ex["gait"]["kd"]) == (g.kp, g.kd) and "ilqr" in ex
    tau3 = np.clip(d["tau_ff"] + g.kp * (d["q_des"] - qj) + g.kd * (d["v_des"] - vj), -lim, lim)
    np.testing.assert_allclose(tau3, d["tau"], atol=1e-5)
    # phase and state come from the same step, and steps are 1 ms apart
    np.testing.assert_allclose(d["phase"][:, 1] - d["phase"][:, 0], 1e-3 / g.period, atol=1e-5)
    np.testing.assert_allclose(d["state"][..., 0], d["q"][..., 2])
    np.testing.assert_allclose(d["state"][..., 11:23], qj)
    assert (d["meas"][..., 6:18] != qj).mean() > 0.9  # the measurement is noisy
    np.testing.assert_allclose(d["meas"][..., 6:18], qj, atol=1e-4)


def test_counts_and_perturbed_starts(col, full):
    out, man = full
    tot = man["totals"]
    assert tot["samples"] >= 1200 and tot["samples"] == tot["kept_rollouts"] * 200
    assert tot["kept_rollouts"] + tot["dropped_rollouts"] == 2 * tot["shards"]
    d = store.load(out)
    assert len(set(d["rollout_id"].tolist())) == len(d["rollout_id"])
    assert set(np.round(d["t0"], 3)) <= set(np.round(col.points["t"], 3))
    # starts are perturbed: two rollouts from the same point differ
    q0 = d["q"][:, 0]
    assert np.abs(q0[:, None] - q0[None]).max() > 1e-2
    # the first accelerometer reading feels the nominal torques before the start, not a
    # limp robot's near free fall (with zero torques: |acc| 0.1-1 against ~9 a step later)
    acc = np.linalg.norm(d["meas"][:, :2, :3], axis=-1)
    step = np.linalg.norm(d["meas"][:, 0, :3] - d["meas"][:, 1, :3], axis=-1)
    assert acc[:, 0].mean() > 0.75 * acc[:, 1].mean() and step.mean() < 0.25 * acc[:, 1].mean()
    assert col.points["tau"].shape == (len(col.points["t"]), 12)
    assert np.abs(col.points["tau"]).max() > 0.1  # the expert's torques, not zeros


def test_interrupted_run_resumes_to_the_same_dataset(col, full, tmp_path):
    man = collect(CFG, tmp_path, samples=1200, progress=False, collector=col, max_batches=1)
    assert not man["complete"] and len(man["shards"]) == 1
    with pytest.raises(ValueError, match="did not finish"):
        store.load(tmp_path)
    man = collect(CFG, tmp_path, samples=1200, progress=False, collector=col)
    a, b = store.load(tmp_path), store.load(full[0])
    assert man["totals"] == full[1]["totals"]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_one_device_gives_the_same_rollouts_as_two(col, env):
    """Rollouts 2 and 3 from the two-device batch (one rollout per device) against the
    same rollouts one at a time on one device: the same per-device program, so the same
    numbers (a batch of two on one device is a differently vectorised program whose
    float32 round-off, amplified by contact events, moved a rollout by 0.7 m/s^2 in the
    IMU after 181 steps: measured)."""
    one = Collector(dataclasses.replace(CFG, batch=1), env,
                    mesh=parallel.batch_mesh(jax.local_devices()[:1]))
    one.points = col.points
    b, db, _ = col.run_batch(1)
    parts = [one.run_batch(i) for i in (2, 3)]
    assert db == sum(p[1] for p in parts)
    a = {k: np.concatenate([p[0][k] for p in parts]) for k in b}
    np.testing.assert_array_equal(a["rollout_id"], b["rollout_id"])
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-6, err_msg=k)


def test_bad_configurations_raise(env):
    with pytest.raises(ValueError, match="episode_s"):
        CollectConfig(episode_s=0).resolved()
    with pytest.raises(ValueError, match="scale factor"):
        CollectConfig(scale=-1).resolved()
    with pytest.raises(ValueError, match="unknown gait"):
        CollectConfig(gait="hop").resolved()
    with pytest.raises(ValueError, match="start_torque must be one of"):
        CollectConfig(start_torque="limp").resolved()
    with pytest.raises(ValueError, match="not divisible"):
        Collector(CollectConfig(batch=3), env)
    with pytest.raises(ValueError, match="must not exceed episode_s"):
        Collector(CollectConfig(episode_s=1.0, nominal_s=2.0), env).nominal()


def test_dagger_applies_the_mixed_torque_and_records_the_experts(env):
    from learning.controllers import make_controller

    zero = make_controller(env, "trot", "zero")  # the learner's torque is 0
    cfg = dataclasses.replace(CFG, beta=0.5, learner="zero")
    dag = Collector(cfg, env, learner=zero)
    arrays, dropped, _ = dag.run_batch(0)  # its nominal is the expert's alone (beta 1)
    assert dropped == 0 and len(arrays["rollout_id"]) == 2
    d = {k: v[0] for k, v in arrays.items()}
    # the recorded action is the expert's (eq. 3), the applied torque half of it
    g, lim = dag.expert.gait, env.torque_limit
    qj, vj = d["q"][:, 7:], d["v"][:, 6:]
    tau3 = np.clip(d["tau_ff"] + g.kp * (d["q_des"] - qj) + g.kd * (d["v_des"] - vj), -lim, lim)
    np.testing.assert_allclose(tau3, d["tau"], atol=1e-5)

    @jax.jit  # one graph for the reset and both steps (an eager reset takes as long)
    def next_v(scale):
        s0 = env.reset(jax.random.PRNGKey(0), q=d["q"][0], v=d["v"][0])
        return env.step(s0, scale * d["tau"][0]).data.qvel

    half, full = np.asarray(jax.vmap(next_v)(jnp.array([0.5, 1.0])))
    np.testing.assert_allclose(half, d["v"][1], atol=1e-4)
    assert np.abs(full - d["v"][1]).max() > 10 * np.abs(half - d["v"][1]).max()
    man = cfg.to_json()
    assert man["beta"] == 0.5 and "beta" not in CFG.to_json()  # Algorithm 1's as before


def test_dagger_configuration_errors(env):
    from learning.controllers import make_controller

    with pytest.raises(ValueError, match="beta must be in"):
        CollectConfig(beta=1.5).resolved()
    with pytest.raises(ValueError, match="learner is needed"):
        Collector(dataclasses.replace(CFG, beta=0.5), env)
    with pytest.raises(ValueError, match="learner is needed"):
        Collector(CFG, env, learner=make_controller(env, "trot", "zero"))
    with pytest.raises(ValueError, match="another gait"):
        Collector(dataclasses.replace(CFG, beta=0.5), env,
                  learner=make_controller(env, "bound", "zero"))
