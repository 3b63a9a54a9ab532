"""The identify → tune loop on a plant the controller does not know: do gains tuned on a fitted rig
beat the defaults and the nominal-tuned gains on realistic rigs they were never tuned on?

    python -m experiments.identify_tune_loop [--quick] [--resume] --out DIR

(a) Record a 20 s identification log from ``pamjax.realistic_rig()`` (the POARC on the nominal
    model plus a PRBS dither, with every unmodelled effect on and the sensors' noise, quantization
    and calibration error in what is logged), as a lab would log it: ``DIR/log.csv``.
(b) ``pamjax fit rig`` on it (its default free parameters plus the valves' switching times):
    ``DIR/fitted/`` (``fit.json``, ``rig.toml``, ``uncertainty.toml``).
(c) ``pamjax tune`` twice with the same budget: on the nominal rig with the nominal model and the
    default set (``DIR/tune_nominal/``), and on the fitted rig as plant *and* model with the fit's
    uncertainty set (``--config fitted/rig.toml --model fitted/rig.toml --uncertainty
    fitted/uncertainty.toml``, ``DIR/tune_fitted/``).
(d) Score the default, the nominal-tuned and the fitted-tuned gains, each with the nominal and
    with the fitted model in the controller, on the same held-out realistic rigs (the default set
    drawn around ``realistic_rig()``, a key no tuner used), exact ``pwm`` path: ``DIR/loop.json``
    and ``DIR/loop.png``.

Stages (a)–(c) are done through the ``pamjax`` command itself, so the loop is the user's. With
``--resume`` a stage whose outputs are already in DIR is not run again, so an interrupted loop
continues where it stopped.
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

import pamjax as pj  # noqa: E402
from pamjax import compiler, inputs, logs  # noqa: E402
from pamjax import sweep as sweep_mod  # noqa: E402
from pamjax import uncertainty as unc  # noqa: E402
from pamjax.cli import main as pamjax_main  # noqa: E402
from pamjax.metrics import metrics as compute_metrics  # noqa: E402
from pamjax.outdir import write_json  # noqa: E402
from pamjax.plant import SimConfig  # noqa: E402
from pamjax.tuning import identify as ident  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402
from pamjax.tuning.result import Validation  # noqa: E402

GAINS = ("default", "nominal_tuned", "fitted_tuned")
MODELS = ("nominal", "fitted")
FIT_FREE = ",".join((*ident.RIG_DEFAULT_FREE, "valve.t_on", "valve.t_off"))


def _say(*a):
    print(*a, file=sys.stderr, flush=True)


def _pamjax(argv: list[str]) -> None:
    _say("$ pamjax " + " ".join(argv))
    code = pamjax_main(argv)
    if code not in (0, None):
        raise SystemExit(f"pamjax {argv[0]} failed with exit code {code}")


def record_log(out: Path, seed: int, duration: float) -> Path:
    path = out / "log.csv"
    log = ident.synthetic_rig_log(pj.realistic_rig(), duration=duration, key=jax.random.PRNGKey(seed))
    logs.write_rig_log(
        path, log, f"identification run on pamjax.realistic_rig(): POARC + PRBS dither, {duration:g} s, seed {seed}"
    )
    return path


def load_gains(path: Path):
    over = inputs.Overrides.collect([str(path)])
    return inputs.apply_gain_overrides(pj.default_poarc_gains(), over.gains)


def scorer(*, n: int, duration: float, key):
    """(gains, model) → objective and L2 of the POARC on ``n`` held-out realistic rigs (the default
    set drawn around ``realistic_rig()``), exact ``pwm`` path; one compile for every cell."""
    base = pj.realistic_rig()
    uset = unc.load_set("default").free_on(base)[0]
    rigs, _ = unc.sample(uset, key, n, base)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, 10_000 + i))(jnp.arange(n))
    rigs, keys = sweep_mod.shard_batch((rigs, keys))
    config = SimConfig(valve_mode="pwm", unmodelled=True)
    objective = T.Objective()  # the tuner's default objective, the one both tunes minimised

    def one(gains, model, rig, k):
        tr = pj.simulate(pj.POARC(), gains, rig, pj.paper_sine(), duration=duration, model=model, config=config, key=k)
        return T.rollout_cost(tr, rig, objective), compute_metrics(tr, rig, config.control_period)

    run = compiler.jit(jax.vmap(one, in_axes=(None, None, 0, 0)))

    def score(gains, model) -> dict:
        v = Validation.of(*run(gains, model, rigs, keys))
        return {
            "objective_mean": v.cost_mean,
            "objective_p95": v.cost_p95,
            "L2_mean_deg": v.L2_deg_mean,
            "L2_p95_deg": v.L2_deg_p95,
            "u_tv_per_s_mean": v.u_tv_per_s_mean,
            "n_diverged": v.n_diverged,
        }

    return score


def verdict(cells: dict) -> dict:
    """Whether the fitted-tuned gains (with their own model) beat both others on every measure."""
    best = cells["fitted_tuned|fitted"]
    out = {}
    for other in ("default|nominal", "nominal_tuned|nominal"):
        o = cells[other]
        out[other] = {
            "objective": best["objective_mean"] < o["objective_mean"],
            "L2_p95_x": best["L2_p95_deg"][0] < o["L2_p95_deg"][0],
            "L2_p95_y": best["L2_p95_deg"][1] < o["L2_p95_deg"][1],
        }
    out["goal_met"] = all(all(v.values()) for k, v in out.items() if k != "goal_met")
    return out


def plot(path: Path, cells: dict) -> None:
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    labels = [f"{g.replace('_', ' ')}\n{m} model" for g in GAINS for m in MODELS]
    keys = [f"{g}|{m}" for g in GAINS for m in MODELS]
    colors = ["0.6", "0.75", "C0", "C9", "C3", "C1"]
    for ax, (title, get) in zip(
        axes,
        (
            ("objective (mean over held-out rigs)", lambda c: c["objective_mean"]),
            ("p95 L2[e] x (deg)", lambda c: c["L2_p95_deg"][0]),
            ("p95 L2[e] y (deg)", lambda c: c["L2_p95_deg"][1]),
        ),
    ):
        ax.bar(range(len(keys)), [get(cells[k]) for k in keys], color=colors)
        ax.set_xticks(range(len(keys)), labels, fontsize=7, rotation=60, ha="right")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle("Gains on held-out realistic rigs: defaults, tuned on the nominal rig, tuned on the fitted rig")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(out: Path, *, quick: bool, resume: bool, seed: int) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    budget = 60 if quick else 180
    batch, duration, n_score = (4, 5.0, 32) if quick else (8, 5.0, 32)
    t0 = time.perf_counter()
    times = {}
    common = ["--seed", str(seed), "--quiet"]

    def stage(name, done: Path, fn):
        t = time.perf_counter()
        if resume and done.exists():
            _say(f"[{name}] kept from the earlier run ({done})")
        else:
            fn()
        times[name] = round(time.perf_counter() - t, 1)

    log = out / "log.csv"
    stage("a_log", log, lambda: record_log(out, seed, 20.0))
    fitted = out / "fitted"
    fit_argv = ["fit", "rig", str(log), "--free", FIT_FREE, "--allow-unconverged", "--out", str(fitted), "--force", *common]
    stage("b_fit", fitted / "rig.toml", lambda: _pamjax(fit_argv))
    tune_common = ["--budget-s", str(budget), "--batch", str(batch), "--duration", str(duration), "--validate", "8"]
    tune_common += ["--no-paper-check", "--force", *common]
    nominal_out, fitted_out = out / "tune_nominal", out / "tune_fitted"
    stage("c_tune_nominal", nominal_out / "gains.json", lambda: _pamjax(["tune", *tune_common, "--out", str(nominal_out)]))
    rig_toml = str(fitted / "rig.toml")
    fitted_argv = ["tune", *tune_common, "--config", rig_toml, "--model", rig_toml]
    fitted_argv += ["--uncertainty", str(fitted / "uncertainty.toml"), "--out", str(fitted_out)]
    stage("c_tune_fitted", fitted_out / "gains.json", lambda: _pamjax(fitted_argv))

    t = time.perf_counter()
    gains = {
        "default": pj.default_poarc_gains(),
        "nominal_tuned": load_gains(nominal_out / "gains.json"),
        "fitted_tuned": load_gains(fitted_out / "gains.json"),
    }
    models = {"nominal": "nominal", "fitted": inputs.controller_model(rig_toml).model}
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 31_337)  # held-out rigs: a key no tuner uses
    score = scorer(n=n_score, duration=duration, key=key)
    cells = {}
    for g in GAINS:
        for m in MODELS:
            model = pj.nominal_rig() if models[m] == "nominal" else models[m]
            cells[f"{g}|{m}"] = score(gains[g], model)
            c = cells[f"{g}|{m}"]
            _say(
                f"[d_score] {g:13s} gains, {m:7s} model: objective {c['objective_mean']:.5f}, "
                f"p95 L2 {c['L2_p95_deg'][0]:.4f}° / {c['L2_p95_deg'][1]:.4f}°"
            )
    times["d_score"] = round(time.perf_counter() - t, 1)
    fit = json.loads((fitted / "fit.json").read_text())
    result = {
        "cells": cells,
        "verdict": verdict(cells),
        "gains": {k: T.gains_to_json(v, ("k", "kc", "k2", "k3", "gamma2", "gamma3"))["gains"] for k, v in gains.items()},
        "fit": {
            "params": fit.get("params"),
            "heldout": fit.get("heldout"),
            "adequacy": fit.get("adequacy"),
        },
        "settings": {
            "quick": quick,
            "seed": seed,
            "budget_s": budget,
            "batch": batch,
            "duration_s": duration,
            "held_out_rigs": n_score,
            "fit_free": FIT_FREE.split(","),
            "scoring": "exact pwm path, POARC, paper sinusoid, default set around realistic_rig()",
        },
        "seconds": times | {"total": round(time.perf_counter() - t0, 1)},
        "machine": {"devices": [str(d) for d in jax.devices()], "cpus": os.cpu_count()},
        "date": time.strftime("%Y-%m-%d"),
    }
    write_json(out / "loop.json", result)
    plot(out / "loop.png", cells)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output folder (created)")
    ap.add_argument("--quick", action="store_true", help="60 s tuning budgets, batch 4 (about 8 minutes on 2 cores)")
    ap.add_argument("--resume", action="store_true", help="keep the stages already done in --out")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    res = run(Path(args.out), quick=args.quick, resume=args.resume, seed=args.seed)
    v = res["verdict"]
    print(json.dumps(res["cells"], indent=1))
    print("goal met" if v["goal_met"] else "goal NOT met", json.dumps(v))
    return 0


if __name__ == "__main__":
    sys.exit(main())
