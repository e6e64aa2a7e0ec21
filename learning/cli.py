"""Command line for training and closed-loop evaluation.

    python -m learning.cli train --data DIR [DIR ...] --network policy --action-space pd
        --out DIR [--init-from RUN] [--state-from ESTIMATOR_RUN]
    python -m learning.cli evaluate --gait trot --policy DIR [--estimator DIR]
        [--end-to-end DIR] --episodes 100 --seconds 10 [--push] [--timing] [--write]

train on several --data directories trains on their aggregate (each split by rollout on
its own); --init-from fine-tunes an earlier run (learning.dagger does both).
evaluate runs, from the same perturbed starts: the expert (unless --no-expert), the
policy on the ground-truth state (--policy: input "state"), estimator + policy
(--policy and --estimator: "estimator"), the end-to-end network (--end-to-end:
"end_to_end"). --write stores rows in experiments/results (or --results-dir) by the
project's convention (experiments.results_io.write_results): eval_success
{gait, action_space, input, n, success_rate, velocity_error, ...}, push_recovery
{gait, action_space, input, direction_deg, max_impulse_ns, ...} and compute_time
{what, device, us_per_call}, and eval_episodes {gait, action_space, input, episode, point,
success, fall_time_s, ...}: one row per valid start (which starts fail, start by start);
rows of the same device and key are replaced, others kept.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROLE_FLAGS = {"policy": "--policy", "estimator": "--estimator", "end_to_end": "--end-to-end"}


def _fail(msg: str):
    raise SystemExit(f"error: {msg}")


PARENT_ENV = "SENSORLOCO_PARENT_PID"


def die_with_parent() -> None:
    """A process started with PARENT_ENV set to its parent's pid (experiments.reproduce's
    side-by-side trainings) gets SIGTERM when that parent dies, even by SIGKILL (Linux
    prctl PR_SET_PDEATHSIG), so no orphan keeps writing into a run directory. Set here, in
    the child, not in a preexec_fn: running Python between fork and exec of a
    multithreaded JAX process can deadlock. Exits if the parent is already gone."""
    pid = os.environ.pop(PARENT_ENV, None)  # not for this process's own children
    if not pid:
        return
    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the parent's clean-up stops us
        pass
    if os.getppid() != int(pid):  # it died before the prctl took effect
        raise SystemExit(f"error: the process that started this one ({pid}) is gone")


def network_spec(spec) -> tuple[Path, int | None]:
    """(run directory, trained seed or None) of a network argument: DIR, or DIR@SEED for
    one seed of a run that trained several (`learning.cli train --seeds 1 2`)."""
    s = str(spec)
    head, sep, tail = s.rpartition("@")
    if sep and tail.isdigit() and not Path(s).exists():
        return Path(head), int(tail)
    return Path(s), None


def load_network(spec, role: str):
    """(Predictor, TrainConfig) of the run directory `spec` (DIR or DIR@SEED, network_spec),
    checked to be a `role` network; SystemExit with what to fix otherwise."""
    from learning import train

    flag = ROLE_FLAGS[role]
    path, seed = network_spec(spec)
    try:
        res = train.load(path)
    except FileNotFoundError as e:
        _fail(f"{flag} {path}: {e}. Pass the --out directory of a finished "
              f"`python -m learning.cli train --network {role}` run.")
    except train.StaleRunError as e:
        _fail(f"{flag} {e}")
    except ValueError as e:
        _fail(f"{flag} {path}: {e}. The run directory is damaged: retrain it "
              f"(`python -m learning.cli train ... --out {path}` with a fresh directory).")
    if res.config.network != role:
        _fail(f"{flag} {path} holds a {res.config.network!r} network, not a {role!r} one")
    if seed is None and len(res.seeds) > 1:
        _fail(f"{flag} {path} holds the networks of seeds {list(res.seeds)}: name one as "
              f"{path}@{res.seeds[0]}")
    if seed is not None and seed not in res.seeds:
        _fail(f"{flag} {spec}: {path} holds seeds {list(res.seeds)}, not {seed}")
    return res.predictor(0 if seed is None else res.seeds.index(seed)), res.config


def train_epochs(spec) -> int:
    """Epochs trained in the run directory `spec` (DIR or DIR@SEED; its latest checkpoint:
    one is written at the last epoch), recorded beside evaluation rows."""
    from learning import train

    return int(train.read_run(network_spec(spec)[0]).step or 0)


def build_controllers(env, gait: str, policy=None, estimator=None, end_to_end=None,
                      with_state: bool = True) -> dict:
    """{input name: Controller} from run directories (None: not evaluated). with_state
    False leaves out the policy on the true state (only with an estimator)."""
    from learning.controllers import make_controller

    if estimator is not None and policy is None:
        _fail("--estimator needs --policy (the estimator's state goes to that policy)")
    if policy is None and end_to_end is None:
        _fail("give --policy DIR and/or --end-to-end DIR")
    if not with_state and policy is not None and estimator is None:
        _fail("--no-state leaves the policy out unless --estimator is given: add one")
    out = {}
    try:
        if policy is not None:
            pol, pcfg = load_network(policy, "policy")
            if with_state:
                out["state"] = make_controller(env, gait, "state", pcfg.action_space,
                                               policy=pol)
            if estimator is not None:
                est, _ = load_network(estimator, "estimator")
                out["estimator"] = make_controller(env, gait, "estimator", pcfg.action_space,
                                                   policy=pol, estimator=est)
        if end_to_end is not None:
            e2e, ecfg = load_network(end_to_end, "end_to_end")
            out["end_to_end"] = make_controller(env, gait, "end_to_end", ecfg.action_space,
                                                end_to_end=e2e)
    except ValueError as e:
        _fail(str(e))
    return out


def history_fields(c) -> dict:
    """Evaluation-row fields of a controller on measurements: its history (n_hist blocks
    of hist_pool ms) and, for the estimator, whether the sensors' components are its own."""
    if c.kind not in ("estimator", "end_to_end"):
        return {}
    return dict(n_hist=int(c.n_hist), hist_pool=int(c.hist_pool),
                **({"measured": c.measured} if c.kind == "estimator" else {}))


def merge_rows(name: str, rows: list[dict], keys: tuple[str, ...], out_dir=None,
               drop_others: bool = False):
    """write_results, keeping this device's earlier rows whose key differs (drop_others:
    keep no earlier row of any device, e.g. after a change of the expert)."""
    from experiments import results_io

    out = Path(out_dir) if out_dir else None
    if drop_others:
        return results_io.write_results(name, rows, out, merge_other_devices=False)
    return results_io.write_results(name, rows, out, keys=keys)


def nominal_points(env, gait: str, path, need_tau: bool = True) -> dict:
    """The gait's nominal start points, read from the .npz `path` if it exists (and was
    written for this gait), else computed (evaluate.nominal_points) and saved there.
    need_tau: a file without the start torques is refused (evaluations with zero start
    torques, --start-torque zero, can read one)."""
    import numpy as np

    from learning import evaluate as E

    path = Path(path)
    if path.exists():
        try:
            with np.load(path) as z:
                pts = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            _fail(f"--points {path}: unreadable ({e}); delete it to recompute")
        if str(pts.pop("gait", "")) != gait or not {"t", "q", "v", "contact"} <= set(pts):
            _fail(f"--points {path} was not written for gait {gait!r}; use another file")
        if need_tau and "tau" not in pts:
            _fail(f"--points {path} holds no start torques (written before they were "
                  "recorded); delete it to recompute")
        return pts
    print(f"[eval] nominal {gait} trajectory -> {path}")
    pts = E.nominal_points(env, gait)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_points(path, gait, pts)
    return pts


def save_points(path, gait: str, pts: dict) -> None:
    """Start points {t, q, v, contact, tau} as nominal_points (and --points) reads them."""
    import numpy as np

    np.savez(path, gait=np.array(gait), **pts)


def cmd_train(a) -> None:
    from learning import store, train

    if a.state_from:  # a wrong name fails before the dataset loads (read_run: no weights)
        hint = ("Pass the --out directory of a finished `python -m learning.cli train "
                "--network estimator` run.")
        try:
            run = train.read_run(a.state_from)
        except (FileNotFoundError, ValueError) as e:
            _fail(f"--state-from {a.state_from}: {e}. {hint}")
        if run.config.network != "estimator":
            _fail(f"--state-from {a.state_from}: a {run.config.network} network, not an "
                  f"estimator. {hint}")
        if run.step is None:
            _fail(f"--state-from {a.state_from}: no checkpoint saved yet. {hint}")
    try:
        arrays, groups = store.load_aggregate(a.data)
    except (FileNotFoundError, ValueError) as e:
        _fail(f"--data {' '.join(a.data)}: {e}")
    kw = dict(network=a.network, action_space=a.action_space, epochs=a.epochs, lr=a.lr,
              lr_schedule=a.lr_schedule, batch_size=a.batch_size, n_hist=a.n_hist,
              hist_pool=a.hist_pool, seed=a.seeds[0], unroll=a.unroll,
              input_noise=a.input_noise, start_oversample=a.start_oversample,
              start_window_ms=a.start_window_ms, precise_bn=a.precise_bn,
              state_from=a.state_from or "", start_restarts=a.start_restarts,
              phase_encoding=a.phase_encoding, vector_floor=a.vector_floor,
              orientation_floor=a.orientation_floor)
    if a.policy_hidden:
        kw["policy_hidden"] = tuple(a.policy_hidden)
    if a.estimator_hidden:
        kw["estimator_hidden"] = tuple(a.estimator_hidden)
    try:
        cfg = train.TrainConfig(**kw)
        res = train.train_many(cfg, arrays, a.seeds, a.out, stop_after=a.stop_after,
                               groups=groups, init_from=a.init_from)
    except FileNotFoundError as e:  # the fine-tune's start, or the estimator's checkpoint
        _fail(f"--init-from {a.init_from}: {e}" if a.init_from else str(e))
    except ValueError as e:
        _fail(str(e))
    print(json.dumps({"out": str(a.out), "epoch": res.epoch,
                      "test_loss": res.curves["test_loss"][-1] if res.curves["test_loss"]
                      else None}))


def cmd_precise_bn(a) -> None:
    from learning import store, train

    try:  # the run first: a wrong name fails before the dataset loads
        train.read_run(a.run)
    except (FileNotFoundError, ValueError) as e:
        _fail(f"--run {a.run}: {e}")
    try:
        arrays, groups = store.load_aggregate(a.data)
    except (FileNotFoundError, ValueError) as e:
        _fail(f"--data {' '.join(a.data)}: {e}")
    try:
        rec = train.write_precise_batch_stats(a.run, a.out, arrays, groups, a.input_noise,
                                              a.seed)
    except (FileNotFoundError, FileExistsError, ValueError) as e:
        _fail(str(e))
    print(json.dumps({"out": str(a.out), **rec}))


def cmd_evaluate(a) -> None:
    from experiments.results_io import device_name, meta
    from learning import evaluate as E
    from learning import push as PU
    from learning import timing, train
    from learning.evaluate import EvalConfig, evaluate
    from mjx_solo.env import STATE_VERSION, SoloEnv

    try:
        cfg = EvalConfig(gait=a.gait, episodes=a.episodes, seconds=a.seconds, scale=a.scale,
                         seed=a.seed, start_torque=a.start_torque,
                         redraw=not a.no_redraw).resolved()
    except ValueError as e:
        _fail(str(e))
    commit = meta()["git_commit"]  # the code this run imports (HEAD may move while it runs)
    env = SoloEnv()
    ctrls = build_controllers(env, a.gait, a.policy, a.estimator, a.end_to_end,
                              with_state=not a.no_state)
    points = (nominal_points(env, a.gait, a.points, need_tau=a.start_torque == "nominal")
              if a.points else None)
    try:
        res = evaluate(env, ctrls, cfg, points=points, with_expert=not a.no_expert)
    except ValueError as e:
        _fail(str(e))
    dev = device_name()
    run = dict(device=dev, seconds=cfg.seconds, scale=cfg.scale, seed=cfg.seed,
               command_v=cfg.velocity, git_commit=commit, state_version=STATE_VERSION)
    rows = [] if res["expert"] is None else [
        dict(gait=a.gait, action_space="nmpc", input="expert", **run, **res["expert"])]
    nets = [(role, p) for role, p in (("policy", a.policy), ("estimator", a.estimator),
                                      ("end_to_end", a.end_to_end)) if p]
    runs = {role: train.read_run(network_spec(p)[0]) for role, p in nets}  # latest checkpoints
    trained = {role: int(r.step or 0) for role, r in runs.items()}
    run |= dict(networks={role: str(p) for role, p in nets},
                train_input_noise={role: float(r.config.input_noise) for role, r in runs.items()})
    rows += [dict(gait=a.gait, action_space=c.action_space, input=name, **run, **res[name],
                  train_epochs=trained, **history_fields(c)) for name, c in ctrls.items()]
    push_rows, time_rows = [], []
    if a.push:
        pcfg = PU.PushConfig(episodes=a.push_episodes, iters=a.push_iters)
        runners = {name: (c.action_space, PU.controller_runner(c, pcfg)) for name, c in
                   ctrls.items()}
        if a.push_expert:
            runners["expert"] = ("nmpc", PU.expert_runner(E.expert_for(env, a.gait),
                                                          cfg.command, pcfg))
        for name, (space, run) in runners.items():
            print(f"[push] {name}: {pcfg.directions} directions x {pcfg.episodes} episodes")
            r = PU.push_recovery(run, res["starts"], pcfg, env.dt, progress=print)
            for i, deg in enumerate(r["direction_deg"]):
                push_rows.append(dict(gait=a.gait, action_space=space, input=name,
                                      direction_deg=float(deg), device=dev,
                                      max_impulse_ns=float(r["max_impulse_ns"][i]),
                                      min_impulse_ns=float(r["min_impulse_ns"][i]),
                                      verified_fraction=float(r["verified_fraction"][i]),
                                      episodes=pcfg.episodes, iters=pcfg.iters))
    if a.timing:
        cpu = f"cpu ({__import__('os').cpu_count()} cores)"
        for name, c in ctrls.items():
            us = timing.controller_us(c, a.timing_calls)
            time_rows.append(dict(what=f"{name} {c.action_space} action", gait=a.gait,
                                  device=cpu, us_per_call=us))
            print(f"[timing] {time_rows[-1]}")
        if not a.no_expert:
            us = timing.expert_replan_us(E.expert_for(env, a.gait), cfg.command)
            time_rows.append(dict(what="nmpc replan", gait=a.gait, device=cpu, us_per_call=us))
            print(f"[timing] {time_rows[-1]}")
    for r in rows:
        print(json.dumps(r))
    if a.write:
        merge_rows("eval_success", rows, ("gait", "action_space", "input"), a.results_dir)
        spaces = {"expert": "nmpc"} | {name: c.action_space for name, c in ctrls.items()}
        episodes = [dict(gait=a.gait, action_space=spaces[name], input=name, device=dev,
                         seed=cfg.seed, git_commit=commit, **e)
                    for name, m in res["metrics"].items()
                    for e in E.episode_rows(m, res["starts"])]
        merge_rows("eval_episodes", episodes, ("gait", "action_space", "input", "episode"),
                   a.results_dir)
        if push_rows:
            merge_rows("push_recovery", push_rows,
                       ("gait", "action_space", "input", "direction_deg"), a.results_dir)
        if time_rows:
            merge_rows("compute_time", time_rows, ("what", "gait"), a.results_dir)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m learning.cli", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train a network on a collected dataset")
    t.add_argument("--data", required=True, nargs="+",
                   help="dataset directory (learning.collect --out); several: their "
                        "aggregate, each split by rollout on its own (e.g. DAgger rounds)")
    t.add_argument("--network", required=True, choices=["policy", "estimator", "end_to_end"])
    t.add_argument("--action-space", default="pd", choices=["torque", "structured", "pd"])
    t.add_argument("--out", required=True, help="run directory (resumed if it exists)")
    t.add_argument("--epochs", type=int, default=500)
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--lr-schedule", default="constant", choices=["constant", "cosine"],
                   help="cosine: the rate falls from --lr towards 0 over --epochs")
    t.add_argument("--n-hist", type=int, default=10,
                   help="estimator / end_to_end: measurement blocks in the history input")
    t.add_argument("--hist-pool", type=int, default=1,
                   help="1 ms steps averaged into each block: the history spans "
                        "n-hist x hist-pool ms at the input width of n-hist")
    t.add_argument("--seeds", type=int, nargs="+", default=[0])
    t.add_argument("--unroll", type=int, default=1,
                   help="unroll of the epoch's minibatch scan (speed only; 4-8 on a GPU)")
    t.add_argument("--input-noise", type=float, default=0.0,
                   help="std of Gaussian noise on the normalized inputs while training, "
                        "in data stds (not on the phase): robustness to estimation errors")
    t.add_argument("--start-oversample", type=int, default=1,
                   help="repeat the first --start-window-ms steps of every training "
                        "rollout this many times per epoch (the padded-history start)")
    t.add_argument("--start-window-ms", type=int, default=300)
    t.add_argument("--start-restarts", type=int, default=0,
                   help="estimator / end_to_end: add this many cold starts per training "
                        "rollout, windows of --start-window-ms steps from random steps "
                        "with the history padded from their first measurement")
    t.add_argument("--precise-bn", action="store_true",
                   help="at the last epoch, also save batch-norm statistics over the whole "
                        "training split (loaded instead of the running averages)")
    t.add_argument("--state-from", default=None, metavar="ESTIMATOR_RUN",
                   help="policy: also train on this estimator's states from the data's "
                        "measurements (a second copy of every rollout, same targets and "
                        "split): robustness to the estimator it will run with")
    t.add_argument("--phase-encoding", default="linear", choices=["linear", "circle"],
                   help="circle: the phase as [sin, cos] of 2 pi phase, continuous where "
                        "it wraps")
    t.add_argument("--vector-floor", type=float, default=0.0, metavar="FRACTION",
                   help="policy: inside the base linear and the base angular velocity, no "
                        "component's input std below FRACTION of the vector's largest "
                        "(a sagittal gait's near-constant sideways velocity)")
    t.add_argument("--orientation-floor", type=float, default=0.0, metavar="FRACTION",
                   help="policy: inside the yaw-free orientation quaternion's x, y, z, no "
                        "component's input std below FRACTION of the largest (trot's "
                        "pitch and z vary far less than its roll)")
    t.add_argument("--policy-hidden", type=int, nargs="+", default=None)
    t.add_argument("--estimator-hidden", type=int, nargs="+", default=None)
    t.add_argument("--stop-after", type=int, default=None, help="epochs in this call")
    t.add_argument("--init-from", default=None,
                   help="run directory to fine-tune (its weights and normalizers)")
    t.set_defaults(fn=cmd_train)
    b = sub.add_parser("precise-bn", help="a copy of a trained run with its batch-norm "
                       "statistics recomputed over the whole training split")
    b.add_argument("--run", required=True, help="run directory of learning.cli train")
    b.add_argument("--data", required=True, nargs="+", help="the dataset(s) it was trained on")
    b.add_argument("--out", required=True, help="the new run directory (must not exist)")
    b.add_argument("--input-noise", type=float, default=None,
                   help="input noise of the passes, in data stds (default: the run's own, "
                        "the inputs as its layers saw them in training)")
    b.add_argument("--seed", type=int, default=0, help="minibatch order and noise")
    b.set_defaults(fn=cmd_precise_bn)
    e = sub.add_parser("evaluate", help="closed-loop evaluation against the expert")
    e.add_argument("--gait", default="trot")
    seed_help = "run directory of learning.cli train; DIR@SEED: that seed of a run of several"
    e.add_argument("--policy", default=None, help=seed_help)
    e.add_argument("--estimator", default=None, help=seed_help)
    e.add_argument("--end-to-end", default=None, help=seed_help)
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--seconds", type=float, default=10.0)
    e.add_argument("--scale", type=float, default=1.0, help="x the collection scales")
    e.add_argument("--seed", type=int, default=12345)
    e.add_argument("--start-torque", choices=("nominal", "zero"), default="nominal",
                   help="torques before each start, felt by the first accelerometer reading: "
                        "the nominal trajectory's, or zero (a limp robot: near free fall, "
                        "as for datasets collected before start torques)")
    e.add_argument("--no-redraw", action="store_true",
                   help="run invalid starts (a foot in the floor) and leave them out, instead "
                        "of replacing them by further draws (N valid episodes)")
    e.add_argument("--points", default=None,
                   help=".npz cache of the nominal start points (written if missing)")
    e.add_argument("--no-expert", action="store_true",
                   help="skip the expert (its rollouts and its replan timing)")
    e.add_argument("--no-state", action="store_true",
                   help="skip the policy on the true state (with --estimator)")
    e.add_argument("--push", action="store_true", help="push recovery search")
    e.add_argument("--push-episodes", type=int, default=1, help="starts per direction")
    e.add_argument("--push-iters", type=int, default=6)
    e.add_argument("--push-expert", action="store_true", help="also push the expert")
    e.add_argument("--timing", action="store_true", help="compute time per action")
    e.add_argument("--timing-calls", type=int, default=1000)
    e.add_argument("--write", action="store_true", help="write results JSON")
    e.add_argument("--results-dir", default=None)
    e.set_defaults(fn=cmd_evaluate)
    return p


def main(argv=None) -> None:
    die_with_parent()
    a = parser().parse_args(argv)
    if a.command == "evaluate":
        from centroidal.gaits import GAITS

        if a.gait not in GAITS:
            _fail(f"unknown gait {a.gait!r}; known gaits: {', '.join(GAITS)}")
    a.fn(a)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
