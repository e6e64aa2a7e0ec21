"""Results files: rows of other devices are kept, the rewritten ones are replaced."""

import json

import pytest

from experiments.results_io import device_name, write_results


def test_rewrite_replaces_every_device_it_writes(tmp_path):
    dev = device_name()
    path = tmp_path / "timing.json"
    path.write_text(json.dumps({"meta": {"runs": []},
                                "rows": [dict(device="NVIDIA H100", us_per_call=1.0)]}))
    rows = [dict(device=dev, us_per_call=2.0), dict(device="cpu (numpy)", us_per_call=3.0)]
    for _ in range(2):  # a stage's results are regenerated after every stage
        write_results("timing", rows, tmp_path)
    got = json.loads(path.read_text())["rows"]
    assert sorted(r["device"] for r in got) == sorted(["NVIDIA H100", dev, "cpu (numpy)"])
    write_results("timing", rows[:1], tmp_path)  # a file of this device alone
    assert len(json.loads(path.read_text())["rows"]) == 3  # the numpy row of the old run stays


def test_rows_written_as_measured_then_complete(tmp_path):
    """A benchmark writes after each row (complete=False) and once at its end: a run
    cut off keeps its rows and its meta says it did not finish."""
    path, rows = tmp_path / "bench.json", []
    for i in range(2):
        rows.append(dict(device=device_name(), batch=i))
        write_results("bench", rows, tmp_path, complete=False)
        got = json.loads(path.read_text())
        assert [r["batch"] for r in got["rows"]] == list(range(i + 1))
        assert got["meta"]["complete"] is False and got["meta"]["runs"][-1]["complete"] is False
    write_results("bench", rows, tmp_path)
    got = json.loads(path.read_text())
    assert len(got["rows"]) == 2 and len(got["meta"]["runs"]) == 1
    assert got["meta"]["runs"][0]["complete"] is True


def test_keys_keep_this_devices_rows_of_other_settings(tmp_path):
    """keys: a run of some settings (bench_all: trot, then jump) leaves this device's
    rows of the others, replaces those of its own, and stamps its rows with its commit;
    a row without a key field counts as the dict's default."""
    dev, path = device_name(), tmp_path / "bench.json"
    path.write_text(json.dumps({"meta": {"runs": [{"device": dev, "started": "old"}]},
                                "rows": [dict(device=dev, gait="trot", batch=1, v=1),
                                         dict(device=dev, gait="jump", batch=1, v=2),
                                         dict(device="other", gait="trot", batch=1, v=3)]}))
    keys = dict(gait=None, batch=None, chunk=0.5)
    write_results("bench", [dict(device=dev, gait="trot", batch=1, chunk=0.5, v=4)], tmp_path,
                  complete=False, keys=keys)
    write_results("bench", [dict(device=dev, gait="trot", batch=1, chunk=0.5, v=5),
                            dict(device=dev, gait="trot", batch=1, chunk=0.25, v=6)],
                  tmp_path, keys=keys)
    got = json.loads(path.read_text())
    assert sorted(r["v"] for r in got["rows"]) == [2, 3, 5, 6]
    assert all("git_commit" in r for r in got["rows"] if r["v"] in (5, 6))
    # the earlier run's entry stays, this process's partial write is replaced by its last
    assert [x.get("started") for x in got["meta"]["runs"]][0] == "old"
    assert len(got["meta"]["runs"]) == 2 and got["meta"]["runs"][1]["complete"] is True


def test_centroidal_key_joins_rows_that_ran_the_same_program(tmp_path):
    """bench_centroidal's key: a CPU row of any precision, and a small or plain-vmap
    batch whatever its compaction fields, is replaced by the new row of the same
    program; a GPU's precisions and a large batch's compaction settings stay apart."""
    from experiments.bench_centroidal import KEY

    dev, path = device_name(), tmp_path / "bench_centroidal.json"
    old = [dict(device=dev, gait="jump", batch=1, warm=True, v=1),  # before the fields
           dict(device=dev, gait="jump", batch=256, warm=True, v=2),  # plain vmap then
           dict(device="NVIDIA H100", gait="jump", batch=1, warm=True, v=3)]
    path.write_text(json.dumps({"meta": {"runs": []}, "rows": old}))
    new = [dict(device=dev, gait="jump", batch=b, warm=True, matmul_precision="highest",
                lockstep_iters=32, straggler_chunk=0.0625, v=10 + b) for b in (1, 256)]
    write_results("bench_centroidal", new, tmp_path, keys=KEY)
    got = json.loads(path.read_text())["rows"]
    assert sorted(r["v"] for r in got) == [2, 3, 11, 266]
    gpu = dict(device="NVIDIA H100", gait="jump", batch=4096, warm=True, lockstep_iters=32)
    assert KEY(gpu | {"matmul_precision": "highest"}) != KEY(gpu)
    assert KEY(gpu | {"straggler_chunk": 0.125}) != KEY(gpu)
    assert KEY(gpu | {"solver": {"relax": 1.0, "rho_scale": [1.0, 0.5, 1.0]}}) != KEY(gpu)


def test_centroidal_solver_variants_are_checked():
    """bench_centroidal --solver: ADMM fields only, values the configuration accepts."""
    import argparse

    from experiments.bench_centroidal import KEY, solver_settings

    assert solver_settings("rho_scale=(1,0.5,1),relax=1.0") == {"rho_scale": (1.0, 0.5, 1.0),
                                                         "relax": 1.0}
    for bad, why in [("mu=0.5", "unknown solver setting"), ("relax=2.5", "over-relaxation"),
                     ("relax=", "invalid syntax"), ("1.4", "K=V")]:
        with pytest.raises(argparse.ArgumentTypeError, match=why):
            solver_settings(bad)
    # a row read back from JSON (a list) keys as the fresh one (a tuple): a rerun replaces it
    row = dict(device="NVIDIA H100", gait="jump", batch=4096, warm=True)
    assert KEY(row | {"solver": {"rho_scale": [1.0, 0.5, 1.0]}}) == \
        KEY(row | {"solver": {"rho_scale": (1.0, 0.5, 1.0)}})


def test_a_run_replaces_an_assembled_file_whole(tmp_path):
    """Rows that experiments.assemble_results gathered from other runs' folders are not
    merged with a run's own: the run's rows replace the file."""
    path = tmp_path / "eval_success.json"
    path.write_text(json.dumps({"meta": {"assembled_by": "experiments.assemble_results",
                                         "runs": []},
                                "rows": [dict(device="NVIDIA H100", gait="trot", source="x")]}))
    write_results("eval_success", [dict(device=device_name(), gait="jump")], tmp_path)
    data = json.loads(path.read_text())
    assert [r["gait"] for r in data["rows"]] == ["jump"]
    assert "assembled_by" not in data["meta"]
