"""Sensors: angle sensors (quantization, white noise, dither) and pressure sensors (ARC only).

The one-sample delay of the angle sensors is a buffer in the rollout (see :mod:`pamjax.simulate`);
this module only turns a true value into a sample. Quantization is ``q·round(x/q)`` in value, but
its gradient is passed straight through (d/dx = 1): the exact staircase has a zero derivative
almost everywhere, which would cut every gradient through the feedback loop.

On the smooth path (``SimConfig.smooth``, what the gradient tuner differentiates) the quantizer is
replaced by its equivalent additive noise, uniform on [−q/2, q/2] (Widrow's model of a fine
quantizer: the same error variance q²/12, independent of the signal): the straight-through
staircase made the smooth path's cost a staircase in the gains at small scales, where finite
differences and autodiff disagree and line searches stall. The exact path keeps the staircase.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .params import Sensors


def quantize(x: jax.Array, quantum) -> jax.Array:
    """Round to multiples of ``quantum`` (no-op for quantum = 0), straight-through gradient."""
    q = jnp.where(quantum > 0, quantum, 1.0)
    rounded = jnp.where(quantum > 0, jnp.round(x / q) * q, x)
    return x + jax.lax.stop_gradient(rounded - x)


def dither(t, sensors: Sensors):
    """Dither added to each measured angle at time t (rad): the sudden disturbance of Fig. 8."""
    on = (t >= sensors.dither_start) & (t < sensors.dither_start + sensors.dither_duration)
    return jnp.where(on, sensors.dither_amplitude, 0.0)


def _quantized(x, quantum, key, smooth: bool):
    """``x`` through the quantizer (exact), or plus its equivalent uniform noise (smooth)."""
    if not smooth:
        return quantize(x, quantum)
    return x + quantum * jax.random.uniform(jax.random.fold_in(key, 1), x.shape, x.dtype, -0.5, 0.5)


def measure_angles(theta: jax.Array, t, key: jax.Array, sensors: Sensors, smooth: bool = False) -> jax.Array:
    """One sample of the posture sensors (rad), (2,); ``smooth``: the quantizer as additive noise."""
    noise = sensors.angle_noise * jax.random.normal(key, theta.shape, theta.dtype)
    return _quantized(theta + noise + dither(t, sensors), sensors.angle_quantum, key, smooth)


def measure_pressures(p: jax.Array, key: jax.Array, sensors: Sensors, smooth: bool = False) -> jax.Array:
    """One sample of the pressure sensors (Pa gauge), (3,); ``smooth``: the quantizer as additive noise."""
    noise = sensors.pressure_noise * jax.random.normal(key, p.shape, p.dtype)
    return _quantized(p + noise, sensors.pressure_quantum, key, smooth)
