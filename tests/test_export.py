"""Deployment export: folded affine layers in numpy equal the Flax controllers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from learning import controllers as C
from learning import export, networks
from learning.normalize import Normalizer

H = 3


LIN, CIRC = ("linear", "linear"), ("circle", "circle")


def predictor(name, space, seed, pool=1, phase="linear"):
    """A small network with non-trivial BatchNorm statistics and normalizers."""
    net, d_in, d_out = networks.make_network(name, space, H, policy_hidden=(16, 16),
                                             estimator_hidden=(16,), phase_encoding=phase)
    v = networks.init_variables(net, d_in, jax.random.PRNGKey(seed))
    rng = np.random.default_rng(seed)

    def noisy(path, a):
        key = jax.tree_util.keystr(path)
        if "var" in key:
            return jnp.asarray(rng.uniform(0.3, 3.0, a.shape), a.dtype)
        if "mean" in key or "bias" in key or "scale" in key:
            return a + jnp.asarray(rng.normal(0, 0.3, a.shape), a.dtype)
        return a

    v = jax.tree_util.tree_map_with_path(noisy, v)
    norm = lambda d: Normalizer(jnp.asarray(rng.normal(0, 1, d), jnp.float32),  # noqa: E731
                                jnp.asarray(rng.uniform(0.5, 2, d), jnp.float32))
    return networks.Predictor(net, v, norm(d_in), norm(d_out), hist_pool=pool,
                              phase_encoding=phase)


def proprioceptive(env, kind, space, measured, pool, phase=LIN):
    """An "estimator" or "end_to_end" controller of small random networks; phase: the
    phase encodings of (estimator or end-to-end network, policy)."""
    if kind == "estimator":
        return C.make_controller(env, "trot", kind, space,
                                 policy=predictor("policy", space, 0, phase=phase[1]),
                                 estimator=predictor("estimator", space, 1, pool, phase[0]),
                                 measured=measured)
    return C.make_controller(env, "trot", kind, space,
                             end_to_end=predictor("end_to_end", space, 2, pool, phase[0]))


@pytest.mark.parametrize("kind,space,measured,pool,enc", [
    ("estimator", "pd", True, 1, LIN), ("estimator", "pd", False, 1, LIN),
    ("estimator", "structured", True, 1, LIN), ("end_to_end", "torque", True, 1, LIN),
    ("estimator", "pd", False, 4, LIN), ("end_to_end", "pd", True, 2, LIN),
    ("estimator", "pd", False, 1, ("circle", "linear")),
    ("estimator", "pd", True, 4, ("linear", "circle")), ("end_to_end", "pd", True, 2, CIRC)])
def test_numpy_export_equals_the_controller(env, kind, space, measured, pool, enc,
                                            tmp_path):
    ctrl = proprioceptive(env, kind, space, measured, pool, enc)
    assert ctrl.hist_pool == pool
    path = export.save(export.from_controller(ctrl), tmp_path / "c.npz")
    pol = export.load(path)
    step = jax.jit(lambda c, m, p: ctrl.act_core(c, jnp.zeros(43), m, p, jnp.zeros(12),
                                                 jnp.zeros(12)))
    carry = ctrl.init(None, 0.0)
    rng = np.random.default_rng(3)
    seen = []
    for i in range(H * pool + 4):  # the first step fills the history, later ones slide it
        meas = rng.normal(0, 1, 33).astype(np.float32)
        seen.append(meas)
        phase = np.float32(0.1 * i)
        want, carry = step(carry, jnp.asarray(meas), phase)
        got = pol.step(meas, phase)
        np.testing.assert_allclose(got, np.asarray(want), atol=2e-4, rtol=1e-4)
        if kind == "estimator":
            np.testing.assert_allclose(pol.estimate, np.asarray(carry["estimate"]),
                                       atol=2e-4, rtol=1e-4)
    assert np.abs(got).max() <= env.torque_limit
    # the controller's history input is the training's of the same measurements
    want_x = networks.measurement_history(np.stack(seen)[None], H, pool)[0, -1]
    np.testing.assert_allclose(networks.history_features(carry["hist"], H, pool), want_x,
                               atol=1e-6)
    np.testing.assert_allclose(pol._blocks.ravel(), want_x, atol=1e-6)
    assert pol._x0.shape == (H * 33 + (2 if enc[0] == "circle" else 1) + 1,)


@pytest.mark.parametrize("pool", [1, 3])
def test_numpy_history_over_long_runs(env, pool, tmp_path):
    """The exported controller's history (a ring with running block sums when pooled)
    equals the training's features at every step, across many wraps of the ring, its
    exact re-summations and a reset."""
    ctrl = C.make_controller(env, "trot", "end_to_end", "pd",
                             end_to_end=predictor("end_to_end", "pd", 2, pool))
    pol = export.load(export.save(export.from_controller(ctrl), tmp_path / "c.npz"))
    pol.RESUM_EVERY = 7  # several re-summations, at every position of the ring
    rng = np.random.default_rng(5)
    for run in range(2):  # the second after a reset: the history starts again
        pol.reset()
        seen = rng.normal(0, 3, (8 * H * pool + 5, 33)).astype(np.float32)
        want = networks.measurement_history(seen[None], H, pool)[0]
        for i, meas in enumerate(seen):
            pol.step(meas, 0.5)
            np.testing.assert_allclose(pol._blocks.ravel(), want[i], atol=1e-6, rtol=1e-6)


def test_export_errors(env, tmp_path):
    state = C.make_controller(env, "trot", "state", "pd", policy=predictor("policy", "pd", 0))
    with pytest.raises(ValueError, match="proprioceptive"):
        export.from_controller(state)
    with pytest.raises(FileNotFoundError, match="no exported controller"):
        export.load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable"):
        export.load(bad)
    ctrl = C.make_controller(env, "trot", "estimator", "pd", policy=predictor("policy", "pd", 0),
                             estimator=predictor("estimator", "pd", 1))
    pol = export.load(export.save(export.from_controller(ctrl), tmp_path / "c.npz"))
    with pytest.raises(ValueError, match="finite"):
        pol.step(np.full(33, np.nan), 0.0)


@pytest.mark.parametrize("kind,space,measured,pool,enc", [
    ("estimator", "pd", True, 1, LIN), ("estimator", "structured", False, 4, LIN),
    ("end_to_end", "torque", True, 1, LIN), ("end_to_end", "pd", True, 3, LIN),
    ("estimator", "pd", True, 2, ("circle", "linear")),
    ("estimator", "structured", False, 1, ("linear", "circle")),
    ("end_to_end", "pd", True, 3, CIRC)])
def test_c_export_equals_the_numpy_export(env, kind, space, measured, pool, enc, tmp_path):
    """The C controller (learning/c) steps as the numpy export: history, both stages,
    the measured components, the torque law and its clip, over ring wraps, exact
    re-summations and a reset; a NaN measurement is refused."""
    from learning import export_c

    ctrl = proprioceptive(env, kind, space, measured, pool, enc)
    path = export.save(export.from_controller(ctrl), tmp_path / "c.npz")
    pol, cpol = export.load(path), export_c.CController(path)
    assert pol.phase_encodings == list(enc)
    pol.RESUM_EVERY = 7
    cpol.set_resum_every(7)
    rng = np.random.default_rng(11)
    clipped = 0
    for run in range(2):
        pol.reset()
        cpol.reset()
        for i in range(6 * H * pool + 5):
            meas = rng.normal(0, 1, 33).astype(np.float32)
            phase = np.float32((0.07 * i) % 1.0)
            want = pol.step(meas, phase).copy()
            got = cpol.step(meas, phase)
            np.testing.assert_allclose(cpol.history, pol._x0[:-1], atol=1e-6, rtol=1e-6)
            np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)
            if kind == "estimator":
                np.testing.assert_allclose(cpol.estimate, pol.estimate, atol=1e-5, rtol=1e-5)
            clipped += int((np.abs(want) >= env.torque_limit).sum())
    assert clipped > 0  # the clip was exercised
    with pytest.raises(ValueError, match="finite"):
        cpol.step(np.full(33, np.nan, np.float32), 0.0)


def test_c_sources_compile_into_a_program(env, tmp_path):
    """write_sources gives a self-contained C program's parts: compiled with a main that
    steps the parameters of controller_params.h, it prints the library's torques."""
    import subprocess

    from learning import export_c

    ctrl = C.make_controller(env, "trot", "estimator", "pd", policy=predictor("policy", "pd", 0),
                             estimator=predictor("estimator", "pd", 1, 2), measured=True)
    exp = export.from_controller(ctrl)
    out = export_c.write_sources(exp, tmp_path / "robot")
    (out / "main.c").write_text(
        '#include <stdio.h>\n#include "sensorloco_controller.h"\n#include "controller_params.h"\n'
        "int main(void) {\n  slc_controller *c = slc_create(SLC_INTS, SLC_FLOATS, SLC_WEIGHTS);\n"
        "  if (!c) return 2;\n  float meas[33], tau[12];\n"
        "  for (int k = 0; k < 33; ++k) meas[k] = 0.05f * k - 0.7f;\n"
        "  for (int i = 0; i < 9; ++i) {\n"
        "    meas[i % 33] += 0.1f;\n    slc_step(c, meas, 0.1f * i, tau);\n  }\n"
        '  for (int j = 0; j < 12; ++j) printf("%.9g\\n", tau[j]);\n'
        "  slc_free(c);\n  return 0;\n}\n")
    exe = tmp_path / "robot" / "demo"
    subprocess.run(["cc", "-O2", "-std=c99", "-o", str(exe), str(out / "main.c"),
                    str(out / "sensorloco_controller.c"), "-lm"], check=True)
    got = np.array(subprocess.run([str(exe)], capture_output=True, text=True,
                                  check=True).stdout.split(), np.float32)
    cpol = export_c.CController(exp)
    meas = (0.05 * np.arange(33) - 0.7).astype(np.float32)
    for i in range(9):
        meas[i % 33] += np.float32(0.1)
        want = cpol.step(meas, np.float32(0.1) * i)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)


def test_c_export_errors(env, tmp_path):
    from learning import export_c

    ctrl = C.make_controller(env, "trot", "estimator", "pd", policy=predictor("policy", "pd", 0),
                             estimator=predictor("estimator", "pd", 1))
    exp = export.from_controller(ctrl)
    bad = dict(exp, stages=[exp["stages"][0], exp["stages"][1][1:]])  # a layer missing
    with pytest.raises(ValueError, match="chain"):
        export_c.pack(bad)
    nan = dict(exp, stages=[[(w * np.nan, b) for w, b in exp["stages"][0]], exp["stages"][1]])
    with pytest.raises(ValueError, match="non-finite"):
        export_c.pack(nan)
    with pytest.raises(RuntimeError, match="no C compiler"):
        export_c.build(cc="no-such-cc")
    with pytest.raises(ValueError, match="shape|finite"):
        export_c.CController(exp).step(np.zeros(29, np.float32), 0.0)

