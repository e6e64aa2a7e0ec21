"""Which part of the estimated state costs the closed loop: the policy on the estimate
of one group of state components at a time, the ground truth elsewhere.

    python -m experiments.estimator_ablation --gait jump --policy RUN --estimator RUN \\
        [--data DATASET] [--episodes 50] [--seconds 5]

The PD (or any) policy and the estimator are two trained run directories
(learning.cli train). For each group of SoloEnv.state_vector (height, orientation,
linear velocity, angular velocity, joint positions, joint velocities, feet) the policy
gets the estimator's value of that group and the true value of the rest
(controllers.with_estimated), from the same perturbed starts as learning.cli evaluate;
"none" runs the estimator in the shadow of a policy on the true state (the PD law still
uses the noisy encoders, as on the robot), "all" is the estimator controller itself,
"unmeasured" estimates only what no sensor measures (height, orientation, linear
velocity, feet; the gyro and encoders give the rest, here their noise-free values).
Every run also records the estimator's closed-loop error per group (mean |estimate -
truth| over the steps before a failure, in units of the training data's std), beside
its error on the dataset's test rollouts when --data is given (the split of training).
Rows {gait, estimated, n, success_rate, error_<group>...} go to
experiments/results/estimator_ablation.json, a bar plot to estimator_ablation.png.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

GROUPS = {  # slices of SoloEnv.state_vector
    "height": (0, 1), "orientation": (1, 5), "lin_vel": (5, 8), "ang_vel": (8, 11),
    "joint_pos": (11, 23), "joint_vel": (23, 35), "feet": (35, 43),
}
# The groups the sensors do not measure (gyro: angular velocity; encoders: joints).
UNMEASURED = ("height", "orientation", "lin_vel", "feet")
RUNS = ("none", "all", *GROUPS, "unmeasured")  # every run, in table and plot order
# the complements, on request (--runs): the estimate of everything but one group, whose
# truth the policy gets (what a perfect sensor of that group would give)
ALL_BUT = tuple(f"all_but_{g}" for g in GROUPS)


def estimated_indices(name: str) -> list[int]:
    """The state components (of 43) whose estimate the policy gets in run `name`."""
    if name == "none":
        return []
    if name == "all":
        return list(range(43))
    if name == "unmeasured":
        return [i for g in UNMEASURED for i in range(*GROUPS[g])]
    if name in GROUPS:
        return list(range(*GROUPS[name]))
    if name in ALL_BUT:
        a, b = GROUPS[name.removeprefix("all_but_")]
        return [i for i in range(43) if not a <= i < b]
    raise ValueError(f"unknown run {name!r}; one of {', '.join(RUNS + ALL_BUT)}")


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gait", default="jump")
    p.add_argument("--policy", required=True, help="policy run directory")
    p.add_argument("--estimator", required=True, help="estimator run directory")
    p.add_argument("--data", default=None, help="the estimator's dataset (test-split errors)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--runs", nargs="*", default=list(RUNS), choices=RUNS + ALL_BUT,
                   help="which of none, all, the groups and unmeasured (the groups no "
                        "sensor measures) to run (default all of these), or all_but_GROUP: "
                        "the estimate of everything but that group")
    p.add_argument("--results-dir", default=None)
    p.add_argument("--no-write", action="store_true")
    return p.parse_args(argv)


def group_errors(err, std) -> dict:
    """{error_<group>: mean of err / std over the group's components}; err (..., 43)
    mean absolute errors per component, std (43,)."""
    import numpy as np

    z = np.asarray(err) / np.asarray(std)
    return {f"error_{g}": float(z[..., a:b].mean()) for g, (a, b) in GROUPS.items()}


def closed_loop_error(log, recs, std, log_every: int) -> dict:
    """Mean |estimate - truth| / std per group over every step of every episode before
    its failure (the first step, whose history is the first measurement repeated, left
    out)."""
    import numpy as np

    truth, est = (np.asarray(r) for r in recs)  # (N, T, 43)
    failed = np.asarray(log.failed)  # (N, S) sticky, every log_every steps
    t = truth.shape[1]
    first = np.where(failed.any(1), failed.argmax(1) * log_every, t)  # steps kept
    keep = np.arange(t)[None, :] < first[:, None]
    keep[:, 0] = False
    if not keep.any():
        return {f"error_{g}": None for g in GROUPS}
    err = np.abs(est - truth)[keep].mean(0)
    return group_errors(err, std)


def test_split_predictions(pred, config, data_dir):
    """(estimate, truth), both (K_test, T, 43), of an estimator (networks.Predictor,
    TrainConfig) on the test rollouts of its own split of data_dir."""
    import jax
    import numpy as np

    from learning import networks, store, train

    arrays, groups = store.load_aggregate([data_dir])
    x, y = train.inputs_targets(config, arrays)
    _, te = train.split_groups(groups, config.test_fraction, config.split_seed)
    fn = jax.jit(networks.apply)
    xt = x[te].reshape(-1, x.shape[-1])
    est = np.concatenate([np.asarray(fn(pred, xt[i:i + 8192])) for i in range(0, len(xt), 8192)])
    return est.reshape(y[te].shape), y[te]


def test_split_error(pred, config, data_dir) -> dict:
    """The estimator's (networks.Predictor, TrainConfig) per-group error on the test
    rollouts of its own split."""
    import numpy as np

    est, truth = test_split_predictions(pred, config, data_dir)
    err = np.abs(est - truth).reshape(-1, truth.shape[-1]).mean(0)
    return group_errors(err, pred.out_norm.std)


def plot(rows, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.8))
    names = [r["estimated"] for r in rows]
    a1.bar(names, [100 * r["success_rate"] for r in rows], color="tab:blue")
    a1.set_ylabel("success [%]")
    a1.set_title(f"{rows[0]['gait']}: policy on the estimate of one group, truth elsewhere",
                 fontsize=9)
    a1.tick_params(axis="x", rotation=45)
    shadow = next((r for r in rows if r["estimated"] == "none"), rows[0])
    g = list(GROUPS)
    w = 0.4
    a2.bar(np.arange(len(g)) - w / 2, [shadow[f"error_{k}"] or 0 for k in g], w,
           label="closed loop (policy on truth)")
    if shadow.get("test_error_height") is not None:
        a2.bar(np.arange(len(g)) + w / 2, [shadow[f"test_error_{k}"] for k in g], w,
               label="test rollouts")
    a2.set_xticks(np.arange(len(g)), g, rotation=45)
    a2.set_ylabel("estimator |error| / data std")
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def replot(path, gait: str) -> None:
    """The plot of every row of this device and gait in the results file (runs of
    several calls together), in the order of the --runs default."""
    import json

    from experiments import results_io

    dev = results_io.device_name()
    rows = [r for r in json.loads(path.read_text())["rows"]
            if r["gait"] == gait and r.get("device") == dev]
    rows.sort(key=lambda r: (RUNS + ALL_BUT).index(r["estimated"]))
    plot(rows, path.with_suffix(".png"))


def main(argv=None) -> None:
    args = parse(argv)
    import jax

    from experiments import results_io
    from learning import cli
    from learning import evaluate as E
    from learning.controllers import make_controller, with_estimated
    from mjx_solo.env import SoloEnv

    env = SoloEnv()
    pol, pcfg = cli.load_network(args.policy, "policy")
    est, ecfg = cli.load_network(args.estimator, "estimator")
    base = make_controller(env, args.gait, "estimator", pcfg.action_space, policy=pol,
                           estimator=est)  # the network's own estimate (measured=False)
    test_err = {}
    if args.data:
        test_err = {f"test_{k}": v for k, v in test_split_error(est, ecfg, args.data).items()}
    cfg = E.EvalConfig(gait=args.gait, episodes=args.episodes, seconds=args.seconds,
                       seed=args.seed).resolved()
    ctrls = {}
    for name in args.runs:
        ctrls[name] = with_estimated(base, estimated_indices(name))

    def record(s, meas, carry, tau):
        return env.state_vector(s), carry["estimate"]

    t0 = time.time()
    res = E.evaluate(env, ctrls, cfg, with_expert=False, record=record)
    std = est.out_norm.std
    commit = results_io.meta()["git_commit"]
    rows = []
    print(f"{'estimated':>12} {'success':>8}  closed-loop error / std: "
          + " ".join(f"{g:>11}" for g in GROUPS))
    for name in ctrls:
        errs = closed_loop_error(res["logs"][name], res["records"][name], std, cfg.log_every)
        r = dict(gait=args.gait, estimated=name, device=results_io.device_name(),
                 n=res[name]["n"], success_rate=res[name]["success_rate"],
                 seconds=cfg.seconds, seed=cfg.seed, policy=str(args.policy),
                 estimator=str(args.estimator), git_commit=commit,
                 train_epochs={"policy": cli.train_epochs(args.policy),
                               "estimator": cli.train_epochs(args.estimator)},
                 **errs, **test_err)
        rows.append(r)
        print(f"{name:>12} {r['success_rate']:>8.1%}  " + " ".join(
            f"{(errs[f'error_{g}'] if errs[f'error_{g}'] is not None else float('nan')):>11.3f}"
            for g in GROUPS))
    if test_err:
        print(f"{'test split':>12} {'':>8}  " + " ".join(
            f"{test_err[f'test_error_{g}']:>11.3f}" for g in GROUPS))
    print(f"{len(ctrls)} runs of {cfg.episodes} episodes x {cfg.seconds} s in "
          f"{time.time() - t0:.0f} s on {jax.devices()[0].device_kind}")
    if not args.no_write:
        path = cli.merge_rows("estimator_ablation", rows, ("gait", "estimated"),
                              args.results_dir)
        replot(path, args.gait)
        print("wrote", path)


if __name__ == "__main__":
    main()
