"""experiments.attitude_filter: the rerun filter and its tilt errors on synthetic data."""

import numpy as np

from experiments import attitude_filter as A
from mjx_solo import sensors as S


def test_tilt_errors_of_a_still_tilted_base():
    """A base held at 10 deg of roll: the true up vector from the quaternion, the
    accelerometer's direction exactly right, and the filter (started upright but taking
    the first reading's direction) right from the first step on."""
    roll = np.radians(10.0)
    k, t = 2, 400
    q = np.zeros((k, t, 19))
    q[..., 3], q[..., 4] = np.cos(roll / 2), np.sin(roll / 2)  # wxyz about x
    up = A.true_up(q)
    np.testing.assert_allclose(up[0, 0], [0.0, np.sin(roll), np.cos(roll)], atol=1e-12)
    meas = np.zeros((k, t, S.N_MEAS), np.float32)
    meas[..., 0:3] = S.GRAVITY * up
    rows = A.rows_for("still", meas, q, taus=[0.5], gates=[0.5])
    filt, acc = rows
    assert filt["what"] == "filter" and acc["what"] == "accelerometer alone"
    for key in ("median_deg_0-50ms", "median_deg_50-300ms", "median_deg_300-endms"):
        assert filt[key] < 0.05 and acc[key] < 0.05
    # a wrong reading at the start only: the running mean forgets it as readings come
    meas[:, 0, 0:3] = S.GRAVITY * np.array([np.sin(0.3), 0.0, np.cos(0.3)])
    err = A.tilt_deg(A.rerun(meas, 0.5), up)
    assert err[0, 0] > 15 and err[0, 99] < err[0, 0] / 50
