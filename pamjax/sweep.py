"""The batched, sharded Monte Carlo sweep over an uncertainty set, and its checkpoints.

Rollouts run in chunks of ``chunk`` samples (memory bound), each chunk's batch axis sharded over
``jax.devices()`` with a ``NamedSharding``. Every sample's draws and noise depend only on the key
and its index (:func:`pamjax.uncertainty.sample`), so the numbers do not depend on the chunk size
(and on the device count only in the last bits, where XLA fuses a sharded batch differently); an
interrupted sweep resumes from its saved chunks to the same numbers.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import compiler, distributed, interrupts, unmodelled
from . import metrics as metrics_mod
from . import progress as progress_mod
from .errors import CheckpointError
from .metrics import tracking_cost
from .params import Rig, nominal_rig
from .plant import SimConfig
from .simulate import Scenario, batched_rollout, n_periods
from .uncertainty import UncertaintySet, sample


@dataclasses.dataclass(frozen=True)
class SweepRun:
    """What one :func:`sweep` returns.

    values: (n, P) the drawn parameters, in the set's path order; metrics: {name: (n, ...)} per
    sample (:func:`pamjax.metrics.metrics` and ``cost_deg2``), divergent samples flagged in
    ``diverged`` / ``diverged_time_s`` / ``diverged_cause``; None on a process other than 0 that
    resumed chunks only process 0 holds. seconds: the rollouts' wall time (compilation excluded),
    compile_s: the compilation's; steps: control periods per rollout; computed: rollouts run by
    this call (the rest loaded from the checkpoint).
    """

    values: np.ndarray
    metrics: dict | None
    seconds: float
    compile_s: float
    steps: int
    computed: int

    @property
    def rollouts_per_s(self) -> float:
        """Rollouts per second of the rollouts this call ran (nan when all were loaded)."""
        return self.computed / self.seconds if self.computed else float("nan")


def sweep(
    controller,
    gains,
    uset: UncertaintySet,
    reference,
    *,
    n: int,
    key,
    duration: float,
    config: SimConfig = SimConfig(),
    chunk: int = 64,
    devices: Sequence | None = None,
    base: Rig | None = None,
    progress: bool | None = None,
    checkpoint_dir=None,
    segments: int | None = None,
    model=None,
) -> SweepRun:
    """Monte Carlo sweep: ``n`` rigs from ``uset``, closed-loop rollouts, metrics per sample
    (a :class:`SweepRun`). Divergent samples are flagged in ``metrics["diverged"]``, never fatal.
    With ``checkpoint_dir``, each finished chunk is saved there atomically and chunks already
    there are loaded instead of recomputed, so an interrupted sweep resumes to the same numbers
    (every sample's draws and noise depend only on the key and its index). The caller makes sure
    the folder belongs to the same sweep (:func:`checkpoint_signature`).

    ``segments``: each chunk's rollouts run in this many consecutive pieces of the horizon (the
    largest divisor of the period count not above it), so the progress bar moves per rollout-
    fraction even when one chunk holds every sample; the numbers are the same (tested). Default:
    10 when the bar is drawn, else 1 (one compiled call per chunk, the least compilation).

    ``model``: the controller's model (:func:`pamjax.simulate.controller_model`); default: the
    set's ``mismatch`` decides (``base`` while the plant varies, or each plant its own model).
    """
    if n < 1:
        raise ValueError(f"n = {n} must be at least 1")
    base = nominal_rig() if base is None else base
    key_draw, key_noise = jax.random.split(key)
    rigs, values = sample(uset, key_draw, n, base)
    config = unmodelled.config_for(rigs, config)  # the drawn rigs are concrete here
    devices = list(jax.devices() if devices is None else devices)
    nd = len(devices)
    chunk = max(nd, int(math.ceil(min(chunk, n) / nd)) * nd)  # a multiple of the device count
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    period = config.control_period

    scenario = Scenario(controller, gains, reference, duration, config, base, uset.mismatch, model)

    def measure(tr, rig):
        return {**metrics_mod.metrics(tr, rig, period), "cost_deg2": tracking_cost(tr)}

    # sample i's sensor noise: its own stream, whatever chunk it falls in
    noise_keys = compiler.jit(jax.vmap(lambda i: jax.random.fold_in(key_noise, i)))

    out: list[dict] = []
    computed = 0
    progress = progress_mod.wanted() if progress is None else progress
    steps = n_periods(duration, config)
    wanted = (10 if progress else 1) if segments is None else max(1, int(segments))
    pieces = next(d for d in range(min(wanted, steps), 0, -1) if steps % d == 0)
    # only process 0 draws a bar: its choice holds everywhere, or the processes would run different
    # programs over the same global mesh and wait on each other's collectives for ever
    pieces = int(distributed.agree(np.array([pieces]))[0])
    length = steps // pieces

    def begin(rig, key):
        return scenario.start(rig, key)

    def cont(carry, rig, key, k0):
        return scenario.advance(carry, k0 + jnp.arange(length), rig, key)

    def finish(carry, rows, rig):
        return measure(Scenario.finish(carry, rows), rig)

    starts = range(0, n, chunk)
    path = lambda start: None if checkpoint_dir is None else Path(checkpoint_dir) / f"chunk-{start:08d}.npz"
    # with several processes, process 0's checkpoint decides which chunks are skipped everywhere
    # (the others may not see its disk), so every process joins the same collectives
    skip = distributed.agree(np.array([path(s) is not None and path(s).exists() for s in starts], bool))
    host_rigs = jax.tree.map(np.asarray, rigs)  # identical on every process: the draws depend on the key only

    def inputs(start):
        idx = np.arange(start, start + chunk)
        take = np.minimum(idx, n - 1)  # pad the last chunk with copies; their results are dropped
        keys = np.asarray(noise_keys(jnp.asarray(idx)))
        return jax.tree.map(lambda x: jax.device_put(x[take], sharding), host_rigs), jax.device_put(keys, sharding)

    # compiled ahead of the loop, so that the rate below is the rollouts' alone
    t0 = time.perf_counter()
    todo = [s for s, k in zip(starts, skip) if not k]
    if todo:
        if progress:
            print("sweep: compiling the batched rollout ...", file=sys.stderr, flush=True)
        if pieces == 1:
            run = batched_rollout(scenario, measure).lower(*inputs(todo[0])).compile()
        else:  # the horizon in pieces: start, advance (compiled once for every piece), measure
            # every input and output is batch-sharded (the piece's first period too), so the
            # compiled pieces accept each other's outputs
            rigs0, keys0 = inputs(todo[0])
            first0 = jax.device_put(np.zeros(chunk, int), sharding)
            sharded = dict(in_shardings=sharding, out_shardings=sharding)
            run_begin = compiler.jit(jax.vmap(begin), **sharded).lower(rigs0, keys0).compile()
            carry0 = run_begin(rigs0, keys0)
            run_cont = compiler.jit(jax.vmap(cont), **sharded).lower(carry0, rigs0, keys0, first0).compile()
            rows0 = run_cont(carry0, rigs0, keys0, first0)[1]
            run_finish = compiler.jit(jax.vmap(finish), **sharded).lower(carry0, [rows0] * pieces, rigs0).compile()
            del carry0, rows0
    compile_s = time.perf_counter() - t0
    # the bar moves per chunk, or per piece of the horizon within a chunk when the rollouts run in pieces
    bar = progress_mod.bar(n, "sweep", "rollouts", enabled=progress)
    t0 = time.perf_counter()

    def honour_ctrl_c():  # at a chunk's or a piece's end; the chunks saved so far are kept
        if ctrl_c.requested():
            bar.close()
            kept = sum(path(s).exists() for s in starts) if checkpoint_dir is not None else 0
            raise interrupts.Interrupted(
                f"{kept} of {len(starts)} chunks in {checkpoint_dir} (--resume continues it)" if kept else ""
            )

    with interrupts.deferred() as ctrl_c:
        for start, skipped in zip(starts, skip):
            stop = min(start + chunk, n)
            saved = path(start)
            if skipped:
                if saved is not None and saved.exists():
                    with np.load(saved) as z:
                        out.append({k: z[k] for k in z.files})
                else:  # another process holds this chunk's results and writes them
                    out.append(None)
                bar.update(stop - start)
                continue
            if pieces == 1:
                res = run(*inputs(start))
                bar.update(stop - start)
            else:
                rigs_c, keys_c = inputs(start)
                carry, rows, shown = run_begin(rigs_c, keys_c), [], 0
                for j in range(pieces):
                    carry, r = run_cont(carry, rigs_c, keys_c, jax.device_put(np.full(chunk, j * length), sharding))
                    rows.append(r)
                    jax.block_until_ready(carry.diverged)  # the bar shows finished work, not dispatched work
                    done = round((j + 1) * (stop - start) / pieces)
                    bar.update(done - shown)
                    shown = done
                    honour_ctrl_c()  # the chunk is dropped: it is recomputed on --resume
                res = run_finish(carry, rows, rigs_c)
            res = jax.tree.map(lambda x: x[: stop - start], distributed.gather(res))
            out.append(res)
            computed += stop - start
            if saved is not None:
                tmp = saved.with_name(saved.stem + ".tmp.npz")
                np.savez(tmp, **res)
                os.replace(tmp, saved)
            honour_ctrl_c()
    bar.close()
    seconds = time.perf_counter() - t0
    merged = None if any(o is None for o in out) else {k: np.concatenate([o[k] for o in out], axis=0) for k in out[0]}
    return SweepRun(values=values, metrics=merged, seconds=seconds, compile_s=compile_s, steps=steps, computed=computed)


def shard_batch(tree, devices: Sequence | None = None):
    """Shard the leading (batch) axis of every leaf over ``devices`` (default all), when it divides.

    A batch that does not divide evenly is returned as is (one device); callers that need every
    device pad, as :func:`sweep` does.
    """
    devices = list(jax.devices() if devices is None else devices)
    leaves = jax.tree_util.tree_leaves(tree)
    n = leaves[0].shape[0] if leaves and np.ndim(leaves[0]) else 0
    if len(devices) < 2 or n == 0 or n % len(devices):
        return tree
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("batch",)), jax.sharding.PartitionSpec("batch"))
    # from host copies: with several processes each passes the same full batch and keeps its shards
    return jax.device_put(jax.tree.map(np.asarray, tree), sharding)


def prepare_checkpoint(partial: Path, signature: str, resume: bool, out=None) -> None:
    """The checkpoint folder of a sweep before it starts. With ``resume``: every saved chunk must
    open and ``partial/signature.json`` must equal ``signature`` (:func:`checkpoint_signature`).
    Without: an earlier sweep's checkpoint (pamjax's own state) is dropped and a new one begun;
    the earlier outputs stay until the new ones are complete."""
    import shutil

    if resume:
        try:
            saved = json.loads(signature)
        except ValueError:
            saved = {}
        check_chunks(partial, saved.get("n"), saved.get("chunk"))
        if (partial / "signature.json").read_text(errors="replace") != signature:
            raise CheckpointError(
                f"--resume: {out or partial.parent} holds a different sweep (other --n, --chunk, --seed, set or settings)"
            )
        return
    from .outdir import make_dirs, record_run_state

    record_run_state(partial.parent, partial.name)  # pamjax's own before it exists (outdir)
    if partial.exists():
        shutil.rmtree(partial)
    make_dirs(partial)
    (partial / "signature.json").write_text(signature)


def check_chunks(checkpoint_dir, n: int | None = None, chunk: int | None = None) -> int:
    """Open every saved chunk of an interrupted sweep (before any compilation); returns how many.

    With the sweep's ``n`` and ``chunk``: each file must be one of its chunks (its start a multiple
    of ``chunk`` below ``n``) and hold one row per rollout of that chunk in every array, all
    chunks the same arrays — a chunk written by another sweep or cut short is refused here rather
    than after the rest has been recomputed."""
    import zipfile

    count, names = 0, None
    for f in sorted(Path(checkpoint_dir).glob("chunk-*.npz")):
        if f.name.endswith(".tmp.npz"):
            continue
        bad = None
        try:
            with np.load(f, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
            raise CheckpointError(
                f"--resume: saved chunk {f} is unreadable ({type(e).__name__}); delete it to recompute it"
            ) from None
        if n is not None and chunk is not None:
            try:
                start = int(f.name[len("chunk-") : -len(".npz")])
            except ValueError:
                start = -1
            rows = min(chunk, n - start)
            if start < 0 or start % chunk or start >= n:
                bad = f"not a chunk of this sweep (--n {n}, --chunk {chunk})"
            elif not arrays or any(np.shape(v)[:1] != (rows,) for v in arrays.values()):
                bad = f"does not hold {rows} rows (one per rollout of the chunk)"
        if bad is None and names is not None and set(arrays) != names:
            bad = "holds other arrays than the other chunks"
        if bad:
            raise CheckpointError(f"--resume: saved chunk {f} {bad}; delete it to recompute it")
        names = set(arrays)
        count += 1
    return count


def checkpoint_signature(**settings) -> str:
    """A stable text naming the sweep (settings that change its numbers), stored beside its chunks."""
    return json.dumps(
        {k: (v if isinstance(v, (int, float, str, bool, type(None), list)) else repr(v)) for k, v in sorted(settings.items())},
        sort_keys=True,
    )
