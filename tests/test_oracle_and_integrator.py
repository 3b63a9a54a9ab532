"""The JAX plant against the independent NumPy oracle, and the integrator's order of accuracy."""

import jax
import jax.numpy as jnp
import numpy as np

import pamjax as pj
from pamjax import integrators, plant
from pamjax import numpy_reference as npr

ORACLE_RTOL = 1e-10


def _random_states(rng, b):
    return (
        rng.uniform(-0.15, 0.15, (b, 2)),
        rng.uniform(-1.5, 1.5, (b, 2)),
        rng.uniform(-5e4, 6.5e5, (b, 3)),
        rng.uniform(0, 1, (b, 3)),
        rng.uniform(0, 1, (b, 3)),
    )


def _random_rigs(rng, b):
    base = pj.nominal_rig()
    scale = lambda x: np.asarray(x) * rng.uniform(0.8, 1.2, b)
    rigs = jax.tree.map(scale, base)
    # r_l must stay inside (b, 1): keep the laminar ratio nominal
    return jax.tree.map(
        np.asarray, pj.params._replace_path(rigs, ["valve", "laminar_ratio"], np.full(b, base.valve.laminar_ratio))
    )


def test_jax_derivative_equals_numpy_oracle_on_random_states_and_rigs():
    rng = np.random.default_rng(7)
    b = 64
    th, thd, p, oi, oo = _random_states(rng, b)
    rigs = _random_rigs(rng, b)
    ref = npr.derivative(rigs, th, thd, p, oi, oo)
    f = jax.vmap(lambda r, a, v, q, i, o: plant.derivative(r, plant.PlantState(a, v, q), i, o))
    got = f(rigs, th, thd, p, oi, oo)
    for want, have in zip(ref, (got.theta, got.theta_dot, got.p)):
        scale = np.max(np.abs(want), axis=1, keepdims=True)
        np.testing.assert_array_less(np.abs(np.asarray(have) - want) / scale, ORACLE_RTOL)


def test_rk4_error_falls_with_order_four(quiet_rig):
    """Error of one 20 ms stretch against a fine-step solution, valves open: slope 4 in log-log."""
    rig = quiet_rig
    # pressures chosen so no flow ratio crosses a branch point of ψ (r = b, r = r_l) during the stretch
    x0 = plant.PlantState(jnp.array([0.03, -0.02]), jnp.array([0.5, -0.3]), jnp.array([3e5, 4e5, 3e5]))
    oi, oo = jnp.array([1.0, 0.0, 0.5]), jnp.array([0.0, 1.0, 0.0])
    f = lambda s: plant.derivative(rig, s, oi, oo)
    run = jax.jit(lambda s, n: integrators.integrate(f, s, 0.02, n), static_argnums=1)
    fine = run(x0, 4096)
    ns = [32, 64, 128]
    errs = []
    for n in ns:
        x = run(x0, n)
        errs.append(float(jnp.max(jnp.abs((x.theta - fine.theta) / jnp.max(jnp.abs(fine.theta))))))
    slope = np.polyfit(np.log(0.02 / np.array(ns)), np.log(errs), 1)[0]
    assert 3.6 < slope < 4.4, (slope, errs)
