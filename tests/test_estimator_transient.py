"""experiments.estimator_transient: the error per window of time since the start."""

import numpy as np
import pytest

from experiments import estimator_transient as ET


def test_rows_average_each_window_in_data_stds():
    """2 rollouts x 300 steps (1 ms): the error is 4 in component 5 (a linear velocity)
    for the first 100 ms and 1 after it, std 2 there; every other component is exact."""
    truth = np.zeros((2, 300, 43))
    est = truth.copy()
    est[:, :100, 5], est[:, 100:, 5] = 4.0, -1.0
    std = np.ones(43)
    std[5] = 2.0
    rows = ET.transient_rows(est, truth, std, [0.0, 0.1, 0.2, 1.0])
    assert [(r["t_from"], r["t_to"]) for r in rows] == [(0.0, 0.1), (0.1, 0.2), (0.2, 0.3)]
    assert rows[0]["error_lin_vel"] == pytest.approx(2.0 / 3)  # (4 / 2) over 3 components
    assert rows[1]["error_lin_vel"] == pytest.approx(0.5 / 3)
    assert rows[0]["error_all"] == pytest.approx(2.0 / 43)
    assert rows[2]["error_height"] == 0.0


def test_bad_edges_are_refused():
    with pytest.raises(SystemExit, match="increasing"):
        ET.main(["--data", "nowhere", "--estimators", "x", "--edges", "0.5", "0.1"])
