"""The race the tuner is judged by: ``pamjax tune --method gradient`` against ``--method cmaes``,
each with its defaults and the same time budget, on the same held-out rigs.

    python -m experiments.race --out results/race [--seeds 3,4,5] [--widths shared,per-muscle] [--resume]

Two widths: the six shared POARC gains (``--budget-s 60``) and the fifteen per-muscle numbers of
``--tune k,kc,k2,k3,gamma3 --per-muscle`` (``--budget-s 90``). Every run is exactly what the
command line does (:func:`pamjax.tuning.session.run` with the options of those flags; the paper
check is skipped, it does not change the result). Compilation is done before the clock starts
and is reported apart. Afterwards the iterate each run held at five fractions of its budget is
scored on the run's own held-out rigs on the exact path (``tune``'s default count and key), so
the curves are held-out cost against wall time; every point keeps its log-gains, so
``--rescore`` can score a stored run again with today's judge.

Writes ``race.json`` (one entry per run, written after each run: ``--resume`` skips the runs
already there) and ``race.png`` (docs/race.png is the README's copy).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# one XLA host device per core, as ``pamjax tune`` has (pamjax.distributed.use_all_cores): with one
# device the batches are not sharded, and the two methods' speeds differ from the command's
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pamjax import inputs  # noqa: E402
from pamjax.outdir import write_json  # noqa: E402
from pamjax.params import nominal_rig  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402

WIDTHS = {
    "shared": {"tune": "k,kc,k2,k3,gamma2,gamma3", "per_muscle": False, "budget_s": 60.0},
    "per-muscle": {"tune": "k,kc,k2,k3,gamma3", "per_muscle": True, "budget_s": 90.0},
}
FRACTIONS = (0.1, 0.25, 0.5, 0.75, 1.0)


def one_run(width: str, method: str, seed: int, extra: dict) -> dict:
    w = WIDTHS[width]
    opts = S.TuneOptions(
        method=method, tune=w["tune"], per_muscle=w["per_muscle"], budget_s=w["budget_s"], seed=seed, no_paper_check=True, **extra
    )
    problem = S.prepare(opts, nominal_rig(), inputs.Overrides.collect())
    t0 = time.perf_counter()
    rep = S.run(problem, checkpoint=None, progress=False, write_checkpoint=False)
    wall = time.perf_counter() - t0
    r = rep.report
    # the iterate held at each fraction of the budget
    held = rep.history.log_gains
    times = np.asarray(r["step_times_s"], float)
    setup = problem.setup
    val_key = S.heldout_key(seed)
    points = []
    for frac in FRACTIONS:
        if frac == 1.0:
            points.append({"t_s": r["optimisation_s"], "cost": r["after"]["cost"]})
            continue
        if not times.size:
            break
        i = int(np.searchsorted(times, frac * w["budget_s"]))
        i = min(i, held.shape[0] - 1)
        x = jnp.asarray(held[i])
        gains = T.unflatten(setup.base_gains, setup.names, jnp.exp(x))
        v = T.validate(setup, gains, key=val_key, n=opts.validate, config=problem.exact)
        points.append({"t_s": float(times[i]), "cost": v.cost_mean, "log_gains": held[i].tolist()})
    return {
        "width": width,
        "method": method,
        "seed": seed,
        "start_cost": r["before"]["cost"],
        "after_cost": r["after"]["cost"],
        "after_se": r["after"]["metrics"]["cost_se"],
        "judge_rigs": opts.validate,  # held-out rigs of every cost here (runs without this field: 16)
        "optimisation_s": r["optimisation_s"],
        "compile_s": r["compile_s"],
        "steps_done": r["steps_done"],
        "n_rollouts": r["n_rollouts"],
        "curve": [{"t_s": 0.0, "cost": r["before"]["cost"]}] + points,
        # the gains the run returned, so they can be scored again later (e.g. on more rigs)
        "gains_after": T.gains_to_json(rep.gains, setup.names),
        "wall_s": wall,
        "options": {k: v for k, v in extra.items()},
        # the mixed estimator's weight of the first order at each step (absent otherwise)
        **({"mixed_alpha": r["mixed_alpha"]} if r.get("mixed_alpha") else {}),
        "selected": r.get("selected"),
    }


def judge_rigs(run: dict) -> int:
    """Held-out rigs that scored a stored run (runs stored before the field existed had 16)."""
    return run.get("judge_rigs", 16)


def rescore(runs: list, tags: set) -> list:
    """The stored runs tagged ``tags`` (all: empty) scored again by today's judge (``tune``'s
    default held-out count, its key): the end point from ``gains_after``, the start, and every
    curve point that kept its log-gains; the costs they had go to ``judged_before``. A run
    already scored by today's judge, or without its end point, is left as it is."""
    n = S.DEFAULT_VALIDATE
    todo = [r for r in runs if (not tags or r.get("tag", "") in tags) and "gains_after" in r and judge_rigs(r) != n]
    problems = {}
    for r in todo:
        w = WIDTHS[r["width"]]
        if r["width"] not in problems:
            opts = S.TuneOptions(
                method="cmaes", tune=w["tune"], per_muscle=w["per_muscle"], budget_s=w["budget_s"], no_paper_check=True
            )
            problems[r["width"]] = S.prepare(opts, nominal_rig(), inputs.Overrides.collect())
        problem = problems[r["width"]]
        setup = problem.setup

        def score(gains):
            return T.validate(setup, gains, key=S.heldout_key(r["seed"]), n=n, config=problem.exact)

        after = score(T.unflatten(setup.base_gains, setup.names, jnp.asarray(stored_gains(r["gains_after"], setup.names))))
        start = score(setup.base_gains)
        r["judged_before"] = {
            "judge_rigs": judge_rigs(r),
            "start_cost": r["start_cost"],
            "after_cost": r["after_cost"],
            "curve": [{"t_s": p["t_s"], "cost": p["cost"]} for p in r["curve"]],
        }
        for p in r["curve"][1:-1]:
            if "log_gains" in p:
                p["cost"] = score(T.unflatten(setup.base_gains, setup.names, jnp.exp(jnp.asarray(p["log_gains"])))).cost_mean
            else:
                p["cost"] = None  # the held iterate was not kept: only its old judge's cost remains
        r["curve"][0]["cost"], r["curve"][-1]["cost"] = start.cost_mean, after.cost_mean
        r["curve"] = [p for p in r["curve"] if p["cost"] is not None]
        r.update(start_cost=start.cost_mean, after_cost=after.cost_mean, after_se=after.cost_se, judge_rigs=n)
        print(
            f"{r['width']:10s} {r['method']:8s} seed {r['seed']} {r.get('tag', '')!r}: {r['judged_before']['after_cost']:.5f} "
            f"({r['judged_before']['judge_rigs']} rigs) → {after.cost_mean:.5f} ± {after.cost_se:.5f} ({n} rigs)",
            file=sys.stderr,
            flush=True,
        )
    return runs


def stored_gains(gains_json: dict, names) -> np.ndarray:
    """The flat gains (not their logs) of a stored ``gains_after`` (``tune.gains_to_json``'s form)."""
    return np.concatenate([np.ravel(gains_json["gains"][name]) for name in names])


def plot(runs: list, path: Path, tags: tuple = ()) -> None:
    """Held-out cost of the iterate each run held against wall time, for the runs scored by
    today's judge (and tagged one of ``tags``, where given): a colour per method and variant (the
    defaults and the tags asked for bold), a line style per seed."""
    runs = [r for r in runs if judge_rigs(r) == S.DEFAULT_VALIDATE and (not tags or r.get("tag", "") in tags)]
    widths = [w for w in WIDTHS if any(r["width"] == w for r in runs)]
    fig, axes = plt.subplots(1, len(widths), figsize=(7 * len(widths), 8.0), squeeze=False)
    variants = sorted({(r["method"], r.get("tag", "")) for r in runs}, key=lambda v: (v[1] != "", v))
    palette = ["C0", "C3", "C2", "C1", "C4", "C5", "C6", "C7", "C8", "C9", "k", "tab:olive"]
    colours = {v: palette[i % len(palette)] for i, v in enumerate(variants)}
    seeds = sorted({r["seed"] for r in runs})
    bold = lambda v: not v[1] or v[1] in tags  # noqa: E731
    styles = dict(zip(seeds, ["-", "--", ":", "-.", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 3)), (0, (8, 2))] * 4))
    for ax, width in zip(axes[0], widths):
        shown = set()
        for r in (r for r in runs if r["width"] == width):
            v = (r["method"], r.get("tag", ""))
            label = None if v in shown else (f"{v[0]} {v[1]}" if v[1] else f"{v[0]} (defaults)")
            shown.add(v)
            ax.plot(
                [p["t_s"] for p in r["curve"]],
                [p["cost"] for p in r["curve"]],
                marker="o",
                ms=3,
                ls=styles[r["seed"]],
                lw=2.0 if bold(v) else 1.0,
                alpha=1.0 if bold(v) else 0.5,  # the defaults in front, the variants behind
                color=colours[v],
                label=label,
            )
        ax.set_xlabel("seconds of optimisation (compilation excluded)")
        ax.set_ylabel("held-out cost of the iterate held (exact path)")
        ax.set_yscale("log")  # a cliff crossing is 2–10× the cost; the differences that decide are %
        ax.set_title(
            f"{width} gains, budget {WIDTHS[width]['budget_s']:g} s, {S.DEFAULT_VALIDATE} held-out rigs; seeds "
            + ", ".join(str(s) for s in seeds)
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=1)  # below: the curves stay visible
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", default="3,4,5")
    ap.add_argument("--widths", default="shared,per-muscle")
    ap.add_argument("--methods", default="cmaes,gradient")
    ap.add_argument("--resume", action="store_true", help="skip the runs already in race.json")
    ap.add_argument("--smoothing", type=float, help="the gradient's --smoothing (default: the tuner's)")
    ap.add_argument("--lr", type=float, help="the gradient's --lr (default: the tuner's)")
    ap.add_argument("--schedule", help="the gradient's --schedule (default: the tuner's)")
    ap.add_argument("--line-search", help="the gradient's --line-search (default: the tuner's)")
    ap.add_argument("--margin", type=float, help="the gradient's --margin (default: the tuner's)")
    ap.add_argument("--mode", help="the gradient's --mode (default: the tuner's)")
    ap.add_argument("--retreat", type=float, help="the gradient's --retreat (default: the tuner's)")
    ap.add_argument("--select-every", type=int, help="the gradient's --select-every (default: the tuner's)")
    ap.add_argument("--select-path", help="the gradient's --select-path (default: the tuner's)")
    ap.add_argument("--select-batch", type=int, help="the gradient's --select-batch (default: the tuner's)")
    ap.add_argument("--estimator", help="the gradient's --estimator (default: the tuner's)")
    ap.add_argument("--batch", type=int, help="the gradient's --batch (default: the tuner's)")
    ap.add_argument("--window", type=float, help="the gradient's --window in seconds (default: none)")
    ap.add_argument("--hard-rigs", type=int, help="the gradient's --hard-rigs (default: the tuner's)")
    ap.add_argument("--hard-rank", help="the gradient's --hard-rank (default: the tuner's)")
    ap.add_argument(
        "--tag",
        action="append",
        default=[],
        help="a label stored with each run (variants of one method); with --plot-only or --rescore, "
        "the runs to take (repeat it for several)",
    )
    ap.add_argument("--plot-only", action="store_true", help="redraw race.png from race.json (the runs tagged --tag, or all)")
    ap.add_argument(
        "--rescore",
        action="store_true",
        help="score the stored runs (those tagged --tag, or all) again with today's judge, then redraw",
    )
    a = ap.parse_args(argv)
    out = Path(a.out)
    if a.rescore:
        store = out / "race.json"
        data = json.loads(store.read_text())
        data["runs"] = rescore(data["runs"], set(a.tag))
        write_json(store, data)
        plot(data["runs"], out / "race.png")
        return 0
    if a.plot_only:
        plot(json.loads((out / "race.json").read_text())["runs"], out / "race.png", tuple(a.tag))
        return 0
    if len(a.tag) > 1:
        print("--tag: one label for the runs made (several only with --plot-only or --rescore)", file=sys.stderr)
        return 2
    tag = a.tag[0] if a.tag else ""
    out.mkdir(parents=True, exist_ok=True)
    store = out / "race.json"
    runs = json.loads(store.read_text())["runs"] if a.resume and store.exists() else []
    done = {(r["width"], r["method"], r["seed"], r.get("tag", "")) for r in runs}
    for width in a.widths.split(","):
        if width not in WIDTHS:
            print(f"--widths: unknown {width!r}; allowed: {', '.join(WIDTHS)}", file=sys.stderr)
            return 2
        for seed in (int(s) for s in a.seeds.split(",")):
            for method in a.methods.split(","):
                if (width, method, seed, tag) in done:
                    continue
                extra = {
                    k: v
                    for k, v in (
                        ("smoothing", a.smoothing),
                        ("lr", a.lr),
                        ("schedule", a.schedule),
                        ("line_search", a.line_search),
                        ("margin", a.margin),
                        ("mode", a.mode),
                        ("retreat", a.retreat),
                        ("select_every", a.select_every),
                        ("select_path", a.select_path),
                        ("select_batch", a.select_batch),
                        ("estimator", a.estimator),
                        ("batch", a.batch),
                        ("window", a.window),
                        ("hard_rigs", a.hard_rigs),
                        ("hard_rank", a.hard_rank),
                    )
                    if v is not None and method == "gradient"
                }
                r = one_run(width, method, seed, extra) | {"tag": tag}
                runs.append(r)
                print(
                    f"{width:10s} {method:8s} seed {seed}: {r['start_cost']:.5f} → {r['after_cost']:.5f} "
                    f"({r['steps_done']} steps, compile {r['compile_s']:.0f} s)",
                    file=sys.stderr,
                    flush=True,
                )
                write_json(store, {"runs": runs, "date": time.strftime("%Y-%m-%d")})
    plot(runs, out / "race.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
