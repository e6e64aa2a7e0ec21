"""Supervised training (behaviour cloning, section 3 and 4): L1 loss on normalized
targets, Adam, batch 64, 500 epochs, several seeds at once.

Notation:
    K rollouts of T steps (schema); train/test split BY ROLLOUT (split_rollouts)
    N = K_train T training samples, M = K_test T test samples, B batch size,
    nb = N // B minibatches per epoch (the last incomplete one is dropped)
    S seeds trained at once: every array of the training state has a leading (S,) axis
    x (.., d_in) inputs, y (.., d_out) targets, both normalized by the training split's
    Normalizers (networks.py gives d_in, d_out for each network)
One epoch = one jitted lax.scan over the nb minibatches (shuffled with a key derived from
(seed, epoch)), vmapped over the S seeds, followed by the test loss (eval mode, L1 on
normalized targets). Checkpoints (orbax) every `checkpoint_every` epochs in
out_dir/ckpt with config.json, normalizers.json and curves.json beside them; running
again with the same out_dir resumes at the next epoch and gives the same parameters.
"""

from __future__ import annotations

import functools
import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import struct
from tqdm import tqdm

from learning import actions, networks, schema
from learning.normalize import Normalizer
from mjx_solo.env import STATE_VERSION


@dataclass(frozen=True)
class TrainConfig:
    """Resolved training configuration (written as config.json beside checkpoints).
    lr: the paper gives none; 1e-3 is Adam's usual default. test_fraction: not in the
    paper either. seed sets init and shuffling; split_seed the train/test split."""

    network: str = "policy"  # "policy" | "estimator" | "end_to_end"
    action_space: str = "pd"  # "torque" | "structured" | "pd" (unused by the estimator)
    batch_size: int = 64
    epochs: int = 500
    lr: float = 1e-3
    seed: int = 0
    split_seed: int = 0
    test_fraction: float = 0.1
    n_hist: int = 10
    # estimator / end_to_end: 1 ms steps averaged into each of the n_hist history blocks
    # (networks.measurement_history): the history spans n_hist * hist_pool ms
    hist_pool: int = 1
    policy_hidden: tuple[int, ...] = networks.POLICY_HIDDEN
    estimator_hidden: tuple[int, ...] = networks.ESTIMATOR_HIDDEN
    checkpoint_every: int = 10
    eval_chunk: int = 4096
    unroll: int = 1  # lax.scan unroll of an epoch's minibatch loop: speed only (GPU)
    state_version: int = STATE_VERSION  # layout of the state it was trained on
    # std of Gaussian noise added to the normalized inputs of each training minibatch
    # (not to the phase, the last input, which comes from the clock), in units of the
    # data's std: robustness to the estimator's and the sensors' errors. 0: none.
    input_noise: float = 0.0
    # the first start_window_ms 1 ms steps of every training rollout appear
    # start_oversample times in each epoch (1: once, as every other step). At a
    # rollout's start the history is padded with its first measurement
    # (networks.measurement_history), so an estimator with a long history errs most
    # there (README, Learning) while those steps are a few % of the data.
    start_oversample: int = 1
    start_window_ms: int = 300
    # learning rate over the run: "constant" (lr throughout, the paper's unstated
    # default) or "cosine" (lr * (1 + cos(pi e / epochs)) / 2 in epoch e = 0..epochs-1):
    # the last epochs take small steps, so the final weights are not one noisy Adam
    # iterate. A resumed cosine run asked for more epochs continues on the new schedule.
    lr_schedule: str = "constant"
    # at the run's last epoch, also save batch-norm statistics recomputed over the whole
    # training split (precise_batch_stats: one pass, the inputs with input_noise, as the
    # layers saw them) beside the running averages (momentum 0.9: about the last ten
    # minibatches, so they move from epoch to epoch); load() then returns them. The
    # training state itself is untouched: a resumed run goes on as if never stopped.
    precise_bn: bool = False
    # policy only, beyond the paper: an estimator run directory. Its estimates of the
    # state from each rollout's own measurements (at the rollout's start from the padded
    # history, as in closed loop) form a second copy of every rollout as policy input,
    # beside the true state, with the same targets and the same split
    # (with_estimated_states): the policy learns the errors of the estimator it will
    # run with. "": the true state only (the paper).
    state_from: str = ""
    # estimator / end_to_end, beyond the paper: cold starts inside the data. Each training
    # rollout adds this many windows of start_window_ms steps that begin at steps drawn
    # uniformly from it (fixed by split_seed), their history padded from the window's
    # first measurement as at a closed-loop start (restart_windows). Start transients
    # are otherwise one per rollout (start_oversample repeats the same ones). 0: none.
    start_restarts: int = 0
    # how the phase enters the network (networks.phase_features), beyond the paper:
    # "linear" (the paper: the phase in [0, 1) as one input) or "circle" ([sin, cos] of
    # 2 pi phase: no jump where the phase wraps from 1 to 0).
    phase_encoding: str = "linear"
    # policy only, beyond the paper: inside each 3-vector of the state input (base linear
    # velocity, base angular velocity: VECTOR_GROUPS) no component's input std below this
    # fraction of the vector's largest (Normalizer.floor_within). Bound's sideways
    # velocity has std 2 mm/s beside 9 cm/s forward: without a floor a 5 cm/s drift
    # reaches the policy as 24 std, where no training sample is (experiments.state_drift);
    # input_noise, in these stds, widens with it. On jump in place the vertical velocity
    # sets the floor and the horizontal feedback it needs is scaled down (README).
    # 0: none (the paper).
    vector_floor: float = 0.0
    # The same floor inside the yaw-free orientation quaternion's x, y, z (policy only):
    # on trot its pitch (y) and second-order z vary 6x and 20x less than its roll (x), so
    # an estimator's closed-loop error of a few hundredths of a degree in them reaches the
    # policy as several stds (experiments.estimator_ablation: the true orientation in
    # place of the estimate lifts two trot pairs from 85.7% / 98.0% to 98.0% / 100%).
    # 0: none (the paper).
    orientation_floor: float = 0.0

    def __post_init__(self):
        networks.make_network(self.network, self.action_space, self.n_hist,
                              phase_encoding=self.phase_encoding)  # names
        if self.hist_pool < 1 or (self.network == "policy" and self.hist_pool != 1):
            raise ValueError(f"TrainConfig.hist_pool must be >= 1, and 1 for a policy (its "
                             f"input is the state, not a history), got {self.hist_pool}")
        for name in ("batch_size", "epochs", "checkpoint_every", "eval_chunk", "unroll",
                     "start_oversample", "start_window_ms"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"TrainConfig.lr_schedule must be one of {LR_SCHEDULES}, got "
                             f"{self.lr_schedule!r}")
        if self.start_restarts < 0 or (self.start_restarts and self.network == "policy"):
            raise ValueError(f"TrainConfig.start_restarts must be >= 0, and 0 for a policy "
                             f"(its input has no history to restart), got "
                             f"{self.start_restarts}")
        if self.state_from and self.network != "policy":
            raise ValueError(f"TrainConfig.state_from (an estimator's states as input) is "
                             f"for a policy, not a {self.network} network")
        if not self.input_noise >= 0:
            raise ValueError(f"TrainConfig.input_noise must be >= 0, got {self.input_noise}")
        for name in ("vector_floor", "orientation_floor"):
            v = getattr(self, name)
            if not 0 <= v <= 1 or (v and self.network != "policy"):
                raise ValueError(f"TrainConfig.{name} must be in [0, 1], and 0 for a "
                                 f"{self.network} network (it floors the state input of a "
                                 f"policy), got {v}")
        if not 0 < self.test_fraction < 1 or not self.lr > 0:
            raise ValueError(f"need 0 < test_fraction < 1 and lr > 0, got "
                             f"{self.test_fraction}, {self.lr}")
        object.__setattr__(self, "policy_hidden", tuple(self.policy_hidden))
        object.__setattr__(self, "estimator_hidden", tuple(self.estimator_hidden))

    def network_module(self):
        """(module, d_in, d_out) of networks.make_network."""
        return networks.make_network(self.network, self.action_space, self.n_hist,
                                     self.policy_hidden, self.estimator_hidden,
                                     self.phase_encoding)

    @property
    def phase_dim(self) -> int:
        """The network inputs the phase takes (the last ones)."""
        return networks.phase_dim(self.phase_encoding)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> TrainConfig:
        return cls(**{"state_version": 1, **d})  # runs from before the field: layout 1


LR_SCHEDULES = ("constant", "cosine")
# the state's 3-vectors (mjx_solo.env.SoloEnv.state_vector): base linear velocity and
# base angular velocity, base frame (TrainConfig.vector_floor)
VECTOR_GROUPS = ((5, 6, 7), (8, 9, 10))
# the x, y, z of the yaw-free base orientation quaternion wxyz at [1:5]
# (TrainConfig.orientation_floor)
ORIENTATION_GROUPS = ((2, 3, 4),)


def lr_scale(schedule: str, epoch: int, epochs: int) -> float:
    """Factor on the learning rate in epoch (0-based) of a run of epochs (TrainConfig
    .lr_schedule): 1 for "constant"; cosine from 1 at epoch 0 towards 0 at epochs."""
    if schedule == "constant":
        return 1.0
    if schedule == "cosine":
        return 0.5 * (1.0 + math.cos(math.pi * min(epoch, epochs) / epochs))
    raise ValueError(f"unknown lr_schedule {schedule!r}, expected one of {LR_SCHEDULES}")


class StaleRunError(ValueError):
    """A run trained on another layout of the state than mjx_solo.env.state_vector's."""


def split_rollouts(n_rollouts: int, test_fraction: float, seed: int):
    """Deterministic split of rollout indices: (train_idx, test_idx), sorted int arrays,
    disjoint, covering range(n_rollouts); at least one rollout in each."""
    if n_rollouts < 2:
        raise ValueError(f"need at least 2 rollouts to split train/test, got {n_rollouts}")
    n_test = min(max(1, round(test_fraction * n_rollouts)), n_rollouts - 1)
    perm = np.random.default_rng(seed).permutation(n_rollouts)
    return np.sort(perm[n_test:]), np.sort(perm[:n_test])


def split_groups(sizes, test_fraction: float, seed: int):
    """split_rollouts of each group of consecutive rollouts (e.g. the datasets of an
    aggregate, learning.dagger), concatenated: a group's split does not change when
    another group is appended. One group: split_rollouts itself."""
    tr, te, off = [], [], 0
    for n in sizes:
        a, b = split_rollouts(int(n), test_fraction, seed)
        tr.append(a + off)
        te.append(b + off)
        off += int(n)
    return np.concatenate(tr), np.concatenate(te)


def inputs_targets(config: TrainConfig, arrays: dict):
    """Raw network inputs and targets of a schema dataset: x (K, T, d_in), y (K, T, d_out).
    policy: [state, phase] -> action; estimator: [meas history, phase] -> state;
    end_to_end: [meas history, phase] -> action."""
    schema.check_arrays(arrays)
    phase = arrays["phase"][..., None]
    if config.network == "policy":
        x = np.concatenate([arrays["state"], phase], -1)
    else:
        x = np.concatenate([networks.measurement_history(arrays["meas"], config.n_hist,
                                                         config.hist_pool),
                            phase], -1)
    y = arrays["state"] if config.network == "estimator" else \
        actions.targets(arrays, config.action_space)
    return x.astype(np.float32), np.asarray(y, np.float32)


def with_estimated_states(arrays: dict, groups, estimator, chunk: int = 64):
    """(arrays', groups') for TrainConfig.state_from: the rollouts twice, first as they
    are, then with "state" replaced by the estimator's output from their own measurement
    history (float32; every other field, the targets among them, unchanged). groups'
    is groups twice, so split_groups splits the copy exactly as the original: a rollout
    and its copy are on the same side, and the test rollouts' estimates come from an
    estimator that has not seen them if it was trained on this data with the same
    split_seed. estimator: a TrainResult of an estimator network (seed 0's) or a run
    directory; chunk: rollouts per batched call."""
    if not isinstance(estimator, TrainResult):
        estimator = load(estimator)
    if estimator.config.network != "estimator":
        raise ValueError(f"state_from needs an estimator run, got a "
                         f"{estimator.config.network} network")
    k = schema.check_arrays(arrays)[0]
    groups = [k] if groups is None else [int(g) for g in groups]
    x = inputs_targets(estimator.config, arrays)[0]  # (K, T, d_in)
    pred, fn = estimator.predictor(0), jax.jit(networks.apply)
    est = np.concatenate([np.asarray(fn(pred, jnp.asarray(x[i:i + chunk])))
                          for i in range(0, k, chunk)]).astype(np.float32)
    if est.shape != arrays["state"].shape:
        raise ValueError(f"the estimator gives states {est.shape[2:]}, the dataset holds "
                         f"{arrays['state'].shape[2:]}")
    out = {f: np.concatenate([a, est if f == "state" else a]) for f, a in arrays.items()}
    return out, groups + groups


def restart_windows(arrays: dict, rollouts, n: int, window: int, seed: int) -> dict:
    """TrainConfig.start_restarts' data: for each of the rollouts (indices), n windows of
    `window` steps starting at steps drawn uniformly from 1 .. T - window (numpy
    Generator(seed)), as rollouts of their own (len(rollouts) n, window, ...): every
    per-step field sliced, the per-rollout fields repeated. inputs_targets of them pads
    each window's history from its first step, as a closed-loop start does."""
    t = schema.check_arrays(arrays)[1]
    window = min(window, t - 1)
    if window < 1:
        raise ValueError(f"rollouts of {t} steps are too short for restarts")
    rollouts = np.asarray(rollouts)
    start = np.random.default_rng(seed).integers(1, t - window + 1, (len(rollouts), n))
    steps = start[..., None] + np.arange(window)  # (Kr, n, w)
    out = {}
    for f, a in arrays.items():
        if f in schema.STEP_FIELDS:
            b = a[rollouts[:, None, None], steps]
            out[f] = b.reshape(-1, window, *a.shape[2:])
        else:
            out[f] = np.repeat(a[rollouts], n, 0)
    return out


@struct.dataclass
class Data:
    """Normalized samples: x_train (N, d_in), y_train (N, d_out); the test split padded
    to chunks: x_test (nc, C, d_in), y_test (nc, C, d_out), mask (nc, C)."""

    x_train: jax.Array
    y_train: jax.Array
    x_test: jax.Array
    y_test: jax.Array
    mask: jax.Array


def prepare(config: TrainConfig, arrays: dict, norms=None, groups=None, check_norms=True):
    """(Data, in_norm, out_norm, train_idx, test_idx). The normalizers are fit on the
    training rollouts only, unless given (norms=(in_norm, out_norm): on resume, checked
    to be those of this data; with check_norms=False, as for a fine-tune, used as they
    are). groups: rollouts per dataset of an aggregate (split_groups; default one)."""
    if config.state_from:
        arrays, groups = with_estimated_states(arrays, groups, config.state_from)
    x, y = inputs_targets(config, arrays)
    x = networks.phase_features(x, config.phase_encoding)
    groups = [x.shape[0]] if groups is None else [int(g) for g in groups]
    if sum(groups) != x.shape[0]:
        raise ValueError(f"groups {groups} do not add up to the {x.shape[0]} rollouts")
    tr, te = split_groups(groups, config.test_fraction, config.split_seed)
    in_n, out_n = Normalizer.fit(x[tr]), Normalizer.fit(y[tr])
    if config.vector_floor:
        in_n = in_n.floor_within(VECTOR_GROUPS, config.vector_floor)
    if config.orientation_floor:
        in_n = in_n.floor_within(ORIENTATION_GROUPS, config.orientation_floor)
    if norms is not None and not check_norms:
        in_n, out_n = norms
    elif norms is not None:  # resume: the saved ones, if this is the same data
        for a, b in zip(norms, (in_n, out_n)):
            if a.dim != b.dim or not (np.allclose(a.mean, b.mean, rtol=1e-5, atol=1e-6)
                                      and np.allclose(a.std, b.std, rtol=1e-5, atol=1e-6)):
                raise ValueError("the dataset differs from the one the checkpoint was "
                                 "trained on (normalizers do not match)")
        in_n, out_n = norms
    f = lambda a, n: (a - np.asarray(n.mean)) / np.asarray(n.std)  # noqa: E731
    xtr, ytr = f(x[tr], in_n), f(y[tr], out_n)  # (K, T, d)
    if config.start_oversample > 1:  # the rollouts' first steps again, k - 1 more times
        k, w = config.start_oversample, min(config.start_window_ms, x.shape[1])
        xtr, ytr = (np.concatenate([a] + [a[:, :w]] * (k - 1), 1) for a in (xtr, ytr))
    xtr, ytr = xtr.reshape(-1, x.shape[-1]), ytr.reshape(-1, y.shape[-1])
    if config.start_restarts:  # cold starts inside the training rollouts
        xw, yw = inputs_targets(config, restart_windows(
            arrays, tr, config.start_restarts, config.start_window_ms, config.split_seed))
        xw = networks.phase_features(xw, config.phase_encoding)
        xtr = np.concatenate([xtr, f(xw, in_n).reshape(-1, x.shape[-1])])
        ytr = np.concatenate([ytr, f(yw, out_n).reshape(-1, y.shape[-1])])
    if xtr.shape[0] < config.batch_size:
        raise ValueError(f"{xtr.shape[0]} training samples < batch_size {config.batch_size}")
    xte, yte = f(x[te], in_n).reshape(-1, x.shape[-1]), f(y[te], out_n).reshape(-1, y.shape[-1])
    c = min(config.eval_chunk, xte.shape[0])
    pad = -xte.shape[0] % c
    chunk = lambda a: np.pad(a, ((0, pad), (0, 0))).reshape(-1, c, a.shape[-1])  # noqa: E731
    mask = np.pad(np.ones(xte.shape[0], np.float32), (0, pad)).reshape(-1, c)
    data = Data(*(jnp.asarray(a, jnp.float32) for a in (xtr, ytr, chunk(xte), chunk(yte), mask)))
    return data, in_n, out_n, tr, te


class TrainState(struct.PyTreeNode):
    params: dict
    batch_stats: dict
    opt_state: optax.OptState


def optimizer(static: TrainConfig) -> optax.GradientTransformation:
    """The optimizer of training (one definition for the initial state and the steps)."""
    return optax.adam(static.lr)


def epoch_batches(seed, epoch_index, n: int, b: int):
    """An epoch's minibatches: sample indices (n // b, b), a permutation of the n training
    samples drawn from (seed, epoch) with the last incomplete batch dropped, and one key
    per minibatch (n // b, 2) for the input noise."""
    key = jax.random.fold_in(jax.random.split(jax.random.PRNGKey(seed))[1], epoch_index)
    batches = jax.random.permutation(key, n)[: (n // b) * b].reshape(n // b, b)
    keys = jax.random.split(jax.random.fold_in(key, 1), n // b)
    return batches, keys


def with_input_noise(x, key, std, phase_dim: int):
    """A minibatch of normalized inputs x (b, d) with Gaussian noise of std `std` (data
    stds, TrainConfig.input_noise) on all but the last phase_dim entries: the phase,
    which comes from the clock, is exact."""
    noise = std * jax.random.normal(key, x.shape, x.dtype)
    return x + noise.at[:, -phase_dim:].set(0.0)


def optimizer_step(tx, state: TrainState, grads, batch_stats, scale, ok=None) -> TrainState:
    """One optimizer update of state with grads at learning-rate factor `scale` (Adam's
    step is linear in its rate: scaling it is Adam at lr * scale; 1: as is), the batch
    statistics of the step's forward pass; with ok False (a padded step) nothing changes."""
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    updates = jax.tree.map(lambda u: u * scale, updates)
    new = TrainState(optax.apply_updates(state.params, updates), batch_stats, opt_state)
    if ok is not None:
        new = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, state)
    return new


def epoch_functions(static: TrainConfig, net):
    """(test_loss, epoch, steps) of one network `net` (a flax module) under the static
    configuration, unjitted and unbatched, on explicit arrays: inputs x, targets y,
    the test split's row mask `rows` (chunks, C) and a column mask `cols` (d_out,) of
    the targets that count (all ones for one network; learning.train_group pads the
    outputs of several networks to one width and masks the padding). The L1 losses are
    means over the counted entries. steps(state, scale, noise, x_train, y_train, cols,
    batches, keys, valid) runs given minibatches (epoch_batches) with input noise of
    std `noise` (compiled in only if static.input_noise > 0); a step whose `valid` is
    False leaves the state as it is (learning.train_group: members with fewer
    minibatches than the longest)."""
    tx = optimizer(static)

    def test_loss(state, x_test, y_test, rows, cols):
        def chunk(xym):
            x, y, m = xym
            pred = net.apply({"params": state.params, "batch_stats": state.batch_stats}, x)
            return jnp.sum(jnp.abs(pred - y) * m[:, None] * cols)
        total = jax.lax.map(chunk, (x_test, y_test, rows)).sum()
        return total / (rows.sum() * cols.sum())

    def step(x_train, y_train, cols, scale, noise_std, state, inp):
        idx, key, ok = inp if len(inp) == 3 else (*inp, None)
        x = x_train[idx]
        if static.input_noise > 0:
            x = with_input_noise(x, key, noise_std, static.phase_dim)

        def loss_fn(params):
            pred, upd = net.apply({"params": params, "batch_stats": state.batch_stats},
                                  x, train=True, mutable=["batch_stats"])
            err = jnp.abs(pred - y_train[idx]) * cols
            return jnp.sum(err) / (idx.shape[0] * cols.sum()), upd["batch_stats"]
        (loss, bs), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        return optimizer_step(tx, state, grads, bs, scale, ok), loss

    def steps(state, scale, noise, x_train, y_train, cols, batches, keys, valid=None):
        inp = (batches, keys) if valid is None else (batches, keys, valid)
        return jax.lax.scan(functools.partial(step, x_train, y_train, cols, scale, noise),
                            state, inp, unroll=static.unroll)

    def epoch(state, seed, epoch_index, scale, x_train, y_train, cols, x_test, y_test, rows):
        batches, keys = epoch_batches(seed, epoch_index, x_train.shape[0], static.batch_size)
        state, losses = steps(state, scale, static.input_noise, x_train, y_train, cols,
                              batches, keys)
        return state, losses.mean(), test_loss(state, x_test, y_test, rows, cols)

    return test_loss, epoch, steps


@functools.lru_cache(maxsize=16)
def _compiled(static: TrainConfig):
    """Jitted (init, test_loss, epoch) for one static configuration, vmapped over seeds
    (seeds and epochs reset, so another seed or length reuses the compiled functions)."""
    net, d_in, d_out = static.network_module()
    tx = optimizer(static)
    tl, ep, _ = epoch_functions(static, net)
    cols = jnp.ones(d_out, jnp.float32)

    def init(seed):
        v = networks.init_variables(net, d_in, jax.random.split(jax.random.PRNGKey(seed))[0])
        return TrainState(v["params"], v["batch_stats"], tx.init(v["params"]))

    def test_loss(state, data):
        return tl(state, data.x_test, data.y_test, data.mask, cols)

    def epoch(state, seed, epoch_index, scale, data):
        return ep(state, seed, epoch_index, scale, data.x_train, data.y_train, cols,
                  data.x_test, data.y_test, data.mask)

    return (jax.jit(jax.vmap(init)), jax.jit(jax.vmap(test_loss, in_axes=(0, None))),
            jax.jit(jax.vmap(epoch, in_axes=(0, 0, None, None, None))))


def progress_speed(done: int, t0: float, t_start: float, remaining: int) -> str:
    """The rate and ETA part of a training progress line: epochs counted from the end
    of the first (t0), which compiles (t_start: when it began)."""
    if done <= 1:
        return f"first epoch {t0 - t_start:.1f} s with compile"
    rate = (done - 1) / max(time.perf_counter() - t0, 1e-9)
    return f"{rate:.3g} epoch/s ETA {tqdm.format_interval(remaining / rate)}"


def _static(config: TrainConfig) -> TrainConfig:
    return replace(config, seed=0, split_seed=0, epochs=1, checkpoint_every=1, eval_chunk=1,
                   lr_schedule="constant",  # the schedule's factor is an argument
                   precise_bn=False,  # after training, not in the compiled epoch
                   state_from="")  # the data's, not the graph's


@dataclass
class TrainResult:
    """variables: {"params", "batch_stats"} stacked over seeds (S, ...); curves: JSON
    dict of per-epoch mean/per-seed train and test losses; epoch: epochs done."""

    config: TrainConfig
    seeds: tuple[int, ...]
    variables: dict
    in_norm: Normalizer
    out_norm: Normalizer
    curves: dict = field(default_factory=dict)
    epoch: int = 0

    def predictor(self, i: int = 0) -> networks.Predictor:
        """Eval-mode network of the i-th seed in raw units (networks.Predictor)."""
        v = jax.tree.map(lambda a: a[i], self.variables)
        return networks.Predictor(self.config.network_module()[0], v, self.in_norm,
                                  self.out_norm, hist_pool=self.config.hist_pool,
                                  phase_encoding=self.config.phase_encoding)


# ------------------------------------------------------------------ checkpoints
# config fields a resumed run may change
_RESUMABLE = ("epochs", "checkpoint_every", "unroll", "precise_bn")


@dataclass
class _Run:
    dir: Path
    config: TrainConfig
    seeds: tuple[int, ...]
    norms: tuple[Normalizer, Normalizer]
    step: int | None  # latest saved epoch, None if no checkpoint yet
    init_from: str | None = None  # the run it was fine-tuned from (its normalizers kept)


def _manager(out_dir) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=2, create=True,
                                        enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(out_dir).resolve() / "ckpt", options=opts)


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")  # atomic: write then rename
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def read_run(out_dir) -> _Run:
    """Config, seeds, normalizers and latest step of a run directory."""
    d = Path(out_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: no such training run directory")
    try:
        meta = json.loads((d / "config.json").read_text())
        norms = json.loads((d / "normalizers.json").read_text())
        run = _Run(d, TrainConfig.from_json(meta["config"]), tuple(meta["seeds"]),
                   (Normalizer.from_json(norms["in"]), Normalizer.from_json(norms["out"])), None,
                   meta.get("init_from"))
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{d}: not a training run directory (missing {e.filename})")
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{d}: corrupt config.json / normalizers.json: {e!r}") from e
    steps = _manager(d).all_steps() if (d / "ckpt").is_dir() else []
    run.step = max(steps) if steps else None
    return run


def _open_run(out_dir, config: TrainConfig, seeds) -> _Run | None:
    """The resumable run in out_dir, or None to start afresh."""
    d = Path(out_dir)
    if not (d / "config.json").exists():
        if (d / "ckpt").is_dir() and any((d / "ckpt").iterdir()):
            raise ValueError(f"{d}: checkpoints without config.json (corrupt run directory)")
        return None
    run = read_run(d)
    a, b = (replace(c, **{k: 1 for k in _RESUMABLE}) for c in (run.config, config))
    if a != b or run.seeds != tuple(seeds):
        raise ValueError(f"{d} holds another run (config {run.config}, seeds {run.seeds}); "
                         "use another out_dir")
    return run if run.step is not None else None


def _restore(run: _Run, template: TrainState):
    args = ocp.args.Composite(state=ocp.args.StandardRestore(template),
                              curves=ocp.args.JsonRestore())
    try:
        out = _manager(run.dir).restore(run.step, args=args)
    except Exception as e:  # orbax raises several types for damaged files
        raise ValueError(f"{run.dir}: corrupt checkpoint at epoch {run.step}: {e!r}") from e
    curves = dict(out["curves"])
    for k in ("epoch", "train_loss", "test_loss", "epoch_s"):
        if k in curves:
            curves[k] = curves[k][: run.step]
    return out["state"], curves


def _save(mngr, out_dir, epoch: int, state: TrainState, curves: dict,
          precise: dict | None = None) -> None:
    """A checkpoint: the training state, the curves and (precise) the precise batch
    statistics, an item of its own that resuming never reads."""
    items = dict(state=ocp.args.StandardSave(state), curves=ocp.args.JsonSave(curves))
    if precise is not None:
        items["precise"] = ocp.args.StandardSave(precise)
    mngr.save(epoch, args=ocp.args.Composite(**items))
    mngr.wait_until_finished()
    _write_json(Path(out_dir) / "curves.json", curves)


# ------------------------------------------------------------------ training
def _shard(state, seeds_arr, data, devices=None):
    """Spread the seed axis over the devices (default: all) when it divides evenly (data
    replicated); on one device, or otherwise, leave everything where it is."""
    devs = list(jax.devices() if devices is None else devices)
    if len(devs) == 1 or seeds_arr.shape[0] % len(devs):
        return state, seeds_arr, data
    mesh = jax.sharding.Mesh(np.array(devs), ("seed",))
    by_seed = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed"))
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    return (jax.device_put(state, by_seed), jax.device_put(seeds_arr, by_seed),
            jax.device_put(data, replicated))


# what a fine-tune's start must share with it: the network and its input and output
# layout (how it trains, on which samples, with what noise or schedule may differ)
_NETWORK_FIELDS = ("network", "action_space", "n_hist", "hist_pool", "policy_hidden",
                   "estimator_hidden", "state_version", "phase_encoding")


def _check_init(config: TrainConfig, seeds, init: TrainResult) -> None:
    a, b = ({k: getattr(c, k) for k in _NETWORK_FIELDS} for c in (init.config, config))
    if a != b:
        raise ValueError(f"init_from holds another network ({init.config}); a fine-tune "
                         f"needs the same network, action space and sizes as {config}")
    if len(init.seeds) not in (1, len(seeds)):
        raise ValueError(f"init_from has {len(init.seeds)} seeds, cannot start {len(seeds)}")


def train_many(config: TrainConfig, arrays: dict, seeds=None, out_dir=None,
               stop_after: int | None = None, log_every: int = 10, verbose: bool = True,
               devices=None, groups=None, init_from=None) -> TrainResult:
    """Train one network per seed (default (config.seed,)) on the same split, vmapped.

    arrays: schema dataset dict. out_dir: checkpoints; an existing one with the same
    config and seeds is resumed. stop_after: run at most this many epochs in this call
    (to fit a time limit; run again to continue). devices: those the seed axis is
    sharded over (default all; used when the seed count is a multiple of theirs).
    groups: rollouts per dataset when arrays is an aggregate (split_groups).
    init_from: a run directory to fine-tune (learning.dagger): its weights, batch
    statistics and normalizers are the start, with a fresh optimizer; config.epochs
    counts the epochs of this run."""
    seeds = tuple(int(s) for s in (seeds if seeds is not None else (config.seed,)))
    if not seeds or min(seeds) < 0:
        raise ValueError(f"train_many needs one or more seeds >= 0, got {seeds}")
    init, test_loss, epoch_fn = _compiled(_static(config))
    seeds_arr = jnp.asarray(seeds, jnp.uint32)
    run = _open_run(out_dir, config, seeds) if out_dir is not None else None
    if run is not None and (run.init_from is None) != (init_from is None):
        raise ValueError(f"{out_dir} holds a run {'not ' if run.init_from is None else ''}"
                         f"fine-tuned from another one (init_from {run.init_from}); use "
                         "another out_dir")
    # a fine-tune's start; on resume its checkpoint (and saved normalizers) take over
    base = load(init_from) if init_from is not None and run is None else None
    if base is not None:
        _check_init(config, seeds, base)
    norms = run.norms if run is not None else (base and (base.in_norm, base.out_norm))
    data, in_n, out_n, _, _ = prepare(config, arrays, norms, groups,
                                      check_norms=init_from is None)
    state = init(seeds_arr)
    if base is not None:
        v = jax.tree.map(lambda a: jnp.broadcast_to(a[:1] if a.shape[0] != len(seeds)
                                                    else a, (len(seeds),) + a.shape[1:]),
                         base.variables)
        # init's fresh Adam state (zero moments, count 0) is that of any parameters
        state = state.replace(params=v["params"], batch_stats=v["batch_stats"])
    start, curves = 0, {"epoch": [], "train_loss": [], "test_loss": [], "epoch_s": []}
    if run is not None:
        state, curves = _restore(run, state)
        start = run.step
        if config.epochs > start:  # trained on: the running statistics again
            curves.pop("precise_bn", None)
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        meta = {"config": config.to_json(), "seeds": list(seeds)}
        if init_from is not None:
            meta["init_from"] = str(init_from)
        _write_json(Path(out_dir) / "config.json", meta)
        _write_json(Path(out_dir) / "normalizers.json", {"in": in_n.to_json(),
                                                         "out": out_n.to_json()})
        mngr = _manager(out_dir)
    state, seeds_arr, data = _shard(state, seeds_arr, data, devices)
    if "init_test_loss" not in curves:
        curves["init_test_loss"] = np.asarray(test_loss(state, data)).tolist()
    end = config.epochs if stop_after is None else min(config.epochs, start + stop_after)
    if start > end and verbose:
        tqdm.write(f"{out_dir}: already trained {start} epochs (asked for {config.epochs}); "
                   "keeping its latest checkpoint")
    end = max(start, end)  # a run trained further than asked: report what it holds
    t_start = time.perf_counter()
    curves.setdefault("epoch_s", [])
    for e in range(start, end):
        t_e = time.perf_counter()
        scale = jnp.float32(lr_scale(config.lr_schedule, e, config.epochs))
        state, tr, te = epoch_fn(state, seeds_arr, e, scale, data)
        curves["epoch"].append(e + 1)
        curves["train_loss"].append(np.asarray(tr).tolist())  # waits for the epoch
        curves["test_loss"].append(np.asarray(te).tolist())
        curves["epoch_s"].append(round(time.perf_counter() - t_e, 4))  # 1st: + compile
        if e == start:  # the first epoch compiles; rate and ETA count from its end
            t0 = time.perf_counter()
        done = e + 1 - start
        if verbose and (done % log_every == 0 or e + 1 == end):
            speed = progress_speed(done, t0, t_start, config.epochs - e - 1)
            tqdm.write(f"epoch {e + 1}/{config.epochs} train {np.mean(tr):.4f} test "
                       f"{np.mean(te):.4f} (mean of {len(seeds)} seeds) {speed}")
        precise = None
        if config.precise_bn and e + 1 == config.epochs:
            precise = _precise_stats(config, state.params, data, config.input_noise)
            curves["precise_bn"] = dict(
                epoch=e + 1, input_noise=config.input_noise, seed=0,
                test_loss_before=curves["test_loss"][-1],
                test_loss_after=np.asarray(test_loss(state.replace(batch_stats=precise),
                                                     data)).tolist())
        if out_dir is not None and ((e + 1) % config.checkpoint_every == 0 or e + 1 == end):
            _save(mngr, out_dir, e + 1, state, curves, precise)
    if config.precise_bn and start == end == config.epochs and "precise_bn" not in curves \
            and verbose:
        tqdm.write(f"{out_dir}: trained before without precise batch statistics; "
                   "`python -m learning.cli precise-bn` writes a copy with them")
    stats = state.batch_stats
    if config.precise_bn and end == config.epochs and "precise_bn" in curves:
        stats = precise if start < end else (_load_precise(Path(out_dir), end, stats)
                                             or stats)
    variables = {"params": state.params, "batch_stats": stats}
    return TrainResult(config, seeds, variables, in_n, out_n, curves, end)


def train(config: TrainConfig, arrays: dict, out_dir=None, **kw) -> TrainResult:
    """One network for config.seed (train_many with one seed)."""
    return train_many(config, arrays, (config.seed,), out_dir, **kw)


def saved_epochs(out_dir) -> list[int]:
    """The epochs of a run directory's checkpoints (the last two are kept)."""
    d = Path(out_dir)
    return sorted(_manager(d).all_steps()) if (d / "ckpt").is_dir() else []


def _load_precise(out_dir: Path, epoch: int, template):
    """The precise batch statistics saved with a checkpoint, or None if it has none."""
    if not (out_dir / "ckpt" / str(epoch) / "precise").is_dir():
        return None
    args = ocp.args.Composite(precise=ocp.args.StandardRestore(template))
    try:
        return _manager(out_dir).restore(epoch, args=args)["precise"]
    except Exception as e:  # orbax raises several types for damaged files
        raise ValueError(f"{out_dir}: corrupt precise batch statistics at epoch {epoch}: "
                         f"{e!r}") from e


def _load_state(out_dir, epoch: int | None = None):
    """(run, training state, curves) of load's checkpoint."""
    run = read_run(out_dir)
    if run.step is None:
        raise FileNotFoundError(f"{out_dir}: no checkpoint saved yet")
    if epoch is not None:
        if int(epoch) not in saved_epochs(out_dir):
            raise FileNotFoundError(f"{out_dir}: no checkpoint of epoch {epoch}; saved: "
                                    f"{saved_epochs(out_dir)}")
        run.step = int(epoch)
    if run.config.state_version != STATE_VERSION:
        raise StaleRunError(f"{out_dir}: trained on states of layout version "
                            f"{run.config.state_version}, the environment's is {STATE_VERSION} "
                            "(the base orientation without yaw); retrain it on a dataset "
                            "collected with this version")
    init = _compiled(_static(run.config))[0]
    return (run, *_restore(run, init(jnp.asarray(run.seeds, jnp.uint32))))


def _as_result(run, state, curves: dict, batch_stats=None) -> TrainResult:
    """The TrainResult of a restored checkpoint: its weights with batch_stats (default
    the running statistics training left)."""
    variables = {"params": state.params,
                 "batch_stats": state.batch_stats if batch_stats is None else batch_stats}
    return TrainResult(run.config, run.seeds, variables, *run.norms, curves, run.step)


def load(out_dir, epoch: int | None = None, precise: bool = True) -> TrainResult:
    """The latest checkpoint of a training run directory, or that of `epoch` (one of
    saved_epochs); FileNotFoundError if there is none, ValueError if it is corrupt. Its
    precise batch statistics where it has them (TrainConfig.precise_bn), unless
    precise=False (the running ones training left)."""
    run, state, curves = _load_state(out_dir, epoch)
    stats = _load_precise(Path(out_dir), run.step, state.batch_stats) if precise else None
    if stats is None:
        curves.pop("precise_bn", None)  # (the record of statistics not returned)
    return _as_result(run, state, curves, stats)


def precise_batch_stats(result: TrainResult, arrays: dict | None, groups=None,
                        input_noise: float | None = None, seed: int = 0,
                        data: Data | None = None) -> TrainResult:
    """The result with its batch-norm running statistics recomputed over the whole
    training split ("precise BN"): the mean over every training minibatch (the config's
    batch size, one shuffled pass) of the batch mean and variance that training mode
    normalizes with, instead of the running average (momentum 0.9: about the last ten
    minibatches) that training left. The weights are unchanged. input_noise: the input
    noise of those passes in data stds (default the config's, i.e. the inputs as the
    layers saw them in training; 0 for clean inputs); the phase stays exact. data: the
    result's prepared arrays (prepare with its normalizers) instead of arrays, to prepare
    them once for several calls."""
    cfg = result.config
    noise = cfg.input_noise if input_noise is None else float(input_noise)
    if not noise >= 0:
        raise ValueError(f"input_noise must be >= 0, got {input_noise}")
    if data is None:
        data = prepare(cfg, arrays, (result.in_norm, result.out_norm), groups)[0]
    bs = _precise_stats(cfg, result.variables["params"], data, noise, seed)
    return replace(result, variables={**result.variables, "batch_stats": bs})


def _precise_stats(cfg: TrainConfig, params, data: Data, noise: float, seed: int = 0):
    """precise_batch_stats of the params stacked over seeds (S, ...)."""
    net = cfg.network_module()[0].clone(bn_momentum=0.0)  # running stats = this batch's
    n, b = data.x_train.shape[0], cfg.batch_size
    key = jax.random.PRNGKey(seed)
    batches = jax.random.permutation(key, n)[: (n // b) * b].reshape(n // b, b)
    keys = jax.random.split(jax.random.fold_in(key, 1), n // b)

    @jax.jit
    @functools.partial(jax.vmap, in_axes=(0, None))
    def stats(params, x_train):
        def one(total, idx_key):
            idx, k = idx_key
            x = x_train[idx]
            if noise > 0:
                x = x + (noise * jax.random.normal(k, x.shape, x.dtype)).at[
                    :, -cfg.phase_dim:].set(0.0)
            _, upd = net.apply({"params": params, "batch_stats": zero}, x, train=True,
                               mutable=["batch_stats"])
            return jax.tree.map(jnp.add, total, upd["batch_stats"]), None
        zero = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
        total, _ = jax.lax.scan(one, zero, (batches, keys))
        return jax.tree.map(lambda a: a / batches.shape[0], total)

    shapes = jax.eval_shape(lambda: networks.init_variables(
        net, data.x_train.shape[-1], jax.random.PRNGKey(0)))["batch_stats"]
    return stats(params, data.x_train)


def write_precise_batch_stats(src_dir, out_dir, arrays: dict, groups=None,
                              input_noise: float | None = None, seed: int = 0) -> dict:
    """A copy of the run src_dir at its latest epoch with precise batch statistics
    (precise_batch_stats) into the new run directory out_dir, written whole or not at
    all (a temporary directory renamed): the run with TrainConfig.precise_bn, its
    training state as it was (a resumed copy goes on as the source would). Its
    config.json names the source ("precise_bn_from"), its curves.json records the input
    noise and the test loss before and after ("precise_bn"). Returns that record."""
    src, out = Path(src_dir), Path(out_dir)
    if out.exists():
        raise FileExistsError(f"{out} exists; precise batch statistics go into a new run "
                              "directory")
    run, state, curves = _load_state(src)  # the running statistics, as load(precise=False)
    curves.pop("precise_bn", None)
    res = _as_result(run, state, dict(curves))
    data = prepare(res.config, arrays, (res.in_norm, res.out_norm), groups)[0]
    new = precise_batch_stats(res, None, input_noise=input_noise, seed=seed, data=data)
    rec = {"from": str(src), "epoch": run.step,
           "input_noise": run.config.input_noise if input_noise is None else float(input_noise),
           "seed": int(seed), "test_loss_before": held_out_loss(res, None, data=data).tolist(),
           "test_loss_after": held_out_loss(new, None, data=data).tolist()}
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)  # a copy interrupted before: never renamed, so never used
    tmp.mkdir(parents=True)
    meta = json.loads((src / "config.json").read_text())
    meta["config"] = replace(run.config, precise_bn=True).to_json()
    _write_json(tmp / "config.json", {**meta, "precise_bn_from": str(src)})
    shutil.copy2(src / "normalizers.json", tmp / "normalizers.json")
    _save(_manager(tmp), tmp, run.step, state, {**curves, "precise_bn": rec},
          new.variables["batch_stats"])
    os.replace(tmp, out)
    return rec


def held_out_loss(result: TrainResult, arrays: dict | None, groups=None,
                  data: Data | None = None) -> np.ndarray:
    """L1 test loss (normalized outputs) of every seed of a result, on its test split
    (data: as for precise_batch_stats)."""
    if data is None:
        data = prepare(result.config, arrays, (result.in_norm, result.out_norm), groups)[0]
    fn = _compiled(_static(result.config))[1]
    return np.asarray(fn(TrainState(result.variables["params"],
                                    result.variables["batch_stats"], None), data))


def save_curves(result: TrainResult, path) -> None:
    """Write the loss curves (per epoch train and test, per seed) as JSON."""
    Path(path).write_text(json.dumps({"config": result.config.to_json(),
                                      "seeds": list(result.seeds), **result.curves}))
