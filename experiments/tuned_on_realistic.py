"""Do gains tuned on the nominal rig keep their held-out performance on the realistic one?

The README's tuned POARC gains (``pamjax tune --steps 30 --batch 8 --duration 5 --lr 0.03``, on the
nominal rig and the default uncertainty set) against the default gains, each scored like
``pamjax tune`` scores its result: the objective (tracking + 1e-4·TV(u)/s) and L2[e] on held-out
rigs (the same key as the tuner's validation, seed 0), exact ``pwm`` path, 5 s of the paper's
sinusoid, the controller on the nominal model. Once with the nominal rig as the base of the
default set, once with ``realistic_rig()`` (whose unmodelled effects the set then also varies).

    python -m experiments.tuned_on_realistic --n 32 --out docs/tuned_on_realistic.json

``--gains FILE`` scores another tuning result instead (a ``gains.json`` that ``pamjax tune`` wrote),
e.g. the README's CMA-ES budget run:

    python -m experiments.tuned_on_realistic --gains docs/tune_budget180_gains.json \
        --out docs/tuned_cmaes_on_realistic.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import pamjax as pj  # noqa: E402
from pamjax import controllers as c  # noqa: E402
from pamjax import uncertainty as unc  # noqa: E402
from pamjax.tuning import session as S  # noqa: E402
from pamjax.tuning import tune as T  # noqa: E402

# the final iterate of the README's tuning run (2026-12-13; its report.json)
README_TUNED = dict(k=103.6, kc=63.5, k2=62.0, k3=44.5, gamma2=[20.3, 2.87e6], gamma3=1186.0)


def tuned_gains():
    g = c.default_poarc_gains()
    return dataclasses.replace(g, **{k: jnp.asarray(v, jnp.asarray(getattr(g, k)).dtype) for k, v in README_TUNED.items()})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=32, help="held-out rigs per base rig")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--out", default="docs/tuned_on_realistic.json")
    ap.add_argument("--gains", help="a gains.json of pamjax tune (default: the README's gradient-tuned gains)")
    a = ap.parse_args(argv)
    if a.gains:
        from pamjax.inputs import apply_gain_overrides

        tuned = apply_gain_overrides(c.default_poarc_gains(), json.loads(Path(a.gains).read_text())["gains"])
    else:
        tuned = tuned_gains()
    key = S.heldout_key(0)  # pamjax tune's held-out key at seed 0
    results = {}
    for name, base in (("nominal", pj.nominal_rig()), ("realistic", pj.realistic_rig())):
        uset, _ = unc.load_set("default").free_on(base)
        setup = T.TuneSetup(
            c.POARC(), c.default_poarc_gains(), tuple(README_TUNED), uset, pj.paper_sine(), a.duration, base_rig=base
        )
        results[name] = {}
        for label, gains in (("default", c.default_poarc_gains()), ("tuned", tuned)):
            t0 = time.perf_counter()
            v = T.validate(setup, gains, key=key, n=a.n).summary()
            v["wall_s"] = round(time.perf_counter() - t0, 1)
            results[name][label] = v
            print(
                f"{name:9s} {label:7s} objective {v['cost_mean']:.5f}  L2 mean {v['L2_deg_mean'][0]:.4f}°/{v['L2_deg_mean'][1]:.4f}°"
                f"  p95 {v['L2_deg_p95'][0]:.4f}°/{v['L2_deg_p95'][1]:.4f}°  diverged {v['n_diverged']}  ({v['wall_s']} s)"
            )
        d, t = results[name]["default"]["cost_mean"], results[name]["tuned"]["cost_mean"]
        results[name]["change_percent"] = round(100 * (t - d) / d, 2)
        print(f"{name}: tuned vs default objective {results[name]['change_percent']:+.1f} %")
    results["settings"] = {
        "n": a.n,
        "duration_s": a.duration,
        "gains": a.gains or README_TUNED,
        "date": time.strftime("%Y-%m-%d"),
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
