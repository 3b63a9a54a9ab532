"""The tuning landscape the gradient sees: the cost along the gradient and along random directions,
at several scales, on the smooth path (what the gradient tuner differentiates) and on the exact
path (what it is scored on), and the spread of the gradient across rigs.

    python -m experiments.landscape [--quick] --out DIR

Six shared POARC gains in log space, the default uncertainty set, the paper's sinusoid. A fixed
sample of rigs and noise (a sample-average objective), so every curve is deterministic. Writes
``landscape.json`` and ``landscape.png`` (docs/landscape.png is the README's copy):

* left: cost along ±s·d for s from 1e-4 to 0.3 (d: the unit gradient, and two random unit
  directions), smooth and exact path, relative to the cost at the start;
* middle: central differences of the cost along the gradient at each step, against autodiff's
  directional derivative: where they agree, the cost is smooth at that scale;
* right: the gradient per rig (its projection on the mean gradient, and its norm), i.e. how much
  one rig's gradient says about the batch's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import pamjax as pj  # noqa: E402
from pamjax import compiler  # noqa: E402
from pamjax import uncertainty as unc  # noqa: E402
from pamjax.outdir import write_json  # noqa: E402
from pamjax.plant import SimConfig  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402

NAMES = ("k", "kc", "k2", "k3", "gamma2", "gamma3")
SCALES = np.geomspace(1e-4, 0.3, 12)


def run(out: Path, *, quick: bool, seed: int) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    n, duration = (8, 3.0) if quick else (16, 3.0)
    uset = unc.load_set("default")
    gains = pj.default_poarc_gains()
    smooth = SimConfig(valve_mode="average", smooth=True)
    exact = SimConfig(valve_mode="pwm")
    setup = T.TuneSetup(pj.POARC(), gains, NAMES, uset, pj.paper_sine(), duration, batch=n, grad_config=smooth)
    rigs, keys = T.minibatch(setup, jax.random.PRNGKey(seed), 0)
    x0 = jnp.log(jnp.asarray(T.flat_gains(gains, NAMES)))
    f_smooth = compiler.jit(T.batch_cost_fn(setup, smooth))
    f_exact = compiler.jit(T.batch_cost_fn(setup, exact))
    t = time.perf_counter()
    c0, g = compiler.jit(jax.value_and_grad(T.batch_cost_fn(setup, smooth)))(x0, rigs, keys)
    g = np.asarray(g)
    grad_s = time.perf_counter() - t
    print(f"cost {float(c0):.6g}, |grad| {np.linalg.norm(g):.3g} ({grad_s:.0f} s with compile)", file=sys.stderr)
    rng = np.random.default_rng(seed)
    dirs = {"gradient": g / np.linalg.norm(g)}
    for i in range(2):
        v = rng.normal(size=g.size)
        dirs[f"random {i + 1}"] = v / np.linalg.norm(v)
    curves = {}
    for name, d in dirs.items():
        for path, f in (("smooth", f_smooth), ("exact", f_exact)):
            base = float(f(x0, rigs, keys))
            rows = []
            for s in SCALES:
                plus = float(f(x0 + s * jnp.asarray(d), rigs, keys))
                minus = float(f(x0 - s * jnp.asarray(d), rigs, keys))
                rows.append(
                    {"step": float(s), "plus": plus / base - 1, "minus": minus / base - 1, "fd": (plus - minus) / (2 * s)}
                )
            curves[f"{name}|{path}"] = {"base": base, "rows": rows, "autodiff": float(g @ d)}
            print(f"{name:9s} {path:6s} done", file=sys.stderr)
    # the gradient of each rig alone
    one = compiler.jit(jax.grad(lambda x, r, k: T.batch_cost_fn(setup, smooth)(x, jax.tree.map(lambda a: a[None], r), k[None])))
    per_rig = np.stack([np.asarray(one(x0, jax.tree.map(lambda a: a[i], rigs), keys[i])) for i in range(n)])
    unit = g / np.linalg.norm(g)
    spread = {
        "projection_on_mean": (per_rig @ unit).tolist(),
        "norm": np.linalg.norm(per_rig, axis=1).tolist(),
        "cosine_to_mean": ((per_rig @ unit) / np.linalg.norm(per_rig, axis=1)).tolist(),
    }
    result = {
        "curves": curves,
        "per_rig_gradient": spread,
        "settings": {"rigs": n, "duration_s": duration, "gains": list(NAMES), "seed": seed},
        "date": time.strftime("%Y-%m-%d"),
    }
    write_json(out / "landscape.json", result)
    plot(out / "landscape.png", result)
    return result


def plot(path: Path, r: dict) -> None:
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.6))
    for key, c in r["curves"].items():
        name, which = key.split("|")
        s = np.array([row["step"] for row in c["rows"]])
        ls = "-" if which == "smooth" else ":"
        colour = {"gradient": "C3", "random 1": "C0", "random 2": "C2"}[name]
        ax[0].plot(s, [row["plus"] for row in c["rows"]], ls, color=colour, label=f"{name}, {which}, +")
        ax[0].plot(s, [row["minus"] for row in c["rows"]], ls, color=colour, alpha=0.5)
        if name == "gradient":
            ax[1].plot(s, [row["fd"] for row in c["rows"]], ls + "o", color=colour, ms=3, label=f"central difference, {which}")
            ax[1].axhline(c["autodiff"], color="k", lw=0.8, label="autodiff (smooth path)" if which == "smooth" else None)
    ax[0].set_xscale("log"), ax[0].set_yscale("symlog", linthresh=1e-4)
    ax[0].set_xlabel("step in log-gain units"), ax[0].set_ylabel("cost / cost at start − 1 (− side faded)")
    ax[0].set_title("cost along the gradient and random directions")
    ax[0].legend(fontsize=6)
    ax[1].set_xscale("log"), ax[1].set_xlabel("step"), ax[1].set_ylabel("d cost / d step")
    ax[1].set_title("directional derivative along the gradient")
    ax[1].legend(fontsize=7)
    sp = r["per_rig_gradient"]
    ax[2].bar(range(len(sp["cosine_to_mean"])), sp["cosine_to_mean"], color="C0")
    ax[2].set_xlabel("rig"), ax[2].set_ylabel("cosine of its gradient to the batch's")
    ax[2].set_title("gradient per rig")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true", help="8 rigs instead of 16")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    r = run(Path(a.out), quick=a.quick, seed=a.seed)
    print(json.dumps({k: v["autodiff"] for k, v in r["curves"].items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
