"""Why truncated gradient windows help the tuner: the bias and the spread of the windowed gradient.

    python -m experiments.window_study --out DIR [--quick] [--windows 0,1,2.5,5]

``pamjax tune``'s own six-gain problem (default set, paper sinusoid, 10 s, the smooth gradient path
with its 4 substeps), at the tuner's start and half-way to CMA-ES's seed-3 end point (read from
docs/race.json; the valley the gradient does not reach, docs/results.md "Why seed 3 is lost"). For
every window length W (0: the whole rollout; ``pamjax tune --window``) it computes every rig's own
gradient on R rigs of the set (set A) and reports

* **bias**: the cosine between the R-rig mean of the windowed gradient and the R-rig mean of the
  whole rollout's (the gradient of the sample-average cost the tuner minimises);
* **spread**: for the R/8 disjoint minibatches of 8 rigs (the tuner's batch), the cosine of each
  minibatch's mean to the R-rig mean of its own window, and to the whole rollout's R-rig mean;
* **the sign test**: the fraction of (minibatch, gain) pairs whose sign agrees with the whole
  rollout's R-rig mean (Adam's first steps are the signs);
* **descent**: the exact-path cost on R_B other rigs (set B, drawn like the held-out rigs: the race's
  judge) after Adam's first two steps from the point, x − 0.1·sign(ḡ), for every minibatch's ḡ
  and for the R-rig mean's, relative to the cost at the point.

Writes ``window_study.json`` and ``window_study.png`` (docs/window_study.png is results.md's copy).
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

from experiments.cliff_map import CMAES_TAG, end_point  # noqa: E402
from experiments.race import stored_gains  # noqa: E402
from pamjax import inputs  # noqa: E402
from pamjax import progress as progress_mod  # noqa: E402
from pamjax.outdir import write_json  # noqa: E402
from pamjax.params import nominal_rig  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402

MINIBATCH = 8  # the tuner's --batch
SIGN_STEP = 0.1  # log-gain per coordinate: two of Adam's first steps at the tuner's lr 0.05
CHUNK = 16  # rigs per reverse pass (bounds the tape; one compile per window)
STUDY_STREAM = 0x3D1  # fold_in tag of set A's rigs, apart from every stream the tuner draws


def cosine(a, b) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def per_rig_gradients_fn(setup: T.TuneSetup, chunk: int):
    """(x, rigs (R), keys (R,)) → (costs (R,), gradients (R, P)): every rig's cost on the gradient
    path and its own exact gradient in the log-gains, ``chunk`` rigs per reverse pass (the rows'
    cotangents of the sum); compiled once, for every point it is called at."""
    costs_of = T.rollout_costs_fn(setup)

    @jax.jit
    def one(x, rigs, keys):
        rows = jnp.broadcast_to(x, (keys.shape[0], x.size))
        f, pull = jax.vjp(lambda r: costs_of(r, rigs, keys), rows)
        return f, pull(jnp.ones_like(f))[0]

    def gradients(x, rigs, keys):
        n = keys.shape[0]
        out = [one(x, jax.tree.map(lambda a, i=i: a[i : i + chunk], rigs), keys[i : i + chunk]) for i in range(0, n, chunk)]
        return np.concatenate([np.asarray(f) for f, _ in out]), np.concatenate([np.asarray(g) for _, g in out])

    return gradients


def run(out: Path, *, quick: bool, windows: list[float], race: Path, seed: int) -> dict:
    """The study; ``windows`` in seconds, 0 (the whole rollout, the reference) among them."""
    duration, n_a, n_b, chunk = (3.0, 8, 4, 4) if quick else (10.0, 64, 32, CHUNK)
    if quick:  # the quick run's rollouts are 3 s: the longer windows would be the whole rollout
        windows = [w for w in windows if w <= duration]
    elif max(windows) > duration:
        raise SystemExit(f"--windows: {max(windows):g} s is longer than the rollouts ({duration:g} s)")
    mb = 4 if quick else MINIBATCH
    base, overrides = nominal_rig(), inputs.Overrides.collect()

    def problem(window):
        opts = S.TuneOptions(method="gradient", steps=1, duration=duration, window=window, seed=seed, no_paper_check=True)
        return S.prepare(opts, base, overrides)

    judge = problem(0.0)  # validation runs the exact path whatever the window: one validator for all
    x0 = np.log(T.flat_gains(judge.setup.base_gains, judge.setup.names))
    points = {"start": x0}
    if not quick:
        cm = end_point(json.loads(race.read_text())["runs"], "cmaes", 3, CMAES_TAG)
        xc = np.log(stored_gains(cm["gains_after"], judge.setup.names))
        points["half-way to CMA-ES (seed 3)"] = x0 + 0.5 * (xc - x0)
    rigs_a, keys_a = T.minibatch(judge.setup, jax.random.fold_in(jax.random.PRNGKey(seed), STUDY_STREAM), 0, n=n_a)
    key_b = jax.random.fold_in(S.heldout_key(seed), 1)  # like the held-out rigs, not the race's own

    def judged(x) -> float:
        gains = T.unflatten(judge.setup.base_gains, judge.setup.names, jnp.exp(jnp.asarray(x)))
        return T.validate(judge.setup, gains, key=key_b, n=n_b, config=judge.exact).cost_mean

    gradients = {w: per_rig_gradients_fn(problem(w).setup, chunk) for w in windows}
    groups = np.arange(n_a).reshape(-1, mb)
    bar = progress_mod.bar(len(points) * len(windows) * (1 + len(groups) + 1) + len(points), "window study", "passes")
    result = {"names": list(judge.setup.names), "duration_s": duration, "rigs_a": n_a, "rigs_b": n_b, "minibatch": mb}
    result["sign_step"], result["points"] = SIGN_STEP, {}
    for label, x in points.items():
        j_b = judged(x)
        bar.update(1)
        grads, rows = {}, []
        for w in windows:
            t0 = time.perf_counter()
            costs, g = gradients[w](jnp.asarray(x), rigs_a, keys_a)
            grads[w] = (costs, g, time.perf_counter() - t0)
            bar.update(1)
        whole = grads[0.0][1].mean(axis=0)
        for w in windows:
            costs, g, took = grads[w]
            mean = g.mean(axis=0)
            mbs = np.stack([g[i].mean(axis=0) for i in groups])
            steps = [judged(x - SIGN_STEP * np.sign(m)) / j_b - 1 for m in (*mbs, mean)]
            bar.update(len(mbs) + 1)
            rows.append(
                {
                    "window_s": w,
                    "gradient_s": took,
                    "cost_a": float(costs.mean()),
                    "mean_gradient": mean.tolist(),
                    "norm_per_rig": np.linalg.norm(g, axis=1).tolist(),
                    "bias_cosine": cosine(mean, whole),
                    "minibatch_cosine_own": [cosine(m, mean) for m in mbs],
                    "minibatch_cosine_whole": [cosine(m, whole) for m in mbs],
                    "sign_agreement": float(np.mean(np.sign(mbs) == np.sign(whole))),
                    "descent_minibatch": steps[:-1],
                    "descent_mean": steps[-1],
                }
            )
        result["points"][label] = {"x": np.asarray(x).tolist(), "cost_b": j_b, "windows": rows}
    bar.close()
    write_json(out / "window_study.json", result)
    plot(result, out / "window_study.png")
    return result


def plot(r: dict, path: Path) -> None:
    fig, axes = plt.subplots(len(r["points"]), 3, figsize=(13, 3.6 * len(r["points"])), squeeze=False)
    for ax, (label, p) in zip(axes, r["points"].items(), strict=True):
        rows = p["windows"]
        pos = np.arange(len(rows))
        names = ["whole" if w["window_s"] == 0 else f"{w['window_s']:g} s" for w in rows]
        a = ax[0]
        a.boxplot([w["norm_per_rig"] for w in rows], positions=pos, widths=0.5)
        a.set_yscale("log")
        a.set_ylabel("|∇J| of one rig (log-gains)")
        a.set_title(f"{label}: each rig's gradient", fontsize=9)
        a = ax[1]
        for k, w in enumerate(rows):
            a.plot(np.full(len(w["minibatch_cosine_whole"]), k - 0.1), w["minibatch_cosine_whole"], "o", color="C0", ms=4)
            a.plot(k, w["bias_cosine"], "k_", ms=18, mew=2)
            a.plot(np.full(len(w["minibatch_cosine_own"]), k + 0.1), w["minibatch_cosine_own"], "s", color="C1", ms=4)
        a.plot([], [], "o", color="C0", label=f"minibatch of {r['minibatch']} to the whole rollout's mean")
        a.plot([], [], "s", color="C1", label="minibatch to its own window's mean")
        a.plot([], [], "k_", ms=12, mew=2, label=f"{r['rigs_a']}-rig mean to the whole rollout's")
        a.axhline(0, color="grey", lw=0.5)
        a.set_ylim(-1.05, 1.05)
        a.set_ylabel("cosine")
        a.legend(fontsize=6, loc="lower left")
        a.set_title("bias and spread of the direction", fontsize=9)
        a = ax[2]
        for k, w in enumerate(rows):
            a.plot(np.full(len(w["descent_minibatch"]), k), 100 * np.asarray(w["descent_minibatch"]), "o", color="C2", ms=4)
            a.plot(k, 100 * w["descent_mean"], "k*", ms=10)
        a.plot([], [], "o", color="C2", label="a minibatch's signs")
        a.plot([], [], "k*", label=f"the {r['rigs_a']}-rig mean's signs")
        a.axhline(0, color="grey", lw=0.5)
        a.set_ylabel(f"held-out cost change (%), {r['rigs_b']} rigs, exact path")
        a.set_title(f"after x − {r['sign_step']:g}·sign(∇J)", fontsize=9)
        a.legend(fontsize=6)
        for a in ax:
            a.set_xticks(pos, names)
            a.set_xlabel("gradient window")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--windows", default="0,1,2.5,5", help="window lengths in s (0: the whole rollout; must include 0)")
    ap.add_argument("--race", default="docs/race.json", help="the race.json with CMA-ES's seed-3 end point")
    ap.add_argument("--seed", type=int, default=0, help="the rigs' seed")
    ap.add_argument("--quick", action="store_true", help="3 s rollouts, 8 and 4 rigs, the start only (windows up to 3 s)")
    ap.add_argument("--plot-only", action="store_true", help="redraw window_study.png from the --out folder's json")
    a = ap.parse_args(argv)
    out = Path(a.out)
    if a.plot_only:
        plot(json.loads((out / "window_study.json").read_text()), out / "window_study.png")
        return 0
    try:
        windows = sorted({float(w) for w in a.windows.split(",")})
    except ValueError:
        print(f"--windows {a.windows!r}: comma-separated seconds, e.g. 0,1,2.5,5", file=sys.stderr)
        return 2
    if 0.0 not in windows or min(windows) < 0:
        print(
            f"--windows {a.windows!r}: must include 0 (the whole rollout, the reference) and no negative length", file=sys.stderr
        )
        return 2
    out.mkdir(parents=True, exist_ok=True)
    r = run(out, quick=a.quick, windows=windows, race=Path(a.race), seed=a.seed)
    for label, p in r["points"].items():
        for w in p["windows"]:
            print(
                f"{label:28s} window {w['window_s']:4g} s: bias cos {w['bias_cosine']:+.3f}, minibatch cos to whole "
                f"{np.median(w['minibatch_cosine_whole']):+.3f} (median), signs {w['sign_agreement']:.2f}, "
                f"descent {100 * np.median(w['descent_minibatch']):+.2f} % (median) / {100 * w['descent_mean']:+.2f} % (mean's)",
                file=sys.stderr,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
