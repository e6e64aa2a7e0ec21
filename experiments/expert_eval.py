"""The NMPC expert alone from the evaluation's perturbed starts, under several ADMM settings.

    python -m experiments.expert_eval --gait jump --settings default "rho_scale=(1,0.5,1),relax=1.0"
    python -m experiments.expert_eval --gait trot --episodes 4 --seconds 1     # a CPU check

The starts are exactly those of the closed-loop evaluation (learning.evaluate: the gait's
nominal points from the default expert, eq. 6-7 perturbations at the collection scales,
seed 12345, invalid draws redrawn), so each setting's expert meets the same N starts and
a difference in success is the setting's, not the draw's. Each setting (`default`: the
gait's own; else K=V overrides as bench_centroidal --solver) runs every episode for
--seconds from a cold first replan, as in the evaluation. Rows {gait, centroidal (the
overrides), solver (the settings they resolve to), n, success_rate, fall_time_s,
failed_episodes, ...} go to experiments/results/expert_eval.json
(a rerun replaces its own (gait, centroidal, episodes, seconds, seed) rows), and the table
printed at the end says which starts fail under one setting and not the other.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def _setting(text: str) -> dict:
    from experiments.bench_centroidal import solver_settings

    return {} if text == "default" else solver_settings(text)


def solver_fields(cfg) -> dict:
    """The ADMM settings of a CentroidalConfig (an expert's, Expert.ccfg), every field
    bench_centroidal --solver may set: a row of `default` says which they were when it
    ran (the gaits' defaults change)."""
    from experiments.bench_centroidal import SOLVER_FIELDS

    return {k: (list(v) if isinstance(v := getattr(cfg, k), tuple) else v)
            for k in SOLVER_FIELDS}


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gait", default="jump")
    p.add_argument("--settings", nargs="+", type=_setting, default=[{}], metavar="K=V,...",
                   help="ADMM settings, one run each: 'default' (the gait's own) or "
                        "overrides as bench_centroidal --solver, e.g. "
                        "'rho_scale=(1,0.5,1),relax=1.0'")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=12345, help="the evaluation's start seed")
    p.add_argument("--no-write", action="store_true")
    return p.parse_args(argv)


def main(argv=None) -> list[dict]:
    a = parse(argv)
    import numpy as np

    from centroidal import mpc as MPC
    from experiments.bench_centroidal import solver_text
    from experiments.results_io import device_name
    from learning import evaluate as E
    from learning.cli import merge_rows
    from mjx_solo.env import SoloEnv

    try:
        cfg = E.EvalConfig(gait=a.gait, episodes=a.episodes, seconds=a.seconds,
                           seed=a.seed).resolved()
    except (KeyError, ValueError) as e:
        raise SystemExit(f"expert_eval: {e}") from None
    env, dev = SoloEnv(), device_name()
    t0 = time.perf_counter()
    points = E.nominal_points(env, a.gait)
    starts = E.perturbed_starts(env, points, cfg)
    print(f"{a.gait}: {a.episodes} starts ({E.n_redrawn(starts)} invalid draws redrawn), "
          f"nominal points in {time.perf_counter() - t0:.0f} s", flush=True)
    rows, failed = [], {}
    for over in a.settings:
        name = solver_text(over) or "default"
        expert = MPC.Expert(env, MPC.ExpertConfig(gait=a.gait, centroidal=over))
        print(f"{a.gait} [{name}]: {a.episodes} episodes x {a.seconds} s ...", flush=True)
        t0 = time.perf_counter()
        log = E.run_expert(expert, starts, cfg.seconds, cfg.command, cfg.log_every)
        wall = time.perf_counter() - t0
        m = E.episode_metrics(log, starts["t0"], cfg.seconds, cfg.velocity)
        s = E.summarize(m, starts["valid"], None, E.n_redrawn(starts))
        failed[name] = set(np.flatnonzero(~m["success"]).tolist())
        rows.append(dict(gait=a.gait, centroidal=solver_text(over),
                         solver=solver_fields(expert.ccfg), device=dev,
                         episodes=a.episodes, seconds=a.seconds, seed=a.seed, **s,
                         failed_episodes=sorted(failed[name]), wall_s=round(wall, 1)))
        print(f"{a.gait} [{name}]: {s['success_rate']:.1%} of {s['n']}, falls (quartiles, "
              f"s) {s['fall_time_s']}, {wall:.0f} s with the compile", flush=True)
    names = list(failed)
    print(f"\n{'setting':>40} {'success':>8} {'falls':>6}  fall only here")
    for r, name in zip(rows, names):
        others = set().union(*(failed[o] for o in names if o != name))
        print(f"{name:>40} {r['success_rate']:>8.1%} {len(failed[name]):>6}  "
              f"{sorted(failed[name] - others)}")
    if not a.no_write:
        path = merge_rows("expert_eval", rows, ("gait", "centroidal", "episodes", "seconds",
                                                "seed"))
        print("wrote", path)
    return rows


if __name__ == "__main__":
    main()
