"""Supervised training: rollout split, loss reduction, vmapped seeds, checkpoints."""

import json
import shutil
from dataclasses import replace

import jax
import numpy as np
import pytest

from learning import networks, schema
from learning import train as T

TINY = T.TrainConfig(policy_hidden=(32, 32, 32), estimator_hidden=(32, 32), batch_size=32,
                     lr=1e-2, epochs=30, n_hist=3)


def synthetic(k=20, t=50, seed=0):
    """Schema dataset whose pd_target is a smooth nonlinear function of [state, phase]."""
    rng = np.random.default_rng(seed)
    tt = np.linspace(0.0, 1.0, t)[None, :, None]
    a = {f: rng.standard_normal((k, t, *sh)).astype(np.float32)
         for f, sh in schema.STEP_FIELDS.items()}
    freq, shift = rng.uniform(1, 4, (k, 1, 43)), rng.uniform(0, 2 * np.pi, (k, 1, 43))
    a["state"] = np.sin(2 * np.pi * freq * tt + shift).astype(np.float32)
    a["phase"] = np.broadcast_to(np.mod(3 * tt[..., 0], 1.0), (k, t)).astype(np.float32)
    x = np.concatenate([a["state"], a["phase"][..., None]], -1)
    w = rng.standard_normal((44, 12)) / np.sqrt(44)
    a["pd_target"] = (0.5 * np.tanh(1.5 * x @ w) + 0.3).astype(np.float32)
    a["rollout_id"], a["t0"] = np.arange(k, dtype=np.int64), np.zeros(k, np.float32)
    return a


@pytest.fixture(scope="module")
def data():
    return synthetic()


def _max_diff(a, b):
    return max(jax.tree.leaves(jax.tree.map(
        lambda x, y: float(np.abs(np.asarray(x) - np.asarray(y)).max()), a, b)))


def test_split_by_rollout_no_leak(data):
    tr, te = T.split_rollouts(20, 0.1, seed=3)
    assert len(te) == 2 and len(tr) == 18
    assert not set(tr) & set(te) and sorted([*tr, *te]) == list(range(20))
    np.testing.assert_array_equal(T.split_rollouts(20, 0.1, 3)[1], te)  # deterministic
    assert any(not np.array_equal(T.split_rollouts(20, 0.1, s)[1], te) for s in range(4, 9))
    cfg = replace(TINY, split_seed=3)
    d, in_n, out_n, tr2, te2 = T.prepare(cfg, data)
    np.testing.assert_array_equal(tr2, tr)
    np.testing.assert_array_equal(te2, te)
    x, y = T.inputs_targets(cfg, data)
    # the test samples are exactly the test rollouts' steps; normalizers see train only
    xte = np.asarray(d.x_test).reshape(-1, 44)[np.asarray(d.mask).reshape(-1) > 0]
    np.testing.assert_allclose(in_n.invert(xte), x[te].reshape(-1, 44), rtol=1e-5, atol=1e-5)
    assert d.x_train.shape == (18 * 50, 44) and d.y_train.shape == (18 * 50, 12)
    np.testing.assert_allclose(out_n.mean, y[tr].reshape(-1, 12).mean(0), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="2 rollouts"):
        T.split_rollouts(1, 0.1, 0)


def test_training_drives_test_loss_down(data):
    r = T.train_many(TINY, data, seeds=(0, 1, 2), verbose=False)
    init, final = np.mean(r.curves["init_test_loss"]), np.mean(r.curves["test_loss"][-1])
    assert len(r.curves["test_loss"]) == 30 and len(r.curves["train_loss"][0]) == 3
    assert init > 0.7 and final < 0.4 * init, (init, final)
    # the Predictor in raw units reproduces the logged (normalized) test loss
    x, y = T.inputs_targets(TINY, data)
    te = T.split_rollouts(20, TINY.test_fraction, TINY.split_seed)[1]
    pred = jax.jit(networks.apply)(r.predictor(1), x[te].reshape(-1, 44))
    l1 = np.abs(r.out_norm.apply(pred) - r.out_norm.apply(y[te].reshape(-1, 12))).mean()
    np.testing.assert_allclose(l1, r.curves["test_loss"][-1][1], rtol=1e-4)
    assert jax.jit(networks.apply)(r.predictor(1), x[te][0, 0]).shape == (12,)
    # no recompile for another seed or length
    epoch_fn = T._compiled(T._static(TINY))[2]
    n = epoch_fn._cache_size()
    T.train_many(replace(TINY, epochs=2), data, seeds=(5, 6, 7), verbose=False)
    assert epoch_fn._cache_size() == n


def test_vmapped_seeds_equal_seeds_alone(data):
    """Each seed's network is independent of the others trained beside it.

    Two seeds over the two test devices run each seed's program as when alone: equal
    bit for bit. Three seeds (not divisible: one device, batched over seeds) compile to
    another program whose float32 rounding differs (about 1e-7 relative in the
    gradients, which Adam's normalization turns into ~1e-5 per step on small
    components and then grows), so there we check the seed axis is never mixed: seed 0
    gives the same result whatever seeds are trained beside it, and the same init."""
    cfg = replace(TINY, epochs=8)
    pair = T.train_many(cfg, data, seeds=(0, 1), verbose=False)
    for i in (0, 1):
        alone = T.train(replace(cfg, seed=i), data, verbose=False)
        assert _max_diff(jax.tree.map(lambda a: a[i], pair.variables),
                         jax.tree.map(lambda a: a[0], alone.variables)) == 0.0
        assert alone.curves["test_loss"][-1][0] == pair.curves["test_loss"][-1][i]
    three = T.train_many(cfg, data, seeds=(0, 1, 2), verbose=False)
    other = T.train_many(cfg, data, seeds=(0, 5, 9), verbose=False)
    assert _max_diff(jax.tree.map(lambda a: a[0], three.variables),
                     jax.tree.map(lambda a: a[0], other.variables)) == 0.0
    assert _max_diff(jax.tree.map(lambda a: a[1], three.variables),
                     jax.tree.map(lambda a: a[1], other.variables)) > 1e-2
    np.testing.assert_allclose(three.curves["init_test_loss"][:2],
                               pair.curves["init_test_loss"], rtol=1e-6)


def test_checkpoint_resume_equals_uninterrupted(data, tmp_path):
    cfg = replace(TINY, epochs=6, checkpoint_every=2)
    full = T.train_many(cfg, data, seeds=(0, 1), verbose=False)
    out = tmp_path / "run"
    part = T.train_many(cfg, data, seeds=(0, 1), out_dir=out, stop_after=3, verbose=False)
    assert part.epoch == 3 and T.load(out).epoch == 3
    resumed = T.train_many(cfg, data, seeds=(0, 1), out_dir=out, verbose=False)
    assert resumed.epoch == 6 and resumed.curves["epoch"] == [1, 2, 3, 4, 5, 6]
    # every epoch's wall time counted once across the two calls (the training time)
    assert len(resumed.curves["epoch_s"]) == 6 and min(resumed.curves["epoch_s"]) > 0
    assert _max_diff(resumed.variables, full.variables) == 0.0
    assert resumed.curves["test_loss"] == full.curves["test_loss"]
    loaded = T.load(out)
    assert loaded.config == cfg and loaded.seeds == (0, 1) and loaded.epoch == 6
    assert _max_diff(loaded.variables, full.variables) == 0.0
    np.testing.assert_array_equal(loaded.in_norm.std, full.in_norm.std)
    saved = json.loads((out / "curves.json").read_text())
    assert saved["train_loss"] == full.curves["train_loss"]
    assert T.TrainConfig.from_json(json.loads((out / "config.json").read_text())["config"]) == cfg
    # a finished run: nothing more to do; a longer one continues
    again = T.train_many(cfg, data, seeds=(0, 1), out_dir=out, verbose=False)
    assert again.epoch == 6 and _max_diff(again.variables, full.variables) == 0.0
    fewer = T.train_many(replace(cfg, epochs=2), data, seeds=(0, 1), out_dir=out, verbose=False)
    assert fewer.epoch == 6 and _max_diff(fewer.variables, full.variables) == 0.0
    with pytest.raises(ValueError, match="another run"):
        T.train_many(replace(cfg, lr=1e-3), data, seeds=(0, 1), out_dir=out, verbose=False)
    with pytest.raises(ValueError, match="another run"):
        T.train_many(cfg, data, seeds=(0,), out_dir=out, verbose=False)
    other = synthetic(seed=1)
    with pytest.raises(ValueError, match="dataset differs"):
        T.train_many(cfg, other, seeds=(0, 1), out_dir=out, verbose=False)


def test_bad_checkpoint_directories(data, tmp_path):
    with pytest.raises(FileNotFoundError, match="no such training run"):
        T.load(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="config.json"):
        T.load(tmp_path / "empty")
    out = tmp_path / "run"
    T.train_many(replace(TINY, epochs=1), data, out_dir=out, verbose=False)
    shutil.copytree(out, tmp_path / "run2")
    shutil.copytree(out, tmp_path / "old")  # a run from before STATE_VERSION 2
    meta = json.loads((tmp_path / "old" / "config.json").read_text())
    del meta["config"]["state_version"]
    (tmp_path / "old" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(T.StaleRunError, match="layout version 1.*retrain"):
        T.load(tmp_path / "old")
    (out / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt config.json"):
        T.load(out)
    with pytest.raises(ValueError, match="corrupt"):
        T.train_many(replace(TINY, epochs=2), data, out_dir=out, verbose=False)
    out2 = tmp_path / "run2"
    for f in (out2 / "ckpt" / "1" / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt checkpoint at epoch 1"):
        T.load(out2)
    (out2 / "config.json").unlink()
    with pytest.raises(ValueError, match="checkpoints without config.json"):
        T.train_many(TINY, data, out_dir=out2, verbose=False)


def test_estimator_and_end_to_end(data):
    for name, d_out in (("estimator", 43), ("end_to_end", 36)):
        cfg = replace(TINY, network=name, action_space="structured", epochs=1)
        x, y = T.inputs_targets(cfg, data)
        assert x.shape == (20, 50, 3 * 33 + 1) and y.shape == (20, 50, d_out)
        np.testing.assert_array_equal(x[:, :, -34:-1], data["meas"])  # current step last
        r = T.train(cfg, data, verbose=False)
        assert np.isfinite(r.curves["test_loss"][0]).all()
        assert r.predictor()(x[0, 0]).shape == (d_out,)
    # a pooled history: same width, the predictor knows its pool (the controller needs it)
    cfg = replace(TINY, network="estimator", hist_pool=5, epochs=1)
    x, _ = T.inputs_targets(cfg, data)
    assert x.shape == (20, 50, 3 * 33 + 1)
    np.testing.assert_allclose(x[:, 20, -34:-1], data["meas"][:, 16:21].mean(1), atol=1e-5)
    r = T.train(cfg, data, verbose=False)
    assert r.predictor().hist_pool == 5
    assert T.TrainConfig.from_json(cfg.to_json()).hist_pool == 5


def test_bad_inputs(data):
    with pytest.raises(ValueError, match="unknown network"):
        T.TrainConfig(network="critic")
    with pytest.raises(ValueError, match="unknown action space"):
        T.TrainConfig(action_space="velocity")
    with pytest.raises(ValueError, match="batch_size"):
        T.TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="hist_pool must be >= 1, and 1 for a policy"):
        T.TrainConfig(network="policy", hist_pool=4)
    with pytest.raises(ValueError, match="hist_pool"):
        T.TrainConfig(network="estimator", hist_pool=0)
    bad = dict(data, meas=data["meas"][..., :20])
    with pytest.raises(ValueError, match="'meas' has shape"):
        T.train(TINY, bad, verbose=False)
    with pytest.raises(ValueError, match="missing fields"):
        T.train(TINY, {k: v for k, v in data.items() if k != "tau"}, verbose=False)
    with pytest.raises(ValueError, match="batch_size"):
        T.train(replace(TINY, batch_size=2000), data, verbose=False)
    with pytest.raises(ValueError, match="seeds"):
        T.train_many(TINY, data, seeds=(), verbose=False)


def test_input_noise_spares_the_phase(data):
    """With input noise of 3 data stds the state inputs carry almost nothing; a target
    that is a function of the phase alone is still learnt, as the phase stays exact."""
    d = dict(data)
    ph = d["phase"][..., None]
    d["pd_target"] = np.concatenate([np.sin(2 * np.pi * ph), np.cos(2 * np.pi * ph)] * 6,
                                    -1).astype(np.float32)
    noisy = T.train(replace(TINY, input_noise=3.0), d, verbose=False)
    init, final = noisy.curves["init_test_loss"][0], noisy.curves["test_loss"][-1][0]
    assert final < 0.3 * init, (init, final)
    circ = T.train(replace(TINY, input_noise=3.0, phase_encoding="circle"), d, verbose=False)
    assert circ.curves["test_loss"][-1][0] < 0.3 * circ.curves["init_test_loss"][0]  # both
    clean = T.train(replace(TINY, epochs=2), d, verbose=False)
    noisy2 = T.train(replace(TINY, epochs=2, input_noise=0.5), d, verbose=False)
    assert _max_diff(clean.variables, noisy2.variables) > 1e-3  # the noise is applied
    with pytest.raises(ValueError, match="input_noise"):
        T.TrainConfig(input_noise=-0.1)


def test_cosine_schedule_shrinks_the_last_steps_and_resumes_on_it(data, tmp_path):
    assert T.lr_scale("constant", 5, 6) == 1.0 and T.lr_scale("cosine", 0, 6) == 1.0
    assert T.lr_scale("cosine", 3, 6) == pytest.approx(0.5)
    assert T.lr_scale("cosine", 5, 6) == pytest.approx(0.5 * (1 + np.cos(5 * np.pi / 6)))
    with pytest.raises(ValueError, match="lr_schedule"):
        T.TrainConfig(lr_schedule="linear")
    const, cos = replace(TINY, epochs=6), replace(TINY, epochs=6, lr_schedule="cosine")
    epoch_fn = T._compiled(T._static(const))[2]

    def params(cfg, name, upto):
        r = T.train_many(cfg, data, seeds=(0,), out_dir=tmp_path / name, stop_after=upto,
                         verbose=False)
        return r.variables["params"]
    c5 = params(const, "c", 5)
    n = epoch_fn._cache_size()
    k5 = params(cos, "k", 5)
    assert epoch_fn._cache_size() == n  # the schedule is an argument, not a recompile
    c6, k6 = params(const, "c", 6), params(cos, "k", 6)  # resumed for the 6th epoch
    # epoch 0 runs at the full rate: the same weights as the constant rate
    one = T.train_many(cos, data, seeds=(0,), stop_after=1, verbose=False)
    assert _max_diff(one.variables, T.train_many(const, data, seeds=(0,), stop_after=1,
                                                 verbose=False).variables) == 0.0
    # the last epoch's step is about lr_scale(5, 6) = 0.07 of the constant rate's
    assert _max_diff(k6, k5) < 0.2 * _max_diff(c6, c5), (_max_diff(k6, k5), _max_diff(c6, c5))
    # resumed on the schedule: the same weights as six epochs in one call
    full = T.train_many(cos, data, seeds=(0,), verbose=False)
    assert _max_diff(full.variables["params"], k6) == 0.0
    assert _max_diff(full.variables["params"], c6) > 1e-3


def test_start_oversample_repeats_each_training_rollouts_first_steps(data):
    """start_oversample 3, window 10 of 50 steps: each of the 18 training rollouts gives
    its 50 steps and twice more its first 10; the normalizers and the test split stay
    those of the plain run."""
    cfg = replace(TINY, start_oversample=3, start_window_ms=10)
    d, in_n, out_n, tr, te = T.prepare(cfg, data)
    d1, in1, out1, tr1, te1 = T.prepare(TINY, data)
    assert d.x_train.shape == (18 * (50 + 2 * 10), 44) and d.y_train.shape[0] == 18 * 70
    np.testing.assert_array_equal(tr, tr1)
    np.testing.assert_array_equal(np.asarray(d.x_test), np.asarray(d1.x_test))
    np.testing.assert_array_equal(in_n.mean, in1.mean)
    x = np.asarray(d.x_train).reshape(18, 70, 44)
    x1 = np.asarray(d1.x_train).reshape(18, 50, 44)
    np.testing.assert_array_equal(x[:, :50], x1)
    np.testing.assert_array_equal(x[:, 50:60], x1[:, :10])
    np.testing.assert_array_equal(x[:, 60:], x1[:, :10])
    y = np.asarray(d.y_train).reshape(18, 70, 12)
    np.testing.assert_array_equal(y[:, 60:], np.asarray(d1.y_train).reshape(18, 50, 12)[:, :10])
    for bad in (dict(start_oversample=0), dict(start_window_ms=0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            replace(TINY, **bad)


def test_vector_floor_widens_the_small_components_of_the_state_vectors(data):
    """vector_floor: the policy's input std of vy (scaled down to 1/100 here) is floored
    at the fraction of its vector's largest; every other input and the targets keep
    their statistics, and the training inputs are those of that normalizer."""
    small = {**data, "state": data["state"].copy()}
    small["state"][..., 6] *= 0.01
    d0, in0, out0, *_ = T.prepare(TINY, small)
    cfg = replace(TINY, vector_floor=0.25)
    d, in_n, out_n, *_ = T.prepare(cfg, small)
    std0, std = np.asarray(in0.std), np.asarray(in_n.std)
    assert std0[6] < 0.02 * std0[5:8].max()
    assert std[6] == pytest.approx(0.25 * std0[5:8].max(), rel=1e-6)
    keep = np.arange(44) != 6
    np.testing.assert_array_equal(std[keep], std0[keep])
    np.testing.assert_array_equal(out_n.std, out0.std)
    x = T.inputs_targets(cfg, small)[0]
    first = T.split_rollouts(20, 0.1, cfg.split_seed)[0][0]  # training rows start with it
    np.testing.assert_allclose(in_n.invert(np.asarray(d.x_train[:50])), x[first],
                               rtol=1e-5, atol=1e-5)
    for bad in (dict(vector_floor=1.5), dict(vector_floor=0.25, network="estimator")):
        with pytest.raises(ValueError, match="vector_floor"):
            replace(TINY, **bad)


def test_orientation_floor_widens_the_small_components_of_the_orientation(data):
    """orientation_floor: inside the yaw-free quaternion's x, y, z (state 2:5) the
    policy's input std of z (scaled down to 1/100 here) is floored at the fraction of
    the largest; every other input keeps its statistics."""
    small = {**data, "state": data["state"].copy()}
    small["state"][..., 4] *= 0.01
    _, in0, *_ = T.prepare(TINY, small)
    _, in_n, *_ = T.prepare(replace(TINY, orientation_floor=0.25), small)
    std0, std = np.asarray(in0.std), np.asarray(in_n.std)
    assert std0[4] < 0.02 * std0[2:5].max()
    assert std[4] == pytest.approx(0.25 * std0[2:5].max(), rel=1e-6)
    keep = ~np.isin(np.arange(44), [2, 3, 4]) | (std0 >= 0.25 * std0[2:5].max())
    np.testing.assert_array_equal(std[keep], std0[keep])
    for bad in (dict(orientation_floor=-0.1), dict(orientation_floor=0.25, network="estimator")):
        with pytest.raises(ValueError, match="orientation_floor"):
            replace(TINY, **bad)


def test_start_restarts_add_cold_starts_inside_the_training_rollouts(data):
    """Windows from drawn steps, as rollouts of their own: the history of a window's
    first step is its first measurement repeated (a closed-loop start there)."""
    w = T.restart_windows(data, np.array([2, 5]), 3, 10, seed=0)
    assert w["meas"].shape == (6, 10, 33) and list(w["rollout_id"]) == [2, 2, 2, 5, 5, 5]
    again = T.restart_windows(data, np.array([2, 5]), 3, 10, seed=0)
    np.testing.assert_array_equal(again["meas"], w["meas"])  # fixed by the seed
    for j in range(6):  # each window is a slice of its rollout
        r = w["rollout_id"][j]
        s = np.flatnonzero((data["meas"][r] == w["meas"][j, 0]).all(-1))[0]
        assert 1 <= s <= 40
        for f in ("meas", "state", "phase", "pd_target"):
            np.testing.assert_array_equal(w[f][j], data[f][r, s:s + 10])
    cfg = replace(TINY, network="estimator", epochs=1, start_restarts=3, start_window_ms=10)
    x = T.inputs_targets(cfg, w)[0]
    np.testing.assert_array_equal(x[:, 0, :-1], np.tile(w["meas"][:, 0], (1, 3)))
    d0 = T.prepare(replace(cfg, start_restarts=0), data)[0]
    d, in_n, _, tr, _ = T.prepare(cfg, data)
    assert d.x_train.shape[0] == d0.x_train.shape[0] + len(tr) * 3 * 10
    np.testing.assert_array_equal(d.x_train[: d0.x_train.shape[0]], d0.x_train)
    np.testing.assert_array_equal(d.x_test, d0.x_test)  # the test split untouched
    assert np.isfinite(T.train(cfg, data, verbose=False).curves["test_loss"][0]).all()
    with pytest.raises(ValueError, match="0 for a policy"):
        replace(TINY, start_restarts=2)


def test_circle_phase_encoding_trains_and_predicts_from_the_raw_phase(data, tmp_path):
    cfg = replace(TINY, epochs=2, phase_encoding="circle", input_noise=0.5)
    d, in_n, _, _, _ = T.prepare(cfg, data)
    assert d.x_train.shape[1] == 45 and in_n.dim == 45
    r = T.train(cfg, data, tmp_path / "circ", verbose=False)
    assert r.curves["test_loss"][-1] < r.curves["init_test_loss"]
    x = T.inputs_targets(cfg, data)[0]  # raw: the phase last
    assert x.shape[-1] == 44
    back = T.load(tmp_path / "circ")
    assert back.config.phase_encoding == "circle"
    np.testing.assert_allclose(back.predictor()(x[0, :5]), r.predictor()(x[0, :5]), atol=1e-6)
    z = np.asarray(networks.phase_features(x[0, :5], "circle") - in_n.mean) / in_n.std
    direct = r.config.network_module()[0].apply(
        jax.tree.map(lambda a: a[0], r.variables), z)
    np.testing.assert_allclose(r.predictor()(x[0, :5]), r.out_norm.invert(direct), atol=1e-5)
    with pytest.raises(ValueError, match="another network"):  # not a start for linear
        T.train_many(replace(TINY, epochs=1), data, init_from=tmp_path / "circ",
                     verbose=False)


def test_split_groups_keeps_each_datasets_split(data):
    one = T.split_groups([20], 0.1, 3)
    for a, b in zip(one, T.split_rollouts(20, 0.1, 3)):
        np.testing.assert_array_equal(a, b)
    tr, te = T.split_groups([20, 10], 0.1, 3)  # a DAgger round appended
    np.testing.assert_array_equal(te[te < 20], one[1])  # the first dataset's split stays
    assert len(te[te >= 20]) == 1 and not set(tr) & set(te)
    assert sorted([*tr, *te]) == list(range(30))
    with pytest.raises(ValueError, match="add up"):
        T.prepare(TINY, data, groups=[10, 5])


def test_fine_tune_starts_from_the_run_it_names(data, tmp_path):
    cfg = replace(TINY, epochs=3)
    base = T.train(cfg, data, tmp_path / "base", verbose=False)
    more = synthetic(k=10, seed=1)
    agg = {f: np.concatenate([data[f], more[f]]) for f in data}
    ft_cfg = replace(cfg, epochs=2, lr=1e-3, input_noise=0.1)  # it may train otherwise
    ft = T.train_many(ft_cfg, agg, out_dir=tmp_path / "ft", groups=[20, 10],
                      init_from=tmp_path / "base", verbose=False)
    # it starts from the base: its normalizers, and its weights (the loss on the test split)
    for a, b in zip((base.in_norm, base.out_norm), (ft.in_norm, ft.out_norm)):
        np.testing.assert_array_equal(a.mean, b.mean)
    d_ft, *_ = T.prepare(cfg, agg, (base.in_norm, base.out_norm), groups=[20, 10],
                         check_norms=False)
    assert d_ft.x_train.shape[0] == (18 + 9) * 50
    tl = T._compiled(T._static(cfg))[1]
    start = T.TrainState(base.variables["params"], base.variables["batch_stats"], None)
    np.testing.assert_allclose(ft.curves["init_test_loss"], np.asarray(tl(start, d_ft)),
                               rtol=1e-6)
    assert ft.curves["test_loss"][-1] != ft.curves["init_test_loss"]  # it trained on
    # resumable (its normalizers are the base's, not refit on the aggregate)
    again = T.train_many(replace(ft_cfg, epochs=3), agg, out_dir=tmp_path / "ft",
                         groups=[20, 10], init_from=tmp_path / "base", verbose=False)
    assert again.curves["epoch"] == [1, 2, 3]
    with pytest.raises(ValueError, match="fine-tuned"):
        T.train_many(replace(ft_cfg, epochs=3), agg, out_dir=tmp_path / "ft", groups=[20, 10],
                     verbose=False)
    with pytest.raises(ValueError, match="another network"):
        T.train_many(replace(ft_cfg, network="estimator"), agg, groups=[20, 10],
                     init_from=tmp_path / "base", verbose=False)


def test_policy_on_an_estimators_states_gets_a_copy_of_each_rollout(data, tmp_path):
    """state_from: every rollout again with the estimator's states as the policy input,
    same targets, the copy on the same side of the split as its original; a fine-tune
    from a policy trained on the true state."""
    est_cfg = replace(TINY, network="estimator", hist_pool=2, epochs=1)
    est = T.train(est_cfg, data, tmp_path / "est", verbose=False)
    agg, groups = T.with_estimated_states(data, [12, 8], tmp_path / "est", chunk=7)
    assert groups == [12, 8, 12, 8] and agg["state"].shape == (40, 50, 43)
    for f in data:
        np.testing.assert_array_equal(agg[f][:20], data[f])
        if f != "state":
            np.testing.assert_array_equal(agg[f][20:], data[f])
    x = T.inputs_targets(est_cfg, data)[0]
    np.testing.assert_allclose(agg["state"][20 + 3], est.predictor()(x[3]), atol=1e-5)
    assert np.abs(agg["state"][20:] - data["state"]).mean() > 1e-2  # an estimate, not a copy
    cfg = replace(TINY, epochs=1, state_from=str(tmp_path / "est"))
    d, in_n, _, tr, te = T.prepare(cfg, data)
    assert set(te) == set(T.split_rollouts(20, 0.1, 0)[1]) | {i + 20 for i in
                                                              T.split_rollouts(20, 0.1, 0)[1]}
    assert len(tr) == 36 and d.x_train.shape[0] == 36 * 50
    np.testing.assert_allclose(in_n.mean, T.inputs_targets(cfg, agg)[0][tr].reshape(
        -1, 44).mean(0), rtol=1e-4, atol=1e-5)
    base = T.train(replace(TINY, epochs=1), data, tmp_path / "base", verbose=False)
    ft = T.train_many(cfg, data, out_dir=tmp_path / "ft", init_from=tmp_path / "base",
                      verbose=False)
    np.testing.assert_array_equal(ft.in_norm.mean, base.in_norm.mean)  # the base's kept
    assert T.read_run(tmp_path / "ft").config.state_from == str(tmp_path / "est")
    with pytest.raises(ValueError, match="for a policy"):
        replace(TINY, network="estimator", state_from="x")
    with pytest.raises(ValueError, match="needs an estimator"):
        T.with_estimated_states(data, None, tmp_path / "base")
    from learning import cli  # the command line says which run is wrong, before the data

    def fails(run):
        with pytest.raises(SystemExit) as e:
            cli.main(["train", "--data", str(tmp_path / "no_data"), "--network", "policy",
                      "--state-from", str(run), "--out", str(tmp_path / "x")])
        return str(e.value)

    assert "no such training run" in fails(tmp_path / "missing")
    assert "a policy network, not an estimator" in fails(tmp_path / "base")
    (tmp_path / "empty").mkdir()
    for f in ("config.json", "normalizers.json"):
        (tmp_path / "empty" / f).write_text((tmp_path / "est" / f).read_text())
    assert "no checkpoint saved yet" in fails(tmp_path / "empty")
    assert "--data" in fails(tmp_path / "est")  # a good estimator: on to the dataset


def test_the_cli_loads_one_named_seed_of_a_multi_seed_run(data, tmp_path):
    from learning import cli

    out = tmp_path / "two"
    r = T.train_many(replace(TINY, epochs=1), data, seeds=(3, 5), out_dir=out, verbose=False)
    with pytest.raises(SystemExit, match=r"seeds \[3, 5\]: name one as .*two@3"):
        cli.load_network(out, "policy")
    pred, cfg = cli.load_network(f"{out}@5", "policy")
    x = T.inputs_targets(TINY, data)[0][0, :4]
    np.testing.assert_array_equal(np.asarray(networks.apply(pred, x)),
                                  np.asarray(networks.apply(r.predictor(1), x)))
    assert cfg.network == "policy" and cli.train_epochs(f"{out}@5") == 1
    with pytest.raises(SystemExit, match="holds seeds \\[3, 5\\], not 4"):
        cli.load_network(f"{out}@4", "policy")
    odd = tmp_path / "run@7"  # a directory whose name has an @: the whole name
    odd.mkdir()
    assert cli.network_spec(odd) == (odd, None)
    assert cli.network_spec(f"{out}@5") == (out, 5)


def test_precise_batch_stats_average_the_training_batches_and_copy_the_run(data, tmp_path):
    from learning import cli

    cfg = replace(TINY, epochs=2, input_noise=0.5)
    src = tmp_path / "src"
    r = T.train(cfg, data, src, verbose=False)
    assert T.saved_epochs(src) == [2] and T.load(src, 2).epoch == 2
    with pytest.raises(FileNotFoundError, match=r"no checkpoint of epoch 1; saved: \[2\]"):
        T.load(src, 1)
    p = T.precise_batch_stats(r, data, input_noise=0.0, seed=4)
    # the weights stay; the statistics are a function of them only (not of those left)
    assert _max_diff(p.variables["params"], r.variables["params"]) == 0
    junk = jax.tree.map(lambda a: a + 7.0, r.variables["batch_stats"])
    q = T.precise_batch_stats(replace(r, variables={**r.variables, "batch_stats": junk}),
                              data, input_noise=0.0, seed=4)
    assert _max_diff(q.variables["batch_stats"], p.variables["batch_stats"]) < 1e-6
    # layer 0: the mean over the shuffled minibatches of each one's mean and variance
    d = T.prepare(cfg, data, (r.in_norm, r.out_norm))[0]
    n, b = d.x_train.shape[0], cfg.batch_size
    idx = np.asarray(jax.random.permutation(jax.random.PRNGKey(4), n))[: n // b * b]
    w0 = np.asarray(r.variables["params"]["dense_0"]["kernel"][0], np.float64)
    h = (np.asarray(d.x_train, np.float64)[idx] @ w0).reshape(n // b, b, -1)
    bn0 = jax.tree.map(lambda a: np.asarray(a[0]), p.variables["batch_stats"]["bn_0"])
    np.testing.assert_allclose(bn0["mean"], h.mean((0, 1)), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(bn0["var"], h.var(1).mean(0), rtol=1e-4, atol=1e-5)
    # with the run's own input noise (the default) the first layer sees a wider input
    noisy = T.precise_batch_stats(r, data, seed=4).variables["batch_stats"]["bn_0"]["var"]
    assert (np.asarray(noisy[0]) > bn0["var"]).mean() > 0.9
    # the copy: a new run directory that loads, evaluates and records what it is
    out = tmp_path / "precise"
    rec = T.write_precise_batch_stats(src, out, data, input_noise=0.0, seed=4)
    assert rec["input_noise"] == 0.0 and rec["epoch"] == 2 and rec["from"] == str(src)
    back = T.load(out)
    assert _max_diff(back.variables, p.variables) == 0 and back.epoch == 2
    np.testing.assert_allclose(T.held_out_loss(back, data), rec["test_loss_after"], rtol=1e-6)
    np.testing.assert_allclose(rec["test_loss_before"], r.curves["test_loss"][-1], rtol=1e-5)
    assert json.loads((out / "config.json").read_text())["precise_bn_from"] == str(src)
    assert json.loads((out / "curves.json").read_text())["precise_bn"] == rec
    assert T.load(out).config.precise_bn and not T.load(src).config.precise_bn
    assert _max_diff(T.load(out, precise=False).variables, r.variables) == 0  # state as is
    assert not (tmp_path / "precise.tmp").exists()
    with pytest.raises(FileExistsError, match="new run directory"):
        T.write_precise_batch_stats(src, out, data)
    with pytest.raises(SystemExit, match="no such training run"):
        cli.main(["precise-bn", "--run", str(tmp_path / "none"), "--data", str(tmp_path),
                  "--out", str(tmp_path / "x")])
    # the end-to-end network's two MLPs get momentum 0 too (else the junk would leak in)
    e2e = T.train(replace(TINY, network="end_to_end", epochs=1), data, verbose=False)
    junk = jax.tree.map(lambda a: a + 7.0, e2e.variables["batch_stats"])
    a, b = (T.precise_batch_stats(replace(e2e, variables={**e2e.variables, "batch_stats": s}),
                                  data).variables["batch_stats"]
            for s in (e2e.variables["batch_stats"], junk))
    assert set(a) == {"estimator", "policy"} and _max_diff(a, b) < 1e-6
    # trained on from the copy: the running statistics again, and the record goes
    T.train(replace(cfg, epochs=3), data, out, verbose=False)
    assert "precise_bn" not in json.loads((out / "curves.json").read_text())


def test_precise_bn_at_the_last_epoch_leaves_training_and_resume_as_they_were(data, tmp_path):
    cfg = replace(TINY, epochs=4, checkpoint_every=2, input_noise=0.3)
    plain = T.train(cfg, data, tmp_path / "plain", verbose=False)
    a = T.train(replace(cfg, precise_bn=True), data, tmp_path / "a", verbose=False)
    T.train(replace(cfg, precise_bn=True), data, tmp_path / "b", stop_after=2, verbose=False)
    assert not (tmp_path / "b" / "ckpt" / "2" / "precise").exists()  # not the last epoch
    b = T.train(replace(cfg, precise_bn=True), data, tmp_path / "b", verbose=False)
    # the weights and the running statistics of training are those of the plain run
    for run in ("a", "b"):
        assert _max_diff(T.load(tmp_path / run, precise=False).variables, plain.variables) == 0
    want = T.precise_batch_stats(plain, data).variables["batch_stats"]
    for res in (a, b, T.load(tmp_path / "a"), T.load(tmp_path / "b"),
                T.train(replace(cfg, precise_bn=True), data, tmp_path / "a", verbose=False)):
        assert _max_diff(res.variables["batch_stats"], want) < 1e-6
        assert _max_diff(res.variables["params"], plain.variables["params"]) == 0
    rec = a.curves["precise_bn"]
    assert rec["epoch"] == 4 and rec["input_noise"] == 0.3
    np.testing.assert_allclose(rec["test_loss_after"], T.held_out_loss(a, data), rtol=1e-5)
    assert rec["test_loss_before"] == plain.curves["test_loss"][-1]
    assert "precise_bn" not in T.load(tmp_path / "a", precise=False).curves
    # trained on to more epochs: the statistics of the new last epoch
    c = T.train(replace(cfg, epochs=6, precise_bn=True), data, tmp_path / "a", verbose=False)
    assert c.curves["precise_bn"]["epoch"] == 6
    assert _max_diff(c.variables["batch_stats"], T.precise_batch_stats(
        T.load(tmp_path / "a", precise=False), data).variables["batch_stats"]) < 1e-6
