"""Fitting the muscle force curve A(l)p + F_r(l) to static force tests.

Models (ε contraction, p gauge pressure in Pa, F tensile force in N; D0 fixed by the user):

* ``tondu`` — the paper's Eq. (2): F = (π D0²/4)[a(1 − kε)² − b] p + c1 ε + c2 ε²,
  a = 3/tan²α0, b = 1/sin²α0; parameters (alpha0, k, c1, c2), written to ``rig.toml`` as
  ``muscle.*`` overrides that every command accepts with ``--config``.
* ``poly`` — an alternative linear in its parameters: F = Σ a_ij εⁱ (p/1e5)ʲ, i ≤ 2, j ≤ 1.

The solver is ``scipy.optimize.least_squares`` (``trf``: a trust-region method that honours the
box bounds, ``x_scale="jac"``) with residuals and exact Jacobians from JAX, each compiled once per
model and data size; the Huber loss is scipy's (``loss="huber"``, ``f_scale`` = δ). Standard
errors and correlations come from σ² (JᵀWJ)⁻¹ at the optimum, W the Huber weights min(1, δ/|r|)
(1 without Huber) and σ² = Σ w r² / (n − p); the held-out RMS from k-fold cross-validation with a
seeded split.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares

from pamjax import compiler
from pamjax import progress as progress_mod
from pamjax.errors import InputError


@dataclasses.dataclass(frozen=True)
class CurveFit:
    """One fit of :func:`fit_force` or :func:`fit_volume`.

    report: what ``fit.json`` holds (model, params, stderr, correlation, RMS and R², held-out RMS,
    convergence, parameters at a bound, data sizes); residuals: prediction − data of the fitted
    points (N for a force fit in the data's order; kPa for a volume fit, training windows in
    order), for the residual plots.
    """

    report: dict
    residuals: np.ndarray

    @property
    def params(self) -> dict[str, float]:
        """Fitted value of each parameter, by name."""
        return self.report["params"]

    @property
    def stderr(self) -> dict[str, float]:
        """Standard error of each parameter, by name."""
        return self.report["stderr"]


@dataclasses.dataclass(frozen=True)
class ForceModel:
    name: str
    names: tuple[str, ...]
    initial: tuple[float, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    predict: Callable  # (params (P,), eps (N,), p (N,), diameter) -> F (N,)


def _tondu(theta, eps, p, diameter):
    alpha0, k, c1, c2 = theta[0], theta[1], theta[2], theta[3]
    a = 3.0 / jnp.tan(alpha0) ** 2
    b = 1.0 / jnp.sin(alpha0) ** 2
    area = jnp.pi * diameter**2 / 4.0 * (a * (1.0 - k * eps) ** 2 - b)
    return area * p + c1 * eps + c2 * eps**2


def _poly(theta, eps, p, diameter):
    del diameter
    q = p / 1e5
    basis = jnp.stack([jnp.ones_like(eps), eps, eps**2, q, eps * q, eps**2 * q], axis=-1)
    return basis @ theta


MODELS = {
    "tondu": ForceModel(
        "tondu", ("alpha0", "k", "c1", "c2"), (0.44, 1.0, 0.0, 0.0), (0.05, 0.5, -1e6, -1e7), (1.2, 2.0, 1e6, 1e7), _tondu
    ),
    "poly": ForceModel("poly", ("a00", "a10", "a20", "a01", "a11", "a21"), (0.0,) * 6, (-math.inf,) * 6, (math.inf,) * 6, _poly),
}


class FitError(InputError):
    """The data cannot support the requested fit (too few points, singular problem)."""


def at_bounds(names, x, lower, upper, rtol: float = 1e-6) -> list[str]:
    """The parameters that ended on (within ``rtol`` of the box width of) a bound: the fit did not
    determine them, the box did."""
    x, lo, hi = (np.asarray(v, float) for v in (x, lower, upper))
    width = np.where(np.isfinite(hi - lo), hi - lo, np.maximum(np.abs(x), 1.0))
    hit = (np.abs(x - lo) <= rtol * width) | (np.abs(hi - x) <= rtol * width)
    return [n for n, h in zip(names, hit) if h]


LSQ_TOL = 1e-10  # ftol, xtol and gtol of least_squares: far below the data's noise, reached in ~10 iterations


def solve_least_squares(
    residual, jacobian, x0, lower, upper, *, huber: float | None = None, max_nfev: int | None = None, on_jacobian=None
):
    """``scipy.optimize.least_squares`` (trf, bounds) on JAX callables; returns (x, J at x, converged).

    ``residual``, ``jacobian``: jitted functions of x (JAX arrays in, JAX arrays out); J is the
    Jacobian of the plain residual (the standard errors weight it themselves). ``converged`` is
    scipy's success by one of its tolerances, not by running out of evaluations.
    ``on_jacobian``: called with no argument after each Jacobian (one per solver iteration), for progress.
    """

    def jac(x):
        out = np.asarray(jacobian(jnp.asarray(x)))
        if on_jacobian is not None:
            on_jacobian()
        return out

    sol = least_squares(
        lambda x: np.asarray(residual(jnp.asarray(x))),
        np.clip(np.asarray(x0, float), lower, upper),
        jac=jac,
        bounds=(np.asarray(lower, float), np.asarray(upper, float)),
        method="trf",
        x_scale="jac",
        loss="linear" if huber is None else "huber",
        f_scale=1.0 if huber is None else float(huber),
        ftol=LSQ_TOL,
        xtol=LSQ_TOL,
        gtol=LSQ_TOL,
        max_nfev=max_nfev,
    )
    x = jnp.asarray(sol.x)
    return x, jacobian(x), bool(sol.status > 0)


def _huber_weights(r, delta):
    a = np.abs(np.asarray(r))
    return np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-300))


@functools.cache
def _force_functions(model: str):
    """(residual, Jacobian) of a force model, jitted once: (θ, ε, p, F, D0) → r = F̂ − F, ∂r/∂θ."""
    predict = MODELS[model].predict
    res = lambda th, e, q, f, d: predict(th, e, q, d) - f
    return compiler.jit(res), compiler.jit(jax.jacfwd(res))


def fit_force(
    eps,
    p,
    force,
    *,
    model: str = "tondu",
    diameter: float = 0.04,
    huber: float | None = None,
    folds: int = 5,
    seed: int = 0,
    progress: bool = False,
) -> CurveFit:
    """Fit ``model`` to the data (a :class:`CurveFit`).
    ``progress``: a bar over the fits (the whole data, then each fold of the held-out score)."""

    m = MODELS[model]
    eps, p, force = (jnp.asarray(np.asarray(a, float)) for a in (eps, p, force))
    n, k = int(eps.size), len(m.names)
    if n <= k:
        raise FitError(f"{n} points cannot determine the {k} parameters of model {model!r}; need at least {k + 1}")

    res_fn, jac_fn = _force_functions(model)

    def solve(idx):
        e, q, f = eps[idx], p[idx], force[idx]
        x, jm, ok = solve_least_squares(
            lambda th: res_fn(th, e, q, f, diameter),
            lambda th: jac_fn(th, e, q, f, diameter),
            m.initial,
            m.lower,
            m.upper,
            huber=huber,
        )
        w = None if huber is None else jnp.asarray(_huber_weights(res_fn(x, e, q, f, diameter), huber))
        return x, jm, w, ok

    idx_all = np.arange(n)
    n_folds = max(2, min(folds, n))
    bar = progress_mod.bar(1 + n_folds, "fit force", "fits", enabled=progress)
    x, jm, w, ok = solve(idx_all)
    bar.update(1)
    r = np.asarray(m.predict(x, eps, p, diameter) - force)
    wv = np.ones(n) if w is None else np.asarray(w)
    jw = np.asarray(jm) * wv[:, None]
    dof = n - k
    sigma2 = float(np.sum(wv * r**2) / dof)
    info = jw.T @ np.asarray(jm)
    if np.linalg.cond(info) > 1e14:
        raise FitError(f"the data do not determine the parameters of model {model!r} (singular information matrix)")
    cov = sigma2 * np.linalg.inv(info)
    se = np.sqrt(np.diag(cov))
    corr = cov / np.outer(se, se)
    rss = float(np.sum(r**2))
    tss = float(np.sum((np.asarray(force) - np.asarray(force).mean()) ** 2))

    # k-fold held-out RMS with a seeded split
    rng = np.random.default_rng(seed)
    fold_of = rng.permutation(n) % n_folds
    held = np.empty(n)
    for fidx in range(int(fold_of.max()) + 1):
        test, train = idx_all[fold_of == fidx], idx_all[fold_of != fidx]
        if train.size <= k:
            raise FitError(f"{folds}-fold cross-validation leaves {train.size} training points for {k} parameters")
        xf, *_ = solve(train)
        bar.update(1)
        held[test] = np.asarray(m.predict(xf, eps[test], p[test], diameter) - force[test])

    bar.close()
    report = {
        "model": model,
        "params": dict(zip(m.names, map(float, x))),
        "stderr": dict(zip(m.names, map(float, se))),
        "correlation": [[float(v) for v in row] for row in corr],
        "rms_n": float(np.sqrt(np.mean(r**2))),
        "max_abs_n": float(np.max(np.abs(r))),
        "r2": 1.0 - rss / tss if tss > 0 else float("nan"),
        "heldout_rms_n": float(np.sqrt(np.mean(held**2))),
        "folds": int(fold_of.max()) + 1,
        "n": n,
        "diameter_m": float(diameter),
        "huber_delta_n": huber,
        "converged": bool(ok),
        "at_bounds": at_bounds(m.names, x, m.lower, m.upper),
    }
    return CurveFit(report, r)


def rig_overrides(fit: CurveFit) -> dict[str, float]:
    """``muscle.*`` overrides of a ``tondu`` force fit (for ``rig.toml``)."""
    if fit.report["model"] != "tondu":
        return {}
    prm = fit.params
    return {
        "muscle.diameter": fit.report["diameter_m"],
        "muscle.alpha0": prm["alpha0"],
        "muscle.k": prm["k"],
        "muscle.c1": prm["c1"],
        "muscle.c2": prm["c2"],
    }


def write_rig_toml(path, overrides: dict[str, float], comment: str) -> None:
    tables: dict[str, dict[str, float]] = {}
    for k, v in overrides.items():
        t, name = k.split(".", 1)
        tables.setdefault(t, {})[name] = v
    with open(path, "w") as fh:
        for line in comment.splitlines():
            fh.write(f"# {line}\n")
        for t, vals in tables.items():
            fh.write(f"\n[{t}]\n")
            for name, v in vals.items():
                fh.write(f"{name} = {v!r}\n")


def plot_force_fit(path, eps, p, force, result: CurveFit) -> None:
    import matplotlib.pyplot as plt

    fit = result.report
    m = MODELS[fit["model"]]
    theta = jnp.asarray([fit["params"][k] for k in m.names])
    eps, p, force = map(np.asarray, (eps, p, force))
    r = result.residuals
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2))
    grid = np.linspace(eps.min(), eps.max(), 100)
    for level in np.unique(p):
        sel = p == level
        (line,) = ax[0].plot(eps[sel], force[sel], "o", ms=4, label=f"{level / 1e3:.0f} kPa")
        ax[0].plot(
            grid,
            np.asarray(m.predict(theta, jnp.asarray(grid), jnp.full_like(jnp.asarray(grid), level), fit["diameter_m"])),
            "-",
            color=line.get_color(),
            lw=1,
        )
    ax[0].set_xlabel("contraction ε"), ax[0].set_ylabel("force (N)")
    ax[0].set_title(f"{fit['model']} fit: RMS {fit['rms_n']:.1f} N, held-out {fit['heldout_rms_n']:.1f} N")
    ax[0].legend(fontsize=7)
    ax[1].scatter(eps, r, c=p / 1e3, s=12)
    ax[1].set_xlabel("contraction ε"), ax[1].set_ylabel("residual (N)")
    sc = ax[2].scatter(p / 1e3, r, c=eps, s=12)
    ax[2].set_xlabel("pressure (kPa)"), ax[2].set_ylabel("residual (N)")
    fig.colorbar(sc, ax=ax[2], label="ε")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def synthetic_force_log(rig, eps, pressures, *, noise_n: float = 0.0, key=None):
    """Static force points from the simulator's own force model (ground truth = ``rig.muscle``);
    with ``noise_n`` > 0, plus Gaussian noise of that standard deviation (N) drawn from ``key``."""
    from pamjax import muscle

    eg, pg = np.meshgrid(np.asarray(eps, float), np.asarray(pressures, float), indexing="ij")
    eg, pg = eg.ravel(), pg.ravel()
    f = np.asarray(muscle.static_force(jnp.asarray(eg) * rig.muscle.rest_length, jnp.asarray(pg), rig.muscle))
    if noise_n:
        if key is None:
            raise ValueError("synthetic_force_log: noise_n > 0 needs a key (jax.random.PRNGKey)")
        f = f + noise_n * np.asarray(jax.random.normal(key, f.shape))
    return eg, pg, f


# ---- volume curve from pressure transients ------------------------------------------------------

VOLUME_FREE = {
    "muscle.volume_scale": (0.2, 5.0),
    "muscle.volume_curvature": (-50.0, 50.0),
    "muscle.dead_volume": (0.0, 1e-3),
    "valve.conductance": (1e-10, 1e-6),
    "gas.lambda_a": (1.0, 1.67),
}
VOLUME_DEFAULT = ("muscle.volume_scale", "muscle.volume_curvature", "muscle.dead_volume")


def _pressure_period(rig, p, l0, l1, u, config):
    """One control period of Eq. (5) for one muscle along the logged length (linear in the period)."""
    from pamjax import integrators, muscle, pneumatics, valve_schedule

    period = config.control_period
    seg_len, open_in, open_out = valve_schedule.segments(jnp.full(3, u), rig, config)
    l_dot = (l1 - l0) / period

    def seg(carry, inp):
        dt, oi, oo = inp

        def rhs(state):  # time rides along as a state with ṫ = 1 (the length is linear in t)
            q, t = state
            v, dv = muscle.volume_and_slope(l0 + l_dot * t, rig.muscle)
            return pneumatics.pressure_rate(q, v, dv * l_dot, oi, oo, rig.valve, rig.gas), jnp.ones_like(t)

        return integrators.rk4_step(rhs, carry, dt), None

    (p, _), _ = jax.lax.scan(seg, (p, jnp.zeros_like(p)), (seg_len, open_in[:, 0], open_out[:, 0]))
    return p


def _shoot(rig, windows, config):
    """Predicted pressures (W, S) of each window, each started from its measured first pressure."""
    l, p, u = windows  # (W, S+1), (W, S+1), (W, S)

    def one(lw, pw, uw):
        def body(q, k):
            q = _pressure_period(rig, q, lw[k], lw[k + 1], uw[k], config)
            return q, q

        _, pred = jax.lax.scan(body, pw[0], jnp.arange(uw.shape[0]))
        return pred

    return jax.vmap(one)(l, p, u)


def _windows(log, segment: int):
    """Cut (T, 3) series into windows of ``segment`` periods per muscle: (W, S+1) arrays."""
    t, l, p, u = log["t"], log["l"], log["p"], log["u"]
    n = (t.size - 1) // segment
    if n < 1:
        raise FitError(f"the log has {t.size} samples; one segment needs {segment + 1}")
    ls, ps, us = [], [], []
    for i in range(3):
        for w in range(n):
            a = w * segment
            ls.append(l[a : a + segment + 1, i])
            ps.append(p[a : a + segment + 1, i])
            us.append(u[a : a + segment, i])
    return np.array(ls), np.array(ps), np.array(us)


def fit_volume(
    log: dict,
    base,
    *,
    free=VOLUME_DEFAULT,
    segment: int = 20,
    valve_mode: str = "pwm",
    holdout_every: int = 5,
    progress: bool = False,
) -> CurveFit:
    """Fit the volume curve (and optionally conductance, λa) by multiple shooting of Eq. (5).

    The log's lengths and commands drive each muscle's pressure ODE over windows of ``segment``
    control periods. Each window's initial pressure is a nuisance parameter fitted with the rest
    (starting it at the *measured* pressure would put the sensor noise into the initial state and
    bias the fit: errors in variables). LM fits ``free`` and the initial pressures to all measured
    pressures of the training windows; every ``holdout_every``-th window is held out and predicted
    from its measured first pressure for ``heldout_rms_kpa``.
    """
    from pamjax.params import get_path, set_path
    from pamjax.plant import SimConfig, control_period_problem

    for name in free:
        if name not in VOLUME_FREE:
            raise FitError(f"cannot fit {name!r}; choose from {', '.join(VOLUME_FREE)}")
    dt = np.diff(log["t"])
    period = float(np.median(dt))
    if np.max(np.abs(dt - period)) > 1e-6 * period + 1e-9:
        raise FitError("the log's sampling is not uniform; volume fitting needs one sample per control period")
    if problem := control_period_problem(period, "the log"):
        raise FitError(problem)
    config = SimConfig(control_period=period, valve_mode=valve_mode)
    l, p, u = _windows(log, segment)
    idx = np.arange(l.shape[0])
    held = idx % holdout_every == holdout_every - 1
    train = ~held
    k = len(free)
    if train.sum() * segment <= k:
        raise FitError(f"{train.sum() * segment} pressure samples cannot determine {k} parameters")
    scale = np.array([abs(float(get_path(base, f))) or 1.0 for f in free])  # fit in units of the nominal value

    def rig_of(x):
        r = base
        for j, name in enumerate(free):
            r = set_path(r, name, x[j] * scale[j])
        return r

    lt, pt, ut = (jnp.asarray(a[train]) for a in (l, p, u))
    n_win = int(train.sum())

    def residual(z):  # z = [params / scale (k), initial pressures in kPa (W)]
        p_start = z[k:] * 1e3
        pred = _shoot(rig_of(z[:k]), (lt, pt.at[:, 0].set(p_start), ut), config)
        return jnp.concatenate([((pred - pt[:, 1:]) / 1e3).reshape(-1), (p_start - pt[:, 0]) / 1e3])

    def jacobian(z):
        # columns of the k parameters by forward mode; the initial pressures each touch only their
        # own window, so one jvp with an all-ones tangent gives every window's column at once
        jp = jax.jacfwd(lambda q: residual(jnp.concatenate([q, z[k:]])))(z[:k])
        _, jd = jax.jvp(lambda q: residual(jnp.concatenate([z[:k], q])), (z[k:],), (jnp.ones(n_win),))
        rows_pred = jd[: n_win * segment].reshape(n_win, segment)
        block = jnp.zeros((n_win, segment, n_win)).at[jnp.arange(n_win), :, jnp.arange(n_win)].set(rows_pred)
        return jnp.concatenate(
            [jp, jnp.concatenate([block.reshape(n_win * segment, n_win), jnp.diag(jd[n_win * segment :])], 0)], 1
        )

    lo = np.concatenate([np.array([VOLUME_FREE[f][0] for f in free]) / scale, np.full(n_win, -101.325)])
    hi = np.concatenate([np.array([VOLUME_FREE[f][1] for f in free]) / scale, np.full(n_win, 2e3)])
    z0 = np.concatenate([np.array([float(get_path(base, f)) for f in free]) / scale, np.asarray(pt[:, 0]) / 1e3])
    # the Jacobian is exact and built blockwise above (scipy's jac_sparsity only serves its finite
    # differences); a few hundred columns at most, so trf's dense solver is the right one
    # a bar over the solver's iterations (at most max_nfev; it stops early when it converges)
    max_nfev = 50
    bar = progress_mod.bar(max_nfev, "fit volume (the first iteration compiles)", "iterations", enabled=progress)

    def tick():
        bar.set_description("fit volume", refresh=False)
        bar.update(1)

    z, jm, ok = solve_least_squares(
        compiler.jit(residual), compiler.jit(jacobian), z0, lo, hi, max_nfev=max_nfev, on_jacobian=tick
    )
    bar.close()
    r = np.asarray(residual(z))
    n = r.size
    sigma2 = float(np.sum(r**2) / (n - k - n_win))
    jm = np.asarray(jm)
    info = jm.T @ jm
    if np.linalg.cond(info) > 1e14:
        raise FitError(
            "the log does not determine the chosen volume parameters (singular information matrix); "
            "fix some with --free or log larger pressure transients"
        )
    cov = (sigma2 * np.linalg.inv(info))[:k, :k]
    sd = np.sqrt(np.diag(cov))
    corr = cov / np.outer(sd, sd)
    x = np.asarray(z[:k])
    if held.any():
        win = tuple(jnp.asarray(a[held]) for a in (l, p, u))
        rh = np.asarray((_shoot(rig_of(jnp.asarray(x)), win, config) - win[1][:, 1:]) / 1e3).reshape(-1)
    else:
        rh = np.array([np.nan])
    r_pred = r[: n_win * segment]
    meas = np.asarray(pt[:, 1:]).reshape(-1) / 1e3
    report = {
        "model": "chou-hannaford × scale (1 + curvature ε²) + dead volume",
        "params": {f: float(x[j] * scale[j]) for j, f in enumerate(free)},
        "stderr": {f: float(sd[j] * scale[j]) for j, f in enumerate(free)},
        "correlation": [[float(v) for v in row] for row in corr],
        "rms_kpa": float(np.sqrt(np.mean(r_pred**2))),
        "r2": float(1 - np.sum(r_pred**2) / np.sum((meas - meas.mean()) ** 2)),
        "heldout_rms_kpa": float(np.sqrt(np.mean(rh**2))),
        "n": int(r_pred.size),
        "windows": int(l.shape[0]),
        "segment_periods": segment,
        "valve_mode": valve_mode,
        "converged": bool(ok),
        "at_bounds": at_bounds(list(free), np.asarray(z[:k]), lo[:k], hi[:k]),
    }
    return CurveFit(report, r_pred)


def identification_commands(steps: int, period: float, key) -> np.ndarray:
    """Open-loop valve pattern for identification: random holds of inlet, exhaust and closed."""
    levels = np.array([-0.8, -0.4, 0.0, 0.4, 0.8])
    hold = max(1, int(round(0.1 / period)))
    k = np.asarray(jax.random.randint(key, ((steps + hold - 1) // hold, 3), 0, levels.size))
    return np.repeat(levels[k], hold, axis=0)[:steps]


def synthetic_volume_log(rig, *, key: jax.Array, duration: float = 6.0, moving: bool = True, pressure_noise: float = 0.0):
    """A time-series log with known ground truth ``rig``: open-loop identification commands drawn
    from ``key`` (as are the sensor and ``pressure_noise`` streams).

    ``moving=False`` approximates a fixed posture: open-loop valves cannot hold the platform still,
    so that case uses a 50× larger inertia, which keeps it nearly still over the log.
    """
    from pamjax import OpenLoop, OpenLoopGains, Sinusoid, simulate
    from pamjax.params import set_path
    from pamjax.plant import SimConfig

    config = SimConfig()
    steps = int(round(duration / config.control_period))
    cmds = identification_commands(steps, config.control_period, key)
    plant = (
        rig
        if moving
        else set_path(set_path(rig, "body.inertia_xx", 50 * rig.body.inertia_xx), "body.inertia_yy", 50 * rig.body.inertia_yy)
    )
    hold = Sinusoid(jnp.zeros(2), 1.0, jnp.zeros(2))  # open loop ignores the reference; θ_d ≡ 0
    tr = simulate(
        OpenLoop(),
        OpenLoopGains(jnp.asarray(cmds)),
        plant,
        hold,
        duration=duration,
        config=config,
        key=jax.random.fold_in(key, 1),
    )
    p = np.asarray(tr.p)
    if pressure_noise:
        p = p + pressure_noise * np.asarray(jax.random.normal(jax.random.fold_in(key, 2), p.shape))
    return {"t": np.asarray(tr.t), "l": np.asarray(tr.l), "p": p, "u": np.asarray(tr.u), "diverged": bool(tr.diverged)}


def plot_volume_fit(path, result: CurveFit) -> None:
    import matplotlib.pyplot as plt

    fit, r = result.report, result.residuals
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(r, lw=0.5)
    ax[0].set_xlabel("sample (training windows, in order)"), ax[0].set_ylabel("pressure residual (kPa)")
    ax[0].set_title(f"volume fit: RMS {fit['rms_kpa']:.3g} kPa, held-out {fit['heldout_rms_kpa']:.3g} kPa")
    ax[1].hist(r, bins=60)
    ax[1].set_xlabel("residual (kPa)")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
