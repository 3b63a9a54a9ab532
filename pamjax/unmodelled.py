"""Effects of the real rig that the controller's model leaves out (docs/model.md §9).

Each is a group of rig parameters (:mod:`pamjax.params`: ``line``, ``valve_dynamics``,
``hysteresis``, ``stiction``, ``sensor_error``, ``supply_ripple``), zero-sized in
:func:`pamjax.nominal_rig` and sized from physical sources in :func:`pamjax.realistic_rig`. The truth
plant includes them when ``SimConfig.unmodelled`` is set (static: the nominal plant compiles
without their state and keeps its speed); :func:`config_for` sets it wherever a rig has one on.
With every effect at zero the extended plant equals the nominal one to rounding (a test).

Notation: T the control period, c = √(γ R T_gas) the speed of sound (γ = 1.4 for the wave,
whatever the chamber's polytropic exponents), l̇ the contraction velocity of a muscle.

* Line (§9.1): a tube of length L and bore d between each valve pair and its muscle.
  Transport delay δ = L / c shifts the valve schedule (:func:`line_delay`); its volume
  π d² L / 4 adds to the chamber; its friction is a resistance in series with the valve,
  combined by ISO 6358-3's rule 1/C³ = 1/C_v³ + 1/C_t³ with the tube's equivalent conductance
  C_t from its effective area S = (π d²/4)/√(f L/d) (:func:`line_conductance_factor`).
* Valve dynamics (§9.2): the opening follows the switching schedule through a first-order lag
  τ_v, integrated exactly over each integration step (:func:`spool_lag`); each of the six valves
  has its own conductance C (1 + s_i).
* Hysteresis (§9.3): a Dahl element per muscle, ż = (l̇ − |l̇| z)/δ, |z| ≤ 1, force
  F_h = η A(l) p⁺ z subtracted from the muscle force like friction. Rate-independent: z
  depends only on the contraction path. Over a cycle of amplitude a its loop has the closed-form
  area 2 F_H [2a − (1 + z*) δ (1 − e^(−2a/δ))], z* = tanh(a/δ) (:func:`dahl_loop_area`).
* Stiction (§9.4): the Coulomb level rises towards rest,
  F_c(l̇) = (f_c0 + f_c1 p⁺)(1 + r e^(−(l̇/v_st)²)), the Stribeck curve with f_s = (1 + r) f_c.
* Sensor error (§9.5): the posture sensors read (1 + s) θ + b before noise and quantization.
* Supply ripple (§9.6): p_s(t) = p_s (1 + a sin 2πft), held over each control period (f ≪ 1/T).
* Static-force map (§9.7): the truth muscle force is (1 + g_i)(A p + F_r) + e S(ε, p), where S is
  the model-form error of the Tondu–Lopez curve on a Festo datasheet (:data:`FORCE_MAP_SHAPE`),
  scaled to unit RMS, and e its size in N; g_i a per-muscle force error.
* Valve timing (§9.2): each of the six valves switches at its own t_on (1 + τ_i), t_off (1 + τ_i).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from .params import Rig, SensorError, active_effects, pytree_dataclass

GAMMA_AIR = 1.4  # ratio of specific heats of air: the speed of sound, not the chamber's polytropic λ
MAX_LINE_DELAY_S = 0.025  # longest line (6 m) at the coldest allowed gas (150 K): 24.5 ms


@pytree_dataclass
class ValveHistory:
    """State of the valves between periods (unmodelled plant only).

    spool (2, 3): lagged opening ∈ [0, 1] of the inlet (row 0) and exhaust (row 1) valves at the end
    of the last step; commands (H, 3): the last H commands, newest first (the line's delay reads
    them back).
    """

    spool: jax.Array
    commands: jax.Array


def history_length(control_period: float) -> int:
    """Commands kept for the line delay: enough for :data:`MAX_LINE_DELAY_S` plus the spill-over."""
    return int(math.ceil(MAX_LINE_DELAY_S / control_period)) + 2


def initial_history(control_period: float, dtype) -> ValveHistory:
    """Valves shut and no command yet."""
    return ValveHistory(jnp.zeros((2, 3), dtype), jnp.zeros((history_length(control_period), 3), dtype))


def speed_of_sound(rig: Rig):
    """c = √(γ R T) (m/s): 343.2 m/s in air at 20 °C."""
    return jnp.sqrt(GAMMA_AIR * rig.gas.gas_constant * rig.gas.temperature)


def line_delay(rig: Rig):
    """Transport delay δ = L / c of the line (s)."""
    return rig.line.length / speed_of_sound(rig)


def line_volume(rig: Rig):
    """Volume of one line, π d² L / 4 (m³): pressurised with the chamber."""
    return jnp.pi * rig.line.diameter**2 / 4.0 * rig.line.length


def line_conductance_factor(conductance, rig: Rig):
    """C_eff / C_v of a valve of conductance C_v (m³/(s·Pa)) in series with the line.

    The tube's equivalent sonic conductance comes from its effective area S = A/√(f L/d) (its
    friction loss; the entry loss is already in the valve's rating) as for a choked nozzle:
    C_t = S √(γ/(R T0)) (2/(γ+1))^((γ+1)/(2(γ−1))) / ρ0, about 2.0e-3 m³/(s·Pa) per m² of area
    (the catalogue rule S [mm²] ≈ 5 C [dl/(s·bar)]). ISO 6358-3 combines them as
    1/C³ = 1/C_v³ + 1/C_t³. With L = 0 the factor is exactly 1.
    """
    v, gas, line = rig.valve, rig.gas, rig.line
    choke = math.sqrt(GAMMA_AIR) * (2.0 / (GAMMA_AIR + 1.0)) ** ((GAMMA_AIR + 1.0) / (2.0 * (GAMMA_AIR - 1.0)))
    per_area = choke / jnp.sqrt(gas.gas_constant * v.t_ref) / v.rho0  # m³/(s·Pa) per m²
    area = jnp.pi * line.diameter**2 / 4.0
    ratio = conductance * jnp.sqrt(line.friction_factor * line.length / line.diameter) / (area * per_area)  # C_v / C_t
    return (1.0 + ratio**3) ** (-1.0 / 3.0)


def valve_conductances(rig: Rig):
    """Sonic conductances (3,) of the inlet and of the exhaust valves with spread and line (m³/(s·Pa))."""
    d = rig.valve_dynamics
    c_in = rig.valve.conductance * (1.0 + jnp.stack([d.spread_in_1, d.spread_in_2, d.spread_in_3]))
    c_out = rig.valve.conductance * (1.0 + jnp.stack([d.spread_out_1, d.spread_out_2, d.spread_out_3]))
    return c_in * line_conductance_factor(c_in, rig), c_out * line_conductance_factor(c_out, rig)


def spool_lag(spool, command, h, tau):
    """Exact first-order lag of the openings over one step of length h with the command held.

    s' = (command − s)/τ gives s(h) = command + (s₀ − command) e^(−h/τ); the flow of the step
    uses the opening's mean over the step, command + (s₀ − command) (τ/h)(1 − e^(−h/τ)), so the
    air passed is exact whatever h/τ (no stiffness). Returns (mean opening, opening at h).
    τ = 0 gives exactly (command, command); h = 0 gives (s₀, s₀).
    """
    lagged = tau > 0
    tau_s = jnp.where(lagged, tau, 1.0)  # double where: no inf/NaN in the unused branch's gradient
    moving = lagged & (h > 0)
    h_s = jnp.where(moving, h, 1.0)
    decay = jnp.where(lagged, jnp.exp(-h / tau_s), 0.0)
    mean_weight = jnp.where(moving, -tau_s / h_s * jnp.expm1(-h_s / tau_s), jnp.where(lagged, 1.0, 0.0))
    gap = spool - command
    return command + gap * mean_weight, command + gap * decay


def hysteresis_rate(z, l_dot, rig: Rig):
    """ż of the Dahl element (1/s), (3,): (l̇ − |l̇| z)/δ."""
    return (l_dot - jnp.abs(l_dot) * z) / rig.hysteresis.width


def hysteresis_force(area, p, z, rig: Rig):
    """F_h = η A(l) p⁺ z (N), (3,): opposes contraction velocity, like friction."""
    return rig.hysteresis.fraction * area * jnp.maximum(p, 0.0) * z


def dahl_loop_area(force, width, amplitude):
    """Area (J) of the steady loop of a Dahl element of saturation force F_H and width δ driven
    through a symmetric cycle of amplitude a: 2 F_H [2a − (1 + z*) δ (1 − e^(−2a/δ))], z* = tanh(a/δ).

    From the monotone solution z(s) = 1 − (1 + z*) e^(−s/δ) over each 2a stroke, z* its end value."""
    z_star = math.tanh(amplitude / width)
    return 2.0 * force * (2.0 * amplitude - (1.0 + z_star) * width * (1.0 - math.exp(-2.0 * amplitude / width)))


def stiction_factor(l_dot, rig: Rig):
    """Coulomb level multiplier 1 + r e^(−(l̇/v_st)²) of the Stribeck curve, (3,)."""
    s = rig.stiction
    return 1.0 + s.ratio * jnp.exp(-((l_dot / s.velocity) ** 2))


# Model-form error of the Tondu–Lopez + quadratic-F_r curve on a real Festo muscle: the
# residual of its least-squares fit to the shipped DMSP-20 datasheet points (0 ≤ ε ≤ 0.25,
# 0–600 kPa; 28 N RMS there), smoothed as a Chebyshev series of degree 4 in ε and 2 in p on
# x = 2ε/0.25 − 1, y = 2p/600 kPa − 1, and divided by its RMS over those points (unit RMS). The
# series keeps 27.7 of the 28.3 N RMS. tests/test_unmodelled.py regenerates it from the data.
FORCE_MAP_SHAPE = (
    (-0.221411, 0.577982, -0.215917),
    (0.408505, -0.703703, -0.187386),
    (-0.304391, -0.471995, 0.115852),
    (-0.777536, 0.105031, 0.106316),
    (0.527109, -0.299224, 0.051456),
)
FORCE_MAP_EPS_MAX = 0.25  # ε range of the surface; outside it (and outside 0–600 kPa) it is held at its edge
FORCE_MAP_P_MAX = 6e5


def _chebyshev(x, degree: int):
    """T_0(x) … T_degree(x), stacked on a new last axis."""
    out = [jnp.ones_like(x), x]
    for _ in range(degree - 1):
        out.append(2.0 * x * out[-1] - out[-2])
    return jnp.stack(out[: degree + 1], axis=-1)


def force_map_shape(eps, p):
    """S(ε, p): the unit-RMS model-form error surface (dimensionless; times ``force_map.rms`` in N)."""
    x = 2.0 * jnp.clip(eps, 0.0, FORCE_MAP_EPS_MAX) / FORCE_MAP_EPS_MAX - 1.0
    y = 2.0 * jnp.clip(p, 0.0, FORCE_MAP_P_MAX) / FORCE_MAP_P_MAX - 1.0
    c = jnp.asarray(FORCE_MAP_SHAPE, dtype=jnp.result_type(x, y))
    tx, ty = _chebyshev(x, c.shape[0] - 1), _chebyshev(y, c.shape[1] - 1)
    return jnp.einsum("...i,ij,...j->...", tx, c, ty)


def truth_static_force(static, l, p, rig: Rig):
    """The truth plant's static muscle force (N), (3,), from the model's ``static`` = A(l)p + F_r(l)."""
    f = rig.force_map
    gain = jnp.stack([f.gain_1, f.gain_2, f.gain_3])
    return (1.0 + gain) * static + f.rms * force_map_shape(l / rig.muscle.rest_length, p)


def valve_timing_factors(rig: Rig):
    """(inlet (3,), exhaust (3,)) factors 1 + τ_i on each valve's switching times t_on, t_off."""
    d = rig.valve_dynamics
    return (
        1.0 + jnp.stack([d.timing_in_1, d.timing_in_2, d.timing_in_3]),
        1.0 + jnp.stack([d.timing_out_1, d.timing_out_2, d.timing_out_3]),
    )


def supply_at(t, rig: Rig):
    """Supply pressure (Pa gauge) at time t (s) with the ripple."""
    r = rig.supply_ripple
    return rig.gas.supply * (1.0 + r.amplitude * jnp.sin(2.0 * jnp.pi * r.frequency * t))


def sensed_posture(theta, sensors: SensorError):
    """What calibrated-wrong posture sensors read before noise: (1 + s) θ + b (rad), (2,)."""
    scale = jnp.stack([sensors.scale_x, sensors.scale_y])
    bias = jnp.stack([sensors.bias_x, sensors.bias_y])
    return theta + scale * theta + bias


def config_for(rig: Rig, config):
    """``config`` with ``unmodelled`` set where ``rig`` (batched or not) has an effect on.

    The rig's static marker (``Rig.unmodelled``) decides, so a traced rig inside ``jit``/``vmap``
    gets the right plant; a concrete rig whose values were changed by hand (``dataclasses.replace``
    of a group) is also inspected.
    """
    if config.unmodelled:
        return config
    if getattr(rig, "unmodelled", False):
        return dataclasses.replace(config, unmodelled=True)
    leaves = jax.tree.leaves(rig)
    if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
        return config
    return dataclasses.replace(config, unmodelled=True) if active_effects(rig) else config
