"""Centroidal plans of trot, jump and bound: CoM height, forward velocity, vertical
contact forces per foot, after 0.6 s of steady replanning.

    python -m experiments.plot_centroidal

Writes experiments/results/centroidal_plans.png and centroidal_plans.json (rows
{gait, iters, primal, cost, max_cone_violation}).
"""

from __future__ import annotations

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

COMMAND = {"trot": 0.5, "jump": 0.3, "bound": 0.3}


def main() -> None:
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from centroidal import admm, dynamics, ocp, scenarios
    from centroidal.gaits import get_gait
    from experiments.results_io import RESULTS, device_name, write_results
    from mjx_solo import constants as C

    fig, axes = plt.subplots(3, len(COMMAND), figsize=(4 * len(COMMAND), 7), sharex="col")
    rows = []
    for j, (name, speed) in enumerate(COMMAND.items()):
        gait, cfg = get_gait(name), ocp.default_config(name)
        step = jax.jit(lambda p, prev: admm.replan(p, cfg, prev))
        probs, sols = scenarios.follow_plans(gait, cfg, [speed, 0.0, 0.0], 13, step)
        p, s = probs[-1], sols[-1]
        t = np.asarray(p.t)
        x, f = np.asarray(s.x), np.asarray(s.f) * ocp.robot_inertia().mass
        axes[0, j].plot(t, x[:, 2], "o-", label="plan")
        axes[0, j].plot(t, np.asarray(p.x_ref[:, 2]), "--", label="reference")
        axes[0, j].set(title=f"{name} ({speed} m/s)", ylabel="CoM height [m]")
        axes[1, j].plot(t, x[:, 3], "o-")
        axes[1, j].axhline(speed, ls="--", c="gray")
        axes[1, j].set(ylabel="CoM forward velocity [m/s]")
        for leg in range(4):
            axes[2, j].step(t[:-1], f[:, leg, 2], where="post", label=C.LEGS[leg])
        axes[2, j].set(ylabel="vertical force [N]", xlabel="time [s]")
        axes[0, j].legend(fontsize=7)
        axes[2, j].legend(fontsize=7)
        rows.append({"device": device_name(), "gait": name, "iters": int(s.iters),
                     "primal": float(s.primal), "cost": float(s.cost),
                     "max_cone_violation": float(dynamics.cone_violation(s.f, cfg.mu).max())})
    fig.tight_layout()
    fig.savefig(RESULTS / "centroidal_plans.png", dpi=110)
    print("wrote", write_results("centroidal_plans", rows), RESULTS / "centroidal_plans.png")


if __name__ == "__main__":
    main()
