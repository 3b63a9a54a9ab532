"""Rigid-body dynamics of the platform about the spherical joint, Eq. (1) of the paper.

M(θ), C(θ, θ̇)θ̇ and G(θ) are not written by hand: they follow from the kinetic energy
T = ½ ω_bᵀ I ω_b with ω_b = Ry(θy)ᵀ[θ̇x, 0, 0]ᵀ + [0, θ̇y, 0]ᵀ and the potential
U = m g (R(θ) c_m)_z through Lagrange's equations, differentiated by JAX:

    M = ∂²T/∂θ̇²,   C θ̇ = (∂²T/∂θ̇∂θ) θ̇ − ∂T/∂θ,   G = ∂U/∂θ.

The equation of motion with generalised force Q (N·m) is M θ̈ + C θ̇ + G = Q, Q = Jᵀ F − d_t.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .kinematics import rotation
from .params import Body


def body_rate(theta: jax.Array, theta_dot: jax.Array) -> jax.Array:
    """Body angular velocity ω_b (rad/s, (3,)) for R = Rx(θx)Ry(θy)."""
    cy, sy = jnp.cos(theta[1]), jnp.sin(theta[1])
    # Ry(θy)ᵀ [θ̇x, 0, 0] = [cy θ̇x, 0, sy θ̇x]
    return jnp.array([cy * theta_dot[0], theta_dot[1], sy * theta_dot[0]])


def kinetic_energy(theta: jax.Array, theta_dot: jax.Array, body: Body) -> jax.Array:
    w = body_rate(theta, theta_dot)
    inertia = jnp.array([body.inertia_xx, body.inertia_yy, body.inertia_zz])
    return 0.5 * jnp.sum(inertia * w * w)


def potential_energy(theta: jax.Array, body: Body) -> jax.Array:
    com = jnp.array([body.com_x, body.com_y, body.com_z])
    return body.mass * body.gravity * (rotation(theta) @ com)[2]


def mass_matrix(theta: jax.Array, body: Body) -> jax.Array:
    """M(θ) = ∂²T/∂θ̇², shape (2, 2), kg·m²."""
    return jax.hessian(kinetic_energy, argnums=1)(theta, jnp.zeros(2, theta.dtype), body)


def coriolis(theta: jax.Array, theta_dot: jax.Array, body: Body) -> jax.Array:
    """C(θ, θ̇)θ̇ = (d/dt ∂T/∂θ̇ at θ̈ = 0) − ∂T/∂θ, shape (2,), N·m."""
    dT_dqdot = lambda q: jax.grad(kinetic_energy, argnums=1)(q, theta_dot, body)
    _, mdot_qdot = jax.jvp(dT_dqdot, (theta,), (theta_dot,))
    return mdot_qdot - jax.grad(kinetic_energy, argnums=0)(theta, theta_dot, body)


def gravity(theta: jax.Array, body: Body) -> jax.Array:
    """G(θ) = ∂U/∂θ, shape (2,), N·m."""
    return jax.grad(potential_energy)(theta, body)


def forward_dynamics(theta: jax.Array, theta_dot: jax.Array, torque: jax.Array, body: Body) -> jax.Array:
    """θ̈ = M⁻¹ (Q − C θ̇ − G) for the generalised force Q (N·m), shape (2,)."""
    rhs = torque - coriolis(theta, theta_dot, body) - gravity(theta, body)
    return jnp.linalg.solve(mass_matrix(theta, body), rhs)
