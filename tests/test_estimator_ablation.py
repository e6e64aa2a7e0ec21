"""experiments.estimator_ablation's runs: which state components each one estimates."""

import pytest

from experiments import estimator_ablation as A


def test_each_run_estimates_its_components_and_all_but_is_the_complement():
    assert A.estimated_indices("none") == [] and A.estimated_indices("all") == list(range(43))
    assert A.estimated_indices("orientation") == [1, 2, 3, 4]
    rest = A.estimated_indices("all_but_orientation")
    assert sorted(rest + A.estimated_indices("orientation")) == list(range(43))
    assert A.estimated_indices("unmeasured") == [0, 1, 2, 3, 4, 5, 6, 7, *range(35, 43)]
    for g in A.GROUPS:  # every group and its complement cover the state once
        assert sorted(A.estimated_indices(g) + A.estimated_indices(f"all_but_{g}")) == \
            list(range(43))
    with pytest.raises(ValueError, match="unknown run 'orient'"):
        A.estimated_indices("orient")
    assert A.parse(["--policy", "p", "--estimator", "e", "--runs", "all_but_height"]).runs == \
        ["all_but_height"]
