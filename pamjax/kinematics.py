"""Kinematics of the 2-DOF platform: muscle contractive lengths l(θ) and the Jacobian J(θ).

Notation (PHYSICS.md §1, paper Eq. (1)): θ = [θx, θy] (rad), R(θ) = Rx(θx)·Ry(θy); base points
b_i and platform points a_i at angles φ_i = 90°, 210°, 330°; joint centre c = [0, 0, h].
Muscle line length L_i = ‖c + R a_i − b_i‖, contractive length l_i = L0 − (L_i − L_fit) (m),
contraction ε_i = l_i / L0, and J = ∂l/∂θ (3×2, m/rad) so that l̇ = J θ̇ (the paper's Eq. (3)).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .params import Geometry, Muscle

# numpy, not jnp: a module-level jnp array would be created before x64 can be enabled
ANGLES = np.deg2rad(np.array([90.0, 210.0, 330.0]))


def rotation(theta: jax.Array) -> jax.Array:
    """R(θ) = Rx(θx) Ry(θy), shape (3, 3)."""
    cx, sx = jnp.cos(theta[0]), jnp.sin(theta[0])
    cy, sy = jnp.cos(theta[1]), jnp.sin(theta[1])
    one, zero = jnp.ones_like(cx), jnp.zeros_like(cx)
    rx = jnp.array([[one, zero, zero], [zero, cx, -sx], [zero, sx, cx]])
    ry = jnp.array([[cy, zero, sy], [zero, one, zero], [-sy, zero, cy]])
    return rx @ ry


def attachment_points(geometry: Geometry) -> tuple[jax.Array, jax.Array]:
    """Base points b_i (world) and platform points a_i (platform frame), each (3, 3) rows i."""
    c, s = jnp.cos(ANGLES), jnp.sin(ANGLES)
    z = jnp.zeros(3)
    base = geometry.r_base * jnp.stack([c, s, z], axis=1)
    plat = jnp.stack([geometry.r_platform * c, geometry.r_platform * s, z - geometry.platform_offset], axis=1)
    return base, plat


def line_lengths(theta: jax.Array, geometry: Geometry) -> jax.Array:
    """Muscle line lengths L_i(θ), shape (3,), m."""
    base, plat = attachment_points(geometry)
    centre = jnp.array([0.0, 0.0, 1.0]) * geometry.pole_height
    ends = centre + plat @ rotation(theta).T
    return jnp.linalg.norm(ends - base, axis=1)


def lengths(theta: jax.Array, geometry: Geometry, muscle: Muscle) -> jax.Array:
    """Contractive lengths l_i(θ) = L0 − (L_i − L_fit), shape (3,), m."""
    return muscle.rest_length - (line_lengths(theta, geometry) - geometry.fitting_length)


def contraction(theta: jax.Array, geometry: Geometry, muscle: Muscle) -> jax.Array:
    """ε_i(θ) = l_i / L0, shape (3,)."""
    return lengths(theta, geometry, muscle) / muscle.rest_length


def jacobian(theta: jax.Array, geometry: Geometry, muscle: Muscle) -> jax.Array:
    """J(θ) = ∂l/∂θ, shape (3, 2), m/rad (forward-mode autodiff of :func:`lengths`)."""
    return jax.jacfwd(lengths)(theta, geometry, muscle)
