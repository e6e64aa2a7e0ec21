"""The policies of several action spaces trained as one vmapped group (beyond the paper:
speed only, the same networks and updates as one at a time).

A minibatch step of batch 64 through a 3 x 256 MLP leaves a GPU waiting on kernel
launches (NVIDIA H200: 16,100-16,400 steps/s per policy, no faster than a 2-core CPU),
so vmapping networks over a leading axis costs about one network's time. The torque,
structured and PD policies of a gait read the same input (state and phase, the same
normalizer) and differ in their targets and output widths (12, 36, 12). Here each
member's output layer is padded with zero columns to the widest, its loss masked to
its own columns (the mean L1 over them, as learning.train): the padded weights get zero
gradients and Adam leaves them at zero, the shuffle and input noise come from the same
seed, so each member follows the updates learning.train.train_many would make (up to
float rounding of the batched products). Each member is saved as a run directory of
its own (config.json, normalizers.json, orbax checkpoints at its own width), which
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


def _check(configs) -> None:
    if len(configs) < 2:
        raise ValueError("train_group needs two or more configurations")
    spaces = [c.action_space for c in configs]
    if len(set(spaces)) != len(spaces):
        raise ValueError(f"train_group: one configuration per action space, got {spaces}")
    for c in configs:
        if c.network != "policy":
            raise ValueError(f"train_group trains policies (one input, one normalizer), "
                             f"not a {c.network} network")
        if c.state_from:
            raise ValueError("train_group: state_from is not supported; train that policy "
                             "with learning.train.train_many")
    a = [replace(c, action_space="pd") for c in configs]
    if any(x != a[0] for x in a[1:]):
        raise ValueError("train_group: the configurations may differ only in action_space, "
                         f"got {configs}")


def _pad_out(tree, width: int):
    """Leaves under an "out" layer (kernel (.., 256, d), bias (.., d)) padded with zero
    columns to width: params, or Adam's moments of them."""
    def pad(path, a):
        if len(path) >= 2 and getattr(path[-2], "key", None) == "out":
            return jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, width - a.shape[-1])])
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
    """Jitted (test_loss, epoch) of learning.train's epoch functions for the padded
    policy, vmapped over the members (their state, targets and column masks; the
    inputs, seed and shuffle shared)."""
    tl, ep = T.epoch_functions(static, networks.MLP(tuple(static.policy_hidden), width))
    members = (0, None, None, None, None, 0, 0, None, 0, None)
    return (jax.jit(jax.vmap(tl, in_axes=(0, None, 0, None, 0))),
            jax.jit(jax.vmap(ep, in_axes=members)))


def train_group(configs, arrays: dict, out_dirs=None, stop_after: int | None = None,
                log_every: int = 10, verbose: bool = True, groups=None) -> list[T.TrainResult]:
    """Train the policies of `configs` (differing only in action_space; one seed each,
    config.seed) together. out_dirs: one run directory per member (checkpoints, as
    learning.train.train_many writes them); existing ones are resumed when all hold the
    same epoch. stop_after, log_every, verbose, groups: as train_many. A TrainResult per
    member, in the order of configs."""
    configs = list(configs)
    _check(configs)
    if out_dirs is not None and len(out_dirs) != len(configs):
        raise ValueError(f"{len(out_dirs)} out_dirs for {len(configs)} configurations")
    seed, cfg0 = configs[0].seed, configs[0]
    seeds_arr = jnp.asarray([seed], jnp.uint32)
    runs = [T._open_run(d, c, (seed,)) if d is not None else None
            for c, d in zip(configs, out_dirs or [None] * len(configs))]
    if any(r is not None for r in runs):
        steps = {r.step if r is not None else 0 for r in runs}
        if len(steps) != 1:
            raise ValueError(f"train_group: the members' run directories hold different "
                             f"epochs {sorted(steps)}; resume them one by one with "
                             "learning.train.train_many")
    prepared = [T.prepare(c, arrays, r.norms if r else None, groups)
                for c, r in zip(configs, runs)]
    data = [p[0] for p in prepared]
    if any(not np.array_equal(np.asarray(d.x_train), np.asarray(data[0].x_train))
           for d in data[1:]):
        raise ValueError("train_group: the members' inputs differ (normalizers of other "
                         "data?); train them one by one")
    widths = [d.y_train.shape[-1] for d in data]
    width = max(widths)
    pad = lambda a: jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, width - a.shape[-1])])  # noqa: E731
    y_train = jnp.stack([pad(d.y_train) for d in data])
    y_test = jnp.stack([pad(d.y_test) for d in data])
    cols = jnp.stack([(jnp.arange(width) < w).astype(jnp.float32) for w in widths])
    states, curves = [], []
    for c, r in zip(configs, runs):
        init = T._compiled(T._static(c))[0]
        s = init(seeds_arr)  # learning.train's initial weights for this seed
        cv = {"epoch": [], "train_loss": [], "test_loss": [], "epoch_s": []}
        if r is not None:
            s, cv = T._restore(r, s)
            if c.epochs > r.step:
                cv.pop("precise_bn", None)
        states.append(jax.tree.map(lambda a: a[0], _pad_out(s, width)))
        curves.append(cv)
    state = jax.tree.map(lambda *a: jnp.stack(a), *states)
    start = runs[0].step if runs[0] is not None else 0
    static = T._static(replace(cfg0, action_space="pd"))
    test_fn, epoch_fn = _compiled(static, width)
    x_train, x_test, rows = data[0].x_train, data[0].x_test, data[0].mask
    mngrs = []
    if out_dirs is not None:
        for c, d, (_, in_n, out_n, _, _) in zip(configs, out_dirs, prepared):
            Path(d).mkdir(parents=True, exist_ok=True)
            T._write_json(Path(d) / "config.json", {"config": c.to_json(), "seeds": [seed],
                                                    "group": [x.action_space for x in configs]})
            T._write_json(Path(d) / "normalizers.json", {"in": in_n.to_json(),
                                                         "out": out_n.to_json()})
            mngrs.append(T._manager(d))
    if "init_test_loss" not in curves[0]:
        init_te = np.asarray(test_fn(state, x_test, y_test, rows, cols))
        for cv, v in zip(curves, init_te):
            cv["init_test_loss"] = [float(v)]
    end = cfg0.epochs if stop_after is None else min(cfg0.epochs, start + stop_after)
    end = max(start, end)
    members = [c.action_space for c in configs]

    def member(m):
        """Member m's training state at its own width, with learning.train's seed axis."""
        return jax.tree.map(lambda a: a[m][None], _cut_out(state, widths[m]))

    t_start = time.perf_counter()
    for e in range(start, end):
        t_e = time.perf_counter()
        scale = jnp.float32(T.lr_scale(cfg0.lr_schedule, e, cfg0.epochs))
        state, tr, te = epoch_fn(state, seeds_arr[0], e, scale, x_train, y_train, cols,
                                 x_test, y_test, rows)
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
            losses = " ".join(f"{n} {v:.4f}" for n, v in zip(members, te))
            tqdm.write(f"epoch {e + 1}/{cfg0.epochs} test {losses} (policies together) "
                       f"{speed}")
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
