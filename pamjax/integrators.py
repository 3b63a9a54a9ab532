"""The integration steps of the plant: classical RK4 and the integrating-factor (Lawson) RK4.

A step advances ẋ = f(x) by h for a state pytree (:class:`pamjax.plant.PlantState`); the Lawson
step takes the stiff part of the muscle friction out exactly (docs/model.md, "Integration").
:func:`pamjax.plant.step_period` chooses between them (``SimConfig.integrator``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .small import matvec


def axpy(a, x, y):
    """y + a·x, leaf by leaf (x, y: states of one pytree structure)."""
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(f, x, h):
    """One classical RK4 step of ẋ = f(x) with step h."""
    k1 = f(x)
    k2 = f(axpy(h / 2, k1, x))
    k3 = f(axpy(h / 2, k2, x))
    k4 = f(axpy(h, k3, x))
    return jax.tree.map(lambda x0, a, b, c, d: x0 + h / 6 * (a + 2 * b + 2 * c + d), x, k1, k2, k3, k4)


# RK4's stability interval on the negative real axis is |hλ| < 2.785; the integrating factor
# takes over the part of the friction's stiffness that would push h|λ| above this margin.
RK4_STIFFNESS_MARGIN = 2.5


def expm2_real(m):
    """exp(m) of a 2×2 matrix with real eigenvalues (here −M⁻¹D, D symmetric positive definite).

    exp(m) = e^s [cosh(q) I + sinh(q)/q (m − s I)], s = tr(m)/2, q² = ((m00 − m11)/2)² + m01 m10
    (Cayley–Hamilton); q² is written as a sum of non-negative terms, so it has no cancellation,
    and the series branch keeps the gradient finite where the eigenvalues coincide (θ = 0 of
    the symmetric rig).
    """
    s = 0.5 * (m[0, 0] + m[1, 1])
    z = (0.5 * (m[0, 0] - m[1, 1])) ** 2 + m[0, 1] * m[1, 0]
    z = jnp.maximum(z, 0.0)
    small = z < 1e-4
    q = jnp.sqrt(jnp.where(small, 1.0, z))
    # e^s cosh q and e^s sinh(q)/q from e^(s±q): no overflow for the very stiff (s + q ≤ 0)
    up, down = jnp.exp(s + q), jnp.exp(s - q)
    es = jnp.exp(s)
    ch = jnp.where(small, es * (1.0 + z / 2.0 + z * z / 24.0 + z**3 / 720.0), 0.5 * (up + down))
    shc = jnp.where(small, es * (1.0 + z / 6.0 + z * z / 120.0 + z**3 / 5040.0), 0.5 * (up - down) / q)
    eye = jnp.eye(2, dtype=m.dtype)
    return ch * eye + shc * (m - s * eye)


def stiff_part(a_friction, h):
    """The part of the friction's θ̇-Jacobian that RK4 cannot take at step h, (2, 2) s⁻¹.

    With λ the largest |eigenvalue| of ``a_friction`` (smoothly over-estimated where the two
    coincide), the fraction 1 − min(1, margin / (hλ)) of it: zero wherever RK4 is stable, so
    the step is then exactly RK4; above the margin what is left for RK4 has h|λ| = margin.
    """
    tr = -(a_friction[0, 0] + a_friction[1, 1])
    disc = (0.5 * (a_friction[0, 0] - a_friction[1, 1])) ** 2 + a_friction[0, 1] * a_friction[1, 0]
    lam = 0.5 * tr + jnp.sqrt(disc + (1e-3 * tr) ** 2 + 1e-30)
    hl = h * lam
    stiff = hl > RK4_STIFFNESS_MARGIN
    # double where: zero-length steps (coinciding switching instants) must not put inf into the gradient
    frac = jnp.where(stiff, 1.0 - RK4_STIFFNESS_MARGIN / jnp.where(stiff, hl, 1.0), 0.0)
    return frac * a_friction


def lawson_rk4_step(f_and_a, f, x, h):
    """One integrating-factor RK4 (Lawson) step with the stiff friction taken out exactly.

    Write ẋ = A x + N(x), where A acts on θ̇ only: A θ̇ is the part of the friction's velocity
    Jacobian that explicit RK4 cannot take at step h (:func:`stiff_part`, frozen at the step's
    start), and N = f − A x is the rest. With E = exp(hA/2) (2×2, closed form):

        k1 = N(x),  k2 = N(E(x + h/2 k1)),  k3 = N(E x + h/2 k2),  k4 = N(E² x + h E k3)
        x⁺ = E² x + h/6 (E² k1 + 2 E (k2 + k3) + k4)

    Where A = 0 (the friction's stiffness within RK4's stability interval: low pressure, low
    friction, short steps) this *is* classical RK4, fourth order, bit for bit in structure.
    Above it the fast friction mode decays exactly through E, so the step stays stable at any
    h, pressure or friction (docs/model.md, "Integration" has the measurements against RK4,
    ROS2 and plain Lawson-RK4 that chose this scheme). Cost: RK4's four evaluations plus one
    2×2 exponential and a few 2×2 products.
    """
    f1, a_fric = f_and_a(x)
    a = stiff_part(a_fric, h)
    e = expm2_real(0.5 * h * a)

    def n(y, fy):  # N(y) = f(y) − A y
        return dataclasses.replace(fy, theta_dot=fy.theta_dot - matvec(a, y.theta_dot))

    def ev(y):  # E y
        return dataclasses.replace(y, theta_dot=matvec(e, y.theta_dot))

    k1 = n(x, f1)
    y2 = ev(axpy(h / 2, k1, x))
    k2 = n(y2, f(y2))
    ex = ev(x)
    y3 = axpy(h / 2, k2, ex)
    k3 = n(y3, f(y3))
    e2x = ev(ex)
    y4 = axpy(h, ev(k3), e2x)
    k4 = n(y4, f(y4))
    inc = jax.tree.map(lambda a1, b, c, d: a1 + 2.0 * (b + c) + d, ev(ev(k1)), ev(k2), ev(k3), k4)
    return axpy(h / 6, inc, e2x)


def integrate(f, x, duration, substeps: int):
    """Integrate ẋ = f(x) over ``duration`` with ``substeps`` equal RK4 steps (x: any pytree)."""
    h = duration / substeps
    return jax.lax.fori_loop(0, substeps, lambda _, y: rk4_step(f, y, h), x)
