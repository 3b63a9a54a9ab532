"""Parameters of the rig: frozen dataclass pytrees, nominal values, overrides by dotted path.

Every leaf is a float (or an array) and therefore traced, differentiable and vmappable; the
structure of a simulation (valve mode, substeps, horizon) lives in :class:`pamjax.SimConfig`
instead. Each field carries metadata: its SI unit, an allowed range used to validate overrides,
and its origin (docs/model.md lists them all; ``pamjax params`` prints them):

* ``datasheet`` — Festo MAS-40-N600 / MHE2 datasheets,
* ``fit`` — least-squares fit to the manufacturer's 40 mm force curves (docs/model.md, "Muscle"),
* ``est`` — an engineering estimate, kept a parameter on purpose.

Pressures are *gauge* (relative to ``gas.p_atm``) unless a name says ``_abs``.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from .errors import InputError


def _f(default: float, unit: str, lo: float, hi: float, origin: str, doc: str):
    """A float field with unit, allowed closed range [lo, hi], origin and a one-line meaning."""
    return dataclasses.field(
        default=default,
        metadata=dict(unit=unit, lo=lo, hi=hi, origin=origin, doc=doc),
    )


def pytree_dataclass(cls):
    """Frozen dataclass registered as a pytree whose fields are all data (traced) leaves."""
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


@pytree_dataclass
class Geometry:
    """Attachment geometry (docs/model.md §1). R(θ) = Rx(θx)·Ry(θy), rotation about z constrained."""

    r_base: float = _f(0.12, "m", 1e-3, 2.0, "est", "radius of the base attachment circle")
    r_platform: float = _f(0.12, "m", 1e-3, 2.0, "est", "radius of the platform attachment circle")
    platform_offset: float = _f(0.0, "m", -1.0, 1.0, "est", "d: platform points at z = -d in the platform frame")
    pole_height: float = _f(0.70, "m", 0.05, 5.0, "est", "h: height of the spherical joint above the base")
    fitting_length: float = _f(0.148, "m", 0.0, 2.0, "est", "L_fit: fittings and ball joints in series with the muscle")
    posture_limit: float = _f(math.radians(15.0), "rad", 1e-3, 1.5, "est", "|θ| beyond which a run is flagged diverged")


@pytree_dataclass
class Body:
    """Moving platform with payload, about the spherical joint (docs/model.md §2)."""

    mass: float = _f(8.0, "kg", 1e-3, 1e3, "est", "platform + payload mass")
    com_x: float = _f(0.0, "m", -1.0, 1.0, "est", "centre of mass, platform frame x")
    com_y: float = _f(0.0, "m", -1.0, 1.0, "est", "centre of mass, platform frame y")
    com_z: float = _f(0.03, "m", -1.0, 1.0, "est", "centre of mass, platform frame z (above the joint)")
    inertia_xx: float = _f(0.08, "kg m^2", 1e-5, 1e3, "est", "inertia about the joint, body x")
    inertia_yy: float = _f(0.08, "kg m^2", 1e-5, 1e3, "est", "inertia about the joint, body y")
    inertia_zz: float = _f(0.12, "kg m^2", 1e-5, 1e3, "est", "inertia about the joint, body z")
    gravity: float = _f(9.81, "m/s^2", 0.0, 100.0, "est", "gravitational acceleration")


@pytree_dataclass
class Muscle:
    """Festo MAS-40-N600: Tondu–Lopez force, Chou–Hannaford volume, friction (docs/model.md §3)."""

    diameter: float = _f(0.040, "m", 1e-3, 0.5, "datasheet", "D0: nominal inner diameter")
    rest_length: float = _f(0.600, "m", 0.01, 10.0, "datasheet", "L0: nominal (rest) length")
    alpha0: float = _f(0.4386, "rad", 0.05, 1.2, "fit", "α0: braid angle at rest")
    k: float = _f(1.035, "1", 0.5, 2.0, "fit", "Tondu–Lopez contraction correction k")
    c1: float = _f(-5729.0, "N", -1e6, 1e6, "fit", "elastic force F_r = c1 ε + c2 ε², linear coefficient")
    c2: float = _f(16686.0, "N", -1e7, 1e7, "fit", "elastic force, quadratic coefficient")
    area_c3: float = _f(
        0.0, "1", -1e4, 1e4, "est", "a3: ε³ term inside the Tondu–Lopez area bracket (fit rig --force-model tondu4)"
    )
    area_c4: float = _f(0.0, "1", -1e5, 1e5, "est", "a4: ε⁴ term inside the area bracket (fit rig --force-model tondu4)")
    c3: float = _f(0.0, "N", -1e8, 1e8, "est", "elastic force, cubic coefficient (fit rig --force-model tondu4)")
    c4: float = _f(0.0, "N", -1e9, 1e9, "est", "elastic force, quartic coefficient (fit rig --force-model tondu4)")
    force_gain_1: float = _f(
        0.0, "1", -0.3, 0.3, "est", "g1: static force of muscle 1 is (1 + g1)(A p + F_r) (fit rig --per-muscle)"
    )
    force_gain_2: float = _f(0.0, "1", -0.3, 0.3, "est", "g2: the same for muscle 2")
    force_gain_3: float = _f(0.0, "1", -0.3, 0.3, "est", "g3: the same for muscle 3")
    volume_scale: float = _f(1.0, "1", 0.1, 10.0, "est", "scale of the Chou–Hannaford volume (fitted from logs)")
    volume_curvature: float = _f(0.0, "1", -100.0, 100.0, "est", "volume factor (1 + curvature·ε²) (fitted from logs)")
    dead_volume: float = _f(5e-5, "m^3", 0.0, 1e-2, "est", "tubing dead volume")
    friction_coulomb: float = _f(10.0, "N", 0.0, 1e4, "est", "f_c0: Coulomb friction at zero pressure")
    friction_coulomb_per_pa: float = _f(1e-4, "N/Pa", 0.0, 1.0, "est", "f_c1: pressure-dependent Coulomb friction")
    friction_vs: float = _f(5e-3, "m/s", 1e-6, 1.0, "est", "v_s: tanh velocity scale of the Coulomb term")
    friction_viscous: float = _f(300.0, "N s/m", 0.0, 1e6, "est", "f_v: viscous friction")
    contraction_max: float = _f(0.25, "1", 0.01, 0.5, "datasheet", "maximum contraction (stroke 25 %)")
    stop_stiffness: float = _f(2e6, "N/m", 0.0, 1e9, "est", "stiffness of the end stops outside 0 ≤ ε ≤ ε_max")


@pytree_dataclass
class Valve:
    """Festo MHE2-MS1H-3/2G-M7-K, 100 L/min, ISO 6358 (docs/model.md §4). One inlet + one exhaust per muscle."""

    conductance: float = _f(0.38e-8, "m^3/(s Pa)", 1e-12, 1e-5, "est", "C: sonic conductance (from the 100 L/min rating)")
    critical_ratio: float = _f(0.35, "1", 0.01, 0.95, "est", "b: critical pressure ratio")
    rho0: float = _f(1.185, "kg/m^3", 0.1, 10.0, "datasheet", "ρ0: reference (ANR) density")
    t_ref: float = _f(293.15, "K", 100.0, 600.0, "datasheet", "T0: reference temperature")
    laminar_ratio: float = _f(0.999, "1", 0.9, 0.99999, "est", "r above which ψ is linear (laminar), finite slope at r = 1")
    t_on: float = _f(1.0e-3, "s", 0.0, 0.1, "est", "opening delay after the command edge")
    t_off: float = _f(1.5e-3, "s", 0.0, 0.1, "est", "closing delay after the command ends")


@pytree_dataclass
class Gas:
    """Thermodynamics of the muscle chamber, Eq. (5) (docs/model.md §4)."""

    supply: float = _f(0.6e6, "Pa (gauge)", 1e4, 2e6, "est", "p_s: supply pressure")
    p_atm: float = _f(101325.0, "Pa", 5e4, 2e5, "datasheet", "p0: atmospheric pressure")
    temperature: float = _f(293.15, "K", 150.0, 500.0, "est", "T: air temperature (supply and chamber)")
    gas_constant: float = _f(287.05, "J/(kg K)", 100.0, 1000.0, "datasheet", "R: specific gas constant of air")
    lambda_a: float = _f(1.2, "1", 1.0, 1.67, "est", "λa: polytropic exponent of the volume term")
    lambda_b_charge: float = _f(1.4, "1", 1.0, 1.67, "est", "λb while charging")
    lambda_b_exhaust: float = _f(1.2, "1", 1.0, 1.67, "est", "λb while exhausting")


@pytree_dataclass
class Sensors:
    """Posture and pressure sensors and the measurement dither of Fig. 8 (docs/model.md §5)."""

    angle_quantum: float = _f(math.radians(0.005), "rad", 0.0, 0.1, "est", "angle sensor quantization step")
    angle_noise: float = _f(math.radians(0.003), "rad", 0.0, 0.1, "est", "angle sensor white-noise σ")
    pressure_quantum: float = _f(1000.0, "Pa", 0.0, 1e5, "est", "pressure sensor quantization (ARC only)")
    pressure_noise: float = _f(500.0, "Pa", 0.0, 1e5, "est", "pressure sensor noise σ (ARC only)")
    dither_amplitude: float = _f(0.0, "rad", -0.5, 0.5, "est", "dither added to both measured angles (0 = off)")
    dither_start: float = _f(12.0, "s", 0.0, 1e5, "est", "dither start time")
    dither_duration: float = _f(0.2, "s", 0.0, 1e5, "est", "dither length")


@pytree_dataclass
class Disturbance:
    """Constant task-space disturbance torque d_t of Eq. (1)."""

    torque_x: float = _f(0.0, "N m", -1e3, 1e3, "est", "d_t about x")
    torque_y: float = _f(0.0, "N m", -1e3, 1e3, "est", "d_t about y")


# ---- effects the controller's model leaves out (docs/model.md §9): all off in the nominal rig ----


@pytree_dataclass
class Line:
    """Pneumatic line from each valve pair to its muscle: transport delay, volume, resistance (§9.1)."""

    length: float = _f(0.0, "m", 0.0, 6.0, "est", "tube length valve → muscle (0 = valves at the muscle)")
    diameter: float = _f(4e-3, "m", 1e-3, 2e-2, "datasheet", "tube inner diameter (Festo PUN-6×1: 4 mm)")
    friction_factor: float = _f(0.03, "1", 0.005, 0.2, "est", "Darcy friction factor (Blasius, turbulent, Re ≈ 1e4)")


@pytree_dataclass
class ValveDynamics:
    """Spool travel as a first-order lag, and valve-to-valve spread of the conductance (§9.2)."""

    spool_lag: float = _f(0.0, "s", 0.0, 0.02, "est", "τ_v: first-order lag of the opening, on top of t_on / t_off")
    spread_in_1: float = _f(0.0, "1", -0.5, 0.5, "est", "relative conductance error of inlet valve 1")
    spread_in_2: float = _f(0.0, "1", -0.5, 0.5, "est", "relative conductance error of inlet valve 2")
    spread_in_3: float = _f(0.0, "1", -0.5, 0.5, "est", "relative conductance error of inlet valve 3")
    spread_out_1: float = _f(0.0, "1", -0.5, 0.5, "est", "relative conductance error of exhaust valve 1")
    spread_out_2: float = _f(0.0, "1", -0.5, 0.5, "est", "relative conductance error of exhaust valve 2")
    spread_out_3: float = _f(0.0, "1", -0.5, 0.5, "est", "relative conductance error of exhaust valve 3")
    timing_in_1: float = _f(0.0, "1", -0.5, 0.5, "est", "relative error of inlet valve 1's switching times t_on, t_off")
    timing_in_2: float = _f(0.0, "1", -0.5, 0.5, "est", "relative error of inlet valve 2's switching times")
    timing_in_3: float = _f(0.0, "1", -0.5, 0.5, "est", "relative error of inlet valve 3's switching times")
    timing_out_1: float = _f(0.0, "1", -0.5, 0.5, "est", "relative error of exhaust valve 1's switching times")
    timing_out_2: float = _f(0.0, "1", -0.5, 0.5, "est", "relative error of exhaust valve 2's switching times")
    timing_out_3: float = _f(0.0, "1", -0.5, 0.5, "est", "relative error of exhaust valve 3's switching times")


@pytree_dataclass
class Hysteresis:
    """Rate-independent braid hysteresis of the muscle force, a Dahl element (§9.3)."""

    fraction: float = _f(0.0, "1", 0.0, 0.2, "est", "η: hysteresis force at saturation, fraction of A(l)p")
    width: float = _f(1e-3, "m", 1e-5, 0.05, "est", "δ: contraction over which the hysteresis force reverses (1 − 1/e)")


@pytree_dataclass
class ForceMap:
    """The truth plant's static force, which is not the controller's Tondu–Lopez curve (§9.7):
    F = (1 + g_i)(A(l)p + F_r(l)) + e·S(ε, p), S a smooth unit-RMS surface from a Festo datasheet."""

    rms: float = _f(0.0, "N", 0.0, 500.0, "est", "e: RMS size of the model-form error surface S (0 = off)")
    gain_1: float = _f(0.0, "1", -0.2, 0.2, "est", "g_1: relative static-force error of muscle 1")
    gain_2: float = _f(0.0, "1", -0.2, 0.2, "est", "g_2: relative static-force error of muscle 2")
    gain_3: float = _f(0.0, "1", -0.2, 0.2, "est", "g_3: relative static-force error of muscle 3")


@pytree_dataclass
class Stiction:
    """Static friction above the Coulomb level, Stribeck form (§9.4)."""

    ratio: float = _f(0.0, "1", 0.0, 5.0, "est", "(f_s − f_c)/f_c: breakaway friction above the Coulomb level")
    velocity: float = _f(0.01, "m/s", 1e-5, 1.0, "est", "v_st: Stribeck velocity")


@pytree_dataclass
class SensorError:
    """Calibration errors of the posture sensors: measured = (1 + scale) θ + bias (§9.5)."""

    bias_x: float = _f(0.0, "rad", -0.05, 0.05, "est", "offset of the θx sensor")
    bias_y: float = _f(0.0, "rad", -0.05, 0.05, "est", "offset of the θy sensor")
    scale_x: float = _f(0.0, "1", -0.2, 0.2, "est", "relative gain error of the θx sensor")
    scale_y: float = _f(0.0, "1", -0.2, 0.2, "est", "relative gain error of the θy sensor")


@pytree_dataclass
class SupplyRipple:
    """Slow ripple of the supply pressure: p_s(t) = p_s (1 + a sin 2πft) (§9.6)."""

    amplitude: float = _f(0.0, "1", 0.0, 0.5, "est", "a: relative amplitude of the supply ripple")
    frequency: float = _f(0.5, "Hz", 0.01, 20.0, "est", "f: ripple frequency (slow: held over each control period)")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rig:
    """The whole rig. Build the nominal one with :func:`nominal_rig`, the one with the effects the
    controller's model leaves out with :func:`realistic_rig`.

    ``unmodelled`` is *structure*, not data (a static pytree field, like MJX's integer fields):
    whether the truth plant integrates the unmodelled effects of docs/model.md §9. It survives
    ``jit`` and ``vmap``, so a batch of realistic rigs integrates the realistic plant even where its
    values are traced. :func:`realistic_rig` and :func:`with_overrides` set it from the values
    (:func:`mark_effects`); :func:`set_path` keeps it.
    """

    geometry: Geometry = dataclasses.field(default_factory=Geometry)
    body: Body = dataclasses.field(default_factory=Body)
    muscle: Muscle = dataclasses.field(default_factory=Muscle)
    valve: Valve = dataclasses.field(default_factory=Valve)
    gas: Gas = dataclasses.field(default_factory=Gas)
    sensors: Sensors = dataclasses.field(default_factory=Sensors)
    disturbance: Disturbance = dataclasses.field(default_factory=Disturbance)
    line: Line = dataclasses.field(default_factory=Line)
    valve_dynamics: ValveDynamics = dataclasses.field(default_factory=ValveDynamics)
    hysteresis: Hysteresis = dataclasses.field(default_factory=Hysteresis)
    force_map: ForceMap = dataclasses.field(default_factory=ForceMap)
    stiction: Stiction = dataclasses.field(default_factory=Stiction)
    sensor_error: SensorError = dataclasses.field(default_factory=SensorError)
    supply_ripple: SupplyRipple = dataclasses.field(default_factory=SupplyRipple)
    unmodelled: bool = dataclasses.field(default=False, metadata=dict(static=True))


def nominal_rig() -> Rig:
    """The nominal rig of docs/model.md, every value with its origin.

    Geometry [est]: r_b = r_p = 0.12 m, d = 0, h = 0.70 m, L_fit = 0.148 m, so every muscle sits at
    ε = 8 % at θ = 0. Body [est]: 8 kg, centre of mass 0.03 m above the joint, I = diag(0.08, 0.08,
    0.12) kg·m². Muscle: D0 = 0.04 m, L0 = 0.6 m [datasheet]; α0 = 0.4386 rad, k = 1.035,
    c1 = −5729 N, c2 = 16686 N [fit]; V_dead = 5e-5 m³, friction f_c0 = 10 N, f_c1 = 1e-4 N/Pa,
    v_s = 5 mm/s, f_v = 300 N·s/m [est]. Valves: C = 0.38e-8 m³/(s·Pa), b = 0.35, t_on = 1 ms,
    t_off = 1.5 ms [est]; ρ0 = 1.185 kg/m³, T0 = 293.15 K [datasheet]. Gas: p_s = 0.6 MPa,
    T = 293.15 K, λa = 1.2, λb = 1.4 / 1.2 [est]. Sensors [est]: 0.005° quantum, 0.003° noise;
    pressure 1 kPa quantum, 0.5 kPa noise.
    """
    return Rig()


# The unmodelled effects: name -> (the parameter that switches it on, its value in realistic_rig()),
# every other parameter of the group at its realistic value too. Sizes and their sources are in
# docs/model.md §9; none was tuned to the paper's results. ``valve.t_on``/``valve.t_off`` are
# parameters of the controllers' model too: the realistic valves switch at the datasheet's times,
# the nominal model keeps its own (an effect dropped by without_effects() resets them).
EFFECTS: dict[str, dict[str, float]] = {
    "line": {"line.length": 1.5, "line.diameter": 4e-3},
    "valve_dynamics": {
        # Festo MHE2 datasheet: 1.9 ms on / 1.7 ms off, spool travel included (so no extra lag)
        "valve.t_on": 1.9e-3,
        "valve.t_off": 1.7e-3,
        "valve_dynamics.spool_lag": 0.0,
        "valve_dynamics.spread_in_1": 0.06,
        "valve_dynamics.spread_in_2": -0.04,
        "valve_dynamics.spread_in_3": 0.02,
        "valve_dynamics.spread_out_1": -0.05,
        "valve_dynamics.spread_out_2": 0.07,
        "valve_dynamics.spread_out_3": -0.03,
        # each valve within the datasheet's −30/+10 % (1.9× these, the default set's widest draw, too)
        "valve_dynamics.timing_in_1": -0.12,
        "valve_dynamics.timing_in_2": 0.04,
        "valve_dynamics.timing_in_3": -0.06,
        "valve_dynamics.timing_out_1": 0.02,
        "valve_dynamics.timing_out_2": -0.14,
        "valve_dynamics.timing_out_3": -0.08,
    },
    "hysteresis": {"hysteresis.fraction": 0.10, "hysteresis.width": 1e-3},
    "force_map": {"force_map.rms": 45.0, "force_map.gain_1": 0.025, "force_map.gain_2": -0.03, "force_map.gain_3": 0.01},
    "stiction": {"stiction.ratio": 0.5, "stiction.velocity": 0.01},
    "sensor_error": {
        "sensor_error.bias_x": math.radians(0.05),
        "sensor_error.bias_y": math.radians(-0.03),
        "sensor_error.scale_x": 0.005,
        "sensor_error.scale_y": -0.003,
    },
    "supply_ripple": {"supply_ripple.amplitude": 0.02, "supply_ripple.frequency": 0.5},
}

# where an effect is off: every one of these is zero (the plant is then exactly the nominal one)
_SWITCHES = {
    "line": ("line.length",),
    "valve_dynamics": tuple(p for p in EFFECTS["valve_dynamics"] if p.startswith("valve_dynamics.")),
    "hysteresis": ("hysteresis.fraction",),
    "force_map": tuple(EFFECTS["force_map"]),
    "stiction": ("stiction.ratio",),
    "sensor_error": tuple(EFFECTS["sensor_error"]),
    "supply_ripple": ("supply_ripple.amplitude",),
}


def realistic_rig(effects=None, base: Rig | None = None) -> Rig:
    """The nominal rig with the effects its controller's model leaves out switched on.

    ``effects``: names from :data:`EFFECTS` (default: all) — one name gives the rig with that
    effect alone, for attributing a difference to it. Sizes (docs/model.md §9): a 1.5 m line of
    4 mm bore (4.4 ms transport delay); valves switching at the datasheet's 1.9 / 1.7 ms, each
    valve's times within −14…+4 % of them and its conductance within ±7 %; a Dahl braid
    hysteresis of 10 % of A(l)p over 1 mm; a static force off the controller's Tondu–Lopez curve
    by 45 N RMS (a datasheet's model-form error) and by +2.5 / −3 / +1 % per muscle; breakaway
    friction 1.5 × Coulomb; sensor offsets of 0.05° / −0.03° and gain errors of 0.5 % / −0.3 %;
    a 2 % supply ripple at 0.5 Hz.
    """
    names = list(EFFECTS) if effects is None else list(effects)
    unknown = [n for n in names if n not in EFFECTS]
    if unknown:
        raise ParameterError(f"unknown effect(s) {', '.join(unknown)}; known: {', '.join(EFFECTS)}")
    rig = nominal_rig() if base is None else base
    for name in names:
        for path, value in EFFECTS[name].items():
            rig = _replace_path(rig, path.split("."), value)
    return mark_effects(rig)


def mark_effects(rig: Rig, on: bool | None = None) -> Rig:
    """``rig`` with its static ``unmodelled`` marker set: to ``on``, or (default) from its concrete
    values, True where any effect of :data:`EFFECTS` is on (a batched rig: in any member)."""
    return dataclasses.replace(rig, unmodelled=bool(active_effects(rig)) if on is None else bool(on))


def active_effects(rig: Rig) -> list[str]:
    """The unmodelled effects switched on in a concrete (possibly batched) rig, in :data:`EFFECTS` order."""
    return [name for name, paths in _SWITCHES.items() if any(np.any(np.asarray(get_path(rig, p)) != 0.0) for p in paths)]


def without_effects(rig: Rig, keep=()) -> Rig:
    """``rig`` with every unmodelled effect group except those in ``keep`` back at its default (off),
    and the model parameters such an effect sets (the valves' switching times) at their nominal values."""
    dropped = [name for name in EFFECTS if name not in keep]
    rig = dataclasses.replace(rig, **{name: type(getattr(rig, name))() for name in dropped})
    nominal = Rig()
    for name in dropped:
        for path in EFFECTS[name]:
            if path.split(".")[0] not in EFFECTS:
                rig = _replace_path(rig, path.split("."), get_path(nominal, path))
    return mark_effects(rig)


RIG_PRESETS = ("nominal", "realistic")


def preset_rig(name: str) -> Rig:
    """``"nominal"`` → :func:`nominal_rig`, ``"realistic"`` → :func:`realistic_rig` (``--rig``)."""
    if name == "nominal":
        return nominal_rig()
    if name == "realistic":
        return realistic_rig()
    raise ParameterError(f"--rig {name!r}: allowed: {', '.join(RIG_PRESETS)}")


# --------------------------------------------------------------------------------------------
# Introspection, validation and overrides by dotted path
# --------------------------------------------------------------------------------------------


class ParameterError(InputError):
    """A parameter path or value is invalid; the message names the field and the allowed range."""


def field_specs(obj: Any = None, prefix: str = "") -> dict[str, dataclasses.Field]:
    """All leaf fields of a parameter tree by dotted path, e.g. ``"muscle.alpha0"``."""
    obj = Rig() if obj is None else obj
    out: dict[str, dataclasses.Field] = {}
    for f in dataclasses.fields(obj):
        if f.metadata.get("static"):  # structure (Rig.unmodelled), not a parameter
            continue
        value = getattr(obj, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            out.update(field_specs(value, path + "."))
        else:
            out[path] = f
    return out


def get_path(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _replace_path(obj: Any, parts: list[str], value: Any) -> Any:
    if len(parts) == 1:
        return dataclasses.replace(obj, **{parts[0]: value})
    child = getattr(obj, parts[0])
    return dataclasses.replace(obj, **{parts[0]: _replace_path(child, parts[1:], value)})


def set_path(obj: Any, path: str, value: Any) -> Any:
    """``obj`` with the leaf at dotted ``path`` replaced, unvalidated: works on traced values
    (inside ``jit``/``vmap``); use :func:`with_overrides` for user input."""
    return _replace_path(obj, path.split("."), value)


def check_path(path: str, specs: Mapping[str, dataclasses.Field], what: str = "parameter") -> None:
    if path not in specs:
        close = difflib.get_close_matches(path, list(specs), n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; known {what}s: {', '.join(sorted(specs)[:8])}, ..."
        raise ParameterError(f"unknown {what} '{path}'{hint}")


def check_value(path: str, value: Any, spec: dataclasses.Field) -> float:
    if isinstance(value, (bool, np.bool_)):  # TOML `mass = true` would otherwise read as 1.0
        raise ParameterError(f"{path}: value {value!r} is a boolean, not a number")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{path}: value {value!r} is not a number") from None
    lo, hi = spec.metadata.get("lo", -math.inf), spec.metadata.get("hi", math.inf)
    if not math.isfinite(x) or not (lo <= x <= hi):
        unit = spec.metadata.get("unit", "")
        raise ParameterError(f"{path} = {x!r} is outside the allowed range [{lo:g}, {hi:g}] {unit}".rstrip())
    return x


def with_overrides(obj: Any, overrides: Mapping[str, Any]) -> Any:
    """Return ``obj`` with the dotted-path ``overrides`` applied, validated against each field's range."""
    specs = field_specs(obj)
    for path, value in overrides.items():
        check_path(path, specs)
        x = check_value(path, value, specs[path])
        obj = _replace_path(obj, path.split("."), x)
    validate(obj)
    return mark_effects(obj) if isinstance(obj, Rig) else obj


def validate(rig: Rig) -> None:
    """Cross-field checks that single-field ranges cannot express."""
    if not isinstance(rig, Rig):
        return
    v = rig.valve
    if not float(v.laminar_ratio) > float(v.critical_ratio):
        raise ParameterError(
            f"valve.laminar_ratio = {float(v.laminar_ratio)} must exceed valve.critical_ratio = {float(v.critical_ratio)}"
        )


def parse_assignment(text: str) -> tuple[str, str]:
    """Split ``"muscle.alpha0=0.45"`` into path and value text."""
    if "=" not in text:
        raise ParameterError(f"--set expects path=value, got {text!r}")
    path, value = text.split("=", 1)
    return path.strip(), value.strip()


def flatten_table(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flatten a nested TOML table into dotted paths."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_table(value, path + "."))
        else:
            out[path] = value
    return out


def to_table(obj: Any) -> dict[str, float]:
    """Dotted path -> float for every leaf (for reports, TOML and CSV headers)."""
    return {path: float(np.asarray(get_path(obj, path))) for path in field_specs(obj)}


def parameter_rows(obj: Any = None) -> list[dict]:
    """One row per leaf: path, nominal value, unit, allowed range, origin, meaning."""
    obj = Rig() if obj is None else obj
    rows = []
    for path, spec in field_specs(obj).items():
        md = spec.metadata
        rows.append(
            dict(
                path=path,
                value=float(np.asarray(get_path(obj, path))),
                unit=md.get("unit", ""),
                lo=md.get("lo", -math.inf),
                hi=md.get("hi", math.inf),
                origin=md.get("origin", ""),
                doc=md.get("doc", ""),
            )
        )
    return rows


def parameter_markdown(obj: Any = None) -> str:
    """The parameter table as Markdown (docs/model.md embeds it; ``pamjax params`` prints it)."""
    lines = ["| path | nominal | unit | allowed range | origin | meaning |", "|---|---|---|---|---|---|"]
    for r in parameter_rows(obj):
        lines.append(
            f"| `{r['path']}` | {r['value']:.6g} | {r['unit']} | [{r['lo']:g}, {r['hi']:g}] | {r['origin']} | {r['doc']} |"
        )
    return "\n".join(lines) + "\n"


def parameter_toml(obj: Any = None) -> str:
    """Every parameter as a TOML ``--config`` file to edit: one table per group, each value with
    its unit, range, origin and meaning as a comment (``pamjax params --format toml``)."""
    groups: dict = {}
    for r in parameter_rows(obj):
        group, name = r["path"].split(".", 1)
        groups.setdefault(group, []).append((name, r))
    out = []
    for group, rows in groups.items():
        out.append(f"[{group}]")
        for name, r in rows:
            out.append(f"{name} = {r['value']!r}  # {r['unit']}, [{r['lo']:g}, {r['hi']:g}], {r['origin']}: {r['doc']}")
        out.append("")
    return "\n".join(out) + "\n"


def read_text_file(path: str, flag: str, kind: str) -> str:
    """The text of a UTF-8 file named on the command line by ``flag`` (``--config``, ``--uncertainty``).

    A directory, a missing file, bytes that are not UTF-8 or an OS error raise :class:`ParameterError`
    naming the flag and the path; ``kind`` says what was expected ("a TOML file").
    """
    import os

    if os.path.isdir(path):
        raise ParameterError(f"{flag} {path}: is a directory, not {kind}")
    try:
        with open(path, encoding="utf-8-sig") as fh:  # a byte-order mark is not TOML
            return fh.read()
    except FileNotFoundError:
        raise ParameterError(f"{flag}: file not found: {path}") from None
    except UnicodeDecodeError as e:
        raise ParameterError(f"{flag} {path}: not a UTF-8 text file (byte {e.start}: {e.reason})") from None
    except OSError as e:
        raise ParameterError(f"{flag} {path}: cannot read ({e.strerror})") from None
