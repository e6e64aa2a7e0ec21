"""Deployment export: a trained controller as plain affine layers for a robot's computer.

A network in eval mode is a chain of affine maps and ReLUs: each hidden layer
Dense (no bias) -> BatchNorm (running statistics) -> ReLU folds into one affine layer
    W' = W diag(g),  b' = beta - mu g,  g = gamma / sqrt(var + eps),
the input normalization (x - m) / s into the first layer and the output's z s' + m'
into the last. So the exported file needs nothing but numpy (or a few lines of C):

    exp = export.from_controller(ctrl)          # learning.controllers.Controller
    export.save(exp, "trot_pd.npz")             # atomic; one .npz with a JSON header
    pol = export.load("trot_pd.npz")            # NumpyController
    tau = pol.step(meas, phase)                 # (33,) measurement, () phase -> (12,)

`NumpyController.step` keeps the measurement history itself (the same rule as the
closed-loop evaluator: first step repeated, then a sliding window) and applies the
action space's torque law (eq. 3 or 4) with the exported gains, clipped to the limit.
Only the proprioceptive kinds ("estimator": estimator then policy, "end_to_end") are
exported: a "state" controller needs the simulator's ground truth.
"""

from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path

import numpy as np

from learning.networks import MEAS_DIM, MEASURED_MEAS, MEASURED_STATE, phase_dim

FORMAT = "sensorloco-controller-v2"  # v2: 33-channel measurements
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
        out["phase_encodings"] = [e.phase_encoding, p.phase_encoding]
    else:
        n = ctrl.end_to_end
        v = n.variables
        sub = lambda k: {c: v[c][k] for c in ("params", "batch_stats")}  # noqa: E731
        # EndToEnd feeds the policy layers [latent, normalized phase features]: the
        # phase's normalization (the input's last k features) folds into their first layer
        k = phase_dim(n.phase_encoding)
        pol = fold_mlp(sub("policy"), None, n.out_norm)
        m = np.asarray(n.in_norm.mean[-k:], np.float64)
        sd = np.asarray(n.in_norm.std[-k:], np.float64)
        w, b = (np.asarray(a, np.float64) for a in pol[0])
        pol[0] = (np.concatenate([w[:-k], w[-k:] / sd[:, None]]).astype(np.float32),
                  (b - (m / sd) @ w[-k:]).astype(np.float32))
        out["stages"] = [fold_mlp(sub("estimator"), n.in_norm, None), pol]
        out["phase_encodings"] = [n.phase_encoding, n.phase_encoding]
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
    works in preallocated buffers; each layer's bias is folded into its weights as one
    more input row (every input buffer ends in a constant 1), so a layer costs one
    matrix-vector product and, between layers, one ReLU in place. A pooled history keeps
    running block sums, so its cost does not grow with the pool. Most of the time is the
    seven products (measured times: README, Learning)."""

    RESUM_EVERY = 100_000  # steps between exact re-summations of the pooled running sums

    def __init__(self, header: dict, stages):
        self.kind, self.space = header["kind"], header["action_space"]
        self.n_hist = int(header["n_hist"])
        self.pool = int(header.get("hist_pool", 1))  # files from before: 1
        self.measured = bool(header.get("measured", False))  # files from before: False
        self.period = float(header["period"])
        self.kp, self.kd, self.kp_track, self.kd_track = (float(g) for g in header["gains"])
        self.limit = float(header["torque_limit"])
        # each stage's phase input: "linear" (the phase) or "circle" (its sin and cos)
        self.phase_encodings = list(header.get("phase_encodings", ["linear", "linear"]))
        k0, k1 = self._k = [phase_dim(e) for e in self.phase_encodings]
        self._w = [[np.ascontiguousarray(np.vstack([w, np.reshape(b, (1, -1))]), np.float32)
                    for w, b in st] for st in stages]  # [W; b]: (d_in + 1, d_out)
        # inputs of the two stages: [history, phase features, 1] and [first stage's
        # output, phase features, 1]
        self._x0 = np.zeros(self.n_hist * MEAS_DIM + k0 + 1, np.float32)
        self._blocks = self._x0[:-1 - k0].reshape(self.n_hist, MEAS_DIM)  # a view of _x0
        self._x1 = np.zeros(self._w[1][0].shape[0], np.float32)
        # hidden buffers [h, 1]; the first stage writes its output into _x1, the second
        # into _a
        self._hidden = [[np.zeros(w.shape[1] + 1, np.float32) for w in st[:-1]]
                        for st in self._w]
        for st in self._hidden:
            for buf in st:
                buf[-1] = 1.0
        self._x0[-1] = self._x1[-1] = 1.0
        self._first_out = self._x1[:-1 - k1]
        self._a = np.zeros(self._w[1][-1].shape[1], np.float32)
        self._tau, self._tmp = np.zeros(12, np.float32), np.zeros(12, np.float32)
        n, P = self.n_hist, self.pool
        if P == 1:  # the raw window is the input itself: slid in place, oldest first
            self._raw = self._blocks
        else:
            # a ring of the last n * P measurements (_head: the oldest) and each block's
            # running sum in float64, so that a step costs O(n) instead of O(n P): the
            # window slides by one, so block j loses its oldest sample (logical index
            # j P) and gains the next block's oldest ((j + 1) P; the new one for the last).
            # The ring is float64 too (exact copies of the float32 measurements), so
            # that the updates mix no dtypes.
            L = n * P
            self._raw = np.zeros((L, MEAS_DIM), np.float64)
            self._sums = np.zeros((n, MEAS_DIM), np.float64)
            k = (np.arange(L)[:, None] + P * np.arange(n + 1)[None, :]) % L
            self._out_idx, self._in_idx = k[:, :-1].copy(), k[:, 1:].copy()
            self._head, self._since = 0, 0
        self._first = True
        # the estimator's state estimate (a view of the second stage's input)
        self.estimate = self._first_out if self.kind == "estimator" else None

    def reset(self) -> None:
        """Forget the measurement history (the next step fills it with its measurement)."""
        self._first = True

    def _push_pooled(self, meas) -> None:
        """Slide the pooled history by one measurement; the block means go to _blocks."""
        raw, sums, P = self._raw, self._sums, self.pool
        if self._first or self._since >= self.RESUM_EVERY:
            if self._first:
                raw[:] = meas
                self._head, self._first = 0, False
            else:  # bound the round-off the running sums gather over a long run
                raw[:] = np.roll(raw, -self._head, axis=0)
                self._head = 0
            sums[:] = raw.reshape(self.n_hist, P, MEAS_DIM).sum(axis=1, dtype=np.float64)
            self._since = 0
        h = self._head
        leaving = raw[self._out_idx[h]]  # each block's oldest (a copy: fancy indexing)
        raw[h] = meas  # the oldest slot takes the newest measurement
        sums += raw[self._in_idx[h]]  # each block's new sample
        sums -= leaving
        self._head = h + 1 if h + 1 < raw.shape[0] else 0
        self._since += 1
        np.multiply(sums, 1.0 / P, out=self._blocks)

    @staticmethod
    def _chain(weights, hidden, x, out):
        """[x, 1] -> ReLU layers (into hidden[j][:-1]) -> the affine last layer into out."""
        for w, buf in zip(weights[:-1], hidden):
            h = buf[:-1]
            np.dot(x, w, out=h)
            np.maximum(h, 0.0, out=h)
            x = buf
        np.dot(x, weights[-1], out=out)
        return out

    def step(self, meas, phase) -> np.ndarray:
        """(33,) measurement [acc, gyro, q_joints, v_joints, up], () gait phase in [0, 1)
        -> (12,) joint torque (a view of an internal buffer: copy it to keep it)."""
        meas = np.asarray(meas, np.float32)
        if meas.shape != (MEAS_DIM,) or not math.isfinite(meas.sum()):
            raise ValueError(f"meas must be a finite ({MEAS_DIM},) array, got {meas.shape}")
        x0, x1, raw = self._x0, self._x1, self._raw
        if self.pool == 1:
            if self._first:
                raw[:] = meas
                self._first = False
            else:
                raw[:-1] = raw[1:]
                raw[-1] = meas
        else:
            self._push_pooled(meas)
        x0[-2] = x1[-2] = phase
        if 2 in self._k:  # float32 sin and cos, as the C controller and the networks do
            a = np.float32(2.0 * math.pi) * np.float32(phase)
            for x, k in ((x0, self._k[0]), (x1, self._k[1])):
                if k == 2:
                    x[-3], x[-2] = np.sin(a), np.cos(a)
        first = self._chain(self._w[0], self._hidden[0], x0, self._first_out)
        if self.kind == "estimator" and self.measured:
            first[MEASURED_STATE] = meas[MEASURED_MEAS]
        a = self._chain(self._w[1], self._hidden[1], x1, self._a)
        q, v, tau, tmp = meas[6:18], meas[18:30], self._tau, self._tmp
        if self.space == "torque":
            tau[:] = a
        elif self.space == "pd":  # kp (a - q) - kd v
            np.subtract(a, q, out=tau)
            tau *= self.kp
            np.multiply(v, self.kd, out=tmp)
            tau -= tmp
        else:  # tau_ff + kp (q_d - q) + kd (v_d - v)
            np.subtract(a[12:24], q, out=tau)
            tau *= self.kp_track
            np.subtract(a[24:], v, out=tmp)
            tmp *= self.kd_track
            tau += tmp
            tau += a[:12]
        np.minimum(tau, self.limit, out=tau)
        return np.maximum(tau, -self.limit, out=tau)


__all__ = ["NumpyController", "fold_mlp", "from_controller", "load", "save"]
