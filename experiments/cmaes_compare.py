"""Gradient tuning against CMA-ES at equal wall time: the race a user should look at first.

Both optimisers solve the same problem — the six POARC gains of the README in log space, the
same box (×/÷10), objective, default uncertainty set, paper sinusoid, and the same minibatch
sequence (step or generation g uses the rigs and noise of ``fold_in(seed, g)``):

* **gradient**: :func:`pamjax.tuning.tune.tune` (reverse mode on the smooth path, adam, clip 1);
* **CMA-ES, exact path**: :func:`pamjax.tuning.cmaes.tune_cmaes`, population 8, each generation one
  vmapped batch of 8 candidates × the minibatch, on the ``pwm`` path (it needs no gradients);
* **CMA-ES, smooth path**: the same on the gradient's smooth path, for reference.

Each runs for ``--budget-s`` seconds of optimisation; compilation is done first and reported
apart. Afterwards the iterate each method held at fixed fractions of the budget is scored on the
same held-out rigs on the exact path (scoring is not counted in the wall time); the curves are the
best held-out cost so far against wall time and against rollouts, for every seed.

    pip install -e '.[cmaes]'
    python -m experiments.cmaes_compare --out results/race --budget-s 60 --seeds 0,1,2
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import pamjax as pj  # noqa: E402
from pamjax import controllers as c  # noqa: E402
from pamjax import uncertainty as unc  # noqa: E402
from pamjax.tuning import cmaes as CM  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402

NAMES = ("k", "kc", "k2", "k3", "gamma2", "gamma3")
METHODS = ("gradient", "cmaes_exact", "cmaes_smooth")


def run_method(method: str, setup, seed: int, budget_s: float, lr: float, popsize: int) -> dict:
    key = jax.random.PRNGKey(seed)
    if method == "gradient":
        res = T.tune(setup, steps=None, key=key, lr=lr, budget_s=budget_s, select_every=0, progress=False)
        per_step = setup.batch
    else:
        res = CM.tune_cmaes(
            setup, key=key, budget_s=budget_s, popsize=popsize, exact=method == "cmaes_exact", seed=seed, progress=False
        )
        per_step = popsize * setup.batch
    return {
        "times": list(res.times),
        "xs": res.history.log_gains.tolist(),
        "compile_s": res.compile_s,
        "rollouts_per_step": per_step,
        "steps": res.steps_done,
    }


def curve(run: dict, x0, score, points: int, budget_s: float) -> list:
    """(wall time s, rollouts, best held-out cost so far) at ``points`` fractions of the budget."""
    out, best = [(0.0, 0, score(x0))], score(x0)
    times = np.asarray(run["times"])
    for t in np.linspace(budget_s / points, budget_s, points):
        i = int(np.searchsorted(times, t, side="right")) - 1  # the last step finished by t
        if i < 0:
            continue
        best = min(best, score(np.asarray(run["xs"][i])))
        out.append((float(t), (i + 1) * run["rollouts_per_step"], best))
    return out


def time_to_reach(cv: list, target: float):
    return next((t for t, _, v in cv if v <= target), None)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/race")
    ap.add_argument("--budget-s", type=float, default=60.0, help="seconds of optimisation per method and seed")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--batch", type=int, default=4, help="rigs per step / per candidate")
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--validate", type=int, default=16, help="held-out rigs (exact path)")
    ap.add_argument("--points", type=int, default=10, help="scored points per curve")
    ap.add_argument("--lr", type=float, default=0.1)
    ap.add_argument("--popsize", type=int, default=8)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    setup = T.TuneSetup(
        c.POARC(), c.default_poarc_gains(), NAMES, unc.load_set("default"), pj.paper_sine(), a.duration, batch=a.batch
    )
    x0 = np.log(T.flat_gains(setup.base_gains, NAMES))
    results = {"settings": vars(a), "seeds": {}}
    for seed in map(int, a.seeds.split(",")):
        val_key = S.heldout_key(seed)
        score = lambda x, vk=val_key: (
            T.validate(setup, T.unflatten(setup.base_gains, NAMES, jnp.exp(jnp.asarray(x))), key=vk, n=a.validate).cost_mean
        )
        per = {}
        for m in METHODS:
            run = run_method(m, setup, seed, a.budget_s, a.lr, a.popsize)
            per[m] = {**run, "curve": curve(run, x0, score, a.points, a.budget_s)}
            print(
                f"seed {seed} {m}: {run['steps']} steps, compile {run['compile_s']:.1f} s, "
                f"final held-out {per[m]['curve'][-1][2]:.5g}",
                flush=True,
            )
        target = per["cmaes_exact"]["curve"][-1][2]
        t_cma = time_to_reach(per["cmaes_exact"]["curve"], target)
        t_grad = time_to_reach(per["gradient"]["curve"], target)
        results["seeds"][seed] = {
            **{m: {k: v for k, v in per[m].items() if k != "xs"} for m in METHODS},
            "cmaes_final_heldout_cost": target,
            "gradient_final_heldout_cost": per["gradient"]["curve"][-1][2],
            "cmaes_smooth_final_heldout_cost": per["cmaes_smooth"]["curve"][-1][2],
            "start_heldout_cost": per["gradient"]["curve"][0][2],
            "cmaes_s_to_its_final": t_cma,
            "gradient_s_to_cmaes_final": t_grad,  # None: never reached within the budget
        }
        (out / "cmaes_compare.json").write_text(json.dumps(results, indent=2, default=float))
    plot(results, out / "cmaes_compare.png")
    for seed, r in results["seeds"].items():
        print(
            f"seed {seed}: start {r['start_heldout_cost']:.5g}; final gradient {r['gradient_final_heldout_cost']:.5g}, "
            f"CMA-ES exact {r['cmaes_final_heldout_cost']:.5g}, smooth {r['cmaes_smooth_final_heldout_cost']:.5g}; "
            f"gradient reaches CMA-ES's final at {r['gradient_s_to_cmaes_final']} s (CMA-ES: {r['cmaes_s_to_its_final']} s)"
        )


def plot(results: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    colours = {"gradient": "tab:red", "cmaes_exact": "tab:blue", "cmaes_smooth": "tab:green"}
    for seed, r in results["seeds"].items():
        for m in METHODS:
            t, n, v = zip(*r[m]["curve"])
            label = f"{m} (compile {r[m]['compile_s']:.0f} s)" if seed == next(iter(results["seeds"])) else None
            axes[0].step(t, v, where="post", color=colours[m], alpha=0.8, label=label)
            axes[1].step(n, v, where="post", color=colours[m], alpha=0.8)
    axes[0].set_xlabel("wall time of optimisation (s), compilation excluded")
    axes[1].set_xlabel("rollouts used")
    axes[1].set_xscale("log")
    for ax in axes:
        ax.set_ylabel("best held-out cost so far (exact path)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"gradient vs CMA-ES, seeds {', '.join(map(str, results['seeds']))}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    import matplotlib

    matplotlib.use("Agg")  # a script writing files; the functions leave the backend to the caller
    main()
