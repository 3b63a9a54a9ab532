"""Plots of a trace, written to files.

No backend is chosen here: the ``pamjax`` command selects Agg (files only, no screen needed),
and in a notebook the figures use whatever backend the notebook set up.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from .controllers.common import pressure_estimate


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

    history rows: step, cost, gradient norm (NaN without gradients), log-gains…, selection cost."""
    from pathlib import Path

    h = np.asarray(history, float)
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    gradients = h.size and np.isfinite(h[:, 2]).any()
    if h.size:
        ax[0].plot(h[:, 0] + 1, h[:, 1])
    if gradients:
        ax[1].semilogy(h[:, 0] + 1, np.maximum(h[:, 2], 1e-300))
        ax[1].set_ylabel("|gradient|")
    elif h.size:  # the search's mean, gain by gain
        rel = np.exp(h[:, 3:-1] - h[:1, 3:-1])
        for j in range(rel.shape[1]):
            ax[1].semilogy(h[:, 0] + 1, rel[:, j], label=names[j] if j < len(names) else f"gain {j}")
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
