"""experiments.bench_train --processes: networks trained side by side in child
processes that start timing together, and the projected time of the set."""

import pytest

from experiments import bench_train as B


def test_side_by_side_rows_and_set():
    args = B.parse(["--networks", "policy_pd", "estimator", "--processes", "2", "--unrolls",
                    "1", "--samples", "3000", "--epochs", "2", "--no-write"])
    rows = B.side_by_side(args, "test device", "")
    nets = {r["network"]: r for r in rows}
    assert set(nets) == {"policy_pd", "estimator", "set"}
    for name in ("policy_pd", "estimator"):
        r = nets[name]
        assert r["processes"] == 2 and r["epoch_s"] > 0 and r["compile_s"] > 0
        assert "t_start" not in r  # the barrier's timestamps are folded into "overlap"
    s = nets["set"]
    # one wave: the slower of the two
    assert s["paper_500_epochs_s"] == max(nets[n]["paper_500_epochs_s"]
                                          for n in ("policy_pd", "estimator"))
    assert 0.0 < s["overlap"] <= 1.0


def test_processes_options_checked():
    with pytest.raises(SystemExit):
        B.parse(["--processes", "0"])
    with pytest.raises(SystemExit):
        B.parse(["--processes", "2", "--vmapped", "4"])
