"""ARC with pressure sensors (Zhu et al. 2006, the paper's comparison) and SMC without (Tao et al. 2005).

ARC — the same backstepping as the POARC with the *measured* pressure x3 in place of the observer:
    z2 = ż1 + k_c z1,  α = n_a⁻¹ [−f_b − d̂x0 + ẍ1d − k_c ė − (k2 + h2²/(4ε2)) z2]   (virtual x3)
    z3 = x3 − α,  u = g_a⁻¹ [−g_b x2 x3 − g_c x2 − d̂p0 + α̇_c − n_a z2 − (k3 + h3²/(4ε3)) z3]
with h2 = Δd_x0 and h3 = Δd_p0 (the widths of the projection boxes), α̇_c = jvp of α along
(θ̂̇, θ̂̈, d̂̇x0, ∂/∂t), and d̂x0, d̂p0 adapted by σ = z2, z3 through the discrete projection.
Its gains are :class:`ARCGains`.

SMC — a sliding surface on each length error, s = ė + λ z1, and u = −K sat(s/Φ) (boundary layer
Φ), no model and no pressure information; this is what chatters in the paper's Fig. 7.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .. import kinematics
from ..params import Rig, pytree_dataclass
from ..reference import muscle_reference
from ..small import matvec
from .common import FilterState, Measurement, filter_init, filter_update, gain, per_unit, project, saturate
from .poarc import robust_gain
from .siso import coupling_prior, flow_gain, siso_terms


@pytree_dataclass
class ARCGains:
    """kc, k2, k3 (1/s); gamma (2,): adaptation rates of [d̂x0, d̂p0]; eps2, eps3: robust bounds;
    bandwidth: differential filter (rad/s); beta_min, beta_max (2,): bounds of [d_x0 (m/s²),
    d_p0 (Pa/s)]; p_ref: reference pressure (Pa) for χ and the d̂x0 prior."""

    kc: jax.Array = gain("1/s", 1e-3, 1e5, "z2 = ż1 + kc z1")
    k2: jax.Array = gain("1/s", 0.0, 1e6, "feedback gain of z2")
    k3: jax.Array = gain("1/s", 0.0, 1e6, "feedback gain of z3")
    gamma: jax.Array = gain("-", 0.0, 1e12, "adaptation rates of [d̂x0, d̂p0] (2,)")
    eps2: jax.Array = gain("-", 1e-12, 1e30, "robust-term bound ε2")
    eps3: jax.Array = gain("-", 1e-12, 1e30, "robust-term bound ε3")
    bandwidth: jax.Array = gain("rad/s", 1.0, 1e5, "differential filter ω_f")
    beta_min: jax.Array = gain("m/s², Pa/s", -1e12, 1e12, "lower bounds of [d_x0, d_p0] (2,)")
    beta_max: jax.Array = gain("m/s², Pa/s", -1e12, 1e12, "upper bounds of [d_x0, d_p0] (2,)")
    p_ref: jax.Array = gain("Pa", 1e3, 2e6, "reference pressure for χ and the priors")


def default_arc_gains() -> ARCGains:
    """The POARC's feedback gains, so the comparison isolates the pressure observer."""
    f = lambda x: jnp.asarray(x, dtype=jnp.result_type(float))
    return ARCGains(
        kc=f(60.0),
        k2=f(60.0),
        k3=f(80.0),
        gamma=f([20.0, 500.0]),
        eps2=f(1e3),
        eps3=f(1e12),
        bandwidth=f(150.0),
        beta_min=f([-3000.0, -2e6]),
        beta_max=f([3000.0, 2e6]),
        p_ref=f(3e5),
    )


@pytree_dataclass
class ARCDiagnostics:
    """Per muscle (3,): d_hat_x (m/s²), d_hat_p (Pa/s) the adapted disturbances; z2 (m/s), z3 (Pa)
    the backstepping errors."""

    d_hat_x: jax.Array
    d_hat_p: jax.Array
    z2: jax.Array
    z3: jax.Array


@pytree_dataclass
class SMCDiagnostics:
    """s (3,) m/s: the sliding variable of each muscle."""

    s: jax.Array


@pytree_dataclass
class ARCState:
    filt: FilterState
    beta: jax.Array  # (3, 2): [d̂x0 (m/s²), d̂p0 (Pa/s)]


@dataclasses.dataclass(frozen=True)
class ARC:
    """Adaptive robust controller using the pressure sensors (Measurement.pressure)."""

    period: float = 5e-3
    smooth: bool = False
    name: str = "arc"

    def _alpha(self, gains, model, chi, reference, theta, theta_dot, beta, t):
        terms = siso_terms(model, theta, theta_dot, chi)
        l_d, l_d_dot, l_d_ddot = muscle_reference(reference, t, model)
        z1 = terms.x1 - l_d
        e_dot = terms.x2 - l_d_dot
        z2 = e_dot + gains.kc * z1
        h2 = (per_unit(gains.beta_max) - per_unit(gains.beta_min))[:, 0]  # (3,): each muscle its own
        alpha = (
            -terms.f_b - beta[:, 0] + l_d_ddot - gains.kc * e_dot - (gains.k2 + robust_gain(h2, gains.eps2)) * z2
        ) / terms.n_a
        return alpha, (z2, terms)

    def init(self, gains: ARCGains, model: Rig, measurement: Measurement) -> ARCState:
        theta = measurement.theta
        terms = siso_terms(model, theta, jnp.zeros_like(theta), flow_gain(model, gains.p_ref))
        prior = coupling_prior(terms, jnp.full(3, gains.p_ref))
        beta = jnp.clip(jnp.stack([prior, jnp.zeros(3)], -1), per_unit(gains.beta_min), per_unit(gains.beta_max))
        return ARCState(filter_init(theta), beta)

    def step(self, gains: ARCGains, model: Rig, state: ARCState, measurement: Measurement, reference):
        dt = self.period
        chi = flow_gain(model, gains.p_ref)
        filt, _, theta_dot, theta_ddot = filter_update(state.filt, measurement.theta, gains.bandwidth, dt)
        theta, t, p = measurement.theta, measurement.t, measurement.pressure
        alpha_fn = lambda th, thd, b, tt: self._alpha(gains, model, chi, reference, th, thd, b, tt)
        alpha0, (z2, terms) = alpha_fn(theta, theta_dot, state.beta, t)
        z3 = p - alpha0
        sigma = jnp.stack([z2, z3], -1)
        beta = project(
            state.beta, per_unit(gains.gamma) * sigma, per_unit(gains.beta_min), per_unit(gains.beta_max), dt, self.smooth
        )
        dbeta = (beta - state.beta) / dt
        alpha, alpha_dot, _ = jax.jvp(
            alpha_fn, (theta, theta_dot, state.beta, t), (theta_dot, theta_ddot, dbeta, jnp.ones_like(t)), has_aux=True
        )
        h3 = (per_unit(gains.beta_max) - per_unit(gains.beta_min))[:, 1]
        u = (
            -terms.g_b * terms.x2 * p
            - terms.g_c * terms.x2
            - state.beta[:, 1]
            + alpha_dot
            - terms.n_a * z2
            - (gains.k3 + robust_gain(h3, gains.eps3)) * z3
        ) / terms.g_a
        u = saturate(u, self.smooth)
        return u, ARCState(filt, beta), ARCDiagnostics(state.beta[:, 0], state.beta[:, 1], z2, z3)


@pytree_dataclass
class SMCGains:
    """lam: surface slope λ (1/s); K: switching gain (duty); phi: boundary layer Φ (m/s);
    bandwidth: differential filter (rad/s)."""

    lam: jax.Array = gain("1/s", 1e-3, 1e5, "sliding surface s = ė + λ z1")
    K: jax.Array = gain("duty", 0.0, 1.0, "switching gain: u = −K sat(s/Φ)")
    phi: jax.Array = gain("m/s", 1e-9, 1.0, "boundary layer Φ")
    bandwidth: jax.Array = gain("rad/s", 1.0, 1e5, "differential filter ω_f")


def default_smc_gains() -> SMCGains:
    """A boundary layer thin enough to track well, so it switches as in the paper's Fig. 7."""
    f = lambda x: jnp.asarray(x, dtype=jnp.result_type(float))
    return SMCGains(lam=f(30.0), K=f(1.0), phi=f(2e-3), bandwidth=f(150.0))


@pytree_dataclass
class SMCState:
    filt: FilterState


@dataclasses.dataclass(frozen=True)
class SMC:
    period: float = 5e-3
    smooth: bool = False
    name: str = "smc"

    def init(self, gains: SMCGains, model: Rig, measurement: Measurement) -> SMCState:
        return SMCState(filter_init(measurement.theta))

    def step(self, gains: SMCGains, model: Rig, state: SMCState, measurement: Measurement, reference):
        filt, _, theta_dot, _ = filter_update(state.filt, measurement.theta, gains.bandwidth, self.period)
        g, m = model.geometry, model.muscle
        l = kinematics.lengths(measurement.theta, g, m)
        l_dot = matvec(kinematics.jacobian(measurement.theta, g, m), theta_dot)
        l_d, l_d_dot, _ = muscle_reference(reference, measurement.t, model)
        s = (l_dot - l_d_dot) + gains.lam * (l - l_d)
        u = -gains.K * saturate(s / gains.phi, self.smooth)
        return u, SMCState(filt), SMCDiagnostics(s)
