"""experiments.reproduce's stage selection, its --input-noise, and the report's DAgger section
(no runs)."""

import functools
import json
import os

import pytest

from experiments import report, reproduce


def test_default_stages_leave_dagger_to_paper_scale():
    quick = reproduce.parse(["--quick"]).stages
    paper = reproduce.parse([]).stages
    assert "dagger" not in quick and quick[-2:] == ["figures", "report"]
    assert paper == list(reproduce.STAGES) + ["figures", "report"] and "dagger" in paper
    assert reproduce.parse(["--quick", "--stages", "dagger"]).stages == ["dagger"]
    assert set(reproduce.STAGE_FNS) == set(reproduce.STAGES)


def _row(k, control, rate, run="dagger", inp="estimator", **kw):
    return dict(gait="jump", run=run, round=k, control=control, input=inp,
                action_space="pd", n=100, success_rate=rate, kept_rollouts=kw.get("kept"),
                dropped_rollouts=kw.get("dropped"))


def test_report_dagger_section_reads_the_reproductions_run_only():
    rows = [_row(0, False, 0.21), _row(1, False, 0.38, kept=124, dropped=20),
            _row(1, True, 0.07), _row(1, False, 0.99, run="jump_state_b08")]
    lines = report.dagger_section(rows, ["jump"])
    table = [ln for ln in lines if ln.startswith("| jump")]
    assert table == ["| jump | estimator | 0 | 21% | - | - |",
                     "| jump | estimator | 1 | 38% | 7% | 124 / 20 |"]
    assert any("DAgger 38% against the control's 7% (DAgger ahead)" in ln for ln in lines)
    assert report.dagger_section(rows[-1:], ["jump"]) == []  # another run's rows only
    assert report.dagger_section(rows, ["trot"]) == []


def test_report_rates_do_not_round_across_a_threshold():
    assert report.pct(93 / 98) == "94.9%" and report.classify(93 / 98) == "partial"
    assert report.pct(0.4999) == "50.0%" and report.pct(0.96) == "96%"
    assert report.pct(1.0) == "100%" and report.pct(0.0) == "0%"


def test_report_phase_row_names_where_the_processes_ran():
    row = dict(gaits=["jump", "bound"], stages=["timing"], procs=2, seconds=155.0)
    assert "2 processes at a time on the CPU" in report._phase_row(
        row | dict(device="cpu (2 cores)"))
    assert "2 processes at a time on the accelerator" in report._phase_row(
        row | dict(device="NVIDIA H200"))


def test_input_noise_reaches_the_policies_only_and_a_work_dir_keeps_its_own(tmp_path):
    run = reproduce.Run(reproduce.parse(["--quick", "--input-noise", "0.6"]))
    assert [run.noise(net, "trot") for _, net, _ in reproduce.NETWORKS] == \
        [0.6, 0.6, 0.6, 0.0, 0.0]
    with pytest.raises(ValueError, match="input-noise"):
        reproduce.Run(reproduce.parse(["--quick", "--input-noise", "-1"]))
    # networks of another noise in the work directory: refused before any stage runs
    (tmp_path / "trot").mkdir()
    (tmp_path / "trot" / "train.json").write_text(json.dumps({"input_noise": 0.0}))
    with pytest.raises(SystemExit, match="trained with --input-noise 0.0, not 0.6"):
        reproduce.main(["--quick", "--work", str(tmp_path), "--results", str(tmp_path / "r"),
                        "--input-noise", "0.6", "--stages", "evaluate"])


def test_history_reaches_the_measurement_networks_only_and_a_work_dir_keeps_its_own(tmp_path):
    from learning.train import TrainConfig

    assert {k: getattr(TrainConfig(), k) for k in reproduce.TRAIN_DEFAULTS} == \
        reproduce.TRAIN_DEFAULTS
    run = reproduce.Run(reproduce.parse(["--quick", "--n-hist", "20", "--hist-pool", "10",
                                         "--start-oversample", "4", "--start-window-ms", "200",
                                         "--lr-schedule", "cosine",
                                         "--phase-encoding", "circle"]))
    assert [run.history(net) for _, net, _ in reproduce.NETWORKS] == \
        [dict(n_hist=10, hist_pool=1, start_oversample=1, start_window_ms=300,
              phase_encoding="linear")] * 3 + \
        [dict(n_hist=20, hist_pool=10, start_oversample=4, start_window_ms=200,
              phase_encoding="circle")] * 2
    # the policies' phase has an option of its own (default: the paper's linear phase)
    pol = reproduce.Run(reproduce.parse(["--quick", "--policy-phase-encoding", "circle"]))
    assert [pol.history(net)["phase_encoding"] for _, net, _ in reproduce.NETWORKS] == \
        ["circle"] * 3 + ["linear"] * 2
    assert pol.training("trot")["policy_phase_encoding"] == "circle"
    assert run.training("trot")["policy_phase_encoding"] == "linear"
    with pytest.raises(ValueError, match="start-oversample"):
        reproduce.Run(reproduce.parse(["--quick", "--start-oversample", "0"]))
    from learning import cli

    for r in (run, pol):
        for _, net, space in reproduce.NETWORKS:  # every network's options are valid, and
            TrainConfig(network=net, action_space=space, **r.history(net))  # a process
            a = cli.parser().parse_args(reproduce.train_args(r, "trot", net, space,  # gets
                                                             tmp_path, tmp_path))  # them
            assert {k: getattr(a, k) for k in r.history(net)} == r.history(net)
            assert a.input_noise == r.noise(net, "trot") and a.network == net
            assert a.lr_schedule == r.lr_schedule("trot")
    with pytest.raises(ValueError, match="hist-pool must be >= 1"):
        reproduce.Run(reproduce.parse(["--quick", "--hist-pool", "0"]))
    (tmp_path / "trot").mkdir()
    (tmp_path / "trot" / "train.json").write_text(json.dumps({"input_noise": 0.0}))
    with pytest.raises(SystemExit, match="trained with --n-hist 10, not 20"):
        reproduce.main(["--quick", "--work", str(tmp_path), "--results", str(tmp_path / "r"),
                        "--n-hist", "20", "--hist-pool", "10", "--stages", "evaluate"])
    with pytest.raises(SystemExit, match="trained with --lr-schedule constant, not cosine"):
        reproduce.main(["--quick", "--work", str(tmp_path), "--results", str(tmp_path / "r"),
                        "--lr-schedule", "cosine", "--stages", "evaluate"])
    with pytest.raises(SystemExit, match="trained with --phase-encoding linear, not circle"):
        reproduce.main(["--quick", "--work", str(tmp_path), "--results", str(tmp_path / "r"),
                        "--phase-encoding", "circle", "--stages", "evaluate"])
    with pytest.raises(SystemExit,  # a marker from before the option: linear policies
                       match="trained with --policy-phase-encoding linear, not circle"):
        reproduce.main(["--quick", "--work", str(tmp_path), "--results", str(tmp_path / "r"),
                        "--policy-phase-encoding", "circle", "--stages", "evaluate"])


def test_epochs_noise_and_schedule_per_gait(tmp_path):
    """One value for every gait and GAIT=VALUE items for one each: the training processes,
    the train markers and the refusal of a work directory trained otherwise all go by
    the gait's own value."""
    from learning import cli

    run = reproduce.Run(reproduce.parse([
        "--gaits", "trot", "jump", "bound", "--work", str(tmp_path), "--epochs", "60",
        "jump=200", "--input-noise", "trot=0.1", "1.0", "--lr-schedule", "jump=cosine",
        "--precise-bn", "--vector-floor", "bound=0.25", "--orientation-floor", "trot=0.25"]))
    want = {"trot": (60, 0.1, "constant"), "jump": (200, 1.0, "cosine"),
            "bound": (60, 1.0, "constant")}
    for g, (epochs, noise, sched) in want.items():
        assert (run.epochs(g), run.noise("policy", g), run.lr_schedule(g)) == want[g]
        assert run.noise("estimator", g) == 0.0
        assert run.training(g)["input_noise"] == noise and \
            run.training(g)["lr_schedule"] == sched
        a = cli.parser().parse_args(reproduce.train_args(run, g, "policy", "pd", tmp_path,
                                                         tmp_path))
        assert (a.epochs, a.input_noise, a.lr_schedule) == want[g] and a.precise_bn
        assert run.training(g)["precise_bn"] is True
        floor = 0.25 if g == "bound" else 0.0  # the policies' only
        assert run.vector_floor("policy", g) == a.vector_floor == floor
        assert run.training(g)["vector_floor"] == floor and run.vector_floor("estimator", g) == 0
        ofloor = 0.25 if g == "trot" else 0.0
        assert run.orientation_floor("policy", g) == a.orientation_floor == ofloor
        assert run.training(g)["orientation_floor"] == ofloor
        assert run.orientation_floor("estimator", g) == 0
        a = cli.parser().parse_args(reproduce.train_args(run, g, "estimator", "pd", tmp_path,
                                                         tmp_path))
        assert a.vector_floor == 0.0 and a.orientation_floor == 0.0
    paper = reproduce.Run(reproduce.parse(["--input-noise", "bound=0.5"]))
    assert paper.epochs("jump") == reproduce.PAPER.epochs and paper.noise("policy", "trot") == 0
    assert paper.noise("policy", "bound") == 0.5 and paper.lr_schedule("trot") == "constant"
    for bad, msg in ((["--epochs", "0"], "--epochs 0: epochs must be >= 1"),
                     (["--epochs", "hop=20"], "--epochs hop=20: unknown gait 'hop'"),
                     (["--epochs", "jump=2.5"], "--epochs jump=2.5: invalid literal"),
                     (["--input-noise", "trot=nan"], "input noise must be >= 0"),
                     (["--lr-schedule", "step"], "unknown learning-rate schedule 'step'"),
                     (["--vector-floor", "bound=2"], "vector floor must be in \\[0, 1\\]"),
                     (["--input-noise", "trot=0.1", "trot=0.2"], "trot's value given twice"),
                     (["--epochs", "60", "70"], "every gait's value given twice")):
        with pytest.raises(ValueError, match=msg):
            reproduce.Run(reproduce.parse(["--quick", *bad]))
    # a gait's networks trained with another value: refused for that gait, by its name
    (tmp_path / "jump").mkdir()
    (tmp_path / "jump" / "train.json").write_text(json.dumps({"input_noise": 1.0}))
    with pytest.raises(SystemExit, match="jump holds networks trained with --lr-schedule "
                                         "constant, not cosine"):
        reproduce.main(["--quick", "--gaits", "jump", "--work", str(tmp_path), "--results",
                        str(tmp_path / "r"), "--input-noise", "1.0", "trot=0.1",
                        "--lr-schedule", "jump=cosine", "--stages", "evaluate"])
    with pytest.raises(SystemExit, match="jump holds networks trained with --vector-floor "
                                         "0.0, not 0.25"):  # a marker from before it: 0
        reproduce.main(["--quick", "--gaits", "jump", "--work", str(tmp_path), "--results",
                        str(tmp_path / "r"), "--input-noise", "1.0", "--vector-floor", "0.25",
                        "--stages", "evaluate"])
    with pytest.raises(SystemExit, match="jump holds networks trained without --precise-bn"):
        reproduce.main(["--quick", "--gaits", "jump", "--work", str(tmp_path), "--results",
                        str(tmp_path / "r"), "--input-noise", "1.0", "--precise-bn",
                        "--stages", "evaluate"])


def test_start_points_are_readable_by_the_evaluation_cli(tmp_path):
    """The reproduction's points.npz carries its gait, so `learning.cli evaluate --points`
    takes the very starts of the reproduction's evaluation; files from before (no gait)
    still read in the reproduction, and another gait's are refused."""
    import numpy as np

    from learning import cli

    pts = dict(t=np.arange(3, dtype=np.float32), q=np.ones((3, 19), np.float32),
               v=np.zeros((3, 18), np.float32), contact=np.ones((3, 4), np.float32),
               tau=np.ones((3, 12), np.float32))
    run = reproduce.Run(reproduce.parse(["--quick", "--work", str(tmp_path)]))
    path = run.gait_dir("bound") / "points.npz"
    path.parent.mkdir(parents=True)
    cli.save_points(path, "bound", pts)
    for got in (cli.nominal_points(None, "bound", path), reproduce._points(run, None, "bound")):
        assert set(got) == set(pts)
        for k in pts:
            np.testing.assert_array_equal(got[k], pts[k])
    with pytest.raises(SystemExit, match="not written for gait 'trot'"):
        cli.nominal_points(None, "trot", path)
    old = run.gait_dir("trot") / "points.npz"  # written before the gait field
    old.parent.mkdir(parents=True)
    np.savez(old, **pts)
    assert set(reproduce._points(run, None, "trot")) == set(pts)
    assert set(cli.nominal_points(None, "trot", old)) == set(pts)  # now with its gait
    cli.save_points(old, "trot", {k: a for k, a in pts.items() if k != "tau"})
    with pytest.raises(SystemExit, match="no start torques"):  # before start torques
        cli.nominal_points(None, "trot", old)
    # zero start torques need none (learning.cli evaluate --start-torque zero)
    assert "tau" not in cli.nominal_points(None, "trot", old, need_tau=False)


@pytest.mark.parametrize("slowest,verdict", [(41.0, "yes"), (60.5, "NO")])
def test_report_judges_the_c_export_against_50_us(tmp_path, slowest, verdict):
    rows = [dict(what="pd policy, estimator input, numpy export", gait="trot",
                 device="cpu (numpy)", us_per_call=70.0),
            dict(what="pd policy, estimator input, C export", gait="trot", device="cpu (C)",
                 us_per_call=28.0),
            dict(what="pd policy, end_to_end input, C export", gait="bound", device="cpu (C)",
                 us_per_call=slowest),
            dict(what="nmpc replan", gait="trot", device="cpu", us_per_call=6800.0)]
    (tmp_path / "timing.json").write_text(json.dumps({"rows": rows}))
    text = report.write(tmp_path, tmp_path, gaits=["trot", "bound"]).read_text()
    assert (f"| deployed controller (C export) per action <= 50 µs | all | 0.5 ms | "
            f"{slowest:.1f} µs (slowest) | {verdict} |") in text


def test_report_splits_a_pipeline_continued_on_another_machine(tmp_path):
    """A run whose later stages ran elsewhere (a GPU's collect and train, a CPU's
    evaluate): the whole-pipeline total, a shared stage once, and each machine's part."""
    gpu, cpu = "NVIDIA H100 80GB HBM3", "cpu (2 cores)"
    rows = [dict(gait=g, stage="collect", device=gpu, seconds=100.0) for g in ("trot", "bound")]
    rows += [dict(gait=g, stage="train", device=gpu, seconds=700.0, shared_with=["trot", "bound"])
             for g in ("trot", "bound")]
    rows += [dict(gait="trot", stage="evaluate", device=gpu, seconds=150.0),
             dict(gait="bound", stage="evaluate", device=cpu, seconds=2000.0)]
    (tmp_path / "pipeline_stages.json").write_text(json.dumps({"rows": rows}))
    text = report.write(tmp_path, tmp_path, gaits=["trot", "bound"]).read_text()
    assert f"| all | whole pipeline (the stages above, a shared one once) | {gpu}, {cpu} | 3050 |" \
        in text
    assert f"| all | the stages that ran on {gpu} | {gpu} | 1050 |" in text
    assert f"| all | the stages that ran on {cpu} | {cpu} | 2000 |" in text


def test_side_by_side_trainings_die_with_their_parent():
    """reproduce's training processes set their parent-death signal themselves
    (learning.cli.die_with_parent: no preexec_fn between fork and exec of a JAX
    process), and refuse to start when the parent named is not theirs."""
    import os
    import subprocess
    import sys

    from learning.cli import PARENT_ENV

    code = ("import ctypes; from learning import cli; cli.die_with_parent(); "
            "s = ctypes.c_int(); ctypes.CDLL(None).prctl(2, ctypes.byref(s)); print(s.value)")
    def run(pid):
        return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              env=dict(os.environ, **{PARENT_ENV: pid}))

    ok = run(str(os.getpid()))
    assert ok.returncode == 0 and ok.stdout.split() == ["15"], ok.stderr  # SIGTERM
    gone = run("1" if os.getpid() != 1 else "2")
    assert gone.returncode == 1 and "is gone" in gone.stderr


def test_results_hold_each_episode_of_an_evaluation_marker(tmp_path):
    """write_results: eval_episodes.json from the evaluate markers' per-start rows; an
    older marker without them still gives its eval_success rows."""
    run = reproduce.Run(reproduce.parse(["--quick", "--gaits", "trot", "bound", "--work",
                                         str(tmp_path / "w"), "--results", str(tmp_path / "r")]))
    rate = dict(gait="trot", action_space="pd", input="estimator", n=2, success_rate=0.5)
    eps = [dict(gait="trot", action_space="pd", input="estimator", episode=i, point=i,
                success=i == 0, fall_time_s=None if i == 0 else 1.2, v_forward=0.5,
                min_height=0.2) for i in range(2)]
    for gait, info in (("trot", dict(seconds=1.0, rows=[rate], episodes=eps)),
                       ("bound", dict(seconds=1.0, rows=[rate | dict(gait="bound")]))):
        run.gait_dir(gait).mkdir(parents=True)
        run.marker(gait, "evaluate").write_text(json.dumps(info))
    reproduce.write_results(run)
    got = json.loads((tmp_path / "r" / "eval_episodes.json").read_text())["rows"]
    assert got == eps
    rates = json.loads((tmp_path / "r" / "eval_success.json").read_text())["rows"]
    assert sorted(r["gait"] for r in rates) == ["bound", "trot"]


def test_group_policies_is_an_in_process_option():
    assert reproduce.Run(reproduce.parse(["--quick", "--group-policies"])).group_policies
    with pytest.raises(ValueError, match="leave --train-procs at 1"):
        reproduce.Run(reproduce.parse(["--quick", "--group-policies", "--train-procs", "2"]))


def test_group_gaits_trains_every_gait_together_and_counts_the_time_once(tmp_path):
    """--group-gaits: the train stage of two gaits as one jitted step of all ten networks
    (learning.train_group.train_all), each network in its gait's run directory, each
    gait's marker naming the gaits it shared the time with; the report's whole-pipeline
    total counts that time once. Unequal epochs are refused before any work."""
    from test_train import synthetic

    from experiments import report
    from learning import store, train

    with pytest.raises(ValueError, match="the same --epochs, got trot 1, bound 2"):
        reproduce.Run(reproduce.parse(["--quick", "--gaits", "trot", "bound", "--group-gaits",
                                       "--epochs", "1", "bound=2"]))
    work, res = tmp_path / "w", tmp_path / "r"
    for i, g in enumerate(("trot", "bound")):
        w = store.ShardWriter(work / g / "data", {"gait": g}, {})
        w.write(0, synthetic(k=8, t=40 + 10 * i, seed=i), 0)
        w.finish()
        (work / g / "collect.json").write_text(json.dumps(dict(seconds=2.0)))
    reproduce.main(["--quick", "--gaits", "trot", "bound", "--group-gaits", "--epochs", "1",
                    "--input-noise", "trot=0.1", "0.0", "--work", str(work), "--results",
                    str(res), "--stages", "collect", "train"])
    for g in ("trot", "bound"):
        m = json.loads((work / g / "train.json").read_text())
        assert m["shared_with"] == ["trot", "bound"] and m["input_noise"] == (
            0.1 if g == "trot" else 0.0)
        for name, _, _ in reproduce.NETWORKS:
            r = train.read_run(work / g / "nets" / name)
            assert r.step == 1 and r.config.input_noise == (
                0.1 if g == "trot" and name.startswith("policy") else 0.0)
    rows = json.loads((res / "pipeline_stages.json").read_text())["rows"]
    tr = [r for r in rows if r["stage"] == "train"]
    assert len(tr) == 2 and tr[0]["seconds"] == tr[1]["seconds"] > 0
    # one jitted step for all ten: the stage's time is once the networks' shared epochs
    nets = json.loads((work / "trot" / "train.json").read_text())["networks"]
    assert {round(n["seconds"], 1) for n in nets.values()} == {tr[0]["seconds"]}
    total, _ = report.pipeline_seconds(rows)
    assert total == pytest.approx(2.0 + 2.0 + tr[0]["seconds"], abs=0.2)
    # the shared training's compiles (the groups' epoch programs), in each gait's row
    assert tr[0]["compile_s"] == tr[1]["compile_s"] > 0


def test_group_gaits_with_one_gait_trains_its_five_networks_as_one_step(tmp_path):
    """--group-gaits with a single gait: its five networks as one jitted step too
    (learning.train_group.train_all), not one group after another."""
    from test_train import synthetic

    from learning import store, train

    work = tmp_path / "w"
    w = store.ShardWriter(work / "trot" / "data", {"gait": "trot"}, {})
    w.write(0, synthetic(k=8, t=40, seed=0), 0)
    w.finish()
    (work / "trot" / "collect.json").write_text(json.dumps(dict(seconds=2.0)))
    reproduce.main(["--quick", "--gaits", "trot", "--group-gaits", "--epochs", "1", "--work",
                    str(work), "--results", str(tmp_path / "r"), "--stages", "collect",
                    "train"])
    m = json.loads((work / "trot" / "train.json").read_text())
    assert m["shared_with"] == ["trot"]
    assert len({round(n["seconds"], 1) for n in m["networks"].values()}) == 1
    for name, _, _ in reproduce.NETWORKS:
        assert train.read_run(work / "trot" / "nets" / name).step == 1


def test_compile_clock_counts_a_new_program_and_not_a_cached_call():
    import jax
    import jax.numpy as jnp

    clock = reproduce.compile_clock()
    assert reproduce.compile_clock() is clock  # one listener per process
    f = jax.jit(lambda x: jnp.cos(x) * 3.0 + x)
    x, y = jnp.arange(7.0), jnp.ones(7)
    c0 = clock.seconds
    f(x).block_until_ready()
    c1 = clock.seconds
    f(y).block_until_ready()  # the same program: no compile
    assert c1 > c0 and clock.seconds == c1


def test_run_jobs_runs_the_gpu_jobs_a_few_at_a_time_and_names_the_failed(tmp_path):
    """reproduce.run_jobs: at most `procs` accelerator jobs at once (a CPU one beside
    them), each logged to its file; a failing one is named, the others finish."""
    import sys

    def job(label, code, gpu=True):
        return reproduce.Job(label, ["trot"], ["evaluate"], [sys.executable, "-c", code],
                             dict(os.environ), tmp_path / "logs" / f"{label}.log", gpu=gpu)

    stamp = ("import time, pathlib; p = pathlib.Path(r'{d}'); "
             "(p / '{n}.start').write_text(str(time.time())); time.sleep(0.6); "
             "(p / '{n}.end').write_text(str(time.time())); print('{n} done')")
    jobs = [job(n, stamp.format(d=tmp_path, n=n), gpu=n != "cpu") for n in ("a", "b", "cpu")]
    jobs.append(job("bad", "import sys; print('broken'); sys.exit(3)"))
    failed = reproduce.run_jobs(jobs, procs=1, poll_s=0.1)
    assert failed == ["bad"]
    t = {f.name: float(f.read_text()) for f in tmp_path.glob("*.*") if f.suffix in (".start",
                                                                                    ".end")}
    assert t["b.start"] >= t["a.end"]  # one accelerator job at a time
    assert t["cpu.start"] < t["a.end"]  # the CPU one beside it
    assert (tmp_path / "logs" / "a.log").read_text().strip() == "a done"
    assert "broken" in (tmp_path / "logs" / "bad.log").read_text()


def test_gait_procs_runs_stages_side_by_side_and_counts_each_phase_once(tmp_path, monkeypatch):
    """--gait-procs: the children are this script on one gait's stages (their arguments
    parse, they write no results), the timing stage a CPU-only child of every gait; the
    markers name their phase, phases.json holds each phase's wall clock, and the report's
    whole-pipeline total is the phases' sum, not the stages'."""
    import sys

    work, res = tmp_path / "w", tmp_path / "r"
    argv = ["--quick", "--gaits", "trot", "bound", "--gait-procs", "2", "--work", str(work),
            "--results", str(res), "--stages", "collect", "evaluate", "timing"]
    real = reproduce._child
    made = []

    def fake(run, base, phase, gaits, stages, dev, cpu=False):
        j = real(run, base, phase, gaits, stages, dev, cpu)
        a = reproduce.parse(j.cmd[3:])  # the real child's arguments
        assert a.gaits == list(gaits) and a.stages == list(stages) and a.gait_procs == 1
        assert a.no_results and not reproduce.Run(a).write and a.work == work
        assert (j.env.get("JAX_PLATFORMS") == "cpu") == cpu == (stages == ["timing"])
        # a 16-core host: the timing process's two cores are its own
        assert j.env[reproduce.CPUS_ENV] == ("14,15" if cpu else ",".join(map(str, range(14))))
        made.append((tuple(gaits), tuple(stages)))
        code = ("import json, os, pathlib, time; time.sleep(0.5)\n"
                f"for g in {list(gaits)!r}:\n"
                f"    for st in {list(stages)!r}:\n"
                f"        p = pathlib.Path(r'{work}') / g / (st + '.json')\n"
                "        p.parent.mkdir(parents=True, exist_ok=True)\n"
                "        p.write_text(json.dumps(dict(seconds=5.0, rows=[],"
                " device=os.environ['SENSORLOCO_PIPELINE_DEVICE'],"
                " phase=os.environ['SENSORLOCO_PHASE'])))\n")
        j.cmd = [sys.executable, "-c", code]
        return j

    monkeypatch.setattr(reproduce, "_child", fake)
    monkeypatch.setattr(reproduce.os, "cpu_count", lambda: 16)
    assert reproduce.cpu_split(2) == (None, None)  # a 2-core host: no split
    monkeypatch.setattr(reproduce, "run_jobs", functools.partial(reproduce.run_jobs, poll_s=0.1))
    reproduce.main(argv)
    assert sorted(made) == [(("bound",), ("collect",)), (("bound",), ("evaluate",)),
                            (("trot",), ("collect",)), (("trot",), ("evaluate",)),
                            (("trot", "bound"), ("timing",))]
    phases = json.loads((work / "phases.json").read_text())
    assert [(p["phase"], p["gaits"], p["stages"], p["complete"]) for p in phases] == [
        ("collect", ["trot", "bound"], ["collect"], True),
        ("evaluate+timing", ["trot", "bound"], ["evaluate", "timing"], True)]
    assert all(0.5 < p["seconds"] < 60 for p in phases)
    rows = json.loads((res / "pipeline_stages.json").read_text())["rows"]
    assert len(rows) == 6 and {r["phase"] for r in rows} == {"collect", "evaluate+timing"}
    got = json.loads((res / "pipeline_phases.json").read_text())["rows"]
    total, _ = report.pipeline_seconds(rows, got)
    assert total == pytest.approx(sum(p["seconds"] for p in phases))  # not 6 x 5 s
    # done stages are not run again
    made.clear()
    reproduce.main(argv)
    assert made == []


def test_a_redone_phase_replaces_its_earlier_wall_clock(tmp_path):
    """phases.json: an interrupted phase and its resumption both count; a complete phase
    run again (--redo) replaces the earlier complete one of the same name and gaits."""
    from types import SimpleNamespace

    run = SimpleNamespace(work=tmp_path)
    rec = functools.partial(reproduce.record_phase, run, stages=["timing"], procs=2, dev="cpu")
    rec("collect", ["trot"], seconds=10.0, complete=False)
    rec("collect", ["trot"], seconds=20.0, complete=True)
    rec("timing", ["trot", "bound"], seconds=200.0, complete=True)
    rec("timing", ["trot"], seconds=50.0, complete=True)  # other gaits: another phase
    rec("timing", ["trot", "bound"], seconds=155.0, complete=True)
    got = [(r["phase"], r["gaits"], r["seconds"])
           for r in json.loads((tmp_path / "phases.json").read_text())]
    assert got == [("collect", ["trot"], 10.0), ("collect", ["trot"], 20.0),
                   ("timing", ["trot"], 50.0), ("timing", ["trot", "bound"], 155.0)]


def _val_row(network, seed, rate, est=None):
    return dict(gait="trot", network=network, seed=seed, estimator_seed=est, success_rate=rate)


def test_choose_takes_each_network_by_its_own_validation_and_the_pd_pair_together():
    rows = [_val_row(f"policy_{sp}", s, r) for sp, rates in
            (("torque", (0.0, 0.0, 0.0)), ("structured", (0.5, 0.9, 0.7)),
             ("pd", (1.0, 0.97, 0.99))) for s, r in enumerate(rates)]
    rows += [_val_row("end_to_end", s, r) for s, r in enumerate((0.6, 0.6, 0.8))]
    # policy 0 is the best on the state, but its pairs are weaker than (2, 1)
    pairs = {(0, 0): 0.9, (0, 1): 0.93, (0, 2): 0.9, (1, 0): 0.95, (1, 1): 0.96,
             (1, 2): 0.5, (2, 0): 0.8, (2, 1): 0.98, (2, 2): 0.97}
    rows += [_val_row("policy_pd", p, r, e) for (p, e), r in pairs.items()]
    assert reproduce.choose(rows, lambda n: (0, 1, 2)) == dict(
        policy_torque=0, policy_structured=1, policy_pd=2, estimator=1, end_to_end=2)
    # a tie between pairs: the PD policy that does better on the state, then the lowest
    pairs[(0, 0)] = pairs[(1, 1)] = 0.98
    rows = [r for r in rows if r["estimator_seed"] is None] + [
        _val_row("policy_pd", p, r, e) for (p, e), r in pairs.items()]
    assert reproduce.choose(rows, lambda n: (0, 1, 2))["policy_pd"] == 0
    assert reproduce.choose(rows, lambda n: (0, 1, 2))["estimator"] == 0
    for r in rows:
        r["success_rate"] = 1.0
    assert set(reproduce.choose(rows, lambda n: (0, 1, 2)).values()) == {0}
    # --seed-networks: the pair's seeds only; the other networks keep --seed (here 4)
    # and --seeds per gait: trot's three, the others one
    run = reproduce.Run(reproduce.parse(["--quick", "--seed", "4", "--seeds", "1", "trot=3",
                                         "--seed-networks", "estimator", "policy_pd"]))
    assert run.seed_networks("trot") == ["policy_pd", "estimator"]
    assert run.seeds_of("trot", "estimator") == (4, 5, 6)
    assert run.seeds_of("trot", "end_to_end") == (4,) == run.seeds_of("jump", "estimator")
    assert run.seed_networks("jump") == [] and run.chosen("jump")["estimator"] == 4
    rows = [_val_row("policy_pd", p, 0.9 + 0.01 * (p == 5) + 0.02 * (e == 6), e)
            for p in (4, 5, 6) for e in (4, 5, 6)]
    assert reproduce.choose(rows, lambda n: run.seeds_of("trot", n)) == dict(
        policy_torque=4, policy_structured=4, policy_pd=5, estimator=6, end_to_end=4)
    assert reproduce.Run(reproduce.parse(["--quick", "--seed-networks", "estimator"])
                         ).seed_networks("trot") == []  # one seed: nothing to choose
    with pytest.raises(ValueError, match="seeds must be >= 1"):
        reproduce.Run(reproduce.parse(["--quick", "--seeds", "trot=0"]))


def test_seeds_train_each_network_per_seed_and_the_later_stages_use_the_chosen(
        tmp_path, monkeypatch):
    """--seeds 2: every network trained for seeds 0 and 1 (nets/NAME and nets/seed1/NAME);
    the select stage runs each candidate from validation starts (another perturbation
    seed than the evaluation's) and the evaluation loads the chosen networks; the
    seed_selection rows and the report's section say what was chosen from what."""
    from test_train import synthetic

    import learning.evaluate as E
    from learning import store, train

    with pytest.raises(ValueError, match="leave --train-procs at 1"):
        reproduce.Run(reproduce.parse(["--quick", "--seeds", "2", "--train-procs", "2"]))
    work, res = tmp_path / "w", tmp_path / "r"
    w = store.ShardWriter(work / "trot" / "data", {"gait": "trot"}, {})
    w.write(0, synthetic(k=8, t=40), 0)
    w.finish()
    (work / "trot" / "collect.json").write_text(json.dumps(dict(seconds=2.0)))
    base = ["--quick", "--seeds", "2", "--group-policies", "--epochs", "1", "--work", str(work),
            "--results", str(res)]
    reproduce.main(base + ["--stages", "train"])
    run = reproduce.Run(reproduce.parse(base))
    for name, _, _ in reproduce.NETWORKS:
        for s in (0, 1):
            r = train.read_run(run.net_dir("trot", name, s))
            assert r.step == 1 and r.seeds == (s,) and r.config.seed == s
    assert run.net_dir("trot", "estimator", 1) == work / "trot" / "nets" / "seed1" / "estimator"
    assert json.loads((work / "trot" / "train.json").read_text())["seeds"] == 2
    with pytest.raises(SystemExit, match="none chosen for them yet: run the select stage"):
        reproduce.main(base + ["--stages", "evaluate"])
    with pytest.raises(SystemExit, match="trained with --seeds 2, not 3"):
        reproduce.main([*base[:2], "3", *base[3:], "--stages", "select"])
    seen = {}
    # the rollouts faked: PD policy 1 with estimator 0 the best pair, seed 1 the best of
    # the others, torque 0 (a tie: seed 0)

    def fake_evaluate(env, controllers, cfg, **kw):
        seen.update(names=sorted(controllers), seed=cfg.seed, episodes=cfg.episodes)

        def rate(name):
            if name.startswith("policy_torque"):
                return 0.0
            if "+" in name:
                return 1.0 if name == "policy_pd@1+estimator@0" else 0.5
            return 0.5 + 0.25 * name.endswith("@1")
        return {n: dict(n=cfg.episodes, success_rate=rate(n), fall_time_s=None,
                        velocity_error=None) for n in controllers}

    monkeypatch.setattr(E, "evaluate", fake_evaluate)
    monkeypatch.setattr(reproduce, "_points", lambda *a: {})  # no nominal trajectory
    reproduce.main(base + ["--select-episodes", "8", "--stages", "select", "report"])
    assert seen["seed"] == E.EvalConfig().seed + reproduce.VALIDATION_SEED_OFFSET
    assert seen["episodes"] == 8 and len(seen["names"]) == 3 * 2 + 4 + 2
    sel = json.loads((work / "trot" / "select.json").read_text())
    assert sel["chosen"] == dict(policy_torque=0, policy_structured=1, policy_pd=1,
                                 estimator=0, end_to_end=1)
    rows = json.loads((res / "seed_selection.json").read_text())["rows"]
    assert len(rows) == 12 and sum(r["chosen"] for r in rows) == 5
    assert [(r["seed"], r["estimator_seed"]) for r in rows if r["chosen"]
            and r["network"] == "policy_pd"] == [(1, None), (1, 0)]
    loaded = []
    real_load = train.load
    monkeypatch.setattr(train, "load", lambda d, *a, **k: loaded.append(d) or real_load(d))
    from mjx_solo.env import SoloEnv

    ctrls = reproduce._controllers(run, SoloEnv(), "trot")
    assert len(ctrls) == 7 and sorted(map(str, loaded)) == sorted(
        str(run.net_dir("trot", n, s)) for n, s in sel["chosen"].items())
    sel = run.selection("trot")
    assert reproduce._seed_fields(run, "trot", sel, "pd", "estimator") == dict(
        policy_seed=1, estimator_seed=0, n_seeds=2, validation_success_rate=1.0)
    assert reproduce._seed_fields(run, "trot", sel, "torque", "estimator")[
        "validation_success_rate"] is None  # validated on the state only
    lines = report.selection_section(rows, [], ["trot"])
    assert "| trot | policy_pd | estimator | 4 | 50% / 62% / 100% | seed 1, estimator " \
           "seed 0 | 100% | - |" in lines
    assert "Seed selection" in (res / "REPORT.md").read_text()


def test_tuned_recipe_is_the_measured_flags_and_an_explicit_flag_wins():
    """--recipe tuned gives each gait the same training as the explicit flags of the runs
    that reached the 95% (README); a flag given beside it replaces its recipe's value, and
    --recipe paper (the default) is the paper's training."""
    flags = ["--input-noise", "1.0", "trot=0.1", "--lr-schedule", "constant", "jump=cosine",
             "--vector-floor", "0.0", "bound=0.25", "--orientation-floor", "trot=0.25",
             "--n-hist", "20", "--hist-pool", "10", "--start-oversample", "4", "--precise-bn",
             "--seeds", "1", "trot=4", "--seed-networks", "policy_pd", "estimator"]
    tuned = reproduce.Run(reproduce.parse(["--recipe", "tuned"]))
    explicit = reproduce.Run(reproduce.parse(flags))
    paper = reproduce.Run(reproduce.parse([]))
    for g in ("trot", "jump", "bound"):
        assert tuned.training(g) == explicit.training(g)
        assert paper.training(g) == dict(
            input_noise=0.0, vector_floor=0.0, orientation_floor=0.0, n_hist=10, hist_pool=1,
            start_oversample=1, start_window_ms=300, phase_encoding="linear",
            lr_schedule="constant", precise_bn=False, policy_phase_encoding="linear",
            seeds=1, seed_networks=[])
    assert tuned.seeds("trot") == (0, 1, 2, 3) and tuned.seeds("jump") == (0,)
    assert tuned.training("trot")["seed_networks"] == ["policy_pd", "estimator"]
    mixed = reproduce.Run(reproduce.parse(["--recipe", "tuned", "--no-precise-bn",
                                           "--input-noise", "0.5", "--n-hist", "10"]))
    assert not mixed.precise_bn and mixed.noise("policy", "trot") == 0.5
    assert mixed.n_hist == 10 and mixed.hist_pool == 10  # the rest stays the recipe's
    with pytest.raises(SystemExit):
        reproduce.parse(["--recipe", "fast"])
