"""Worked example: your own objective on the Trace, plugged into pamjax's tuner.

Here the user cares about the *worst* moment of the y axis and about valve wear: the objective is
a soft maximum of |e_y| over the run plus a penalty on inlet↔exhaust reversals (smoothed). The
tuner brings the same log-space box, minibatches, checkpoints and exact-path validation.

    python -m experiments.custom_objective --steps 10 --out results/custom_objective
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import pamjax as pj  # noqa: E402
from pamjax import controllers as c  # noqa: E402
from pamjax import uncertainty as unc  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402


def my_objective(trace) -> jax.Array:
    e_y = jnp.rad2deg(trace.theta[:, 1] - trace.theta_ref[:, 1])
    soft_max = 0.01 * jax.nn.logsumexp(jnp.abs(e_y) / 0.01)  # ≈ max |e_y| (deg), differentiable
    flips = jnp.sum(jax.nn.relu(-trace.u[1:] * trace.u[:-1]))  # smooth count of sign reversals
    return soft_max + 1e-4 * flips


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/custom_objective")
    ap.add_argument("--steps", type=int, default=10)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    setup = T.TuneSetup(
        c.POARC(),
        c.default_poarc_gains(),
        ("k", "kc", "k2", "k3"),
        unc.load_set("default"),
        pj.paper_sine(),
        3.0,
        batch=4,
        user_objective=my_objective,
    )
    key = jax.random.PRNGKey(0)
    res = T.tune(setup, steps=a.steps, key=key, checkpoint=out / "checkpoint.npz")
    val = S.heldout_key(0)
    before = T.validate(setup, setup.base_gains, key=val, n=8).cost_mean
    after = T.validate(setup, res.gains, key=val, n=8).cost_mean
    (out / "gains.json").write_text(json.dumps(T.gains_to_json(res.gains), indent=2))
    print(f"held-out objective (exact path): {before:.4f} → {after:.4f}")


if __name__ == "__main__":
    main()
