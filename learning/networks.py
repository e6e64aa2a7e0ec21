"""Flax (linen) networks of the paper's Fig. 1 and section 4, and their inputs.

Notation:
    ns = 43      state (schema "state", section 3.3); the phase () is a separate input
    nm = 33      measurement per 1 ms step [acc, gyro, q_joints, v_joints, up]
    H  = n_hist  measurement blocks stacked (default 10, i.e. the last 10 ms)
    Q  = pool    1 ms steps averaged into each block (default 1): the history spans H Q ms
    na           action width (actions.action_dim: 12 torque / pd, 36 structured)
    policy     : [state, phase] (ns + 1 = 44)        -> 3 x 256 -> action (na)
    estimator  : [meas history, phase] (H nm + 1)    -> 2 x 256 -> state (ns)
    end_to_end : [meas history, phase] (H nm + 1)    -> 2 x 256 -> latent (ns, linear)
                 -> [latent, phase] (ns + 1)          -> 3 x 256 -> action (na)
With phase_encoding "circle" (beyond the paper) the phase enters as [sin 2 pi phase,
cos 2 pi phase] (phase_features: one more input), continuous where the phase wraps
from 1 to 0; the raw inputs above stay as they are (the Predictor maps them).
Every hidden layer is Dense (no bias) -> BatchNorm -> ReLU (the paper: "all the layers are batch
normalized"); the output layer is a plain Dense. Inputs and outputs are normalized
(learning.normalize); `Predictor` wraps a trained network with both normalizers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn
from flax import struct

from learning import actions
from learning.normalize import Normalizer
from mjx_solo.sensors import N_MEAS

NETWORKS: tuple[str, ...] = ("policy", "estimator", "end_to_end")
STATE_DIM, MEAS_DIM = 43, N_MEAS
# The part of the state that the sensors measure directly: the base angular velocity
# (gyro) and the joint positions and velocities (encoders), state[8:35] = meas[3:30].
MEASURED_STATE, MEASURED_MEAS = slice(8, 35), slice(3, 30)
POLICY_HIDDEN, ESTIMATOR_HIDDEN = (256, 256, 256), (256, 256)


PHASE_ENCODINGS = ("linear", "circle")


def phase_dim(encoding: str) -> int:
    """Network inputs the phase takes: 1 ("linear", the paper) or 2 ("circle")."""
    if encoding not in PHASE_ENCODINGS:
        raise ValueError(f"unknown phase encoding {encoding!r}; valid ones are "
                         f"{list(PHASE_ENCODINGS)}")
    return 1 if encoding == "linear" else 2


def phase_features(x, encoding: str):
    """Raw inputs (..., d + 1), the phase last, -> the network's (..., d + phase_dim):
    as they are ("linear"), or the phase replaced by [sin 2 pi phase, cos 2 pi phase]
    ("circle"). numpy or jax arrays."""
    if phase_dim(encoding) == 1:
        return x
    xp = jnp if isinstance(x, jax.Array) else np
    a = 2 * np.pi * x[..., -1:]
    return xp.concatenate([x[..., :-1], xp.sin(a), xp.cos(a)], axis=-1)


def with_measured(estimate, meas):
    """The estimate (..., 43) with its measured components replaced by the (noisy)
    measurement (..., 33): an estimator need not guess what a sensor reads."""
    return estimate.at[..., MEASURED_STATE].set(meas[..., MEASURED_MEAS])


class MLP(nn.Module):
    """(..., d_in) -> (..., out_dim); layers dense_i -> bn_i -> relu, then dense "out"."""

    hidden: tuple[int, ...]
    out_dim: int
    bn_momentum: float = 0.9  # running-average decay (PyTorch's momentum 0.1)

    @nn.compact
    def __call__(self, x, train: bool = False):
        for i, width in enumerate(self.hidden):
            # no bias: BatchNorm removes it (its gradient is zero, and Adam would turn
            # the round-off in it into lr-sized random steps); BatchNorm's shift replaces it
            x = nn.Dense(width, use_bias=False, name=f"dense_{i}")(x)
            x = nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum,
                             name=f"bn_{i}")(x)
            x = nn.relu(x)
        return nn.Dense(self.out_dim, name="out")(x)


class EndToEnd(nn.Module):
    """(..., H nm + p) -> (..., out_dim): estimator layers -> linear latent of width
    latent_dim -> concatenate the phase (the input's last p = phase_dim entries) ->
    policy layers."""

    estimator_hidden: tuple[int, ...]
    policy_hidden: tuple[int, ...]
    out_dim: int
    latent_dim: int = STATE_DIM
    bn_momentum: float = 0.9
    phase_dim: int = 1

    @nn.compact
    def __call__(self, x, train: bool = False):
        m = self.bn_momentum
        latent = MLP(self.estimator_hidden, self.latent_dim, m, name="estimator")(x, train)
        z = jnp.concatenate([latent, x[..., -self.phase_dim:]], axis=-1)
        return MLP(self.policy_hidden, self.out_dim, m, name="policy")(z, train)


def make_network(name: str, action_space: str = "pd", n_hist: int = 10,
                 policy_hidden: tuple[int, ...] = POLICY_HIDDEN,
                 estimator_hidden: tuple[int, ...] = ESTIMATOR_HIDDEN,
                 phase_encoding: str = "linear") -> tuple[nn.Module, int, int]:
    """(module, in_dim, out_dim) of a named network ("policy" | "estimator" |
    "end_to_end"). The action space sets out_dim of policy and end_to_end; in_dim is
    the width after phase_features."""
    if name not in NETWORKS:
        raise ValueError(f"unknown network {name!r}; valid ones are {list(NETWORKS)}")
    if n_hist < 1:
        raise ValueError(f"n_hist must be >= 1, got {n_hist}")
    na, p = actions.action_dim(action_space), phase_dim(phase_encoding)
    hist_in = n_hist * MEAS_DIM + p
    if name == "policy":
        return MLP(tuple(policy_hidden), na), STATE_DIM + p, na
    if name == "estimator":
        return MLP(tuple(estimator_hidden), STATE_DIM), hist_in, STATE_DIM
    return (EndToEnd(tuple(estimator_hidden), tuple(policy_hidden), na, phase_dim=p),
            hist_in, na)


def init_variables(net: nn.Module, in_dim: int, key) -> dict:
    """{"params", "batch_stats"} of a network for inputs (..., in_dim)."""
    return net.init(key, jnp.zeros((2, in_dim), jnp.float32), train=False)


def num_params(net: nn.Module, in_dim: int) -> int:
    """Number of trainable parameters (the "params" collection; BatchNorm's running
    statistics are not counted). Computed abstractly, no initialization is run."""
    shapes = jax.eval_shape(lambda k: init_variables(net, in_dim, k), jax.random.key(0))
    return int(sum(np.prod(a.shape) for a in jax.tree.leaves(shapes["params"])))


def _check_history(n_hist: int, pool: int) -> None:
    if n_hist < 1 or pool < 1:
        raise ValueError(f"n_hist and pool must be >= 1, got {n_hist}, {pool}")


def measurement_history(meas, n_hist: int, pool: int = 1):
    """Stack the last n_hist blocks of pool measurements of every step, within each rollout.

    meas: (K, T, nm) -> (K, T, n_hist * nm); block j (of nm entries) at step t is the mean
    of the measurements of steps t - pool (n_hist - j) + 1 ... t - pool (n_hist - 1 - j)
    (pool 1: the measurement of step t - (n_hist - 1 - j)): oldest first, the current
    step in the last, the steps before 0 padded by repeating step 0. Averaging before
    decimating keeps a long history (e.g. a gait cycle) at the width of a short one
    without aliasing the accelerometer's impacts: a block's mean acceleration is the
    velocity change over it. Works on numpy or jax arrays (pool > 1: numpy sums in
    float64)."""
    if meas.ndim != 3:
        raise ValueError(f"meas must be (K, T, nm), got {meas.shape}")
    _check_history(n_hist, pool)
    xp = jnp if isinstance(meas, jax.Array) else np
    k, t, nm = meas.shape
    ends = np.arange(t)[:, None] - pool * np.arange(n_hist - 1, -1, -1)[None, :]  # (T, H)
    if pool == 1:
        out = meas[:, np.maximum(ends, 0).reshape(-1), :]  # (K, T * H, nm)
        return xp.reshape(out, (k, t, n_hist * nm))
    # sums over windows (end - pool, end] of the padded sequence, from cumulative sums:
    # c[i] = sum of padded steps before padded index i, padded index = step + pad
    pad = pool * n_hist - 1
    acc = np.float64 if xp is np else jnp.float32
    c = xp.cumsum(xp.concatenate([xp.zeros((k, 1, nm), acc),
                                  xp.repeat(meas[:, :1].astype(acc), pad, 1),
                                  meas.astype(acc)], 1), 1)
    hi = (ends + pad + 1).reshape(-1)
    out = (c[:, hi, :] - c[:, hi - pool, :]) / pool
    return xp.reshape(out, (k, t, n_hist * nm)).astype(meas.dtype)


def init_history(meas0, n_hist: int, pool: int = 1):
    """Closed-loop raw buffer at the first step: (nm,) -> (n_hist * pool * nm,), step 0
    repeated (as measurement_history pads)."""
    _check_history(n_hist, pool)
    return jnp.tile(meas0, n_hist * pool)


def push_history(hist, meas):
    """Closed-loop update of the raw buffer: drop the oldest step and append meas.
    hist (L * nm,), meas (nm,) -> (L * nm,)."""
    return jnp.concatenate([hist[meas.shape[-1]:], meas])


def history_features(hist, n_hist: int, pool: int = 1):
    """The network's history input from the closed-loop raw buffer: (n_hist * pool * nm,)
    -> (n_hist * nm,), the mean of each block of pool steps (pool 1: the buffer itself),
    equal to measurement_history's row of the same step."""
    if pool == 1:
        return hist
    return jnp.mean(jnp.reshape(hist, (n_hist, pool, -1)), axis=1).reshape(-1)


@struct.dataclass
class Predictor:
    """A trained network in eval mode with its normalizers; pure and jittable.

    predictor(x): raw input (..., in_dim) -> raw output (..., out_dim), e.g. for one
    robot (44,) -> (12,). Use `jax.jit(apply)` (or jit(lambda p, x: p(x))) in the
    closed-loop evaluator. Estimator + policy compose as
    state = est([hist, phase]); action = pol([state, phase])."""

    net: nn.Module = struct.field(pytree_node=False)
    variables: dict
    in_norm: Normalizer
    out_norm: Normalizer
    # estimator / end_to_end: steps averaged into each block of the history input
    # (measurement_history's pool; what the input width does not tell)
    hist_pool: int = struct.field(pytree_node=False, default=1)
    # how the raw input's phase reaches the network (phase_features)
    phase_encoding: str = struct.field(pytree_node=False, default="linear")

    @property
    def in_dim(self) -> int:
        """Width of the raw input [..., phase] (the network's is phase_dim - 1 more)."""
        return self.in_norm.dim - phase_dim(self.phase_encoding) + 1

    def __call__(self, x):
        x = phase_features(x, self.phase_encoding)
        z = self.net.apply(self.variables, self.in_norm.apply(x), train=False)
        return self.out_norm.invert(z)


def apply(predictor: Predictor, x):
    """Pure eval-mode inference: (..., in_dim) -> (..., out_dim), raw units."""
    return predictor(x)
