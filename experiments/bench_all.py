"""Every benchmark in one command, in priority order, inside a time budget.

    python -m experiments.bench_all --budget-s 540              # 9 minutes on a GPU
    python -m experiments.bench_all --steps mpc collect --budget-s 300
    python -m experiments.bench_all --timeout mpc=200 --log-dir logs

Each step is one benchmark script in its own process (experiments.bench_*; each writes
its own JSON under experiments/results/ as it does when run alone) with its own time
limit, cut to what is left of --budget-s. A step is skipped when less than --min-step-s
is left, and a step that runs past its limit is killed with its whole process group,
so a budget ends with the finished steps' results on disk and the rest said (the
benchmarks write a row as soon as it is measured). The default order puts first what
has no GPU rows yet (the five networks of a gait trained side by side, then the NMPC
at batch 4096); on a GPU the sizes are the paper's (training: 264,450 samples) and the
issues' batches, on a CPU each script's own small ones (training: 20,000 samples).
Each step's output goes to --log-dir/STEP.log (default experiments/output/bench_all/);
a table of step, status, seconds and return code is printed, and its rows {step, device, status,
seconds, rc, limit_s} go to experiments/results/bench_all.json (--no-write: not).

This process never initialises a JAX backend (on a GPU that would take the memory the
steps need): the device name comes from a child process.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

ALL_NETWORKS = ["policy_torque", "policy_structured", "policy_pd", "estimator", "end_to_end"]


class Step(NamedTuple):
    module: str
    args: list[str]  # on every device
    limit_s: int  # default limit
    gpu: tuple[str, ...] = ()  # added on a GPU: the paper's sizes and the issues' batches
    cpu: tuple[str, ...] = ()  # added on a CPU (elsewhere the scripts' own small sizes)


CPU_TRAIN = ("--samples", "20000")
# in the default order
STEPS: dict[str, Step] = {
    # the five networks of a gait side by side (reproduce --train-procs 5)
    "train_procs": Step("experiments.bench_train", ["--networks", *ALL_NETWORKS, "--unrolls",
                                                    "8", "--processes", "5", "--epochs", "10"],
                        240, cpu=CPU_TRAIN),
    "train": Step("experiments.bench_train", ["--networks", *ALL_NETWORKS, "policies_group",
                                              "--unrolls", "8",
                                              "--vmapped", "1", "--epochs", "2"], 240,
                  cpu=CPU_TRAIN),
    # H200 (2026-12-20): batch 1 and 4096 compile 106 s and 154 s (replan + rollout);
    # the target's batch first, so a cut-short step keeps its row
    "mpc": Step("experiments.bench_mpc", ["--gaits", "trot"], 420,
                gpu=("--batches", "4096", "1")),
    # one batch (the script's GPU default compiles two: 1024 and 4096)
    "collect": Step("experiments.bench_collect", ["--gaits", "trot"], 300,
                    gpu=("--batches", "4096")),
    # networks vmapped together (seeds; or the three policies of a gait, whose widest
    # output is the structured one's 36), against "train"'s one at a time
    "train_vmap": Step("experiments.bench_train", ["--networks", "policy_structured",
                                                   "--unrolls", "8", "--vmapped", "3", "5",
                                                   "--epochs", "2"], 120, cpu=CPU_TRAIN),
    # the epoch's minibatch loop as one CUDA graph (XLA command buffers for while loops)
    "train_graphs": Step("experiments.bench_train", [
        "--networks", "policy_pd", "estimator", "end_to_end", "--unrolls", "8", "--epochs",
        "2", "--xla-flags=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"], 150,
        cpu=CPU_TRAIN),
    "mpc_gaits": Step("experiments.bench_mpc", ["--gaits", "jump", "bound"], 200),
    # H200: three gaits at six batches, TF32 and plain vmap did not finish in 420 s (a
    # batch compiles in 8-32 s); rows are written as they come
    "centroidal": Step("experiments.bench_centroidal", [], 420,
                       gpu=("--batches", "1", "4096", "16384",
                            "--precisions", "highest", "default", "--plain-vmap")),
    # the compaction's settings for jump (the slowest gait) on a GPU, whose cost is far
    # from linear in the batch (the defaults were set on the CPU)
    "centroidal_tuning": Step("experiments.bench_centroidal", ["--gaits", "jump"], 300,
                              gpu=("--batches", "4096", "16384", "--compaction", "24:0.125",
                                   "40:0.0625", "48:0.125", "32:0.25"),
                              cpu=("--batches", "64", "--repeats", "2")),
    "sim": Step("experiments.bench_sim", [], 150),
}


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", nargs="+", default=list(STEPS), choices=list(STEPS),
                   help="steps to run, in this order")
    p.add_argument("--budget-s", type=float, default=1800.0,
                   help="wall time for all steps together")
    p.add_argument("--min-step-s", type=float, default=90.0,
                   help="a step is skipped when less than this is left")
    p.add_argument("--timeout", nargs="*", default=[], metavar="STEP=SECONDS",
                   help="another limit for a step")
    p.add_argument("--label", default="", help="passed to the steps that store one")
    p.add_argument("--log-dir", default=None)
    p.add_argument("--no-write", action="store_true")
    a = p.parse_args(argv)
    a.limits = {k: v.limit_s for k, v in STEPS.items()}
    for item in a.timeout:
        name, sep, val = item.partition("=")
        if not sep or name not in STEPS:
            p.error(f"--timeout takes STEP=SECONDS with STEP one of {list(STEPS)}, got {item!r}")
        try:
            a.limits[name] = float(val)
        except ValueError:
            p.error(f"--timeout {item!r}: {val!r} is not a number of seconds")
        if a.limits[name] <= 0:
            p.error(f"--timeout {item!r}: the limit must be positive")
    if a.budget_s <= 0 or a.min_step_s < 0:
        p.error("--budget-s must be positive and --min-step-s not negative")
    return a


def run_step(cmd: list[str], limit_s: float, log_path: Path) -> tuple[str, float, int | None]:
    """Run cmd in a new process group, output to log_path, killed (the whole group)
    after limit_s: (status "ok" / "failed" / "timeout", seconds, return code)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            rc = proc.wait(timeout=limit_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return "timeout", time.monotonic() - t0, None
    return ("ok" if rc == 0 else "failed"), time.monotonic() - t0, rc


def plan_and_run(steps: list[tuple[str, list[str], float]], budget_s: float,
                 min_step_s: float, log_dir: Path, say=print) -> list[dict]:
    """steps: (name, command, limit_s) in order. Each runs with its limit cut to what
    is left of budget_s; skipped when less than min_step_s is left. Rows per step."""
    start, rows = time.monotonic(), []
    for name, cmd, limit in steps:
        left = budget_s - (time.monotonic() - start)
        if left < min_step_s:
            say(f"[bench_all] skip {name}: {left:.0f} s left of the budget")
            rows.append(dict(step=name, status="skipped", seconds=0.0, rc=None, limit_s=0.0))
            continue
        lim = min(limit, left)
        say(f"[bench_all] {name} (limit {lim:.0f} s, {left:.0f} s left): {' '.join(cmd[1:])}")
        status, sec, rc = run_step(cmd, lim, log_dir / f"{name}.log")
        say(f"[bench_all] {name}: {status} in {sec:.1f} s"
            + ("" if status == "ok" else f" (log: {log_dir / f'{name}.log'})"))
        rows.append(dict(step=name, status=status, seconds=round(sec, 1), rc=rc,
                         limit_s=round(lim, 1)))
    return rows


def child_device_name() -> str:
    """The JAX device name, asked of a child process (this one keeps no backend)."""
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false")
    try:
        out = subprocess.run([sys.executable, "-c", "from experiments.results_io import "
                              "device_name; print(device_name())"], capture_output=True,
                             text=True, timeout=120, env=env)
        lines = out.stdout.strip().splitlines()
        return lines[-1] if out.returncode == 0 and lines else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def main(argv=None) -> None:
    args = parse(argv)
    from experiments.results_io import RESULTS, markdown_table

    log_dir = Path(args.log_dir) if args.log_dir else RESULTS.parent / "output" / "bench_all"
    dev = child_device_name()
    on_cpu = dev.startswith("cpu")
    steps = []
    for name in args.steps:
        st = STEPS[name]
        cmd = [sys.executable, "-m", st.module, *st.args, *(st.cpu if on_cpu else st.gpu)]
        if st.module == "experiments.bench_train" and args.label:
            cmd += ["--label", args.label]
        steps.append((name, cmd, args.limits[name]))
    print(f"[bench_all] device {dev}; budget {args.budget_s:.0f} s; steps {args.steps}")
    rows = [dict(r, device=dev) for r in
            plan_and_run(steps, args.budget_s, args.min_step_s, log_dir)]
    print(markdown_table(rows, ["step", "device", "status", "seconds", "rc", "limit_s"]))
    if not args.no_write:
        from experiments.results_io import write_results

        # write_results's meta asks JAX for the device: every step has ended by now; a
        # run of some steps keeps the device's rows of the others
        print(f"wrote {write_results('bench_all', rows, keys=('step',))}")


if __name__ == "__main__":
    main()
