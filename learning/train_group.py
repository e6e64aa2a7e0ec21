"""Several networks trained as one vmapped group (beyond the paper: speed only, the same
networks and updates as one at a time).

A minibatch step of batch 64 through a 3 x 256 MLP leaves a GPU waiting on kernel
launches (NVIDIA H200: 16,100-16,400 steps/s per policy, no faster than a 2-core CPU),
so vmapping networks over a leading axis costs about one network's time. train_group's
members are networks of one kind (policies, estimators or end-to-end networks) with the
same architecture and training schedule; each has its own data (one gait's dataset, say,
or the same dataset as another member) and may differ from the others in what only
shapes its data or its loss (MEMBER_FIELDS: the action space, the input noise, the
learning-rate schedule, the input floor, the start oversampling, the seed: its initial
weights, its minibatch order and its noise). So the torque, structured and PD policies of
three gaits train as one group of nine, the three gaits' estimators as one of three, and
several seeds of each as one group too.

train_all takes networks of every kind as one jitted step. The end-to-end network is
the estimator's layers (history -> a 43-wide latent) and then the policy's ([latent,
phase] -> action), so one step runs two stacks: the fronts, every estimator and every
end-to-end network's estimator layers, and the backs, every policy and every end-to-end
network's policy layers, fed the policies' states and the fronts' latents. The loss is
the sum of the members' losses, so each member's parameters get its own gradient, and
Adam and the learning-rate scale act member by member: the paper's fifteen networks of
three gaits train in one scan at about the cost of the end-to-end networks alone.

Policies of different action spaces differ in their output widths (12, 36, 12): each
member's output layer is padded with zero columns to the widest and its loss masked to
its own columns (the mean L1 over them, as learning.train). The padded weights get zero
gradients and Adam leaves them at zero. Each member draws its epoch's shuffle and input
noise exactly as learning.train would for its own data (learning.train.epoch_batches);
a member with fewer minibatches than the longest skips the padded steps. So each
member follows the updates learning.train.train_many would make (up to float rounding
of the batched products). Each member is saved as a run directory of its own
(config.json, normalizers.json, orbax checkpoints at its own width), which
learning.train.load, evaluation and a later train_many (resume) read as any other.
"""

from __future__ import annotations

import functools
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from learning import networks
from learning import train as T

# TrainConfig fields in which the members of a group may differ: they shape a member's
# data (normalizers, samples), its loss columns, its noise or its learning rate, not the
# compiled network or the schedule of epochs
MEMBER_FIELDS = ("action_space", "input_noise", "lr_schedule", "vector_floor",
                 "orientation_floor", "start_oversample", "start_window_ms",
                 "start_restarts", "seed")


def _check(configs, shared_data: bool) -> None:
    if len(configs) < 2:
        raise ValueError("train_group needs two or more configurations")
    kinds = {c.network for c in configs}
    if len(kinds) != 1:
        raise ValueError(f"train_group: the members must be networks of one kind, got "
                         f"{sorted(kinds)}")
    if any(c.state_from for c in configs):
        raise ValueError("train_group: state_from is not supported; train that policy "
                         "with learning.train.train_many")
    if shared_data:
        member = [tuple(getattr(c, f) for f in MEMBER_FIELDS) for c in configs]
        if len(set(member)) != len(member):
            raise ValueError("train_group: two members with the same configuration and the "
                             f"same data would be the same network: {configs}")
    ref = {f: getattr(configs[0], f) for f in MEMBER_FIELDS}
    a = [replace(c, **ref) for c in configs]
    if any(x != a[0] for x in a[1:]):
        raise ValueError(f"train_group: the configurations may differ only in "
                         f"{', '.join(MEMBER_FIELDS)}, got {configs}")
    if configs[0].network != "policy" and len({c.network_module()[2] for c in configs}) > 1:
        raise ValueError("train_group: only policies may differ in their output width")


def _pad_out(tree, width: int):
    """Leaves under an "out" layer (kernel (.., 256, d), bias (.., d)) padded with zero
    columns to width: params, or Adam's moments of them."""
    def pad(path, a):
        if len(path) >= 2 and getattr(path[-2], "key", None) == "out":
            return _pad_cols(a, width)
        return a
    return jax.tree_util.tree_map_with_path(pad, tree)


def _cut_out(tree, width: int):
    """_pad_out's inverse: the "out" leaves' first width columns."""
    def cut(path, a):
        if len(path) >= 2 and getattr(path[-2], "key", None) == "out":
            return a[..., :width]
        return a
    return jax.tree_util.tree_map_with_path(cut, tree)


def _split_e2e(s: T.TrainState, part: str) -> T.TrainState:
    """An end-to-end network's training state -> the state of its part "estimator" (the
    front: history -> latent) or "policy" (the back: latent, phase -> action), an MLP's.
    Adam's count is the network's, the same for both parts."""
    adam = s.opt_state[0]
    return T.TrainState(s.params[part], s.batch_stats[part],
                        (adam._replace(mu=adam.mu[part], nu=adam.nu[part]),)
                        + tuple(s.opt_state[1:]))


def _join_e2e(front: T.TrainState, back: T.TrainState) -> T.TrainState:
    """_split_e2e's inverse."""
    fa, ba = front.opt_state[0], back.opt_state[0]
    both = lambda f, b: {"estimator": f, "policy": b}  # noqa: E731
    return T.TrainState(both(front.params, back.params),
                        both(front.batch_stats, back.batch_stats),
                        (fa._replace(mu=both(fa.mu, ba.mu), nu=both(fa.nu, ba.nu)),)
                        + tuple(front.opt_state[1:]))


@functools.lru_cache(maxsize=8)
def _compiled(est_hidden: tuple, pol_hidden: tuple, width: int, n_e: int, n_x: int, n_p: int,
              p_f: int, p_p: int, noise_f: bool, noise_p: bool, lr: float, unroll: int):
    """Jitted (test_loss, epoch) of a group of n_e estimators, n_x end-to-end networks
    and n_p policies (module docstring). The fronts (the estimators, then the end-to-end
    networks' estimator layers) are one stack of MLPs, the backs (the policies, then the
    end-to-end networks' policy layers, on the fronts' latent and phase) another, each
    member's output layer padded to `width`; one minibatch step runs all, and each
    member's parameters get the gradient of its own loss (the sum's), Adam's update and
    its learning-rate scale. p_f, p_p: the phase inputs of the history networks and of
    the policies (never noised); noise_f, noise_p: whether any front or policy member
    takes input noise (compiled in only then)."""
    n_f, n_b = n_e + n_x, n_p + n_x
    front = networks.MLP(est_hidden, networks.STATE_DIM)
    back = networks.MLP(pol_hidden, width)
    e2e = networks.EndToEnd(est_hidden, pol_hidden, width, phase_dim=p_f)
    tx = T.optimizer(T.TrainConfig(lr=lr))

    def fwd(net):
        def f(params, stats, x):
            out, upd = net.apply({"params": params, "batch_stats": stats}, x, train=True,
                                 mutable=["batch_stats"])
            return out, upd["batch_stats"]
        return jax.vmap(f)

    def gather(a, idx):  # each member's minibatch rows
        return jax.vmap(lambda x, i: x[i])(a, idx)

    noisy = jax.vmap(T.with_input_noise, in_axes=(0, 0, 0, None))  # member by member
    update = jax.vmap(functools.partial(T.optimizer_step, tx))

    def step(data, carry, inp):
        xf, ye, yx, xp, yp, cols, noise_std_f, noise_std_p, scale = data
        fs, bs = carry
        idx_f, key_f, ok_f, idx_p, key_p, ok_p = inp
        b = (idx_f if n_f else idx_p).shape[-1]
        x_f = gather(xf, idx_f) if n_f else None
        if n_f and noise_f:
            x_f = noisy(x_f, key_f, noise_std_f, p_f)
        x_p = gather(xp, idx_p) if n_p else None
        if n_p and noise_p:
            x_p = noisy(x_p, key_p, noise_std_p, p_p)

        def loss_fn(pf, pb):
            losses, stats = [], [None, None]
            if n_f:
                z, stats[0] = fwd(front)(pf, fs.batch_stats, x_f)
                if n_e:
                    losses.append(jnp.mean(jnp.abs(z[:n_e] - gather(ye, idx_f[:n_e])),
                                           axis=(1, 2)))
            if n_b:
                xb = ([x_p] if n_p else []) + ([jnp.concatenate(
                    [z[n_e:], x_f[n_e:, :, x_f.shape[-1] - p_f:]], -1)] if n_x else [])
                yb = ([gather(yp, idx_p)] if n_p else []) + (
                    [gather(yx, idx_f[n_e:])] if n_x else [])
                zb, stats[1] = fwd(back)(pb, bs.batch_stats, jnp.concatenate(xb))
                err = jnp.abs(zb - jnp.concatenate(yb)) * cols[:, None, :]
                losses.append(jnp.sum(err, axis=(1, 2)) / (b * cols.sum(-1)))
            # members: estimators, then policies, then end-to-end networks
            lv = jnp.concatenate(losses)
            return lv.sum(), (lv, stats)

        (_, (lv, stats)), (gf, gb) = jax.value_and_grad(loss_fn, argnums=(0, 1), has_aux=True)(
            fs.params if n_f else {}, bs.params if n_b else {})
        # scale and loss order: estimators, policies, end-to-end (members_order)
        sc_e, sc_p, sc_x = scale[:n_e], scale[n_e:n_e + n_p], scale[n_e + n_p:]
        if n_f:
            fs = update(fs, gf, stats[0], jnp.concatenate([sc_e, sc_x]), ok_f)
        if n_b:
            bs = update(bs, gb, stats[1], jnp.concatenate([sc_p, sc_x]),
                        jnp.concatenate([ok_p, ok_f[n_e:]]))
        return (fs, bs), lv

    def test_loss(fs, bs, test):
        (xe, ye_, re), (xp_, yp_, rp), (xx, yx_, rx), cols = test
        tl_f = T.epoch_functions(T.TrainConfig(), front)[0]
        tl_b = T.epoch_functions(T.TrainConfig(), back)[0]
        tl_x = T.epoch_functions(T.TrainConfig(), e2e)[0]
        out = []
        if n_e:
            sub = jax.tree.map(lambda a: a[:n_e], fs)
            out.append(jax.vmap(tl_f, in_axes=(0, 0, 0, 0, None))(
                sub, xe, ye_, re, jnp.ones(networks.STATE_DIM, jnp.float32)))
        if n_p:
            sub = jax.tree.map(lambda a: a[:n_p], bs)
            out.append(jax.vmap(tl_b)(sub, xp_, yp_, rp, cols[:n_p]))
        if n_x:
            f, bk = (jax.tree.map(lambda a: a[n:], s) for n, s in ((n_e, fs), (n_p, bs)))
            joined = jax.vmap(_join_e2e)(f, bk)
            out.append(jax.vmap(tl_x)(joined, xx, yx_, rx, cols[n_p:]))
        return jnp.concatenate(out)

    def epoch(fs, bs, data, inp, valid, test):
        (fs, bs), lv = jax.lax.scan(functools.partial(step, data), (fs, bs), inp,
                                    unroll=unroll)  # lv (nb, M), valid (nb, M)
        train_loss = jnp.sum(lv * valid, 0) / jnp.sum(valid, 0)
        return fs, bs, train_loss, test_loss(fs, bs, test)

    return jax.jit(test_loss), jax.jit(epoch)


@functools.lru_cache(maxsize=16)
def _batches_fn(n: int, b: int):
    return jax.jit(lambda seed, e: T.epoch_batches(seed, e, n, b))


def _pad_rows(a, n: int):
    """a's leading axis padded with zeros to n."""
    return jnp.pad(a, [(0, n - a.shape[0])] + [(0, 0)] * (a.ndim - 1))


def _pad_cols(a, width: int):
    """a's last axis padded with zeros to width."""
    return jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, width - a.shape[-1])])


def _epoch_batches(seeds, epoch: int, counts, b: int):
    """Each member's epoch_batches for its own seed and sample count (drawn once per
    distinct pair: the members of one dataset and seed share them), padded with invalid
    steps to the longest: (batches (M, nb, b), keys (M, nb, 2), valid (M, nb))."""
    nb = max(n // b for n in counts)
    pairs = list(zip(seeds, counts))
    drawn = {(sd, n): _batches_fn(int(n), b)(jnp.uint32(sd), epoch) for sd, n in set(pairs)}
    valid = jnp.stack([jnp.arange(nb) < n // b for n in counts])
    return (jnp.stack([_pad_rows(drawn[k][0], nb) for k in pairs]),
            jnp.stack([_pad_rows(drawn[k][1], nb) for k in pairs]), valid)


def _test_chunks(data, width: int):
    """The members' test splits re-chunked to one chunk size and count, outputs padded to
    width: (x (M, nc, C, d_in), y (M, nc, C, width), rows (M, nc, C))."""
    c = max(d.x_test.shape[1] for d in data)
    flat = [(d.x_test.reshape(-1, d.x_test.shape[-1]), d.y_test.reshape(-1, d.y_test.shape[-1]),
             d.mask.reshape(-1)) for d in data]
    n = max(-(-x.shape[0] // c) * c for x, _, _ in flat)
    xs = jnp.stack([_pad_rows(x, n).reshape(-1, c, x.shape[-1]) for x, _, _ in flat])
    ys = jnp.stack([_pad_rows(_pad_cols(y, width), n).reshape(-1, c, width)
                    for _, y, _ in flat])
    rows = jnp.stack([jnp.pad(m, (0, n - m.shape[0])).reshape(-1, c) for _, _, m in flat])
    return xs, ys, rows


def _resume_step(runs) -> int:
    """The epoch the group resumes from: the members' latest common checkpoint (a group
    stopped while saving may leave one member an epoch ahead; the last two are kept)."""
    if all(r is None for r in runs):
        return 0
    if any(r is None for r in runs):
        steps = sorted({r.step if r is not None else 0 for r in runs})
        raise ValueError(f"train_group: the members' run directories hold different "
                         f"epochs {steps}; resume them one by one with "
                         "learning.train.train_many")
    start = min(r.step for r in runs)
    for r in runs:
        if start not in T.saved_epochs(r.dir):
            raise ValueError(f"train_group: the members' run directories hold different "
                             f"epochs ({r.dir}: {T.saved_epochs(r.dir)}, another at "
                             f"{start}); resume them one by one with learning.train.train_many")
        r.step = start
    return start


def train_group(configs, arrays, out_dirs=None, stop_after: int | None = None,
                log_every: int = 10, verbose: bool = True, groups=None,
                names=None) -> list[T.TrainResult]:
    """Train the networks of `configs` (one kind, differing only in MEMBER_FIELDS; one
    seed each, config.seed: one network of two seeds is two members) together. arrays:
    one schema dataset dict that every member trains on, or one per member (e.g. a
    gait's dataset each); groups:
    as train_many's, one value for all or, with arrays a list, one per member. out_dirs:
    one run directory per member (checkpoints, as learning.train.train_many writes them);
    existing ones are resumed from their latest common epoch. stop_after, log_every,
    verbose: as train_many; names: the members' labels in the progress lines. A
    TrainResult per member, in the order of configs."""
    configs = list(configs)
    _check(configs, isinstance(arrays, dict))
    return _train(configs, arrays, out_dirs, stop_after, log_every, verbose, groups, names)


# TrainConfig fields that every member of train_all shares (the compiled step and the
# schedule of epochs); the history networks share their inputs' too
SHARED_FIELDS = ("batch_size", "epochs", "lr", "unroll", "checkpoint_every",
                 "policy_hidden", "estimator_hidden", "state_version")
HISTORY_FIELDS = ("n_hist", "hist_pool", "phase_encoding")


def train_all(configs, arrays, out_dirs=None, stop_after: int | None = None,
              log_every: int = 10, verbose: bool = True, groups=None,
              names=None) -> list[T.TrainResult]:
    """train_group for networks of every kind at once: policies, estimators and
    end-to-end networks (one or more of each present; e.g. the paper's five networks of
    three gaits, fifteen) as one jitted step (module docstring: the estimators and the
    end-to-end networks' estimator layers as one stack, the policies and their policy
    layers as another). Each member follows learning.train's updates for its own
    configuration and data (float rounding aside), as in train_group. The members share
    SHARED_FIELDS; the estimators and end-to-end networks HISTORY_FIELDS; with both
    policies and end-to-end networks, the phase encoding too (the policy layers of
    either take [state or latent, phase])."""
    configs = list(configs)
    if not configs:
        raise ValueError("train_all needs one or more configurations")
    if any(c.state_from for c in configs):
        raise ValueError("train_all: state_from is not supported; train that policy with "
                         "learning.train.train_many")
    for fields, who in ((SHARED_FIELDS, configs),
                        (HISTORY_FIELDS, [c for c in configs if c.network != "policy"])):
        for f in fields:
            vals = sorted({repr(getattr(c, f)) for c in who})
            if len(vals) > 1:
                raise ValueError(f"train_all: the members must share {f}, got {vals}")
    kinds = {c.network for c in configs}
    if {"policy", "end_to_end"} <= kinds and len({c.phase_encoding for c in configs}) > 1:
        raise ValueError("train_all: the policies and the end-to-end networks need one phase "
                         "encoding (their policy layers are one stack)")
    if isinstance(arrays, dict):
        keys = [(c.network, *(getattr(c, f) for f in MEMBER_FIELDS)) for c in configs]
        if len(set(keys)) != len(keys):
            raise ValueError("train_all: two members with the same configuration and the "
                             f"same data would be the same network: {configs}")
    return _train(configs, arrays, out_dirs, stop_after, log_every, verbose, groups, names)


def _train(configs, arrays, out_dirs, stop_after, log_every, verbose, groups, names):
    """train_group's and train_all's training (their arguments, checked)."""
    shared = isinstance(arrays, dict)
    m_count = len(configs)
    arrays = [arrays] * m_count if shared else list(arrays)
    groups = [groups] * m_count if shared or groups is None else list(groups)
    if len(arrays) != m_count or len(groups) != m_count:
        raise ValueError(f"train_group: {len(arrays)} datasets / {len(groups)} groups for "
                         f"{m_count} configurations")
    if out_dirs is not None:
        if len(out_dirs) != m_count:
            raise ValueError(f"{len(out_dirs)} out_dirs for {m_count} configurations")
        if len({Path(d).resolve() for d in out_dirs}) != m_count:
            raise ValueError(f"train_group: two members share a run directory: {out_dirs}")
    cfg0 = configs[0]
    seeds = [int(c.seed) for c in configs]
    # the members by role: estimators E, policies P, end-to-end networks X; the loss and
    # learning-rate order of the compiled step is E + P + X, the fronts E + X, the backs P + X
    E = [m for m, c in enumerate(configs) if c.network == "estimator"]
    P = [m for m, c in enumerate(configs) if c.network == "policy"]
    X = [m for m, c in enumerate(configs) if c.network == "end_to_end"]
    order = E + P + X
    runs = [T._open_run(d, c, (c.seed,)) if d is not None else None
            for c, d in zip(configs, out_dirs or [None] * m_count)]
    start = _resume_step(runs)
    prepared = [T.prepare(c, a, r.norms if r else None, g)
                for c, a, g, r in zip(configs, arrays, groups, runs)]
    data = [p[0] for p in prepared]
    for who in (E + X, P):  # the history networks' inputs, the policies
        dims = {data[m].x_train.shape[-1] for m in who}
        if len(dims) > 1:
            raise ValueError(f"train_group: the members' inputs have different widths {dims}")
    widths = [d.y_train.shape[-1] for d in data]
    width = max([widths[m] for m in P + X], default=1)  # the backs' padded output
    counts = [int(d.x_train.shape[0]) for d in data]

    def rows(who, field, w=None):
        """The members' training arrays stacked, padded to the longest (and to w columns)."""
        if not who:
            return jnp.zeros((0, 1, 1), jnp.float32)
        n = max(counts[m] for m in who)
        arrs = [getattr(data[m], field) for m in who]
        return jnp.stack([_pad_rows(a if w is None else _pad_cols(a, w), n) for a in arrs])

    train_arrays = (rows(E + X, "x_train"), rows(E, "y_train"), rows(X, "y_train", width),
                    rows(P, "x_train"), rows(P, "y_train", width))
    cols = jnp.stack([(jnp.arange(width) < widths[m]).astype(jnp.float32) for m in P + X]) \
        if P + X else jnp.zeros((0, width), jnp.float32)

    def tests(who, w):
        return _test_chunks([data[m] for m in who], w) if who else (jnp.zeros((0, 1, 1, 1)),) * 3
    test = (tests(E, networks.STATE_DIM), tests(P, width), tests(X, width), cols)
    noise = jnp.asarray([c.input_noise for c in configs], jnp.float32)
    states, curves = [], []
    for c, r in zip(configs, runs):
        # learning.train's initial weights for the member's seed
        s = T._compiled(T._static(c))[0](jnp.asarray([c.seed], jnp.uint32))
        cv = {"epoch": [], "train_loss": [], "test_loss": [], "epoch_s": []}
        if r is not None:
            s, cv = T._restore(r, s)
            if c.epochs > r.step:
                cv.pop("precise_bn", None)
        states.append(jax.tree.map(lambda a: a[0], s))
        curves.append(cv)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs) if xs else None  # noqa: E731
    front = stack([states[m] for m in E] + [_split_e2e(states[m], "estimator") for m in X])
    back = stack([_pad_out(states[m], width) for m in P] +
                 [_pad_out(_split_e2e(states[m], "policy"), width) for m in X])
    c_h = configs[(E + X)[0]] if E + X else cfg0
    c_p = configs[P[0]] if P else cfg0
    test_fn, epoch_fn = _compiled(
        tuple(cfg0.estimator_hidden), tuple(cfg0.policy_hidden), width, len(E), len(X),
        len(P), c_h.phase_dim, c_p.phase_dim, any(configs[m].input_noise > 0 for m in E + X),
        any(configs[m].input_noise > 0 for m in P), float(cfg0.lr), int(cfg0.unroll))
    step_data = (*train_arrays, cols, noise[jnp.asarray(E + X, int)], noise[jnp.asarray(P, int)])
    labels = list(names) if names is not None else [
        c.action_space if c.network == "policy" else c.network for c in configs]
    mngrs = []
    if out_dirs is not None:
        for c, d, (_, in_n, out_n, _, _) in zip(configs, out_dirs, prepared):
            Path(d).mkdir(parents=True, exist_ok=True)
            T._write_json(Path(d) / "config.json", {"config": c.to_json(), "seeds": [c.seed],
                                                    "group": labels})
            T._write_json(Path(d) / "normalizers.json", {"in": in_n.to_json(),
                                                         "out": out_n.to_json()})
            mngrs.append(T._manager(d))

    def by_member(v):
        """The compiled step's values (order E + P + X) in the order of configs."""
        out = np.empty(m_count)
        out[order] = np.asarray(v)
        return out

    if "init_test_loss" not in curves[0]:
        init_te = by_member(test_fn(front, back, test))
        for cv, v in zip(curves, init_te):
            cv["init_test_loss"] = [float(v)]
    end = cfg0.epochs if stop_after is None else min(cfg0.epochs, start + stop_after)
    end = max(start, end)
    pos_f = {m: k for k, m in enumerate(E + X)}
    pos_b = {m: k for k, m in enumerate(P + X)}

    def member(m):
        """Member m's training state at its own width, with learning.train's seed axis."""
        take = lambda st, k: jax.tree.map(lambda a: a[k], st)  # noqa: E731
        if configs[m].network == "estimator":
            own = take(front, pos_f[m])
        elif configs[m].network == "policy":
            own = _cut_out(take(back, pos_b[m]), widths[m])
        else:
            own = _join_e2e(take(front, pos_f[m]), _cut_out(take(back, pos_b[m]), widths[m]))
        return jax.tree.map(lambda a: a[None], own)

    kind = "/".join(sorted({c.network for c in configs}))
    t_start = time.perf_counter()
    idx_f, idx_p = jnp.asarray(E + X, int), jnp.asarray(P, int)
    for e in range(start, end):
        t_e = time.perf_counter()
        scale = jnp.asarray([T.lr_scale(configs[m].lr_schedule, e, configs[m].epochs)
                             for m in order], jnp.float32)
        batches, keys, valid = _epoch_batches(seeds, e, counts, cfg0.batch_size)
        # (nb, members, ...): the scan's leading axis
        sw = lambda a, i: jnp.swapaxes(a[i], 0, 1)  # noqa: E731
        inp = (sw(batches, idx_f), sw(keys, idx_f), sw(valid, idx_f), sw(batches, idx_p),
               sw(keys, idx_p), sw(valid, idx_p))
        front, back, tr, te = epoch_fn(front, back, (*step_data, scale), inp,
                                       sw(valid, jnp.asarray(order, int)).astype(jnp.float32),
                                       test)
        tr, te = by_member(tr), by_member(te)  # waits for the epoch
        dt = round(time.perf_counter() - t_e, 4)
        for m, cv in enumerate(curves):
            cv["epoch"].append(e + 1)
            cv["train_loss"].append([float(tr[m])])
            cv["test_loss"].append([float(te[m])])
            cv["epoch_s"].append(dt)  # the group's epoch: every member's time
        if e == start:
            t0 = time.perf_counter()
        done = e + 1 - start
        if verbose and (done % log_every == 0 or e + 1 == end):
            speed = T.progress_speed(done, t0, t_start, cfg0.epochs - e - 1)
            losses = " ".join(f"{n} {v:.4f}" for n, v in zip(labels, te))
            tqdm.write(f"epoch {e + 1}/{cfg0.epochs} test {losses} ({m_count} "
                       f"{kind} networks together) {speed}")
        last = e + 1 == cfg0.epochs
        if out_dirs is not None and ((e + 1) % cfg0.checkpoint_every == 0 or e + 1 == end):
            for m, (c, d, mngr) in enumerate(zip(configs, out_dirs, mngrs)):
                precise = None
                if c.precise_bn and last:
                    precise = _precise(c, member(m), data[m], curves[m], e + 1)
                T._save(mngr, d, e + 1, member(m), curves[m], precise)
    results = []
    for m, (c, (_, in_n, out_n, _, _)) in enumerate(zip(configs, prepared)):
        s = member(m)
        stats = s.batch_stats
        if c.precise_bn and end == c.epochs and out_dirs is None and start < end:
            stats = _precise(c, s, data[m], curves[m], end)
        elif c.precise_bn and end == c.epochs and out_dirs is not None:
            stats = T._load_precise(Path(out_dirs[m]), end, stats) or stats
        results.append(T.TrainResult(c, (c.seed,), {"params": s.params, "batch_stats": stats},
                                     in_n, out_n, curves[m], end))
    return results


def _precise(c: T.TrainConfig, s: T.TrainState, data: T.Data, cv: dict, epoch: int):
    """Precise batch statistics of a member at its last epoch, recorded in its curves
    as learning.train.train_many records them."""
    precise = T._precise_stats(c, s.params, data, c.input_noise)
    fn = T._compiled(T._static(c))[1]
    cv["precise_bn"] = dict(epoch=epoch, input_noise=c.input_noise, seed=0,
                            test_loss_before=cv["test_loss"][-1],
                            test_loss_after=np.asarray(fn(s.replace(batch_stats=precise),
                                                          data)).tolist())
    return precise
