"""Push recovery (the paper's Fig. 4): the largest 1 ms horizontal push survived.

Notation: D directions theta_d = d * 360 / D deg (default D = 8: 0, 45, ..., 315),
measured from the robot's heading at the episode start (0 = forward, 90 = left);
E episodes per direction (the first E evaluation starts); B = D E rollouts, row
b = d E + e. A push of force F [N] acts for one 1 ms step at t_push = t0 + push_time,
impulse F dt [N s]; a rollout survives if no SoloEnv.failure happens in
[t0, t_push + after]. Bisection on F over [lo, hi] = [500, 3000] N (0.5 to 3 N s),
`iters` iterations, each one batched rollout of all B rows:
    mid = (lo + hi) / 2; survived -> lo = mid, else hi = mid.
The result per row is the final lo (the largest force found survivable, to within
(hi - lo) / 2^iters) and `verified` (some iteration survived; if none did, lo stays at
the bottom of the range and means "500 N or less, or a fall without the push").
method "grid" (for a GPU) finds the same forces in one batched rollout instead of
`iters` in sequence: the L = 2^iters - 1 forces lo + j (hi - lo) / 2^iters (j = 1..L)
that bisection can test, all at once (B L rows, row l B + b the level l + 1 of row b);
the result is the largest level below which every level survived (lo if the first
fell). Where survival is monotone in the force this is bisection's answer; where it is
not, it is the lower (a survived level above a fall does not count).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from learning import evaluate as E

METHODS = ("bisect", "grid")


@dataclass(frozen=True)
class PushConfig:
    directions: int = 8
    episodes: int = 1  # E, per direction
    push_time: float = 2.0  # s after the episode start
    after: float = 2.0  # s the robot must survive after the push
    force_range: tuple[float, float] = (500.0, 3000.0)  # N
    iters: int = 6  # resolution 2500 / 2^6 = 39 N (0.04 N s)
    method: str = "bisect"  # or "grid": the same forces in one batch (module docstring)

    def validate(self) -> PushConfig:
        lo, hi = self.force_range
        if self.directions < 1 or self.episodes < 1 or self.iters < 1:
            raise ValueError("PushConfig needs directions, episodes, iters >= 1")
        if self.method not in METHODS:
            raise ValueError(f"unknown push search method {self.method!r}; one of {METHODS}")
        if self.method == "grid" and self.iters > 10:
            raise ValueError(f"method 'grid' runs 2^iters - 1 forces at once: iters <= 10, "
                             f"got {self.iters}")
        if not 0 <= lo < hi:
            raise ValueError(f"force_range must be 0 <= lo < hi, got {self.force_range}")
        if not (self.push_time > 0 and self.after > 0):
            raise ValueError("push_time and after must be > 0")
        return self

    @property
    def seconds(self) -> float:
        return self.push_time + self.after

    def angles_deg(self) -> np.ndarray:
        return np.arange(self.directions) * 360.0 / self.directions


def bisect(survive: Callable[[np.ndarray], np.ndarray], n: int, lo: float, hi: float,
           iters: int):
    """Batched bisection: survive(force (n,)) -> (n,) bool, called `iters` times.
    Returns (lo (n,), hi (n,), verified (n,)); survivable forces stay in [lo, hi) if
    survival is monotone in the force."""
    lo, hi = np.full(n, lo, np.float64), np.full(n, hi, np.float64)
    verified = np.zeros(n, bool)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        ok = np.asarray(survive(mid), bool)
        if ok.shape != (n,):
            raise ValueError(f"survive must return ({n},) bools, got {ok.shape}")
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
        verified |= ok
    return lo, hi, verified


def grid(survive: Callable[[np.ndarray], np.ndarray], n: int, lo: float, hi: float,
         iters: int):
    """bisect's search as one call: survive(force (L n,)) -> (L n,) bool over the
    L = 2^iters - 1 levels lo + j (hi - lo) / 2^iters, j = 1..L (level-major: entry
    l n + i is row i at level l + 1). Returns (lo (n,), hi (n,), verified (n,)) as bisect:
    lo the highest level with it and every level below survived, hi the next one."""
    g = 2 ** iters
    levels = lo + (hi - lo) * np.arange(g + 1) / g  # [lo, L levels, hi]
    ok = np.asarray(survive(np.repeat(levels[1:-1], n)), bool)
    if ok.shape != ((g - 1) * n,):
        raise ValueError(f"survive must return ({(g - 1) * n},) bools, got {ok.shape}")
    ok = ok.reshape(g - 1, n)
    j = np.cumprod(ok, axis=0).sum(0)  # leading survived levels
    return levels[j], levels[j + 1], j > 0


def push_starts(starts: dict, cfg: PushConfig) -> dict:
    """The first E starts, tiled over the D directions (B = D E rows, numpy), with
    t_push set and the unit push direction (B, 2) in the world frame."""
    e = cfg.episodes
    if len(starts["t0"]) < e:
        raise ValueError(f"need at least {e} starts, got {len(starts['t0'])}")
    rows = {k: np.concatenate([np.asarray(a)[:e]] * cfg.directions) for k, a in starts.items()}
    theta = np.deg2rad(np.repeat(cfg.angles_deg(), e)) + rows["yaw0"]
    rows["direction"] = np.stack([np.cos(theta), np.sin(theta)], -1).astype(np.float32)
    rows["t_push"] = (rows["t0"] + cfg.push_time).astype(np.float32)
    return rows


def with_force(rows: dict, force) -> dict:
    """rows with wrench = force (B,) [N] along each row's direction, horizontal."""
    w = np.zeros((len(rows["t0"]), 6), np.float32)
    w[:, :2] = rows["direction"] * np.asarray(force, np.float32)[:, None]
    return {**rows, "wrench": w}


def push_recovery(run: Callable[[dict], object], starts: dict, cfg: PushConfig,
                  dt: float = 1e-3, progress=None) -> dict:
    """run(rows) -> Log (B, S, ...) of cfg.seconds-long rollouts (e.g. a partial of
    evaluate.run_controller / run_expert). Returns numpy arrays per row and per
    direction: force_n (B,), verified (B,), direction_deg (D,), max_impulse_ns (D,)
    (mean over the E episodes), min_impulse_ns (D,), verified_fraction (D,)."""
    cfg.validate()
    rows = push_starts(starts, cfg)
    n = len(rows["t0"])
    on_grid = cfg.method == "grid"
    levels = 2 ** cfg.iters - 1
    batch = {k: np.concatenate([a] * levels) for k, a in rows.items()} if on_grid else rows
    calls = iter(range(cfg.iters))

    def survive(force):
        ok = ~np.asarray(run(with_force(batch, force)).failed)[:, -1]
        if progress is not None:
            what = (f"{levels} forces x {n} rows in one batch" if on_grid
                    else f"iteration {next(calls) + 1}/{cfg.iters}")
            progress(f"[push] {what}: {ok.mean():.0%} survive")
        return ok

    lo, _, verified = (grid if on_grid else bisect)(survive, n, *cfg.force_range, cfg.iters)
    imp = (lo * dt).reshape(cfg.directions, cfg.episodes)
    return dict(force_n=lo, verified=verified, direction_deg=cfg.angles_deg(),
                max_impulse_ns=imp.mean(1), min_impulse_ns=imp.min(1),
                verified_fraction=verified.reshape(cfg.directions, -1).mean(1))


def controller_runner(ctrl, cfg: PushConfig, log_every: int = 10, mesh=None):
    """run(rows) for push_recovery from a learned controller."""
    return lambda rows: E.run_controller(ctrl, rows, cfg.seconds, log_every, mesh)


def expert_runner(expert, command, cfg: PushConfig, log_every: int = 10, mesh=None):
    """run(rows) for push_recovery from the NMPC expert."""
    return lambda rows: E.run_expert(expert, rows, cfg.seconds, command, log_every, mesh)


__all__ = ["METHODS", "PushConfig", "bisect", "controller_runner", "expert_runner", "grid",
           "push_recovery", "push_starts", "with_force"]
