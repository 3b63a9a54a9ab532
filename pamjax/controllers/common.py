"""Pieces shared by the controllers: the measurement, the differential filter, saturation, projection.

Interface (optax-shaped, adaptive estimates live in the returned state, never on ``self``)::

    state = controller.init(gains, model, measurement)
    u, state, diagnostics = controller.step(gains, model, state, measurement, reference)

``model`` is the controller's own (nominal) copy of the rig, never the true plant. A controller is
a frozen, hashable dataclass holding only static options (``period``, ``smooth``, variants), so it
can be a static argument of ``jit``; ``gains`` is a pytree of arrays, traced and vmappable.
``init`` also takes the first measurement so filters start at the measured posture instead of
ringing from zero (a deviation from the optax signature worth its one argument).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp

from ..params import pytree_dataclass
from ..small import matmul


def gain(unit: str, lo: float, hi: float, doc: str):
    """A gain field with unit, allowed closed range [lo, hi] (every element) and meaning.

    ``--set gains.NAME=...`` is checked against it, and ``pamjax params --gains CONTROLLER``
    lists it, as for the rig parameters."""
    return dataclasses.field(metadata=dict(unit=unit, lo=lo, hi=hi, doc=doc))


@pytree_dataclass
class Measurement:
    """What a controller sees at a sample: t (s), theta (2,) rad, pressure (3,) Pa gauge.

    ``pressure`` comes from the pressure sensors; only controllers documented to use pressure
    sensors (ARC, the PID's common-mode term) may read it.
    """

    t: jax.Array
    theta: jax.Array
    pressure: jax.Array


@runtime_checkable
class Controller(Protocol):
    """What :func:`pamjax.simulate` needs of a controller (POARC, ARC, SMC, PID, OpenLoop, yours).

    A frozen, hashable dataclass of static options; ``period`` (s) and ``smooth`` are set by the
    simulation from its config. ``init``/``step`` are pure: every estimate is in the state.
    ``step`` returns the command u (3,) ∈ [−1, 1], the new state, and the controller's own
    diagnostics pytree (a dataclass; its fields become ``Trace.diagnostics``, each (T, ...)).
    """

    period: float
    smooth: bool

    def init(self, gains: Any, model: Any, measurement: Measurement) -> Any: ...

    def step(
        self, gains: Any, model: Any, state: Any, measurement: Measurement, reference: Any
    ) -> tuple[jax.Array, Any, Any]: ...


@pytree_dataclass
class NoDiagnostics:
    """A controller that reports nothing (OpenLoop)."""


def pressure_estimate(diagnostics):
    """The pressure estimate p̂ (…, 3) Pa of an observer-based controller's diagnostics, else None."""
    return getattr(diagnostics, "p_hat", None)


@pytree_dataclass
class FilterState:
    """Second-order differential filter of θ: y ≈ θ (2,) rad, y_dot ≈ θ̇ (2,) rad/s."""

    y: jax.Array
    y_dot: jax.Array


def filter_init(theta) -> FilterState:
    return FilterState(theta, jnp.zeros_like(theta))


def filter_matrices(bandwidth, period):
    """Exact ZOH discretisation of ÿ = ω²(θ − y) − 2ζω ẏ with ζ = 1/√2: (A_d (2, 2), b_d (2,)).

    In closed form rather than by ``expm`` (which lowers to a LAPACK solve that XLA cannot fuse,
    once per control step): with e = y − θ held, ë + 2σ ė + ω² e = 0, σ = ω_d = ω/√2, so
    e(T) = e^{−σT}[(c + σ s/ω_d) e0 + (s/ω_d) ė0] and ė(T) = e^{−σT}[−(ω² s/ω_d) e0 + (c − σ s/ω_d) ė0]
    (c, s = cos, sin of ω_d T); then b_d = (1 − A_d[0, 0], −A_d[1, 0]). The tests check it
    against ``jax.scipy.linalg.expm`` of the augmented 3×3 system.
    """
    w = bandwidth
    sigma = w / jnp.sqrt(2.0)
    decay = jnp.exp(-sigma * period)
    c, s = jnp.cos(sigma * period), jnp.sin(sigma * period)
    a00 = decay * (c + s)
    a01 = decay * s / sigma
    a10 = -decay * w**2 * s / sigma
    a11 = decay * (c - s)
    return jnp.stack([jnp.stack([a00, a01]), jnp.stack([a10, a11])]), jnp.stack([1.0 - a00, -a10])


def filter_update(state: FilterState, theta, bandwidth, period):
    """Advance the filter by one sample; return (new state, θ̂, θ̂̇, θ̂̈) with θ̂̈ from the filter ODE.

    The outputs belong to the *current* sample: the state is first corrected towards the new
    measurement, so the derivative estimate lags by the filter's group delay only.
    """
    ad, bd = filter_matrices(bandwidth, period)
    zeta = 1.0 / jnp.sqrt(2.0)
    stacked = jnp.stack([state.y, state.y_dot])  # (2, 2): rows y, y_dot; columns axes
    new = matmul(ad, stacked) + bd[:, None] * theta[None, :]
    y, y_dot = new[0], new[1]
    y_ddot = bandwidth**2 * (theta - y) - 2.0 * zeta * bandwidth * y_dot
    return FilterState(y, y_dot), y, y_dot, y_ddot


def saturate(u, smooth: bool, width: float = 0.02):
    """Clip to [−1, 1]; the smooth form rounds the corners over ``width``."""
    if not smooth:
        return jnp.clip(u, -1.0, 1.0)
    sp = lambda x: width * jax.nn.softplus(x / width)
    return -1.0 + sp(u + 1.0) - sp(u - 1.0)


def per_unit(g) -> jax.Array:
    """A gain of a two-vector estimate ([d̂x0, d̂p0]) as (3, 2), one row per muscle: the shared
    (2,) form repeated, the per-muscle (3, 2) form as it is (an explicit broadcast, so the
    arithmetic never relies on rank promotion)."""
    return jnp.broadcast_to(g, (3, 2))


def project(beta, rate, beta_min, beta_max, dt, smooth: bool, width_frac: float = 1e-3):
    """Discrete discontinuous projection, Eqs. (9)–(10): Euler step of β̂̇ = Γσ, then clip to the box.

    The clipped Euler step is the discrete counterpart of Eq. (9): the update is zeroed exactly
    when it would push an estimate through a bound. The smooth form replaces the clip by a
    softplus-rounded clip whose corner width is ``width_frac`` of the box, so gradients exist.
    """
    new = beta + dt * rate
    if not smooth:
        return jnp.clip(new, beta_min, beta_max)
    w = width_frac * (beta_max - beta_min)
    sp = lambda x: w * jax.nn.softplus(x / w)
    # far outside the box the rounded clip is flat; clipping first keeps huge steps from
    # cancelling catastrophically in the difference of the two softplus terms
    new = jnp.clip(new, beta_min - 50 * w, beta_max + 50 * w)
    return beta_min + sp(new - beta_min) - sp(new - beta_max)
