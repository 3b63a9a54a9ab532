"""Does a term on the adapted β̂3's excursion keep the gradient tuner's gains off the tail rigs?

    python -m experiments.adaptation_penalty --weight 0.05 --seeds 18,16,12,14,5 --out DIR

Why: the tail rigs of docs/results.md ("The judge's tail") are limit cycles in which the POARC's
adapted disturbance β̂3 (``diagnostics.d_hat_v``) runs between its projection bounds. On the
typical rigs of an end point, β̂3's excursion is small (about 1 % of the bound) but it ranks the
end points' tail counts on 2048 rigs (Spearman 0.54 over 23 end points, p = 0.007), where Γ3 and
k3 alone do not. So the gradient step's objective gets, per rollout,

    J + w · mean over muscles of max_{t ≥ T/5} |β̂3(t)| / β3,max

(``--weight`` w; the first fifth of the rollout, the start's transient, left out), a term every rig
contributes to, so the gradient can see it where it never samples a tail rig. It is added by
wrapping ``pamjax.tuning.tune._measure`` for the tuning setup only (its selection batch
included); the held-out scores use the run's plain setup, so they are the report's objective.

The tuner runs as ``pamjax tune --budget-s 60 --seed S --lr-factor gamma3=3 --outlier-skip 0``
would (six shared gains, the defaults otherwise), then both the returned gains and the final
iterate are scored on the report's 256 held-out rigs and on 2048 fresh ones
(``experiments.tail_judge``'s key). Writes ``adaptation_penalty.json`` in ``--out`` after every
seed (atomically); seeds already there are skipped, so an interrupted study resumes.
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
import numpy as np  # noqa: E402

from experiments.tail_judge import JUDGE_STREAM  # noqa: E402
from pamjax import inputs  # noqa: E402
from pamjax.outdir import write_json_atomic  # noqa: E402
from pamjax.params import nominal_rig  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402

SETTLE = 0.2  # the fraction of the rollout left out of the excursion (the start's transient)
_PLAIN_MEASURE = T._measure


def _measure_with_penalty(setup):
    """T._measure, plus the β̂3 term where the setup carries a weight (the tuning setup only)."""
    plain = _PLAIN_MEASURE(setup)
    weight = getattr(setup, "_adapt_weight", 0.0)
    if not weight:
        return plain
    bound = float(np.max(np.abs([np.asarray(setup.base_gains.beta3_min), np.asarray(setup.base_gains.beta3_max)])))

    def measure(tr, rig):
        beta3 = jnp.abs(tr.diagnostics.d_hat_v)
        start = int(beta3.shape[0] * SETTLE)
        return plain(tr, rig) + weight * jnp.mean(jnp.max(beta3[start:], axis=0)) / bound

    return measure


def run_seed(seed: int, weight: float, budget_s: float) -> dict:
    o = S.TuneOptions(method="gradient", budget_s=budget_s, seed=seed, no_paper_check=True, lr_factor="gamma3=3", outlier_skip=0)
    problem = S.prepare(o, nominal_rig(), inputs.Overrides.collect())
    setup = problem.setup
    train = dataclasses.replace(setup)
    object.__setattr__(train, "_adapt_weight", weight)  # a frozen dataclass: the marker is set once
    res = T.tune(
        train,
        key=jax.random.PRNGKey(seed),
        steps=None,
        budget_s=budget_s,
        box=o.box,
        progress=False,
        **S.gradient_options(problem),
    )
    row = {"steps": res.steps_done, "selected": res.selected, "selected_step": res.selected_step}
    judge_key = jax.random.fold_in(S.heldout_key(seed), JUDGE_STREAM)
    for tag, x in (("returned", res.log_gains), ("final", res.history.log_gains[-1])):
        gains = T.unflatten(setup.base_gains, setup.names, jnp.exp(jnp.asarray(x)))
        v256 = T.validate(setup, gains, key=S.heldout_key(seed), n=256, config=problem.exact)
        v = T.validate(setup, gains, key=judge_key, n=2048, config=problem.exact)
        row[tag] = {
            "cost256": v256.cost_mean,
            "tail256": v256.n_tail,
            "cost2048": v.cost_mean,
            "tail2048": v.n_tail,
            "body2048": v.cost_mean_body,
            "gamma3": float(np.exp(x[-1])),
            "k3": float(np.exp(x[setup.names.index("k3")])),
        }
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weight", type=float, default=0.05, help="w of the β̂3 term (default 0.05)")
    ap.add_argument("--seeds", default="18,16,12,14,5")
    ap.add_argument("--budget-s", type=float, default=60.0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    if not (np.isfinite(a.weight) and a.weight > 0):
        print(f"--weight {a.weight}: must be a finite number > 0", file=sys.stderr)
        return 2
    T._measure = _measure_with_penalty
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "adaptation_penalty.json"
    done = json.loads(path.read_text()) if path.exists() else {"weight": a.weight, "seeds": {}}
    if done["weight"] != a.weight:
        print(f"{path} holds weight {done['weight']}, not {a.weight}: use another --out", file=sys.stderr)
        return 2
    for seed in [int(s) for s in a.seeds.split(",")]:
        if str(seed) not in done["seeds"]:
            done["seeds"][str(seed)] = run_seed(seed, a.weight, a.budget_s)
            write_json_atomic(path, done)
        print(seed, json.dumps(done["seeds"][str(seed)]), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
