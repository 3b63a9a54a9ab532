"""The pneumatic muscle: static force Eq. (2), inner volume V(l) and friction F_f of Eq. (1).

Notation (docs/model.md §3): contraction ε = l / L0, gauge pressure p (Pa), tensile force positive (N).

* Tondu–Lopez area  A(ε) = (π D0²/4) [a (1 − k ε)² − b + a3 ε³ + a4 ε⁴],  a = 3/tan²α0,  b = 1/sin²α0  (m²)
* elastic force     F_r(ε) = c1 ε + c2 ε² + c3 ε³ + c4 ε⁴                                (N)
* static force      F_m = A p + F_r, Eq. (2); outside 0 ≤ ε ≤ ε_max a stiff end stop is added
  (the plant must not silently extrapolate the fitted curve). a3, a4, c3, c4 are zero in the
  nominal rig (the paper's curve); ``pamjax fit rig --force-model tondu4`` frees them, so the
  model can follow a real muscle's curve and stay affine in p, as the controllers need.
* per-muscle gain   muscle i's static force is (1 + g_i) F_m (:func:`force_gains`; g_i = 0 nominal).
* volume (Chou–Hannaford) V(ε) = s (π D0² L0/4)(1 − ε)[1 − cos²α0 (1 − ε)²]/sin²α0 · (1 + κ ε²) + V_dead
  with the fitted scale s = ``volume_scale`` and curvature κ = ``volume_curvature``   (m³)
* friction          F_f = (f_c0 + f_c1 p) tanh(l̇ / v_s) + f_v l̇, opposing contraction velocity (N)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .params import Muscle


def area(l: jax.Array, muscle: Muscle) -> jax.Array:
    """Equivalent piston area A(l) (m²)."""
    eps = l / muscle.rest_length
    a = 3.0 / jnp.tan(muscle.alpha0) ** 2
    b = 1.0 / jnp.sin(muscle.alpha0) ** 2
    extension = eps**3 * (muscle.area_c3 + muscle.area_c4 * eps)
    return jnp.pi * muscle.diameter**2 / 4.0 * (a * (1.0 - muscle.k * eps) ** 2 - b + extension)


def elastic_force(l: jax.Array, muscle: Muscle) -> jax.Array:
    """Rubber elastic force F_r(l) (N)."""
    eps = l / muscle.rest_length
    return muscle.c1 * eps + muscle.c2 * eps**2 + eps**3 * (muscle.c3 + muscle.c4 * eps)


def force_gains(muscle: Muscle) -> jax.Array:
    """1 + g_i (3,): each muscle's static force relative to the shared curve."""
    return 1.0 + jnp.stack([muscle.force_gain_1, muscle.force_gain_2, muscle.force_gain_3])


def static_force(l: jax.Array, p: jax.Array, muscle: Muscle) -> jax.Array:
    """F_m(l, p) = A(l) p + F_r(l), Eq. (2) (N), without end stops."""
    return area(l, muscle) * p + elastic_force(l, muscle)


def end_stop_force(l: jax.Array, muscle: Muscle) -> jax.Array:
    """Force of the end stops (N): pulls back when stretched past ε = 0, pushes when past ε_max."""
    over = jnp.maximum(l - muscle.contraction_max * muscle.rest_length, 0.0)
    under = jnp.maximum(-l, 0.0)
    return muscle.stop_stiffness * (under - over)


def _volume_factors(l, muscle: Muscle):
    """(ε, s = 1 − ε, cos²α0, V0 / sin²α0, the curvature factor 1 + κ ε²) of V(l)."""
    eps = l / muscle.rest_length
    ca2 = jnp.cos(muscle.alpha0) ** 2
    v0 = jnp.pi * muscle.diameter**2 * muscle.rest_length / 4.0
    return eps, 1.0 - eps, ca2, v0 / (1.0 - ca2), 1.0 + muscle.volume_curvature * eps**2


def volume(l: jax.Array, muscle: Muscle) -> jax.Array:
    """Inner volume V(l) including the dead volume (m³):
    V = c_V V0 s (1 − cos²α0 s²) / sin²α0 · (1 + κ ε²) + V_dead, s = 1 − ε."""
    _, s, ca2, scale, curv = _volume_factors(l, muscle)
    return muscle.volume_scale * scale * s * (1.0 - ca2 * s**2) * curv + muscle.dead_volume


def volume_and_slope(l: jax.Array, muscle: Muscle) -> tuple[jax.Array, jax.Array]:
    """V(l) (m³) and ∂V/∂l (m²), elementwise.

    The slope in closed form, dV/dε = c_V V0/sin²α0 [−(1 − 3 cos²α0 s²)(1 + κ ε²) + 2κε s (1 −
    cos²α0 s²)], from the same factors as V: it is evaluated in every integration stage and in
    the controller's linearized terms, where a ``jvp`` of :func:`volume` traced twice the ops
    (the tests compare the two).
    """
    eps, s, ca2, scale, curv = _volume_factors(l, muscle)
    body = s * (1.0 - ca2 * s**2)
    vol = muscle.volume_scale * scale * body * curv + muscle.dead_volume
    d_eps = muscle.volume_scale * scale * (2.0 * muscle.volume_curvature * eps * body - (1.0 - 3.0 * ca2 * s**2) * curv)
    return vol, d_eps / muscle.rest_length


def friction(l_dot: jax.Array, p: jax.Array, muscle: Muscle, coulomb_scale=None) -> jax.Array:
    """Friction force F_f (N), same sign as the contraction velocity l̇ (it opposes it).

    ``coulomb_scale`` (3,) multiplies the Coulomb level (the Stribeck factor of
    :func:`pamjax.unmodelled.stiction_factor`; ``None`` for the nominal model).
    """
    coulomb = muscle.friction_coulomb + muscle.friction_coulomb_per_pa * jnp.maximum(p, 0.0)
    if coulomb_scale is not None:
        coulomb = coulomb * coulomb_scale
    return coulomb * jnp.tanh(l_dot / muscle.friction_vs) + muscle.friction_viscous * l_dot
