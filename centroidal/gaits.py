"""Gait library as data.

A gait is periodic: foot i (order FL, FR, HL, HR) has phase
    phi_i(t) = fmod(t + offset_i * T, T)
and is in stance while phi_i <= stance * T. The phase variable given to the networks
is fmod(t, T) / T in [0, 1).

Starting values are the public BiConMP / follow-up values (see the shared parameter
notes); pace (lateral pairs) is added with trot's timing. Deviations for MJX are
recorded in each entry's `notes`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

KNOT_DT = 0.05  # s, spacing of the centroidal problem's knots


@dataclass(frozen=True)
class Gait:
    name: str
    period: float  # T [s]
    stance: float  # fraction of T a foot is on the ground
    offsets: tuple[float, float, float, float]  # per leg FL, FR, HL, HR, fraction of T
    step_height: float  # m, swing apex above the ground
    nominal_height: float  # m, base height
    horizon: float  # planning horizon as a multiple of T
    kp: float  # joint PD gains of eq. 3
    kd: float
    stand_first: float = 0.0  # s: every foot stays down until its first lift-off >= this
    notes: str = ""

    def validate(self) -> None:
        if not self.period > 0:
            raise ValueError(f"gait {self.name!r}: period must be > 0, got {self.period}")
        if not 0 < self.stance <= 1:
            raise ValueError(f"gait {self.name!r}: stance must be in (0, 1], got {self.stance}")
        if len(self.offsets) != 4 or any(not 0 <= o < 1 for o in self.offsets):
            raise ValueError(f"gait {self.name!r}: offsets must be 4 values in [0, 1)")
        if not self.horizon > 0:
            raise ValueError(f"gait {self.name!r}: horizon must be > 0, got {self.horizon}")
        if self.step_height < 0 or not self.nominal_height > 0:
            raise ValueError(f"gait {self.name!r}: step_height >= 0 and nominal_height > 0")
        if self.kp < 0 or self.kd < 0:
            raise ValueError(f"gait {self.name!r}: gains must be >= 0")
        if not self.stand_first >= 0:
            raise ValueError(f"gait {self.name!r}: stand_first must be >= 0")

    def first_liftoff(self) -> np.ndarray:
        """(4,) time of each foot's first lift-off at or after stand_first [s]: before
        it the foot stays in stance (the robot starts from standing; a jump needs its
        full push-off, not the 0.05 s left of a stance under way at t = 0)."""
        T, st, s = self.period, self.stance * self.period, self.stand_first
        phi = np.mod(s + np.asarray(self.offsets) * T, T)
        return s + np.mod(st - phi, T)

    @property
    def n_knots(self) -> int:
        """Knots of the centroidal (dynamics) problem: round(horizon * T / 0.05)."""
        return max(1, int(round(self.horizon * self.period / KNOT_DT)))

    @property
    def n_kinematic_knots(self) -> int:
        return max(1, self.n_knots // 2)

    def stance_flags(self, t) -> np.ndarray:
        """(..., 4) 1.0 where the foot is in stance at time(s) t (numpy or jax)."""
        xp = _xp(t)
        t = xp.asarray(t)[..., None]
        phi = xp.mod(t + xp.asarray(self.offsets) * self.period, self.period)
        stance = (phi <= self.stance * self.period + 1e-9) | (t < self.first_liftoff())
        return stance.astype(xp.float32)

    def phase(self, t):
        xp = _xp(t)
        return xp.mod(xp.asarray(t), self.period) / self.period


def _xp(x):
    if type(x).__module__.startswith("jax"):
        import jax.numpy as jnp

        return jnp
    return np


GAITS: dict[str, Gait] = {
    g.name: g
    for g in [
        Gait("trot", 0.5, 0.6, (0.0, 0.5, 0.5, 0.0), 0.05, 0.20, 1.0, 3.0, 0.15,
             notes="kd 0.05 -> 0.15: swing legs tracked their plan too loosely in MJX"),
        Gait("jump", 0.5, 0.6, (0.3, 0.3, 0.3, 0.3), 0.05, 0.25, 2.0, 2.5, 0.25,
             stand_first=0.3,
             notes="stand_first 0.3 s: first lift-off at 0.55 s (0.65 s with stance 0.6). "
                   "stance 0.4 -> 0.6: on the 0.05 s knot grid the public 0.4 gives a "
                   "0.25 s flight, which needs a take-off CoM velocity of 1.23 m/s; the "
                   "plan asked 1.12-1.16, the closed loop reached 0.79 (kinematic foot "
                   "weight 1e4), 0.89 (1e5), 0.94 (1e6), torque at most 1.7 of 2.7 N m "
                   "(the eq. 3 joint PD cancels part of the push-off, see wholebody.py), "
                   "touched down at base height 0.16 m with 1.7 m/s and fell at 0.85 s. "
                   "With 0.6 (0.15 s flight, about 0.74 m/s needed) it jumps periodically "
                   "(feet 5-6 cm up, base 0.19-0.29 m) and survived 3 s in place. "
                   "kd 0.08 -> 0.25 (2026-12-15): with 0.08, 5 of 64 perturbed starts "
                   "fell, 4 of them rolling or pitching past 30 deg within 0.1 s of an "
                   "uneven push-off (one leg saturated at 2.7 N m while the others had "
                   "left the ground); on those 64 starts 0.15 left 2 falls of the first "
                   "16 tried, twice the orientation gain 3, half of it 5, 0.25 one "
                   "(and 2 of all 64)."),
        Gait("bound", 0.3, 0.5, (0.0, 0.0, 0.5, 0.5), 0.07, 0.25, 1.5, 3.0, 0.05,
             stand_first=0.3),
        Gait("air_bound", 0.3, 0.4, (0.0, 0.0, 0.5, 0.5), 0.07, 0.25, 2.0, 3.0, 0.05,
             stand_first=0.3),
        Gait("gallop", 0.5, 0.35, (0.0, 0.8, 0.7, 0.5), 0.08, 0.26, 2.0, 3.5, 0.1,
             stand_first=0.3),
        Gait("walk", 0.6, 0.8, (0.6, 0.0, 0.2, 0.8), 0.05, 0.24, 1.0, 3.5, 0.15,
             notes="horizon 0.5 -> 1.0 T (0.3 -> 0.6 s, 6 -> 12 knots; 2026-12-21): with "
                   "0.3 s the plan saw at most one swing ahead, the base drifted sideways "
                   "(vy to -0.5 m/s at 0.3 m/s forward) and rolled 6 -> 26 deg over five "
                   "cycles, falling at 2.97 s; with 0.6 s it settles into a limit cycle "
                   "(roll -4 to +6 deg, vy within 0.06 m/s)"),
        Gait("pace", 0.5, 0.6, (0.0, 0.5, 0.0, 0.5), 0.05, 0.22, 1.0, 3.0, 0.05,
             notes="not in the public set: lateral pairs with trot's timing"),
        Gait("stand", 0.5, 1.0, (0.0, 0.0, 0.0, 0.0), 0.0, 0.26, 2.0, 3.0, 0.1),
    ]
}


def get_gait(name: str, **overrides) -> Gait:
    """The named gait, optionally with fields overridden (validated)."""
    if name not in GAITS:
        raise ValueError(f"unknown gait {name!r}; known gaits: {', '.join(GAITS)}")
    g = replace(GAITS[name], **overrides) if overrides else GAITS[name]
    g.validate()
    return g
