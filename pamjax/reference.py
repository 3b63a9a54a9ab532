"""Posture references θ_d(t) and their muscle-space image l_d = l(θ_d).

Every reference is a pytree with a method ``posture(t) -> θ_d (2,)`` (rad). Derivatives are never
differenced: :func:`posture_derivatives` uses nested ``jax.jvp`` in t, and :func:`muscle_reference`
carries them through the closed-form kinematics.

* :class:`SmoothStep` — the paper's "initialised, generated" step (Fig. 2): a degree-7 polynomial
  blend from ``start`` to ``target`` over ``rise`` seconds from ``t0``; C³, so even the jerk that
  the POARC's ∂v_d/∂t needs is continuous.
* :class:`Sinusoid` — θ = amplitude · sin(2π t / period) + offset (Fig. 4: 2°, 5°, 15 s).
* :class:`Samples` — a natural cubic spline through sampled postures (C²), from a file.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import kinematics
from .params import Rig, pytree_dataclass
from .small import matvec


@pytree_dataclass
class SmoothStep:
    """start, target: (2,) rad; t0, rise: s."""

    start: jax.Array
    target: jax.Array
    t0: float
    rise: float

    def posture(self, t):
        tau = jnp.clip((t - self.t0) / self.rise, 0.0, 1.0)
        s = tau**4 * (35.0 - 84.0 * tau + 70.0 * tau**2 - 20.0 * tau**3)
        return self.start + (self.target - self.start) * s


@pytree_dataclass
class Sinusoid:
    """amplitude, offset: (2,) rad; period: s."""

    amplitude: jax.Array
    period: float
    offset: jax.Array

    def posture(self, t):
        return self.offset + self.amplitude * jnp.sin(2.0 * jnp.pi * t / self.period)


@pytree_dataclass
class Samples:
    """Natural cubic spline: knots t (K,) s, values theta (K, 2) rad, second derivatives m (K, 2)."""

    t: jax.Array
    theta: jax.Array
    m: jax.Array

    @staticmethod
    def from_arrays(t, theta) -> Samples:
        t = np.asarray(t, float)
        y = np.asarray(theta, float)
        if t.ndim != 1 or y.shape != (t.size, 2) or t.size < 2:
            raise ValueError("reference samples need times (K,) and postures (K, 2) with K >= 2")
        if np.any(np.diff(t) <= 0):
            raise ValueError("reference sample times must be strictly increasing")
        if not np.all(np.isfinite(t)) or not np.all(np.isfinite(y)):
            raise ValueError("reference samples must be finite numbers")
        # SciPy solves the tridiagonal system in O(K) (a 30 s file at 5 ms has 6000 knots);
        # its piecewise coefficients give y'' at the knots: 2·c[1], and 0 at the natural end.
        from scipy.interpolate import CubicSpline

        spline = CubicSpline(t, y, bc_type="natural", axis=0)
        m = np.concatenate([2.0 * spline.c[1], np.zeros((1, 2))], axis=0)
        return Samples(jnp.asarray(t), jnp.asarray(y), jnp.asarray(m))

    def posture(self, t):
        t = jnp.clip(t, self.t[0], self.t[-1])
        i = jnp.clip(jnp.searchsorted(self.t, t, side="right") - 1, 0, self.t.shape[0] - 2)
        t0, t1 = self.t[i], self.t[i + 1]
        h = t1 - t0
        a, b = (t1 - t) / h, (t - t0) / h
        y0, y1, m0, m1 = self.theta[i], self.theta[i + 1], self.m[i], self.m[i + 1]
        return a * y0 + b * y1 + ((a**3 - a) * m0 + (b**3 - b) * m1) * h**2 / 6.0


Reference = SmoothStep | Sinusoid | Samples


def paper_step() -> SmoothStep:
    """Smooth step of the kind of Fig. 2: from 0 to (3°, −3°), rising over 2 s from t = 1 s."""
    return SmoothStep(jnp.zeros(2), jnp.deg2rad(jnp.array([3.0, -3.0])), 1.0, 2.0)


def paper_sine() -> Sinusoid:
    """The sinusoid of Fig. 4: θx amplitude 2°, θy amplitude 5°, period 15 s."""
    return Sinusoid(jnp.deg2rad(jnp.array([2.0, 5.0])), 15.0, jnp.zeros(2))


def posture_derivatives(ref, t):
    """(θ_d, θ̇_d, θ̈_d), each (2,), by nested jvp in t."""
    t = jnp.asarray(t, dtype=jnp.result_type(float))
    first = lambda s: jax.jvp(ref.posture, (s,), (jnp.ones_like(s),))
    (theta, theta_dot), (_, theta_ddot) = jax.jvp(first, (t,), (jnp.ones_like(t),))
    return theta, theta_dot, theta_ddot


def muscle_reference(ref, t, rig: Rig):
    """(l_d, l̇_d, l̈_d), each (3,): the reference through the kinematics of ``rig``."""
    theta, theta_dot, theta_ddot = posture_derivatives(ref, t)
    # the chain rule through the closed-form kinematics: l̈ = J θ̈ + J̇θ̇ (see kinematics.length_rates)
    l, jac, jdot_qdot = kinematics.length_rates(theta, theta_dot, rig.geometry, rig.muscle)
    return l, matvec(jac, theta_dot), matvec(jac, theta_ddot) + jdot_qdot


def load_samples(path: str) -> Samples:
    """Read a reference file: CSV with columns t_s, theta_x_deg, theta_y_deg (``#`` comments)."""
    from .logs import read_csv_columns

    cols = read_csv_columns(path, ("t_s", "theta_x_deg", "theta_y_deg"))
    theta = np.deg2rad(np.column_stack([cols["theta_x_deg"], cols["theta_y_deg"]]))
    try:
        return Samples.from_arrays(cols["t_s"], theta)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
