"""Kinematics of the 2-DOF platform: muscle contractive lengths l(θ) and the Jacobian J(θ).

Notation (docs/model.md §1, paper Eq. (1)): θ = [θx, θy] (rad), R(θ) = Rx(θx)·Ry(θy); base points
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
    zero = jnp.zeros_like(cx)
    # Rx(θx) Ry(θy) multiplied out (see pamjax.small for why not ``@``)
    return jnp.stack(
        [
            jnp.stack([cy, zero, sy]),
            jnp.stack([sx * sy, cx, -sx * cy]),
            jnp.stack([-cx * sy, sx, cx * cy]),
        ]
    )


def attachment_points(geometry: Geometry) -> tuple[jax.Array, jax.Array]:
    """Base points b_i (world) and platform points a_i (platform frame), each (3, 3) rows i."""
    c, s = jnp.cos(ANGLES), jnp.sin(ANGLES)
    z = jnp.zeros(3)
    base = geometry.r_base * jnp.stack([c, s, z], axis=1)
    plat = jnp.stack([geometry.r_platform * c, geometry.r_platform * s, z - geometry.platform_offset], axis=1)
    return base, plat


def line_lengths(theta: jax.Array, geometry: Geometry) -> jax.Array:
    """Muscle line lengths L_i(θ), shape (3,), m.

    Written per component (R a_i expanded, no matrix products): under ``vmap`` every quantity is
    then a plain elementwise array over the batch, which XLA fuses into one vectorised loop
    (see :mod:`pamjax.small`). ``rotation`` is the same R, kept for readers and tests.
    """
    base, plat = attachment_points(geometry)
    ax, ay, az = plat[:, 0], plat[:, 1], plat[:, 2]
    cx, sx = jnp.cos(theta[0]), jnp.sin(theta[0])
    cy, sy = jnp.cos(theta[1]), jnp.sin(theta[1])
    vx = cy * ax + sy * az - base[:, 0]
    vy = sx * sy * ax + cx * ay - sx * cy * az - base[:, 1]
    vz = -cx * sy * ax + sx * ay + cx * cy * az + geometry.pole_height
    return jnp.sqrt(vx * vx + vy * vy + vz * vz)


def lengths(theta: jax.Array, geometry: Geometry, muscle: Muscle) -> jax.Array:
    """Contractive lengths l_i(θ) = L0 − (L_i − L_fit), shape (3,), m."""
    return muscle.rest_length - (line_lengths(theta, geometry) - geometry.fitting_length)


def contraction(theta: jax.Array, geometry: Geometry, muscle: Muscle) -> jax.Array:
    """ε_i(θ) = l_i / L0, shape (3,)."""
    return lengths(theta, geometry, muscle) / muscle.rest_length


def jacobian(theta: jax.Array, geometry: Geometry, muscle: Muscle) -> jax.Array:
    """J(θ) = ∂l/∂θ, shape (3, 2), m/rad (forward-mode autodiff of :func:`lengths`, one jvp per axis)."""
    # two explicit jvps rather than jacfwd: jacfwd vmaps over the basis, which adds an axis that
    # defeats the elementwise fusion of line_lengths (measured 20x slower under a batch vmap)
    f = lambda th: lengths(th, geometry, muscle)
    one, zero = jnp.ones_like(theta[0]), jnp.zeros_like(theta[0])
    dx = jax.jvp(f, (theta,), (jnp.stack([one, zero]),))[1]
    dy = jax.jvp(f, (theta,), (jnp.stack([zero, one]),))[1]
    return jnp.stack([dx, dy], axis=-1)
