"""Deployment export: a trained controller as plain affine layers for a robot's computer.

A network in eval mode is a chain of affine maps and ReLUs: each hidden layer
Dense (no bias) -> BatchNorm (running statistics) -> ReLU folds into one affine layer
    W' = W diag(g),  b' = beta - mu g,  g = gamma / sqrt(var + eps),
the input normalization (x - m) / s into the first layer and the output's z s' + m'
into the last. So the exported file needs nothing but numpy (or a few lines of C):

    exp = export.from_controller(ctrl)          # learning.controllers.Controller
    export.save(exp, "trot_pd.npz")             # atomic; one .npz with a JSON header
    pol = export.load("trot_pd.npz")            # NumpyController
    tau = pol.step(meas, phase)                 # (30,) measurement, () phase -> (12,)

`NumpyController.step` keeps the measurement history itself (the same rule as the
closed-loop evaluator: first step repeated, then a sliding window) and applies the
action space's torque law (eq. 3 or 4) with the exported gains, clipped to the limit.
Only the proprioceptive kinds ("estimator": estimator then policy, "end_to_end") are
exported: a "state" controller needs the simulator's ground truth.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from learning.networks import MEAS_DIM, MEASURED_MEAS, MEASURED_STATE, STATE_DIM

FORMAT = "sensorloco-controller-v1"
BN_EPS = 1e-5  # flax.linen.BatchNorm's default epsilon


def fold_mlp(variables: dict, in_norm=None, out_norm=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(W (d_in, d_out), b (d_out,)), ...] of a networks.MLP's eval-mode forward pass,
    ReLU between consecutive layers; the normalizers, if given, folded in."""
    p, s = variables["params"], variables["batch_stats"]
    layers, i = [], 0
    while f"dense_{i}" in p:
        w = np.asarray(p[f"dense_{i}"]["kernel"], np.float64)
        bn, st = p[f"bn_{i}"], s[f"bn_{i}"]
        g = np.asarray(bn["scale"], np.float64) / np.sqrt(np.asarray(st["var"], np.float64)
                                                          + BN_EPS)
        layers.append((w * g, np.asarray(bn["bias"], np.float64)
                       - np.asarray(st["mean"], np.float64) * g))
        i += 1
    layers.append((np.asarray(p["out"]["kernel"], np.float64),
                   np.asarray(p["out"]["bias"], np.float64)))
    if in_norm is not None:
        m, sd = np.asarray(in_norm.mean, np.float64), np.asarray(in_norm.std, np.float64)
        w, b = layers[0]
        layers[0] = (w / sd[:, None], b - (m / sd) @ w)
    if out_norm is not None:
        m, sd = np.asarray(out_norm.mean, np.float64), np.asarray(out_norm.std, np.float64)
        w, b = layers[-1]
        layers[-1] = (w * sd[None, :], b * sd + m)
    return [(w.astype(np.float32), b.astype(np.float32)) for w, b in layers]


def from_controller(ctrl) -> dict:
    """Exportable dict of a proprioceptive Controller ("estimator" or "end_to_end")."""
    if ctrl.kind not in ("estimator", "end_to_end"):
        raise ValueError(f"only proprioceptive controllers ('estimator', 'end_to_end') can "
                         f"be exported, got kind {ctrl.kind!r} (it reads the simulator's state)")
    out = dict(kind=ctrl.kind, action_space=ctrl.action_space, n_hist=int(ctrl.n_hist),
               hist_pool=int(ctrl.hist_pool), measured=bool(ctrl.measured),
               period=float(ctrl.period), gains=np.asarray(ctrl.gains, np.float32).tolist(),
               torque_limit=float(ctrl.env.torque_limit))
    if ctrl.kind == "estimator":
        e, p = ctrl.estimator, ctrl.policy
        out["stages"] = [fold_mlp(e.variables, e.in_norm, e.out_norm),
                         fold_mlp(p.variables, p.in_norm, p.out_norm)]
    else:
        n = ctrl.end_to_end
        v = n.variables
        sub = lambda k: {c: v[c][k] for c in ("params", "batch_stats")}  # noqa: E731
        # EndToEnd feeds the policy layers [latent, normalized phase]: the phase's
        # normalization (the input's last feature) folds into their first layer
        pol = fold_mlp(sub("policy"), None, n.out_norm)
        m, sd = float(n.in_norm.mean[-1]), float(n.in_norm.std[-1])
        w, b = pol[0]
        pol[0] = (np.concatenate([w[:-1], w[-1:] / sd]), b - w[-1] * m / sd)
        out["stages"] = [fold_mlp(sub("estimator"), n.in_norm, None), pol]
    return out


def save(exp: dict, path) -> Path:
    """Write an export atomically as one .npz: header JSON + the layer arrays."""
    path = Path(path)
    header = {k: exp[k] for k in exp if k != "stages"} | {
        "format": FORMAT, "layers": [len(s) for s in exp["stages"]]}
    arrays = {"header": np.frombuffer(json.dumps(header).encode(), np.uint8)}
    for i, stage in enumerate(exp["stages"]):
        for j, (w, b) in enumerate(stage):
            arrays[f"s{i}_w{j}"], arrays[f"s{i}_b{j}"] = w, b
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, path)
    return path


def load(path) -> NumpyController:
    """NumpyController from a saved export; clear errors for a missing or bad file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no exported controller (write one with "
                                "learning.export.save)")
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        header = json.loads(arrays.pop("header").tobytes().decode())
    except Exception as e:  # zipfile/json/key errors: all mean a damaged file
        raise ValueError(f"{path}: not a readable exported controller ({e!r})") from None
    if header.get("format") != FORMAT:
        raise ValueError(f"{path}: format {header.get('format')!r}, expected {FORMAT!r}")
    stages = [[(arrays[f"s{i}_w{j}"], arrays[f"s{i}_b{j}"]) for j in range(n)]
              for i, n in enumerate(header["layers"])]
    return NumpyController(header, stages)


class NumpyController:
    """The exported controller in numpy (float32), one robot, stateful history. step()
    works in preallocated buffers (about 30-40 µs on one laptop-class core, most of it
    the seven matrix-vector products)."""

    def __init__(self, header: dict, stages):
        self.kind, self.space = header["kind"], header["action_space"]
        self.n_hist = int(header["n_hist"])
        self.pool = int(header.get("hist_pool", 1))  # files from before: 1
        self.measured = bool(header.get("measured", False))  # files from before: False
        self.period = float(header["period"])
        self.kp, self.kd, self.kp_track, self.kd_track = (float(g) for g in header["gains"])
        self.limit = float(header["torque_limit"])
        self.stages = [[(np.ascontiguousarray(w, np.float32), np.asarray(b, np.float32))
                        for w, b in st] for st in stages]
        # inputs of the two stages: [history, phase] and [first stage's output, phase]
        self._x0 = np.zeros(self.n_hist * MEAS_DIM + 1, np.float32)
        # the raw measurements of the last n_hist * pool steps, oldest first
        self._raw = np.zeros((self.n_hist * self.pool, MEAS_DIM), np.float32)
        self._blocks = self._x0[:-1].reshape(self.n_hist, MEAS_DIM)  # a view of _x0
        self._x1 = np.zeros(self.stages[1][0][0].shape[0], np.float32)
        self._bufs = [[np.zeros(w.shape[1], np.float32) for w, _ in st] for st in self.stages]
        self._tau = np.zeros(12, np.float32)
        self._first = True
        self.estimate = np.zeros(STATE_DIM, np.float32)

    def reset(self) -> None:
        """Forget the measurement history (the next step fills it with its measurement)."""
        self._first = True

    @staticmethod
    def _chain(layers, bufs, x):
        for j, ((w, b), out) in enumerate(zip(layers, bufs)):
            np.dot(x, w, out=out)
            out += b
            if j + 1 < len(layers):
                np.maximum(out, 0.0, out=out)
            x = out
        return x

    def step(self, meas, phase) -> np.ndarray:
        """(30,) measurement [acc, gyro, q_joints, v_joints], () gait phase in [0, 1)
        -> (12,) joint torque (a view of an internal buffer: copy it to keep it)."""
        meas = np.asarray(meas, np.float32)
        if meas.shape != (MEAS_DIM,) or not np.isfinite(meas).all():
            raise ValueError(f"meas must be a finite ({MEAS_DIM},) array, got {meas.shape}")
        x0, x1, raw = self._x0, self._x1, self._raw
        if self._first:
            raw[:] = meas
            self._first = False
        else:
            raw[:-1] = raw[1:]
            raw[-1] = meas
        if self.pool == 1:
            self._blocks[:] = raw
        else:
            np.mean(raw.reshape(self.n_hist, self.pool, MEAS_DIM), axis=1, out=self._blocks)
        x0[-1] = x1[-1] = phase
        first = self._chain(self.stages[0], self._bufs[0], x0)
        if self.kind == "estimator" and self.measured:
            first[MEASURED_STATE] = meas[MEASURED_MEAS]
        x1[:-1] = first
        if self.kind == "estimator":
            self.estimate = first
        a = self._chain(self.stages[1], self._bufs[1], x1)
        q, v, tau = meas[6:18], meas[18:30], self._tau
        if self.space == "torque":
            tau[:] = a
        elif self.space == "pd":
            tau[:] = self.kp * (a - q) - self.kd * v
        else:
            tau[:] = a[:12] + self.kp_track * (a[12:24] - q) + self.kd_track * (a[24:] - v)
        return np.clip(tau, -self.limit, self.limit, out=tau)


__all__ = ["NumpyController", "fold_mlp", "from_controller", "load", "save"]
