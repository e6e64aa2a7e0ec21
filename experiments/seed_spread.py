"""Closed-loop success of every seed of a training run: how much of a result is the seed.

    python -m experiments.seed_spread --gait trot --policy RUN --estimator RUN \\
        [--seeds 0 1 2 3] [--cross] [--label NAME] [--episodes 100] [--seconds 10] \\
        [--points FILE]

RUN directories of `learning.cli train --seeds ...` hold one network per seed (trained
vmapped, at about the cost of one on a GPU). Seed s's policy runs on the true state and
on seed s's estimator (the pair trained side by side), every seed from the same
perturbed starts as `learning.cli evaluate` (the same --seed, --episodes, --seconds),
on a GPU as one batched rollout of all of them. A pair's number from one seed says
little where another seed of the same recipe differs by ten points: this prints each
seed, the mean, the worst and how many reach --target, and writes rows
{gait, label, seed, estimator_seed, input, n, success_rate, ...} plus a summary row per
input (seed "all") to experiments/results/seed_spread.json and a plot seed_spread.png.
--cross also runs every policy seed on every other seed's estimator (input
"estimator_cross"): whether a weak pair is one weak network (its row or column of the
matrix low) or the two together (only their own pair low).
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gait", default="trot")
    p.add_argument("--policy", required=True, help="policy run directory (several seeds)")
    p.add_argument("--estimator", default=None,
                   help="estimator run directory with the same seeds (omit: state only)")
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="default: every seed the policy run holds")
    p.add_argument("--label", default=None,
                   help="the recipe's name in the rows (default: the policy directory)")
    p.add_argument("--cross", action="store_true",
                   help="also each policy seed on every other seed's estimator")
    p.add_argument("--no-state", action="store_true",
                   help="leave out the policies on the true state")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=12345, help="the perturbed starts' seed")
    p.add_argument("--points", default=None, help="nominal start points (.npz, as "
                   "learning.cli evaluate --points)")
    p.add_argument("--target", type=float, default=0.95)
    p.add_argument("--results-dir", default=None)
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    if a.no_state and a.estimator is None:
        p.error("--no-state leaves nothing to run without --estimator")
    if a.cross and a.estimator is None:
        p.error("--cross pairs the policies with the estimator run's seeds: give --estimator")
    if a.episodes < 1 or a.seconds <= 0:
        p.error(f"--episodes must be >= 1 and --seconds > 0, got {a.episodes}, {a.seconds}")
    if not 0 < a.target <= 1:
        p.error(f"--target is a success fraction in (0, 1], got {a.target}")
    return a


def _name(seed: int, est_seed, inp: str) -> str:
    """A controller's name in the evaluation (s0/state, s0/estimator, s0/e1/estimator)."""
    return f"s{seed}/{inp}" if inp != "estimator_cross" else f"s{seed}/e{est_seed}/estimator"


def run_seeds(path, role: str) -> tuple:
    """The seeds a run directory holds (SystemExit with what to fix if it is none)."""
    from learning import cli, train

    try:
        return tuple(train.read_run(path).seeds)
    except (FileNotFoundError, ValueError) as e:
        cli._fail(f"--{role} {path}: {e}. Pass the --out directory of a finished "
                  f"`python -m learning.cli train --network {role} --seeds ...` run.")


def summary(rows: list[dict], target: float) -> list[dict]:
    """Per input (state / estimator / estimator_cross) over its rows (the seeds; the pairs
    for estimator_cross): mean, min, max and the count at or above target."""
    out = []
    for inp in dict.fromkeys(r["input"] for r in rows):
        s = [r["success_rate"] for r in rows if r["input"] == inp]
        out.append(dict(rows[0], seed="all", estimator_seed="all", input=inp, n_seeds=len(s),
                        success_rate=sum(s) / len(s), min_success=min(s),
                        max_success=max(s), at_target=sum(x >= target for x in s),
                        target=target, seeds=[r["seed"] for r in rows if r["input"] == inp]))
        for k in ("n", "fall_time_s", "velocity_error"):
            out[-1].pop(k, None)
    return out


def plot(rows: list[dict], path, target: float) -> None:
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    per = [r for r in rows if r["seed"] != "all"]
    groups = list(dict.fromkeys((r["gait"], r["label"]) for r in per))
    inputs = list(dict.fromkeys(r["input"] for r in per))
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(groups) * len(inputs)), 4.0))
    x = 0
    ticks = []
    for g in groups:
        for inp in inputs:
            s = [100 * r["success_rate"] for r in per if (r["gait"], r["label"]) == g
                 and r["input"] == inp]
            if not s:
                continue
            ax.scatter(np.full(len(s), x) + np.linspace(-0.15, 0.15, len(s)), s, s=22)
            ax.plot([x - 0.3, x + 0.3], [np.mean(s)] * 2, color="k", lw=1.5)
            ticks.append((x, f"{g[0]}\n{textwrap.fill(g[1], 16)}\n{inp}"))
            x += 1
        x += 0.5
    ax.axhline(100 * target, color="tab:red", ls="--", lw=1, label=f"{target:.0%}")
    ax.set_xticks([t for t, _ in ticks], [n for _, n in ticks], fontsize=7)
    ax.set_ylabel("success [%] (dots: seeds, bar: mean)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    args = parse(argv)
    import jax

    from experiments import results_io
    from learning import cli
    from learning import evaluate as E
    from learning.controllers import make_controller
    from mjx_solo.env import SoloEnv

    have = run_seeds(args.policy, "policy")
    if args.estimator is not None:
        est_have = run_seeds(args.estimator, "estimator")
        have = tuple(s for s in have if s in est_have)
    seeds = tuple(args.seeds) if args.seeds else have
    missing = [s for s in seeds if s not in have]
    if missing or not seeds:
        cli._fail(f"seeds {missing or list(seeds)} are not in both runs (they hold "
                  f"{list(have)}); pass --seeds from those")
    try:
        cfg = E.EvalConfig(gait=args.gait, episodes=args.episodes, seconds=args.seconds,
                           seed=args.seed).resolved()
    except ValueError as e:
        cli._fail(str(e))
    env = SoloEnv()
    # each seed's networks loaded once; every pairing of them is a controller
    pols = {s: cli.load_network(f"{args.policy}@{s}", "policy") for s in seeds}
    ests = ({s: cli.load_network(f"{args.estimator}@{s}", "estimator")[0] for s in seeds}
            if args.estimator is not None else {})
    pcfg = pols[seeds[0]][1]
    ctrls = {}  # (policy seed, estimator seed or None, input) -> Controller
    try:
        for s in seeds:
            pol = pols[s][0]
            if not args.no_state:
                ctrls[(s, None, "state")] = make_controller(env, args.gait, "state",
                                                            pcfg.action_space, policy=pol)
            partners = [s] + [e for e in ests if e != s and args.cross] if ests else []
            for e in partners:
                ctrls[(s, e, "estimator" if e == s else "estimator_cross")] = make_controller(
                    env, args.gait, "estimator", pcfg.action_space, policy=pol,
                    estimator=ests[e])
    except ValueError as e:
        cli._fail(str(e))
    points = (cli.nominal_points(env, args.gait, args.points) if args.points else None)
    t0 = time.time()
    try:
        res = E.evaluate(env, {_name(*k): c for k, c in ctrls.items()}, cfg,
                         points=points, with_expert=False)
    except ValueError as e:
        cli._fail(str(e))
    wall = time.time() - t0
    label = args.label or os.path.basename(os.path.normpath(args.policy))
    base = dict(gait=args.gait, label=label, device=results_io.device_name(),
                action_space=pcfg.action_space, episodes_seed=cfg.seed,
                seconds=cfg.seconds, policy=str(args.policy),
                estimator=None if args.estimator is None else str(args.estimator),
                git_commit=results_io.meta()["git_commit"],
                train_epochs=cli.train_epochs(args.policy),
                input_noise=pcfg.input_noise, vector_floor=pcfg.vector_floor,
                orientation_floor=pcfg.orientation_floor, lr_schedule=pcfg.lr_schedule,
                precise_bn=pcfg.precise_bn)
    rows = []
    for k in ctrls:
        r = res[_name(*k)]
        rows.append(dict(base, seed=k[0], estimator_seed=k[1], input=k[2], n=r["n"],
                         success_rate=r["success_rate"],
                         fall_time_s=r["fall_time_s"], velocity_error=r["velocity_error"]))
    summ = summary(rows, args.target)
    print(f"{args.gait} {label}: {len(ctrls)} controllers ({len(seeds)} seeds) x "
          f"{cfg.episodes} episodes x {cfg.seconds} s in {wall:.0f} s on "
          f"{jax.devices()[0].device_kind}")
    own = [r for r in rows if r["input"] != "estimator_cross"]
    print(f"{'seed':>6} " + " ".join(f"{inp:>15}" for inp in dict.fromkeys(
        r["input"] for r in own)))
    for s in seeds:
        print(f"{s:>6} " + " ".join(f"{r['success_rate']:>15.1%}" for r in own
                                     if r["seed"] == s))
    print(f"{'':>6} " + " ".join(f"{r['input']:>15}" for r in summ))
    for key, name in (("success_rate", "mean"), ("min_success", "worst")):
        print(f"{name:>6} " + " ".join(f"{r[key]:>15.1%}" for r in summ))
    print(f"{'>=' + format(args.target, '.0%'):>6} " + " ".join(
        f"{str(r['at_target']) + '/' + str(r['n_seeds']):>15}" for r in summ))
    if args.cross:
        rate = {(r["seed"], r["estimator_seed"]): r["success_rate"] for r in rows
                if r["estimator_seed"] is not None}
        print("policy seed (rows) x estimator seed (columns), with the estimator:")
        print(f"{'':>6} " + " ".join(f"{e:>7}" for e in seeds))
        for s in seeds:
            print(f"{s:>6} " + " ".join(f"{rate[(s, e)]:>7.1%}" for e in seeds))
    if not args.no_write:
        path = cli.merge_rows("seed_spread", rows + summ,
                              ("gait", "label", "seed", "estimator_seed", "input"),
                              args.results_dir)
        dev = base["device"]
        plot([r for r in json.loads(path.read_text())["rows"] if r.get("device") == dev],
             path.with_suffix(".png"), args.target)
        print("wrote", path)


if __name__ == "__main__":
    main()
