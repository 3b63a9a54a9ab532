"""Compile and run time of pamjax's programs with XLA's CPU fusion emitters on and off.

``python -m experiments.xla_emitters [--repeats N] [--out FILE.json]`` compiles each program below
in a fresh process (no persistent cache), once with XLA's defaults and once with
:data:`pamjax.compiler.CANDIDATE`, the two alternating ``N`` times (default 2) so that a slow
minute of a shared machine hits both; it also times the compiled program (best of 5) and checks
that both compile to the same numbers to rounding. The programs: the bench's closed-loop
rollout (POARC + plant, ``pwm``, 1 s) at batch 1, 64 and 1024; the bench's gradient objective
(4 default-set rigs × 0.5 s, seven gains) in reverse and forward mode. Prints a table and writes
the rows as JSON. This is the measurement behind :mod:`pamjax.compiler`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from pamjax import compiler

PROGRAMS = ("rollout:1", "rollout:64", "rollout:1024", "reverse:4", "forward:4")

_CHILD = r"""
import json, sys, time
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_enable_compilation_cache", False)
from pamjax import bench, compiler
from pamjax.tuning.tune import value_and_jacfwd
kind, batch = sys.argv[1].split(":"); batch = int(batch); on = sys.argv[2] == "off"
if kind == "rollout":
    fn, args = bench._loop(batch, jnp.float64, 200)
    lowered = fn.lower(*args)
else:
    objective, x0 = bench._objective(batch, 0.5)
    args = (x0,)
    fn = jax.value_and_grad(objective) if kind == "reverse" else value_and_jacfwd(objective)
    lowered = jax.jit(fn).lower(x0)
t0 = time.perf_counter()
compiled = lowered.compile(compiler_options=dict(compiler.CANDIDATE)) if on else lowered.compile()
compile_s = time.perf_counter() - t0
out = jax.block_until_ready(compiled(*args))
runs = []
for _ in range(5):
    t0 = time.perf_counter(); jax.block_until_ready(compiled(*args)); runs.append(time.perf_counter() - t0)
flat = np.concatenate([np.ravel(np.asarray(a)) for a in jax.tree.leaves(out)])
print(json.dumps({"compile_s": compile_s, "run_s": min(runs), "values": flat.tolist()}))
"""


def measure(program: str, emitters_off: bool) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, program, "off" if emitters_off else "on"],
        capture_output=True,
        text=True,
        check=True,
        # pamjax's own jits then carry no options: the child adds them at compile time, or not
        env=dict(os.environ, **{compiler.ENV: "1"}),
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(repeats: int = 2, out: Path | None = None) -> list[dict]:
    import numpy as np

    rows = []
    for program in PROGRAMS:
        runs = {True: [], False: []}
        for _ in range(repeats):
            for off in (False, True):
                runs[off].append(measure(program, off))
        a, b = (np.asarray(runs[off][0]["values"]) for off in (False, True))
        row = {
            "program": program,
            "compile_s_default": [r["compile_s"] for r in runs[False]],
            "compile_s_without_fusion_emitters": [r["compile_s"] for r in runs[True]],
            "run_s_default": min(r["run_s"] for r in runs[False]),
            "run_s_without_fusion_emitters": min(r["run_s"] for r in runs[True]),
            "max_relative_difference": float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-300))),
        }
        rows.append(row)
        c0, c1 = np.median(row["compile_s_default"]), np.median(row["compile_s_without_fusion_emitters"])
        print(
            f"{program:14s} compile {c0:6.2f} -> {c1:6.2f} s ({c1 / c0:4.0%}), run {row['run_s_default']:.4f} -> "
            f"{row['run_s_without_fusion_emitters']:.4f} s, values differ by {row['max_relative_difference']:.1e}",
            flush=True,
        )
    if out is not None:
        Path(out).write_text(json.dumps(rows, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", type=Path)
    a = parser.parse_args()
    main(a.repeats, a.out)
