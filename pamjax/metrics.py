"""Metrics of a rollout, as in Yao's papers and docs/model.md §7 (degrees at this edge).

* ``L2_deg``  = √((1/T)∫₀ᵀ e² dt) per axis, e = θ − θ_d (true posture, not the measurement)
* ``eM_deg``  = max |e| per axis;  ``eF_deg`` = max |e| over the last 2 s
* ``u_tv_per_s`` = Σ_i Σ_k |u_i,k+1 − u_i,k| / T — chattering on the command, which the PWM edges
  cannot show (every period with 0 < |u| < 1 opens and closes a valve)
* ``u_reversals_per_s`` = inlet ↔ exhaust reversals per second, summed over muscles: sign changes
  of u counted only outside the ±0.02 band
* ``valve_switches_per_s`` = valve open + close transitions per second (a period whose pulse
  exceeds t_on opens and closes one valve), summed over muscles
* ``pressure_rmse_kpa`` = RMS of the pressure estimate error (observer controllers), else NaN
* ``diverged``, ``diverged_time_s``, ``diverged_cause`` (an index into :data:`DIVERGENCE_CAUSES`;
  :func:`to_json` writes its name)
* :func:`tracking_cost` = (1/T)∫‖e‖² dt in deg², the objective of sweeps and tuning
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .controllers.common import pressure_estimate
from .divergence import NAMES
from .params import Rig

REVERSAL_BAND = 0.02
# the name of each divergence code, in code order (pamjax.divergence.Divergence says what each means)
DIVERGENCE_CAUSES = NAMES
FINAL_WINDOW_S = 2.0


def tracking_cost(trace) -> jax.Array:
    """(1/T)∫‖e_θ‖² dt in deg² (the mean squared posture error), differentiable: the sweeps' and
    the tuner's tracking objective."""
    return jnp.mean(jnp.sum(jnp.rad2deg(trace.theta - trace.theta_ref) ** 2, axis=-1))


def _reversals(u):
    """Sign changes of u (T,) outside the ±band: the last sign outside the band is carried."""

    def body(last, ui):
        s = jnp.where(ui > REVERSAL_BAND, 1.0, jnp.where(ui < -REVERSAL_BAND, -1.0, 0.0))
        flip = (s != 0) & (last != 0) & (s != last)
        return jnp.where(s != 0, s, last), flip

    _, flips = jax.lax.scan(body, jnp.zeros((), u.dtype), u)
    return jnp.sum(flips)


def metrics(trace, rig: Rig, period: float) -> dict:
    """Dict of metric arrays for one trace (jittable, vmappable)."""
    steps = trace.t.shape[0]
    duration = steps * period
    e = jnp.rad2deg(trace.theta - trace.theta_ref)
    final = max(1, min(steps, int(round(FINAL_WINDOW_S / period))))
    u = trace.u
    tv = jnp.sum(jnp.abs(jnp.diff(u, axis=0))) / duration
    reversals = sum(_reversals(u[:, i]) for i in range(u.shape[1])) / duration
    opened = jnp.abs(u) * period > rig.valve.t_on
    switches = 2.0 * jnp.sum(opened) / duration
    p_hat = pressure_estimate(trace.diagnostics)  # observer-based controllers only
    if p_hat is None:
        p_rmse = jnp.full((), jnp.nan)
    else:
        p_rmse = jnp.sqrt(jnp.mean((p_hat - trace.p) ** 2)) / 1e3
    return {
        "L2_deg": jnp.sqrt(jnp.mean(e**2, axis=0)),
        "eM_deg": jnp.max(jnp.abs(e), axis=0),
        "eF_deg": jnp.max(jnp.abs(e[-final:]), axis=0),
        "u_tv_per_s": tv,
        "u_reversals_per_s": reversals,
        "valve_switches_per_s": switches,
        "pressure_rmse_kpa": p_rmse,
        "diverged": trace.diverged,
        "diverged_time_s": trace.diverged_time,
        "diverged_cause": trace.diverged_cause,
    }


def measured_frame(trace, period: float, delay: int = 1) -> dict:
    """The errors as the posture sensors report them (the frame of the paper's figures): each
    sample (with the sensors' calibration error, noise and quantization) against the reference
    at the time it was taken. ``trace.theta_meas`` row k holds the sample of row k − ``delay``
    (what the controller saw), so the last ``delay`` samples are not in the trace.

    Returns L2_meas_deg, eM_meas_deg, eF_meas_deg (2,) as :func:`metrics` defines them."""
    meas = trace.theta_meas[delay:] if delay else trace.theta_meas
    ref = trace.theta_ref[: trace.theta_ref.shape[0] - delay]
    e = jnp.rad2deg(meas - ref)
    final = max(1, min(e.shape[0], int(round(FINAL_WINDOW_S / period))))
    return {
        "L2_meas_deg": jnp.sqrt(jnp.mean(e**2, axis=0)),
        "eM_meas_deg": jnp.max(jnp.abs(e), axis=0),
        "eF_meas_deg": jnp.max(jnp.abs(e[-final:]), axis=0),
    }


def sinusoid_lag(l2_deg, amplitude_deg, period_s: float) -> dict:
    """What a sinusoid's L2 errors say as a tracking lag.

    A pure lag τ on A sin(ωt) leaves an error of RMS A ω τ / √2, so each axis j gives
    τ_j = √2 L2_j / (ω A_j) ("lag_s"), and the errors' growth with the amplitude over the axes,
    the least-squares line L2 = a A + b ("slope", "intercept_deg"), gives τ = √2 a / ω
    ("slope_lag_s"): a lag grows the error with the amplitude, an offset or a ripple does not.
    """
    l2, amp = np.asarray(l2_deg, float), np.asarray(amplitude_deg, float)
    omega = 2.0 * np.pi / period_s
    a, b = np.polyfit(amp, l2, 1)
    return {
        "lag_s": (np.sqrt(2.0) * l2 / (omega * amp)).tolist(),
        "slope": float(a),
        "intercept_deg": float(b),
        "slope_lag_s": float(np.sqrt(2.0) * a / omega),
    }


def to_json(m: dict) -> dict:
    """Plain-Python form for ``metrics.json``: lists for axes, ``None`` for NaN/inf/not applicable."""

    def conv(k, v):
        if k == "diverged_cause":
            return DIVERGENCE_CAUSES[int(v)]
        a = np.asarray(v)
        if a.dtype == bool:
            return bool(a) if a.ndim == 0 else a.tolist()
        if a.ndim == 0:
            x = float(a)
            return x if math.isfinite(x) else None
        return [float(x) if math.isfinite(float(x)) else None for x in a]

    return {k: conv(k, v) for k, v in m.items()}
