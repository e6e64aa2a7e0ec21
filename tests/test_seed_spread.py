"""experiments.seed_spread: the per-input summary over seeds and its argument checks."""

import pytest

from experiments import seed_spread as S


def _row(seed, inp, rate):
    return dict(gait="trot", label="x", seed=seed, input=inp, n=98, success_rate=rate,
                fall_time_s=None, velocity_error=0.03)


def test_summary_counts_seeds_at_target_per_input():
    rows = [_row(0, "state", 1.0), _row(0, "estimator", 0.9),
            _row(1, "state", 0.96), _row(1, "estimator", 0.95),
            _row(2, "state", 0.5), _row(2, "estimator", 0.99)]
    out = {r["input"]: r for r in S.summary(rows, 0.95)}
    assert list(out) == ["state", "estimator"]
    st, est = out["state"], out["estimator"]
    assert st["seed"] == "all" and st["n_seeds"] == 3 and st["seeds"] == [0, 1, 2]
    assert st["success_rate"] == pytest.approx((1.0 + 0.96 + 0.5) / 3)
    assert (st["min_success"], st["max_success"], st["at_target"]) == (0.5, 1.0, 2)
    assert est["at_target"] == 2 and est["min_success"] == 0.9  # 0.95 counts as reached
    assert "n" not in st and "fall_time_s" not in st  # per-seed fields left out


def test_parse_refuses_what_cannot_run(capsys):
    with pytest.raises(SystemExit):
        S.parse(["--policy", "p", "--no-state"])  # nothing left without an estimator
    assert "--no-state leaves nothing" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        S.parse(["--policy", "p", "--target", "95"])
    assert "success fraction" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        S.parse(["--policy", "p", "--cross"])
    assert "--cross pairs the policies with the estimator" in capsys.readouterr().err
    assert S._name(1, 1, "estimator") == "s1/estimator" and S._name(1, None, "state") == \
        "s1/state" and S._name(1, 3, "estimator_cross") == "s1/e3/estimator"
    a = S.parse(["--policy", "p", "--estimator", "e", "--seeds", "0", "2"])
    assert a.seeds == [0, 2] and a.episodes == 100 and a.seconds == 10.0


def test_a_run_directory_that_is_not_one_is_refused_with_what_to_pass(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        S.run_seeds(tmp_path / "nothing", "policy")
    assert "learning.cli train --network policy --seeds" in str(e.value) + \
        capsys.readouterr().err
