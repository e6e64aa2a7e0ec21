"""DAgger with the NMPC as the interactive teacher (beyond the paper, which trains on
expert rollouts only, Algorithm 1).

    python -m learning.dagger --gait jump --data datasets/jump \\
        --policy runs/cpu/jump/policy_pd [--estimator runs/cpu/jump/estimator] \\
        --out runs/dagger/jump --rounds 2 --rollouts 96 --beta 0.8 --epochs 20

A policy trained on expert rollouts sees, in closed loop, states that its own small
errors lead to and that the data does not hold; its errors there compound. DAgger
(Ross et al., 2011) records the expert's action at the states the learner visits.
Here the MPC keeps planning every 50 ms from whatever state the mixture drives it to,
so it labels those states as it would act there.

Round k = 1 ... R (each step's output lives in OUT/round{k}/ and is skipped when done):
1. collect: as learning.collect from the base dataset's configuration (its episode
   length, start points and perturbation scales; seed base + 1000 k), but the applied
   torque is beta_k * expert + (1 - beta_k) * learner (beta_k = beta * decay^(k-1)), the
   learner being round k-1's policy, on the estimator's state when --estimator is
   given (the deployed system), else on the true state. The recorded action is the
   expert's. A rollout that falls is dropped whole and counted.
2. train: the policy (and the estimator) fine-tuned from round k-1 for --epochs on the
   aggregate [base data, round 1, ..., round k] (each dataset split by rollout on its
   own, train.split_groups; round k-1's normalizers kept).
3. evaluate: the round's networks from the evaluation starts (learning.evaluate,
   seed 12345, not the data's), success over --episodes x --seconds; round 0 (the
   given networks) is evaluated first from the same starts.
4. --control: the same fine-tuning (from round k-1's control) on the expert data
   alone, evaluated from the same starts: what the extra epochs give without DAgger.
Rows go to experiments/results/dagger.json (or --results-dir): gait, run (OUT's name),
round, input (state / estimator), action_space, n, success_rate, velocity_error, beta, samples
(aggregate), kept_rollouts, dropped_rollouts of the round's collection, train_epochs.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

ROUND0 = "round0"


def _round_dir(out: Path, k: int) -> Path:
    return out / f"round{k}"


def base_collect_config(data_dir, gait: str, **kw):
    """CollectConfig of the base dataset's manifest (scalar fields), with kw on top."""
    from learning import collect, store

    man = store.read_manifest(data_dir)
    c = man["config"]
    if c.get("gait") != gait:
        raise ValueError(f"{data_dir} holds a {c.get('gait')!r} dataset, not {gait!r}")
    fields = ("velocity", "skip_s", "nominal_s", "per_point", "episode_s", "scale", "seed",
              "contact_tol")
    cfg = collect.CollectConfig(gait=gait, **{f: c[f] for f in fields if f in c})
    cfg = replace(cfg, **kw)
    if cfg.resolved().to_json().get("scales") != c.get("scales"):
        raise ValueError(f"{data_dir} was collected with other perturbation scales than "
                         f"the gait's public ones; DAgger would not match its starts")
    return cfg


def _controllers(env, gait, policy_dir, estimator_dir):
    from learning import cli

    return cli.build_controllers(env, gait, str(policy_dir),
                                 str(estimator_dir) if estimator_dir else None)


def _evaluate(env, gait, policy_dir, estimator_dir, ecfg, points, path: Path) -> dict:
    """Success of the state (and estimator) controllers; cached in path (JSON)."""
    from experiments.results_io import atomic_write_text
    from learning import evaluate as E

    if path.exists():
        return json.loads(path.read_text())
    ctrls = _controllers(env, gait, policy_dir, estimator_dir)
    res = E.evaluate(env, ctrls, ecfg, points=points, with_expert=False)
    out = {name: res[name] for name in ctrls}
    out["action_space"] = next(iter(ctrls.values())).action_space
    atomic_write_text(path, json.dumps(out, indent=1))
    return out


def _train(net_dir, init_dir, data_dirs, epochs: int, lr: float):
    from learning import store, train

    if (Path(net_dir) / "config.json").exists() and train.read_run(net_dir).step == epochs:
        return
    base = train.read_run(init_dir)
    arrays, groups = store.load_aggregate(data_dirs)
    cfg = replace(base.config, epochs=epochs, lr=lr)
    train.train_many(cfg, arrays, base.seeds[:1], net_dir, groups=groups,
                     init_from=init_dir)


def run(gait: str, data, policy, out, estimator=None, rounds: int = 2, rollouts: int = 96,
        beta: float = 0.8, decay: float = 1.0, epochs: int = 20, lr: float = 5e-4,
        batch: int = 48, episodes: int = 100, seconds: float = 10.0,
        results_dir=None, control: bool = False, progress=print) -> list[dict]:
    """The DAgger loop of the module docstring; returns (and writes) the result rows."""
    from experiments.results_io import device_name
    from learning import cli, collect, store
    from learning.evaluate import EvalConfig
    from mjx_solo.env import SoloEnv

    if rounds < 1 or rollouts < 1 or epochs < 1 or not 0.0 <= beta <= 1.0 or decay <= 0:
        raise ValueError("need rounds, rollouts, epochs >= 1, beta in [0, 1], decay > 0")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = SoloEnv()
    ecfg = EvalConfig(gait=gait, episodes=episodes, seconds=seconds).resolved()
    points = cli.nominal_points(env, gait, out / "points.npz")
    pol, est = Path(policy), Path(estimator) if estimator else None
    pname, ename = pol.name, est.name if est is not None else None
    cpol, cest = pol, est  # the control: fine-tuned on the expert data only
    data_dirs = [Path(data)]
    rows, dev = [], device_name()

    def add_rows(k, ev, info, control=False):
        for name in ("state", "estimator"):
            if name in ev:
                r = ev[name]
                rows.append(dict(gait=gait, run=out.name, round=k, control=control, input=name,
                                 action_space=ev["action_space"], device=dev, n=r["n"],
                                 success_rate=r["success_rate"],
                                 velocity_error=r["velocity_error"], seconds=seconds, **info))
                progress(f"[dagger] round {k}{' control' if control else ''} {name}: "
                         f"success {r['success_rate']:.1%} of {r['n']}")
        # after every round, so a stopped run keeps the rounds it finished
        path = cli.merge_rows("dagger", rows, ("gait", "run", "round", "control", "input"),
                              results_dir)
        try:
            from experiments.figures import fig_dagger

            fig_dagger(path.parent, path.parent)
        except Exception as e:  # noqa: BLE001  (a plot never stops the run)
            progress(f"[dagger] no plot: {e!r}")

    n0 = store.read_manifest(data)["totals"]
    base_cfg = base_collect_config(data, gait, batch=batch)
    ev = _evaluate(env, gait, pol, est, ecfg, points, out / ROUND0 / "eval.json")
    add_rows(0, ev, dict(beta=1.0, samples=n0["samples"], kept_rollouts=n0["kept_rollouts"],
                         dropped_rollouts=n0["dropped_rollouts"], train_epochs=None))
    for k in range(1, rounds + 1):
        d = _round_dir(out, k)
        b = beta * decay ** (k - 1)
        ccfg = replace(base_cfg, beta=min(b, 1.0), seed=base_cfg.seed + 1000 * k,
                       learner=str(pol if est is None else f"{pol} + {est}"))
        learner = _controllers(env, gait, pol, est)["state" if est is None else "estimator"]
        steps = int(round(ccfg.resolved().episode_s / env.dt))
        t0 = time.perf_counter()
        progress(f"[dagger] round {k}: collect {rollouts} rollouts, beta {b:.3g}")
        collect.collect(ccfg, d / "data", rollouts * steps,
                        learner=learner if b < 1.0 else None)
        man = store.read_manifest(d / "data")["totals"]
        data_dirs.append(d / "data")
        progress(f"[dagger] round {k}: kept {man['kept_rollouts']}, dropped "
                 f"{man['dropped_rollouts']} ({time.perf_counter() - t0:.0f} s); train")
        _train(d / pname, pol, data_dirs, epochs, lr)
        if est is not None:
            _train(d / ename, est, data_dirs, epochs, lr)
        pol, est = d / pname, (d / ename if est is not None else None)
        ev = _evaluate(env, gait, pol, est, ecfg, points, d / "eval.json")
        total = sum(store.read_manifest(x)["totals"]["samples"] for x in data_dirs)
        add_rows(k, ev, dict(beta=b, samples=total, kept_rollouts=man["kept_rollouts"],
                             dropped_rollouts=man["dropped_rollouts"], train_epochs=epochs))
        if control:  # the same fine-tuning on the expert data alone
            _train(d / f"control_{pname}", cpol, [Path(data)], epochs, lr)
            if cest is not None:
                _train(d / f"control_{ename}", cest, [Path(data)], epochs, lr)
            cpol = d / f"control_{pname}"
            cest = d / f"control_{ename}" if cest is not None else None
            ev = _evaluate(env, gait, cpol, cest, ecfg, points, d / "eval_control.json")
            add_rows(k, ev, dict(beta=None, samples=n0["samples"], kept_rollouts=None,
                                 dropped_rollouts=None, train_epochs=epochs), control=True)
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m learning.dagger",
                                description="DAgger rounds with the NMPC as the teacher")
    p.add_argument("--gait", required=True)
    p.add_argument("--data", required=True, help="the expert dataset (learning.collect --out)")
    p.add_argument("--policy", required=True, help="run directory of the round-0 policy")
    p.add_argument("--estimator", default=None,
                   help="run directory of the round-0 estimator: the learner then acts on "
                        "its state, and it is fine-tuned too")
    p.add_argument("--out", required=True, help="directory of the rounds (resumed)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--rollouts", type=int, default=96, help="kept rollouts per round")
    p.add_argument("--beta", type=float, default=0.8,
                   help="expert's share of the torque (on jump 0.5 made the policy worse, "
                        "the mixture falling in 58%% of its rollouts; 0.8 helped)")
    p.add_argument("--decay", type=float, default=1.0, help="beta_k = beta * decay^(k-1)")
    p.add_argument("--epochs", type=int, default=20, help="fine-tune epochs per round")
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--batch", type=int, default=48, help="rollouts per collection call")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--results-dir", default=None)
    p.add_argument("--control", action="store_true",
                   help="also fine-tune the same epochs on the expert data alone and "
                        "evaluate it (the ablation: is it DAgger or the extra epochs?)")
    a = p.parse_args(argv)
    from centroidal.gaits import GAITS

    if a.gait not in GAITS:
        raise SystemExit(f"error: unknown gait {a.gait!r}; known gaits: {', '.join(GAITS)}")
    try:
        rows = run(a.gait, a.data, a.policy, a.out, a.estimator, a.rounds, a.rollouts,
                   a.beta, a.decay, a.epochs, a.lr, a.batch, a.episodes, a.seconds,
                   a.results_dir, a.control)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
