"""Identify the rig from its own logs: multiple shooting of the full plant through JAX.

What a running rig records every control period: the two posture angles θ_k, the three valve
commands u_k and, where pressure sensors are fitted, the three chamber pressures p_k. The log is
cut into windows of W periods. Each window starts from the logged posture θ_s with its own
initial rate θ̇_s (and, without pressure columns, its own pressures p_s) as *nuisance*
parameters, and the plant (:func:`pamjax.plant.step_period`, the same one the simulations use)
is integrated open loop under the logged commands. The residuals are the logged postures (and
pressures) minus the predicted ones, each divided by its sensor's standard deviation
σ = √(noise² + quantum²/12), so a residual of 1 is one sensor sigma.

Solver: ``scipy.optimize.least_squares`` (``trf``, box bounds from the parameters' allowed
ranges, optional robust loss). The Jacobian comes from JAX in forward mode: one ``jvp`` per free
parameter over the whole batch of windows, and one per nuisance *kind* (each window's nuisance
touches only its own window, so a single all-ones tangent fills every window's column at once).
Parameters are fitted in units of their starting value. The fit starts from the starting rig
and each window's best nuisance for it (a fit of the nuisance alone, which the "before" score
needs anyway): on a posture-only log the raw window starts leave the pressures at a guess, and
from there the joint fit took five more Jacobians to reach the same optimum.

Identifiability: the parameters' part of the Jacobian with the nuisance directions projected out
(the information that is left about the rig once every window's initial state is free), scaled
to relative changes. Its singular values say how many combinations the log determines; each
right singular vector with a small singular value is a combination of parameters the log cannot
see (for example equal forces in all three muscles at θ = 0 push on the joint, not on the
posture). Standard errors come from σ̂² (JᵀJ)⁻¹ of the full problem with σ̂² the residual variance.

Held-out score: on windows the fit never saw (a second log, or every ``holdout_every``-th
window), each window's nuisance is fitted on its first fifth with the rig held fixed and the
error is measured on the rest, for the starting rig and the fitted one alike.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from pamjax import compiler, plant, unmodelled
from pamjax.controllers.dither import Dithered, DitheredGains, prbs
from pamjax.errors import InputError
from pamjax.logs import RigLog
from pamjax.params import Rig, field_specs, get_path, set_path
from pamjax.plant import PlantState, SimConfig, control_period_problem

RIG_DEFAULT_FREE = (
    "muscle.alpha0",
    "muscle.k",
    "muscle.c1",
    "muscle.c2",
    "muscle.volume_scale",
    "muscle.friction_coulomb",
    "muscle.friction_coulomb_per_pa",
    "muscle.friction_viscous",
)
# what --force-model and --per-muscle add to the free parameters: a curve that can follow a real
# muscle's (still affine in p, as the controllers' model needs), and one force gain per muscle
FORCE_MODELS = {"tondu": (), "tondu4": ("muscle.area_c3", "muscle.area_c4", "muscle.c3", "muscle.c4")}
PER_MUSCLE = ("muscle.force_gain_1", "muscle.force_gain_2", "muscle.force_gain_3")
# model adequacy: a model that explains the log leaves residuals of about one sensor sigma that are
# nearly white; above either limit, "the model does not explain this log"
ADEQUATE_RMS_SIGMA = 2.0
ADEQUATE_AUTOCORRELATION = 0.5
RATE_FIT_SAMPLES = 5  # open-loop prediction: θ̇0 from a straight line through the first samples
MIN_WINDOW_PERIODS = 5
WARMUP_FRACTION = 0.2  # held-out windows: nuisance fitted on this first part, error on the rest
DETERMINED_REL_STDERR = 0.1  # a parameter is "determined" when its relative standard error is below this
POOR_SINGULAR_RATIO = 1e-3  # a direction is "poorly determined" below this fraction of the largest singular value
# the rig-fixed nuisance fits that score a rig (the starting rig's "before", the held-out windows'
# warm-up) stop when a step lowers the cost by less than this fraction: an RMS to ~5e-6 relative;
# measured on the posture-only round trip, the starting rig's fit took 13 evaluations (3 s each)
# where the default 1e-8 took 21 for the last 1e-5 of the cost
NUISANCE_FTOL = 1e-5
# the joint fit stops when a step lowers the cost ½χ² by less than this fraction of it. At a good
# fit the cost is about half the number of residuals N, so the last step moved χ² by ≲ 1e-6 N
# (0.004–0.01 on the round trips' 12 s logs): a hundredth of the Δχ² = 1 of one standard error.
# Tighter only adds creeping along the worst-determined direction: on the wrong-form test's
# flexible model 1e-10 ran to the 60-evaluation limit, its last 37 lowering the cost by 5e-6
# of itself (1e-6: 23 evaluations, the same cost to six digits).
FIT_FTOL = 1e-6


class IdentifyError(InputError):
    """The log or the request cannot be used (the message names the problem)."""


def check_free(free, base) -> tuple[str, ...]:
    from pamjax.params import ParameterError, check_path

    specs = field_specs(base)
    out = []
    for name in free:
        try:
            check_path(name, specs)
        except ParameterError as e:
            raise IdentifyError(f"--free: {e}") from None
        if name in out:
            raise IdentifyError(f"--free: {name} is listed twice")
        out.append(name)
    if not out:
        raise IdentifyError("--free: no parameter to fit")
    return tuple(out)


def windows(log: RigLog, periods: int, start: int = 0, history: int = 0):
    """Cut a log into windows of ``periods`` control periods: θ (N, W+1, 2), u (N, H+W, 3),
    p (N, W+1, 3) or None. u starts with the ``history`` = H commands before each window (the line's
    delay and the valves replay them; zero before the log's first row)."""
    n = (log.t.size - 1 - start) // periods
    idx = start + np.arange(n)[:, None] * periods + np.arange(periods + 1)[None, :]
    theta = log.theta[idx]
    u_idx = start + np.arange(n)[:, None] * periods + np.arange(-history, periods)[None, :]
    u = np.where((u_idx >= 0)[..., None], log.u[np.maximum(u_idx, 0)], 0.0)
    p = None if log.p is None else log.p[idx]
    return theta, u, p


def _sigmas(rig):
    s = rig.sensors
    sig_theta = math.sqrt(float(s.angle_noise) ** 2 + float(s.angle_quantum) ** 2 / 12) or 1e-5
    sig_p = math.sqrt(float(s.pressure_noise) ** 2 + float(s.pressure_quantum) ** 2 / 12) or 100.0
    return sig_theta, sig_p


def _predict(rig, theta0, rate0, p0, u, config, z0=None, history: int = 0):
    """Open-loop prediction of one window: θ (W, 2) and p (W, 3) after each period.

    With ``z0`` (3,) (the hysteresis state at the window start) the plant is the one with the
    unmodelled effects: the first ``history`` rows of ``u`` are the commands before the window
    (the line's delay replays them), the posture returned is what the sensors read (with their
    calibration error), and the supply ripple is held at its mean (its phase is not in the log)."""
    if z0 is None:
        x0, steps = PlantState(theta0, rate0, p0), u
    else:
        commands = u[:history][::-1]  # newest first
        x0 = PlantState(theta0, rate0, p0, z0, unmodelled.ValveHistory(jnp.zeros((2, 3), u.dtype), commands))
        steps = u[history:]

    def step(x, uk):
        x = plant.step_period(rig, x, uk, config)
        th = x.theta if z0 is None else unmodelled.sensed_posture(x.theta, rig.sensor_error)
        return x, (th, x.p)

    _, (th, p) = jax.lax.scan(step, x0, steps)
    return th, p


def _unsensed(theta_read, rig):
    """The true posture behind a reading of miscalibrated sensors: (reading − b)/(1 + s)."""
    e = rig.sensor_error
    return (theta_read - jnp.stack([e.bias_x, e.bias_y])) / (1.0 + jnp.stack([e.scale_x, e.scale_y]))


@dataclasses.dataclass(frozen=True)
class _Problem:
    free: tuple
    scale: np.ndarray
    base: object
    config: SimConfig
    with_p: bool  # pressures are logged: they enter the residuals (and a prior on each window's p0)
    # the plant with the unmodelled effects (an effect parameter is free, or the base rig has one):
    # each window also has its braid's hysteresis state as nuisance, and replays `history` commands
    extended: bool = False
    history: int = 0

    def rig_of(self, x):
        r = self.base
        for j, name in enumerate(self.free):
            r = set_path(r, name, x[j] * self.scale[j])
        return r

    def n_nuisance(self):
        return NUISANCE + (HYSTERESIS_NUISANCE if self.extended else 0)

    def initial_state(self, nu, th_w):
        """Window start (θ0 as the sensors read it, θ̇0, p0) from the nuisance (N_u,): logged θ0 + offset, θ̇0, p0."""
        return th_w[0] + nu[:2] * THETA_UNIT, nu[2:4], nu[4:7] * P_UNIT

    def run(self, rig, nu, th_w, u_w):
        """A window's prediction from its nuisance: (θ read (W, 2), p (W, 3), θ0 read (2,), p0 (3,))."""
        theta0, rate0, p0 = self.initial_state(nu, th_w)
        th, pp = self.run_from(rig, theta0, rate0, p0, u_w, nu[7:10] if self.extended else None)
        return th, pp, theta0, p0

    def run_from(self, rig, theta0_read, rate0, p0, u_w, z0=None):
        """Open loop from a start given as the sensors read it (z0: hysteresis state, default 0)."""
        if not self.extended:
            return _predict(rig, theta0_read, rate0, p0, u_w, self.config)
        z0 = jnp.zeros(3, u_w.dtype) if z0 is None else z0
        theta0 = _unsensed(theta0_read, rig)
        return _predict(rig, theta0, rate0, p0, u_w, self.config, z0, self.history)

    def residuals(self, x, nuis, theta, u, p, sig_theta, sig_p, skip: int = 0):
        """(N, R) residuals of N windows; nuis (N, 7): θ0 offset (mrad), θ̇0 (rad/s), p0 (100 kPa).

        The window's first sample enters as a prior on θ0 (and p0 when logged) rather than as an
        exact initial condition: the posture under fixed pressures is so stiff that 0.5 kPa of
        pressure-sensor noise in a fixed p0 moves it by ~0.1°, thirty times the angle sensor's σ
        (errors in variables; measured: 9σ of posture residual at the true rig with p0 fixed)."""
        rig = self.rig_of(x)

        def one(nu, th_w, u_w, p_w):
            th, pp, theta0, p0 = self.run(rig, nu, th_w, u_w)
            r = [((th - th_w[1:]) / sig_theta)[skip:].reshape(-1)]
            if skip == 0:
                r.append((theta0 - th_w[0]) / sig_theta)
            if self.with_p:
                r.append(((pp - p_w[1:]) / sig_p)[skip:].reshape(-1))
                if skip == 0:
                    r.append((p0 - p_w[0]) / sig_p)
            return jnp.concatenate(r)

        p_arg = p if self.with_p else jnp.zeros(theta.shape[:2] + (3,), theta.dtype)
        return jax.vmap(one)(nuis, theta, u, p_arg)


NUISANCE = 7  # per window: θ0 offset (2), θ̇0 (2), p0 (3)
HYSTERESIS_NUISANCE = 3  # and on the extended plant each braid's hysteresis state z0 ∈ [−1, 1]
THETA_UNIT = 1e-3  # rad: the θ0 offset's unit
P_UNIT = 1e5  # Pa: p0's unit


def _initial_nuisance(theta, p_log, period, p_guess=3e5, extended: bool = False):
    """No θ0 offset; θ̇0 from a difference of the logged posture; p0 logged, or a guess; z0 = 0."""
    k = min(4, theta.shape[1] - 1)
    rate = (theta[:, k] - theta[:, 0]) / (k * period)
    p0 = np.full((theta.shape[0], 3), p_guess) if p_log is None else np.asarray(p_log)[:, 0]
    z0 = np.zeros((theta.shape[0], HYSTERESIS_NUISANCE if extended else 0))
    return np.concatenate([np.zeros_like(rate), rate, p0 / P_UNIT, z0], axis=1)


def _nuisance_bounds(n, extended: bool = False):
    lo = [-50.0, -50.0, -5.0, -5.0, -1.0, -1.0, -1.0] + [-1.0] * (HYSTERESIS_NUISANCE if extended else 0)
    hi = [50.0, 50.0, 5.0, 5.0, 10.0, 10.0, 10.0] + [1.0] * (HYSTERESIS_NUISANCE if extended else 0)
    return np.tile(lo, n), np.tile(hi, n)


class _Kernels:
    """The compiled window predictions of one problem, each a function of the rig parameters x,
    the windows' nuisance and the windows themselves (all traced).

    Why one object: the fit, the starting rig's own nuisance fit, the training and held-out
    scores, the adequacy residuals and the open-loop prediction all shoot the same windows; with
    the rig closed over as a constant each would compile its own copy of the window prediction
    (about fourteen per ``identify``, most of a fit's time on the extended plant). With x traced
    each kernel compiles once per window shape.
    """

    def __init__(self, prob: _Problem, sig_theta: float, sig_p: float, period: float):
        self.prob = prob
        r = lambda x, nu, th, u, p: prob.residuals(x, nu, th, u, p, sig_theta, sig_p)  # (N, R)
        self.residuals = compiler.jit(r)

        # forward mode, one kernel per block: the k parameter columns, and the nn nuisance columns
        # (each window's residuals depend on its own nuisance only, so column c moves every
        # window's nuisance c at once); the tangents are batched, so the window prediction is
        # traced once per kernel. Measured (19 windows × 200 periods): one kernel for both blocks
        # runs in the same time (the tangents' work, ~1.5 primal passes each, dominates) and only
        # saves a compile the rig-fixed fits need anyway (they use the nuisance block alone).
        self.jac_x = compiler.jit(lambda x, nu, th, u, p: jax.jacfwd(lambda xx: r(xx, nu, th, u, p))(x))  # (N, R, k)

        def jac_nu(x, nu, th, u, p):  # (N, R, nn)
            basis = jnp.eye(nu.shape[1], dtype=nu.dtype)[:, None, :] * jnp.ones_like(nu)[None]  # (nn, N, nn)
            cols = jax.vmap(lambda t: jax.jvp(lambda v: r(x, v, th, u, p), (nu,), (t,))[1])(basis)  # (nn, N, R)
            return jnp.moveaxis(cols, 0, -1)

        self.jac_nu = compiler.jit(jac_nu)

        def errors(x, nuis, theta, u, p):
            rig = prob.rig_of(x)

            def one(nu, th_w, u_w, p_w):
                th, pp = prob.run(rig, nu, th_w, u_w)[:2]
                return th - th_w[1:], pp - p_w[1:]

            p_arg = p if prob.with_p else jnp.zeros(theta.shape[:2] + (3,), theta.dtype)
            return jax.vmap(one)(nuis, theta, u, p_arg)

        self.errors = compiler.jit(errors)

        def open_loop(x, theta, u, p):
            rig = prob.rig_of(x)
            k = min(RATE_FIT_SAMPLES, theta.shape[1])
            tk = (np.arange(k) - (k - 1) / 2) * period
            weights = jnp.asarray(tk / np.sum(tk**2))

            def one(th_w, u_w, p_w):
                rate0 = jnp.einsum("k,kj->j", weights, th_w[:k])
                th, _ = prob.run_from(rig, th_w[0], rate0, p_w[0], u_w)
                return jnp.mean((th - th_w[1:]) ** 2)

            return jax.vmap(one)(theta, u, p)

        self.open_loop = compiler.jit(open_loop)

    def jac(self, x, nu, th, u, p):
        """Both blocks of the Jacobian: (N, R, k) and (N, R, nn)."""
        return self.jac_x(x, nu, th, u, p), self.jac_nu(x, nu, th, u, p)


def _fit_nuisance_only(kern: _Kernels, x, theta, u, p, period, warm):
    """Fit each window's nuisance on its first ``warm`` periods with the rig fixed (held-out scoring)."""
    from scipy.optimize import least_squares

    prob = kern.prob
    nn = prob.n_nuisance()
    n = theta.shape[0]
    x = jnp.asarray(x)
    th_w, u_w = theta[:, : warm + 1], u[:, : prob.history + warm]
    p_w = None if p is None else p[:, : warm + 1]

    def res_fn(nu):
        return np.asarray(kern.residuals(x, jnp.asarray(nu).reshape(n, nn), th_w, u_w, p_w)).reshape(-1)

    def dense(nu):
        blocks = np.asarray(kern.jac_nu(x, jnp.asarray(nu).reshape(n, nn), th_w, u_w, p_w))
        r_per = blocks.shape[1]
        out = np.zeros((n * r_per, n * nn))
        for w in range(n):
            out[w * r_per : (w + 1) * r_per, w * nn : (w + 1) * nn] = blocks[w]
        return out

    nu0 = _initial_nuisance(np.asarray(theta), p, period, extended=prob.extended).reshape(-1)
    lo, hi = _nuisance_bounds(n, prob.extended)
    sol = least_squares(
        res_fn, np.clip(nu0, lo, hi), jac=dense, bounds=(lo, hi), method="trf", x_scale="jac", max_nfev=50, ftol=NUISANCE_FTOL
    )
    return sol.x.reshape(n, nn)


def _rms(kern: _Kernels, x, nuis, theta, u, p, skip):
    """RMS posture error (deg) and pressure error (kPa, or None) of windows after ``skip`` periods."""
    e_th, e_p = _errors(kern, x, nuis, theta, u, p)
    th = float(np.rad2deg(np.sqrt(np.mean(e_th[:, skip:] ** 2))))
    return th, (float(np.sqrt(np.mean(e_p[:, skip:] ** 2)) / 1e3) if e_p is not None else None)


SVD_RCOND = 1e-10  # singular values of J⊥ below this fraction of the largest: directions the log does not see
UNSEEN_LOAD = 1e-2  # a parameter with this share of its direction among those is not seen at all


def _covariance(s, vt, sigma2: float):
    """σ² V S⁻² Vᵀ over the directions with s > :data:`SVD_RCOND`·s_max, and a mask of the
    parameters that lie (by at least :data:`UNSEEN_LOAD` of their squared direction) in the
    others: those the log cannot see. ``s``, ``vt``: the SVD of the projected Jacobian J⊥."""
    keep = s > SVD_RCOND * s[0]
    v = vt[keep].T  # (k, r)
    cov = sigma2 * (v / s[keep] ** 2) @ v.T
    unseen = np.sum(vt[~keep].T ** 2, axis=1) > UNSEEN_LOAD
    return cov, unseen


def _errors(kern: _Kernels, x, nuis, theta, u, p):
    """Predicted minus logged, per window and sample: posture (N, W, 2) rad, pressures (N, W, 3) Pa or None."""
    e_th, e_p = kern.errors(jnp.asarray(x), jnp.asarray(nuis), theta, u, p)
    return np.asarray(e_th), (np.asarray(e_p) if kern.prob.with_p else None)


def _lag1(e) -> float:
    """Lag-1 autocorrelation of residuals (N, W) pooled over windows, each window's mean removed."""
    d = e - e.mean(axis=1, keepdims=True)
    den = float(np.sum(d * d))
    return float(np.sum(d[:, 1:] * d[:, :-1]) / den) if den > 0 else 0.0


def adequacy(e_th, e_p, sig_theta: float, sig_p: float) -> dict:
    """Does the model explain the log? Per channel (θx, θy, p1…p3): the residual RMS in sensor
    sigmas and the residuals' lag-1 autocorrelation. Sensor noise alone gives about 1σ and ≈ 0; a
    model that cannot follow the plant leaves larger, slowly varying (correlated) residuals."""
    channels = {"theta_x": e_th[..., 0] / sig_theta, "theta_y": e_th[..., 1] / sig_theta}
    if e_p is not None:
        channels |= {f"p{i + 1}": e_p[..., i] / sig_p for i in range(3)}
    rows = {k: {"rms_sigma": float(np.sqrt(np.mean(v**2))), "autocorrelation": _lag1(v)} for k, v in channels.items()}
    bad = [k for k, r in rows.items() if r["rms_sigma"] > ADEQUATE_RMS_SIGMA or r["autocorrelation"] > ADEQUATE_AUTOCORRELATION]
    if bad:
        worst = max(bad, key=lambda k: rows[k]["rms_sigma"])
        r = rows[worst]
        text = (
            f"the model does not explain this log: the {worst} residual is {r['rms_sigma']:.1f} sensor sigmas "
            f"(autocorrelation {r['autocorrelation']:.2f}; also {', '.join(b for b in bad if b != worst) or 'no other channel'}); "
            "free more of the model (--force-model tondu4, --per-muscle, valve or friction parameters)"
        )
    else:
        text = "the model explains this log: every channel's residual is within the sensors' noise"
    return {
        "adequate": not bad,
        "verdict": text,
        "channels": rows,
        "rule": f"adequate: every channel's residual RMS ≤ {ADEQUATE_RMS_SIGMA} sensor sigmas and lag-1 "
        f"autocorrelation ≤ {ADEQUATE_AUTOCORRELATION}",
    }


def _open_loop_rms(kern: _Kernels, x, theta, u, p) -> float:
    """RMS posture error (deg) of predicting each window open loop from its *logged* state: θ0 and
    p0 as logged, θ̇0 the slope of a line through the first samples; no nuisance is fitted."""
    m = kern.open_loop(jnp.asarray(x), theta, u, p)
    return float(np.rad2deg(np.sqrt(np.mean(np.asarray(m)))))


def check_request(log: RigLog, window_s: float, validate: RigLog | None = None) -> None:
    """Everything about the logs and the window that can be checked before any compilation."""
    period = log.period
    w = int(round(window_s / period))
    duration = log.t[-1] - log.t[0]
    if w < MIN_WINDOW_PERIODS:
        raise IdentifyError(
            f"--window {window_s:g}: shorter than {MIN_WINDOW_PERIODS} control periods ({MIN_WINDOW_PERIODS * period:g} s)"
        )
    if window_s > duration + 1e-12:
        raise IdentifyError(f"--window {window_s:g}: longer than the log ({duration:g} s)")
    if problem := control_period_problem(period, log.source):
        raise IdentifyError(problem)
    if validate is not None:
        if abs(validate.period - period) > 1e-9 * period:
            raise IdentifyError(
                f"--validate {validate.source}: time step {validate.period:g} s differs from the log's {period:g} s"
            )
        if (validate.p is None) != (log.p is None):
            raise IdentifyError("--validate: the two logs must both have pressure columns or both lack them")
        if validate.t[-1] - validate.t[0] < window_s:
            raise IdentifyError(f"--validate {validate.source}: shorter than one window ({window_s:g} s)")


def identify(
    log: RigLog,
    base,
    *,
    free=RIG_DEFAULT_FREE,
    window_s: float = 1.0,
    validate: RigLog | None = None,
    valve_mode: str = "pwm",
    holdout_every: int = 5,
    loss: str = "linear",
    max_nfev: int = 60,
    substeps: int | None = None,
    progress: bool = True,
) -> Identification:
    """Fit the ``free`` rig parameters to a rig log by multiple shooting (see the module docstring).

    Returns an :class:`Identification`: its ``report`` has ``params``, ``stderr``, ``correlation``,
    ``identifiability``, ``rms``, ``nominal`` (the same residuals with the starting rig),
    ``heldout``, ``n_windows``, ``converged``, ``seconds``; its ``rig`` is the fitted rig.
    """
    from scipy.optimize import least_squares

    from pamjax.params import EFFECTS, mark_effects

    t_start = time.perf_counter()
    free = check_free(free, base)
    period = log.period
    check_request(log, window_s, validate)
    w = int(round(window_s / period))
    # the plant with the unmodelled effects where one of them is free or the base rig has one
    extended = bool(base.unmodelled) or any(f.split(".")[0] in EFFECTS for f in free)
    base = mark_effects(base, True) if extended else base
    history = unmodelled.history_length(period) if extended else 0
    config = SimConfig(
        control_period=period, valve_mode=valve_mode, unmodelled=extended, **({} if substeps is None else {"substeps": substeps})
    )
    with_p = log.p is not None
    sig_theta, sig_p = _sigmas(base)
    theta_all, u_all, p_all = windows(log, w, history=history)
    n_all = theta_all.shape[0]
    if validate is None:
        held = np.arange(n_all) % holdout_every == holdout_every - 1
        if held.all() or not held.any():
            held = np.zeros(n_all, bool)
            if n_all >= 2:
                held[-1] = True
    else:
        held = np.zeros(n_all, bool)
    train = ~held
    if train.sum() < 1:
        raise IdentifyError("the log is too short for one training window")
    scale = np.array([abs(float(get_path(base, f))) or 1.0 for f in free])
    specs = field_specs(base)
    lo_p = np.array([specs[f].metadata["lo"] for f in free]) / scale
    hi_p = np.array([specs[f].metadata["hi"] for f in free]) / scale
    x0 = np.array([float(get_path(base, f)) for f in free]) / scale
    prob = _Problem(free, scale, base, config, with_p, extended, history)
    nn = prob.n_nuisance()
    k = len(free)
    th_t, u_t = jnp.asarray(theta_all[train]), jnp.asarray(u_all[train])
    p_t = None if p_all is None else jnp.asarray(p_all[train])
    nw = int(train.sum())

    def split(z):
        return z[:k], z[k:].reshape(nw, nn)

    kern = _Kernels(prob, sig_theta, sig_p, period)

    def res(z):
        x, nu = split(jnp.asarray(z))
        return kern.residuals(x, nu, th_t, u_t, p_t).reshape(-1)

    def dense_jac(z):
        jp, jn = (np.asarray(a) for a in kern.jac(*split(jnp.asarray(z)), th_t, u_t, p_t))
        n, r = jp.shape[:2]
        out = np.zeros((n * r, k + n * nn))
        out[:, :k] = jp.reshape(n * r, k)
        for i in range(n):
            out[i * r : (i + 1) * r, k + i * nn : k + (i + 1) * nn] = jn[i]
        return out

    lo_n, hi_n = _nuisance_bounds(nw, extended)
    lo, hi = np.concatenate([lo_p, lo_n]), np.concatenate([hi_p, hi_n])
    evals = {"n": 0, "t0": time.perf_counter()}

    def fun(z):
        r = np.asarray(res(jnp.asarray(z)))
        evals["n"] += 1
        if progress:
            cost = 0.5 * float(r @ r)
            print(
                f"\rfit rig: evaluation {evals['n']}, cost {cost:.6g}, {time.perf_counter() - evals['t0']:.0f} s",
                end="",
                file=sys.stderr,
                flush=True,
            )
        return r

    if progress:
        print(
            f"fit rig: {nw} training windows × {w} periods, {k} parameters + {nw * nn} nuisance; compiling ...",
            file=sys.stderr,
            flush=True,
        )
    # the starting rig's residuals, with its own best nuisance (a fair "before"); the fit starts
    # there, not from the raw window starts, whose pressures a posture-only log can only guess
    nominal_nu = _fit_nuisance_only(kern, x0, th_t, u_t, p_t, period, w)
    z0 = np.concatenate([x0, np.clip(nominal_nu.reshape(-1), lo_n, hi_n)])
    sol = least_squares(
        fun,
        z0,
        jac=dense_jac,
        bounds=(lo, hi),
        method="trf",
        x_scale="jac",
        loss=loss,
        max_nfev=max_nfev,
        xtol=1e-10,
        ftol=FIT_FTOL,
    )
    if progress:
        print(file=sys.stderr)
    z = sol.x
    x, nu = z[:k], z[k:].reshape(nw, nn)
    # least_squares returns the residuals and (for the plain loss) the Jacobian at the solution;
    # a robust loss scales its Jacobian, so the standard errors use the unscaled one
    jm = np.asarray(sol.jac) if loss == "linear" else dense_jac(z)
    r = np.asarray(sol.fun)
    dof = max(r.size - z.size, 1)
    sigma2 = float(r @ r) / dof
    # identifiability: parameter columns with the nuisance directions projected out, relative scale
    rel_unit = np.where(x != 0, np.abs(x), 1.0)
    jp, jn = jm[:, :k] * rel_unit[None, :], jm[:, k:]
    q, _ = np.linalg.qr(jn)
    jp_perp = jp - q @ (q.T @ jp)
    sv, vt = np.linalg.svd(jp_perp, full_matrices=False)[1:]
    # standard errors: the parameters' marginal covariance (nuisance marginalised) is the inverse
    # of the projected information, σ² (J⊥ᵀ J⊥)⁻¹, taken from the SVD of J⊥ rather than a
    # pseudo-inverse of the full JᵀJ (which squares the condition number and gives a dropped
    # direction zero variance: a parameter the log cannot see would look exactly determined).
    # A direction with a singular value below SVD_RCOND of the largest gives its parameters an
    # infinite standard error.
    cov, unseen = _covariance(sv, vt, sigma2)
    cov = cov * np.outer(rel_unit, rel_unit)  # relative changes → the fitted units
    se = np.where(unseen, np.inf, np.sqrt(np.maximum(np.diag(cov), 0.0)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    poor = []
    for s_i, v in zip(sv, vt):
        if s_i < POOR_SINGULAR_RATIO * sv[0]:
            comp = sorted(zip(free, v), key=lambda a: -abs(a[1]))
            poor.append(
                {
                    "singular_value_ratio": float(s_i / sv[0]),
                    "combination": {n_: round(float(c), 4) for n_, c in comp if abs(c) > 0.05},
                }
            )
    params = {f: float(x[j] * scale[j]) for j, f in enumerate(free)}
    stderr = {f: float(se[j] * scale[j]) for j, f in enumerate(free)}
    rel = {f: (stderr[f] / abs(params[f]) if params[f] else math.inf) for f in free}
    determined = [f for f in free if rel[f] < DETERMINED_REL_STDERR]

    # training RMS: fitted rig with its nuisance; starting rig with its own fitted nuisance
    rms_fit = _rms(kern, x, nu, th_t, u_t, p_t, 0)
    rms_nom = _rms(kern, x0, nominal_nu, th_t, u_t, p_t, 0)
    # held-out windows
    if validate is not None:
        th_h, u_h, p_h = windows(validate, w, history=history)
    else:
        th_h, u_h, p_h = theta_all[held], u_all[held], (None if p_all is None else p_all[held])
    heldout, heldout_nu = None, {}
    if th_h.shape[0]:
        warm = max(MIN_WINDOW_PERIODS, int(round(WARMUP_FRACTION * w)))
        th_h, u_h = jnp.asarray(th_h), jnp.asarray(u_h)
        p_h = None if p_h is None else jnp.asarray(p_h)
        scores = {}
        for name, xx in (("fitted", x), ("start", x0)):
            heldout_nu[name] = _fit_nuisance_only(kern, xx, th_h, u_h, p_h, period, warm)
            scores[name] = _rms(kern, xx, heldout_nu[name], th_h, u_h, p_h, warm)
        heldout = {
            "theta_deg": scores["fitted"][0],
            "p_kpa": scores["fitted"][1],
            "start_theta_deg": scores["start"][0],
            "start_p_kpa": scores["start"][1],
            "n_windows": int(th_h.shape[0]),
            "source": validate.source if validate is not None else "held-out windows of the log",
            "warmup_periods": warm,
            # open loop from the logged state over the whole window (needs the logged pressures)
            "open_loop": None
            if p_h is None
            else {
                "theta_deg": _open_loop_rms(kern, x, th_h, u_h, p_h),
                "start_theta_deg": _open_loop_rms(kern, x0, th_h, u_h, p_h),
                "horizon_s": w * period,
            },
        }
    rig = prob.rig_of(jnp.asarray(x))
    e_th, e_p = _errors(kern, x, nu, th_t, u_t, p_t)
    fit_adequacy = adequacy(e_th, e_p, sig_theta, sig_p)
    from .fit import at_bounds

    report = {
        "params": params,
        "start": {f: float(x0[j] * scale[j]) for j, f in enumerate(free)},
        "stderr": stderr,
        "relative_stderr": rel,
        "correlation": [[(float(v) if math.isfinite(v) else None) for v in row] for row in corr],
        "identifiability": {
            "singular_values_relative": [float(s_i / sv[0]) for s_i in sv],
            "determined": determined,
            "undetermined": [f for f in free if f not in determined],
            "poor_singular_ratio": POOR_SINGULAR_RATIO,
            "poorly_determined_directions": poor,
            "rule": f"determined: relative standard error < {DETERMINED_REL_STDERR}; poor direction: singular value "
            f"< {POOR_SINGULAR_RATIO} of the largest (parameters scaled to relative changes, window initial "
            "states projected out)",
        },
        "rms": {"theta_deg": rms_fit[0], "p_kpa": rms_fit[1]},
        "nominal": {"theta_deg": rms_nom[0], "p_kpa": rms_nom[1]},
        "heldout": heldout,
        "adequacy": fit_adequacy,
        "n_windows": int(nw),
        "window_periods": int(w),
        "pressures_logged": bool(with_p),
        "valve_mode": valve_mode,
        "plant": "with the unmodelled effects (docs/model.md §9)" if extended else "the controllers' model structure",
        "sensor_sigma": {"theta_rad": sig_theta, "p_pa": sig_p},
        "converged": bool(sol.success),
        "solver_status": sol.message,
        "nfev": int(sol.nfev),
        "at_bounds": at_bounds(free, x, lo_p, hi_p),
        "seconds": time.perf_counter() - t_start,
    }
    held_out = HeldOutWindows(np.asarray(th_h), np.asarray(u_h), None if p_h is None else np.asarray(p_h), heldout_nu)
    return Identification(report, rig, held_out, prob)


@dataclasses.dataclass(frozen=True)
class HeldOutWindows:
    """The held-out windows an identification scored, for replaying them (:func:`plot_rig_fit`):
    theta (N, W+1, 2) rad, u (N, W + history, 3), p (N, W+1, 3) Pa or None, and ``nuisance``:
    the window initial states fitted for the starting and the fitted rig ("start", "fitted")."""

    theta: np.ndarray
    u: np.ndarray
    p: np.ndarray | None
    nuisance: dict


@dataclasses.dataclass(frozen=True)
class Identification:
    """What :func:`identify` found. report: the numbers ``fit.json`` holds (JSON values only);
    rig: the starting rig with the fitted parameters; windows: the held-out windows
    (:class:`HeldOutWindows`); problem: the fitted problem (the free parameters, their scaling,
    the simulation settings), which replays a window for any parameter vector."""

    report: dict
    rig: Rig
    windows: HeldOutWindows
    problem: _Problem


# ---- synthetic identification logs -------------------------------------------------------------


def synthetic_rig_log(
    true_rig,
    *,
    duration: float = 20.0,
    key: jax.Array,
    model=None,
    dither: float = 0.15,
    with_pressures: bool = True,
    config: SimConfig | None = None,
) -> RigLog:
    """What the rig's own sensors would log while it runs an identification experiment.

    The POARC (on ``model``, default the nominal rig) tracks a slow two-axis sinusoid
    (θx 2°, θy 3°, periods 7 s and 5 s) while a PRBS of ±``dither`` is added to every valve
    command, so the log excites the muscles across pressure and velocity. The log holds what the
    sensors report: posture with the rig's calibration error, angle noise and quantization, the commands, and (if
    ``with_pressures``) the pressures with the pressure sensors' noise and quantization.
    Design your own run the same way: slow posture motion for the static force balance, a dither
    rich in frequencies for the dynamics and the friction, and a range of mean pressures.
    """
    from pamjax import POARC, Sinusoid, default_poarc_gains, nominal_rig, simulate
    from pamjax import sensors as sensor_model

    config = SimConfig() if config is None else config
    model = nominal_rig() if model is None else model
    steps = int(round(duration / config.control_period))
    table = prbs(steps, jax.random.fold_in(key, 1), dither)
    ref = Sinusoid(jnp.deg2rad(jnp.array([2.0, 3.0])), jnp.array([7.0, 5.0]), jnp.zeros(2))
    tr = simulate(
        Dithered(POARC()),
        DitheredGains(default_poarc_gains(), jnp.asarray(table)),
        true_rig,
        ref,
        duration=duration,
        model=model,
        config=config,
        key=jax.random.fold_in(key, 2),
    )
    if bool(tr.diverged):
        raise IdentifyError("the identification run diverged; lower the dither")
    ka, kp = jax.random.split(jax.random.fold_in(key, 3))
    s = true_rig.sensors
    # what the posture sensors read: with their calibration error where the rig has one (§9.5)
    sensed = jax.vmap(lambda th: unmodelled.sensed_posture(th, true_rig.sensor_error))(tr.theta)
    th = np.asarray(sensed) + float(s.angle_noise) * np.asarray(jax.random.normal(ka, tr.theta.shape))
    th = np.asarray(sensor_model.quantize(jnp.asarray(th), s.angle_quantum))
    p = None
    if with_pressures:
        p = np.asarray(tr.p) + float(s.pressure_noise) * np.asarray(jax.random.normal(kp, tr.p.shape))
        p = np.asarray(sensor_model.quantize(jnp.asarray(p), s.pressure_quantum))
    return RigLog(t=np.asarray(tr.t), theta=th, u=np.asarray(tr.u), p=p, source="synthetic")


# ---- outputs --------------------------------------------------------------------------------


def uncertainty_toml(result: dict, inflate: float = 1.0) -> str:
    """An uncertainty set centred on the fit: a normal of the fitted standard error per parameter."""
    lines = [
        "# uncertainty set centred on the identified rig (pamjax fit rig): one normal per fitted",
        "# parameter with its standard error; use with --config rig.toml so the centre is the fit",
        "mismatch = true",
        "",
    ]
    for f, se in result["stderr"].items():
        if not (se > 0 and math.isfinite(se)):
            continue
        lines += [
            "[[param]]",
            f'path = "{f}"',
            'dist = "normal"',
            f"mean = {result['params'][f]!r}",
            f"sigma = {inflate * se!r}",
            f'why = "fitted standard error ({result["relative_stderr"][f]:.2%} relative)"',
            "",
        ]
    return "\n".join(lines)
