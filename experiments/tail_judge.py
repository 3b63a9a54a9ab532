"""Score finished ``pamjax tune`` runs again on many fresh held-out rigs, to see their tails.

    python -m experiments.tail_judge RUN_DIR [RUN_DIR ...] --rigs 2048 --out DIR [--iterate returned|final]

Why: a tuned point can put a few rigs in a thousand into a limit cycle at 100-300× the median
cost. The tune report's 256 held-out rigs meet such a rig or not by luck, and one such rig moves
the mean by a third, so two runs compared on 256 rigs can trade places on more
(docs/results.md, "The judge's tail"). This script takes each run's gains (``gains.json``, the
returned point, or with ``--iterate final`` the last row of ``history.csv``, the iterate the
optimiser ended on), rebuilds the run's problem from its ``report.json`` (the default nominal
rig and overrides only), and scores the gains on ``--rigs`` rigs drawn with a key no tuner or
report uses (the run's held-out key folded with :data:`JUDGE_STREAM`), on the exact path.

Writes ``tail_judge.json`` in ``--out``: per run, the seed, the held-out mean and its standard
error, the median, the tail rigs (above ``TAIL_FACTOR`` × the median), the 95 % upper bound of
the tail rate and the mean without the tail. Re-running with the same arguments gives the same
numbers; runs already in the file are kept and skipped, so an interrupted judge resumes.
"""

from __future__ import annotations

import argparse
import csv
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
from pamjax.outdir import write_json  # noqa: E402
from pamjax.params import nominal_rig  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402

JUDGE_STREAM = 777  # fold_in tag of the judge's rigs, on top of the run's held-out key


def problem_of(run: Path) -> tuple[S.TuneProblem, int]:
    """The run's tuning problem rebuilt from its report's settings, and its seed."""
    report = json.loads((run / "report.json").read_text())
    meta = report["run"]
    settings = dict(meta["settings"])
    if meta.get("overrides") or settings.get("rig", "nominal") != "nominal" or meta.get("model", "nominal") != "nominal":
        raise SystemExit(f"{run}: only runs on the nominal rig without overrides or --model can be rebuilt here")
    opts = S.TuneOptions.from_namespace(argparse.Namespace(**settings))
    return S.prepare(opts, nominal_rig(), inputs.Overrides.collect()), int(meta["seed"])


def log_gains(run: Path, setup: T.TuneSetup, iterate: str) -> np.ndarray:
    """The run's returned gains (``returned``) or its last iterate (``final``), as log-gains."""
    if iterate == "final":
        with open(run / "history.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows:
            raise SystemExit(f"{run}: history.csv has no rows")
        columns = [c for c in rows[0] if c not in ("step", "cost", "grad_norm", "selection_cost")]
        return np.log(np.array([float(rows[-1][c]) for c in columns]))
    stored = json.loads((run / "gains.json").read_text())["gains"]
    return np.log(np.concatenate([np.asarray(stored[n], float).reshape(-1) for n in setup.names]))


def judge(run: Path, rigs: int, iterate: str) -> dict:
    problem, seed = problem_of(run)
    setup = problem.setup
    x = log_gains(run, setup, iterate)
    gains = T.unflatten(setup.base_gains, setup.names, jnp.exp(jnp.asarray(x)))
    key = jax.random.fold_in(S.heldout_key(seed), JUDGE_STREAM)
    v = T.validate(setup, gains, key=key, n=rigs, config=problem.exact)
    return {"seed": seed, "iterate": iterate, "rigs": rigs, **v.summary()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="pamjax tune output folders")
    ap.add_argument("--rigs", type=int, default=2048, help="fresh held-out rigs per run (default 2048)")
    ap.add_argument("--iterate", choices=("returned", "final"), default="returned")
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
        name = f"{Path(run).resolve()}:{a.iterate}:{a.rigs}"
        if name not in done:
            done[name] = judge(Path(run), a.rigs, a.iterate)
            tmp = path.with_suffix(".json.partial")
            write_json(tmp, done)
            os.replace(tmp, path)  # after every run, atomically: an interrupted judge keeps what it scored
        r = done[name]
        bar.write(
            f"{run} ({a.iterate}): {r['cost_mean']:.5f} ± {r['cost_se']:.2g}, median {r['cost_median']:.5f}, "
            f"{r['n_tail']} tail rigs of {a.rigs} (rate ≤ {100 * r['tail_rate_upper']:.2g} %), body {r['cost_mean_body']:.5f}"
        )
        bar.update(1)
    bar.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
