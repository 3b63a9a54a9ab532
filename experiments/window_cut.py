"""What a truncated-gradient window should cut: the gradient at a tuned point with each cut,
against central differences of the cost it is the gradient of.

    python -m experiments.window_cut RUN --out DIR [--iterate returned|final|STEP]
        [--rigs 64] [--batch 16] [--cuts all,plant,full] [--h 0.02,0.05,0.1]

Why: the gradient tuner cuts derivatives at every window start (``--window``, 2.5 s), so a
gain's effect is seen only inside a window. With ``all`` (:attr:`pamjax.plant.SimConfig.window_cut`)
the controller's state is cut too, and the POARC's observer and adaptive estimates integrate
over the whole rollout: what a gain did to them before the window is lost. With ``plant`` only
the plant's state (and the angle buffer) is cut, where the chaotic part of the derivative grows;
``full`` is no window at all. Which one points downhill is measured here (docs/results.md,
"What a window cuts").

Rebuilds ``RUN``'s problem (:func:`experiments.tail_judge.problem_of`: runs on the default
nominal rig whose only overrides are gains) and takes its returned gains, its last iterate
(``final``) or the iterate of history row ``STEP``. On ``--rigs`` rigs drawn with a key no tuner,
report or judge uses (the run's held-out key folded with :data:`CUT_STREAM`), in batches of
``--batch`` and in forward mode (windows one after another), it computes for every cut of
``--cuts`` the mean gradient of the tuner's smooth-path cost and its standard error over the
batches; then, for every cut, the cost's central difference along the unit descent direction
d = −g/|g| at each step h of ``--h`` (in log gain), on the same rigs and noise, against the
slope g·d the gradient predicts. The cost is the same for every cut (only derivatives differ),
so the differences are those of the one objective the tuner descends.

Writes ``window_cut.json`` in ``--out`` after every cut (atomically: an interrupted study keeps
the cuts it has and resumes with the rest) and ``window_cut.png``: each cut's gradient
components (with ±1 standard error) and the slopes the differences measure along each cut's
direction.
"""

from __future__ import annotations

import argparse
import dataclasses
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

from experiments import tail_judge as TJ  # noqa: E402
from experiments.line_scan import exit_code, finished_run  # noqa: E402
from pamjax import progress as progress_mod  # noqa: E402
from pamjax.outdir import write_json, write_json_atomic  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402

CUT_STREAM = 5151  # fold_in tag of the study's rigs, on top of the run's held-out key
CUTS = ("all", "plant", "full")


def iterate_of(run: Path, setup: T.TuneSetup, which: str) -> np.ndarray:
    """The log-gains of ``which``: ``returned``, ``final`` or a history row's step number."""
    if which in ("returned", "final"):
        return TJ.log_gains(run, setup, which)
    try:
        step = int(which)
    except ValueError:
        TJ.refuse(f"--iterate {which}: allowed: returned, final or a step number of history.csv")
    return TJ.history_log_gains(run, step, f"--iterate {which}")


def cut_config(setup: T.TuneSetup, cut: str):
    """The tuner's smooth path with its windows one after another, cutting ``cut``."""
    config = dataclasses.replace(setup.grad_config, parallel_windows=False)
    if cut == "full" or not config.gradient_window:
        return dataclasses.replace(config, gradient_window=0, window_cut="all")
    return dataclasses.replace(config, window_cut=cut)


def batches(setup: T.TuneSetup, seed: int, rigs: int, batch: int) -> list:
    key = jax.random.fold_in(S.heldout_key(seed), CUT_STREAM)
    return [T.minibatch(setup, key, i, batch) for i in range(rigs // batch)]


def gradient(setup: T.TuneSetup, cut: str, x: np.ndarray, draws: list, bar=None) -> dict:
    """The mean cost and gradient over the batches ``draws`` with ``cut``, and the gradient's
    standard error over them (forward mode: one tangent per tuned number)."""
    forward = dataclasses.replace(setup, mode="forward")
    vg = jax.jit(T.value_and_jacfwd(T.batch_cost_fn(forward, cut_config(setup, cut), perturb=True)))
    values, grads = [], []
    for rigs, keys in draws:
        v, g = vg(jnp.asarray(x), rigs, keys)
        values.append(float(v))
        grads.append(np.asarray(g))
        if bar is not None:
            bar.update(1)
    g = np.mean(grads, axis=0)
    se = np.std(grads, axis=0, ddof=1) / np.sqrt(len(grads)) if len(grads) > 1 else np.full_like(g, np.nan)
    return {"cost": float(np.mean(values)), "g": g.tolist(), "se": se.tolist()}


def slopes(setup: T.TuneSetup, x: np.ndarray, g: np.ndarray, hs, draws: list, bar=None) -> list[dict]:
    """Central differences of the batches' mean smooth-path cost along d = −g/|g| at each h, and
    the slope g·d (= −|g|) the gradient predicts."""
    cost = jax.jit(T.batch_cost_fn(setup, cut_config(setup, "full"), perturb=True))
    d = -g / np.linalg.norm(g)

    def J(z):
        return float(np.mean([float(cost(jnp.asarray(z), rigs, keys)) for rigs, keys in draws]))

    rows = []
    for h in hs:
        plus, minus = J(x + h * d), J(x - h * d)
        rows.append({"h": float(h), "plus": plus, "minus": minus, "slope": (plus - minus) / (2 * h), "predicted": float(g @ d)})
        if bar is not None:
            bar.update(1)
    return rows


def plot(result: dict, path: Path):
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    names = result["names"]
    cuts = [c for c in CUTS if c in result["cuts"]]
    width = 0.8 / max(len(cuts), 1)
    for i, c in enumerate(cuts):
        r = result["cuts"][c]
        pos = np.arange(len(names)) + (i - (len(cuts) - 1) / 2) * width
        ax.bar(pos, r["g"], width, yerr=r["se"], label=c, color=f"C{i}", capsize=2)
        hs = [s["h"] for s in r["slopes"]]
        bx.plot(hs, [s["slope"] for s in r["slopes"]], "o-", color=f"C{i}", label=f"{c}: measured")
        bx.axhline(r["slopes"][0]["predicted"] if r["slopes"] else np.nan, color=f"C{i}", ls=":", label=f"{c}: predicted")
    ax.set_xticks(np.arange(len(names)), names, rotation=30, fontsize=8)
    ax.set_ylabel("∂ cost / ∂ log gain")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.legend(fontsize=8)
    bx.set_xscale("log")
    # a cliff's slope is hundreds of times the gradient's: linear near zero, logarithmic beyond
    scale = max((abs(result["cuts"][c]["slopes"][0]["predicted"]) for c in cuts if result["cuts"][c]["slopes"]), default=0.0)
    if scale > 0:
        bx.set_yscale("symlog", linthresh=scale / 10)
        bx.set_yticks([t for t in bx.get_yticks() if t == 0 or abs(t) >= scale])
    bx.axhline(0.0, color="k", lw=0.5)
    bx.set_xlabel("h (log gain)")
    bx.set_ylabel("slope of the cost along −g/|g|")
    bx.legend(fontsize=7)
    fig.suptitle(f"{Path(result['run']).name}, {result['iterate']}, {result['rigs']} rigs: what a window cuts", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    """The command; bad input returns exit code 2 (:func:`experiments.line_scan.exit_code`)."""
    return exit_code(_main, argv)


def _main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a finished pamjax tune folder (its problem is rebuilt)")
    ap.add_argument("--iterate", default="returned", help="returned (default), final or a step number of history.csv")
    ap.add_argument("--rigs", type=int, default=64, help="rigs (default 64), a multiple of --batch")
    ap.add_argument("--batch", type=int, default=16, help="rigs per batch (default 16)")
    ap.add_argument("--cuts", default=",".join(CUTS), help="all, plant, full, comma-separated (default all three)")
    ap.add_argument("--h", default="0.02,0.05,0.1", help="steps of the central differences, log gain (default 0.02,0.05,0.1)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    cuts = tuple(c.strip() for c in a.cuts.split(",") if c.strip())
    if not cuts or any(c not in CUTS for c in cuts):
        TJ.refuse(f"--cuts {a.cuts}: allowed: all, plant, full, comma-separated")
    if a.batch < 1 or a.rigs < a.batch or a.rigs % a.batch:
        TJ.refuse(f"--rigs {a.rigs} --batch {a.batch}: --rigs must be a positive multiple of --batch")
    try:
        hs = tuple(float(h) for h in a.h.split(","))
    except ValueError:
        hs = ()
    if not hs or not all(0 < h <= 1 for h in hs):
        TJ.refuse(f"--h {a.h}: steps in (0, 1] log gain, comma-separated")
    run = finished_run(a.run, "RUN")
    problem, seed = TJ.problem_of(run)
    setup = problem.setup
    x = iterate_of(run, setup, a.iterate)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "window_cut.json"
    settings = {"run": str(run.resolve()), "iterate": a.iterate, "seed": seed, "rigs": a.rigs, "batch": a.batch, "h": list(hs)}
    result = json.loads(path.read_text()) if path.exists() else {}
    if {k: result.get(k) for k in settings} != settings:
        window = setup.grad_config.gradient_window * setup.grad_config.control_period
        result = settings | {
            "names": list(T.flat_names(setup.base_gains, setup.names)),
            "x": x.tolist(),
            "window_s": window,
            "cuts": {},
        }
    draws = batches(setup, seed, a.rigs, a.batch)
    todo = [c for c in cuts if c not in result["cuts"]]
    bar = progress_mod.bar(len(todo) * (len(draws) + len(hs)), "window cut", "evaluations")
    for c in todo:
        r = gradient(setup, c, x, draws, bar)
        r["slopes"] = slopes(setup, x, np.asarray(r["g"]), hs, draws, bar)
        result["cuts"][c] = r
        write_json_atomic(path, result)  # after every cut: an interrupted study keeps what it computed
        bar.write(
            f"{c}: |g| {np.linalg.norm(r['g']):.3g}, slope along −g/|g| predicted {r['slopes'][0]['predicted']:.3g}, "
            + ", ".join(f"h {s['h']:g}: {s['slope']:.3g}" for s in r["slopes"])
        )
    bar.close()
    done = [c for c in CUTS if c in result["cuts"]]
    g = {c: np.asarray(result["cuts"][c]["g"]) for c in done}
    result["cosines"] = {
        f"{a_}/{b_}": float(g[a_] @ g[b_] / np.linalg.norm(g[a_]) / np.linalg.norm(g[b_]))
        for i, a_ in enumerate(done)
        for b_ in done[i + 1 :]
    }
    write_json(path, result)
    plot(result, out / "window_cut.png")
    print(f"wrote {path} and {out / 'window_cut.png'}; cosines {result['cosines']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
