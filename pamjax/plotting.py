"""Plots of a trace (matplotlib, Agg backend: files only, no screen needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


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
    p_hat = trace.diagnostics.get("p_hat") if isinstance(trace.diagnostics, dict) else None
    for i in range(3):
        line, = ax[2].plot(t, p[:, i], label=f"p{i + 1}")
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
