"""experiments.bench_all: steps in order inside a budget, limits, skips, bad options.
The steps here are tiny Python processes, not the benchmarks."""

import sys
import time

import pytest

from experiments import bench_all as B


def py(code):
    return [sys.executable, "-c", code]


def test_steps_run_in_order_and_a_step_past_its_limit_is_killed(tmp_path):
    said = []
    steps = [("ok", py("print('hello')"), 30), ("fails", py("raise SystemExit(3)"), 30),
             ("slow", py("import time; time.sleep(60)"), 1.0)]
    t0 = time.monotonic()
    rows = B.plan_and_run(steps, budget_s=60, min_step_s=0.5, log_dir=tmp_path, say=said.append)
    assert time.monotonic() - t0 < 20  # the 60 s sleep was cut at its 1 s limit
    assert [(r["step"], r["status"], r["rc"]) for r in rows] == [
        ("ok", "ok", 0), ("fails", "failed", 3), ("slow", "timeout", None)]
    assert 1.0 <= rows[2]["seconds"] < 10 and rows[2]["limit_s"] == 1.0
    assert (tmp_path / "ok.log").read_text().strip() == "hello"
    assert any("fails: failed" in s and "fails.log" in s for s in said)


def test_the_budget_cuts_limits_and_skips_what_does_not_fit(tmp_path):
    steps = [("first", py("import time; time.sleep(60)"), 100),
             ("second", py("print(1)"), 100)]
    rows = B.plan_and_run(steps, budget_s=2.0, min_step_s=1.5, log_dir=tmp_path,
                          say=lambda s: None)
    assert rows[0]["status"] == "timeout" and rows[0]["limit_s"] <= 2.0
    assert rows[1] == dict(step="second", status="skipped", seconds=0.0, rc=None, limit_s=0.0)
    assert not (tmp_path / "second.log").exists()


def test_options(capsys):
    a = B.parse(["--steps", "mpc", "train", "--timeout", "mpc=30", "--budget-s", "100"])
    assert a.steps == ["mpc", "train"] and a.limits["mpc"] == 30 and a.limits["train"] == 240
    for bad, msg in ((["--timeout", "mpc"], "STEP=SECONDS"), (["--timeout", "hop=3"], "STEP"),
                     (["--timeout", "mpc=soon"], "not a number"),
                     (["--timeout", "mpc=0"], "positive"), (["--budget-s", "0"], "positive"),
                     (["--steps", "hop"], "invalid choice")):
        with pytest.raises(SystemExit):
            B.parse(bad)
        assert msg in capsys.readouterr().err
    # every step names a runnable benchmark module with arguments for both devices
    for st in B.STEPS.values():
        assert st.module.startswith("experiments.bench_") and st.limit_s > 0
        assert isinstance(st.gpu, tuple) and isinstance(st.cpu, tuple)
