"""Why the gradient loses a six-gain race that CMA-ES wins: a map of the held-out cost between the
start and CMA-ES's end point, against the adaptation rate Γ3.

    python -m experiments.cliff_map --race docs/race.json --seed 3 --out DIR [--quick] [--controller poarc-aw]

Reads the race's end points for one seed (``experiments.race``'s ``race.json``: the CMA-ES run
and the gradient run with the given tags; by default docs/race.json's latest runs of both
methods' defaults) and scores, on the race's own
held-out rigs (16, exact path, the key ``pamjax tune`` validates with), the gains

    x(t, s) = x0 + t·(x_cmaes − x0) with log Γ3 replaced by log Γ3(x0) + s,

t from 0 (the start) to past 1 (CMA-ES's point, in every gain but Γ3), s the log-shift of Γ3
alone. Writes ``cliff_map.json`` and ``cliff_map.png`` (docs/cliff_map.png is results.md's copy):
the cost over (t, s), with the start, CMA-ES's end point and the gradient's end point (projected
on the line) marked. ``--controller`` scores the same gains with another controller of the same
gains (``poarc-aw``: is the cliff β̂3 winding up at a valve's stop?); the map records which.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments.race import stored_gains  # noqa: E402
from experiments.tail_judge import with_controller  # noqa: E402
from pamjax import inputs  # noqa: E402
from pamjax import progress as progress_mod  # noqa: E402
from pamjax.controllers import FEEDBACK  # noqa: E402
from pamjax.outdir import write_json  # noqa: E402
from pamjax.params import nominal_rig  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402

# docs/race.json's latest runs of both methods' defaults that kept their end points
CMAES_TAG = "rerun beside the mixed estimator (2026-12-22)"
GRADIENT_TAG = "rerun 2026-12-21 (a slower VM), finals scored on 256 rigs"


def end_point(runs, method, seed, tag) -> dict:
    """The stored race run (race.json) of ``method`` at six shared gains, seed ``seed``, tagged
    ``tag``, that kept its end point (``gains_after``); exits naming what is missing."""
    for r in runs:
        if (
            r["width"] == "shared"
            and r["method"] == method
            and r["seed"] == seed
            and r.get("tag", "") == tag
            and "gains_after" in r
        ):
            return r
    raise SystemExit(f"--race: no shared-gain {method} run of seed {seed} tagged {tag!r} with its end point (gains_after)")


def run(race: Path, seed: int, out: Path, *, quick: bool, cmaes_tag: str, gradient_tag: str, controller: str = "poarc") -> dict:
    runs = json.loads(race.read_text())["runs"]
    cm, gr = end_point(runs, "cmaes", seed, cmaes_tag), end_point(runs, "gradient", seed, gradient_tag)
    opts = S.TuneOptions(method="cmaes", budget_s=60, seed=seed, no_paper_check=True)  # the race's problem
    problem = S.prepare(opts, nominal_rig(), inputs.Overrides.collect())
    setup = problem.setup
    if controller != setup.controller.name:
        setup = with_controller(setup, controller)
    val_key = S.heldout_key(seed)
    x0 = np.log(T.flat_gains(setup.base_gains, setup.names))

    def flat(run):
        return np.log(stored_gains(run["gains_after"], setup.names))

    xc, xg = flat(cm), flat(gr)
    j = x0.size - 1  # log Γ3, the last tuned number
    if setup.names[-1] != "gamma3":
        raise SystemExit("the race's six gains end with gamma3")
    line = np.delete(xc - x0, j)
    t_grad = float(np.delete(xg - x0, j) @ line / (line @ line))
    ts = np.linspace(0.0, 1.25, 6 if quick else 11)
    ss = np.linspace(0.0, 2.25, 4 if quick else 10)

    def score(t, s):
        x = x0 + t * (xc - x0)
        x[j] = x0[j] + s
        gains = T.unflatten(setup.base_gains, setup.names, jnp.exp(jnp.asarray(x)))
        return T.validate(setup, gains, key=val_key, n=opts.validate, config=problem.exact).cost_mean

    cost = np.full((ss.size, ts.size), np.nan)
    bar = progress_mod.bar(cost.size, "cliff map", "points")
    for a, s in enumerate(ss):
        for b, t in enumerate(ts):
            cost[a, b] = score(t, s)
            bar.update(1)
    bar.close()
    on_grid = np.flatnonzero(np.isclose(ts, 1.0))  # t = 1 (CMA-ES's point) is a grid column
    at_cmaes_gamma3_start = float(cost[0, on_grid[0]]) if on_grid.size else score(1.0, 0.0)
    result = {
        "seed": seed,
        "controller": setup.controller.name,
        "t": ts.tolist(),
        "s_log_gamma3": ss.tolist(),
        "cost": cost.tolist(),
        "start": {"t": 0.0, "s": 0.0, "cost": float(cost[0, 0])},  # ts[0] = ss[0] = 0
        "cmaes": {"t": 1.0, "s": float(xc[j] - x0[j]), "cost": cm["after_cost"], "log_shift": (xc - x0).tolist()},
        "cmaes_gamma3_at_start": at_cmaes_gamma3_start,
        "gradient": {"t_projected": t_grad, "s": float(xg[j] - x0[j]), "cost": gr["after_cost"], "log_shift": (xg - x0).tolist()},
        "names": list(setup.names),
        "rigs": opts.validate,  # held-out rigs of every cost (maps stored before this field: 16)
    }
    write_json(out / "cliff_map.json", result)
    plot(result, out / "cliff_map.png")
    return result


def plot(r: dict, path: Path) -> None:
    ts, ss, cost = np.asarray(r["t"]), np.asarray(r["s_log_gamma3"]), np.asarray(r["cost"])
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    # the colours resolve the valley (the start's cost and below); the cliff beyond 1.5× the
    # start is one colour, outlined, since its height (up to 100×) is not what decides
    top = 1.5 * r["start"]["cost"]
    mesh = ax.pcolormesh(ts, ss, np.minimum(cost, top), shading="nearest", cmap="viridis", vmin=np.nanmin(cost), vmax=top)
    fig.colorbar(
        mesh, ax=ax, label=f"held-out cost ({r.get('rigs', 16)} rigs, exact path), clipped at 1.5× the start", extend="max"
    )
    ax.contour(ts, ss, cost, levels=[top], colors="w", linewidths=1.5)
    ax.plot(0.0, 0.0, "wo", ms=8, mec="k", label=f"start {r['start']['cost']:.5f}")
    ax.plot(1.0, r["cmaes"]["s"], "r*", ms=14, mec="k", label=f"CMA-ES end {r['cmaes']['cost']:.5f}")
    ax.plot(1.0, 0.0, "rx", ms=10, mew=2, label=f"CMA-ES end, Γ3 at start: {r['cmaes_gamma3_at_start']:.5f}")
    g = r["gradient"]
    ax.plot(g["t_projected"], g["s"], "s", color="orange", ms=8, mec="k", label=f"gradient end (projected) {g['cost']:.5f}")
    ax.set_xlabel("t: fraction of the way from the start to CMA-ES's end point (every gain but Γ3)")
    ax.set_ylabel("s: log-shift of Γ3 from its start")
    ax.set_title(
        f"Six shared gains, seed {r['seed']}, {r.get('controller', 'poarc')}: raising Γ3 moves the cliff (white line) away"
    )
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--race", default="docs/race.json", help="an experiments.race race.json")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--cmaes-tag", default=CMAES_TAG, help="the CMA-ES run's tag in race.json")
    ap.add_argument("--gradient-tag", default=GRADIENT_TAG, help="the gradient run's tag in race.json")
    ap.add_argument("--controller", choices=list(FEEDBACK), default="poarc", help="score the gains with this controller")
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true", help="a 6 × 4 grid instead of 11 × 10")
    ap.add_argument("--plot-only", action="store_true", help="redraw cliff_map.png from the --out folder's cliff_map.json")
    a = ap.parse_args(argv)
    out = Path(a.out)
    if a.plot_only:
        plot(json.loads((out / "cliff_map.json").read_text()), out / "cliff_map.png")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    r = run(Path(a.race), a.seed, out, quick=a.quick, cmaes_tag=a.cmaes_tag, gradient_tag=a.gradient_tag, controller=a.controller)
    print(
        f"seed {a.seed}: start {r['start']['cost']:.5f}, CMA-ES {r['cmaes']['cost']:.5f}, "
        f"CMA-ES with Γ3 at its start {r['cmaes_gamma3_at_start']:.5f}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
