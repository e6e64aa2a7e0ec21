"""Reproduce the paper end to end: data, networks, closed-loop evaluation, figures, report.

    python -m experiments.reproduce                 # paper scale (a GPU), all gaits
    python -m experiments.reproduce --quick         # 2-core CPU, trot, small sizes
    python -m experiments.reproduce --gaits trot --stages collect train
    python -m experiments.reproduce --epochs 60 jump=200 --input-noise 1.0 trot=0.1

--epochs, --input-noise, --vector-floor and --lr-schedule take one value for every gait
and GAIT=VALUE items for one gait each (the recipes that reached the 95% on a 2-core CPU
differ: trot wants input noise 0.1, jump 1.0 and more epochs).

Stages, in order, each over every gait before the next (each resumable; a finished
stage is kept and skipped; --group-gaits trains the networks of all gaits together):
  collect   expert data from perturbed starts (learning.collect) -> WORK/GAIT/data
  train     the five networks of the paper (torque, structured and PD policies on the
            state, the estimator, the end-to-end PD network) -> WORK/GAIT/nets/NAME;
            with --seeds K, K seeds of each (--seed, --seed + 1, ...; the others in
            WORK/GAIT/nets/seedS/NAME), trained vmapped with --group-policies/--group-gaits
  select    beyond the paper, with --seeds K > 1: the seed of each network that closed-
            loop validation rollouts pick, from starts drawn apart from the evaluation's
            (another seed of the perturbations): each policy seed on the true state, every
            PD policy seed with every estimator seed (the deployed pair is chosen
            together), each end-to-end seed; the later stages use the chosen ones, and
            RESULTS/seed_selection.json holds every candidate's validation success (the
            spread a single seed would be a draw from). With one seed: nothing to choose
  evaluate  closed-loop success of the expert, of every policy on the ground-truth
            state and on the estimator's state, and of the end-to-end network, from
            the same perturbed starts; velocity tracking traces for Fig. 2
  push      push recovery (Fig. 4) of the PD policy with the estimator and of the expert
  timing    compute time per action of each controller and per NMPC replan (CPU)
  dagger    beyond the paper: DAgger rounds with the NMPC as teacher (learning.dagger)
            for the deployed PD policy + estimator, beside a control fine-tuned the
            same epochs on the expert data alone -> WORK/GAIT/dagger, RESULTS/dagger.json
            (by default at paper scale; with --quick only when named in --stages)
and then, over all gaits: figures (Fig. 2, 3, 4 as PNG) and the report (REPORT.md).
A stage's marker WORK/GAIT/STAGE.json holds its rows and wall time; results go to
RESULTS/{eval_success, eval_episodes, push_recovery, timing, train_time,
pipeline_stages, seed_selection}.json by the project's convention. RESULTS is experiments/results at
paper scale and experiments/output/quick/results with --quick (the committed
paper-scale results are not overwritten by a quick run).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

ROOT = Path(__file__).resolve().parent
STAGES = ("collect", "train", "select", "evaluate", "push", "timing", "dagger")
# (run name, network, action space): the paper's five networks for one gait
NETWORKS = (("policy_torque", "policy", "torque"), ("policy_structured", "policy", "structured"),
            ("policy_pd", "policy", "pd"), ("estimator", "estimator", "pd"),
            ("end_to_end", "end_to_end", "pd"))
# learning.train.TrainConfig's defaults of the options a train marker records (a marker
# from before an option existed was trained with its default)
TRAIN_DEFAULTS = dict(input_noise=0.0, n_hist=10, hist_pool=1, start_oversample=1,
                      start_window_ms=300, lr_schedule="constant", precise_bn=False,
                      phase_encoding="linear", vector_floor=0.0, orientation_floor=0.0)
# what a train marker records beyond TrainConfig's fields, with the value of a marker
# from before it existed
MARKER_DEFAULTS = dict(TRAIN_DEFAULTS, policy_phase_encoding="linear", seeds=1,
                       seed_networks=[])
# the options of the networks that read the measurements (the policies keep the defaults,
# but for the phase encoding: --policy-phase-encoding)
HISTORY_OPTIONS = ("n_hist", "hist_pool", "start_oversample", "start_window_ms",
                   "phase_encoding")
# learning.train.LR_SCHEDULES (not imported here: it pulls in jax and optax at start-up)
LR_SCHEDULES = ("constant", "cosine")
# --recipe: the training options of a reproduction, each overridden by its own flag.
# paper: the paper's training (the flags' defaults; --seeds and --seed-networks: one seed).
# tuned: the options beyond the paper with which each gait's PD policy + estimator reached
# issue 6's 95% at paper scale (README, "Reproduction"): policy input noise (trot's 0.1,
# the others' 1.0), a cosine learning rate for the jump, the bound's velocity floor and
# the trot's orientation floor, a 200 ms pooled measurement history with the rollouts'
# starts oversampled, precise batch-norm statistics, and for the trot four seeds of the
# PD policy and the estimator, the pair chosen by validation. Measured with this flag on
# an H200: trot alone (h200_tuned_trot), jump and bound together (h200_tuned_jump_bound);
# the three gaits in one run not yet
RECIPES = {
    "paper": dict(input_noise=["0.0"], vector_floor=["0.0"], orientation_floor=["0.0"],
                  n_hist=10, hist_pool=1, start_oversample=1, lr_schedule=["constant"],
                  precise_bn=False),
    "tuned": dict(input_noise=["1.0", "trot=0.1"], vector_floor=["0.0", "bound=0.25"],
                  orientation_floor=["0.0", "trot=0.25"], n_hist=20, hist_pool=10,
                  start_oversample=4, lr_schedule=["constant", "jump=cosine"],
                  precise_bn=True, seeds=["1", "trot=4"],
                  seed_networks=["policy_pd", "estimator"]),
}


def per_gait(items, flag: str, convert, default) -> dict:
    """An option's values: `V` for every gait, `GAIT=V` for one -> {None: V, GAIT: V}
    (None holds the value of the gaits not named). Unknown gaits and bad values raise
    ValueError naming the option."""
    from centroidal.gaits import get_gait

    out, seen = {None: default}, set()
    for item in items or ():
        gait, sep, text = str(item).rpartition("=")
        if sep:
            try:
                get_gait(gait)
            except (KeyError, ValueError) as e:
                raise ValueError(f"{flag} {item}: {e}") from None
        try:
            value = convert(text)
        except ValueError as e:
            raise ValueError(f"{flag} {item}: {e}") from None
        key = gait if sep else None
        if key in seen:
            raise ValueError(f"{flag} {' '.join(map(str, items))}: "
                             f"{gait if sep else 'every gait'}'s value given twice")
        seen.add(key)
        out[key] = value
    return out


def _epochs(text: str) -> int:
    n = int(text)
    if n < 1:
        raise ValueError(f"epochs must be >= 1, got {n}")
    return n


def _noise(text: str) -> float:
    x = float(text)
    if not x >= 0:  # NaN too
        raise ValueError(f"input noise must be >= 0, got {text}")
    return x


def _floor(text: str) -> float:
    x = float(text)
    if not 0 <= x <= 1:  # NaN too
        raise ValueError(f"vector floor must be in [0, 1], got {text}")
    return x


def _seeds(text: str) -> int:
    n = int(text)
    if n < 1:
        raise ValueError(f"seeds must be >= 1, got {n}")
    return n


def _schedule(text: str) -> str:
    if text not in LR_SCHEDULES:
        raise ValueError(f"unknown learning-rate schedule {text!r}; one of {LR_SCHEDULES}")
    return text


@dataclass(frozen=True)
class Scale:
    """Sizes of one reproduction run."""

    samples: dict  # kept samples per gait
    collect_batch: int  # rollouts per collection batch
    episode_s: float
    epochs: int
    batch_size: int
    eval_episodes: int
    eval_seconds: float
    push_episodes: int
    push_iters: int
    push_time: float
    push_after: float
    timing_calls: int
    unroll: int = 1  # training scan unroll (speed only)
    checkpoint_every: int = 10  # epochs between a network's checkpoints (resume points)
    # DAgger (stage dagger): rounds, kept mixed rollouts per round, fine-tune epochs per
    # round, rollouts per collection call, expert's share of the torque
    dagger_rounds: int = 3
    dagger_rollouts: int = 96
    dagger_epochs: int = 20
    dagger_batch: int = 48
    dagger_beta: float = 0.8


# collect_batch 104 (divisible by 1, 2, 4, 8 devices): one batch of 3 s rollouts is
# 312,000 samples, enough at the kept fractions measured (trot 98%, jump 91%, bound 100%);
# 256 overshot the trot's 264,450 to 768,000.
PAPER = Scale(samples={"trot": 264_450, "jump": 266_350, "bound": 220_500}, collect_batch=104,
              episode_s=3.0, epochs=500, batch_size=64, eval_episodes=100, eval_seconds=10.0,
              push_episodes=1, push_iters=6, push_time=2.0, push_after=2.0, timing_calls=1000,
              unroll=8, checkpoint_every=50)
QUICK = Scale(samples={"trot": 9_000, "jump": 9_000, "bound": 9_000}, collect_batch=4,
              episode_s=1.5, epochs=4, batch_size=64, eval_episodes=4, eval_seconds=1.5,
              push_episodes=1, push_iters=3, push_time=0.5, push_after=0.5, timing_calls=200,
              dagger_rounds=1, dagger_rollouts=4, dagger_epochs=2, dagger_batch=4)


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="2-core CPU sizes (make demo)")
    p.add_argument("--recipe", default="paper", choices=sorted(RECIPES),
                   help="the training options' defaults: paper (the paper's training) or "
                        "tuned (beyond the paper: the options with which each gait's PD "
                        "policy + estimator reached 95%% in its own runs, RECIPES in this "
                        "file); a flag given explicitly wins over its recipe's value")
    p.add_argument("--gaits", nargs="+", default=None,
                   help="default: trot jump bound (paper), trot (--quick)")
    p.add_argument("--stages", nargs="+", default=None,
                   choices=list(STAGES) + ["figures", "report"],
                   help="default: all (--quick: all but dagger)")
    p.add_argument("--work", type=Path, default=None,
                   help="datasets, checkpoints, stage markers (default runs/paper or "
                        "runs/quick)")
    p.add_argument("--results", type=Path, default=None, help="results directory")
    p.add_argument("--redo", nargs="*", default=[], choices=STAGES,
                   help="rerun these stages even if their markers exist")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", nargs="+", default=None, metavar="[GAIT=]K",
                   help="train K seeds of every network (--seed, --seed + 1, ...; K for every "
                        "gait, GAIT=K for one) and deploy "
                        "the one of each that the select stage's validation rollouts pick "
                        "(from starts apart from the evaluation's; not in the paper: 1). On "
                        "a GPU with --group-policies or --group-gaits the seeds train as one "
                        "vmapped group, at little more time than one")
    p.add_argument("--seed-networks", nargs="+", default=None, metavar="NAME",
                   choices=[name for name, _, _ in NETWORKS],
                   help="the networks --seeds applies to (default: all five; the others "
                        "keep --seed), e.g. policy_pd estimator: the deployed pair")
    p.add_argument("--select-episodes", type=int, default=None,
                   help="validation episodes per candidate in the select stage (default: "
                        "the evaluation's episodes)")
    p.add_argument("--epochs", nargs="+", default=None, metavar="[GAIT=]N",
                   help="override the training epochs: N for every gait, GAIT=N for one")
    p.add_argument("--train-procs", type=int, default=1,
                   help="train this many networks side by side in processes (a GPU: 5)")
    p.add_argument("--gait-procs", type=int, default=1,
                   help="run the gaits' collections side by side in this many processes, "
                        "and after the training their evaluate, push and dagger stages, "
                        "with the timing stage of all gaits beside them in a CPU-only "
                        "process (logs WORK/logs; each phase's wall clock in "
                        "RESULTS/pipeline_phases.json). On one GPU the processes share it: "
                        "what runs side by side is one gait's compiles and host work beside "
                        "another's GPU work. 1: one stage after another in this process")
    p.add_argument("--no-results", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--group-policies", action="store_true",
                   help="train the torque, structured and PD policies of a gait as one "
                        "vmapped group (learning.train_group: the same updates up to float "
                        "rounding, about one policy's time for three on a GPU)")
    p.add_argument("--group-gaits", action="store_true",
                   help="train the networks of every gait together (implies "
                        "--group-policies): all of them, the policies, estimators and "
                        "end-to-end networks of every gait, as one jitted step "
                        "(learning.train_group.train_all; each member on its own gait's data, "
                        "with its own input noise and learning-rate schedule); the gaits need "
                        "the same --epochs")
    p.add_argument("--episodes", type=int, default=None,
                   help="override the evaluation episodes per controller")
    p.add_argument("--input-noise", nargs="+", default=None, metavar="[GAIT=]X",
                   help="Gaussian noise on the policies' normalized inputs while training, in "
                        "data stds (learning.cli train --input-noise; not in the paper, whose "
                        "training is 0): robustness to the estimator's errors; X for every gait, "
                        "GAIT=X for one. A work directory holds the value it was trained "
                        "with: use another --work for another")
    p.add_argument("--vector-floor", nargs="+", default=None, metavar="[GAIT=]F",
                   help="the policies' state input: inside the base linear and angular "
                        "velocity no input std below F x the vector's largest (learning.cli "
                        "train --vector-floor; not in the paper: 0); F for every gait, "
                        "GAIT=F for one")
    p.add_argument("--orientation-floor", nargs="+", default=None, metavar="[GAIT=]F",
                   help="the policies' state input: inside the yaw-free orientation "
                        "quaternion's x, y, z no input std below F x the largest "
                        "(learning.cli train --orientation-floor; not in the paper: 0); F "
                        "for every gait, GAIT=F for one")
    p.add_argument("--n-hist", type=int, default=None,
                   help="measurement blocks in the estimator's and the end-to-end network's "
                        "history input (the paper: 10)")
    p.add_argument("--hist-pool", type=int, default=None,
                   help="1 ms steps averaged into each block (the paper: 1, i.e. the last "
                        "10 ms; 10 with --n-hist 20: 200 ms, learning.networks)")
    p.add_argument("--start-oversample", type=int, default=None,
                   help="the estimator's and the end-to-end network's training repeats the "
                        "first --start-window-ms of every rollout this many times per epoch "
                        "(learning.cli train --start-oversample; 1: not, as the paper)")
    p.add_argument("--start-window-ms", type=int, default=300,
                   help="the rollouts' first steps that --start-oversample repeats")
    p.add_argument("--phase-encoding", default="linear", choices=["linear", "circle"],
                   help="how the estimator and the end-to-end network read the gait phase "
                        "(learning.cli train --phase-encoding; linear: as the paper, circle: "
                        "its sine and cosine, continuous where it wraps)")
    p.add_argument("--policy-phase-encoding", default="linear", choices=["linear", "circle"],
                   help="the same for the three policies (linear: as the paper)")
    p.add_argument("--lr-schedule", nargs="+", default=None,
                   metavar="[GAIT=]{constant,cosine}",
                   help="every network's learning rate over its epochs (learning.cli train "
                        "--lr-schedule; constant: as the paper states none); one for every "
                        "gait, GAIT=NAME for one")
    p.add_argument("--precise-bn", action=argparse.BooleanOptionalAction, default=None,
                   help="every network also keeps batch-norm statistics over its whole "
                        "training split, used from then on (learning.cli train --precise-bn; "
                        "not in the paper)")
    p.add_argument("--batched-eval", default="auto", choices=["auto", "on", "off"],
                   help="the evaluation's learned controllers as one batched rollout "
                        "(learning.evaluate.run_mixed) and the push search's forces as one "
                        "batch (learning.push method grid) instead of one rollout each "
                        "(bisection); auto: on with a GPU, where a larger batch costs little "
                        "more time, and with --quick, where compiles cost more than the "
                        "rollouts; off on a CPU at paper scale")
    a = p.parse_args(argv)
    for key, value in RECIPES[a.recipe].items():  # the recipe fills what was not given
        if getattr(a, key) is None:
            setattr(a, key, value)
    if a.stages is None:
        a.stages = [st for st in STAGES if not (a.quick and st == "dagger")] + ["figures",
                                                                                "report"]
    return a


class Run:
    """Paths, sizes and stage markers of one reproduction."""

    def __init__(self, args):
        self.quick = args.quick
        self.scale = QUICK if args.quick else PAPER
        self._epochs = per_gait(args.epochs, "--epochs", _epochs, self.scale.epochs)
        if args.episodes is not None:
            self.scale = replace(self.scale, eval_episodes=args.episodes)
        self.gaits = args.gaits or (["trot"] if args.quick else ["trot", "jump", "bound"])
        tag = "quick" if args.quick else "paper"
        self.work = args.work or Path("runs") / tag
        self.results = args.results or (ROOT / "output" / "quick" / "results" if args.quick
                                        else ROOT / "results")
        self.redo = set(args.redo)
        self.seed = args.seed
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        self._n_seeds = per_gait(getattr(args, "seeds", None), "--seeds", _seeds, 1)
        names = [name for name, _, _ in NETWORKS]
        picked = list(getattr(args, "seed_networks", None) or names)
        bad = [n for n in picked if n not in names]
        if bad:
            raise ValueError(f"--seed-networks: unknown {bad}; from {names}")
        self._seed_networks = [n for n in names if n in picked]  # in NETWORKS' order
        self.select_episodes = getattr(args, "select_episodes", None) or \
            self.scale.eval_episodes
        if self.select_episodes < 1:
            raise ValueError(f"--select-episodes must be >= 1, got {self.select_episodes}")
        self.train_procs = args.train_procs
        if self.train_procs < 1:
            raise ValueError(f"--train-procs must be >= 1, got {self.train_procs}")
        if self.train_procs > 1 and max(self._n_seeds.values()) > 1:
            raise ValueError("--seeds trains each network's seeds as one vmapped group in "
                             "this process: leave --train-procs at 1")
        self.gait_procs = int(getattr(args, "gait_procs", 1))
        if self.gait_procs < 1:
            raise ValueError(f"--gait-procs must be >= 1, got {self.gait_procs}")
        self.write = not getattr(args, "no_results", False)
        self.group_gaits = bool(args.group_gaits)
        self.group_policies = bool(args.group_policies) or self.group_gaits
        if self.group_policies and self.train_procs > 1:
            raise ValueError("--group-policies and --group-gaits train in this process: leave "
                             "--train-procs at 1")
        self._input_noise = per_gait(args.input_noise, "--input-noise", _noise, 0.0)
        self._vector_floor = per_gait(args.vector_floor, "--vector-floor", _floor, 0.0)
        self._orientation_floor = per_gait(args.orientation_floor, "--orientation-floor",
                                           _floor, 0.0)
        self.n_hist, self.hist_pool = int(args.n_hist), int(args.hist_pool)
        if self.n_hist < 1 or self.hist_pool < 1:
            raise ValueError(f"--n-hist and --hist-pool must be >= 1, got {args.n_hist}, "
                             f"{args.hist_pool}")
        self.start_oversample = int(args.start_oversample)
        self.start_window_ms = int(args.start_window_ms)
        if self.start_oversample < 1 or self.start_window_ms < 1:
            raise ValueError(f"--start-oversample and --start-window-ms must be >= 1, got "
                             f"{args.start_oversample}, {args.start_window_ms}")
        self._lr_schedule = per_gait(args.lr_schedule, "--lr-schedule", _schedule, "constant")
        self.precise_bn = bool(args.precise_bn)
        self.phase_encoding = str(args.phase_encoding)
        self.policy_phase_encoding = str(args.policy_phase_encoding)
        self._batched_eval = str(getattr(args, "batched_eval", "auto"))
        for g in self.gaits:
            from centroidal.gaits import get_gait

            get_gait(g)  # unknown gait: a clear error before any work
        if self.group_gaits and len({self.epochs(g) for g in self.gaits}) > 1:
            raise ValueError("--group-gaits trains the gaits' networks together: give them "
                             "the same --epochs, got " +
                             ", ".join(f"{g} {self.epochs(g)}" for g in self.gaits))

    def batched_eval(self) -> bool:
        """--batched-eval: whether the evaluation and push stages batch their rollouts
        (auto: on a GPU, and at the quick scale, whose tiny rollouts cost less than their
        compiles: on the 2-core CPU the quick evaluate stage took 135 s batched against 343 s
        one by one, with the same success rates)."""
        if self._batched_eval == "auto":
            from learning.evaluate import mixed_by_default

            return self.quick or mixed_by_default()
        return self._batched_eval == "on"

    def gait_dir(self, gait: str) -> Path:
        return self.work / gait

    def marker(self, gait: str, stage: str) -> Path:
        return self.gait_dir(gait) / f"{stage}.json"

    def net_dir(self, gait: str, name: str, seed: int | None = None) -> Path:
        """A network's run directory: WORK/GAIT/nets/NAME for --seed, nets/seedS/NAME for
        the other seeds of --seeds."""
        return net_path(self.gait_dir(gait), name, self.seed if seed is None else seed,
                        self.seed)

    def seeds(self, gait: str) -> tuple:
        """A gait's --seeds: --seed, --seed + 1, ..."""
        return tuple(range(self.seed, self.seed + self._n_seeds.get(gait, self._n_seeds[None])))

    def seed_networks(self, gait: str) -> list:
        """The networks of a gait trained with its seeds (--seed-networks; none: one seed)."""
        return list(self._seed_networks) if len(self.seeds(gait)) > 1 else []

    def seeds_of(self, gait: str, name: str) -> tuple:
        """The seeds a network is trained with: the gait's --seeds for --seed-networks,
        else --seed."""
        return self.seeds(gait) if name in self.seed_networks(gait) else (self.seed,)

    def selection(self, gait: str) -> dict:
        """The select stage's marker the later stages use ({"chosen": {network name: seed},
        "rows": validation rows}): --seed's networks and no rows with one seed, else the
        stage's (SystemExit saying what to run if it has not run for these seeds)."""
        if not self.seed_networks(gait):
            return dict(chosen={name: self.seed for name, _, _ in NETWORKS}, rows=[])
        try:
            m = json.loads(self.marker(gait, "select").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            m = {}
        if (m.get("seeds"), m.get("seed_networks")) != (list(self.seeds(gait)),
                                                        self.seed_networks(gait)):
            raise SystemExit(f"{self.gait_dir(gait)}: {len(self.seeds(gait))} seeds of "
                             f"{', '.join(self.seed_networks(gait))} and none chosen for them "
                             f"yet: run the select stage first (--stages select ...)")
        return dict(m, chosen={k: int(v) for k, v in m["chosen"].items()})

    def chosen(self, gait: str) -> dict:
        """{network name: seed} the later stages use (selection)."""
        return self.selection(gait)["chosen"]

    def chosen_dir(self, gait: str, name: str) -> Path:
        return self.net_dir(gait, name, self.chosen(gait)[name])

    def done(self, gait: str, stage: str) -> dict | None:
        m = self.marker(gait, stage)
        if stage in self.redo or not m.exists():
            return None
        try:
            return json.loads(m.read_text())
        except json.JSONDecodeError:
            return None  # a damaged marker: redo the stage

    def epochs(self, gait: str) -> int:
        return self._epochs.get(gait, self._epochs[None])

    def lr_schedule(self, gait: str) -> str:
        return self._lr_schedule.get(gait, self._lr_schedule[None])

    @staticmethod
    def _policy_option(table: dict, network: str, gait: str) -> float:
        """A per-gait option (table: gait or None -> value) that only the policies take."""
        return table.get(gait, table[None]) if network == "policy" else 0.0

    def noise(self, network: str, gait: str) -> float:
        """Training input noise of a network on a gait: the policies get --input-noise
        (the estimator and the end-to-end network learn from the measurements, as in the
        paper)."""
        return self._policy_option(self._input_noise, network, gait)

    def vector_floor(self, network: str, gait: str) -> float:
        """TrainConfig.vector_floor of a network on a gait: --vector-floor for the
        policies (it floors their state input), 0 for the others."""
        return self._policy_option(self._vector_floor, network, gait)

    def orientation_floor(self, network: str, gait: str) -> float:
        """TrainConfig.orientation_floor of a network on a gait: --orientation-floor for
        the policies, 0 for the others."""
        return self._policy_option(self._orientation_floor, network, gait)

    def history(self, network: str) -> dict:
        """TrainConfig's n_hist, hist_pool, start_oversample, start_window_ms and
        phase_encoding of a network (the policies read the state: the defaults, but for
        --policy-phase-encoding)."""
        if network == "policy":
            return {**{k: TRAIN_DEFAULTS[k] for k in HISTORY_OPTIONS},
                    "phase_encoding": self.policy_phase_encoding}
        return {k: vars(self)[k] for k in HISTORY_OPTIONS}

    def train_config(self, gait: str, network: str, space: str):
        """The learning.train.TrainConfig of one of a gait's networks."""
        from learning import train

        s = self.scale
        return train.TrainConfig(network=network, action_space=space, epochs=self.epochs(gait),
                                 batch_size=s.batch_size, seed=self.seed, unroll=s.unroll,
                                 checkpoint_every=s.checkpoint_every,
                                 input_noise=self.noise(network, gait),
                                 vector_floor=self.vector_floor(network, gait),
                                 orientation_floor=self.orientation_floor(network, gait),
                                 lr_schedule=self.lr_schedule(gait), precise_bn=self.precise_bn,
                                 **self.history(network))

    def training(self, gait: str) -> dict:
        """What a gait's networks were trained with (its train marker)."""
        return dict(input_noise=self.noise("policy", gait),
                    vector_floor=self.vector_floor("policy", gait),
                    orientation_floor=self.orientation_floor("policy", gait),
                    **self.history("estimator"),
                    lr_schedule=self.lr_schedule(gait), precise_bn=self.precise_bn,
                    policy_phase_encoding=self.policy_phase_encoding,
                    seeds=len(self.seeds(gait)), seed_networks=self.seed_networks(gait))

    def finish(self, gait: str, stage: str, info: dict) -> dict:
        m = self.marker(gait, stage)
        m.parent.mkdir(parents=True, exist_ok=True)
        tmp = m.with_name(m.name + ".tmp")
        tmp.write_text(json.dumps(info, indent=1))
        os.replace(tmp, m)
        return info


def net_path(gait_dir: Path, name: str, seed: int, first_seed: int) -> Path:
    """GAIT_DIR/nets/NAME for the first seed of --seeds, GAIT_DIR/nets/seedS/NAME else."""
    nets = Path(gait_dir) / "nets"
    return nets / name if int(seed) == int(first_seed) else nets / f"seed{int(seed)}" / name


def chosen_path(gait_dir: Path, name: str) -> Path:
    """The run directory of the network the select marker in gait_dir chose (the first
    seed's where there is no marker: one seed, or a run from before the stage)."""
    try:
        m = json.loads((Path(gait_dir) / "select.json").read_text())
        return net_path(gait_dir, name, m["chosen"][name], m["seeds"][0])
    except (FileNotFoundError, json.JSONDecodeError, KeyError, IndexError):
        return Path(gait_dir) / "nets" / name


def log(msg: str) -> None:
    print(time.strftime("[%H:%M:%S] ") + msg, flush=True)


# JAX's event (jax.monitoring) for XLA's compile of one program; a stage's sum of them is
# its marker's compile_s. Tracing and lowering are left out: a jit traced inside another
# reports its trace inside the outer one's (a quick collect stage summed 99 s of events
# in 98 s of wall time with them). A persistent-cache hit compiles nothing.
COMPILE_EVENTS = ("/jax/core/compile/backend_compile_duration",)


class CompileClock:
    """Seconds this process spent in XLA compiles (COMPILE_EVENTS), so a stage's wall
    time can be split into compiles and runs. Training in side processes (--train-procs)
    is not counted."""

    def __init__(self):
        self.seconds = 0.0

    def __call__(self, event: str, duration: float, **_) -> None:
        if event in COMPILE_EVENTS:
            self.seconds += float(duration)


_CLOCK: CompileClock | None = None


def compile_clock() -> CompileClock:
    """The process's CompileClock, registered with jax.monitoring on first use."""
    global _CLOCK
    if _CLOCK is None:
        from jax import monitoring

        _CLOCK = CompileClock()
        monitoring.register_event_duration_secs_listener(_CLOCK)
    return _CLOCK


# ---------------------------------------------------------------------- stages
def stage_collect(run: Run, gait: str) -> dict:
    from learning import cli
    from learning.collect import CollectConfig, Collector, collect

    s = run.scale
    cfg = CollectConfig(gait=gait, batch=s.collect_batch, episode_s=s.episode_s,
                        nominal_s=min(CollectConfig.nominal_s, s.episode_s - 0.5),
                        skip_s=min(CollectConfig.skip_s, s.episode_s / 3), seed=run.seed)
    t0 = time.perf_counter()
    col = Collector(cfg)
    man = collect(cfg, run.gait_dir(gait) / "data", s.samples[gait], collector=col)
    if col.points is not None:  # the nominal start points, reused by the evaluation
        cli.save_points(run.gait_dir(gait) / "points.npz", gait, col.points)
    return dict(seconds=time.perf_counter() - t0, totals=man.get("totals", {}),
                complete=man.get("complete", False))


def stage_train(run: Run, gait: str, shared_with=()) -> dict:
    from learning import store, train

    s, epochs = run.scale, run.epochs(gait)
    data_dir, nets = run.gait_dir(gait) / "data", run.gait_dir(gait) / "nets"
    arrays = store.load(data_dir)
    t_stage = time.perf_counter()
    if run.train_procs > 1:
        _train_in_processes(run, gait, data_dir, nets)

    def config(network, space, seed):
        return replace(run.train_config(gait, network, space), seed=seed)

    def group(names, network, what):
        """These networks, every seed of each, as one vmapped group (learning.train_group;
        the loop below then finds them trained)."""
        from learning.train_group import train_group

        log(f"{gait}: train {what} as one group ({epochs} epochs, batch {s.batch_size})")
        members = [(n, sp, sd) for n, sp in names for sd in run.seeds_of(gait, n)]
        train_group([config(network, sp, sd) for _, sp, sd in members], arrays,
                    [run.net_dir(gait, n, sd) for n, _, sd in members],
                    log_every=max(1, epochs // 10))

    grouped = [(name, space) for name, network, space in NETWORKS
               if network == "policy"] if run.group_policies else []
    def seeds(n):
        k = len(run.seeds_of(gait, n))
        return f" x {k} seeds" if k > 1 else ""

    if grouped and not _trained(run, [(gait, n, "policy", sp) for n, sp in grouped]):
        group(grouped, "policy", ", ".join(n + seeds(n) for n, _ in grouped))
    out, times = {}, []
    for name, network, space in NETWORKS:
        if len(run.seeds_of(gait, name)) > 1 and not _trained(run,
                                                             [(gait, name, network, space)]):
            group([(name, space)], network, name + seeds(name))
        cfg = config(network, space, run.seed)
        log(f"{gait}: train {name} ({epochs} epochs, batch {s.batch_size})")
        t0 = time.perf_counter()
        res = train.train_many(cfg, arrays, (run.seed,), nets / name,
                               log_every=max(1, epochs // 10))
        wall = time.perf_counter() - t0
        # training time from the per-epoch wall times, so a run resumed over several
        # calls still counts every epoch once (plus one compile per call); a run
        # checkpointed before epoch_s existed has no complete record: this call's wall
        ep = res.curves.get("epoch_s", [])
        complete = len(ep) == len(res.curves["epoch"]) and len(ep) > 0
        dt = float(sum(ep)) if complete else wall
        # a group's epochs are one time shared by its members: counted once
        times.append(0.0 if name in dict(grouped) and name != grouped[0][0] else dt)
        out[name] = dict(seconds=dt, epochs=res.epoch, test_loss=res.curves["test_loss"][-1],
                         init_test_loss=res.curves["init_test_loss"], wall_this_call=wall,
                         time_complete=complete)
    # all five side by side in processes, or trained with the other gaits' networks as
    # one jitted step (--group-gaits, train_all: every network's epochs are the same
    # time): the stage takes the longest of them; in fewer processes or one after the
    # other, the sum (an upper bound with 2-4)
    total = max(times) if run.train_procs >= len(NETWORKS) or shared_with else sum(times)
    n = int(arrays["state"].shape[0] * arrays["state"].shape[1])
    return dict(seconds=total, networks=out, samples=n, train_procs=run.train_procs,
                group_policies=[n for n, _ in grouped], shared_with=list(shared_with),
                **run.training(gait), wall_this_call=time.perf_counter() - t_stage)


def _trained(run: Run, members) -> bool:
    """Whether every seed of every (gait, run name, network, space) of members holds its
    last epoch."""
    return all(_trained_seed(run, g, name, sd) for g, name, _, _ in members
               for sd in run.seeds_of(g, name))


def _trained_seed(run: Run, gait: str, name: str, seed: int) -> bool:
    from learning import train

    d = run.net_dir(gait, name, seed)
    return (d / "config.json").exists() and max(train.saved_epochs(d), default=0) >= run.epochs(
        gait)


def train_gaits_together(run: Run, gaits) -> None:
    """--group-gaits: the networks of every gait as one jitted step (learning.train_group.
    train_all: the policies, the estimators and the end-to-end networks of all gaits, 15
    for three), each member on its own gait's data, saved to WORK/GAIT/nets/NAME as
    stage_train saves it (which then finds it trained and records it). Networks already
    trained are left out."""
    from learning import store
    from learning.train_group import train_all

    members = [(g, name, network, space, sd) for g in gaits
               for name, network, space in NETWORKS for sd in run.seeds_of(g, name)
               if not _trained_seed(run, g, name, sd)]
    if not members:
        return
    arrays = {g: store.load(run.gait_dir(g) / "data") for g in dict.fromkeys(
        m[0] for m in members)}
    epochs = run.epochs(gaits[0])
    log(f"{', '.join(gaits)}: train {len(members)} networks as one jitted step ({epochs} "
        f"epochs, batch {run.scale.batch_size})")
    train_all([replace(run.train_config(g, n, sp), seed=sd) for g, _, n, sp, sd in members],
              [arrays[m[0]] for m in members],
              [run.net_dir(g, name, sd) for g, name, _, _, sd in members],
              log_every=max(1, epochs // 10),
              names=[f"{g}/{name}" + (f"@{sd}" if sd != run.seed else "")
                     for g, name, _, _, sd in members])


def stage_dagger(run: Run, gait: str) -> dict:
    """DAgger rounds for the PD policy + estimator (learning.dagger), from the evaluation
    stage's starts, with the control; its rows go to RESULTS/dagger.json as it runs."""
    from learning import cli, dagger
    from mjx_solo.env import SoloEnv

    s, g = run.scale, run.gait_dir(gait)
    out = g / "dagger"
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "points.npz").exists():  # the evaluation stage's starts, so that
        pts = _points(run, SoloEnv(), gait)  # round 0 is its PD + estimator row
        cli.save_points(out / "points.npz", gait, pts)
    t0 = time.perf_counter()
    rows = dagger.run(gait, g / "data", run.chosen_dir(gait, "policy_pd"), out,
                      estimator=run.chosen_dir(gait, "estimator"), rounds=s.dagger_rounds,
                      rollouts=s.dagger_rollouts, beta=s.dagger_beta,
                      epochs=s.dagger_epochs, batch=s.dagger_batch,
                      episodes=s.eval_episodes, seconds=s.eval_seconds,
                      results_dir=run.results, control=True, progress=log)
    return dict(seconds=time.perf_counter() - t0, rows=rows)


def _train_in_processes(run: Run, gait: str, data_dir: Path, nets: Path) -> None:
    """Train the networks side by side, `run.train_procs` processes at a time (run_jobs),
    each `python -m learning.cli train` into the run directory stage_train reads (so a
    later sequential call finds them finished, or resumes them). On one GPU the processes
    share it: each minibatch step of batch 64 leaves the GPU mostly idle, so several
    trainings fill it. Logs: NETS/NAME.log."""
    nets.mkdir(parents=True, exist_ok=True)
    jobs = [Job(f"{gait}: train {name}", [gait], ["train"],
                [sys.executable, "-m", "learning.cli",
                 *train_args(run, gait, network, space, data_dir, nets / name)],
                _child_env(), nets / f"{name}.log", progress="epoch")
            for name, network, space in NETWORKS]
    failed = run_jobs(jobs, run.train_procs, poll_s=10.0)
    if failed:
        raise RuntimeError(f"{gait}: training failed for {failed}; see their logs in {nets}")


def _log_lines(path: Path) -> list[str]:
    return path.read_text(errors="replace").splitlines() if path.exists() else []


def train_args(run: Run, gait: str, network: str, space: str, data_dir: Path,
               out: Path) -> list[str]:
    """`learning.cli` arguments that train one network of a gait as stage_train does
    in-process."""
    s = run.scale
    return ["train", "--data", str(data_dir), "--network", network, "--action-space", space,
            "--epochs", str(run.epochs(gait)), "--batch-size", str(s.batch_size),
            "--seeds", str(run.seed), "--unroll", str(s.unroll),
            "--input-noise", str(run.noise(network, gait)),
            "--vector-floor", str(run.vector_floor(network, gait)),
            "--orientation-floor", str(run.orientation_floor(network, gait)),
            "--lr-schedule", run.lr_schedule(gait), *(["--precise-bn"] if run.precise_bn else []),
            *[a for k, v in run.history(network).items()
              for a in ("--" + k.replace("_", "-"), str(v))], "--out", str(out)]


def _controllers(run: Run, env, gait: str) -> dict:
    """{(action_space, input): Controller} of the trained networks (with --seeds, the
    select stage's choice of each)."""
    from learning import train
    from learning.controllers import make_controller

    chosen = run.chosen(gait)
    nets = {name: train.load(run.net_dir(gait, name, chosen[name])).predictor(0)
            for name, _, _ in NETWORKS}
    out = {}
    for space in ("torque", "structured", "pd"):
        pol = nets[f"policy_{space}"]
        out[(space, "state")] = make_controller(env, gait, "state", space, policy=pol)
        out[(space, "estimator")] = make_controller(env, gait, "estimator", space, policy=pol,
                                                    estimator=nets["estimator"])
    out[("pd", "end_to_end")] = make_controller(env, gait, "end_to_end", "pd",
                                                end_to_end=nets["end_to_end"])
    return out


def _points(run: Run, env, gait: str) -> dict:
    """The gait's evaluation starts: its collection's nominal points (points.npz, read and
    written by learning.cli.nominal_points), computed if the collection left none."""
    import numpy as np

    from learning import cli

    path = run.gait_dir(gait) / "points.npz"
    if path.exists():
        with np.load(path) as z:
            old = None if "gait" in z.files else {k: z[k] for k in z.files}
        if old is not None:  # this gait's own, written before the gait field
            cli.save_points(path, gait, old)
    return cli.nominal_points(env, gait, path)


def _eval_config(run: Run, gait: str):
    from learning.evaluate import EvalConfig

    s = run.scale
    return EvalConfig(gait=gait, episodes=s.eval_episodes, seconds=s.eval_seconds).resolved()


def _seed_fields(run: Run, gait: str, sel: dict, space: str, inp: str) -> dict:
    """An evaluation row's seeds (sel: run.selection(gait)): its networks' (policy_seed,
    and estimator_seed with the estimator) and, with --seeds K > 1, K and the chosen
    controller's validation success (the select stage's, from other starts)."""
    chosen = sel["chosen"]
    pol = "end_to_end" if inp == "end_to_end" else f"policy_{space}"
    out = dict(policy_seed=chosen[pol])
    if inp == "estimator":
        out["estimator_seed"] = chosen["estimator"]
    if run.seed_networks(gait):
        est = chosen["estimator"] if inp == "estimator" else None
        # validated: each policy on the state, the PD policy with the estimators
        val = [r["success_rate"] for r in sel["rows"] if r["network"] == pol
               and r["seed"] == chosen[pol] and r["estimator_seed"] == est]
        out.update(n_seeds=len(run.seeds_of(gait, pol)),
                   validation_success_rate=val[0] if val else None)
    return out


def stage_evaluate(run: Run, gait: str) -> dict:
    import numpy as np

    from experiments.results_io import device_name
    from learning.cli import history_fields
    from learning.evaluate import episode_rows, evaluate
    from mjx_solo.env import SoloEnv

    env = SoloEnv()
    ctrls = _controllers(run, env, gait)
    cfg = _eval_config(run, gait)
    t0 = time.perf_counter()
    mixed = run.batched_eval()  # the learned controllers as one batch (default: on a GPU)
    res = evaluate(env, {f"{a}/{i}": c for (a, i), c in ctrls.items()}, cfg,
                   points=_points(run, env, gait), progress=log, mixed=mixed)
    dev = device_name()
    rows = [dict(gait=gait, action_space="nmpc", input="expert", device=dev,
                 seconds=cfg.seconds, **res["expert"])]
    sel = run.selection(gait)
    rows += [dict(gait=gait, action_space=a, input=i, device=dev, seconds=cfg.seconds,
                  train_input_noise=run.noise("end_to_end" if i == "end_to_end" else "policy",
                                              gait),
                  **res[f"{a}/{i}"], **history_fields(c), **_seed_fields(run, gait, sel, a, i))
             for (a, i), c in ctrls.items()]
    # one row per valid start and controller (eval_episodes.json): compare start by start
    names = {"expert": ("nmpc", "expert")} | {f"{a}/{i}": (a, i) for a, i in ctrls}
    episodes = [dict(gait=gait, action_space=names[n][0], input=names[n][1], device=dev,
                     seed=cfg.seed, **e)
                for n, m in res["metrics"].items() for e in episode_rows(m, res["starts"])]
    # Fig. 2 traces: forward velocity over time (mean and std over successful episodes)
    traces = {}
    for name, lg in res["logs"].items():
        m = res["metrics"][name]
        t = np.asarray(lg.t) - np.asarray(res["starts"]["t0"])[:, None]
        v = _forward_velocity(lg)
        ok = m["success"] & res["starts"]["valid"]
        traces[name] = dict(t=t[0].tolist(), n=int(ok.sum()),
                            mean=(v[ok].mean(0) if ok.any() else np.full(t.shape[1], np.nan)
                                  ).tolist(),
                            std=(v[ok].std(0) if ok.any() else np.full(t.shape[1], np.nan)
                                 ).tolist())
    (run.gait_dir(gait) / "velocity_traces.json").write_text(json.dumps(
        dict(command=float(cfg.velocity), traces=traces)))
    videos = _videos(run, env, gait, res)
    return dict(seconds=time.perf_counter() - t0, rows=rows, episodes=episodes, videos=videos,
                mixed=mixed)


# the select stage's validation starts: the evaluation's perturbation seed + this (the
# same nominal points, other draws of the contact-consistent perturbations and the noise)
VALIDATION_SEED_OFFSET = 1


def _candidate(network: str, seed: int, estimator_seed: int | None = None) -> str:
    """A select-stage controller's name: policy_pd@1, policy_pd@1+estimator@0."""
    return f"{network}@{seed}" + ("" if estimator_seed is None else f"+estimator@{estimator_seed}")


def choose(rows: list[dict], seeds_of) -> dict:
    """{network name: seed} from the select stage's validation rows (network, seed,
    estimator_seed, success_rate); seeds_of(name): a network's seeds. Each policy's and
    the end-to-end network's seed by its own success, and the PD policy with the
    estimator as the pair that succeeds most (the deployed pair: a pair's success is not
    its networks' apart), ties to the PD policy that succeeds more on the true state,
    then to the lowest seeds. A network of one seed keeps it."""
    rate = {(r["network"], r["seed"], r["estimator_seed"]): r["success_rate"] for r in rows}

    def best(network):
        return max(seeds_of(network), key=lambda sd: (rate.get((network, sd, None), 0.0), -sd))

    out = {name: best(name) for name, _, _ in NETWORKS if name not in ("policy_pd",
                                                                       "estimator")}
    pd, est = max(((p, e) for p in seeds_of("policy_pd") for e in seeds_of("estimator")),
                  key=lambda k: (rate.get(("policy_pd", k[0], k[1]), 0.0),
                                 rate.get(("policy_pd", k[0], None), 0.0), -k[0], -k[1]))
    out.update(policy_pd=pd, estimator=est)
    return {name: out[name] for name, _, _ in NETWORKS}


def stage_select(run: Run, gait: str) -> dict:
    """--seeds K: each network's seed by closed-loop validation (choose), from starts
    drawn apart from the evaluation's (VALIDATION_SEED_OFFSET), every candidate as one
    batched rollout where the evaluation batches: each seed of a policy of several on the
    true state, every PD policy seed with every estimator seed where either has several
    (and the PD seeds on the state, for ties), each end-to-end seed. One seed: nothing to
    run."""
    names = [name for name, _, _ in NETWORKS]
    info = dict(seeds=list(run.seeds(gait)), seed_networks=run.seed_networks(gait))
    if not run.seed_networks(gait):
        return dict(info, seconds=0.0, chosen={n: run.seed for n in names}, rows=[])
    from experiments.results_io import device_name
    from learning import train
    from learning.controllers import make_controller
    from learning.evaluate import evaluate
    from mjx_solo.env import SoloEnv

    env = SoloEnv()

    def sof(name):
        return run.seeds_of(gait, name)

    @functools.cache
    def net(name, sd):  # each candidate network loaded once
        return train.load(run.net_dir(gait, name, sd)).predictor(0)

    pair = len(sof("policy_pd")) > 1 or len(sof("estimator")) > 1
    ctrls = {}  # (network, seed, estimator seed or None) -> Controller
    for space in ("torque", "structured", "pd"):
        name = f"policy_{space}"
        for sd in sof(name) if len(sof(name)) > 1 or (pair and space == "pd") else ():
            ctrls[(name, sd, None)] = make_controller(env, gait, "state", space,
                                                      policy=net(name, sd))
    for sd in sof("policy_pd") if pair else ():
        for es in sof("estimator"):
            ctrls[("policy_pd", sd, es)] = make_controller(
                env, gait, "estimator", "pd", policy=net("policy_pd", sd),
                estimator=net("estimator", es))
    for sd in sof("end_to_end") if len(sof("end_to_end")) > 1 else ():
        ctrls[("end_to_end", sd, None)] = make_controller(
            env, gait, "end_to_end", "pd", end_to_end=net("end_to_end", sd))
    ev = _eval_config(run, gait)
    cfg = replace(ev, seed=ev.seed + VALIDATION_SEED_OFFSET, episodes=run.select_episodes)
    log(f"{gait}: select from {len(run.seeds(gait))} seeds of "
        f"{', '.join(run.seed_networks(gait))}: "
        f"{len(ctrls)} candidates x "
        f"{cfg.episodes} validation episodes x {cfg.seconds} s")
    t0 = time.perf_counter()
    res = evaluate(env, {_candidate(*k): c for k, c in ctrls.items()}, cfg,
                   points=_points(run, env, gait), with_expert=False, progress=log,
                   mixed=run.batched_eval())
    dev = device_name()
    rows = [dict(gait=gait, network=k[0], seed=k[1], estimator_seed=k[2],
                 input="end_to_end" if k[0] == "end_to_end" else
                 "state" if k[2] is None else "estimator", device=dev,
                 episodes_seed=cfg.seed, seconds=cfg.seconds,
                 **{f: res[_candidate(*k)].get(f) for f in ("n", "success_rate",
                                                            "fall_time_s", "velocity_error")})
            for k in ctrls]
    chosen = choose(rows, sof)
    for r in rows:
        r["chosen"] = chosen[r["network"]] == r["seed"] and (
            r["estimator_seed"] is None or (r["network"] == "policy_pd"
                                            and chosen["estimator"] == r["estimator_seed"]))
    log(f"{gait}: chosen seeds {chosen}")
    return dict(info, seconds=time.perf_counter() - t0, chosen=chosen, rows=rows,
                validation_seed=cfg.seed, episodes=cfg.episodes)


# a failing policy to show, first of these with a failed episode
FAILING_CANDIDATES = ("torque/estimator", "torque/state", "pd/end_to_end", "structured/estimator",
                      "structured/state", "pd/state", "pd/estimator")


def _videos(run: Run, env, gait: str, res: dict) -> dict:
    """Pick one episode each of the expert, the PD policy with the estimator and one
    failing policy, save their trajectories (WORK/GAIT/videos/episodes.npz, small) and
    render them if this machine can (render_videos). A machine without OpenGL (a GPU
    box without its GL libraries) leaves the rendering to a later `--stages figures`
    run on one that has it."""
    import numpy as np

    from experiments.results_io import atomic_write_text

    valid = np.asarray(res["starts"]["valid"])
    picks = {}
    for name in ("expert", "pd/estimator"):
        if name in res["logs"]:
            ok = res["metrics"][name]["success"] & valid
            picks[name] = int(np.argmax(ok)) if ok.any() else int(np.argmax(valid))
    for name in FAILING_CANDIDATES:
        fail = ~res["metrics"][name]["success"] & valid if name in res["metrics"] else None
        if fail is not None and fail.any():
            picks[f"failing {name}"] = int(np.argmax(fail))
            break
    d = run.gait_dir(gait) / "videos"
    d.mkdir(parents=True, exist_ok=True)
    (d / "videos.json").unlink(missing_ok=True)  # a redone evaluation: render anew
    meta = {}
    arrays = {}
    for k, (label, i) in enumerate(picks.items()):
        name = label.removeprefix("failing ")
        arrays[f"q{k}"] = np.asarray(res["logs"][name].q[i], np.float32)
        meta[label] = dict(key=f"q{k}", episode=i,
                           success=bool(res["metrics"][name]["success"][i]))
    np.savez(d / "episodes.npz", **arrays)
    every = max(1, 20 // _eval_config(run, gait).log_every)
    atomic_write_text(d / "episodes.json", json.dumps(dict(every=every, picks=meta), indent=1))
    return render_videos(run, gait, env.mj_model)


def render_videos(run: Run, gait: str, model=None) -> dict:
    """Render WORK/GAIT/videos/episodes.npz to MP4s (GIF without ffmpeg); writes and
    returns {label: {path, episode, success}} (also in videos.json); {} when this machine
    cannot render or nothing was saved."""
    import numpy as np

    from experiments.results_io import atomic_write_text
    from mjx_solo import render

    d = run.gait_dir(gait) / "videos"
    if not (d / "episodes.json").exists():
        return {}
    if not render.can_render():
        log(f"{gait}: no OpenGL backend here (MUJOCO_GL=egl or osmesa): videos left for "
            "a later `--stages figures` run")
        return {}
    if model is None:
        from mjx_solo.env import SoloEnv

        model = SoloEnv().mj_model
    info = json.loads((d / "episodes.json").read_text())
    out = {}
    with np.load(d / "episodes.npz") as z:
        for label, m in info["picks"].items():
            frames = render.render_frames(model, z[m["key"]], every=info["every"])
            path = render.write_video(d / f"{label.replace('/', '_').replace(' ', '_')}.mp4",
                                      frames, fps=50)
            out[label] = dict(path=str(path), episode=m["episode"], success=m["success"])
            log(f"{gait}: video of {label} (episode {m['episode']}): {path}")
    atomic_write_text(d / "videos.json", json.dumps(out, indent=1))
    return out


def _forward_velocity(lg):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_solo.env import quat_yaw

    q, v = np.asarray(lg.q), np.asarray(lg.v)
    yaw = np.asarray(jax.vmap(jax.vmap(quat_yaw))(jnp.asarray(q[..., 3:7])))
    return np.cos(yaw) * v[..., 0] + np.sin(yaw) * v[..., 1]


def stage_push(run: Run, gait: str) -> dict:
    from experiments.results_io import device_name
    from learning import evaluate as E
    from learning import push as PU
    from mjx_solo.env import SoloEnv

    s = run.scale
    env = SoloEnv()
    cfg = _eval_config(run, gait)
    # batched (default on a GPU): every force of the search at once, the same answer where
    # survival is monotone in the force; else bisection (a CPU: a batch's work grows with
    # its size)
    pcfg = PU.PushConfig(episodes=s.push_episodes, iters=s.push_iters, push_time=s.push_time,
                         after=s.push_after, method="grid" if run.batched_eval() else "bisect")
    starts = E.perturbed_starts(env, _points(run, env, gait), replace(
        cfg, episodes=pcfg.episodes))
    ctrl = _controllers(run, env, gait)[("pd", "estimator")]
    runners = {("pd", "estimator"): PU.controller_runner(ctrl, pcfg),
               ("nmpc", "expert"): PU.expert_runner(E.expert_for(env, gait), cfg.command, pcfg)}
    t0, rows, dev = time.perf_counter(), [], device_name()
    for (space, inp), runner in runners.items():
        log(f"{gait}: push recovery of {space}/{inp} ({pcfg.directions} directions)")
        r = PU.push_recovery(runner, starts, pcfg, env.dt, progress=log)
        for i, deg in enumerate(r["direction_deg"]):
            rows.append(dict(gait=gait, action_space=space, input=inp, device=dev,
                             direction_deg=float(deg),
                             max_impulse_ns=float(r["max_impulse_ns"][i]),
                             verified_fraction=float(r["verified_fraction"][i]),
                             episodes=pcfg.episodes, iters=pcfg.iters, method=pcfg.method))
    return dict(seconds=time.perf_counter() - t0, rows=rows)


def stage_timing(run: Run, gait: str) -> dict:
    from learning import evaluate as E
    from learning import export, export_c, timing
    from mjx_solo.env import SoloEnv

    env = SoloEnv()
    cpu = f"cpu ({os.cpu_count()} cores)"
    ctrls = _controllers(run, env, gait)
    t0, rows = time.perf_counter(), []
    for (space, inp), c in ctrls.items():
        us = timing.controller_us(c, run.scale.timing_calls)
        rows.append(dict(what=f"{space} policy, {inp} input", gait=gait, device=cpu,
                         us_per_call=us))
        log(f"{gait}: {rows[-1]['what']}: {us:.1f} us per action")
        if inp != "state":  # the deployable form: folded layers in numpy
            path = export.save(export.from_controller(c),
                               run.gait_dir(gait) / "export" / f"{space}_{inp}.npz")
            us = timing.numpy_controller_us(export.load(path), 10 * run.scale.timing_calls)
            rows.append(dict(what=f"{space} policy, {inp} input, numpy export", gait=gait,
                             device="cpu (numpy)", us_per_call=us))
            log(f"{gait}: {rows[-1]['what']}: {us:.1f} us per action")
            # the same export in C (learning/c), as a robot's computer would run it
            try:
                us = timing.c_controller_us(path, 100 * run.scale.timing_calls)
            except RuntimeError as e:  # no C compiler here: said, and no C row
                log(f"{gait}: the C export is not timed: {e}")
                continue
            rows.append(dict(what=f"{space} policy, {inp} input, C export", gait=gait,
                             device=f"cpu (C, one core, {' '.join(export_c.DEFAULT_FLAGS)})",
                             us_per_call=us))
            log(f"{gait}: {rows[-1]['what']}: {us:.2f} us per action")
    us = timing.expert_replan_us(E.expert_for(env, gait), _eval_config(run, gait).command)
    rows.append(dict(what="nmpc replan", gait=gait, device=cpu, us_per_call=us))
    log(f"{gait}: NMPC replan: {us / 1000:.1f} ms")
    return dict(seconds=time.perf_counter() - t0, rows=rows)


STAGE_FNS = dict(collect=stage_collect, train=stage_train, select=stage_select,
                 evaluate=stage_evaluate,
                 push=stage_push, timing=stage_timing, dagger=stage_dagger)


# ---------------------------------------------------------------------- results
def write_results(run: Run) -> None:
    """Rows of every finished stage -> RESULTS/*.json (regenerated from the markers)."""
    from experiments.results_io import device_name
    from experiments.results_io import write_results as write

    run.results.mkdir(parents=True, exist_ok=True)
    tables = {"eval_success": [], "eval_episodes": [], "push_recovery": [], "timing": [],
              "train_time": [], "pipeline_stages": [], "seed_selection": []}
    dev = device_name()
    for g in run.gaits:
        for stage in STAGES:
            m = run.marker(g, stage)
            try:
                info = json.loads(m.read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                continue
            if stage == "select" and not info.get("rows"):
                continue  # one seed: nothing was chosen, no time
            row = dict(gait=g, stage=stage, device=info.get("device", dev),
                       seconds=round(info["seconds"], 1))
            if "compile_s" in info:  # markers from before: none
                row["compile_s"] = info["compile_s"]
            if info.get("shared_with"):  # one time for these gaits together (count once)
                row["shared_with"] = info["shared_with"]
            if info.get("phase"):  # side by side with others (--gait-procs)
                row["phase"] = info["phase"]
            tables["pipeline_stages"].append(row)
            if stage == "evaluate":
                tables["eval_success"] += info["rows"]
                tables["eval_episodes"] += info.get("episodes", [])  # markers from before: none
            elif stage == "push":
                tables["push_recovery"] += info["rows"]
            elif stage == "timing":
                tables["timing"] += info["rows"]
            elif stage == "select":
                tables["seed_selection"] += info.get("rows", [])
            elif stage == "train":
                for name, n in info["networks"].items():
                    tables["train_time"].append(dict(gait=g, network=name, device=info["device"],
                                                     seconds=round(n["seconds"], 1),
                                                     epochs=n["epochs"], samples=info["samples"],
                                                     test_loss=n["test_loss"]))
                tables["train_time"].append(dict(gait=g, network="all five", device=info["device"],
                                                 seconds=round(info["seconds"], 1),
                                                 epochs=run.epochs(g),
                                                 samples=info["samples"],
                                                 **({"shared_with": info["shared_with"]}
                                                    if info.get("shared_with") else {})))
    try:  # --gait-procs: the phases' wall clocks
        tables["pipeline_phases"] = [r for r in json.loads((run.work / "phases.json").read_text())
                                     if set(r["gaits"]) & set(run.gaits)]
    except (FileNotFoundError, json.JSONDecodeError):
        pass
    for name, rows in tables.items():
        if rows:
            write(name, rows, run.results)


def run_stage(run: Run, stage: str, clock: CompileClock, dev: str, phase: str = "") -> None:
    """One stage over every gait not done with it, in this process (a shared training:
    once for all)."""
    todo = [g for g in run.gaits if run.done(g, stage) is None]
    for g in run.gaits:
        if g not in todo:
            log(f"{g}: {stage} already done ({run.marker(g, stage)})")
    shared = tuple(todo) if stage == "train" and run.group_gaits else ()  # one gait: its five
    shared_compile = 0.0
    if shared:
        c0 = clock.seconds
        train_gaits_together(run, list(shared))
        shared_compile = clock.seconds - c0
    phase = phase or os.environ.get(PHASE_ENV, "")
    for g in todo:
        log(f"{g}: {stage} ...")
        c0 = clock.seconds
        info = (stage_train(run, g, shared) if shared else STAGE_FNS[stage](run, g))
        info["device"] = os.environ.get(DEVICE_ENV) or dev
        # a shared stage's compiles, like its seconds, in every gait's marker
        info["compile_s"] = round(clock.seconds - c0 + shared_compile, 1)
        if phase:  # ran side by side with others: the phase's wall clock counts
            info["phase"] = phase
        run.finish(g, stage, info)
        log(f"{g}: {stage} done in {info['seconds']:.0f} s")
        if run.write:
            write_results(run)


# --gait-procs: what a child process is told by its parent (reproduce.side_by_side): its
# phase, the pipeline's device, and the CPU cores it may use
PHASE_ENV, DEVICE_ENV, CPUS_ENV = ("SENSORLOCO_PHASE", "SENSORLOCO_PIPELINE_DEVICE",
                                   "SENSORLOCO_CPUS")
# cores kept for the CPU-only timing process on a host with at least TIMING_MIN_CORES: the
# other processes' compiles would otherwise share its cores and slow what it measures
TIMING_CORES, TIMING_MIN_CORES = 2, 8


def cpu_split(n_cores: int | None = None):
    """(cores of the timing process, cores of the others) as "a,b,..." lists, or (None,
    None) on a host of fewer than TIMING_MIN_CORES (2 cores: everyone shares them)."""
    n = os.cpu_count() if n_cores is None else n_cores
    if not n or n < TIMING_MIN_CORES:
        return None, None
    return (",".join(map(str, range(n - TIMING_CORES, n))),
            ",".join(map(str, range(n - TIMING_CORES))))


def pin_cpus() -> None:
    """A --gait-procs child: run on the cores its parent gave it (CPUS_ENV), if any."""
    cpus = os.environ.pop(CPUS_ENV, "")
    if cpus and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {int(c) for c in cpus.split(",")})
# the stages after the training that a gait's process runs one after another
GAIT_STAGES = ("evaluate", "push", "dagger")


@dataclass
class Job:
    """A child process of side_by_side: a `reproduce` of some gaits and stages."""

    label: str
    gaits: list
    stages: list
    cmd: list
    env: dict
    log: Path
    gpu: bool = True  # counts towards run_jobs' procs (a CPU-only one does not)
    progress: str = ""  # the progress lines show the log's last line starting with this
    proc: object = None
    file: object = None


def _child_env(**extra) -> dict:
    """The environment of a child process: unbuffered output, the GPU's memory shared
    with the others, and this process's pid, so that it stops when this one dies
    (learning.cli.die_with_parent)."""
    from learning.cli import PARENT_ENV

    return dict(os.environ, PYTHONUNBUFFERED="1", XLA_PYTHON_CLIENT_PREALLOCATE="false",
                **{PARENT_ENV: str(os.getpid())}, **extra)


def _child(run: Run, base: list, phase: str, gaits, stages, dev: str, cpu: bool = False) -> Job:
    label = f"{'+'.join(gaits)}_{'+'.join(stages)}"
    cmd = [sys.executable, "-m", "experiments.reproduce", *base, "--gaits", *gaits,
           "--stages", *stages, "--gait-procs", "1", "--no-results"]
    env = _child_env(**{PHASE_ENV: phase, DEVICE_ENV: dev})
    if cpu:  # the timing stage measures on the CPU: this process leaves the GPU alone
        env["JAX_PLATFORMS"] = "cpu"
    mine = cpu_split()[0 if cpu else 1]
    if mine:  # a large host: the timing process's cores are its own
        env[CPUS_ENV] = mine
    return Job(label, list(gaits), list(stages), cmd, env, run.work / "logs" / f"{label}.log",
               gpu=not cpu)


def _last_line(path: Path, prefix: str = "") -> str:
    lines = [ln for ln in _log_lines(path) if ln.strip() and ln.startswith(prefix)]
    return lines[-1][:200] if lines else ""


def run_jobs(jobs: list, procs: int, poll_s: float = 5.0, report_s: float = 60.0) -> list:
    """Run the jobs, at most `procs` of the GPU ones at a time (the CPU ones beside them),
    logging their starts, a line of each every report_s and their ends. Returns the
    labels of the failed ones; an interruption (SIGTERM, Ctrl-C) stops them all (their
    finished stages are kept: the next run resumes)."""
    import signal
    import subprocess

    todo, running, failed = list(jobs), [], []
    last = time.monotonic()
    try:
        while todo or running:
            for j in list(todo):
                if j.gpu and sum(r.gpu for r in running) >= procs:
                    continue
                todo.remove(j)
                j.log.parent.mkdir(parents=True, exist_ok=True)
                j.file = open(j.log, "a")
                j.proc = subprocess.Popen(j.cmd, stdout=j.file, stderr=subprocess.STDOUT,
                                          env=j.env)
                running.append(j)
                log(f"{j.label}: started (log {j.log})")
            time.sleep(poll_s)
            for j in list(running):
                if j.proc.poll() is None:
                    continue
                j.file.close()
                running.remove(j)
                log(f"{j.label}: finished (exit {j.proc.returncode}) {_last_line(j.log)}")
                if j.proc.returncode:
                    failed.append(j.label)
            if running and time.monotonic() - last >= report_s:
                last = time.monotonic()
                for j in running:
                    log(f"{j.label}: {_last_line(j.log, j.progress) or 'starting'}")
    finally:  # interrupted: the children stop too (learning.cli.die_with_parent as well)
        if running:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            for j in running:
                j.proc.terminate()
            for j in running:
                try:
                    j.proc.wait(30)
                except subprocess.TimeoutExpired:
                    j.proc.kill()
                    j.proc.wait()
                j.file.close()
    return failed


def record_phase(run: Run, phase: str, gaits, stages, seconds: float, procs: int,
                 complete: bool, dev: str) -> None:
    """Append a phase's wall clock to WORK/phases.json (atomically; every run's phases,
    an interrupted one's too, as the time it took). A complete phase replaces an earlier
    complete one of the same name and gaits (a --redo: its stages' results replaced
    those of the earlier run, so the pipeline's total counts the later one alone)."""
    path = run.work / "phases.json"
    try:
        rows = json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        rows = []
    if complete:
        rows = [r for r in rows if not (r.get("complete", True) and r["phase"] == phase
                                        and r["gaits"] == list(gaits))]
    rows.append(dict(phase=phase, gaits=list(gaits), stages=list(stages),
                     seconds=round(seconds, 1), procs=procs, complete=complete, device=dev,
                     ended=time.strftime("%Y-%m-%dT%H:%M:%S")))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(rows, indent=1))
    os.replace(tmp, path)


def _phase(run: Run, name: str, jobs: list, dev: str) -> None:
    """The child processes of one phase of side_by_side, timed as one wall clock; the
    results written after it, done or interrupted; a failed child named."""
    if not jobs:
        log(f"{name}: every gait already done")
        return
    log(f"{name}: {len(jobs)} processes, {run.gait_procs} at a time on the accelerator")
    t0, failed = time.perf_counter(), None
    try:
        failed = run_jobs(jobs, run.gait_procs)
    finally:
        record_phase(run, name, [g for g in run.gaits if any(g in j.gaits for j in jobs)],
                     [st for st in STAGES if any(st in j.stages for j in jobs)],
                     time.perf_counter() - t0, run.gait_procs, failed == [], dev)
        if run.write:
            write_results(run)
    if failed:
        raise SystemExit(f"{name}: {', '.join(failed)} failed; see "
                         f"{', '.join(str(run.work / 'logs' / f'{f}.log') for f in failed)}"
                         f" (a rerun resumes)")


def side_by_side(run: Run, args, argv, clock: CompileClock, dev: str) -> None:
    """--gait-procs: phases, each timed as one wall clock (record_phase): the gaits'
    collections in processes side by side; the training here (with --group-gaits all
    gaits at once); with --seeds K > 1 the gaits' select stages side by side; then each
    gait's evaluate, push and dagger stages in a process of its own, and the timing
    stage of every gait in one CPU-only process beside them. Each child is this script
    on its gaits and stages, writing the same stage markers (the phase named in them),
    its log in WORK/logs; the results are written here."""
    base = list(sys.argv[1:] if argv is None else argv)
    if "collect" in args.stages:
        _phase(run, "collect", [_child(run, base, "collect", [g], ["collect"], dev)
                                for g in run.gaits if run.done(g, "collect") is None], dev)
    if "train" in args.stages:
        gaits = [g for g in run.gaits if run.done(g, "train") is None]
        t0, ok = time.perf_counter(), False
        try:
            run_stage(run, "train", clock, dev, phase="train" if gaits else "")
            ok = True
        finally:
            if gaits:
                record_phase(run, "train", gaits, ["train"], time.perf_counter() - t0, 1, ok,
                             dev)
    if "select" in args.stages:  # before the stages that use the chosen networks
        heavy = [g for g in run.gaits if run.done(g, "select") is None and run.seed_networks(g)]
        if heavy:  # the gaits with seeds to choose from, side by side
            _phase(run, "select", [_child(run, base, "select", [g], ["select"], dev)
                                   for g in heavy], dev)
        run_stage(run, "select", clock, dev)  # the others: nothing to run, here
    later = [st for st in GAIT_STAGES if st in args.stages]
    timing = [g for g in run.gaits if "timing" in args.stages and run.done(g, "timing") is None]
    if later or timing:
        name = "+".join(later + ["timing"] * bool(timing))
        jobs = []
        for g in run.gaits:
            todo = [st for st in later if run.done(g, st) is None]
            if todo:
                jobs.append(_child(run, base, name, [g], todo, dev))
        if timing:
            jobs.append(_child(run, base, name, timing, ["timing"], dev, cpu=True))
        _phase(run, name, jobs, dev)


def main(argv=None) -> None:
    import signal

    # a time limit's SIGTERM unwinds like Ctrl-C: finished stages are kept, training
    # processes are stopped, and the next run resumes
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    args = parse(argv)
    if args.train_procs > 1 or args.gait_procs > 1:  # the GPU's memory shared by processes
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    from learning.cli import die_with_parent

    die_with_parent()  # a --gait-procs child: stops with its parent
    pin_cpus()  # and runs on the cores it was given
    run = Run(args)
    import jax

    # on a GPU, compiled programs kept in the work directory: a resumed run (after a time
    # limit, in a new process) skips the compiles of the stages it redoes. Not on a CPU:
    # jaxlib 0.9 crashes reloading a large cached CPU executable (tests/conftest.py)
    if jax.default_backend() != "cpu" and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str((run.work / "jax_cache").resolve()))
    from experiments.results_io import device_name

    dev = device_name()
    clock = compile_clock()
    log(f"reproduce ({'quick' if run.quick else 'paper scale'}): gaits {run.gaits}, "
        f"stages {args.stages}, device {dev}, work {run.work}")
    t_all = time.perf_counter()
    for g in run.gaits:
        trained = run.done(g, "train")  # the later stages use its networks
        for key, want in run.training(g).items() if trained is not None else ():
            had = type(want)(trained.get(key, MARKER_DEFAULTS[key]))  # markers from before
            if had != want:
                flag = "--" + key.replace("_", "-")
                how = (f"{'with' if had else 'without'} {flag}" if isinstance(want, bool)
                       else f"with {flag} {had}, not {want}")
                raise SystemExit(f"{run.gait_dir(g)} holds networks trained {how}: pass "
                                 f"that value, or another --work for a new training")
    # stage by stage over the gaits: the data of every gait, then every network, then
    # every evaluation (--group-gaits trains the gaits' networks together); or with
    # --gait-procs, the gaits' stages side by side in processes
    if run.gait_procs > 1 and len(run.gaits) > 1:
        side_by_side(run, args, argv, clock, dev)
    else:
        for stage in STAGES:
            if stage in args.stages:
                run_stage(run, stage, clock, dev)
    if run.write:
        write_results(run)
    if "figures" in args.stages:
        from experiments import figures

        for g in run.gaits:  # episodes saved where no GL backend was (GPU machine)
            d = run.gait_dir(g) / "videos"
            if (d / "episodes.json").exists() and not (d / "videos.json").exists():
                try:
                    render_videos(run, g)
                except Exception as e:  # noqa: BLE001 - videos must not stop the figures
                    log(f"{g}: rendering the videos failed ({e!r}); figures go on")

        figures.make_all(run.work, run.gaits, run.results)
    if "report" in args.stages:
        from experiments import report

        path = report.write(run.results, run.work, run.gaits, quick=run.quick)
        log(f"report: {path}")
    log(f"all done in {time.perf_counter() - t_all:.0f} s")


if __name__ == "__main__":
    main()
