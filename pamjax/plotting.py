"""Plots of a trace, written to files.

No backend is chosen here: the ``pamjax`` command selects Agg (files only, no screen needed),
and in a notebook the figures use whatever backend the notebook set up.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from .controllers.common import pressure_estimate
from .params import set_path


def plot_trace(trace, path, title: str = "") -> None:
    """Posture vs reference, tracking error, pressures (true and estimated), commands."""
    t = np.asarray(trace.t)
    th, ref = np.rad2deg(np.asarray(trace.theta)), np.rad2deg(np.asarray(trace.theta_ref))
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    for j, name in enumerate("xy"):
        ax[0].plot(t, th[:, j], label=f"θ{name}")
        ax[0].plot(t, ref[:, j], "--", label=f"θ{name} ref")
        ax[1].plot(t, th[:, j] - ref[:, j], label=f"e{name}")
    ax[0].set_ylabel("posture (deg)")
    ax[1].set_ylabel("error (deg)")
    p = np.asarray(trace.p) / 1e3
    p_hat = pressure_estimate(trace.diagnostics)
    for i in range(3):
        (line,) = ax[2].plot(t, p[:, i], label=f"p{i + 1}")
        if p_hat is not None:
            ax[2].plot(t, np.asarray(p_hat)[:, i] / 1e3, ":", color=line.get_color(), label=f"p̂{i + 1}")
        ax[3].plot(t, np.asarray(trace.u)[:, i], lw=0.6, label=f"u{i + 1}")
    ax[2].set_ylabel("pressure (kPa)")
    ax[3].set_ylabel("command u")
    ax[3].set_xlabel("t (s)")
    if bool(np.asarray(trace.diverged)):
        for a in ax:
            a.axvline(float(np.asarray(trace.diverged_time)), color="r", lw=1)
        title += f" — DIVERGED at {float(np.asarray(trace.diverged_time)):.3f} s"
    for a in ax:
        a.legend(loc="upper right", fontsize=7, ncol=6)
        a.grid(alpha=0.3)
    ax[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _top(x) -> float:
    """Where the diverged samples are drawn: at the largest finite value, or 1 where there is none."""
    x = np.asarray(x, float)
    return float(np.max(x[np.isfinite(x)])) if np.isfinite(x).any() else 1.0


def plot_sweep(cols: dict, values, paths, diverged, out_dir, rank: dict) -> None:
    """Histograms of the metrics, metric vs each parameter, and the sensitivity ranking."""
    from pathlib import Path

    out_dir = Path(out_dir)
    ok = ~np.asarray(diverged, bool)
    names = [n for n in cols if np.any(np.isfinite(cols[n][ok]))]
    ncol = 3
    nrow = max(1, int(np.ceil(len(names) / ncol)))  # a run where every rollout diverged still gets its figure
    fig, ax = plt.subplots(nrow, ncol, figsize=(11, 2.6 * nrow), squeeze=False)
    if not names:
        ax[0, 1].text(0.5, 0.5, "every rollout diverged: no metric to show", ha="center", va="center")
    for a, n in zip(ax.flat, names):
        x = cols[n][ok]
        a.hist(x[np.isfinite(x)], bins=40, color="tab:blue", alpha=0.8)
        a.set_title(n, fontsize=9)
        a.grid(alpha=0.3)
    for a in list(ax.flat)[len(names) :]:
        a.axis("off")
    fig.suptitle(f"metric histograms ({ok.sum()} of {ok.size} samples; {ok.size - ok.sum()} diverged)")
    fig.tight_layout()
    fig.savefig(out_dir / "histograms.png", dpi=100)
    plt.close(fig)

    target = "cost_deg2"
    ncol = 4
    nrow = max(1, int(np.ceil(len(paths) / ncol)))
    fig, ax = plt.subplots(nrow, ncol, figsize=(12, 2.4 * nrow), squeeze=False)
    for j, (a, p) in enumerate(zip(ax.flat, paths)):
        a.scatter(values[ok, j], cols[target][ok], s=3, alpha=0.5)
        if (~ok).any():
            a.scatter(values[~ok, j], np.full((~ok).sum(), _top(cols[target][ok])), s=8, c="r", marker="x")
        a.set_title(f"{p} (ρ={rank.get(p, float('nan')):+.2f})", fontsize=8)
        a.tick_params(labelsize=7)
    for a in list(ax.flat)[len(paths) :]:
        a.axis("off")
    fig.suptitle(f"{target} vs each parameter (red x: diverged)")
    fig.tight_layout()
    fig.savefig(out_dir / "metric_vs_params.png", dpi=100)
    plt.close(fig)

    order = sorted(rank, key=lambda k: -abs(rank[k]) if np.isfinite(rank[k]) else 0)
    fig, a = plt.subplots(figsize=(8, 0.3 * len(order) + 1.5))
    vals = [rank[k] for k in order]
    a.barh(range(len(order)), vals, color=["tab:red" if v > 0 else "tab:blue" for v in vals])
    a.set_yticks(range(len(order)), order, fontsize=8)
    a.invert_yaxis()
    a.set_xlabel(f"Spearman rank correlation with {target}")
    a.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    fig.savefig(out_dir / "sensitivity_ranking.png", dpi=100)
    plt.close(fig)


def plot_tuning(out_dir, history, before_costs, after_costs, names=()) -> None:
    """Cost vs step; the gradient norm vs step (or, without gradients — CMA-ES — each gain
    relative to its first iterate); held-out cost distribution before and after.

    ``history``: the optimiser's :class:`pamjax.tuning.result.History`."""
    from pathlib import Path

    h = history
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    gradients = len(h) and np.isfinite(h.grad_norm).any()
    if len(h):
        ax[0].plot(h.step + 1, h.cost)
    if gradients:
        ax[1].semilogy(h.step + 1, np.maximum(h.grad_norm, 1e-300))
        ax[1].set_ylabel("|gradient|")
    elif len(h):  # the search's mean, gain by gain
        rel = np.exp(h.log_gains - h.log_gains[:1])
        for j in range(rel.shape[1]):
            ax[1].semilogy(h.step + 1, rel[:, j], label=names[j] if j < len(names) else f"gain {j}")
        ax[1].set_ylabel("gain / first iterate")
        ax[1].legend(fontsize=7, ncol=2)
    ax[0].set_xlabel("step"), ax[0].set_ylabel("minibatch objective")
    ax[1].set_xlabel("step")
    bins = np.linspace(0, max(np.nanmax(before_costs), np.nanmax(after_costs)), 30)
    ax[2].hist(before_costs, bins=bins, alpha=0.6, label="before")
    ax[2].hist(after_costs, bins=bins, alpha=0.6, label="after")
    ax[2].set_xlabel("held-out objective (exact path)"), ax[2].legend()
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(Path(out_dir) / "tuning.png", dpi=110)
    plt.close(fig)


def plot_rig_fit(path, fit, base) -> None:
    """Held-out windows before and after (posture, and pressures when logged), the fitted force
    curves with ±2σ bands from the parameters' covariance, and what moved. ``fit``: a
    :class:`pamjax.tuning.identify.Identification`; ``base``: the rig the fit started from."""
    import matplotlib.pyplot as plt

    from pamjax import muscle as muscle_model

    result, prob, wins = fit.report, fit.problem, fit.windows
    fig, ax = plt.subplots(2, 3, figsize=(16, 8))
    n_show = min(3, wins.theta.shape[0])
    t = np.arange(wins.theta.shape[1]) * prob.config.control_period
    for label, xx, style, colour in (
        ("start", np.array([result["start"][f] for f in prob.free]) / prob.scale, "--", "C0"),
        ("fitted", np.array([result["params"][f] for f in prob.free]) / prob.scale, "-", "C3"),
    ):
        if n_show == 0:
            break
        th, u = jnp.asarray(wins.theta[:n_show]), jnp.asarray(wins.u[:n_show])
        p = None if wins.p is None else jnp.asarray(wins.p[:n_show])
        nu = np.asarray(wins.nuisance[label])[:n_show]  # the initial states identify() fitted for the score
        rig = prob.rig_of(jnp.asarray(xx))
        for i in range(n_show):
            pred, pp = prob.run(rig, jnp.asarray(nu[i]), th[i], u[i])[:2]
            for a in (0, 1):
                ax[0, a].plot(
                    t[1:] + i * t[-1],
                    np.rad2deg(np.asarray(pred[:, a])),
                    style,
                    color=colour,
                    lw=1,
                    label=label if i == 0 else None,
                )
            if p is not None:
                ax[0, 2].plot(
                    t[1:] + i * t[-1], np.asarray(pp[:, 0]) / 1e3, style, color=colour, lw=1, label=label if i == 0 else None
                )
    for i in range(n_show):
        for a in (0, 1):
            ax[0, a].plot(t + i * t[-1], np.rad2deg(wins.theta[i, :, a]), "k.", ms=1.5, label="logged" if i == 0 else None)
        if wins.p is not None:
            ax[0, 2].plot(t + i * t[-1], wins.p[i, :, 0] / 1e3, "k.", ms=1.5, label="logged" if i == 0 else None)
    for a, name in ((0, "θx (deg)"), (1, "θy (deg)"), (2, "p1 (kPa)")):
        ax[0, a].set_title(f"held-out windows: {name}")
        ax[0, a].set_xlabel("time within the shown windows (s)")
        ax[0, a].legend(fontsize=8)
    if wins.p is None:
        ax[0, 2].text(0.5, 0.5, "no pressure columns in the log", ha="center", va="center", transform=ax[0, 2].transAxes)
    # force curves with the linearised ±2σ band of the fitted parameters
    eps = np.linspace(0.0, 0.25, 60)
    l0 = float(base.muscle.rest_length)
    names = list(result["params"])
    se = np.array([result["stderr"][n] for n in names])
    corr = np.array([[0.0 if v is None else v for v in row] for row in result["correlation"]])
    cov = corr * np.outer(se, se)
    values = jnp.asarray([result["params"][n] for n in names])

    def force(v, pk):
        r = base
        for j, n in enumerate(names):
            r = set_path(r, n, v[j])
        return muscle_model.static_force(jnp.asarray(eps * l0), pk, r.muscle)

    for pk, colour in ((100e3, "C0"), (300e3, "C1"), (500e3, "C2")):
        f0 = np.asarray(muscle_model.static_force(jnp.asarray(eps * l0), pk, base.muscle))
        f1 = np.asarray(force(values, pk))
        g = np.asarray(jax.jacfwd(force)(values, pk))  # (60, P)
        band = 2 * np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", g, cov, g), 0.0))
        ax[1, 0].plot(eps, f0, "--", color=colour, lw=1)
        ax[1, 0].plot(eps, f1, "-", color=colour, lw=1.5, label=f"{pk / 1e3:.0f} kPa")
        ax[1, 0].fill_between(eps, f1 - band, f1 + band, color=colour, alpha=0.25)
    ax[1, 0].set_xlabel("contraction ε"), ax[1, 0].set_ylabel("static force (N)")
    ax[1, 0].set_title("force curve: start (dashed), fitted (solid, ±2σ band)")
    ax[1, 0].legend(fontsize=8)
    # relative to the start; a parameter that starts at 0 (an extension of the model) in its own unit
    start = [result["start"][n] for n in names]
    moved = [result["params"][n] / s0 - 1 if s0 else result["params"][n] for n, s0 in zip(names, start)]
    err = [2 * result["stderr"][n] / (abs(s0) if s0 else 1.0) for n, s0 in zip(names, start)]
    err = [e if math.isfinite(e) else 0.0 for e in err]
    ax[1, 1].barh(names, moved, xerr=err, color="C0", alpha=0.7)
    ax[1, 1].axvline(0, color="k", lw=0.5)
    ax[1, 1].set_xlabel("fitted / start − 1, or the value where the start is 0 (bars: ±2 standard errors)")
    ax[1, 1].set_title("what moved")
    sv = result["identifiability"]["singular_values_relative"]
    ax[1, 2].semilogy(np.arange(1, len(sv) + 1), sv, "o-")
    ax[1, 2].axhline(
        result["identifiability"]["poor_singular_ratio"], color="r", lw=0.8, ls="--", label="poorly determined below"
    )
    ax[1, 2].set_xlabel("direction"), ax[1, 2].set_ylabel("singular value / largest")
    ax[1, 2].set_title("identifiability (nuisance projected out)")
    ax[1, 2].legend(fontsize=8)
    for a in ax.flat:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
