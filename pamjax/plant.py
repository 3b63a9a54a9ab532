"""The full MIMO plant: state derivative and one control period of integration.

State x = (θ (2,) rad, θ̇ (2,) rad/s, p (3,) Pa gauge). The derivative is assembled from named
stages, as MJX does: kinematics (l, J, l̇ = Jθ̇) → muscle forces (Eq. (2) + end stops − friction)
→ rigid body (Eq. (1): M θ̈ + C θ̇ + G + d_t = Jᵀ F) → chamber volumes and pressures (Eq. (5)).

One control period is a zero-order hold of the command u. In ``pwm`` mode it is integrated by RK4
on a uniform grid merged with the valve switching instants (t_on, and each muscle's closing time),
so each step lies in one valve state; the step lengths depend on u, so the result is still
differentiable in u (:func:`pamjax.valve_schedule.segments`). In ``average`` mode the uniform grid alone is used and
every valve is open by its effective duty (the paper's "average flow rate" simplification).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp

from . import dynamics, kinematics, pneumatics, unmodelled
from . import muscle as muscle_model
from .integrators import lawson_rk4_step, rk4_step
from .params import Rig, pytree_dataclass
from .small import matvec, solve2, vecmat
from .valve_schedule import delayed_segments, segments


@pytree_dataclass
class PlantState:
    """Plant state. theta (2,) rad, theta_dot (2,) rad/s, p (3,) Pa gauge.

    The plant with the unmodelled effects (``SimConfig.unmodelled``, docs/model.md §9) also carries
    z (3,), the (dimensionless) hysteresis state of each muscle, and valves, the spool openings and the
    command history (:class:`pamjax.unmodelled.ValveHistory`); both are ``None`` otherwise, and
    which of the two plants :func:`step_period` integrates follows from that structure.
    """

    theta: jax.Array
    theta_dot: jax.Array
    p: jax.Array
    z: jax.Array | None = None
    valves: unmodelled.ValveHistory | None = None


CONTROL_PERIOD_S = (1e-3, 10e-3)  # the controller periods the simulator accepts (s)


def control_period_problem(period: float, source: str) -> str | None:
    """Why a log sampled every ``period`` s cannot be replayed one sample per control period
    (None: it can); ``source`` names the log in the message."""
    lo, hi = CONTROL_PERIOD_S
    if not lo - 1e-12 <= period <= hi + 1e-12:  # NaN (fewer than two samples) fails too
        return f"{source}: time step {period:g} s is not a control period in [{lo:g}, {hi:g}] s (one sample per period)"
    return None


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static structure of a simulation (hashable; changing it recompiles).

    control_period: s, 1–10 ms; the PWM period equals it.
    substeps: steps of the uniform grid per period; ``pwm`` adds the 4 switching instants, so a
      period takes substeps + 4 steps, none longer than control_period / substeps. The default
      8 (0.625 ms) keeps the nominal rig at every pressure up to the supply in the range where
      the step is plain, fourth-order RK4, and matched a 4×-refined step on every rig of a
      16-rig sweep of the default set (5 and 6 did not: docs/model.md §8); stiffer rigs stay
      stable (``integrator``).
    integrator: ``"lawson"`` (default): RK4 with the friction's stiffness beyond RK4's stability
      interval taken out as an exact integrating factor (:func:`pamjax.integrators.lawson_rk4_step`), stable at
      any step; ``"rk4"``: classical RK4, unstable once h|λ| > 2.79 (kept for comparison).
    valve_mode: ``"pwm"`` (exact switching) or ``"average"`` (duty-scaled flow).
    smooth: use the smooth forms of the non-smooth parts (valve minimum pulse, saturations), and
      the sensors' quantizers as their equivalent additive uniform noise (:mod:`pamjax.sensors`).
    measurement_delay: control periods between sampling θ and the controller seeing it.
    chunk: control periods per checkpointed chunk of the scan (reverse-mode memory).
    remat: what reverse mode stores across periods: ``"periods"`` (each chunk of ``chunk`` periods
      checkpointed: one state per chunk plus one chunk's tape, about 0.4 MB per rig at the
      default chunk, so memory is nearly flat in the horizon), ``"none"`` (the whole tape, about 0.8 MB
      per rig and second on the tuner's path; :meth:`tape_bytes_per_period`), ``"auto"``
      (default): ``"none"`` up to :data:`REMAT_AUTO_MAX_PERIODS` periods, and beyond while the
      whole tape of the rollouts differentiated together stays under
      :data:`REMAT_AUTO_MAX_TAPE_BYTES` where their number is known (:meth:`remat_for`;
      :func:`pamjax.batched_rollout` and the tuner count their batch), ``"periods"`` otherwise.
      Within a period every evaluation of ẋ and the controller's step are checkpoints whatever
      this says (``_derivative_checkpointed``). Values are the same.
    gradient_window: control periods per truncated-gradient window (0: none). Values are
      unchanged; derivatives (reverse and forward mode) are cut at every window start, so a
      gradient sees only how a gain acts within a window, from the state the window starts in
      (truncated backpropagation through time, for horizons whose full gradient explodes).
    window_cut: what a window start cuts: ``"all"`` (default: the whole carry, the plant's state,
      the controller's and the angle buffer) or ``"plant"`` (the plant's state and the angle
      buffer only). With ``"plant"`` the controller's state (the POARC's observer and adaptive
      estimates, a PID's integral) keeps its derivative across window starts, so a gain's effect
      on those integrators over the whole rollout stays in the gradient, while the plant's own
      sensitivity, the part that grows where the loop is chaotic, still restarts at every
      window. Measured at tuned points of the POARC (10 s, 2.5 s windows, 64 rigs): the plant cut's
      gradient at cosine 0.9998-1.0000 with the whole rollout's, the full cut's at 0.66-0.88,
      its k component 3-11× too small (docs/results.md, "What a window cuts"). Needs
      the windows one after another (not ``parallel_windows``).
    parallel_windows: with ``gradient_window``, run the windows side by side instead of one after
      another: a pass that carries no derivative finds the state at every window start, then the
      windows run as one batch under ``vmap`` (:func:`pamjax.simulate._rollout`). The same values
      and derivatives (each window's derivative starts at its own start anyway; tested in reverse
      mode, forward mode measured equal to 3e-13); what changes is
      the shape of the work. Why: at the tuner's small batch much of the reverse pass's time is
      per kernel, not per rig, so a batch four windows wide costs less than four windows in a
      row (the tuner's reverse step 10-20 % less at its defaults, with the derivative-free pass,
      about one more cost evaluation, included: BENCHMARKS.md, "Windows side by side"). Only
      for a rollout that is differentiated: a value alone runs that pass for nothing.
    unmodelled: integrate the truth plant with the effects the controller's model leaves out
      (line, valve dynamics, hysteresis, stiction, sensor error, supply ripple: docs/model.md §9).
      Off, the plant compiles without their state and arithmetic; :func:`pamjax.simulate` and the
      sweeps and tuners switch it on by themselves when their rig has one of them on.
    """

    control_period: float = 5e-3
    substeps: int = 8
    valve_mode: Literal["pwm", "average"] = "pwm"
    smooth: bool = False
    measurement_delay: int = 1
    chunk: int = 100
    gradient_window: int = 0
    parallel_windows: bool = False
    window_cut: Literal["all", "plant"] = "all"
    integrator: Literal["lawson", "rk4"] = "lawson"
    unmodelled: bool = False
    remat: Literal["auto", "periods", "none"] = "auto"

    def __post_init__(self):
        if self.remat not in ("auto", "periods", "none"):
            raise ValueError(f"remat = {self.remat!r}; allowed: 'auto', 'periods', 'none'")
        if self.integrator not in ("lawson", "rk4"):
            raise ValueError(f"integrator = {self.integrator!r}; allowed: 'lawson', 'rk4'")
        if not CONTROL_PERIOD_S[0] <= self.control_period <= CONTROL_PERIOD_S[1]:
            raise ValueError(f"control_period = {self.control_period} s is outside the allowed range [0.001, 0.01] s")
        if self.valve_mode not in ("pwm", "average"):
            raise ValueError(f"valve_mode = {self.valve_mode!r}; allowed: 'pwm', 'average'")
        if not 1 <= self.substeps <= 1000:
            raise ValueError(f"substeps = {self.substeps} is outside the allowed range [1, 1000]")
        if not 0 <= self.measurement_delay <= 100:
            raise ValueError(f"measurement_delay = {self.measurement_delay} is outside the allowed range [0, 100]")
        if not 1 <= self.chunk <= 100000:
            raise ValueError(f"chunk = {self.chunk} is outside the allowed range [1, 100000]")
        if self.window_cut not in ("all", "plant"):
            raise ValueError(f"window_cut = {self.window_cut!r}; allowed: 'all', 'plant'")
        if self.parallel_windows and self.window_cut != "all":
            raise ValueError(
                "parallel_windows needs window_cut = 'all': with 'plant' a window's derivative starts in the one before"
            )
        if not 0 <= self.gradient_window <= 10**7:
            raise ValueError(f"gradient_window = {self.gradient_window} is outside the allowed range [0, 10000000]")

    def remat_for(self, periods: int, rollouts: int | None = None) -> str:
        """``remat`` resolved for ``rollouts`` rollouts of ``periods`` control periods differentiated
        together: "none" or "periods". Without ``rollouts`` (a rollout that may run under a
        caller's ``vmap`` of any size) only the horizon decides."""
        if self.remat != "auto":
            return self.remat
        if periods <= REMAT_AUTO_MAX_PERIODS:
            return "none"
        if rollouts is not None and rollouts * periods * self.tape_bytes_per_period() <= REMAT_AUTO_MAX_TAPE_BYTES:
            return "none"
        return "periods"

    def tape_bytes_per_period(self) -> int:
        """A bound on reverse mode's whole tape (``remat = "none"``) per rollout and control
        period, bytes: :data:`TAPE_BYTES_PER_PERIOD_BASE` plus :data:`TAPE_BYTES_PER_INTEGRATION_STEP`
        for each integration step (``substeps``, and 4 more in ``pwm`` mode), and
        :data:`TAPE_BYTES_UNMODELLED_PER_STEP` more a step for the unmodelled plant."""
        steps = self.substeps + (4 if self.valve_mode == "pwm" else 0)
        per_step = TAPE_BYTES_PER_INTEGRATION_STEP + (TAPE_BYTES_UNMODELLED_PER_STEP if self.unmodelled else 0)
        return TAPE_BYTES_PER_PERIOD_BASE + per_step * steps


# reverse mode without checkpointed chunks up to this many control periods (10 s at 5 ms, the
# gradient tuner's default horizon). The boundary is a memory bound, not a speed optimum: with the
# derivative's and the controller's own checkpoints the whole tape is about 4 KB per rig and
# period (0.75 MB per rig-second), and it is the faster mode at every horizon measured: the
# tuner's reverse pass at 8 rigs × 10 s ran 1.44–2.20 s against 1.75–1.80 s by chunks, at 8 × 20 s
# 2.86–2.91 s against 3.58–3.60 s (fastest of 6, two processes each; 60 / 120 MB of XLA
# temporaries against 4 / 5 MB; BENCHMARKS.md, "... the whole tape against chunks, re-measured")
REMAT_AUTO_MAX_PERIODS = 2000
# beyond it, "none" still while the whole tape of the rollouts differentiated together stays
# under this (bytes, by :meth:`SimConfig.tape_bytes_per_period`): measured up to 478 MB (the
# tuner's 32 rigs × 20 s) the whole tape ran 13–25 % faster than by chunks
REMAT_AUTO_MAX_TAPE_BYTES = 512 * 2**20
# :meth:`SimConfig.tape_bytes_per_period`, bounds on XLA's temporary buffers of the closed loop's
# reverse pass (POARC, the derivative's and the controller's checkpoints, float64), measured per
# rig and period (4 rigs × 400 periods; the tests hold the bounds against the plant alone): 3.8 KB with 4
# integration steps a period (the tuner's path: `average` valves, 4 substeps), 13.7 KB with 12
# (`pwm`, 8 substeps: the exact path, the bench's gradient), 4.7 KB for the realistic plant on the
# tuner's path (its hysteresis, spool and line states)
TAPE_BYTES_PER_PERIOD_BASE = 1024
TAPE_BYTES_PER_INTEGRATION_STEP = 1280
TAPE_BYTES_UNMODELLED_PER_STEP = 384


# ---- stages ---------------------------------------------------------------------------------


def muscle_forces(rig: Rig, l, l_dot, p, friction_on: bool = True, z=None):
    """Net tensile force of each muscle on the platform (N), (3,).

    With the hysteresis state ``z`` (the unmodelled plant) the truth static force (its map off
    the Tondu–Lopez curve), the Stribeck rise of the Coulomb level and the braid's hysteresis
    force are included (docs/model.md §9.3, 9.4, 9.7).
    """
    m = rig.muscle
    static = muscle_model.force_gains(m) * muscle_model.static_force(l, p, m)
    if z is not None:
        static = unmodelled.truth_static_force(static, l, p, rig)
    force = static + muscle_model.end_stop_force(l, m)
    if z is not None:
        force = force - unmodelled.hysteresis_force(muscle_model.area(l, m), p, z, rig)
    if friction_on:
        scale = None if z is None else unmodelled.stiction_factor(l_dot, rig)
        force = force - muscle_model.friction(l_dot, p, m, scale)
    return force


def _derivative(rig: Rig, x: PlantState, open_in, open_out, friction_on: bool, with_damping: bool):
    g, m = rig.geometry, rig.muscle
    extended = x.z is not None  # the unmodelled plant (static: the state's structure)
    # θ, θ̇ and J's columns each read once, and no (3, 2) J built: every element read out of a
    # small array is a slice, and a pad in reverse mode (kinematics.trig)
    angles = kinematics.trig(x.theta)
    rates = x.theta_dot[0], x.theta_dot[1]
    l, j_x, j_y = kinematics.lengths_and_columns(angles, g, m)
    l_dot = j_x * rates[0] + j_y * rates[1]
    force = muscle_forces(rig, l, l_dot, x.p, friction_on, x.z)
    torque_x = jnp.sum(force * j_x) - rig.disturbance.torque_x
    torque_y = jnp.sum(force * j_y) - rig.disturbance.torque_y
    theta_ddot = dynamics.accelerations(angles, rates, torque_x, torque_y, rig.body)
    vol, dvol = muscle_model.volume_and_slope(l, m)
    if extended:
        c_in, c_out = unmodelled.valve_conductances(rig)
        inlet = dataclasses.replace(rig.valve, conductance=c_in)
        exhaust = dataclasses.replace(rig.valve, conductance=c_out)
        vol = vol + unmodelled.line_volume(rig)
        p_dot = pneumatics.pressure_rate(x.p, vol, dvol * l_dot, open_in, open_out, inlet, rig.gas, exhaust)
        dx = PlantState(x.theta_dot, theta_ddot, p_dot, unmodelled.hysteresis_rate(x.z, l_dot, rig))
    else:
        p_dot = pneumatics.pressure_rate(x.p, vol, dvol * l_dot, open_in, open_out, rig.valve, rig.gas)
        dx = PlantState(x.theta_dot, theta_ddot, p_dot)
    if not with_damping:
        return dx
    if not friction_on:
        return dx, jnp.zeros((2, 2), x.p.dtype)
    scale = unmodelled.stiction_factor(l_dot, rig) if extended else None
    return dx, _friction_damping(rig, angles, j_x, j_y, l_dot, x.p, scale)


# Every evaluation of ẋ inside the integrator is its own checkpoint. Reverse mode then keeps only
# the evaluation's inputs on the tape (the 7-number state, the openings) and recomputes its
# intermediates in the backward pass, where XLA fuses them into the kernels that consume them.
# Kept, each intermediate is one more kernel output (an XLA CPU fusion has one) and one more write
# to the scan's tape. Measured with the controller's step checkpointed likewise (simulate.py), on
# the tuner's gradient at 8 rigs × 3 s: 1,336 kernels instead of 2,931, the tape 3.9 KB per rig
# and period instead of 47 KB, 0.42–0.47 s instead of 0.67–0.76 s, compile 34–39 s instead of
# 52–63 s (BENCHMARKS.md, "Recomputed, not stored"). Forward mode compiles to the same program
# with or without it: a checkpoint only changes what reverse mode stores.
_derivative_checkpointed = jax.checkpoint(_derivative, static_argnums=(4, 5))


def derivative(rig: Rig, x: PlantState, open_in, open_out, friction_on: bool = True) -> PlantState:
    """ẋ of the full MIMO plant for valve openings ``open_in``, ``open_out`` ∈ [0, 1], (3,) each."""
    return _derivative(rig, x, open_in, open_out, friction_on, False)


def friction_damping(rig: Rig, theta, jac, l_dot, p, coulomb_scale=None):
    """A = ∂θ̈/∂θ̇ of the muscle friction alone, (2, 2) s⁻¹: −M⁻¹ Jᵀ diag(∂F_f/∂l̇) J.

    This is the plant's one stiff term (docs/model.md, "Integration"): in the stick regime
    |l̇| < v_s the Coulomb tanh has slope (f_c0 + f_c1 p)/v_s, about 2000 N·s/m per muscle at
    300 kPa, which gives the plant at rest an eigenvalue near −2240 s⁻¹ (−3430 s⁻¹ at 520 kPa).
    The Coriolis term's θ̇-dependence and the θ- and p-dependence of the friction are slow and
    left out: the integrator only needs the stiff direction, not the whole Jacobian. With
    stiction (``coulomb_scale``, the Stribeck factor) the Coulomb level near rest is higher and
    so is this stiffness; the Stribeck curve's own (negative, physical) slope is left out.
    """
    return _friction_damping(rig, kinematics.trig(theta), jac[:, 0], jac[:, 1], l_dot, p, coulomb_scale)


def _friction_damping(rig: Rig, angles, j_x, j_y, l_dot, p, coulomb_scale=None):
    """:func:`friction_damping` from the posture's :func:`pamjax.kinematics.trig` and J's columns."""
    m = rig.muscle
    coulomb = m.friction_coulomb + m.friction_coulomb_per_pa * jnp.maximum(p, 0.0)
    if coulomb_scale is not None:
        coulomb = coulomb * coulomb_scale
    th = jnp.tanh(l_dot / m.friction_vs)
    slope = coulomb / m.friction_vs * (1.0 - th * th) + m.friction_viscous  # ∂F_f/∂l̇, N·s/m, (3,)
    d_xx, d_xy, d_yy = jnp.sum(slope * j_x * j_x), jnp.sum(slope * j_x * j_y), jnp.sum(slope * j_y * j_y)  # Jᵀ diag J
    m11, i_yy = dynamics.mass_xx(angles, rig.body), rig.body.inertia_yy
    return -jnp.stack([jnp.stack([d_xx / m11, d_xy / m11]), jnp.stack([d_xy / i_yy, d_yy / i_yy])])


def _integrate_steps(rig: Rig, x: PlantState, steps, config: SimConfig, friction_on: bool, spool=None):
    """Integrate through the steps (lengths (K,), open_in (K, 3), open_out (K, 3)) of one period.

    With ``spool`` (2, 3) (the unmodelled plant) the openings pass through the valve lag first.
    Returns the state, and the spool openings at the end where ``spool`` was given.
    """

    def advance(y, dt, oi, oo):
        f = lambda s: _derivative_checkpointed(rig, s, oi, oo, friction_on, False)
        if config.integrator == "rk4":
            return rk4_step(f, y, dt)
        return lawson_rk4_step(lambda s: _derivative_checkpointed(rig, s, oi, oo, friction_on, True), f, y, dt)

    if spool is None:
        x, _ = jax.lax.scan(lambda y, inp: (advance(y, *inp), None), x, steps)
        return x

    def seg(carry, inp):
        y, s = carry
        dt, oi, oo = inp
        mean, s_end = unmodelled.spool_lag(s, jnp.stack([oi, oo]), dt, rig.valve_dynamics.spool_lag)
        return (advance(y, dt, mean[0], mean[1]), s_end), None

    (x, spool), _ = jax.lax.scan(seg, (x, spool), steps)
    return x, spool


def step_period(rig: Rig, x: PlantState, u, config: SimConfig, friction_on: bool = True, t=0.0) -> PlantState:
    """Advance the plant by one control period under the held command u (3,), from time t (s).

    A state with ``valves`` (the unmodelled plant, :func:`pamjax.simulate.initial_state` with
    ``config.unmodelled``) also takes the line's delay, the valve lag, the supply ripple at t
    and the rest of docs/model.md §9; otherwise t is unused.
    """
    if x.valves is None:
        return _integrate_steps(rig, x, segments(u, rig, config), config, friction_on)
    period = config.control_period
    history = jnp.concatenate([u[None], x.valves.commands[:-1]], axis=0)
    delay = unmodelled.line_delay(rig)
    whole = jnp.clip(jnp.floor(jax.lax.stop_gradient(delay) / period), 0, history.shape[0] - 2).astype(jnp.int32)
    shift = jnp.clip(delay - whole * period, 0.0, period)
    u_now = jax.lax.dynamic_index_in_dim(history, whole, keepdims=False)
    u_before = jax.lax.dynamic_index_in_dim(history, whole + 1, keepdims=False)
    rig_t = dataclasses.replace(rig, gas=dataclasses.replace(rig.gas, supply=unmodelled.supply_at(t, rig)))
    steps = delayed_segments(u_before, u_now, shift, rig_t, config)
    core = PlantState(x.theta, x.theta_dot, x.p, x.z)
    core, spool = _integrate_steps(rig_t, core, steps, config, friction_on, x.valves.spool)
    return dataclasses.replace(core, valves=unmodelled.ValveHistory(spool, history))


# ---- equilibrium ----------------------------------------------------------------------------


def static_residual(theta, rig: Rig, p, truth: bool = False):
    """Jᵀ F_m − G − d_t at rest (N·m), (2,): zero at a static equilibrium. ``truth``: with the
    unmodelled plant's static force (its force map; a braid at rest, z = 0, adds no hysteresis)."""
    g, m = rig.geometry, rig.muscle
    l = kinematics.lengths(theta, g, m)
    z = jnp.zeros_like(l) if truth else None
    force = muscle_forces(rig, l, jnp.zeros_like(l), p, friction_on=False, z=z)
    jac = kinematics.jacobian(theta, g, m)
    d_t = jnp.array([rig.disturbance.torque_x, rig.disturbance.torque_y])
    return vecmat(force, jac) - dynamics.gravity(theta, rig.body) - d_t


def _root2(residual, x0, tol, iterations: int):
    """The root of a 2-vector ``residual`` near ``x0`` by Newton's method, stopped once a step is
    below ``tol`` (quadratic convergence: the root is then exact to rounding) or after
    ``iterations``; NaN where Newton has not converged. Derivatives of the root in whatever
    ``residual`` closes over come from the implicit function theorem (``jax.lax.custom_root``:
    dx = −(∂r/∂x)⁻¹ ∂r/∂(…)), not from differentiating the iterations."""

    def newton(f, start):
        def body(carry):
            i, x, _ = carry
            step = solve2(jax.jacfwd(f)(x), f(x))
            return i + 1, x - step, jnp.max(jnp.abs(step))

        def not_done(carry):
            i, _, size = carry
            return (i < iterations) & ~(size <= tol)  # NaN steps stop at the iteration limit

        _, x, size = jax.lax.while_loop(not_done, body, (0, start, jnp.asarray(jnp.inf, start.dtype)))
        return jnp.where(size <= tol, x, jnp.nan)

    def tangent_solve(g, y):  # g is the (linear) Jacobian–vector product of the residual
        return solve2(jax.jacfwd(g)(y), y)

    return jax.lax.custom_root(residual, x0, newton, tangent_solve)


def equilibrium(rig: Rig, p, theta_guess=None, iterations: int = 30, truth: bool = False):
    """Posture θ (2,) at which the platform rests under pressures p (3,): :func:`static_residual` = 0.

    Newton's method (:func:`_root2`) to √eps rad, derivatives in ``rig`` and ``p`` by the implicit
    function theorem. If Newton has not converged, the posture is NaN, so a rollout that starts
    there is flagged diverged at t = 0 instead of starting from a wrong rest.
    """
    p = jnp.asarray(p)
    theta = jnp.zeros(2, p.dtype) if theta_guess is None else jnp.asarray(theta_guess, p.dtype)
    tol = jnp.sqrt(jnp.finfo(p.dtype).eps)
    return _root2(lambda th: static_residual(th, rig, p, truth), theta, tol, iterations)


REST_PRESSURE = 3e5  # Pa gauge: the mean pressure of the muscles at the start of a rollout


def rest_pressures(rig: Rig, theta, p_mean=REST_PRESSURE, truth: bool = False, iterations: int = 20):
    """Pressures (3,) Pa that hold the platform at rest at posture θ (2,) with mean ``p_mean``.

    Three pressures, two balance equations: the common mode is fixed at ``p_mean`` and the two
    differential modes solve :func:`static_residual` = 0 by Newton's method (:func:`_root2`; one
    step where the force is affine in p, a few with the truth plant's force map), derivatives by
    the implicit function theorem; NaN if Newton has not converged."""
    theta = jnp.asarray(theta)
    dtype = theta.dtype
    # an orthonormal basis of the differential modes (⟂ [1, 1, 1])
    basis = jnp.array([[1.0, 1.0], [-1.0, 1.0], [0.0, -2.0]], dtype) / jnp.array([[jnp.sqrt(2.0), jnp.sqrt(6.0)]], dtype)
    tol = 1e-9 * jnp.asarray(p_mean, dtype)

    def pressures(q):
        return p_mean + matvec(basis, q)

    q = _root2(lambda q: static_residual(theta, rig, pressures(q), truth), jnp.zeros(2, dtype), tol, iterations)
    return pressures(q)


def energy(rig: Rig, x: PlantState):
    """Mechanical energy T + U (J) of the platform (the muscles' work is accounted by the caller)."""
    return dynamics.kinetic_energy(x.theta, x.theta_dot, rig.body) + dynamics.potential_energy(x.theta, rig.body)
