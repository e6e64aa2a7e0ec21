"""Several networks trained as one vmapped group (beyond the paper: speed only, the same
networks and updates as one at a time).

A minibatch step of batch 64 through a 3 x 256 MLP leaves a GPU waiting on kernel
launches (NVIDIA H200: 16,100-16,400 steps/s per policy, no faster than a 2-core CPU),
so vmapping networks over a leading axis costs about one network's time. A group's
members are networks of one kind (policies, estimators or end-to-end networks) with the
same architecture and training schedule; each has its own data (one gait's dataset, say,
or the same dataset as another member) and may differ from the others in what only
shapes its data or its loss (MEMBER_FIELDS: the action space, the input noise, the
learning-rate schedule, the input floor, the start oversampling). So the torque,
structured and PD policies of three gaits train as one group of nine, and the three
gaits' estimators as one of three.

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
                 "start_oversample", "start_window_ms", "start_restarts")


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


@functools.lru_cache(maxsize=8)
def _compiled(static: T.TrainConfig, width: int):
    """Jitted (test_loss, epoch) of learning.train's functions for the group's network
    (a policy padded to `width` outputs), vmapped over the members: their state, lr scale,
    input noise, data, minibatches and column masks."""
    net = (networks.MLP(tuple(static.policy_hidden), width) if static.network == "policy"
           else static.network_module()[0])
    tl, _, steps = T.epoch_functions(static, net)

    def epoch(state, scale, noise, x_train, y_train, cols, batches, keys, valid, x_test,
              y_test, rows):
        state, losses = steps(state, scale, noise, x_train, y_train, cols, batches, keys,
                              valid)
        train_loss = jnp.sum(losses * valid) / jnp.sum(valid)
        return state, train_loss, tl(state, x_test, y_test, rows, cols)

    return jax.jit(jax.vmap(tl)), jax.jit(jax.vmap(epoch))


@functools.lru_cache(maxsize=16)
def _batches_fn(n: int, b: int):
    return jax.jit(lambda seed, e: T.epoch_batches(seed, e, n, b))


def _pad_rows(a, n: int):
    """a's leading axis padded with zeros to n."""
    return jnp.pad(a, [(0, n - a.shape[0])] + [(0, 0)] * (a.ndim - 1))


def _pad_cols(a, width: int):
    """a's last axis padded with zeros to width."""
    return jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, width - a.shape[-1])])


def _epoch_batches(seed: int, epoch: int, counts, b: int):
    """Each member's epoch_batches for its own sample count (drawn once per distinct
    count: the members of one dataset share them), padded with invalid steps to the
    longest: (batches (M, nb, b), keys (M, nb, 2), valid (M, nb))."""
    nb = max(n // b for n in counts)
    drawn = {n: _batches_fn(int(n), b)(seed, epoch) for n in set(counts)}
    valid = jnp.stack([jnp.arange(nb) < n // b for n in counts])
    return (jnp.stack([_pad_rows(drawn[n][0], nb) for n in counts]),
            jnp.stack([_pad_rows(drawn[n][1], nb) for n in counts]), valid)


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
    seed each, config.seed, the same for all) together. arrays: one schema dataset dict
    that every member trains on, or one per member (e.g. a gait's dataset each); groups:
    as train_many's, one value for all or, with arrays a list, one per member. out_dirs:
    one run directory per member (checkpoints, as learning.train.train_many writes them);
    existing ones are resumed from their latest common epoch. stop_after, log_every,
    verbose: as train_many; names: the members' labels in the progress lines. A
    TrainResult per member, in the order of configs."""
    configs = list(configs)
    shared = isinstance(arrays, dict)
    _check(configs, shared)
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
    seed, cfg0 = configs[0].seed, configs[0]
    seeds_arr = jnp.asarray([seed], jnp.uint32)
    runs = [T._open_run(d, c, (seed,)) if d is not None else None
            for c, d in zip(configs, out_dirs or [None] * m_count)]
    start = _resume_step(runs)
    prepared = [T.prepare(c, a, r.norms if r else None, g)
                for c, a, g, r in zip(configs, arrays, groups, runs)]
    data = [p[0] for p in prepared]
    dims = {d.x_train.shape[-1] for d in data}
    if len(dims) != 1:
        raise ValueError(f"train_group: the members' inputs have different widths {dims}")
    widths = [d.y_train.shape[-1] for d in data]
    width = max(widths)
    counts = [int(d.x_train.shape[0]) for d in data]
    n_max = max(counts)
    x_train = jnp.stack([_pad_rows(d.x_train, n_max) for d in data])
    y_train = jnp.stack([_pad_rows(_pad_cols(d.y_train, width), n_max) for d in data])
    x_test, y_test, rows = _test_chunks(data, width)
    cols = jnp.stack([(jnp.arange(width) < w).astype(jnp.float32) for w in widths])
    padded = cfg0.network == "policy"  # (the others' widths are equal: _check)
    noise = jnp.asarray([c.input_noise for c in configs], jnp.float32)
    states, curves = [], []
    for c, r in zip(configs, runs):
        init = T._compiled(T._static(c))[0]
        s = init(seeds_arr)  # learning.train's initial weights for this seed
        cv = {"epoch": [], "train_loss": [], "test_loss": [], "epoch_s": []}
        if r is not None:
            s, cv = T._restore(r, s)
            if c.epochs > r.step:
                cv.pop("precise_bn", None)
        states.append(jax.tree.map(lambda a: a[0], _pad_out(s, width) if padded else s))
        curves.append(cv)
    state = jax.tree.map(lambda *a: jnp.stack(a), *states)
    # the compiled group: member fields at one value (the noise is an argument, compiled
    # in when any member has some)
    fixed = {f: getattr(T.TrainConfig, f) for f in MEMBER_FIELDS}
    fixed["input_noise"] = max(c.input_noise for c in configs)
    static = T._static(replace(cfg0, **fixed))
    test_fn, epoch_fn = _compiled(static, width)
    labels = list(names) if names is not None else [c.action_space for c in configs]
    mngrs = []
    if out_dirs is not None:
        for c, d, (_, in_n, out_n, _, _) in zip(configs, out_dirs, prepared):
            Path(d).mkdir(parents=True, exist_ok=True)
            T._write_json(Path(d) / "config.json", {"config": c.to_json(), "seeds": [seed],
                                                    "group": labels})
            T._write_json(Path(d) / "normalizers.json", {"in": in_n.to_json(),
                                                         "out": out_n.to_json()})
            mngrs.append(T._manager(d))
    if "init_test_loss" not in curves[0]:
        init_te = np.asarray(test_fn(state, x_test, y_test, rows, cols))
        for cv, v in zip(curves, init_te):
            cv["init_test_loss"] = [float(v)]
    end = cfg0.epochs if stop_after is None else min(cfg0.epochs, start + stop_after)
    end = max(start, end)

    def member(m):
        """Member m's training state at its own width, with learning.train's seed axis."""
        own = _cut_out(state, widths[m]) if padded else state
        return jax.tree.map(lambda a: a[m][None], own)

    t_start = time.perf_counter()
    for e in range(start, end):
        t_e = time.perf_counter()
        scale = jnp.asarray([T.lr_scale(c.lr_schedule, e, c.epochs) for c in configs],
                            jnp.float32)
        batches, keys, valid = _epoch_batches(seeds_arr[0], e, counts, cfg0.batch_size)
        state, tr, te = epoch_fn(state, scale, noise, x_train, y_train, cols, batches, keys,
                                 valid, x_test, y_test, rows)
        tr, te = np.asarray(tr), np.asarray(te)  # waits for the epoch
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
                       f"{cfg0.network} networks together) {speed}")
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
        results.append(T.TrainResult(c, (seed,), {"params": s.params, "batch_stats": stats},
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
