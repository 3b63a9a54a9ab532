"""Guided evolution strategies (Maheswaranathan et al., ICML 2019) in the tuner's race.

    python -m experiments.guided_es --out results/guided [--seeds 3,4] [--budget-s 60]

The candidate issue 25 lists beside the gradient tuner and CMA-ES: an evolution strategy whose
search distribution is stretched along the recent smooth-path gradients. Each step, on the
step's minibatch (the rigs and noise of ``pamjax tune``'s step g):

1. the surrogate gradient ∇J at x on the smooth path (the gradient tuner's compiled function);
2. U: an orthonormal basis of the last ``k`` surrogate gradients;
3. P antithetic pairs ε_i = σ (√(α/n) z_i + √((1 − α)/k) U w_i), z_i ~ N(0, I_n), w_i ~ N(0, I_k);
4. J(x ± ε_i) on the **exact** path, the 2P candidates in one batched rollout (CMA-ES's);
5. ĝ = β/(2σ²P) Σ ε_i (J(x + ε_i) − J(x − ε_i)), and an Adam step on ĝ within the tuner's box.

It runs in the tuners' own loop (:func:`pamjax.tuning.tune.optimise`) with the six shared gains
and the defaults of ``pamjax tune`` (8 rigs × 10 s), compilation before the clock; the iterate
held at five fractions of the budget is scored exactly as ``experiments/race.py`` scores its
runs (``tune``'s held-out rigs and key, exact path), so its curves join the race's. Writes ``guided.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from experiments.race import FRACTIONS  # noqa: E402  (the race's scoring points)
from pamjax import inputs  # noqa: E402
from pamjax.outdir import write_json  # noqa: E402
from pamjax.params import nominal_rig  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402

SAMPLES = 0x6E5  # fold_in tag of the perturbations' stream


def guided_es(problem, key, budget_s: float, *, sigma: float, alpha: float, pairs: int, k: int, lr: float, beta: float = 2.0):
    """Run guided ES on ``problem`` (a :class:`pamjax.tuning.session.TuneProblem`) for ``budget_s``
    seconds; returns (log-gains held after each step (S, n), seconds at the end of each step, compile s)."""
    setup = problem.setup
    x0 = jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, setup.names)))
    n = x0.size
    lo, hi = np.asarray(x0) - math.log(10.0), np.asarray(x0) + math.log(10.0)
    t0 = time.perf_counter()
    vg, _ = T.compiled_value_and_grad(setup, x0, *T.minibatch(setup, key, 0))
    # sharded over the devices as CMA-ES's generation is
    pop, _ = T.compiled_population_cost(
        setup, problem.exact, T._shard_population(np.tile(np.asarray(x0), (2 * pairs, 1))), *T.minibatch(setup, key, 0)
    )
    compile_s = time.perf_counter() - t0
    opt = optax.adam(lr)
    held, grads = [], []

    def step(state, index, rigs, keys):
        x, opt_state = state
        _, g = vg(x, rigs, keys)
        g = np.asarray(g)
        if np.all(np.isfinite(g)) and np.linalg.norm(g) > 0:
            grads.append(g)
        basis = np.linalg.qr(np.stack(grads[-k:], axis=1))[0] if grads else np.zeros((n, 0))
        kz, kw = jax.random.split(jax.random.fold_in(jax.random.fold_in(key, SAMPLES), index))
        z = np.asarray(jax.random.normal(kz, (pairs, n)))
        w = np.asarray(jax.random.normal(kw, (pairs, max(basis.shape[1], 1))))[:, : basis.shape[1]]
        a = alpha if basis.shape[1] else 1.0
        eps = sigma * (math.sqrt(a / n) * z + (math.sqrt((1 - a) / basis.shape[1]) * w @ basis.T if basis.shape[1] else 0.0))
        xs = np.clip(np.concatenate([np.asarray(x) + eps, np.asarray(x) - eps]), lo, hi)
        fs = np.asarray(pop(T._shard_population(xs), rigs, keys), float)
        worst = np.nanmax(np.where(np.isfinite(fs), fs, np.nan)) if np.isfinite(fs).any() else 0.0
        fs = np.where(np.isfinite(fs), fs, 2 * worst)  # a diverged candidate: a step away from it
        ghat = beta / (2 * sigma**2 * pairs) * (eps * (fs[:pairs] - fs[pairs:])[:, None]).sum(0)
        updates, opt_state = opt.update(jnp.asarray(ghat), opt_state, x)
        x = jnp.clip(optax.apply_updates(x, updates), lo, hi)
        held.append(np.asarray(x))
        return (x, opt_state), f"best candidate {np.min(fs):.5g}"

    _, times, _ = T.optimise(
        T.Optimiser(step, None, "guided ES", "step"),
        (x0, opt.init(x0)),
        setup=setup,
        key=key,
        start=0,
        steps=None,
        budget_s=budget_s,
        checkpoint=None,
        checkpoint_every=1,
        progress=False,
    )
    return np.stack(held), np.asarray(times), compile_s


def one_run(seed: int, budget_s: float, settings: dict) -> dict:
    opts = S.TuneOptions(method="gradient", budget_s=budget_s, seed=seed, no_paper_check=True)
    problem = S.prepare(opts, nominal_rig(), inputs.Overrides.collect())
    setup, key = problem.setup, jax.random.PRNGKey(seed)
    held, times, compile_s = guided_es(problem, key, budget_s, **settings)
    val_key = S.heldout_key(seed)  # pamjax tune's held-out rigs for this seed

    def score(x):
        gains = T.unflatten(setup.base_gains, setup.names, jnp.exp(jnp.asarray(x)))
        return T.validate(setup, gains, key=val_key, n=opts.validate, config=problem.exact).cost_mean

    x0 = np.log(T.flat_gains(setup.base_gains, setup.names))
    curve = [{"t_s": 0.0, "cost": score(x0)}]
    for frac in FRACTIONS:
        i = min(int(np.searchsorted(times, frac * budget_s)), len(held) - 1)
        curve.append({"t_s": float(times[i]), "cost": score(held[i])})
    return {
        "width": "shared",
        "method": "guided-es",
        "seed": seed,
        "start_cost": curve[0]["cost"],
        "after_cost": curve[-1]["cost"],
        "optimisation_s": float(times[-1]),
        "compile_s": compile_s,
        "steps_done": len(held),
        "curve": curve,
        "options": settings,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", default="3,4")
    ap.add_argument("--budget-s", type=float, default=60.0)
    ap.add_argument("--sigma", type=float, default=0.1, help="perturbation scale in log-gain units")
    ap.add_argument("--alpha", type=float, default=0.5, help="weight of the full space against the gradient subspace")
    ap.add_argument("--pairs", type=int, default=4, help="antithetic pairs per step (2P candidates, one batch)")
    ap.add_argument("--k", type=int, default=1, help="recent surrogate gradients spanning the subspace")
    ap.add_argument("--lr", type=float, default=0.05, help="Adam's step on the ES gradient estimate")
    a = ap.parse_args(argv)
    settings = {"sigma": a.sigma, "alpha": a.alpha, "pairs": a.pairs, "k": a.k, "lr": a.lr}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for seed in (int(s) for s in a.seeds.split(",")):
        r = one_run(seed, a.budget_s, settings)
        runs.append(r)
        print(
            f"guided ES seed {seed}: {r['start_cost']:.5f} → {r['after_cost']:.5f} ({r['steps_done']} steps, "
            f"compile {r['compile_s']:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
        write_json(out / "guided.json", {"runs": runs, "date": time.strftime("%Y-%m-%d")})
    print(json.dumps([{k: r[k] for k in ("seed", "start_cost", "after_cost", "steps_done")} for r in runs]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
