"""The sensors: the exact quantizer, and its equivalent additive noise on the smooth path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pamjax as pj
from pamjax import sensors

FD_RTOL = 1e-3  # autodiff against central differences of a smooth cost


def test_smooth_quantizer_is_uniform_noise_of_one_quantum(key):
    """Widrow's model: error uniform on [−q/2, q/2], variance q²/12, mean 0, independent of the signal."""
    s = pj.with_overrides(pj.nominal_rig(), {"sensors.angle_noise": 0.0}).sensors
    q = float(s.angle_quantum)
    theta = jnp.array([0.0123, -0.0456])
    keys = jax.random.split(key, 20_000)
    err = jax.vmap(lambda k: sensors.measure_angles(theta, 0.0, k, s, smooth=True))(keys) - theta[None, :]
    err = np.asarray(err) / q
    assert err.min() >= -0.5 and err.max() <= 0.5
    assert abs(err.mean()) < 4 * np.sqrt(1 / 12 / err.size) and abs(err.var() - 1 / 12) < 0.003
    exact = np.asarray(sensors.measure_angles(theta, 0.0, key, s)) / q
    np.testing.assert_allclose(exact, np.round(exact), atol=1e-9)  # the exact path is on the grid


def test_the_smooth_paths_cost_has_no_staircase_in_the_gains():
    """With the quantizer as noise, central differences of the tracking cost in log k2 agree with
    autodiff at small steps too (with the straight-through staircase they did not below 3e-3)."""
    config = pj.SimConfig(valve_mode="average", smooth=True)
    g0 = pj.default_poarc_gains()
    key = jax.random.PRNGKey(0)

    def cost(log_k2):
        gains = g0.__class__(**{**g0.__dict__, "k2": jnp.exp(log_k2)})
        tr = pj.simulate(
            pj.POARC(), gains, pj.nominal_rig(), pj.paper_sine(), duration=0.6, config=config, model="nominal", key=key
        )
        return pj.metrics.tracking_cost(tr)

    x = jnp.log(g0.k2)
    f = jax.jit(cost)
    grad = float(jax.jit(jax.jacfwd(cost))(x))  # forward mode: one tangent, a quicker compile than reverse
    for step in (1e-4, 1e-3):
        fd = (float(f(x + step)) - float(f(x - step))) / (2 * step)
        assert fd == pytest.approx(grad, rel=FD_RTOL), (step, fd, grad)
