"""Fitting the muscle force curve A(l)p + F_r(l) to static force tests.

Models (ε contraction, p gauge pressure in Pa, F tensile force in N; D0 fixed by the user):

* ``tondu`` — the paper's Eq. (2): F = (π D0²/4)[a(1 − kε)² − b] p + c1 ε + c2 ε²,
  a = 3/tan²α0, b = 1/sin²α0; parameters (alpha0, k, c1, c2), written to ``rig.toml`` as
  ``muscle.*`` overrides that every command accepts with ``--config``.
* ``poly`` — an alternative linear in its parameters: F = Σ a_ij εⁱ (p/1e5)ʲ, i ≤ 2, j ≤ 1.

The solver is Levenberg–Marquardt in JAX (Jacobian by ``jax.jacfwd``, Marquardt's diagonal
scaling, box bounds by projection), with an optional Huber loss by iteratively reweighted
least squares. Standard errors and correlations come from σ² (JᵀWJ)⁻¹ at the optimum with
σ² = Σ w r² / (n − p); the held-out RMS from k-fold cross-validation with a seeded split.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np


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
    "tondu": ForceModel("tondu", ("alpha0", "k", "c1", "c2"), (0.44, 1.0, 0.0, 0.0),
                        (0.05, 0.5, -1e6, -1e7), (1.2, 2.0, 1e6, 1e7), _tondu),
    "poly": ForceModel("poly", ("a00", "a10", "a20", "a01", "a11", "a21"), (0.0,) * 6,
                       (-math.inf,) * 6, (math.inf,) * 6, _poly),
}


class FitError(ValueError):
    """The data cannot support the requested fit (too few points, singular problem)."""


def levenberg_marquardt(residual, x0, lower, upper, *, weights=None, iterations=200, tol=1e-12):
    """Minimise Σ w r(x)² with LM; returns (x, J at x, converged flag)."""
    x = jnp.asarray(x0, float)
    lower, upper = jnp.asarray(lower, float), jnp.asarray(upper, float)
    w = None if weights is None else jnp.asarray(weights)
    jac = jax.jit(jax.jacfwd(residual))
    res = jax.jit(residual)
    lam = 1e-3
    r = res(x)
    cost = float(jnp.sum(r**2 if w is None else w * r**2))
    converged = False
    for _ in range(iterations):
        jm = jac(x)
        jw = jm if w is None else jm * w[:, None]
        g = jw.T @ r
        h = jw.T @ jm
        d = jnp.diag(h)
        d = jnp.where(d > 0, d, 1.0)
        while True:
            step = jnp.linalg.solve(h + lam * jnp.diag(d), -g)
            x_new = jnp.clip(x + step, lower, upper)
            r_new = res(x_new)
            c_new = float(jnp.sum(r_new**2 if w is None else w * r_new**2))
            if np.isfinite(c_new) and c_new <= cost:
                lam = max(lam / 3.0, 1e-12)
                break
            lam *= 4.0
            if lam > 1e12:
                return x, jac(x), converged
        rel = (cost - c_new) / max(cost, 1e-300)
        x, r, cost = x_new, r_new, c_new
        if rel < tol or float(jnp.max(jnp.abs(step))) < 1e-14 * (1 + float(jnp.max(jnp.abs(x)))):
            converged = True
            break
    return x, jac(x), converged


def _huber_weights(r, delta):
    a = np.abs(np.asarray(r))
    return np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-300))


def fit_force(eps, p, force, *, model: str = "tondu", diameter: float = 0.04, huber: float | None = None,
              folds: int = 5, seed: int = 0) -> dict:
    """Fit ``model`` to the data; returns the ``fit.json`` dictionary plus arrays for plots."""
    m = MODELS[model]
    eps, p, force = (jnp.asarray(np.asarray(a, float)) for a in (eps, p, force))
    n, k = int(eps.size), len(m.names)
    if n <= k:
        raise FitError(f"{n} points cannot determine the {k} parameters of model {model!r}; need at least {k + 1}")

    def solve(idx):
        e, q, f = eps[idx], p[idx], force[idx]
        resid = lambda th: m.predict(th, e, q, diameter) - f
        x0 = jnp.asarray(m.initial, float)
        w = None
        x, jm, ok = levenberg_marquardt(resid, x0, m.lower, m.upper)
        if huber is not None:
            for _ in range(20):  # IRLS
                w = jnp.asarray(_huber_weights(resid(x), huber))
                x_new, jm, ok = levenberg_marquardt(resid, x, m.lower, m.upper, weights=w)
                if float(jnp.max(jnp.abs(x_new - x) / (1 + jnp.abs(x)))) < 1e-10:
                    x = x_new
                    break
                x = x_new
        return x, jm, w, ok

    idx_all = np.arange(n)
    x, jm, w, ok = solve(idx_all)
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
    fold_of = rng.permutation(n) % max(2, min(folds, n))
    held = np.empty(n)
    for fidx in range(int(fold_of.max()) + 1):
        test, train = idx_all[fold_of == fidx], idx_all[fold_of != fidx]
        if train.size <= k:
            raise FitError(f"{folds}-fold cross-validation leaves {train.size} training points for {k} parameters")
        xf, *_ = solve(train)
        held[test] = np.asarray(m.predict(xf, eps[test], p[test], diameter) - force[test])

    return {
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
        "_residuals": r,
    }


def rig_overrides(fit: dict) -> dict[str, float]:
    """``muscle.*`` overrides of a ``tondu`` fit (for ``rig.toml``)."""
    if fit["model"] != "tondu":
        return {}
    prm = fit["params"]
    return {"muscle.diameter": fit["diameter_m"], "muscle.alpha0": prm["alpha0"], "muscle.k": prm["k"],
            "muscle.c1": prm["c1"], "muscle.c2": prm["c2"]}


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


def plot_force_fit(path, eps, p, force, fit: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = MODELS[fit["model"]]
    theta = jnp.asarray([fit["params"][k] for k in m.names])
    eps, p, force = map(np.asarray, (eps, p, force))
    r = fit["_residuals"]
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2))
    grid = np.linspace(eps.min(), eps.max(), 100)
    for level in np.unique(p):
        sel = p == level
        line, = ax[0].plot(eps[sel], force[sel], "o", ms=4, label=f"{level / 1e3:.0f} kPa")
        ax[0].plot(grid, np.asarray(m.predict(theta, jnp.asarray(grid), jnp.full_like(jnp.asarray(grid), level), fit["diameter_m"])),
                   "-", color=line.get_color(), lw=1)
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
    """Static force points from the simulator's own force model (ground truth = ``rig.muscle``)."""
    from pamjax import muscle

    eg, pg = np.meshgrid(np.asarray(eps, float), np.asarray(pressures, float), indexing="ij")
    eg, pg = eg.ravel(), pg.ravel()
    f = np.asarray(muscle.static_force(jnp.asarray(eg) * rig.muscle.rest_length, jnp.asarray(pg), rig.muscle))
    if noise_n:
        key = jax.random.PRNGKey(0) if key is None else key
        f = f + noise_n * np.asarray(jax.random.normal(key, f.shape))
    return eg, pg, f
