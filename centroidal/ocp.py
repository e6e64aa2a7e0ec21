"""The centroidal optimal control problem of eq. 1: configuration, references, cost.

Notation (as in dynamics.py): N intervals, knots k = 0..N; x (N+1, 9) = [c, cd, h],
f (N, 4, 3) forces / mass, contact (N+1, 4), feet (N+1, 4, 3), dt (N,).

    min  sum_{k=1}^{N} (x_k - xr_k)^T Q_k (x_k - xr_k)
         + sum_{k<N} sum_j n_k^j (f_kj - fg_kj)^T R (f_kj - fg_kj)
    s.t. x_{k+1} = step(x_k, f_k)                          (1b-d)
         ||f_kj,xy|| <= mu f_kj,z, f_kj = 0 in swing       (1e)
         c_k - center_k in the CoM box, x_0 = measured      (1f)
with Q_k = Q (k < N), Q_N = Q_terminal, all diagonal, and center_k the mean of the
feet in contact (of all planned feet in flight), and fg_k gravity shared equally by
the stance feet (a deviation from the public code's regularisation to zero: with it
a static stance costs nothing, so plans do not sag at the horizon's end).

References: c_ref follows the base position predicted under the command (plus the
CoM offset at q0) at the gait's nominal CoM height; cd_ref is the commanded velocity
turned by the predicted yaw; h_ref = (I_c / m) w_des - k_ori * log(R R_des^T), the
orientation correction, with w_des = (0, 0, yaw rate) and R_des the upright pose at
the measured yaw.

Weights start from the public BiConMP values (see the shared parameter notes):
trot and its relatives (walk, pace, stand) use trot's; jump uses trot's with the
vertical force weight 15; bound (and air_bound, gallop) its running weights and
trot's terminal ones, which the public notes do not give for bound.
ADMM penalty: the public rho = 5e4 on every dynamics row took 45-100 iterations cold;
scaled per row group (c, cd, h) by rho_scale = (3, 0.2, 2) (a scan over 0.02-80 per
group on steady replans of every gait, 2026-12) it takes 10-50 cold and 7-33 warm,
with the same optimum to 0.3%.
Planner friction mu = 0.8, below the simulator's 1.0 (and the second-order cone
lies inside MuJoCo's pyramid), so planned forces are realisable with margin.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import jax.numpy as jnp
import mujoco
import numpy as np

from centroidal import batching
from centroidal import kinematics as K
from centroidal.contact_plan import ContactPlan
from centroidal.gaits import Gait, get_gait
from mjx_solo import model as M
from mjx_solo import pytree
from mjx_solo.env import quat_to_mat
from mjx_solo.precision import full_precision
from mjx_solo.validate import check_array

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class CentroidalWeights:
    com: Vec3 = (1e-5, 1e-5, 1e5)  # running, CoM position
    com_vel: Vec3 = (10.0, 10.0, 200.0)
    ang_mom: Vec3 = (1e4, 1e4, 1e4)
    term_com: Vec3 = (1e6, 1e-4, 1e6)  # terminal
    term_com_vel: Vec3 = (100.0, 100.0, 2000.0)
    term_ang_mom: Vec3 = (1e6, 1e6, 1e6)
    force: Vec3 = (10.0, 10.0, 10.0)  # per contact force component (mass-normalised)
    ori_gain: Vec3 = (0.3, 0.5, 0.4)  # orientation correction of h_ref [m^2/s per rad]

    def q_running(self) -> np.ndarray:
        return np.array(self.com + self.com_vel + self.ang_mom)

    def q_terminal(self) -> np.ndarray:
        return np.array(self.term_com + self.term_com_vel + self.term_ang_mom)


@dataclass(frozen=True)
class CentroidalConfig:
    """Static settings of one gait's centroidal OCP and of its ADMM solver."""

    weights: CentroidalWeights = CentroidalWeights()
    mu: float = 0.8  # friction coefficient of the planner's second-order cones
    box_xy: float = 0.45  # m, CoM within +-box_xy of the contact centre
    box_z: tuple[float, float] = (0.0, 0.45)  # m, CoM height above the contact centre
    rho: float = 5e4  # ADMM penalty
    rho_scale: Vec3 = (3.0, 0.2, 2.0)  # per row group (c, cd, h) of the dynamics
    max_iters: int = 100  # outer ADMM iterations
    inner_iters: int = 5  # accelerated projected-gradient steps per force update
    tol_primal: float = 1e-3  # stop: ||dynamics violation|| < tol_primal (reference rule)
    tol_dual: float = 1e-2  # and dual residual < tol_dual * ||multipliers rho P||
    balance: float = 10.0  # residual balancing: rho x2 / x0.5 when one relative residual
    #                        exceeds the other this many times (0 disables it)
    relax: float = 1.0  # over-relaxation alpha of the state block (admm.py; 1: plain ADMM;
    #                     1.4 cut the jump's iterations 21 -> 17 but cost its expert 8 of
    #                     100 episodes, 1.8 37 -> 30 with the old rho_scale and it fell,
    #                     see _SOLVER and README)
    # Under vmap (see admm.solve): the whole batch runs lockstep_iters iterations
    # together, then the problems still going are gathered, straggler_chunk of the batch
    # at a time, and finished alone (batching.plain: 0 or >= max_iters, plain vmap).
    lockstep_iters: int = 32
    straggler_chunk: float = 0.0625

    def validate(self) -> None:
        if not (np.isfinite(self.mu) and self.mu > 0):
            raise ValueError(f"friction coefficient mu must be a finite number > 0, got {self.mu}")
        if not (self.rho > 0 and min(self.rho_scale) > 0):
            raise ValueError(f"ADMM penalty rho and rho_scale must be > 0, got {self.rho}, "
                             f"{self.rho_scale}")
        if self.max_iters < 1 or self.inner_iters < 1:
            raise ValueError("max_iters and inner_iters must be >= 1")
        if not 0.0 < self.relax < 2.0:
            raise ValueError(f"over-relaxation relax must lie in (0, 2), got {self.relax}")
        batching.check_settings("CentroidalConfig", self.lockstep_iters, self.straggler_chunk)
        if not (self.box_xy > 0 and self.box_z[0] < self.box_z[1]):
            raise ValueError("the CoM box needs box_xy > 0 and box_z[0] < box_z[1]")
        w = self.weights
        if min(w.q_running().min(), w.q_terminal().min(), min(w.force)) < 0:
            raise ValueError("centroidal weights must be >= 0")
        if min(w.force) <= 0:
            raise ValueError("force weights must be > 0 (they make the force step strongly convex)")


# Orientation gains: the public values x 0.25. With h = k / m, the public gains ask for
# a body rate of about 25 rad/s per rad of roll or pitch error (gain / (I / m)); with
# replans 0.05 s apart that loop overshoots and the closed-loop trot rolled over in
# 1-2 s (x 2: 0.7 s, x 0.5: ok for 3 s, x 0.25: ok for 10 s, measured at 0.5 m/s).
_ORI_SCALE = 0.25
_TROT = CentroidalWeights(ori_gain=tuple(_ORI_SCALE * g for g in (0.3, 0.5, 0.4)))
_BOUND = replace(_TROT, com=(1e-5, 1e-5, 5e4), com_vel=(10.0, 10.0, 1e3),
                 ang_mom=(5e3, 1e4, 5e3),
                 ori_gain=tuple(_ORI_SCALE * g for g in (0.2, 0.8, 0.8)))
_WEIGHTS = {
    "trot": _TROT, "walk": _TROT, "pace": _TROT, "stand": _TROT,
    "jump": replace(_TROT, force=(10.0, 10.0, 15.0),
                    ori_gain=tuple(_ORI_SCALE * g for g in (0.2, 0.5, 0.4))),
    "bound": _BOUND, "air_bound": _BOUND, "gallop": _BOUND,
}


# Jump: since 2026-12-24 the common settings, rho_scale (3, 0.2, 2) without
# over-relaxation. Before, (1, 0.5, 1) without relaxation (with (3, 0.2, 2) then, 16% of
# perturbed in-flight problems were unconverged after 300 iterations; not so now), then
# for a day (3, 0.2, 2) with relax 1.4. Measured 2026-12-24: the jump expert from the
# evaluation's 100 perturbed starts x 10 s (experiments.expert_eval, 2-core CPU) survives
# in 100 with these settings, 92 with relax 1.4, 99 with the old (1, 0.5, 1); over 5 s
# from 256 other starts (mpc_robustness --start-batch 2) 251, 252 and 250. The price:
# warm-started batch 4096 on one H100 68,282 solves/s in 21.1 iterations (max 32) against
# 78,312 in 17.6 (27) with relax 1.4 (bench_centroidal, one run), the single solve on the
# 2-core CPU 21 iterations against 17. See README, "Centroidal ADMM".
# ADMM settings per gait where they differ from CentroidalConfig's
_SOLVER: dict[str, dict] = {}


def default_config(gait: str, **overrides) -> CentroidalConfig:
    """The gait's centroidal configuration, with fields overridden (validated)."""
    get_gait(gait)  # clear error for an unknown gait
    base = CentroidalConfig(weights=_WEIGHTS[gait])
    cfg = replace(base, **(_SOLVER.get(gait, {}) | overrides))
    cfg.validate()
    return cfg


@dataclass(frozen=True)
class RobotInertia:
    mass: float  # kg
    com_offset: np.ndarray  # (3,) CoM in the base frame at q0 [m]
    inertia: np.ndarray  # (3, 3) composite inertia about the CoM at q0, base frame [kg m^2]
    feet: np.ndarray  # (4, 3) foot centres standing at q0 (base at the origin in xy) [m]
    base_height: float  # m, base height standing at q0


@functools.lru_cache(maxsize=1)
def robot_inertia() -> RobotInertia:
    """Mass, CoM offset, composite (locked-joint) inertia and standing feet at q0."""
    model = M.load_model()
    data = mujoco.MjData(model)
    data.qpos[:] = M.q0(model, height=0.0)
    mujoco.mj_kinematics(model, data)
    height = M.standing_height(model)
    feet = np.stack([data.xpos[model.body(n).id] for n in M.C.FOOT_BODIES]) + [0, 0, height]
    root = model.body(M.C.BASE_BODY).id
    bodies = M.robot_bodies(model)
    m = model.body_mass[bodies]
    com = (m[:, None] * data.xipos[bodies]).sum(0) / m.sum()
    inertia = np.zeros((3, 3))
    for b, mb in zip(bodies, m):
        R = data.ximat[b].reshape(3, 3)
        d = data.xipos[b] - com
        inertia += R @ np.diag(model.body_inertia[b]) @ R.T
        inertia += mb * (d @ d * np.eye(3) - np.outer(d, d))
    return RobotInertia(float(m.sum()), com - data.xpos[root], inertia, feet, height)


@pytree.dataclass
class CentroidalProblem:
    x0: jnp.ndarray  # (9,) measured [c, cd, h]
    x_ref: jnp.ndarray  # (N+1, 9)
    contact: jnp.ndarray  # (N+1, 4)
    feet: jnp.ndarray  # (N+1, 4, 3)
    dt: jnp.ndarray  # (N,)
    t: jnp.ndarray  # (N+1,) knot times, used to shift warm starts


def _rz(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1),
                      jnp.stack([z, z, o], -1)], -2)


@full_precision
def build_problem(gait: Gait, cfg: CentroidalConfig, plan: ContactPlan, x0, base_quat,
                  command, inertia: RobotInertia | None = None) -> CentroidalProblem:
    """Problem for one robot: plan (from contact_plan), x0 (9,) = measured CoM,
    CoM velocity and angular momentum / mass, base_quat (4,) wxyz, command (3,)."""
    n = gait.n_knots
    if plan.contact.shape != (n + 1, 4):
        raise ValueError(f"plan has {plan.contact.shape[0] - 1} intervals, gait {gait.name!r} "
                         f"needs {n}; build it with contact_plan(gait, ...)")
    x0 = check_array("x0 (CoM, CoM velocity, angular momentum / mass)", x0, (9,))
    base_quat = check_array("base_quat", base_quat, (4,))
    command = check_array("command", command, (3,))
    inertia = inertia or robot_inertia()
    base_quat = base_quat / jnp.linalg.norm(base_quat)
    R = quat_to_mat(base_quat)
    yaw0 = jnp.arctan2(R[1, 0], R[0, 0])
    off = jnp.asarray(inertia.com_offset)
    rz = _rz(plan.base_yaw)  # (N+1, 3, 3)
    c_xy = plan.base_xy + (rz @ off)[:, :2]
    c_ref = jnp.concatenate([c_xy, jnp.full((n + 1, 1), gait.nominal_height)], -1)
    v_ref = rz @ jnp.array([command[0], command[1], 0.0])
    i_world = R @ jnp.asarray(inertia.inertia) @ R.T / inertia.mass
    upright = jnp.stack([jnp.cos(0.5 * yaw0), 0.0, 0.0, jnp.sin(0.5 * yaw0)])
    err = K.quat_log(K.quat_mul(base_quat, K.quat_conj(upright)))  # log(R R_des^T)
    h_ref = i_world @ jnp.array([0.0, 0.0, command[2]]) - jnp.asarray(cfg.weights.ori_gain) * err
    x_ref = jnp.concatenate([c_ref, v_ref, jnp.broadcast_to(h_ref, (n + 1, 3))], -1)
    return CentroidalProblem(x0=x0, x_ref=x_ref, contact=plan.contact, feet=plan.feet,
                             dt=plan.dt, t=plan.t)


def contact_center(problem: CentroidalProblem):
    """(N+1, 3) mean of the feet in contact (of all feet at a flight knot)."""
    n = problem.contact
    w = jnp.where(n.sum(-1, keepdims=True) > 0, n, jnp.ones_like(n))
    return (w[..., None] * problem.feet).sum(-2) / w.sum(-1)[..., None]


def box_bounds(problem: CentroidalProblem, cfg: CentroidalConfig):
    """(lower, upper), each (N+1, 3): the CoM box of eq. 1f."""
    center = contact_center(problem)
    half = jnp.array([cfg.box_xy, cfg.box_xy, 0.0])
    lo = center - half + jnp.array([0.0, 0.0, cfg.box_z[0]])
    hi = center + half + jnp.array([0.0, 0.0, cfg.box_z[1]])
    return lo, hi


def state_weights(cfg: CentroidalConfig, n: int):
    """(N+1, 9) diagonal of Q_k (row 0 unused: x_0 is fixed)."""
    q = jnp.broadcast_to(jnp.asarray(cfg.weights.q_running()), (n + 1, 9))
    return q.at[-1].set(jnp.asarray(cfg.weights.q_terminal())).at[0].set(0.0)


def objective(problem: CentroidalProblem, cfg: CentroidalConfig, x, f):
    """Cost (1a) of a trajectory x (N+1, 9) and forces f (N, 4, 3)."""
    q = state_weights(cfg, problem.dt.shape[0])
    df = f * problem.contact[:-1, :, None] - gravity_forces(problem.contact[:-1])
    return jnp.sum(q * (x - problem.x_ref) ** 2) + jnp.sum(jnp.asarray(cfg.weights.force) * df**2)


def gravity_forces(contact):
    """(..., 4, 3) mass-normalised forces sharing gravity equally among stance feet."""
    n = contact.sum(-1, keepdims=True)
    fz = jnp.where(n > 0, M.C.GRAVITY / jnp.maximum(n, 1.0), 0.0) * contact
    return jnp.stack([jnp.zeros_like(fz), jnp.zeros_like(fz), fz], -1)

