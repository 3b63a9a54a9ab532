"""POARC: the pressure-observer-based adaptive robust controller of Zhu, Tao and Cao (2007).

One SISO unit per muscle (i = 1, 2, 3), all three computed together because the model terms of
:mod:`.siso` depend on the whole posture θ. Notation follows the paper:

Pressure observer (Eqs. (12)–(21)). ω(x1, x2) = n_a⁻¹ [g_b x2²/2 + k x2] makes A_ζ = −k.
Four filters, Eq. (18), with inputs (Eq. (14))
    ζη01 = g_a u,  ζη02 = −k ω + g_c x2 − (∂ω/∂x1) x2 − (∂ω/∂x2) f_b,  ζη1 = −∂ω/∂x2,  ζη2 = 1,
discretised exactly (zero-order hold of the inputs, rate −k): ζ⁺ = e^{−kT} ζ + (1 − e^{−kT})/k · η.
Estimate, Eq. (19)–(20): x̂3 = ζθ01 + ζθ02 + ζθ1 d̂x0 + ζθ2 d̂p0 + ω.

Backstepping ARC (Eqs. (22)–(31)). z1 = x1 − x1d, z2 = ż1 + k_c z1, φ2 = [n_a ζθ1 + 1, n_a ζθ2],
    v_d = v_da + v_ds,  v_da = −ζθ02 − ω + n_a⁻¹[−f_b + ẍ1d − k_c ė − φ2ᵀ β̂2]        (24b)
    v_ds = −n_a⁻¹ (k2 + h2²/(4 ε2)) z2                                                  (25), (26)
    z3 = ζθ01 − v_d,  u = g_a⁻¹ [k ζθ01 + v̇_dc − n_a z2 + d̂v0 − (k3 + h3²/(4 ε3)) z3]  (29)–(31)
The robust terms are Yao's −h² z/(4ε): with h2 ≥ |φ2ᵀ β̃2| + n_a |ζ̃| (h2 = Σ_j |φ2,j| (β_max − β_min)_j
+ n_a ζ̃_max) condition (26) holds since −h²z²/(4ε) + h|z| ≤ ε; likewise (31) with
h3 = (β3,max − β3,min) + d̃v,max. They are linear in z, hence smooth: no chattering, and the
smooth path for gradients needs nothing extra.

**Erratum, Eq. (29):** u_da contains −n_a z2 (not −n_a z3): only −n_a z2 cancels the cross term
n_a z2 z3 of V̇2, Eq. (27), and yields Eq. (32) (docs/controllers.md).

v̇_dc, the calculable part of v̇_d (Eq. (28)), is the derivative of v_d along (θ̂̇, θ̂̈, ζ̇θ02,
ζ̇θ1, ζ̇θ2, β̂̇2, ∂/∂t = 1): the filtered posture derivatives stand in for (x̂2, x̂̇2) through the
kinematics (ẋ1 = J θ̂̇, ẋ2 = J θ̂̈ + J̇ θ̂̇). It is computed in two linearizations: the SISO terms
in (θ, θ̇), whose tangent map also gives ∂ω/∂x1·x2, and v_d in (terms, ζθ02, ζθ1, ζθ2, β̂2, t).
The differential filter runs on θ rather than on each x1, which keeps x̂2 = J θ̂̇ kinematically
consistent across the three muscles.

Adaptation (Eq. (10)): β̂2 = [d̂x0, d̂p0] with σ2 = φ2 z2, β̂3 = d̂v0 with σ3 = −z3, through the
discrete projection of :func:`.common.project`. d̂x0 starts at the nominal MIMO coupling
Σ_{j≠i}(H_a)_ij A_j p_ref (a legitimate prior, docs/controllers.md). ``antiwindup=True`` (the
``poarc-aw`` controller, not in the paper) holds β̂3's update while it would drive a saturated
valve command further past its stop (:func:`windup_hold`).

Redundancy: the three lengths have only two degrees of freedom, so the common mode of the
pressures is set by no tracking error and can drift. Measured on the nominal rig: 300 → 337 kPa
(max 357 kPa) over 60 s of the paper's sinusoid — not toward saturation, so no co-contraction
regulation is part of this controller. One was tried and removed: regulating the mean of x̂3
cannot work without pressure sensors, because that common mode is unobservable from the posture
(the estimate's common mode is open-loop model integration); it drove the true mean pressure to
6 kPa. ``experiments/common_mode_drift.py`` measures the drift.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ..params import Rig, pytree_dataclass
from ..reference import muscle_reference
from .common import FilterState, Measurement, filter_init, filter_update, gain, per_unit, project, saturate
from .siso import coupling_prior, flow_gain, siso_terms


@pytree_dataclass
class POARCGains:
    """Gains of the POARC (all SI; the paper gives no values, these are ours on the nominal rig).

    k: observer rate (1/s), A_ζ = −k. kc: z2 = ż1 + kc z1 (1/s). k2, k3: feedback gains (1/s).
    gamma2 (2,): adaptation rates of [d̂x0, d̂p0]. gamma3: of d̂v0. eps2, eps3: robust-term
    bounds ε2, ε3. bandwidth: differential filter ω_f (rad/s). beta2_min, beta2_max (2,):
    bounds of [d_x0 (m/s²), d_p0 (Pa/s)]. beta3_min, beta3_max: bounds of d_v0 (Pa/s).
    zeta_err_max: bound of the pressure-estimate error |ζ̃| (Pa) in h2. dv_max: bound of d̃v (Pa/s)
    in h3. p_ref: reference pressure (Pa) for χ and the priors.
    """

    k: jax.Array = gain("1/s", 1e-3, 1e5, "observer rate: A_ζ = −k")
    kc: jax.Array = gain("1/s", 1e-3, 1e5, "z2 = ż1 + kc z1")
    k2: jax.Array = gain("1/s", 0.0, 1e6, "feedback gain of z2")
    k3: jax.Array = gain("1/s", 0.0, 1e6, "feedback gain of z3")
    gamma2: jax.Array = gain("-", 0.0, 1e12, "adaptation rates of [d̂x0, d̂p0] (2,); Γ2[0] barely moves the cost (φ2[0] → 0)")
    gamma3: jax.Array = gain("-", 0.0, 1e12, "adaptation rate of d̂v0")
    eps2: jax.Array = gain("-", 1e-12, 1e30, "robust-term bound ε2 of Eq. (26)")
    eps3: jax.Array = gain("-", 1e-12, 1e30, "robust-term bound ε3 of Eq. (31)")
    bandwidth: jax.Array = gain("rad/s", 1.0, 1e5, "differential filter ω_f")
    beta2_min: jax.Array = gain("m/s², Pa/s", -1e12, 1e12, "lower bounds of [d_x0, d_p0] (2,)")
    beta2_max: jax.Array = gain("m/s², Pa/s", -1e12, 1e12, "upper bounds of [d_x0, d_p0] (2,)")
    beta3_min: jax.Array = gain("Pa/s", -1e15, 1e15, "lower bound of d_v0")
    beta3_max: jax.Array = gain("Pa/s", -1e15, 1e15, "upper bound of d_v0")
    zeta_err_max: jax.Array = gain("Pa", 0.0, 1e9, "bound of the pressure-estimate error |ζ̃| in h2")
    dv_max: jax.Array = gain("Pa/s", 0.0, 1e15, "bound of d̃v in h3")
    p_ref: jax.Array = gain("Pa", 1e3, 2e6, "reference pressure for χ and the priors")


def default_poarc_gains() -> POARCGains:
    """Defaults chosen on the nominal rig (see README, "Choosing the POARC gains")."""
    f = lambda x: jnp.asarray(x, dtype=jnp.result_type(float))
    return POARCGains(
        k=f(80.0),
        kc=f(60.0),
        k2=f(60.0),
        k3=f(80.0),
        gamma2=f([20.0, 2e6]),
        gamma3=f(500.0),
        eps2=f(1e3),
        eps3=f(1e12),
        bandwidth=f(150.0),
        beta2_min=f([-3000.0, -2e6]),
        beta2_max=f([3000.0, 2e6]),
        beta3_min=f(-5e6),
        beta3_max=f(5e6),
        zeta_err_max=f(5e4),
        dv_max=f(1e6),
        p_ref=f(3e5),
    )


@pytree_dataclass
class POARCDiagnostics:
    """What the POARC reports each period, per muscle (3,): p_hat (Pa) the pressure estimate of
    Eq. (13); d_hat_x (m/s²), d_hat_p (Pa/s), d_hat_v (Pa/s) the adapted lumped disturbances
    β̂2, β̂3 of Eqs. (22)–(31); z2 (m/s), z3 (Pa) the backstepping errors; v_d (Pa) the virtual
    control and vdot_dc (Pa/s) its computable rate."""

    p_hat: jax.Array
    d_hat_x: jax.Array
    d_hat_p: jax.Array
    d_hat_v: jax.Array
    z2: jax.Array
    z3: jax.Array
    v_d: jax.Array
    vdot_dc: jax.Array


@pytree_dataclass
class POARCState:
    """filt: θ filter; zeta01, zeta02, zeta1, zeta2 (3,) (Pa, Pa, Pa·s²/m, s); eta01, eta02, eta1
    (3,): the filter inputs held over the coming period; beta2 (3, 2); beta3 (3,)."""

    filt: FilterState
    zeta01: jax.Array
    zeta02: jax.Array
    zeta1: jax.Array
    zeta2: jax.Array
    eta01: jax.Array
    eta02: jax.Array
    eta1: jax.Array
    beta2: jax.Array
    beta3: jax.Array


def observer_omega(terms, k):
    """ω(x1, x2), Eq. (21), and ∂ω/∂x2."""
    omega = (terms.g_b * terms.x2**2 / 2 + k * terms.x2) / terms.n_a
    return omega, (terms.g_b * terms.x2 + k) / terms.n_a


def observer_inputs(terms, k, domega_dx1_x2):
    """Filter inputs (ζη02, ζη1) of Eq. (14) with A_ζ = −k; ``domega_dx1_x2`` = (∂ω/∂x1) x2."""
    omega, domega_dx2 = observer_omega(terms, k)
    eta02 = -k * omega + terms.g_c * terms.x2 - domega_dx1_x2 - domega_dx2 * terms.f_b
    return eta02, -domega_dx2


def propagate_filters(zetas, etas, k, dt):
    """Exact ZOH step of the linear filters ζ̇ = −k ζ + η, Eq. (18), for matching tuples."""
    a = jnp.exp(-k * dt)
    b = (1.0 - a) / k
    return tuple(a * z + b * e for z, e in zip(zetas, etas))


def pressure_estimate(zeta01, zeta02, zeta1, zeta2, beta2, omega):
    """x̂3 = ζθ01 + ζθ02 + ζθ1 d̂x0 + ζθ2 d̂p0 + ω, Eqs. (19)–(20)."""
    return zeta01 + zeta02 + zeta1 * beta2[..., 0] + zeta2 * beta2[..., 1] + omega


def h2_bound(phi2, n_a, gains):
    """h2 ≥ |φ2ᵀ β̃2| + n_a |ζ̃| for every β̂2, β2 in the box and |ζ̃| ≤ ζ̃_max, (3,)."""
    width = jnp.broadcast_to(gains.beta2_max - gains.beta2_min, jnp.shape(phi2))  # shared or per muscle
    return jnp.sum(jnp.abs(phi2) * width, -1) + n_a * gains.zeta_err_max


def h3_bound(gains):
    """h3 ≥ |β̃3| + |d̃v| for β̂3, β3 in the box and |d̃v| ≤ dv_max."""
    return (gains.beta3_max - gains.beta3_min) + gains.dv_max


def robust_gain(h, eps):
    """Gain of Yao's robust term −h² z/(4ε): it satisfies z(−h²z/(4ε) + δ) ≤ ε for all |δ| ≤ h."""
    return h**2 / (4.0 * eps)


def windup_hold(u_free, push, smooth: bool, width: float = 0.02):
    """The fraction (0 or 1; a sigmoid over ``width`` in the smooth form) of β̂3's update that
    conditional integration holds back: all of it while the unsaturated command ``u_free`` is
    past a stop (|u| ≥ 1) and the update's effect on the command, ``push`` = β̂3̇/g_a (β̂3 enters
    Eq. (29) as β̂3/g_a), would drive it further past; none otherwise.

    Why: while a valve is end to end, z3 measures the valve's limit, not the estimate's error;
    integrating it winds β̂3 up, and the wound-up estimate throws the valve to its other stop, a
    limit cycle the paper's law falls into on a few rigs in a thousand at tuned gains
    (docs/controllers.md, "Conditional integration of β̂3"). The smooth form's
    corner matches :func:`.common.saturate`'s, and at push = 0 the update is zero on both sides,
    so the held rate is continuous there too.
    """
    if smooth:
        return jnp.where(push > 0, jax.nn.sigmoid((u_free - 1.0) / width), jax.nn.sigmoid((-1.0 - u_free) / width))
    return (((u_free >= 1.0) & (push > 0)) | ((u_free <= -1.0) & (push < 0))).astype(u_free.dtype)


@dataclasses.dataclass(frozen=True)
class POARC:
    """The paper's controller, Eqs. (12)–(31) with the Eq. (29) erratum."""

    period: float = 5e-3
    smooth: bool = False
    name: str = "poarc"
    # β̂3's update held while it would drive a saturated command further (:func:`windup_hold`);
    # False is the paper's law, Eq. (10)
    antiwindup: bool = False

    # -- pieces ------------------------------------------------------------------------------

    def _terms_and_rates(self, model, chi, theta, theta_dot, *directions):
        """SISO terms at (θ, θ̇) and their derivatives along each direction (δθ, δθ̇): one
        linearization of :func:`.siso.siso_terms`, its tangent map applied to every direction.

        The step needs the terms' rate along two directions (x2 held for ∂ω/∂x1·x2, and (θ̂̇, θ̂̈)
        for v̇_dc). Tracing the terms once plain, once in a jvp and once in a linearization, as
        a direct transcription does, triples the kinematics and rigid-body ops in the program,
        and those dominate what XLA compiles for a closed loop and for its gradient
        (BENCHMARKS.md, "A smaller program"). The tangent map is applied once per direction:
        ``vmap``-ed over the two it compiled no smaller and read slower at 64 and 1024 rigs.
        """
        terms, tangent = jax.linearize(lambda th, thd: siso_terms(model, th, thd, chi), theta, theta_dot)
        return terms, [tangent(*d) for d in directions]

    @staticmethod
    def _domega_dx1_x2(gains, terms, d_terms):
        """(∂ω/∂x1) x2 from the terms' rate ``d_terms`` along (θ̇, 0): ω's rate with x2 held."""
        held = dataclasses.replace(d_terms, x2=jnp.zeros_like(d_terms.x2))
        return jax.jvp(lambda tm: observer_omega(tm, gains.k)[0], (terms,), (held,))[1]

    def _virtual_from_terms(self, gains, model, reference, terms, zeta02, zeta1, zeta2, beta2, t):
        """v_d of Eq. (24) for the three units from their SISO terms, with (z2, φ2, ω, terms) as aux."""
        omega, _ = observer_omega(terms, gains.k)
        l_d, l_d_dot, l_d_ddot = muscle_reference(reference, t, model)
        z1 = terms.x1 - l_d
        e_dot = terms.x2 - l_d_dot
        z2 = e_dot + gains.kc * z1
        phi2 = jnp.stack([terms.n_a * zeta1 + 1.0, terms.n_a * zeta2], axis=-1)
        v_da = -zeta02 - omega + (-terms.f_b + l_d_ddot - gains.kc * e_dot - jnp.sum(phi2 * beta2, -1)) / terms.n_a
        h2 = h2_bound(phi2, terms.n_a, gains)
        v_ds = -(gains.k2 + robust_gain(h2, gains.eps2)) * z2 / terms.n_a
        return v_da + v_ds, (z2, phi2, omega, terms)

    def _virtual(self, gains, model, chi, reference, theta, theta_dot, zeta02, zeta1, zeta2, beta2, t):
        """v_d of Eq. (24) at the posture (θ, θ̇), with (z2, φ2, ω, terms) as aux."""
        terms = siso_terms(model, theta, theta_dot, chi)
        return self._virtual_from_terms(gains, model, reference, terms, zeta02, zeta1, zeta2, beta2, t)

    def _virtual_linearized(self, gains, model, reference, terms, others):
        """(v_d, its linearization in (terms, ζθ02, ζθ1, ζθ2, β̂2, t), aux), others = (ζθ02, ζθ1,
        ζθ2, β̂2, t): one evaluation of v_d serves the adaptation (which needs z2 and φ2 before
        the tangent β̂̇2 is known) and the rate v̇_dc."""
        vd = lambda tm, *rest: self._virtual_from_terms(gains, model, reference, tm, *rest)
        return jax.linearize(vd, terms, *others, has_aux=True)

    def virtual_and_rate(self, gains, model, chi, reference, primals, tangents):
        """(v_d, v̇_dc, aux): v̇_dc is the derivative of v_d along the calculable directions, Eq. (28).

        primals = (θ, θ̇, ζθ02, ζθ1, ζθ2, β̂2, t); tangents = (θ̂̇, θ̂̈, ζ̇θ02, ζ̇θ1, ζ̇θ2, β̂̇2, 1).
        """
        terms, (d_terms,) = self._terms_and_rates(model, chi, primals[0], primals[1], tangents[:2])
        v_d, rate, aux = self._virtual_linearized(gains, model, reference, terms, primals[2:])
        return v_d, rate(d_terms, *tangents[2:]), aux

    # -- interface ---------------------------------------------------------------------------

    def init(self, gains: POARCGains, model: Rig, measurement: Measurement) -> POARCState:
        """Filters start at their steady state for x2 = 0 and with x̂3 = p_ref; d̂x0 at the coupling prior."""
        theta = measurement.theta
        chi = flow_gain(model, gains.p_ref)
        terms = siso_terms(model, theta, jnp.zeros_like(theta), chi)
        omega, domega_dx2 = observer_omega(terms, gains.k)
        p_ref = jnp.full(3, gains.p_ref)
        beta2 = jnp.stack([coupling_prior(terms, p_ref), jnp.zeros(3)], axis=-1)
        beta2 = jnp.clip(beta2, per_unit(gains.beta2_min), per_unit(gains.beta2_max))
        zeta1 = -domega_dx2 / gains.k
        zeta2 = jnp.ones(3) / gains.k
        zeta02 = p_ref - omega - zeta1 * beta2[:, 0] - zeta2 * beta2[:, 1]
        eta02, eta1 = observer_inputs(terms, gains.k, jnp.zeros(3))  # at rest x2 = 0, so (∂ω/∂x1) x2 = 0
        zero = jnp.zeros(3)
        return POARCState(filter_init(theta), zero, zeta02, zeta1, zeta2, zero, eta02, eta1, beta2, zero)

    def step(self, gains: POARCGains, model: Rig, state: POARCState, measurement: Measurement, reference):
        dt = self.period
        chi = flow_gain(model, gains.p_ref)
        filt, _, theta_dot, theta_ddot = filter_update(state.filt, measurement.theta, gains.bandwidth, dt)
        theta = measurement.theta

        # observer filters, Eq. (18), over the period that just ended
        zeta01, zeta02, zeta1, zeta2 = propagate_filters(
            (state.zeta01, state.zeta02, state.zeta1, state.zeta2),
            (state.eta01, state.eta02, state.eta1, jnp.ones(3)),
            gains.k,
            dt,
        )
        # the terms and their rates along (θ̂̇, 0) (x2 held, for ∂ω/∂x1·x2) and (θ̂̇, θ̂̈) (for v̇_dc)
        zero = jnp.zeros_like(theta_dot)
        terms, (d_held, d_terms) = self._terms_and_rates(model, chi, theta, theta_dot, (theta_dot, zero), (theta_dot, theta_ddot))
        eta02, eta1 = observer_inputs(terms, gains.k, self._domega_dx1_x2(gains, terms, d_held))
        dzeta02 = -gains.k * zeta02 + eta02
        dzeta1 = -gains.k * zeta1 + eta1
        dzeta2 = -gains.k * zeta2 + 1.0

        # x̂3 at this sample, Eq. (20)
        omega, _ = observer_omega(terms, gains.k)
        p_hat = pressure_estimate(zeta01, zeta02, zeta1, zeta2, state.beta2, omega)

        t = measurement.t
        # parameter adaptation: σ2 = φ2 z2 (needs z2 and φ2 first), projected Euler step
        v_d, rate, (z2, phi2, _, _) = self._virtual_linearized(
            gains, model, reference, terms, (zeta02, zeta1, zeta2, state.beta2, t)
        )
        rate2 = per_unit(gains.gamma2) * phi2 * z2[:, None]
        beta2 = project(state.beta2, rate2, per_unit(gains.beta2_min), per_unit(gains.beta2_max), dt, self.smooth)
        dbeta2 = (beta2 - state.beta2) / dt
        vdot_dc = rate(d_terms, dzeta02, dzeta1, dzeta2, dbeta2, jnp.ones_like(t))

        z3 = zeta01 - v_d
        h3 = h3_bound(gains)
        u_da = (gains.k * zeta01 + vdot_dc - terms.n_a * z2 + state.beta3) / terms.g_a
        u_ds = -(gains.k3 + robust_gain(h3, gains.eps3)) * z3 / terms.g_a
        u_free = u_da + u_ds
        u = saturate(u_free, self.smooth)
        rate3 = -gains.gamma3 * z3
        if self.antiwindup:
            rate3 = rate3 * (1.0 - windup_hold(u_free, rate3 / terms.g_a, self.smooth))
        beta3 = project(state.beta3, rate3, gains.beta3_min, gains.beta3_max, dt, self.smooth)

        new = POARCState(filt, zeta01, zeta02, zeta1, zeta2, terms.g_a * u, eta02, eta1, beta2, beta3)
        diag = POARCDiagnostics(p_hat, state.beta2[:, 0], state.beta2[:, 1], state.beta3, z2, z3, v_d, vdot_dc)
        return u, new, diag
