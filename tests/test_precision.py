"""The physics, the expert and the perturbation sampler build every dot product with
full float32 precision (mjx_solo.precision): on an Ampere or newer GPU a DEFAULT one
runs in TensorFloat32. Checked on the traced programs, so it holds on a CPU too."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.extend import core as jcore

from centroidal import admm, ocp, scenarios
from centroidal import mpc as MPC
from centroidal.gaits import get_gait
from learning import perturb as P
from mjx_solo.precision import full_precision

FULL = (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)


def dot_precisions(closed) -> list:
    """The precision of every dot_general in a closed jaxpr, sub-jaxprs included."""
    out = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                out.append(eqn.params["precision"])
            for value in eqn.params.values():
                for sub in value if isinstance(value, (tuple, list)) else [value]:
                    if isinstance(sub, jcore.ClosedJaxpr):
                        walk(sub.jaxpr)
                    elif isinstance(sub, jcore.Jaxpr):
                        walk(sub)

    walk(closed.jaxpr)
    return out


def assert_full(fn, *args):
    precisions = dot_precisions(jax.make_jaxpr(fn)(*args))
    assert precisions, "no dot product traced: the check would be empty"
    default = sum(p != FULL for p in precisions)
    assert default == 0, f"{default} of {len(precisions)} dot products not at full precision"


def test_full_precision_is_scoped_and_holds_under_jit_vmap_and_grad():
    def f(a):
        return jnp.sum(jnp.tanh(a @ a.T) @ a)

    a = jnp.ones((2, 3, 3))
    assert set(dot_precisions(jax.make_jaxpr(jax.vmap(f))(a))) == {None}  # the default
    g = full_precision(f)
    assert_full(jax.jit(jax.vmap(g)), a)
    assert_full(jax.grad(lambda a: jax.vmap(g)(a).sum()), a)
    # a network outside the wrapped functions keeps the device's default
    assert set(dot_precisions(jax.make_jaxpr(lambda a: jax.vmap(g)(a) + jax.vmap(f)(a))(a))) \
        == {None, FULL}


@pytest.fixture(scope="module")
def trot(env):
    expert = MPC.Expert(env, "trot")
    state = env.reset(jax.random.PRNGKey(0))
    return expert, state, jnp.array([0.3, 0.0, 0.0])


def test_physics_is_traced_at_full_precision(env, trot):
    _, state, _ = trot
    assert_full(env.step, state, jnp.zeros(12))
    assert_full(lambda k, q: env.reset(k, q=q), jax.random.PRNGKey(1), jnp.asarray(env.q0))
    assert_full(env.state_vector, state)


def test_expert_and_sampler_are_traced_at_full_precision(env, trot):
    expert, state, cmd = trot
    assert_full(expert.init, state, cmd)  # contact plan, centroidal ADMM, iLQR
    mpc = expert.blank(state, cmd)
    assert_full(lambda m, s: expert.action(m.plan, s), mpc, state)  # eq. 3
    q, v = jnp.asarray(env.q0), jnp.zeros(18)
    assert_full(lambda k: P.perturbed_start(expert.kin, k, q, v, jnp.ones(4),
                                            P.public_scales("trot")), jax.random.PRNGKey(2))
    gait, cfg = get_gait("jump"), ocp.default_config("jump")
    problem = scenarios.nominal_problem(gait, cfg, np.array([0.3, 0.0, 0.0]))
    assert_full(lambda p: admm.solve(p, cfg), problem)
