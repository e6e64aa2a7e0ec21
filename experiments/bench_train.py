"""Training speed: seconds per epoch of each network at the paper's size (batch 64,
264,450 samples), against the scan unroll and the number of networks vmapped together.

    python -m experiments.bench_train                       # GPU: paper size
    python -m experiments.bench_train --samples 20000 --epochs 2 --unrolls 1 4   # CPU

The data are synthetic (random values of the schema's shapes): only the speed is
measured. One epoch is one jitted lax.scan over its minibatches (learning.train); the
first epoch compiles and is timed apart (`compile_s`), then --epochs epochs are timed
(`epoch_s`, median). `steps_per_s` counts minibatch steps summed over the vmapped
networks; `paper_500_epochs_s` = 500 x epoch_s, the time of the paper's 500 epochs.
`xla_flags` records the XLA_FLAGS of the process, so runs with other compiler flags
(e.g. CUDA graphs for loops) can be compared: run the script once per setting.

    python -m experiments.bench_train --networks policy_torque policy_structured \
        policy_pd estimator end_to_end --processes 5 --unrolls 8 --epochs 10

trains the networks side by side in 5 processes, as `experiments.reproduce
--train-procs 5` does: each child compiles, waits at a barrier until all of its wave
have compiled, then times its epochs while the others run (`processes` = P in its
row). A row with network "set" gives the projected time of the paper's 500 epochs of
them all (per wave of P networks the slowest one's, summed over waves) and
`overlap`, the share of the timed span in which every child of a wave was timing.
Rows {device, network, unroll, networks, processes, epoch_s, steps_per_s, compile_s,
xla_flags} go to experiments/results/bench_train.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

# name -> (network, action space) as trained by experiments.reproduce
NETWORKS = {"policy_torque": ("policy", "torque"), "policy_structured": ("policy", "structured"),
            "policy_pd": ("policy", "pd"), "estimator": ("estimator", "pd"),
            "end_to_end": ("end_to_end", "pd")}


# the torque, structured and PD policies as one vmapped group (learning.train_group)
GROUP, GROUP_SPACES = "policies_group", ("torque", "structured", "pd")


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--networks", nargs="+", default=["policy_pd", "estimator", "end_to_end"],
                   choices=[*NETWORKS, GROUP])
    p.add_argument("--unrolls", type=int, nargs="+", default=[1, 8])
    p.add_argument("--vmapped", type=int, nargs="+", default=[1],
                   help="networks (seeds) trained together by vmap")
    p.add_argument("--samples", type=int, default=264_450)
    p.add_argument("--epochs", type=int, default=3, help="timed epochs after the first")
    p.add_argument("--processes", type=int, default=1,
                   help="train the --networks side by side in this many processes, one "
                        "network each (1: one after another in this process)")
    p.add_argument("--xla-flags", default="",
                   help="appended to XLA_FLAGS before JAX starts (rows record the result), "
                        "e.g. --xla-flags=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL")
    p.add_argument("--label", default="", help="free text stored with the rows")
    p.add_argument("--no-write", action="store_true")
    # a child of --processes: its barrier directory, wave size and row file
    p.add_argument("--barrier", default=None, help=argparse.SUPPRESS)
    p.add_argument("--wave", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--row-out", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.epochs < 1 or a.samples < 1 or min(a.unrolls) < 1 or min(a.vmapped) < 1 \
            or a.processes < 1:
        p.error("--epochs, --samples, --unrolls, --vmapped and --processes must be >= 1")
    if a.processes > 1 and a.vmapped != [1]:
        p.error("--processes trains one network per process: leave --vmapped at 1")
    return a


BARRIER_TIMEOUT_S = 900.0


def measure(name: str, unroll: int, vmapped: int, data: dict, epochs: int,
            barrier: tuple[Path, int] | None = None) -> dict:
    """1 + `epochs` epochs of learning.train.train_many (GROUP: learning.train_group of
    the three policies), timed by its own per-epoch wall times (curves["epoch_s"]; the
    first includes the compile). barrier (directory, wave size): after the compiling
    epoch, wait until the wave's processes have all compiled (a file each in the
    directory), then time `epochs` more in a second call (the compiled functions are
    cached per configuration)."""
    from learning import train as T
    from learning.train_group import train_group

    spaces = GROUP_SPACES if name == GROUP else (NETWORKS[name][1],)
    network = "policy" if name == GROUP else NETWORKS[name][0]
    cfgs = [T.TrainConfig(network=network, action_space=sp, unroll=unroll) for sp in spaces]
    seeds = tuple(range(vmapped))
    if name == GROUP and vmapped != 1:
        raise ValueError(f"{GROUP} trains one seed of each policy: --vmapped 1")

    def fit(n_epochs):
        """The curves of n_epochs epochs from scratch."""
        cs = [replace(c, epochs=n_epochs) for c in cfgs]
        if name == GROUP:
            return train_group(cs, data, verbose=False)[0].curves
        return T.train_many(cs[0], data, seeds, verbose=False).curves

    extra = {}
    if barrier is None:
        curves = fit(1 + epochs)
        compile_s, times = curves["epoch_s"][0], curves["epoch_s"][1:]
    else:
        folder, wave = barrier
        compile_s = fit(1)["epoch_s"][0]
        (folder / f"ready-{name}").touch()
        deadline = time.monotonic() + BARRIER_TIMEOUT_S
        while len(list(folder.glob("ready-*"))) < wave:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{name}: the other trainings of the wave did not "
                                   f"compile within {BARRIER_TIMEOUT_S:.0f} s")
            time.sleep(0.05)
        t_start = time.time()
        times = fit(epochs)["epoch_s"]
        extra = dict(t_start=t_start, t_end=time.time())
    cfg = cfgs[0]
    vmapped = len(spaces) * vmapped  # networks trained together
    epoch_s = statistics.median(times)
    k, t = data["state"].shape[:2]
    train_idx, _ = T.split_rollouts(k, cfg.test_fraction, cfg.split_seed)
    steps = len(train_idx) * t // cfg.batch_size
    return dict(network=name, unroll=unroll, networks=vmapped,
                samples=int(data["state"].shape[0] * data["state"].shape[1]),
                steps_per_epoch=steps, epoch_s=round(epoch_s, 4),
                steps_per_s=round(vmapped * steps / epoch_s, 1),
                paper_500_epochs_s=round(500 * epoch_s, 1), compile_s=round(compile_s, 2),
                **extra)


def side_by_side(args, dev: str, flags: str) -> list[dict]:
    """--processes P: per unroll, the networks in waves of P child processes
    (experiments.bench_train itself, one network each, sharing the device); their rows
    (processes = P) and one "set" row per unroll."""
    rows = []
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false", PYTHONUNBUFFERED="1")
    for unroll in args.unrolls:
        set_s, overlaps = 0.0, []
        for w in range(0, len(args.networks), args.processes):
            wave = args.networks[w:w + args.processes]
            with tempfile.TemporaryDirectory(prefix="bench_train.") as tmp:
                procs = {}
                for name in wave:
                    cmd = [sys.executable, "-m", "experiments.bench_train", "--networks",
                           name, "--unrolls", str(unroll), "--samples", str(args.samples),
                           "--epochs", str(args.epochs), "--no-write", "--barrier", tmp,
                           "--wave", str(len(wave)), "--row-out", f"{tmp}/{name}.json"]
                    log = open(f"{tmp}/{name}.log", "w")
                    procs[name] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                                    env=env), log)
                failed = _wait_all(procs)
                if failed:
                    tails = {n: Path(f"{tmp}/{n}.log").read_text()[-800:] for n in failed}
                    raise RuntimeError(f"training in a side process failed: {tails}")
                got = [json.loads(Path(f"{tmp}/{n}.json").read_text()) for n in wave]
            spans = [(r.pop("t_start"), r.pop("t_end")) for r in got]
            longest = max(b - a for a, b in spans)
            both = min(b for _, b in spans) - max(a for a, _ in spans)
            overlaps.append(max(0.0, both) / longest if longest > 0 else 0.0)
            set_s += max(r["paper_500_epochs_s"] for r in got)
            for r in got:
                rows.append(dict(device=dev, **r, processes=len(wave), xla_flags=flags,
                                 label=args.label))
                print(f"{r['network']} unroll {unroll} ({len(wave)} processes): "
                      f"{r['epoch_s']:.3f} s/epoch, {r['steps_per_s']:.0f} steps/s, "
                      f"compile {r['compile_s']:.1f} s", flush=True)
        rows.append(dict(device=dev, network="set", unroll=unroll, networks=1,
                         processes=args.processes, samples=rows[-1]["samples"],
                         set_networks=list(args.networks),
                         paper_500_epochs_s=round(set_s, 1),
                         overlap=round(min(overlaps), 3), xla_flags=flags, label=args.label))
        print(f"{len(args.networks)} networks, {args.processes} processes, unroll {unroll}: "
              f"500 epochs of them all {set_s:.0f} s (timed spans overlap "
              f"{min(overlaps):.0%})", flush=True)
    return rows


def _wait_all(procs: dict) -> list[str]:
    """Wait for the child processes {name: (Popen, log)}; when one fails, the others
    are stopped. The names of those that failed."""
    failed = []
    try:
        while procs and not failed:
            for name, (p, log) in list(procs.items()):
                if p.poll() is not None:
                    log.close()
                    del procs[name]
                    if p.returncode:
                        failed.append(name)
            time.sleep(0.2)
    finally:
        for p, log in procs.values():  # after a failure or an interrupt
            p.kill()
            p.wait()
            log.close()
    return failed


def main(argv=None) -> None:
    args = parse(argv)
    if args.xla_flags:  # before the first import of jax (the children inherit it)
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {args.xla_flags}".strip()
    from experiments.bench_scaling import synthetic_dataset
    from experiments.results_io import device_name, markdown_table

    dev, flags = device_name(), os.environ.get("XLA_FLAGS", "")
    if args.processes > 1:
        rows = side_by_side(args, dev, flags)
        print(markdown_table(rows, ["device", "network", "unroll", "processes", "epoch_s",
                                    "steps_per_s", "paper_500_epochs_s", "compile_s"]))
        if not args.no_write:
            print(f"wrote {_write(rows)}")
        return
    data = synthetic_dataset(args.samples)
    if args.barrier:  # a child of --processes
        r = measure(args.networks[0], args.unrolls[0], 1, data, args.epochs,
                    (Path(args.barrier), args.wave))
        from experiments.results_io import atomic_write_text

        atomic_write_text(Path(args.row_out), json.dumps(r))
        return
    rows = []
    for name in args.networks:
        for unroll in args.unrolls:
            for k in args.vmapped:
                r = measure(name, unroll, k, data, args.epochs)
                rows.append(dict(device=dev, **r, xla_flags=flags, label=args.label))
                print(f"{name} unroll {unroll} x{k}: {r['epoch_s']:.3f} s/epoch, "
                      f"{r['steps_per_s']:.0f} steps/s, compile {r['compile_s']:.1f} s",
                      flush=True)
                if not args.no_write:  # a run cut short keeps what it measured
                    _write(rows, complete=False)
    print(markdown_table(rows, ["device", "network", "unroll", "networks", "epoch_s", "steps_per_s",
                       "paper_500_epochs_s", "compile_s", "label"]))
    if not args.no_write and rows:
        print(f"wrote {_write(rows)}")


# rows of other settings stay (sequential rows have no "processes": one)
KEY = ("network", "unroll", "networks", "processes", "samples", "xla_flags", "label")


def _write(rows, complete: bool = True):
    from experiments.results_io import write_results

    return write_results("bench_train", rows, complete=complete, keys=KEY)


if __name__ == "__main__":
    main()
