"""CMA-ES tuning of controller gains on the same simulator: the gradient-free alternative.

The same problem as :func:`pamjax.tuning.tune.tune` — the same log-gains, box, objective, uncertainty
set and minibatch sequence (generation g draws the rigs and noise of gradient step g) — solved by
the covariance matrix adaptation evolution strategy of the ``cma`` package (Hansen). What makes
it competitive on wall time: it needs no gradient, so it runs on the **exact** path (``pwm``
valves, exact saturations) by default, and a whole generation — ``popsize`` candidates × the
minibatch's rigs — is **one** batched rollout (``vmap`` over candidates of the ``vmap`` over rigs),
sharded over the devices when the population divides their number.

The returned gains are the distribution mean (``xfavorite``), CMA-ES's estimate of the optimum
for a noisy objective (each generation sees other rigs, so the best single evaluation is a lucky
draw as often as a good candidate).

Checkpoints hold numbers only (an ``.npz`` read with ``allow_pickle=False``): the objective
values told to the strategy in each generation, beside the strategy's mean and step size. CMA-ES
is deterministic given its seed and those values, so ``--resume`` rebuilds the strategy by
replaying them (ask, tell the saved values; microseconds a generation) and checks that the
replay lands on the saved mean and step size before it goes on. No object is unpickled from the
output folder: a pickled ``cma`` strategy can only be restored by calling constructors and
functions it names, and cma's options are strings that it evaluates.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from pamjax.errors import CheckpointError
from pamjax.outdir import record_run_state
from pamjax.plant import SimConfig

from .result import History, TuneResult
from .tune import (
    Optimiser,
    TuneSetup,
    _shard_population,
    check_tunable,
    compiled_population_cost,
    flat_gains,
    minibatch,
    optimise,
    unflatten,
)

EXACT = SimConfig(valve_mode="pwm")


def tune_cmaes(
    setup: TuneSetup,
    *,
    key,
    steps: int | None = None,
    budget_s: float | None = None,
    popsize: int = 8,
    sigma0: float = 0.3,
    box: float = 10.0,
    exact: bool = True,
    seed: int = 0,
    checkpoint: Path | None = None,
    checkpoint_every: int = 5,
    resume: bool = False,
    write_checkpoint: bool = True,
    settings: dict | None = None,
    progress: bool | None = None,
) -> TuneResult:
    """Run CMA-ES for ``steps`` generations and/or ``budget_s`` seconds (compilation excluded).

    ``sigma0``: initial step size in log-gain units (0.3: about ±35 %). ``exact``: evaluate on the
    exact ``pwm`` path (default) or on the tuner's smooth path. Returns the
    :class:`pamjax.tuning.result.TuneResult` the gradient tuner returns (its history: the
    generation's best objective, NaN gradient norms, the mean's log-gains) with ``n_rollouts``.
    """
    try:
        import cma
    except ImportError as e:
        raise ImportError("--method cmaes needs the cma package: pip install cma (or pip install -e '.[cmaes]')") from e
    if steps is None and budget_s is None:
        raise ValueError("tune_cmaes needs steps, budget_s or both")
    if popsize < 2:
        raise ValueError(f"popsize = {popsize}: must be at least 2")
    if not (sigma0 > 0 and math.isfinite(sigma0)):
        raise ValueError(f"sigma0 = {sigma0}: must be a positive number")
    check_tunable(setup.base_gains, setup.names)
    x0 = np.log(flat_gains(setup.base_gains, setup.names))
    lo, hi = x0 - math.log(box), x0 + math.log(box)
    opts = {"bounds": [lo.tolist(), hi.tolist()], "popsize": popsize, "seed": seed + 1, "verbose": -9}
    # the strategy's own generator (the one its seed would put into NumPy's global one): nothing
    # else drawing from NumPy's global generator can change its samples, so a replay reproduces them
    opts["randn"] = np.random.RandomState(seed + 1).randn
    es, gen, history, told, spent_s = cma.CMAEvolutionStrategy(x0.tolist(), sigma0, opts), 0, [], [], 0.0
    if resume:
        if checkpoint is None or not checkpoint.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {checkpoint}")
        state = _load_checkpoint(checkpoint)
        if not np.array_equal(state["key"], np.asarray(key)):
            raise CheckpointError("--resume: the checkpoint was made with another --seed")
        if state["told"].shape[1:] != (popsize,):
            raise CheckpointError(f"--resume: checkpoint {checkpoint} holds another population size")
        for fs in state["told"]:  # replay: the same samples, told the same values
            es.tell(es.ask(), fs.tolist())
        try:
            history = History.from_array(state["history"], x0.size).rows()
        except ValueError:
            raise CheckpointError(f"--resume: checkpoint {checkpoint} holds another set of gains") from None
        gen, told = len(state["told"]), list(state["told"])
        spent_s = float(state["spent_s"]) if "spent_s" in state else 0.0  # written since 2026-12-23
        if not (np.array_equal(es.mean, state["mean"]) and es.sigma == float(state["sigma"])):
            raise CheckpointError(
                f"--resume: replaying checkpoint {checkpoint} does not reproduce its strategy "
                "(another cma version or settings); start again without --resume"
            )
    config = EXACT if exact else setup.grad_config
    pop, compile_s = compiled_population_cost(
        setup, config, _shard_population(np.tile(x0, (popsize, 1))), *minibatch(setup, key, gen)
    )

    def step(es, index, rigs, keys, spent):
        del spent  # CMA-ES's generations do not depend on the clock
        xs = np.asarray(es.ask())
        fs = np.asarray(pop(_shard_population(xs), rigs, keys), float)
        # a diverged candidate (NaN/inf) ranks last instead of poisoning the update
        ranked = np.where(np.isfinite(fs), fs, np.finfo(float).max)
        es.tell(list(xs), ranked.tolist())
        told.append(ranked)
        best = float(np.nanmin(fs)) if np.isfinite(fs).any() else float("nan")
        history.append(History.row(index, best, math.nan, es.result.xfavorite))
        return es, f"best {best:.5g}, σ {es.sigma:.3g}"

    def save(es, done, spent):
        tmp = checkpoint.with_name(checkpoint.name + ".tmp.npz")
        record_run_state(checkpoint.parent, checkpoint.name, tmp.name)  # pamjax's own (outdir)
        np.savez(
            tmp,
            told=np.asarray(told, float).reshape(-1, popsize),
            history=History.from_rows(history, x0.size).to_array(),
            mean=np.asarray(es.mean, float),
            sigma=np.asarray(es.sigma, float),
            key=np.asarray(key),
            settings=np.asarray(json.dumps(settings or {}, sort_keys=True)),
            spent_s=np.asarray(float(spent)),
        )
        os.replace(tmp, checkpoint)  # atomic

    es, times, gen = optimise(
        Optimiser(step, save if checkpoint is not None and write_checkpoint else None, "tune (CMA-ES)", "generation"),
        es,
        setup=setup,
        key=key,
        start=gen,
        steps=steps,
        budget_s=budget_s,
        checkpoint=checkpoint,
        checkpoint_every=checkpoint_every,
        progress=progress,
        spent_s=spent_s,
    )
    x = np.clip(np.asarray(es.result.xfavorite), lo, hi)
    return TuneResult(
        gains=unflatten(setup.base_gains, setup.names, jnp.exp(jnp.asarray(x))),
        log_gains=x,
        history=History.from_rows(history, x0.size),
        lo=lo,
        hi=hi,
        selected="final (CMA-ES mean)",
        selected_step=None,
        times=tuple(times),
        compile_s=compile_s,
        steps_done=gen,
        n_rollouts=gen * popsize * setup.batch,
        spent_s=spent_s,
    )


CHECKPOINT_ARRAYS = ("told", "history", "mean", "sigma", "key", "settings")


def _load_checkpoint(path: Path) -> dict:
    """The arrays of a CMA-ES checkpoint (numbers and one JSON text; nothing is unpickled);
    CheckpointError naming the file if it cannot be read or lacks one of them."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            state = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise CheckpointError(
            f"--resume: checkpoint {path} is unreadable ({type(e).__name__}); start again without --resume"
        ) from None
    missing = [k for k in CHECKPOINT_ARRAYS if k not in state]
    if missing or state["told"].ndim != 2:
        what = f"lacks {', '.join(missing)}" if missing else "holds no generations"
        raise CheckpointError(f"--resume: checkpoint {path} {what}; start again without --resume")
    return state


def checkpoint_settings(path: Path) -> dict:
    """The settings a CMA-ES checkpoint was made with; CheckpointError naming the file if unreadable."""
    try:
        return json.loads(str(_load_checkpoint(path)["settings"]))
    except json.JSONDecodeError:
        raise CheckpointError(f"--resume: checkpoint {path} is unreadable (settings); start again without --resume") from None
