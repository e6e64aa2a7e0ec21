"""Centroidal ADMM: single-solve latency and batched solves per second.

    python -m experiments.bench_centroidal                      # CPU: batches 1..256
    python -m experiments.bench_centroidal --batches 1 4096 16384 --gaits trot

For each gait, the robot first follows its own plans for 0.6 s (steady replanning);
then a batch of replans is solved in one call, each robot with its own measured
state (the steady state plus Gaussian noise: 5 mm CoM, 0.05 m/s velocity, 0.005
m^2/s angular momentum / mass), warm-started from the steady previous solution
(--cold: from the reference; --periodic: from the better of that and the solution of
one gait period earlier, admm.replan_periodic, as the expert starts). Single-solve
latency is the median over repeated batch-1 calls. --precisions highest default also
times the batches >= 4096 with the
device's default matmul precision (TF32 on an Ampere or newer GPU; see
mjx_solo/precision.py), --plain-vmap with the batch in lockstep to its slowest problem
(see admm.solve), --compaction L:F ... with other compaction settings (L iterations in
lockstep, then chunks of F x the batch: CentroidalConfig.lockstep_iters and
straggler_chunk; the default 32:0.0625 suits the CPU, whose cost is about linear in the
batch, a GPU's is not), --solver "K=V,..." ... with other ADMM settings of the gaits'
configuration (e.g. "rho_scale=(3,0.2,2),relax=1.4"; the rows carry them as `solver`), all
in the same run and on the same problems (the steady state
is computed once per gait, at the first precision). Writes
experiments/results/bench_centroidal.json with rows {device, gait, batch, warm,
start, matmul_precision, lockstep_iters, straggler_chunk, solves_per_s, latency_ms, iters_mean,
iters_max, converged, compile_s, cpu_runtime (CPU rows)} and a plot beside it.
--closed-loop R times single solves of the expert's own replans in closed loop (see
closed_loop_latency). --cpu-runtime legacy runs XLA's older CPU runtime
(mjx_solo.cpu_runtime): faster for a single solve.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # quiet XLA cache-loader logs


def KEY(r: dict) -> tuple:
    """The setting a row measured: a run leaves this device's rows of other settings
    (bench_all's centroidal, then its compaction tuning). Rows from before a field: the
    device's default precision, plain vmap, the one chunk size there was, the thunk CPU
    runtime. Settings that
    ran the same program share a key, so a new row replaces its older twin: a CPU
    computes full float32 at any precision, and a batch under COMPACT_MIN_BATCH or with
    compaction off runs plain vmap whatever its lockstep and chunk fields say."""
    from centroidal.ocp import CentroidalConfig

    prec = "highest" if r["device"].startswith("cpu") else r.get("matmul_precision", "default")
    lock, chunk = _compaction_fields(r)
    if _plain_vmap(lock, CentroidalConfig.max_iters, r["batch"]):  # the bench keeps max_iters
        lock, chunk = 0, None
    return (r["gait"], r["batch"], r["warm"], prec, lock, chunk, r.get("cpu_runtime", "thunk"),
            _start(r), _solver_key(r))


def solver_text(over: dict) -> str:
    """ADMM overrides as "K=V,..." ("" for none), the same whether a tuple value came from
    solver_settings or as a list from a JSON file."""
    return ",".join(f"{k}={list(v) if isinstance(v, (list, tuple)) else v}"
                    for k, v in sorted(over.items()))


def _solver_key(r: dict) -> str:
    """A row's ADMM overrides of the gait's default configuration ("" for none)."""
    return solver_text(r.get("solver", {}))


# the CentroidalConfig fields --solver may set (the solver's, not the problem's)
SOLVER_FIELDS = ("rho", "rho_scale", "relax", "balance", "inner_iters", "max_iters")


def solver_settings(text: str) -> dict:
    """"K=V,K=V" -> {K: V}: overrides of the ADMM settings in SOLVER_FIELDS, checked by
    building the trot configuration with them."""
    import ast

    from centroidal.ocp import default_config

    try:
        tree = ast.parse(f"dict({text})", mode="eval").body
        if not isinstance(tree, ast.Call) or tree.args:
            raise ValueError("want K=V pairs")
        over = {k.arg: ast.literal_eval(k.value) for k in tree.keywords}
        bad = sorted(set(over) - set(SOLVER_FIELDS))
        if bad:
            raise ValueError(f"unknown solver setting(s) {bad}; choose from {SOLVER_FIELDS}")
        over = {k: tuple(map(float, v)) if isinstance(v, (tuple, list)) else v
                for k, v in over.items()}
        default_config("trot", **over)
    except (SyntaxError, ValueError, TypeError) as e:
        raise argparse.ArgumentTypeError(f"{text!r}: {e}")
    return over


def _start(r: dict) -> str:
    """A row's start: shifted (rows before the field: warm), periodic or cold."""
    return r.get("start", "shifted" if r["warm"] else "cold")


def _compaction_fields(r: dict) -> tuple[int, float]:
    """A row's lockstep_iters and straggler_chunk (before the fields: plain vmap, the one
    chunk size there was)."""
    return r.get("lockstep_iters", 0), r.get("straggler_chunk", 0.0625)


def _plain_vmap(lockstep_iters: int, max_iters: int, batch: int) -> bool:
    """A batch solved by plain vmap: compaction off, or a batch below its minimum."""
    from centroidal import batching

    return batching.plain(lockstep_iters, max_iters) or batch < batching.COMPACT_MIN_BATCH


def _compaction(text: str) -> tuple[int, float]:
    """"L:F" -> (lockstep_iters L, straggler_chunk F), checked as CentroidalConfig does."""
    from centroidal.batching import check_settings

    try:
        left, right = text.split(":")
        value = int(left), float(right)
        check_settings("--compaction", *value)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: want L:F with L >= 0 lockstep "
                                         f"iterations and F in (0, 1] ({e})")
    return value


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gaits", nargs="*", default=["trot", "jump", "bound"])
    p.add_argument("--batches", type=int, nargs="*", default=None)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--cold", action="store_true", help="also time cold starts")
    p.add_argument("--periodic", action="store_true",
                   help="also time the expert's starts: the better of the shifted one and "
                        "the solution of one gait period earlier (admm.replan_periodic)")
    from mjx_solo.precision import CHOICES  # jax imported, no backend started

    p.add_argument("--precisions", nargs="+", default=None, choices=CHOICES,
                   help="matmul precisions; the first at every "
                        "batch, the others at the batches >= 4096 (default: the configured "
                        "one, mjx_solo.precision.PRECISION)")
    p.add_argument("--plain-vmap", action="store_true",
                   help="also time the batches >= 4096 with plain vmap (lockstep_iters 0: "
                        "the batch runs to its slowest problem), at the first precision")
    p.add_argument("--compaction", nargs="+", default=[], metavar="L:F", type=_compaction,
                   help="also time the batches >= 4096 with lockstep_iters L and "
                        "straggler_chunk F (e.g. 40:0.125), at the first precision")
    p.add_argument("--solver", nargs="+", default=[], metavar="K=V,...", type=solver_settings,
                   help="also time every batch given with these ADMM settings in every "
                        "gait's configuration (e.g. 'rho_scale=(3,0.2,2),relax=1.4'), at the "
                        "first precision; fields: " + ", ".join(SOLVER_FIELDS))
    p.add_argument("--closed-loop", type=int, default=0, metavar="R",
                   help="also time single solves of the expert's own replans: R replans in "
                        "closed loop in MJX per gait, replans 40..R-1 timed at batch 1 with "
                        "the expert's starts, the shifted start alone and cold (0: none)")
    p.add_argument("--cpu-devices", type=int, default=os.cpu_count() or 1)
    p.add_argument("--cpu-runtime", default=None, choices=["thunk", "legacy"],
                   help="XLA's CPU runtime (mjx_solo.cpu_runtime; default: the process's, "
                        "thunk unless XLA_FLAGS says otherwise); recorded in the CPU rows")
    p.add_argument("--no-write", action="store_true")
    return p.parse_args()


def main() -> None:
    args = parse()
    from mjx_solo import cpu_runtime

    if args.cpu_runtime is not None:
        cpu_runtime.select(args.cpu_runtime)
    import jax

    jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    import jax.numpy as jnp
    import numpy as np

    from centroidal import admm, ocp, scenarios
    from centroidal.gaits import KNOT_DT, get_gait
    from experiments.results_io import device_name, write_results
    from mjx_solo import parallel
    from mjx_solo import precision as mp

    gpu = jax.default_backend() != "cpu"
    batches = args.batches or ([1, 64, 1024, 4096, 8192, 16384] if gpu else [1, 16, 64, 256])
    dev, n_dev = device_name(), jax.local_device_count()
    command = {"trot": 0.5, "bound": 0.3, "jump": 0.3}
    print(f"device: {dev} x{n_dev}, jax {jax.__version__}")
    print(f"{'gait':>6} {'start':>5} {'batch':>6} {'solves/s':>10} {'latency ms':>10} "
          f"{'iters':>6} {'max':>4} {'compile s':>9}  matmul")
    precisions = args.precisions or [mp.PRECISION]
    steady = {}  # gait -> (problem, previous solution): the same problems for every variant

    def steady_state(name):
        if name not in steady:
            gait, cfg0 = get_gait(name), ocp.default_config(name)
            step = jax.jit(lambda p, prev: admm.replan(p, cfg0, prev))
            knots = int(round(gait.period / KNOT_DT))
            probs, sols = scenarios.follow_plans(gait, cfg0, [command.get(name, 0.3), 0.0, 0.0],
                                                 max(13, 2 * knots + 3),
                                                 lambda p, prev, old: step(p, prev),
                                                 periodic=True)
            # the problem, the previous replan's solution, that of one period earlier
            steady[name] = probs[-1], sols[-2], sols[-1 - knots], probs[-1 - knots].contact
        return steady[name]

    rows, large = [], [b for b in batches if b >= 4096]

    def bench_gait(name, prec, bs, **over):
        """Times gait name at the batches bs; appends a row to rows and writes the file
        after each (a run cut short keeps what it measured)."""
        cfg = ocp.default_config(name, **over)
        solver = {k: v for k, v in over.items() if k in SOLVER_FIELDS}
        p_ss, prev_ss, old_ss, old_contact = steady_state(name)
        starts = ["shifted"] + (["periodic"] if args.periodic else []) + \
            (["cold"] if args.cold else [])
        for start in starts:
            warm = start != "cold"

            def one(p, prev, start=start):
                if start == "periodic":
                    return admm.replan_periodic(p, cfg, admm.warm_start(p, prev[0]), prev[1],
                                                old_contact)
                return admm.solve(p, cfg, admm.warm_start(p, prev) if start == "shifted"
                                  else None)

            for b in bs:
                n_use = n_dev if b % n_dev == 0 else 1
                mesh = parallel.batch_mesh(jax.local_devices()[:n_use])
                noise = np.random.default_rng(b).normal(size=(b, 9)) * np.repeat(
                    [0.005, 0.05, 0.005], 3)
                batch_p = jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), p_ss)
                batch_p = batch_p.replace(x0=batch_p.x0 + jnp.asarray(noise, batch_p.x0.dtype))
                batch_prev = jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape),
                                          (prev_ss, old_ss) if start == "periodic" else prev_ss)
                inputs = parallel.shard_batch((batch_p, batch_prev), mesh)
                fn = parallel.sharded(lambda pp: jax.vmap(one)(*pp), mesh)
                t0 = time.perf_counter()
                out = jax.block_until_ready(fn(inputs))
                compile_s = time.perf_counter() - t0
                times = []
                for _ in range(args.repeats if b > 1 else max(args.repeats, 30)):
                    t0 = time.perf_counter()
                    out = jax.block_until_ready(fn(inputs))
                    times.append(time.perf_counter() - t0)
                t = float(np.median(times))
                it = np.asarray(out.iters)
                rows.append({"device": dev, "gait": name, "batch": b, "warm": warm, "start": start,
                             "matmul_precision": prec, "lockstep_iters": cfg.lockstep_iters,
                             "straggler_chunk": cfg.straggler_chunk,
                             **({"solver": solver} if solver else {}),
                             "solves_per_s": round(b / t, 1),
                             "latency_ms": round(1e3 * t, 3),
                             "iters_mean": round(float(it.mean()), 2),
                             "iters_max": int(it.max()),
                             "converged": round(float(np.asarray(out.converged).mean()), 4),
                             "compile_s": round(compile_s, 2), "n_devices": n_use,
                             **({} if gpu else {"cpu_runtime": cpu_runtime.current()})})
                print(f"{name:>6} {start:>8} {b:>6} {b / t:>10,.0f} "
                      f"{1e3 * t:>10.2f} {it.mean():>6.1f} {it.max():>4} {compile_s:>9.1f}  "
                      f"{prec} {_variant(cfg, b)} {_solver_key(rows[-1])}", flush=True)
                if not args.no_write:
                    write_results("bench_centroidal", rows, complete=False, keys=KEY)

    for i, prec in enumerate(precisions):
        with mp.use(prec):
            for name in args.gaits:
                bench_gait(name, prec, batches if i == 0 else large)
                if i == 0 and args.plain_vmap:
                    bench_gait(name, prec, large, lockstep_iters=0)
                for lock, chunk in (args.compaction if i == 0 else []):
                    bench_gait(name, prec, large, lockstep_iters=lock, straggler_chunk=chunk)
                for over in (args.solver if i == 0 else []):  # every batch: the ADMM's
                    bench_gait(name, prec, batches, **over)  # iterations matter at 1 too
    if args.closed_loop > 40:
        for name in args.gaits:
            rows += closed_loop_latency(name, args.closed_loop, max(args.repeats, 10))
            if not args.no_write:
                write_results("bench_centroidal", rows, complete=False, keys=KEY)
    if not args.no_write and rows:
        path = write_results("bench_centroidal", rows, keys=KEY)
        print("wrote", path)
        plot(path)


def closed_loop_latency(name: str, n_replans: int, repeats: int, first: int = 40) -> list[dict]:
    """--closed-loop: the expert (ExpertConfig.periodic_start) runs n_replans replans in
    closed loop in MJX, one robot from q0 (trot 0.5 m/s, bound 0.3, jump in place); the
    centroidal solve of each replan from `first` on is then timed alone at batch 1
    (Expert.centroidal_solve on the recorded problem and MPC state; median of `repeats`
    calls), with the expert's starts, the shifted start alone and cold. Rows: start
    closed_loop_{periodic,shifted,cold}, latency_ms the median over the replans."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from centroidal import admm
    from centroidal import mpc as MPC
    from experiments.results_io import device_name
    from learning.collect import DEFAULT_VELOCITY
    from mjx_solo import cpu_runtime
    from mjx_solo.env import SoloEnv

    env = SoloEnv()
    cmd = jnp.array([DEFAULT_VELOCITY.get(name, 0.0), 0.0, 0.0])  # the jump in place
    ex = MPC.Expert(env, MPC.ExpertConfig(gait=name, periodic_start=True))
    alone = MPC.Expert(env, MPC.ExpertConfig(gait=name, periodic_start=False))
    period = jax.jit(lambda s, mpc: ex.rollout(s, mpc, cmd, 1, 50)[:2])
    problem = jax.jit(lambda s: ex._problem(s.t, s.data.qpos, s.data.qvel, cmd)[1])
    s = env.reset(jax.random.PRNGKey(0))
    mpc, recorded = ex.blank(s, cmd), []
    for k in range(n_replans):
        if k >= first:
            recorded.append((problem(s), s.t, mpc))
        s, mpc = period(s, mpc)
    fns = {"periodic": jax.jit(lambda p, t, m: ex.centroidal_solve(p, t, m, m.cold)[0]),
           "shifted": jax.jit(lambda p, t, m: alone.centroidal_solve(p, t, m, m.cold)[0]),
           "cold": jax.jit(lambda p, t, m: admm.solve(p, ex.ccfg))}
    rows = []
    for start, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*recorded[0]))
        compile_s = time.perf_counter() - t0
        lat, its = [], []
        for args in recorded:
            out = jax.block_until_ready(fn(*args))
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*args))
                ts.append(time.perf_counter() - t0)
            lat.append(float(np.median(ts)))
            its.append(int(out.iters))
        gpu = jax.default_backend() != "cpu"
        rows.append({"device": device_name(), "gait": name, "batch": 1,
                     "warm": start != "cold", "start": "closed_loop_" + start,
                     "replans": f"{first}..{n_replans - 1}",
                     "latency_ms": round(1e3 * float(np.median(lat)), 3),
                     "latency_mean_ms": round(1e3 * float(np.mean(lat)), 3),
                     "latency_p90_ms": round(1e3 * float(np.percentile(lat, 90)), 3),
                     "solves_per_s": round(1.0 / float(np.median(lat)), 1),
                     "iters_mean": round(float(np.mean(its)), 2), "iters_max": int(max(its)),
                     "compile_s": round(compile_s, 2),
                     **({} if gpu else {"cpu_runtime": cpu_runtime.current()})})
        r = rows[-1]
        print(f"{name:>6} {r['start']:>20} replans {r['replans']}: median {r['latency_ms']:.2f} "
              f"ms (mean {r['latency_mean_ms']:.2f}, p90 {r['latency_p90_ms']:.2f}), "
              f"{r['iters_mean']:.1f} iterations", flush=True)
    return rows


def _variant(cfg, batch: int) -> str:
    """How a batch was solved: "plain vmap" or "lockstep L, chunks F"."""
    if _plain_vmap(cfg.lockstep_iters, cfg.max_iters, batch):
        return "plain vmap"
    return f"lockstep {cfg.lockstep_iters}, chunks {cfg.straggler_chunk:g}"


def plot(path) -> None:
    import json

    try:
        import matplotlib
    except ImportError:
        print("matplotlib missing: no plot")
        return
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from centroidal.ocp import CentroidalConfig

    rows = json.loads(path.read_text())["rows"]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    base = CentroidalConfig.lockstep_iters, CentroidalConfig.straggler_chunk

    def key(r):  # one line per device and setting; batches under compaction's minimum
        #         join the line of their run's setting
        g, _, _, prec, _, _, rt, start, solver = KEY(r)
        return (r["device"], g, start, prec, *_compaction_fields(r), rt, solver)

    def how(lock, chunk, runtime, solver):
        rt = ("" if runtime == "thunk" else f", {runtime} CPU runtime") + \
            (f", {solver}" if solver else "")
        if not lock:
            return ", plain vmap" + rt
        return ("" if (lock, chunk) == base else f", lockstep {lock} / {chunk:g}") + rt

    rows = [r for r in rows if not _start(r).startswith("closed_loop")]  # batch 1 only
    for k in sorted({key(r) for r in rows}):
        rs = sorted((r for r in rows if key(r) == k), key=lambda r: r["batch"])
        mark = "o" if "H100" in k[0] else "s" if "H200" in k[0] else "^"  # by device
        ax.plot([r["batch"] for r in rs], [r["solves_per_s"] for r in rs], mark + "-",
                label=f"{k[1]} ({k[2]}, {k[3]}{how(*k[4:])}), {k[0]}")
    ax.set(xscale="log", yscale="log", xlabel="batch", ylabel="solves / s",
           title="Centroidal ADMM throughput")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.01, 0.5))  # beside the axes
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=120)


if __name__ == "__main__":
    main()
