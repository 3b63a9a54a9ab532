"""When are gradients trustworthy? Gradient norm of the tuning objective vs rollout horizon.

For a chaotic or marginally stable loop the gradient of a long-horizon cost explodes with the
horizon while the cost stays bounded; for the POARC on the nominal rig it should stay bounded.
This prints and plots |∂J/∂log θ| for horizons of 1–20 s (smooth path, 4 rigs of the default
set), and the same with truncated gradient windows of ``--window`` seconds (``pamjax tune
--window``). To check a gradient against finite differences use ``pamjax tune --check-grad``.

    python -m experiments.gradient_horizon --out results/gradient_horizon [--window 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import pamjax as pj  # noqa: E402
from pamjax import controllers as c  # noqa: E402
from pamjax import uncertainty as unc  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/gradient_horizon")
    ap.add_argument("--horizons", default="1,2,5,10,20")
    ap.add_argument("--window", type=float, default=1.0, help="truncated-gradient window (s) for the second curve")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    names = ("k", "kc", "k2", "k3", "gamma2", "gamma3")
    rows = []
    for h in (float(v) for v in a.horizons.split(",")):
        setup = T.TuneSetup(c.POARC(), c.default_poarc_gains(), names, unc.load_set("default"), pj.paper_sine(), h, batch=4)
        x = jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, names)))
        rigs, keys = T.minibatch(setup, jax.random.PRNGKey(0), 0)
        cost, grad = T.value_and_grad_fn(setup)(x, rigs, keys)
        windowed = dataclasses.replace(
            setup,
            grad_config=dataclasses.replace(
                setup.grad_config, gradient_window=int(round(a.window / setup.grad_config.control_period))
            ),
        )
        _, grad_w = T.value_and_grad_fn(windowed)(x, rigs, keys)
        rows.append(
            {
                "horizon_s": h,
                "cost": float(cost),
                "grad_norm": float(jnp.linalg.norm(grad)),
                "grad_norm_over_cost": float(jnp.linalg.norm(grad) / cost),
                "windowed_grad_norm_over_cost": float(jnp.linalg.norm(grad_w) / cost),
            }
        )
        print(rows[-1])
    (out / "gradient_horizon.json").write_text(json.dumps({"horizons": rows}, indent=2))
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    hs = [r["horizon_s"] for r in rows]
    ax.loglog(hs, [r["grad_norm_over_cost"] for r in rows], "o-", label="full gradient")
    ax.loglog(hs, [r["windowed_grad_norm_over_cost"] for r in rows], "s--", label=f"windows of {a.window:g} s")
    ax.legend()
    ax.set_xlabel("horizon (s)"), ax.set_ylabel("|∇J| / J (per log-gain)")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(out / "gradient_horizon.png", dpi=110)


if __name__ == "__main__":
    import matplotlib

    matplotlib.use("Agg")  # a script writing files; the functions leave the backend to the caller
    main()
