"""Flax (linen) networks of the paper's Fig. 1 and section 4, and their inputs.

Notation:
    ns = 43      state (schema "state", section 3.3); the phase () is a separate input
    nm = 30      measurement per 1 ms step [acc, gyro, q_joints, v_joints]
    H  = n_hist  measurement steps stacked (default 10, i.e. the last 10 ms)
    na           action width (actions.action_dim: 12 torque / pd, 36 structured)
    policy     : [state, phase] (ns + 1 = 44)        -> 3 x 256 -> action (na)
    estimator  : [meas history, phase] (H nm + 1)    -> 2 x 256 -> state (ns)
    end_to_end : [meas history, phase] (H nm + 1)    -> 2 x 256 -> latent (ns, linear)
                 -> [latent, phase] (ns + 1)          -> 3 x 256 -> action (na)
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

NETWORKS: tuple[str, ...] = ("policy", "estimator", "end_to_end")
STATE_DIM, MEAS_DIM = 43, 30
# The part of the state that the sensors measure directly: the base angular velocity
# (gyro) and the joint positions and velocities (encoders), state[8:35] = meas[3:30].
MEASURED_STATE, MEASURED_MEAS = slice(8, 35), slice(3, 30)
POLICY_HIDDEN, ESTIMATOR_HIDDEN = (256, 256, 256), (256, 256)


def with_measured(estimate, meas):
    """The estimate (..., 43) with its measured components replaced by the (noisy)
    measurement (..., 30): an estimator need not guess what a sensor reads."""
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
    """(..., H nm + 1) -> (..., out_dim): estimator layers -> linear latent of width
    latent_dim -> concatenate the phase (the input's last entry) -> policy layers."""

    estimator_hidden: tuple[int, ...]
    policy_hidden: tuple[int, ...]
    out_dim: int
    latent_dim: int = STATE_DIM

    @nn.compact
    def __call__(self, x, train: bool = False):
        latent = MLP(self.estimator_hidden, self.latent_dim, name="estimator")(x, train)
        z = jnp.concatenate([latent, x[..., -1:]], axis=-1)
        return MLP(self.policy_hidden, self.out_dim, name="policy")(z, train)


def make_network(name: str, action_space: str = "pd", n_hist: int = 10,
                 policy_hidden: tuple[int, ...] = POLICY_HIDDEN,
                 estimator_hidden: tuple[int, ...] = ESTIMATOR_HIDDEN
                 ) -> tuple[nn.Module, int, int]:
    """(module, in_dim, out_dim) of a named network ("policy" | "estimator" |
    "end_to_end"). The action space sets out_dim of policy and end_to_end."""
    if name not in NETWORKS:
        raise ValueError(f"unknown network {name!r}; valid ones are {list(NETWORKS)}")
    if n_hist < 1:
        raise ValueError(f"n_hist must be >= 1, got {n_hist}")
    na = actions.action_dim(action_space)
    hist_in = n_hist * MEAS_DIM + 1
    if name == "policy":
        return MLP(tuple(policy_hidden), na), STATE_DIM + 1, na
    if name == "estimator":
        return MLP(tuple(estimator_hidden), STATE_DIM), hist_in, STATE_DIM
    return EndToEnd(tuple(estimator_hidden), tuple(policy_hidden), na), hist_in, na


def init_variables(net: nn.Module, in_dim: int, key) -> dict:
    """{"params", "batch_stats"} of a network for inputs (..., in_dim)."""
    return net.init(key, jnp.zeros((2, in_dim), jnp.float32), train=False)


def num_params(net: nn.Module, in_dim: int) -> int:
    """Number of trainable parameters (the "params" collection; BatchNorm's running
    statistics are not counted). Computed abstractly, no initialization is run."""
    shapes = jax.eval_shape(lambda k: init_variables(net, in_dim, k), jax.random.key(0))
    return int(sum(np.prod(a.shape) for a in jax.tree.leaves(shapes["params"])))


def measurement_history(meas, n_hist: int):
    """Stack the last n_hist measurements of every step, within each rollout.

    meas: (K, T, nm) -> (K, T, n_hist * nm); block j (of nm entries) at step t is the
    measurement of step max(t - (n_hist - 1 - j), 0): oldest first, the current step
    last, the first steps padded by repeating step 0. Works on numpy or jax arrays."""
    if meas.ndim != 3:
        raise ValueError(f"meas must be (K, T, nm), got {meas.shape}")
    if n_hist < 1:
        raise ValueError(f"n_hist must be >= 1, got {n_hist}")
    xp = jnp if isinstance(meas, jax.Array) else np
    t = meas.shape[1]
    idx = np.maximum(np.arange(t)[:, None] - np.arange(n_hist - 1, -1, -1)[None, :], 0)
    out = meas[:, idx.reshape(-1), :]  # (K, T * n_hist, nm)
    return xp.reshape(out, (meas.shape[0], t, n_hist * meas.shape[2]))


def init_history(meas0, n_hist: int):
    """Closed-loop history at the first step: (nm,) -> (n_hist * nm,), step 0 repeated
    (as measurement_history pads)."""
    return jnp.tile(meas0, n_hist)


def push_history(hist, meas):
    """Closed-loop update: drop the oldest block and append meas.
    hist (n_hist * nm,), meas (nm,) -> (n_hist * nm,)."""
    return jnp.concatenate([hist[meas.shape[-1]:], meas])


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

    def __call__(self, x):
        z = self.net.apply(self.variables, self.in_norm.apply(x), train=False)
        return self.out_norm.invert(z)


def apply(predictor: Predictor, x):
    """Pure eval-mode inference: (..., in_dim) -> (..., out_dim), raw units."""
    return predictor(x)
