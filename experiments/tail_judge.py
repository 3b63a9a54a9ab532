"""Score finished ``pamjax tune`` runs again on many fresh held-out rigs, to see their tails.

    python -m experiments.tail_judge RUN_DIR [RUN_DIR ...] --rigs 2048 --out DIR [--iterate returned|final]
        [--controller poarc|poarc-aw]

Why: a tuned point can put a few rigs in a thousand into a limit cycle at 100-300× the median
cost. The tune report's 256 held-out rigs meet such a rig or not by luck, and one such rig moves
the mean by a third, so two runs compared on 256 rigs can trade places on more
(docs/results.md, "The judge's tail"). This script takes each run's gains (``gains.json``, the
returned point, or with ``--iterate final`` the last row of ``history.csv``, the iterate the
optimiser ended on), rebuilds the run's problem from its ``report.json`` (runs on the default
nominal rig, whose only overrides are gains, e.g. a start from ``--config gains.json``), and
scores the gains on ``--rigs`` rigs drawn with a key no tuner or report uses (the run's
held-out key folded with :data:`JUDGE_STREAM`), on the exact path.
``--controller`` scores the gains with another controller of the same gains as well as with the
run's own, on the same rigs and noise, and compares the two rig by rig: ``poarc-aw``
(conditional integration of β̂3, docs/controllers.md) against the ``poarc`` a run was tuned with.

Writes ``tail_judge.json`` in ``--out``: per run, the seed, the held-out mean and its standard
error, the median, the tail rigs (above ``TAIL_FACTOR`` × the median), the 95 % upper bound of
the tail rate and the mean without the tail. Re-running with the same arguments gives the same
numbers; runs already in the file are kept and skipped, so an interrupted judge resumes.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from pamjax import inputs  # noqa: E402
from pamjax import progress as progress_mod  # noqa: E402
from pamjax.controllers import FEEDBACK  # noqa: E402
from pamjax.outdir import write_json_atomic  # noqa: E402
from pamjax.params import nominal_rig  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402
from pamjax.tuning.result import TAIL_FACTOR  # noqa: E402

JUDGE_STREAM = 777  # fold_in tag of the judge's rigs, on top of the run's held-out key


def refuse(message: str):
    """Bad input: the message on stderr and exit code 2, as the package's commands do."""
    print(message, file=sys.stderr)
    raise SystemExit(2)


def problem_of(run: Path) -> tuple[S.TuneProblem, int]:
    """The run's tuning problem rebuilt from its report's settings, and its seed."""
    report = json.loads((run / "report.json").read_text())
    meta = report["run"]
    settings = dict(meta["settings"])
    overrides = meta.get("overrides") or {}
    # a start from other gains (``--config gains.json``) leaves the rigs as they are; anything else does not
    if (
        any(not k.startswith("gains.") for k in overrides)
        or settings.get("rig", "nominal") != "nominal"
        or meta.get("model", "nominal") != "nominal"
    ):
        refuse(f"{run}: only runs on the nominal rig without rig or sim overrides or --model can be rebuilt here")
    opts = S.TuneOptions.from_namespace(argparse.Namespace(**settings))
    # the record keeps an array as its repr ("[a, b]"); --set takes it comma-separated
    sets = [f"{k}={str(v).strip('[]')}" for k, v in overrides.items()]
    return S.prepare(opts, nominal_rig(), inputs.Overrides.collect(sets=sets)), int(meta["seed"])


def history_log_gains(run: Path, step: int | None = None, flag: str = "--iterate final") -> np.ndarray:
    """The log-gains of ``history.csv``'s row for ``step`` (None: its last row); refused with
    exit code 2, naming ``flag``, where there is no such row."""
    with open(run / "history.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    if step is not None:
        rows = [r for r in rows if int(r["step"]) == step]
    if not rows:
        refuse(f"{flag}: {run}/history.csv has " + ("no rows" if step is None else f"no step {step}"))
    columns = [c for c in rows[0] if c not in ("step", "cost", "grad_norm", "selection_cost")]
    return np.log(np.array([float(rows[-1][c]) for c in columns]))


def log_gains(run: Path, setup: T.TuneSetup, iterate: str) -> np.ndarray:
    """The run's returned gains (``returned``) or its last iterate (``final``), as log-gains."""
    if iterate == "final":
        return history_log_gains(run)
    stored = json.loads((run / "gains.json").read_text())["gains"]
    return np.log(np.concatenate([np.asarray(stored[n], float).reshape(-1) for n in setup.names]))


def with_controller(setup: T.TuneSetup, name: str) -> T.TuneSetup:
    """``setup`` with its controller replaced by ``name``'s, which must take the same gains
    (poarc and poarc-aw); refused with exit code 2 otherwise."""
    other, defaults = FEEDBACK[name]
    if type(defaults()) is not type(setup.base_gains):
        refuse(f"--controller {name}: its gains are not those of the run's {setup.controller.name}")
    return dataclasses.replace(setup, controller=other)


def against(own: np.ndarray, other: np.ndarray) -> dict:
    """Per-rig comparison of two score vectors on the same rigs: the quantiles of other / own
    and the tail rigs (above ``TAIL_FACTOR`` × each one's median) of each and of both."""
    ratio = other / own
    tail = lambda c: c > TAIL_FACTOR * np.nanmedian(c)  # noqa: E731
    q = [float(v) for v in np.nanpercentile(ratio, [0, 1, 50, 99, 100])]
    return {
        "ratio_min": q[0],
        "ratio_p1": q[1],
        "ratio_median": q[2],
        "ratio_p99": q[3],
        "ratio_max": q[4],
        "tails_own": int(tail(own).sum()),
        "tails_other": int(tail(other).sum()),
        "tails_both": int((tail(own) & tail(other)).sum()),
    }


def judge(run: Path, rigs: int, iterate: str, controller: str | None = None) -> dict:
    """The run's gains scored on ``rigs`` fresh rigs by the run's controller, or by ``controller``
    (one with the same gains: poarc and poarc-aw differ in β̂3's update only), then also compared
    rig by rig with the run's own controller on the same rigs and noise (``against_own``)."""
    problem, seed = problem_of(run)
    setup = problem.setup
    x = log_gains(run, setup, iterate)
    gains = T.unflatten(setup.base_gains, setup.names, jnp.exp(jnp.asarray(x)))
    key = jax.random.fold_in(S.heldout_key(seed), JUDGE_STREAM)
    score = lambda su: T.validate(su, gains, key=key, n=rigs, config=problem.exact)  # noqa: E731
    extra = {}
    if controller is not None and controller != setup.controller.name:
        own = score(setup)
        setup = with_controller(setup, controller)
        v = score(setup)
        extra = {"own_controller": own.summary() | {"controller": problem.setup.controller.name}}
        extra["against_own"] = against(np.asarray(own.costs), np.asarray(v.costs))
    else:
        v = score(setup)
    return {"seed": seed, "iterate": iterate, "rigs": rigs, "controller": setup.controller.name, **v.summary(), **extra}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="pamjax tune output folders")
    ap.add_argument("--rigs", type=int, default=2048, help="fresh held-out rigs per run (default 2048)")
    ap.add_argument("--iterate", choices=("returned", "final"), default="returned")
    ap.add_argument(
        "--controller",
        choices=list(FEEDBACK),
        help="score the run's gains with this controller instead of the run's own (same gains: poarc, poarc-aw)",
    )
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    if a.rigs < 2:
        print(f"--rigs {a.rigs}: needs at least 2", file=sys.stderr)
        return 2
    need = ("report.json", "history.csv" if a.iterate == "final" else "gains.json")
    for run in a.runs:
        missing = [name for name in need if not (Path(run) / name).is_file()]
        if missing:
            print(f"{run}: not a finished pamjax tune folder (no {', '.join(missing)})", file=sys.stderr)
            return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "tail_judge.json"
    done = json.loads(path.read_text()) if path.exists() else {}
    bar = progress_mod.bar(len(a.runs), "tail judge", "runs")
    for run in a.runs:
        name = f"{Path(run).resolve()}:{a.iterate}:{a.rigs}" + (f":{a.controller}" if a.controller else "")
        if name not in done:
            done[name] = judge(Path(run), a.rigs, a.iterate, a.controller)
            write_json_atomic(path, done)  # after every run, atomically: an interrupted judge keeps what it scored
        r = done[name]
        if "against_own" in r:
            c = r["against_own"]
            bar.write(
                f"{run} ({a.iterate}): {r['own_controller']['controller']} {r['own_controller']['cost_mean']:.5f} "
                f"with {c['tails_own']} tail rigs, {r['controller']} {r['cost_mean']:.5f} with {c['tails_other']}; "
                f"per rig {r['controller']}/{r['own_controller']['controller']}: median {c['ratio_median']:.4f}, "
                f"range {c['ratio_min']:.3g}-{c['ratio_max']:.3g}"
            )
        bar.write(
            f"{run} ({a.iterate}, {r.get('controller', 'its own controller')}): {r['cost_mean']:.5f} ± {r['cost_se']:.2g}, median {r['cost_median']:.5f}, "
            f"{r['n_tail']} tail rigs of {a.rigs} (rate ≤ {100 * r['tail_rate_upper']:.2g} %), body {r['cost_mean_body']:.5f}"
        )
        bar.update(1)
    bar.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
