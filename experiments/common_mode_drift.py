"""Common-mode pressure drift of the POARC over 60 s of the paper's sinusoid.

Three lengths, two angles: the mean muscle pressure is invisible to tracking, so a model offset in
the common mode shows up as pressure drift (docs/controllers.md). This study runs the paper's sinusoid
for 60 s on the nominal plant and reports the mean-pressure drift, the largest pressure and the
tracking.

    python -m experiments.common_mode_drift --out results/common_mode_drift
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import pamjax as pj  # noqa: E402
from pamjax import controllers as c  # noqa: E402


def run(out: Path, duration: float = 60.0) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    rig = pj.nominal_rig()
    result, traces = {}, {}
    for name, ctrl, gains in (("paper", c.POARC(), c.default_poarc_gains()),):
        tr = pj.simulate(ctrl, gains, rig, pj.paper_sine(), duration=duration, model=rig, key=jax.random.PRNGKey(0))
        m = pj.metrics.to_json(pj.compute_metrics(tr, rig, 5e-3))
        p_mean = np.asarray(tr.p).mean(axis=1) / 1e3
        m["mean_pressure_kpa_start"] = float(p_mean[0])
        m["mean_pressure_kpa_end"] = float(p_mean[-1])
        m["mean_pressure_kpa_max"] = float(p_mean.max())
        m["max_pressure_kpa"] = float(np.asarray(tr.p).max() / 1e3)
        result[name] = m
        traces[name] = (np.asarray(tr.t), np.asarray(tr.p) / 1e3)
    fig, ax = plt.subplots(1, 1, figsize=(9, 3.5), squeeze=False)
    ax = ax[:, 0]
    for a, (name, (t, p)) in zip(ax, traces.items()):
        for i in range(3):
            a.plot(t, p[:, i], lw=0.8, label=f"p{i + 1}")
        a.plot(t, p.mean(axis=1), "k", lw=1.5, label="mean")
        a.set_title(f"POARC ({name}): L2[e] = {result[name]['L2_deg'][0]:.4f}°, {result[name]['L2_deg'][1]:.4f}°")
        a.set_ylabel("kPa")
        a.grid(alpha=0.3)
        a.legend(fontsize=7, ncol=4)
    ax[-1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(out / "common_mode_drift.png", dpi=110)
    plt.close(fig)
    (out / "common_mode_drift.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    import matplotlib

    matplotlib.use("Agg")  # a script writing files
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/common_mode_drift")
    ap.add_argument("--duration", type=float, default=60.0)
    a = ap.parse_args()
    r = run(Path(a.out), a.duration)
    for k, m in r.items():
        print(
            f"{k:14s} mean p {m['mean_pressure_kpa_start']:.0f} → {m['mean_pressure_kpa_end']:.0f} kPa "
            f"(max {m['mean_pressure_kpa_max']:.0f}); L2[e] {m['L2_deg'][0]:.4f}°, {m['L2_deg'][1]:.4f}°"
        )
