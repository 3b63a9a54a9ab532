"""Gradient tuning vs CMA-ES (the gradient-free optimiser a control engineer would use).

Same objective (the tuner's default, smooth path), same uncertainty set, same minibatch of rigs per
iteration, same rollout budget. Rollouts are counted as forward simulations: one gradient step
costs ``batch`` rollouts (its reverse pass is extra wall time, reported separately), one CMA-ES
candidate costs ``batch`` rollouts. Every few iterations both are scored on the same held-out
rigs on the *exact* path; the plot shows the best held-out cost so far vs rollouts used.

    pip install cma        # optional extra: pip install -e '.[cmaes]'
    python -m experiments.cmaes_compare --out results/cmaes --budget 480 --batch 4 --duration 3
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import pamjax as pj  # noqa: E402
from pamjax import controllers as c  # noqa: E402
from pamjax import uncertainty as unc  # noqa: E402
from tuning import tune as T  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/cmaes")
    ap.add_argument("--budget", type=int, default=480, help="rollouts per method")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--validate", type=int, default=16)
    ap.add_argument("--every", type=int, default=40, help="score on the held-out set every this many rollouts")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    import cma

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    names = ("k", "kc", "k2", "k3", "gamma2", "gamma3")
    setup = T.TuneSetup(
        c.POARC(), c.default_poarc_gains(), names, unc.load_set("default"), pj.paper_sine(), a.duration, batch=a.batch
    )
    key = jax.random.PRNGKey(a.seed)
    val_key = jax.random.fold_in(key, 999_983)
    x0 = np.log(T.flat_gains(setup.base_gains, names))
    lo, hi = x0 - np.log(10.0), x0 + np.log(10.0)
    f = jax.jit(T.batch_cost_fn(setup))
    score = lambda x: T.validate(setup, T.unflatten(setup.base_gains, names, jnp.exp(jnp.asarray(x))), key=val_key, n=a.validate)[
        "cost_mean"
    ]
    results = {}

    # gradient tuner: the library's own loop, scored every `every` rollouts
    steps = a.budget // a.batch
    t0 = time.perf_counter()
    res = T.tune(setup, steps=steps, key=key, lr=0.1)
    grad_wall = time.perf_counter() - t0
    curve, best = [(0, score(x0))], np.inf
    for h in res["history"]:
        used = (int(h[0]) + 1) * a.batch
        if used % a.every == 0 or used == steps * a.batch:
            best = min(best, score(np.asarray(h[3:])))
            curve.append((used, best))
    results["gradient"] = {"curve": curve, "wall_s": grad_wall}

    # CMA-ES on the same log-gains, same box, same minibatches (generation g uses minibatch g)
    es = cma.CMAEvolutionStrategy(
        x0.tolist(), 0.3, {"bounds": [lo.tolist(), hi.tolist()], "popsize": 8, "seed": a.seed + 1, "verbose": -9}
    )
    used, gen, curve, best_f = 0, 0, [(0, score(x0))], np.inf
    best_val = curve[0][1]
    t0 = time.perf_counter()
    next_score = a.every
    while used + es.popsize * a.batch <= a.budget:
        rigs, keys = T.minibatch(setup, key, gen)
        xs = es.ask()
        fs = [float(f(jnp.asarray(x), rigs, keys)) for x in xs]
        es.tell(xs, fs)
        used += len(xs) * a.batch
        gen += 1
        i = int(np.argmin(fs))
        if fs[i] < best_f:
            best_f = fs[i]
        if used >= next_score:
            best_val = min(best_val, score(np.asarray(es.result.xfavorite)))
            curve.append((used, best_val))
            next_score += a.every
    results["cmaes"] = {"curve": curve, "wall_s": time.perf_counter() - t0}

    final_cma = results["cmaes"]["curve"][-1][1]
    reach = next((u for u, v in results["gradient"]["curve"] if v <= final_cma), None)
    results["summary"] = {
        "cmaes_final_heldout_cost": final_cma,
        "gradient_final_heldout_cost": results["gradient"]["curve"][-1][1],
        "gradient_rollouts_to_reach_cmaes_final": reach,
        "cmaes_rollouts": results["cmaes"]["curve"][-1][0],
        "ratio": (reach / results["cmaes"]["curve"][-1][0]) if reach else None,
        "settings": vars(a),
    }
    (out / "cmaes_compare.json").write_text(json.dumps(results, indent=2, default=float))
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, r in (("gradient (pamjax)", results["gradient"]), ("CMA-ES", results["cmaes"])):
        u, v = zip(*r["curve"])
        ax.step(u, v, where="post", label=f"{name} ({r['wall_s']:.0f} s)")
    ax.set_xlabel("rollouts used"), ax.set_ylabel("best held-out cost (exact path)")
    ax.grid(alpha=0.3), ax.legend()
    fig.tight_layout()
    fig.savefig(out / "cmaes_compare.png", dpi=110)
    print(json.dumps(results["summary"], indent=2, default=float))


if __name__ == "__main__":
    import matplotlib

    matplotlib.use("Agg")  # a script writing files; the functions leave the backend to the caller
    main()
