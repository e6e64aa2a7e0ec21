"""experiments.expert_eval's command line: settings parsed and checked before any compile."""

import pytest

from experiments import expert_eval


def test_settings_and_bad_input():
    a = expert_eval.parse(["--gait", "jump", "--settings", "default",
                           "rho_scale=(1,0.5,1),relax=1.0"])
    assert a.settings == [{}, {"rho_scale": (1.0, 0.5, 1.0), "relax": 1.0}]
    assert expert_eval.parse([]).settings == [{}]
    with pytest.raises(SystemExit):  # argparse: an ADMM field that does not exist
        expert_eval.parse(["--settings", "mu=0.5"])
    with pytest.raises(SystemExit, match="unknown gait"):
        expert_eval.main(["--gait", "hop", "--no-write"])
    with pytest.raises(SystemExit, match="seconds must be a multiple"):
        expert_eval.main(["--gait", "jump", "--seconds", "0.33", "--no-write"])


def test_rows_name_the_settings_a_default_resolves_to():
    from centroidal import ocp

    d = expert_eval.solver_fields(ocp.default_config("jump"))
    assert d["rho_scale"] == [3.0, 0.2, 2.0] and d["relax"] == 1.0 and d["max_iters"] == 100
    assert expert_eval.solver_fields(ocp.default_config("jump", relax=1.4))["relax"] == 1.4
