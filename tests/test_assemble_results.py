"""experiments.assemble_results: later sources win per key, provenance is kept, and bad
sources are named."""

import json

import pytest

from experiments import assemble_results as A


def _write(folder, name, rows, commit="abc"):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.json").write_text(json.dumps(
        {"meta": {"date": "2026-01-01", "git_commit": commit, "device": "cpu"}, "rows": rows}))


def _row(space, inp, rate, **kw):
    return {"gait": "bound", "action_space": space, "input": inp, "n": 100,
            "success_rate": rate, **kw}


def test_later_source_wins_per_key_and_rows_keep_their_source(tmp_path):
    _write(tmp_path / "old", "eval_success", [_row("pd", "state", 0.92), _row("pd", "estimator",
                                                                               0.93)], "c1")
    _write(tmp_path / "new", "eval_success", [_row("pd", "estimator", 1.0, git_commit="c3")],
           "c2")
    rows, used = A.assemble("eval_success", ["old", "new"], tmp_path)
    got = {(r["input"]): r for r in rows}
    assert got["state"]["success_rate"] == 0.92 and got["state"]["source"] == "old"
    assert got["state"]["git_commit"] == "c1"
    assert got["estimator"]["success_rate"] == 1.0 and got["estimator"]["source"] == "new"
    assert got["estimator"]["git_commit"] == "c3"  # a row's own commit beats its file's
    assert [u["source"] for u in used] == ["old", "new"] and used[0]["rows"] == 2
    rows, _ = A.assemble("eval_success", ["new", "old"], tmp_path)  # order decides
    assert {r["input"]: r["success_rate"] for r in rows}["estimator"] == 0.93


def test_timing_reads_compute_time_files(tmp_path):
    _write(tmp_path / "a", "compute_time", [{"gait": "bound", "what": "x", "device": "cpu",
                                             "us_per_call": 3.0}])
    rows, used = A.assemble("timing", ["a"], tmp_path)
    assert rows[0]["us_per_call"] == 3.0 and used[0]["file"] == "compute_time.json"


def test_bad_sources_are_named(tmp_path):
    with pytest.raises(SystemExit, match="does not exist"):
        A.assemble("eval_success", ["nowhere"], tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="holds none of eval_success.json"):
        A.assemble("eval_success", ["empty"], tmp_path)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "eval_success.json").write_text('{"rows": [')
    with pytest.raises(SystemExit, match="not valid JSON"):
        A.assemble("eval_success", ["bad"], tmp_path)
    _write(tmp_path / "nokey", "push_recovery", [{"gait": "trot", "max_impulse_ns": 1.0}])
    with pytest.raises(SystemExit, match="row 0 lacks action_space, input, direction_deg"):
        A.assemble("push_recovery", ["nokey"], tmp_path)
