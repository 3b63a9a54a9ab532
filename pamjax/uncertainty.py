"""Uncertainty sets over rig parameters, samplers, and the batched, sharded Monte Carlo sweep.

An uncertainty set is a TOML file of ``[[param]]`` entries, each naming a rig parameter path and a
distribution (nominal = the value in the nominal rig)::

    mismatch = true             # controller keeps the nominal model while the plant varies
    [[param]]
    path = "body.mass"
    dist = "uniform_rel"        # uniform (lo, hi) | uniform_rel (rel) | normal (sigma [, mean])
    rel = 0.25                  # | normal_rel (sigma_rel) | lognormal (sigma [, median]) | choice (values)
    why = "payload varies by a quarter"

Draws are deterministic: parameter j of sample i uses ``fold_in(fold_in(key, j), i)``, so the
numbers do not depend on the chunk size, the number of devices, or on which other parameters
are in the set. A draw outside a field's allowed range is clipped to it (e.g. a normal tail past
a physical bound). Rollouts run in chunks of ``chunk`` samples (memory bound), each chunk's batch
axis sharded over ``jax.devices()`` with a ``NamedSharding``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import distributed, interrupts, unmodelled
from . import metrics as metrics_mod
from . import progress as progress_mod
from .distributions import RELATIVE, ParamSpec, draw, parse_entry, support
from .errors import InputError
from .metrics import tracking_cost
from .params import (
    ParameterError,
    Rig,
    check_path,
    field_specs,
    get_path,
    mark_effects,
    nominal_rig,
    read_text_file,
    set_path,
)
from .plant import SimConfig
from .simulate import Scenario, n_periods


def default_set_text() -> str:
    """The default uncertainty set as TOML (``pamjax/data/default_uncertainty.toml``, shipped with the
    package; ``pamjax params --uncertainty`` prints it to copy and edit)."""
    from importlib import resources

    return resources.files("pamjax").joinpath("data/default_uncertainty.toml").read_text(encoding="utf-8")


@dataclasses.dataclass(frozen=True)
class UncertaintySet:
    params: tuple[ParamSpec, ...]
    mismatch: bool = True

    @property
    def paths(self) -> list[str]:
        return [p.path for p in self.params]

    def free_on(self, base: Rig) -> tuple[UncertaintySet, list[str]]:
        """The set without the parameters it cannot move on ``base`` (a relative range around a
        zero value: an unmodelled effect the base rig does not have), and their paths.

        Dropping them changes no other parameter's draws: a draw depends on its own index, and
        these entries come last in the default set."""
        lo, hi = box(self, base)
        keep = [p for p, a, b in zip(self.params, lo, hi) if a != b or p.dist not in RELATIVE]
        fixed = [p.path for p in self.params if p not in keep]
        return dataclasses.replace(self, params=tuple(keep)), fixed


def parse_set(table: Mapping[str, Any], source: str = "uncertainty set") -> UncertaintySet:
    """Validate a parsed TOML table into an :class:`UncertaintySet` (clear errors)."""
    specs = field_specs(nominal_rig())
    unknown_top = set(table) - {"param", "mismatch"}
    if unknown_top:
        raise ParameterError(f"{source}: unknown key(s) {', '.join(sorted(unknown_top))}; allowed: mismatch, [[param]]")
    entries = table.get("param", [])
    if not isinstance(entries, list) or not entries:
        raise ParameterError(f"{source}: needs at least one [[param]] entry")
    out, seen = [], set()
    for n, e in enumerate(entries, start=1):
        where = f"{source}: param #{n}"
        if not isinstance(e, Mapping):
            raise ParameterError(f"{where}: expected a [[param]] table with path and dist, got {e!r}")
        path = e.get("path")
        if not isinstance(path, str):
            raise ParameterError(f"{where}: missing 'path'")
        where = f"{source}: {path}"
        check_path(path, specs)
        if path in seen:
            raise ParameterError(f"{where}: listed twice")
        seen.add(path)
        out.append(parse_entry(e, path, where))
    mismatch = table.get("mismatch", True)
    if not isinstance(mismatch, bool):
        raise ParameterError(f"{source}: mismatch must be true or false")
    return UncertaintySet(tuple(out), mismatch)


def load_set(path: str | None) -> UncertaintySet:
    """Read an uncertainty TOML file; ``None`` or ``"default"`` gives :func:`default_set_text`."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    if path in (None, "default"):
        return parse_set(tomllib.loads(default_set_text()), "default uncertainty set")
    text = read_text_file(path, "--uncertainty", "a TOML file")
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ParameterError(f"--uncertainty {path}: invalid TOML: {e}") from None
    return parse_set(table, path)


def sample(uset: UncertaintySet, key, n: int, base: Rig | None = None) -> tuple[Rig, np.ndarray]:
    """``n`` rigs (a batched pytree, leading axis n) and the drawn values (n, P) in set order.

    The rigs' static ``unmodelled`` marker is on where the base rig, or any rig the set can draw,
    has an unmodelled effect (:func:`config_for_set`), so a ``vmap`` over them integrates that plant."""
    base = nominal_rig() if base is None else base
    specs = field_specs(base)
    dtype = jnp.result_type(float)
    cols = []
    for j, spec in enumerate(uset.params):
        meta = specs[spec.path].metadata
        x = draw(spec, float(get_path(base, spec.path)), jax.random.fold_in(key, j), n, dtype)
        cols.append(jnp.clip(x, meta["lo"], meta["hi"]))
    rigs = jax.tree.map(lambda leaf: jnp.broadcast_to(jnp.asarray(leaf, dtype), (n,)), base)
    for spec, col in zip(uset.params, cols):
        rigs = set_path(rigs, spec.path, col)
    rigs = mark_effects(rigs, on=config_for_set(SimConfig(), uset, base).unmodelled)
    return rigs, np.column_stack([np.asarray(c) for c in cols])


def config_for_set(config: SimConfig, uset: UncertaintySet, base: Rig | None = None) -> SimConfig:
    """``config`` with ``unmodelled`` set if the base rig, or any rig the set can draw, has one of
    the unmodelled effects on (docs/model.md §9): decided before tracing, from the set's box."""
    base = nominal_rig() if base is None else base
    config = unmodelled.config_for(base, config)
    if config.unmodelled:
        return config
    lo, hi = box(uset, base)
    probe = base
    for path, a, b in zip(uset.paths, lo, hi):
        probe = set_path(probe, path, a if a != 0.0 else b)
    return unmodelled.config_for(probe, config)


def box(uset: UncertaintySet, base: Rig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bounds (lo, hi), (P,) each, of the set's support (±3σ for the unbounded ones)."""
    base = nominal_rig() if base is None else base
    specs = field_specs(base)
    lo, hi = [], []
    for s in uset.params:
        a, b = support(s, float(get_path(base, s.path)))
        meta = specs[s.path].metadata
        lo.append(max(a, meta["lo"]))
        hi.append(min(b, meta["hi"]))
    return np.array(lo), np.array(hi)


# ---- the batched sweep ------------------------------------------------------------------------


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
) -> dict:
    """Monte Carlo sweep: ``n`` rigs from ``uset``, closed-loop rollouts, metrics per sample.

    Returns ``{"values": (n, P) drawn parameters, "metrics": {name: (n, ...)}, "seconds" (the
    rollouts), "compile_s", "rollouts_per_s", "steps", "computed"}``; with several processes
    ``metrics`` is None on a process other than 0 that resumed chunks only process 0 holds.
    Divergent samples are flagged in ``metrics["diverged"]``, never fatal.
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

    def one(rig, idx):
        return measure(scenario.rollout(rig, jax.random.fold_in(key_noise, idx)), rig)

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

    def begin(rig, idx):
        return scenario.start(rig, jax.random.fold_in(key_noise, idx))

    def cont(carry, rig, idx, k0):
        return scenario.advance(carry, k0 + jnp.arange(length), rig, jax.random.fold_in(key_noise, idx))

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
        return jax.tree.map(lambda x: jax.device_put(x[take], sharding), host_rigs), jax.device_put(idx, sharding)

    # compiled ahead of the loop, so that the rate below is the rollouts' alone
    t0 = time.perf_counter()
    todo = [s for s, k in zip(starts, skip) if not k]
    if todo:
        if progress:
            print("sweep: compiling the batched rollout ...", file=sys.stderr, flush=True)
        if pieces == 1:
            run = jax.jit(jax.vmap(one)).lower(*inputs(todo[0])).compile()
        else:  # the horizon in pieces: start, advance (compiled once for every piece), measure
            # every input and output is batch-sharded (the piece's first period too), so the
            # compiled pieces accept each other's outputs
            rigs0, idx0 = inputs(todo[0])
            sharded = dict(in_shardings=sharding, out_shardings=sharding)
            run_begin = jax.jit(jax.vmap(begin), **sharded).lower(rigs0, idx0).compile()
            carry0 = run_begin(rigs0, idx0)
            run_cont = jax.jit(jax.vmap(cont), **sharded).lower(carry0, rigs0, idx0, idx0).compile()
            rows0 = run_cont(carry0, rigs0, idx0, idx0)[1]
            run_finish = jax.jit(jax.vmap(finish), **sharded).lower(carry0, [rows0] * pieces, rigs0).compile()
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
                rigs_c, idx_c = inputs(start)
                carry, rows, shown = run_begin(rigs_c, idx_c), [], 0
                for j in range(pieces):
                    carry, r = run_cont(carry, rigs_c, idx_c, jax.device_put(np.full(chunk, j * length), sharding))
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
    return {
        "values": values,
        "metrics": merged,
        "seconds": seconds,
        "compile_s": compile_s,
        "rollouts_per_s": computed / seconds if computed else float("nan"),
        "steps": steps,
        "computed": computed,
    }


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


class CheckpointError(InputError):
    """A saved chunk or checkpoint cannot be read (corrupt, truncated, or another sweep's)."""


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


# ---- summaries ---------------------------------------------------------------------------------

SCALAR_METRICS = (
    "cost_deg2",
    "L2_deg",
    "eM_deg",
    "eF_deg",
    "u_tv_per_s",
    "u_reversals_per_s",
    "valve_switches_per_s",
    "pressure_rmse_kpa",
)


def metric_columns(metrics: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Flatten per-axis metrics into named columns (``L2_deg_x``, ``L2_deg_y``, ...)."""
    cols = {}
    for name in SCALAR_METRICS:
        v = np.asarray(metrics[name], float)
        if v.ndim == 2:
            cols[f"{name}_x"], cols[f"{name}_y"] = v[:, 0], v[:, 1]
        else:
            cols[name] = v
    return cols


def statistics(cols: Mapping[str, np.ndarray], ok: np.ndarray) -> dict:
    """mean, p50, p95, p99, max of each column over the non-diverged samples (None if none)."""
    out = {}
    for name, v in cols.items():
        x = v[ok & np.isfinite(v)]
        if x.size == 0:
            out[name] = {k: None for k in ("mean", "p50", "p95", "p99", "max")}
        else:
            out[name] = {
                "mean": float(x.mean()),
                "p50": float(np.percentile(x, 50)),
                "p95": float(np.percentile(x, 95)),
                "p99": float(np.percentile(x, 99)),
                "max": float(x.max()),
            }
    return out


def parse_spec(text: str) -> tuple[str, str, float]:
    """``"L2_deg<=0.3"`` → (metric, op, bound); ops ``<=``, ``<``, ``>=``, ``>``."""
    for op in ("<=", ">=", "<", ">"):
        if op in text:
            name, bound = text.split(op, 1)
            name = name.strip()
            if name not in SCALAR_METRICS and not any(name == f"{m}_{a}" for m in SCALAR_METRICS for a in "xy"):
                raise ParameterError(f"--spec {text!r}: unknown metric {name!r}; known: {', '.join(SCALAR_METRICS)}")
            try:
                value = float(bound)
            except ValueError:
                raise ParameterError(f"--spec {text!r}: bound {bound.strip()!r} is not a number") from None
            if not math.isfinite(value):
                raise ParameterError(f"--spec {text!r}: bound must be a finite number")
            return name, op, value
    raise ParameterError(f"--spec {text!r}: expected METRIC<=VALUE (or <, >=, >)")


def meets(metrics: Mapping[str, np.ndarray], specs: Sequence[tuple[str, str, float]]) -> np.ndarray:
    """Boolean (n,): not diverged and every spec holds (on every axis for per-axis metrics)."""
    ops = {"<=": np.less_equal, "<": np.less, ">=": np.greater_equal, ">": np.greater}
    ok = ~np.asarray(metrics["diverged"], bool)
    cols = metric_columns(metrics)
    for name, op, bound in specs:
        if name in cols:
            ok &= ops[op](np.nan_to_num(cols[name], nan=np.inf if op[0] == "<" else -np.inf), bound)
        else:
            for a in "xy":
                ok &= ops[op](np.nan_to_num(cols[f"{name}_{a}"], nan=np.inf if op[0] == "<" else -np.inf), bound)
    return ok


def rank_correlation(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Spearman's ρ (average ranks for ties) and its two-sided p-value, by ``scipy.stats.spearmanr``;
    (NaN, NaN) with fewer than 3 samples or a constant side."""
    from scipy.stats import spearmanr

    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan"), float("nan")
    res = spearmanr(x, y)
    return float(res.statistic), float(res.pvalue)


def cost_of_values(
    controller, gains, uset: UncertaintySet, reference, duration, config, base: Rig | None = None, key=None, model=None
) -> Callable:
    """values (P,) → tracking cost of the rig with those parameter values (differentiable)."""
    base = nominal_rig() if base is None else base
    key = jax.random.PRNGKey(0) if key is None else key
    config = config_for_set(config, uset, base)

    scenario = Scenario(controller, gains, reference, duration, config, base, uset.mismatch, model)

    def f(values):
        rig = base
        for j, s in enumerate(uset.params):
            rig = set_path(rig, s.path, values[j])
        return tracking_cost(scenario.rollout(rig, key))

    return f


def sensitivity(controller, gains, uset, reference, duration, config, base=None, model=None) -> dict:
    """∂cost/∂p_j at the nominal point, and the same scaled by each parameter's box half-width."""
    base = nominal_rig() if base is None else base
    nominal = jnp.asarray([float(get_path(base, p)) for p in uset.paths])
    f = cost_of_values(controller, gains, uset, reference, duration, config, base, model=model)
    cost, grad = jax.value_and_grad(f)(nominal)
    lo, hi = box(uset, base)
    return {"cost": float(cost), "grad": np.asarray(grad), "scaled": np.asarray(grad) * (hi - lo) / 2}


def worst_case(
    controller,
    gains,
    uset,
    reference,
    duration,
    config,
    *,
    key,
    starts: int = 4,
    steps: int = 20,
    lr: float = 0.1,
    base=None,
    progress: bool | None = None,
    model=None,
) -> dict:
    """Projected gradient ascent of the tracking cost inside the uncertainty box, from several starts.

    Coordinates are normalised to the box (u ∈ [0, 1]^P); each step moves by ``lr`` along the
    sign-normalised gradient (robust to its scale), then projects back into the box. The best point
    visited over all starts is returned.
    """
    base = nominal_rig() if base is None else base
    lo, hi = box(uset, base)
    f = cost_of_values(controller, gains, uset, reference, duration, config, base, model=model)
    g = jax.jit(jax.value_and_grad(lambda u: f(jnp.asarray(lo) + u * jnp.asarray(hi - lo))))
    u0 = np.array(jax.random.uniform(key, (starts, lo.size)))
    nominal = np.array([float(get_path(base, p)) for p in uset.paths])
    width = hi - lo  # zero for a parameter the set cannot move on this rig: its coordinate is moot
    u0[0] = np.clip(np.divide(nominal - lo, width, out=np.zeros_like(width), where=width > 0), 0, 1)
    best_cost, best_u, history = -np.inf, None, []
    progress = progress_mod.wanted() if progress is None else progress
    bar = progress_mod.bar(starts * steps, "worst-case search (compiling)", "steps", enabled=progress)
    for s in range(starts):
        u = u0[s]
        for it in range(steps):
            cost, grad = g(jnp.asarray(u))
            cost, grad = float(cost), np.asarray(grad)
            history.append((s, it, cost))
            if np.isfinite(cost) and cost > best_cost:
                best_cost, best_u = cost, u.copy()
            if not np.all(np.isfinite(grad)):
                break
            u = np.clip(u + lr * np.sign(grad), 0.0, 1.0)
            bar.set_description("worst-case search")
            bar.set_postfix_str(f"start {s + 1}/{starts}, best cost {best_cost:.4g} deg²")
            bar.update(1)
    bar.close()
    return {"cost": best_cost, "values": lo + best_u * (hi - lo), "history": history}
