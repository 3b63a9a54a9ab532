"""The cost along straight lines in log-gain space between tuned points, and what it is made of.

    python -m experiments.line_scan --to RUN_B [--from start|RUN_A ...] --out DIR
        [--rigs 64] [--points 11] [--paths smooth,exact]

Why: two tuners can end in different valleys of the same objective (docs/results.md, "Two
valleys, and what the objective is made of"). Whether the straight way from one end point to
the other goes downhill, over a ridge or through a cliff says whether a local method could have
walked it, and which part of the objective (tracking or chattering) falls on the way says what
the better point buys.

Rebuilds the tuning problem from ``RUN_B``'s report (:func:`experiments.tail_judge.problem_of`:
runs on the default nominal rig, whose only overrides are gains). For every ``--from`` A (a
``pamjax tune`` folder of the same gains and controller, or ``start``: B's starting gains) it
scores the log-gains x(t) = (1 − t) x_A + t x_B at ``--points`` values of t on [0, 1], on
``--rigs`` rigs drawn with a key no tuner, report or judge uses (the run's held-out key folded
with :data:`LINE_STREAM`), on each path of ``--paths``: ``smooth`` (the gradient tuner's path,
``setup.grad_config``) and ``exact`` (pwm valves, the validation's). Every point records the
mean and median cost and the objective's parts, the mean squared posture error (deg²) and the
chattering penalty w_tv · Σ|Δu|/s (:meth:`pamjax.tuning.result.Validation.breakdown`).

Writes ``line_scan.json`` (after every line, atomically: an interrupted scan resumes with the
lines it has) and ``line_scan.png``: the mean cost along each line (solid: smooth, dotted:
exact; dashed: the smooth path's median) and the chattering penalty's share of it.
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

from experiments import tail_judge as TJ  # noqa: E402
from pamjax import progress as progress_mod  # noqa: E402
from pamjax.outdir import write_json_atomic  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402

LINE_STREAM = 4343  # fold_in tag of the scan's rigs, on top of the run's held-out key
PATHS = ("smooth", "exact")


def finished_run(folder: str, flag: str) -> Path:
    """``folder`` as a path, refused with exit code 2 unless it holds a finished run's
    ``report.json`` and ``gains.json``."""
    run = Path(folder)
    if not (run / "report.json").is_file() or not (run / "gains.json").is_file():
        TJ.refuse(f"{flag} {folder}: not a finished pamjax tune folder (no report.json or gains.json)")
    return run


def start_point(run_b: Path, setup: T.TuneSetup, source: str) -> np.ndarray:
    """The line's first end: ``start`` (the run's starting gains) or another run's returned gains,
    which must be of the same controller and tuned gains (exit code 2 otherwise)."""
    if source == "start":
        return np.log(T.flat_gains(setup.base_gains, setup.names))
    run_a = finished_run(source, "--from")
    other, _ = TJ.problem_of(run_a)
    if other.setup.names != setup.names or other.setup.controller.name != setup.controller.name:
        TJ.refuse(
            f"--from {source}: tunes {', '.join(other.setup.names)} of {other.setup.controller.name}; "
            f"{run_b} tunes {', '.join(setup.names)} of {setup.controller.name}: the line needs the same gains"
        )
    x = TJ.log_gains(run_a, setup, "returned")
    size = T.flat_gains(setup.base_gains, setup.names).size  # differs where one run is per-muscle
    if x.shape != (size,):
        TJ.refuse(f"--from {source}: its gains have {x.size} numbers, {run_b}'s {size}")
    return x


def scan(problem, seed: int, xa: np.ndarray, xb: np.ndarray, ts, paths, rigs: int, bar=None) -> list[dict]:
    """Every point x(t) = (1 − t) xa + t xb scored on the same ``rigs`` rigs and noise per path
    (``bar``: a progress bar advanced by one per point)."""
    setup = problem.setup
    key = jax.random.fold_in(S.heldout_key(seed), LINE_STREAM)
    configs = {"smooth": setup.grad_config, "exact": problem.exact}
    rows = []
    for t in ts:
        gains = T.unflatten(setup.base_gains, setup.names, jnp.exp(jnp.asarray((1 - t) * xa + t * xb)))
        row = {"t": float(t)}
        for p in paths:
            v = T.validate(setup, gains, key=key, n=rigs, config=configs[p])
            row[p] = {"mean": v.cost_mean, "se": v.cost_se, "median": v.cost_median, "n_tail": v.n_tail}
            row[p] |= v.breakdown(setup.objective.w_tv)
        rows.append(row)
        if bar is not None:
            bar.update(1)
    return rows


def plot(result: dict, path: Path):
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for i, (source, line) in enumerate(result["lines"].items()):
        c = f"C{i}"
        t = [r["t"] for r in line["rows"]]
        label = "start" if source == "start" else Path(source).name
        for p, style in (("smooth", "-"), ("exact", ":")):
            if p in line["rows"][0]:
                ax.plot(t, [r[p]["mean"] for r in line["rows"]], style, color=c, label=f"from {label}, {p}")
                bx.plot(t, [r[p]["chattering_penalty"] / r[p]["mean"] for r in line["rows"]], style, color=c)
        if "smooth" in line["rows"][0]:
            ax.plot(
                t, [r["smooth"]["median"] for r in line["rows"]], "--", color=c, alpha=0.6, label=f"from {label}, smooth median"
            )
    ax.set_xlabel(f"t (0: the line's start, 1: {Path(result['to']).name})")
    ax.set_ylabel(f"objective, {result['rigs']} rigs")
    ax.legend(fontsize=7, loc="lower left")
    bx.set_xlabel("t")
    bx.set_ylabel("chattering penalty / objective")
    fig.suptitle(f"seed {result['seed']}, {result['controller']}: the cost along straight lines in log-gain space", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def exit_code(command, argv) -> int:
    """Run an experiment's ``command(argv)``; bad input (a refusal or argparse's) returns its
    exit code (2) instead of raising ``SystemExit``, so tests and scripts can call it."""
    try:
        return command(argv)
    except SystemExit as e:
        return int(e.code or 0)


def main(argv=None) -> int:
    """The command; bad input returns exit code 2 (:func:`exit_code`)."""
    return exit_code(_main, argv)


def _main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--to", required=True, help="the pamjax tune folder at t = 1 (its problem is rebuilt)")
    ap.add_argument("--from", dest="sources", action="append", help="start (default) or a pamjax tune folder (repeatable)")
    ap.add_argument("--rigs", type=int, default=64, help="rigs per point (default 64)")
    ap.add_argument("--points", type=int, default=11, help="values of t on [0, 1] (default 11)")
    ap.add_argument("--paths", default="smooth,exact", help="smooth, exact or both (default)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    paths = tuple(p.strip() for p in a.paths.split(",") if p.strip())
    if not paths or any(p not in PATHS for p in paths):
        TJ.refuse(f"--paths {a.paths}: allowed: smooth, exact or both, comma-separated")
    if a.rigs < 2:
        TJ.refuse(f"--rigs {a.rigs}: needs at least 2")
    if not 2 <= a.points <= 101:
        TJ.refuse(f"--points {a.points}: allowed range [2, 101]")
    run_b = finished_run(a.to, "--to")
    problem, seed = TJ.problem_of(run_b)
    setup = problem.setup
    xb = TJ.log_gains(run_b, setup, "returned")
    sources = a.sources or ["start"]
    starts = {s: start_point(run_b, setup, s) for s in sources}  # every refusal before any scoring
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "line_scan.json"
    settings = {"to": str(run_b.resolve()), "seed": seed, "controller": setup.controller.name, "rigs": a.rigs}
    result = json.loads(path.read_text()) if path.exists() else {}
    if {k: result.get(k) for k in settings} != settings:
        result = settings | {"names": list(setup.names), "lines": {}}
    ts = np.linspace(0.0, 1.0, a.points)
    names = {s: s if s == "start" else str(Path(s).resolve()) for s in starts}

    def finished(name):
        done = result["lines"].get(name)
        return bool(done) and done["paths"] == list(paths) and len(done["rows"]) == a.points

    todo = [s for s in starts if not finished(names[s])]
    bar = progress_mod.bar(len(todo) * a.points, "line scan", "points")
    for source in todo:
        name, xa = names[source], starts[source]
        rows = scan(problem, seed, xa, xb, ts, paths, a.rigs, bar)
        result["lines"][name] = {"x_from": xa.tolist(), "x_to": xb.tolist(), "paths": list(paths), "rows": rows}
        write_json_atomic(path, result)  # after every line: an interrupted scan keeps what it scored
        for r in rows:
            bar.write(
                f"{name} t = {r['t']:.2f}: " + ", ".join(f"{p} {r[p]['mean']:.5f} (median {r[p]['median']:.5f})" for p in paths)
            )
    bar.close()
    plot(result, out / "line_scan.png")
    print(f"wrote {path} and {out / 'line_scan.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
