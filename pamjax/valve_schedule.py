"""The valve schedule of one control period: the integration steps and each valve's opening.

In ``pwm`` mode the uniform grid of ``substeps`` steps is merged with the valve switching
instants, so every step lies in one valve state and the step lengths are piecewise linear in the
command (the period stays differentiable in u); in ``average`` mode each valve is open by its
duty on the uniform grid. :func:`delayed_segments` adds the line's delay and each valve's own
switching times (the unmodelled plant, docs/model.md §9). ``config``: a
:class:`pamjax.plant.SimConfig` (control_period, substeps, smooth, valve_mode).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from . import pneumatics, unmodelled
from .params import Rig


def segments(u, rig: Rig, config):
    """The RK4 steps of one period: (lengths (K,) s, open_in (K, 3), open_out (K, 3)).

    ``pwm``: the uniform grid of ``substeps`` steps merged with the four switching instants
    (t_on and the three closing times), so K = substeps + 4, no step is longer than
    T/substeps, and every step lies in one valve state — the switching is integrated exactly,
    and the lengths are continuous (piecewise linear) in u, so the period stays differentiable.
    This costs K steps where cutting the period at the switches and subdividing each of the five
    pieces into ``substeps`` steps costs 5·substeps for the same longest step (BENCHMARKS.md).
    ``average``: ``substeps`` equal steps with every valve open by its duty.
    """
    period = config.control_period
    n = config.substeps
    close, inlet = pneumatics.valve_timing(u, period, rig.valve, config.smooth)
    if config.valve_mode == "average":
        duty = (close - rig.valve.t_on) / period
        ones = jnp.ones((n, 1), close.dtype)
        return jnp.full((n,), period / n, close.dtype), ones * (duty * inlet)[None, :], ones * (duty * (1.0 - inlet))[None, :]
    t_on = jnp.clip(jnp.asarray(rig.valve.t_on, close.dtype), 0.0, period)
    close = jnp.clip(close, t_on, period)
    grid = jnp.arange(n + 1, dtype=close.dtype) * (period / n)
    # closing times first, and a stable sort: where a closing time equals a grid point (u = −0.5
    # closes at 4 ms, a point of the 1 ms grid) it sorts before it, so the zero-length step after it
    # is the closed one and d/du moves the end of the open step (grid-first gave d/du ≈ 0 there)
    bounds = jnp.sort(jnp.concatenate([close, t_on[None], grid]), stable=True)
    lengths_ = bounds[1:] - bounds[:-1]
    mid = jax.lax.stop_gradient(0.5 * (bounds[1:] + bounds[:-1]))
    # a valve is open in a step iff the step lies in [t_on, close_i]
    open_ = ((mid[:, None] > t_on) & (mid[:, None] < jax.lax.stop_gradient(close)[None, :])).astype(close.dtype)
    return lengths_, open_ * inlet[None, :], open_ * (1.0 - inlet)[None, :]


def delayed_segments(u_prev, u, shift, rig: Rig, config):
    """:func:`segments` of a period whose valve schedule arrives ``shift`` ∈ [0, T) s late.

    The openings of command ``u`` move to [t_on + shift, close + shift]; what passes the period's
    end spills into the next one, so the period also holds the spill of the previous command
    ``u_prev``, [t_on + shift − T, close_prev + shift − T] clipped to [0, T]. Both sets of
    instants join the grid (K = substeps + 8); the two intervals of a valve never overlap. With
    shift = 0 the spill is empty and the steps are :func:`segments`' plus four of zero length.
    ``average``: the duties of the two commands weighted by the time each one covers.
    Each valve switches at its own times (``valve_dynamics.timing_*``): the opening instants are
    one per muscle (K = substeps + 12; equal ones give zero-length steps, which change nothing).
    """
    period = config.control_period
    n = config.substeps
    valve, valve_p = timed_valve(u, rig, config), timed_valve(u_prev, rig, config)
    close, inlet = pneumatics.valve_timing(u, period, valve, config.smooth)
    close_p, inlet_p = pneumatics.valve_timing(u_prev, period, valve_p, config.smooth)
    if config.valve_mode == "average":
        w = shift / period
        duty = (close - valve.t_on) / period
        duty_p = (close_p - valve_p.t_on) / period
        ones = jnp.ones((n, 1), close.dtype)
        open_in = (1.0 - w) * duty * inlet + w * duty_p * inlet_p
        open_out = (1.0 - w) * duty * (1.0 - inlet) + w * duty_p * (1.0 - inlet_p)
        return jnp.full((n,), period / n, close.dtype), ones * open_in[None, :], ones * open_out[None, :]
    a = jnp.clip(valve.t_on + shift, 0.0, period)
    b = jnp.clip(close + shift, a, period)
    a_p = jnp.clip(valve_p.t_on + shift - period, 0.0, period)
    b_p = jnp.clip(close_p + shift - period, a_p, period)
    grid = jnp.arange(n + 1, dtype=close.dtype) * (period / n)
    bounds = jnp.sort(jnp.concatenate([b, a, b_p, a_p, grid]), stable=True)  # closings first: see segments
    lengths_ = bounds[1:] - bounds[:-1]
    mid = jax.lax.stop_gradient(0.5 * (bounds[1:] + bounds[:-1]))[:, None]
    sg = jax.lax.stop_gradient
    now = ((mid > sg(a)[None, :]) & (mid < sg(b)[None, :])).astype(close.dtype)
    spill = ((mid > sg(a_p)[None, :]) & (mid < sg(b_p)[None, :])).astype(close.dtype)
    inlet, inlet_p = inlet[None, :], inlet_p[None, :]
    return lengths_, now * inlet + spill * inlet_p, now * (1.0 - inlet) + spill * (1.0 - inlet_p)


def timed_valve(u, rig: Rig, config):
    """``rig.valve`` with the switching times of the valve each muscle's command ``u`` (3,) opens:
    t_on, t_off (3,) scaled by the inlet's or the exhaust's timing factor (docs/model.md §9.2)."""
    _, inlet = pneumatics.valve_timing(u, config.control_period, rig.valve, config.smooth)
    f_in, f_out = unmodelled.valve_timing_factors(rig)
    f = inlet * f_in + (1.0 - inlet) * f_out
    return dataclasses.replace(rig.valve, t_on=rig.valve.t_on * f, t_off=rig.valve.t_off * f)
