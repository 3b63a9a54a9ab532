"""Gradient tuning of controller gains through batched rollouts.

The tuned gains θ are optimised in log space (every tuned gain is positive) inside a box
[lo, hi] (default: a factor 10 around the starting value), with ``optax.chain(skip_outliers,
clip_by_global_norm, adam)`` and ``optax.projections.projection_box`` back into the box after
every step (:func:`skip_outliers` zeroes a non-finite or exploding minibatch gradient). Each step draws a fresh minibatch of
rigs from the uncertainty set with ``fold_in(key, step)`` — common random numbers within the step
(the same rigs and sensor noise for every gain direction), fresh ones across steps. Gradients run on
the smooth path (``average`` valves, smooth saturations and projections); validation always runs on
the exact path (``pwm`` valves, exact forms) on held-out rigs drawn with another key.

Objective per rollout (deg², s):  J = cost_tracking + w_tv · TV(u)/T + w_p · pressure penalty
+ w_obs · max(0, RMS(p̂ − p) − limit)²/kPa², with cost_tracking = (1/T)∫‖e_θ‖² dt. A user objective
``f(trace) -> scalar`` replaces it. Aggregation over the batch: mean, CVaR_α (mean of the worst
α-fraction) or soft-max (temperature τ: τ log mean exp(J/τ)).

Checkpoints (``checkpoint.npz``, written atomically every ``checkpoint_every`` steps) hold the gains,
the optimiser state, the step and the history; resuming continues the same deterministic sequence.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pamjax import compiler, distributed, interrupts
from pamjax import progress as progress_mod
from pamjax import sweep as sweep_mod
from pamjax import uncertainty as unc
from pamjax.controllers import pressure_estimate
from pamjax.errors import CheckpointError, InputError
from pamjax.metrics import metrics as rollout_metrics
from pamjax.metrics import tracking_cost
from pamjax.outdir import record_run_state
from pamjax.params import nominal_rig
from pamjax.plant import SimConfig
from pamjax.simulate import Scenario, batched_rollout

from . import estimator as EST
from .result import History, TuneResult, Validation


@dataclasses.dataclass(frozen=True)
class Objective:
    """Weights of the default objective (see module docstring)."""

    w_tv: float = 1e-4
    w_pressure: float = 1.0
    w_observer: float = 0.0
    observer_limit_kpa: float = 50.0
    aggregate: str = "mean"  # mean | cvar | softmax
    alpha: float = 0.2
    temperature: float = 0.01

    def __post_init__(self):
        if self.aggregate not in ("mean", "cvar", "softmax"):
            raise InputError(f"aggregate = {self.aggregate!r}; allowed: mean, cvar, softmax")
        if not 0 < self.alpha <= 1:
            raise InputError(f"alpha = {self.alpha} must lie in (0, 1]")
        if not self.temperature > 0:
            raise InputError(f"temperature = {self.temperature} must be positive")
        for name in ("w_tv", "w_pressure", "w_observer", "observer_limit_kpa"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"{name} = {v}: a weight must be a finite number ≥ 0")


def rollout_cost(trace, rig, obj: Objective) -> jax.Array:
    """Default per-rollout objective J (see module docstring)."""
    track = tracking_cost(trace)
    steps = trace.u.shape[0]
    duration = steps * (trace.t[1] - trace.t[0])
    tv = jnp.sum(jnp.abs(jnp.diff(trace.u, axis=0))) / duration
    over = jnp.maximum(trace.p - rig.gas.supply, 0.0) + jnp.maximum(-trace.p, 0.0)
    pressure = jnp.mean((over / 1e5) ** 2)
    cost = track + obj.w_tv * tv + obj.w_pressure * pressure
    p_hat = pressure_estimate(trace.diagnostics)
    if obj.w_observer and p_hat is not None:
        rmse = jnp.sqrt(jnp.mean((p_hat - trace.p) ** 2)) / 1e3
        cost = cost + obj.w_observer * jnp.maximum(rmse - obj.observer_limit_kpa, 0.0) ** 2
    return cost


def aggregate(costs: jax.Array, obj: Objective) -> jax.Array:
    if obj.aggregate == "mean":
        return jnp.mean(costs)
    if obj.aggregate == "cvar":
        k = max(1, int(math.ceil(obj.alpha * costs.shape[0])))
        return jnp.mean(jax.lax.top_k(costs, k)[0])
    return obj.temperature * (jax.nn.logsumexp(costs / obj.temperature) - jnp.log(costs.shape[0]))


@dataclasses.dataclass(frozen=True)
class TuneSetup:
    """What is tuned and against what (static, hashable where it matters)."""

    controller: object
    base_gains: object
    names: tuple[str, ...]
    uset: unc.UncertaintySet
    reference: object
    duration: float
    batch: int = 8
    objective: Objective = Objective()
    user_objective: Callable | None = None
    grad_config: SimConfig = SimConfig(valve_mode="average", smooth=True)
    mode: str = "reverse"  # reverse | forward
    base_rig: object = None
    # the controller's model (pamjax.simulate.controller_model); None: the set's mismatch decides
    model: object = None
    # σ of the Gaussian perturbation of the log-gains, one draw per rollout, in the gradient step
    # (0: none): the gradient of the cost smoothed at that scale (see :func:`batch_cost_fn`)
    smoothing: float = 0.0
    # δ of the gain margin in log-gain units (0: none): the gradient step's objective is the mean
    # of the cost at the gains and at every gain e^δ higher (see :func:`batch_cost_fn`)
    margin: float = 0.0
    # the gradient step's estimate: "first" (exact gradients, smoothed if smoothing > 0) or
    # "mixed" (first and zeroth order from antithetic pairs at ±σ, blended by their variances:
    # pamjax.tuning.estimator; needs smoothing > 0 and the mean aggregate)
    estimator: str = "first"
    # per-rig gradient cap (0: off): each rig's gradient is scaled down to this factor × the
    # batch's median per-rig norm before the mean (:func:`per_rig_value_and_grad`)
    rig_clip: float = 0.0
    # rigs of the hard-rig memory (0: none): every gradient step also runs the costliest rigs the
    # tuner has met, re-scored at the current gains (:func:`tune`, :func:`hardest_rigs`)
    hard_rigs: int = 0
    # what the memory ranks rigs by: "cost" (their cost at the step's gains) or "slope" (the norm
    # of their own gradient in the log-gains: how fast their cost moves with the gains)
    hard_rank: str = "cost"


def flat_gains(gains, names) -> np.ndarray:
    return np.concatenate([np.asarray(getattr(gains, n), float).reshape(-1) for n in names])


def flat_names(gains, names) -> tuple[str, ...]:
    """The labels of :func:`flat_gains`'s numbers: a gain's name, with ``[i]`` where it has several."""
    sizes = {n: np.asarray(getattr(gains, n)).size for n in names}
    return tuple(f"{n}[{i}]" if sizes[n] > 1 else n for n in names for i in range(sizes[n]))


def unflatten(base, names, flat):
    out, i = base, 0
    for n in names:
        cur = jnp.asarray(getattr(base, n))
        size = max(1, cur.size)
        out = dataclasses.replace(out, **{n: flat[i : i + size].reshape(cur.shape)})
        i += size
    return out


def coordinate_factors(gains, names, factors: dict[str, float]) -> np.ndarray:
    """The flat log-gain vector's per-number factor (the layout of :func:`flat_gains`): ``factors[n]``
    for every number of gain ``n``, 1 for gains not named; ValueError for a name not in ``names``."""
    unknown = sorted(set(factors) - set(names))
    if unknown:
        raise ValueError(f"step factors for {', '.join(unknown)}: not among the tuned gains ({', '.join(names)})")
    return np.concatenate([np.full(max(1, np.asarray(getattr(gains, n)).size), float(factors.get(n, 1.0))) for n in names])


def check_tunable(gains, names):
    fields = {f.name for f in dataclasses.fields(gains)}
    for n in names:
        if n not in fields:
            import difflib

            close = difflib.get_close_matches(n, sorted(fields), n=3)
            raise InputError(
                f"--tune: unknown gain {n!r}"
                + (f"; did you mean {', '.join(close)}?" if close else f"; known: {', '.join(sorted(fields))}")
            )
        if np.any(np.asarray(getattr(gains, n)) <= 0):
            raise InputError(f"--tune: gain {n!r} must be positive to be tuned in log space")


def scenario_of(setup: TuneSetup, config: SimConfig) -> Scenario:
    """The setup's closed loop (its base rig, controller model and horizon) under ``config``, with
    the unmodelled effects on where the set can draw a rig that has them
    (:func:`pamjax.uncertainty.config_for_set`)."""
    base = nominal_rig() if setup.base_rig is None else setup.base_rig
    return Scenario(
        setup.controller,
        setup.base_gains,
        setup.reference,
        setup.duration,
        unc.config_for_set(config, setup.uset, base),
        setup.base_rig,
        setup.uset.mismatch,
        setup.model,
    )


def _measure(setup: TuneSetup) -> Callable:
    """(trace, rig) → the setup's cost of one rollout (its own objective, or the built-in one)."""
    if setup.user_objective:
        return lambda tr, rig: setup.user_objective(tr)
    return lambda tr, rig: rollout_cost(tr, rig, setup.objective)


PERTURB_STREAM = 0x5E7  # fold_in tag of the gains' perturbation, apart from the sensor noise's stream


def rollouts_per_rig(margin: float, estimator: str = "first") -> int:
    """Rollouts a gradient step runs per rig: two with a gain margin δ > 0 (at the gains and
    e^δ higher, :func:`batch_cost_fn`) or the mixed estimator (an antithetic pair,
    :func:`mixed_estimate_fn`), one otherwise."""
    return 2 if margin > 0 or estimator == "mixed" else 1


def batch_cost_fn(setup: TuneSetup, config: SimConfig | None = None, perturb: bool = False) -> Callable:
    """(log-gains (P,), rigs batch, keys (B,)) → aggregated objective.

    ``perturb`` (the gradient step) switches on what only the step's objective has:

    - smoothing (``setup.smoothing`` = σ > 0): rollout i runs at the log-gains x + σ εᵢ,
      εᵢ ~ N(0, I) drawn from its own key, so the batch's gradient is an unbiased estimate of the
      gradient of the Gaussian-smoothed cost E[J(x + σε)] — the mean of exact gradients at
      perturbed gains, at no extra cost (one rollout per rig as before). Steps and cliffs
      narrower than σ are averaged out of the direction (Suh et al., ICML 2022).
    - a gain margin (``setup.margin`` = δ > 0): every rig also runs with every tuned gain e^δ
      higher (same rig, same noise), and the objective is the mean of the two aggregates,
      ½ [J(x) + J(x + δ)]. The cost jumps where the loop loses stability at high gains (the
      cliff, docs/results.md); the second term meets it δ earlier, so its gradient pushes the
      iterate away from the cliff before the first term falls over it. Twice the rollouts.
    """
    sigma = setup.smoothing if perturb else 0.0
    margin = setup.margin if perturb else 0.0
    per_rig = sigma > 0 or margin > 0

    measure = _measure(setup)
    scenario = scenario_of(setup, setup.grad_config if config is None else config)
    copies = rollouts_per_rig(margin)  # rollouts per rig differentiated together

    def rollouts(rigs, keys, gains):
        at_once = scenario.at_once(keys.shape[0] * copies, rigs)  # what reverse mode stores
        return batched_rollout(at_once, measure, per_rig_gains=per_rig, compile=False)(rigs, keys, gains)

    def gains_of(log_gains, key, shift):
        if sigma > 0:
            eps = jax.random.normal(jax.random.fold_in(key, PERTURB_STREAM), log_gains.shape, log_gains.dtype)
            log_gains = log_gains + sigma * eps
        return unflatten(setup.base_gains, setup.names, jnp.exp(log_gains + shift))

    def f(log_gains, rigs, keys):
        if not per_rig:
            gains = unflatten(setup.base_gains, setup.names, jnp.exp(log_gains))
            return aggregate(rollouts(rigs, keys, gains), setup.objective)

        def cost_at(shift):
            gains = jax.vmap(gains_of, in_axes=(None, 0, None))(log_gains, keys, shift)
            return aggregate(rollouts(rigs, keys, gains), setup.objective)

        if margin > 0:  # both in one batched rollout of 2B
            return jnp.mean(jax.vmap(cost_at)(jnp.array([0.0, margin], log_gains.dtype)))
        return cost_at(0.0)

    return f


def rollout_costs_fn(setup: TuneSetup, config: SimConfig | None = None) -> Callable:
    """(log-gains (N, P), rigs (N), keys (N,)) → (N,) the cost of every rollout at its own gains,
    on the gradient path (``config``, default ``setup.grad_config``). Not jitted: the reverse pass
    of its sum in the rows is every rollout's own gradient in one pass."""
    measure = _measure(setup)
    scenario = scenario_of(setup, setup.grad_config if config is None else config)

    def costs(log_gains, rigs, keys):
        gains = jax.vmap(lambda y: unflatten(setup.base_gains, setup.names, jnp.exp(y)))(log_gains)
        at_once = scenario.at_once(log_gains.shape[0], rigs)
        return batched_rollout(at_once, measure, per_rig_gains=True, compile=False)(rigs, keys, gains)

    return costs


def _pairs(setup: TuneSetup, config: SimConfig | None = None) -> tuple[Callable, Callable]:
    """(offsets(x, keys) → ((2B, P) log-gain offsets ±σεᵢ, ε (B, P)), costs_at(log-gains (2B, P),
    rigs (B), keys (B,)) → (2B,)): the antithetic pairs' two parts (:func:`pair_costs_fn`), on
    the path ``config`` (default ``setup.grad_config``)."""
    sigma = setup.smoothing
    if not sigma > 0:
        raise InputError("the mixed estimator needs a smoothing σ > 0 (its antithetic pairs sit at ±σ)")
    if setup.objective.aggregate != "mean":
        raise InputError(f"the mixed estimator needs the mean aggregate, not {setup.objective.aggregate!r}")
    costs = rollout_costs_fn(setup, config)
    twice = lambda a: jnp.concatenate([a, a])  # noqa: E731  (pair i and B + i: rig i, its noise)

    def offsets(x, keys):
        eps = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, PERTURB_STREAM), x.shape, x.dtype))(keys)
        return sigma * jnp.concatenate([eps, -eps]), eps

    def costs_at(log_gains, rigs, keys):
        return costs(log_gains, jax.tree_util.tree_map(twice, rigs), twice(keys))

    return offsets, costs_at


def pair_costs_fn(setup: TuneSetup) -> Callable:
    """(log-gains x (P,), rigs batch (B), keys (B,)) → (costs (2B,), ε (B, P)): the mixed
    estimator's antithetic pairs, rollout i at x + σεᵢ and rollout B + i at x − σεᵢ on rig i with
    its sensor noise (σ = ``setup.smoothing``; εᵢ drawn from the rig's key as in
    :func:`batch_cost_fn`, so the first B are the smoothed gradient's own rollouts)."""
    offsets, costs_at = _pairs(setup)

    def costs(x, rigs, keys):
        d, eps = offsets(x, keys)
        return costs_at(x[None] + d, rigs, keys), eps

    return costs


def pair_gradients_fn(setup: TuneSetup) -> Callable:
    """(x, rigs, keys) → (costs (2B,), exact gradients (2B, P) of each rollout's cost in x, ε (B, P))
    for the pairs of :func:`pair_costs_fn`, in one pass: reverse mode differentiates the sum of the
    costs in the (2B, P) per-rollout log-gains (each row reaches one cost only, so its cotangent
    is that rollout's gradient), forward mode carries P tangents of x through all 2B rollouts."""
    if setup.mode not in ("reverse", "forward"):
        raise ValueError(f"mode = {setup.mode!r}; allowed: reverse, forward")
    offsets, costs_at = _pairs(setup, differentiated_config(setup))

    def grads(x, rigs, keys):
        d, eps = offsets(x, keys)
        if setup.mode == "reverse":
            f, pull = jax.vjp(lambda rows: costs_at(rows, rigs, keys), x[None] + d)
            (g,) = pull(jnp.ones_like(f))
        else:
            g, f = jax.jacfwd(lambda y: (costs_at(y[None] + d, rigs, keys),) * 2, has_aux=True)(x)
        return f, g, eps

    return grads


def mixed_estimate_fn(setup: TuneSetup) -> Callable:
    """(log-gains x (P,), rigs batch (B), keys (B,)) → (cost, :class:`pamjax.tuning.estimator.MixedEstimate`).

    Every rig runs an antithetic pair at x ± σεᵢ with the same sensor noise
    (:func:`pair_costs_fn`); cost: the mean of the 2B rollouts' objectives; the estimate blends
    the pairs' exact gradients (:func:`pair_gradients_fn`) and their cost differences by their
    variances (pamjax.tuning.estimator). Why: the differences see what the exact gradients cannot
    (a cost that jumps where the loop loses stability), and per-rollout gradients give both
    estimates' variances, which set the blend.
    """
    pairs = pair_gradients_fn(setup)

    def estimate(x, rigs, keys):
        f, g, eps = pairs(x, rigs, keys)
        n = keys.shape[0]
        return jnp.mean(f), EST.mixed(f[:n], f[n:], g[:n], g[n:], eps, setup.smoothing)

    return estimate


def minibatch(setup: TuneSetup, key, step: int, n: int | None = None):
    k = jax.random.fold_in(key, step)
    k_rig, k_noise = jax.random.split(k)
    n = setup.batch if n is None else n
    base = nominal_rig() if setup.base_rig is None else setup.base_rig
    rigs, _ = unc.sample(setup.uset, k_rig, n, base)
    keys = jax.vmap(lambda i: jax.random.fold_in(k_noise, i))(jnp.arange(n))
    # not sharded: with the batch split over two XLA host devices the reverse pass got 2.2× slower
    # (the gains' cotangent is reduced across devices inside the backward loop); validation,
    # forward only, is sharded
    return rigs, keys


# What the tuners build per setup (jitted and compiled functions), keyed by the setup's identity
# and what was built: a TuneSetup holds arrays and a user objective, so it is not hashable. The
# setup is kept beside the value, so a recycled id() never returns another setup's function.
_CACHE: dict[tuple, tuple] = {}


def _cached(setup: TuneSetup, what, make: Callable):
    hit = _CACHE.get((id(setup), what))
    if hit is not None and hit[0] is setup:
        return hit[1]
    value = make()
    _CACHE[(id(setup), what)] = (setup, value)
    return value


def clear_compiled() -> None:
    """Forget every function the tuners compiled (each holds its XLA program and its setup alive):
    for a long-lived process that tunes many setups."""
    _CACHE.clear()


def value_and_grad_fn(setup: TuneSetup):
    """Jitted (cost, gradient) of the batch objective, and the blend's weight α with the mixed
    estimator ((cost, gradient, α)); cached per setup so resuming reuses it."""
    return _cached(setup, "value_and_grad", lambda: _make_value_and_grad(setup))


def differentiated_config(setup: TuneSetup) -> SimConfig:
    """The gradient path as the gradient step runs it: in reverse mode with its truncated-gradient
    windows side by side (:attr:`pamjax.plant.SimConfig.parallel_windows`; the same cost and
    gradient). Why reverse only: measured at the defaults (8 rigs × 10 s, 2.5 s windows,
    BENCHMARKS.md "Windows side by side"), the reverse step took 10-20 % less time, while
    forward mode, whose tangents already make its work wide, ran no faster and compiled longer."""
    config = setup.grad_config
    if setup.mode == "reverse" and config.gradient_window and config.window_cut == "all":
        return dataclasses.replace(config, parallel_windows=True)
    return config


def value_and_jacfwd(f: Callable) -> Callable:
    """(value, gradient) of a scalar ``f`` in its first argument by forward mode: one pass for
    the value and its P tangents (the value rides along as ``jax.jacfwd``'s aux, so ``f`` is
    traced once)."""

    def vg(x, *args):
        grad, value = jax.jacfwd(lambda y: (f(y, *args),) * 2, has_aux=True)(x)
        return value, grad

    return vg


def _make_value_and_grad(setup: TuneSetup):
    if setup.estimator == "mixed":  # (cost, ĝ, α)
        est = mixed_estimate_fn(setup)

        def vg(x, rigs, keys):
            cost, e = est(x, rigs, keys)
            return cost, e.grad, e.alpha

        return compiler.jit(vg, reverse=setup.mode == "reverse")
    if setup.estimator != "first":
        raise ValueError(f"estimator = {setup.estimator!r}; allowed: first, mixed")
    if setup.rig_clip > 0 or setup.hard_rigs > 0:  # (cost, gradient, every rig's cost and slope)
        return compiler.jit(per_rig_value_and_grad(setup), reverse=setup.mode == "reverse")
    f = batch_cost_fn(setup, differentiated_config(setup), perturb=True)
    if setup.mode == "reverse":
        return compiler.jit(jax.value_and_grad(f), reverse=True)
    if setup.mode == "forward":
        return compiler.jit(value_and_jacfwd(f))
    raise ValueError(f"mode = {setup.mode!r}; allowed: reverse, forward")


def per_rig_refusal(
    rig_clip: float, hard_rigs: int, margin: float, smoothing: float, estimator: str, aggregate: str
) -> str | None:
    """Why the per-rig step (:func:`per_rig_value_and_grad`, taken by ``--rig-clip`` and
    ``--hard-rigs``) cannot run with these options, naming the first per-rig flag given and the
    first option it does not combine with, or None: it needs one rollout per rig and the mean of
    their costs. Shared by the command line's check and the library's."""
    conflict = next(
        (
            what
            for what, on in (
                ("--margin", margin > 0),
                ("--smoothing", smoothing > 0),
                ("--estimator mixed", estimator != "first"),
                (f"--aggregate {aggregate}", aggregate != "mean"),
            )
            if on
        ),
        None,
    )
    for flag, on, does in (
        ("--rig-clip", rig_clip > 0, "takes each rig's own gradient of the mean"),
        ("--hard-rigs", hard_rigs > 0, "ranks each rig's own cost"),
    ):
        if on and conflict:
            return f"{flag} {does}: it does not combine with {conflict}"
    return None


def per_rig_value_and_grad(setup: TuneSetup) -> Callable:
    """(log-gains x (P,), rigs batch (B), keys (B,)) → (mean cost, gradient, every rig's cost
    (B,), the norm of every rig's own gradient (B,)).

    With ``setup.rig_clip`` = F > 0 the gradient is the mean of the rigs' own gradients, each
    scaled down to F × the batch's median per-rig norm where it is longer; a rig whose gradient
    is not finite counts zero. Without, it is the gradient of the mean cost (the mean of the
    rigs' own gradients, whose norms are returned).

    Why the cap: a rig near a stability cliff or in a limit cycle can have a gradient hundreds
    of times the others' (docs/results.md, "What a window cuts"), and in the plain mean it alone
    sets the step's direction; the cap keeps its sign and its say bounded. Measured with the
    plant cut on three seeds it did not close the tails (same section), so it is off by default.
    The per-rig costs and norms are what the hard-rig memory ranks (:func:`tune`). Per-rig
    gradients cost no more than the batch's: the rollouts are independent, so one reverse pass
    over the rows of :func:`rollout_costs_fn` (or one forward pass with P tangents) gives all of
    them. Needs the mean aggregate and one rollout per rig (no margin, smoothing or mixed
    estimator)."""
    refusal = per_rig_refusal(
        setup.rig_clip, setup.hard_rigs, setup.margin, setup.smoothing, setup.estimator, setup.objective.aggregate
    )
    if refusal:
        raise InputError(refusal)
    costs = rollout_costs_fn(setup, differentiated_config(setup))
    factor = setup.rig_clip

    def per_rig(x, rigs, keys):
        rows = lambda y: jnp.broadcast_to(y, (keys.shape[0],) + y.shape)  # noqa: E731
        if setup.mode == "reverse":
            summed = lambda xs: (lambda v: (jnp.sum(v), v))(costs(xs, rigs, keys))  # noqa: E731
            (_, values), grads = jax.value_and_grad(summed, has_aux=True)(rows(x))
        else:
            grads, values = jax.jacfwd(lambda y: (costs(rows(y), rigs, keys),) * 2, has_aux=True)(x)
        norms = jnp.linalg.norm(grads, axis=1)
        if factor > 0:
            finite = jnp.isfinite(norms) & jnp.all(jnp.isfinite(grads), axis=1)
            cap = factor * jnp.nanmedian(jnp.where(finite, norms, jnp.nan))
            scale = jnp.where(finite, jnp.minimum(1.0, cap / jnp.where(norms > 0, norms, 1.0)), 0.0)
            grads = jnp.where(finite[:, None], grads, 0.0) * scale[:, None]
        return jnp.mean(values), jnp.mean(grads, axis=0), values, norms

    return per_rig


HARD_STREAM = 0x4A2D  # fold_in tag of the hard-rig memory's first rigs, apart from the steps' draws


def joined(batch, other):
    """Two (rigs, keys) batches as one, ``batch``'s rows first."""
    cat = lambda a, b: jnp.concatenate([a, b])  # noqa: E731
    return jax.tree.map(cat, batch[0], other[0]), cat(batch[1], other[1])


def hardest_rigs(rigs, keys, scores, m: int):
    """The ``m`` rows of (rigs, keys) whose ``scores`` (costs or gradient norms) are highest,
    highest first (ties: the earlier row). A rig whose score is not finite ranks last: its
    gradient is not finite, so kept it would make the tuner skip every later step
    (:func:`skip_outliers`)."""
    c = np.asarray(scores, float)
    order = np.argsort(-np.where(np.isfinite(c), c, -np.inf), kind="stable")[:m]
    return jax.tree.map(lambda a: a[order], rigs), keys[order]


def _save_checkpoint(path: Path, step, x, opt_state, history, key, settings: str = "{}", spent_s: float = 0.0, hard=None):
    leaves = jax.tree_util.tree_leaves(opt_state)
    # the hard-rig memory (rigs, keys): its rigs' leaves as hard_0 … and their noise keys
    kept = {}
    if hard is not None:
        kept = {f"hard_{i}": np.asarray(a) for i, a in enumerate(jax.tree_util.tree_leaves(hard[0]))}
        kept["hard_keys"] = np.asarray(hard[1])
    tmp = path.with_name(path.name + ".tmp.npz")
    record_run_state(path.parent, path.name, tmp.name)  # pamjax's own before it exists (outdir)
    np.savez(
        tmp,
        step=step,
        x=np.asarray(x),
        key=np.asarray(key),
        history=History.from_rows(history, len(x)).to_array(),
        settings=np.asarray(settings),
        spent_s=np.asarray(float(spent_s)),
        **{f"opt_{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)},
        **kept,
    )
    os.replace(tmp, path)  # atomic: a kill never leaves a half-written checkpoint


def checkpoint_settings(path: Path) -> dict:
    """The settings a checkpoint was made with (``settings=`` of :func:`tune`), read without
    compiling anything; raises ValueError naming the file if it is corrupt or truncated."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            for k in ("step", "x", "key", "history"):
                z[k]
            # the optimiser's arrays, read now rather than after the compile: opt_0 … opt_{n-1}, each readable
            opt = sorted(int(k[4:]) for k in z.files if k.startswith("opt_") and k[4:].isdigit())
            if not opt or opt != list(range(len(opt))):
                raise KeyError("opt_*")
            for i in opt:
                z[f"opt_{i}"]
            History.from_array(z["history"], z["x"].size)  # ValueError: another width
            return json.loads(str(z["settings"])) if "settings" in z.files else {}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
        raise CheckpointError(
            f"--resume: checkpoint {path} is unreadable ({type(e).__name__}); start again without --resume"
        ) from None


def _load_checkpoint(path: Path, opt_state_template):
    n = len(jax.tree_util.tree_leaves(opt_state_template))
    with np.load(path) as z:
        if sorted(k for k in z.files if k.startswith("opt_")) != sorted(f"opt_{i}" for i in range(n)):
            raise CheckpointError(f"--resume: checkpoint {path} holds another optimiser's state; start again without --resume")
        leaves = [jnp.asarray(z[f"opt_{i}"]) for i in range(n)]
        opt_state = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(opt_state_template), leaves)
        history = History.from_array(z["history"], z["x"].size).rows()
        spent = float(z["spent_s"]) if "spent_s" in z.files else 0.0  # written since 2026-12-23
        return int(z["step"]), jnp.asarray(z["x"]), opt_state, history, jnp.asarray(z["key"]), spent


def _load_hard(path: Path, template):
    """The hard-rig memory a checkpoint holds, shaped like ``template`` ((rigs, keys))."""
    structure = jax.tree_util.tree_structure(template[0])
    with np.load(path) as z:
        if "hard_keys" not in z.files:
            raise CheckpointError(f"--resume: checkpoint {path} holds no hard-rig memory; start again without --resume")
        leaves = [jnp.asarray(z[f"hard_{i}"]) for i in range(structure.num_leaves)]
        return jax.tree_util.tree_unflatten(structure, leaves), jnp.asarray(z["hard_keys"])


def compile_cached(setup: TuneSetup, tag, make: Callable, *args):
    """(``make()`` lowered and compiled for ``args``, seconds the compilation took), cached per
    setup, ``tag`` and argument shapes (0 s when cached): resumed and repeated runs compile once,
    and the optimisers compile ahead of their loops so that budgets count optimisation only."""
    shapes = tuple((np.shape(a), str(np.asarray(a).dtype)) for a in jax.tree_util.tree_leaves(args))
    t0, built = time.perf_counter(), []
    compiled = _cached(setup, ("compiled", tag, shapes), lambda: built.append(True) or make().lower(*args).compile())
    return compiled, (time.perf_counter() - t0) if built else 0.0


def compiled_value_and_grad(setup: TuneSetup, x, rigs, keys):
    """(compiled (cost, gradient) function, seconds it took to compile; 0 when cached)."""
    return compile_cached(setup, "value_and_grad", lambda: value_and_grad_fn(setup), x, rigs, keys)


def population_cost_fn(setup: TuneSetup, config: SimConfig):
    """Jitted (log-gains (K, P), rigs, keys) → (K,) objectives: one batched rollout per generation."""
    return compiler.jit(jax.vmap(batch_cost_fn(setup, config), in_axes=(0, None, None)))


def compiled_population_cost(setup: TuneSetup, config: SimConfig, xs, rigs, keys):
    """(compiled :func:`population_cost_fn`, seconds it took; 0 when cached for this setup and shapes)."""
    return compile_cached(setup, ("population", config), lambda: population_cost_fn(setup, config), xs, rigs, keys)


def _shard_population(xs: np.ndarray):
    devices = jax.devices()
    if len(devices) < 2 or xs.shape[0] % len(devices):
        return jnp.asarray(xs)
    mesh = jax.sharding.Mesh(np.array(devices), ("pop",))
    return jax.device_put(xs, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("pop")))


def keep_going(done: int, steps: int | None, budget_s: float | None, spent_s: float | None) -> bool:
    """Whether an optimiser loop makes another step or generation: fewer than ``steps`` done
    (None: no limit) and fewer than ``budget_s`` of the run's seconds spent (``spent_s``; None
    before a fresh run's first step, so at least one is made)."""
    return (steps is None or done < steps) and not (budget_s is not None and spent_s is not None and spent_s >= budget_s)


class Optimiser(NamedTuple):
    """What a tuner plugs into :func:`optimise`: how it makes one step and how it saves its state.

    step(state, index, rigs, keys, spent_s) → (state, postfix): one gradient step or CMA-ES
    generation on minibatch ``index`` (its rigs and noise keys, :func:`minibatch`), ``spent_s``
    seconds of optimisation spent before it (a resumed run's earlier seconds included); postfix:
    the progress bar's text. save(state, done, spent_s) writes the checkpoint after ``done`` steps
    and ``spent_s`` seconds (None: no checkpoint).
    label and unit name the bar and the interrupt message ("tune", "step").
    """

    step: Callable
    save: Callable | None
    label: str
    unit: str


def optimise(
    opt: Optimiser,
    state,
    *,
    setup: TuneSetup,
    key,
    start: int,
    steps: int | None,
    budget_s: float | None,
    checkpoint: Path | None,
    checkpoint_every: int,
    progress: bool | None,
    spent_s: float = 0.0,
):
    """The loop both tuners run: from step ``start`` (a resumed run's) until ``steps`` are done or
    ``budget_s`` seconds of optimisation are spent (checked after each step; ``spent_s``: the
    seconds a resumed run spent before its checkpoint, so the budget is the whole run's), with a
    progress bar, the checkpoint written every ``checkpoint_every`` steps and after the last one,
    and a Ctrl-C deferred to the end of the step, where the checkpoint is written and
    :class:`pamjax.interrupts.Interrupted` raised (exit 130, naming what ``--resume`` continues).

    Returns (state, times, done): the final state, the seconds of optimisation at the end of each
    step of this call (counted from the run's start, ``spent_s`` included), and the steps done in
    all (``start`` included).
    """
    enabled = progress_mod.wanted() if progress is None else progress
    bar = progress_mod.bar(steps, opt.label, opt.unit + "s", enabled=enabled, initial=start)
    times, t0, done = [], time.perf_counter() - spent_s, start
    spent = spent_s or None  # a resumed run's seconds (one whose budget was spent makes no step)
    with interrupts.deferred() as stop:
        while keep_going(done, steps, budget_s, spent):
            state, postfix = opt.step(state, done, *minibatch(setup, key, done), time.perf_counter() - t0)
            done += 1
            spent = time.perf_counter() - t0
            times.append(spent)
            bar.set_postfix_str(postfix)
            bar.update(1)
            interrupted = stop.requested()  # read once: the checkpoint written is the one named
            due = done % checkpoint_every == 0 or not keep_going(done, steps, budget_s, spent)
            if opt.save is not None and (due or interrupted):
                opt.save(state, done, spent)
            if interrupted:
                bar.close()
                if opt.save is None:
                    raise interrupts.Interrupted()
                raise interrupts.Interrupted(f"{checkpoint} after {opt.unit} {done} (--resume continues it)")
    bar.close()
    return state, times, done


class SkipOutliersState(NamedTuple):
    norms: jax.Array  # (window,) norms of the past finite gradients, NaN where none yet (a ring)
    count: jax.Array  # () int32, finite norms seen so far


def skip_outliers(factor: float, window: int = 4096, clip_factor: float = 0.0) -> optax.GradientTransformation:
    """An optax transformation that zeroes an update that is not finite or whose global norm
    exceeds ``factor`` × the median norm of the previous finite ones (the last ``window``), and
    with ``clip_factor`` > 0 scales a kept update whose norm exceeds ``clip_factor`` × that median
    down to it (the first update, with no history, is kept as it is).

    Why: closed loops with saturations can have exploding sensitivities on some rigs
    (``experiments/gradient_horizon.py``): one such minibatch (|∇| ≈ 1e31 where it is normally
    1e-3) would throw the gains out of their basin; clipping alone keeps its direction, which is
    meaningless. Zeroed, the optimiser's moments see a zero gradient for that step and go on.
    Every finite norm, outliers included, enters the median (as the tuner has always done).

    Why the clip (adaptive clipping against the gradient's own history, as in AutoClip,
    Seetharaman et al., MLSP 2020): a minibatch holding a rig near a stability cliff has a
    gradient several times the others' (7× on seed 12 of the race, 50× on seed 4 at
    ``--lr 0.1``), below any skip threshold. Adam gives it the weight of its size: it takes over
    the first moment for about ten steps and the second for the rest of a short run, so the iterate
    turns with that one rig and its later steps shrink (docs/results.md, "Adam's moments and one
    rig"). Clipped to the median's scale it counts as one step's direction among the others.
    """

    def init(params):
        del params
        return SkipOutliersState(jnp.full((window,), jnp.nan), jnp.zeros((), jnp.int32))

    def update(updates, state, params=None):
        del params
        norm = optax.tree.norm(updates)
        finite = jnp.isfinite(norm)
        median, seen = jnp.nanmedian(state.norms), state.count > 0
        keep = finite & ~(seen & (norm > factor * median))
        scale = 1.0
        if clip_factor > 0:
            bound = clip_factor * median
            scale = jnp.where(seen & (norm > bound), bound / norm, 1.0)  # a skipped update's is unused
        updates = jax.tree.map(lambda u: jnp.where(keep, scale * u, jnp.zeros_like(u)), updates)
        norms = jnp.where(finite, state.norms.at[state.count % window].set(norm), state.norms)
        return updates, SkipOutliersState(norms, state.count + finite.astype(jnp.int32))

    return optax.GradientTransformation(init, update)


class StepScaleState(NamedTuple):
    scale: jax.Array  # () the factor every update is multiplied by: 1, halved at each retreat


def step_scale() -> optax.GradientTransformation:
    """An optax transformation that multiplies the update by the factor its state holds (1 at
    the start). Why a state, not a constant: :func:`tune`'s retreat halves it, and in the
    optimiser's state it is checkpointed with the rest, so a resumed run continues at the same
    step length."""

    def init(params):
        del params
        return StepScaleState(jnp.ones(()))

    def update(updates, state, params=None):
        del params
        return jax.tree.map(lambda u: state.scale * u, updates), state

    return optax.GradientTransformation(init, update)


def retreated(opt: optax.GradientTransformation, opt_state, x):
    """The optimiser's state after a retreat to ``x``: Adam's moments (and its step count, so a
    schedule over the steps starts again; one over the budget's clock goes on) as at a fresh start
    from ``x``, the step scale halved; the outlier filter's record of gradient norms kept."""
    fresh = opt.init(x)
    scale = opt_state[-1].scale
    return (opt_state[0], *fresh[1:-1], StepScaleState(0.5 * scale))


def step_factor(spent_s: float, budget_s: float) -> float:
    """The cosine schedule's factor on a step made after ``spent_s`` of ``budget_s`` seconds:
    ½ (1 + cos(π · spent/budget)), 1 at the start, 0 at the end of the budget.

    Why by the clock: with a time budget the number of steps is not known in advance, and the
    step must shrink as the budget runs out. Measured (15 per-muscle numbers, 90 s, seeds 6
    and 7, docs/results.md "A step that shrinks"): at a constant step the iterate held CMA-ES's
    final cost at half the budget, then walked past a stability cliff that one rig in about 256
    falls off (0.00414 and 0.00637 on 256 held-out rigs; CMA-ES 0.00359, 0.00355); decayed by
    the clock it ended at 0.00357 and 0.00351. The price: a budget run's iterates depend on how
    fast its steps ran."""
    return 0.5 * (1.0 + math.cos(math.pi * min(max(spent_s / budget_s, 0.0), 1.0)))


def tune(
    setup: TuneSetup,
    *,
    steps: int | None,
    key,
    lr: float = 0.05,
    clip: float = 1.0,
    schedule: str = "constant",
    box: float = 10.0,
    checkpoint: Path | None = None,
    checkpoint_every: int = 5,
    resume: bool = False,
    progress: bool | None = None,
    outlier_factor: float = 100.0,
    clip_median: float = 0.0,
    select_every: int = 0,
    select_batch: int = 8,
    settings: dict | None = None,
    write_checkpoint: bool = True,
    budget_s: float | None = None,
    line_search: tuple[float, ...] = (),
    retreat: float = 0.0,
    select_config: SimConfig | None = None,
    lr_factors: dict[str, float] | None = None,
) -> TuneResult:
    """Run the tuner; returns a :class:`pamjax.tuning.result.TuneResult`.

    ``steps``: gradient steps (None: until ``budget_s`` is spent). ``budget_s``: stop after that
    many seconds of optimisation (a resumed run's seconds before its checkpoint count) —
    compilation is done ahead of the loop and not counted; the selection scoring is. ``times``
    in the result: seconds of optimisation at the end of each step, ``compile_s`` the
    compilation. ``schedule``: Adam's step length, constant or cosine —
    decayed to zero over ``steps`` where they are given, else over ``budget_s`` by the clock
    (:func:`step_factor`; a resumed run continues the clock of its checkpoint).

    Closed loops with saturations can have exploding sensitivities on some rigs (see
    ``experiments/gradient_horizon.py``): a minibatch gradient whose norm exceeds ``outlier_factor``
    times the median of the previous norms is treated like a divergent minibatch and skipped
    (``outlier_factor`` 0: never; a non-finite gradient always is);
    with ``clip_median`` > 0 one whose norm exceeds ``clip_median`` times that median is scaled
    down to it (:func:`skip_outliers`). Skipping has a price: the minibatch that holds a rig past
    a stability cliff has the largest gradient of all, pointing back from the cliff; skipped, the
    tuner never learns of the cliff (docs/results.md, "A longer step for Γ3").
    With ``select_every > 0`` the iterate is scored every that many steps on a fixed *selection*
    batch (its own key; not the held-out validation set) and the best one is returned (early
    stopping); the selection rollouts are counted in ``n_rollouts``. ``select_config``: the path
    the selection batch runs (None: the gradient's, ``setup.grad_config``).

    ``retreat`` (a factor > 1; 0: off; needs ``select_every``): when a scored iterate's selection
    cost exceeds ``retreat`` × the best so far (or is not finite), the iterate has crossed a
    stability cliff: the tuner goes back to the best scored iterate (the start before any),
    restarts Adam's moments there and halves its step length. Why: Adam's steps have nearly
    constant length along a consistent gradient, so the iterate walks into the cliff at full
    speed, and once past it its momentum (and the outlier filter's zeroed gradients) keep it
    there for the rest of the budget (docs/results.md, "The race").

    ``line_search`` (multipliers c, e.g. (0.5, 1, 2, 4, 8); empty: off): each step also scores
    x + c·Δ for every c and c = 0 (Δ: the optimiser's update) on the step's own rigs and noise,
    in one batched forward rollout on the smooth path, and moves to the best of them (staying
    put when none beats x). Why: a forward rollout costs a fraction of a gradient, Adam's fixed
    step is too short far from the optimum and too long beside the stability cliffs, and the
    scored candidates see both. ``line_search_choices`` in the result: the c taken at each step.

    With ``setup.hard_rigs`` = M > 0 each step runs its fresh minibatch and the M rigs of a
    *hard-rig memory* (with their noise keys), and its cost and gradient are the mean over all of
    them; after the step the memory keeps the M of those rigs whose costs were highest at the
    step's gains (``setup.hard_rank`` "cost"), or whose own gradients were longest ("slope": a
    rig still cheap one step before a cliff has a steep cost) (:func:`hardest_rigs`). It starts
    with M rigs of its own draw and is checkpointed. Why: the tails the 2048-rig judge finds come
    from rare rigs near a stability cliff, which the 8 fresh rigs of a step meet now and then
    and forget at the next (docs/results.md, "A memory of hard rigs"); the memory keeps them in
    every step until others rank higher. The objective is tilted toward them (the mean of fresh
    and kept rows).

    ``lr_factors`` ({gain name: F}; absent names 1): Adam's step for every number of that gain
    is F × ``lr`` (:func:`coordinate_factors`). Why: Adam moves each coordinate about ``lr`` a
    step whatever its gradient's size, so a gain whose optimum lies far (the adaptation rate Γ3,
    10× off its default where CMA-ES ends) needs several times the steps of one whose optimum
    lies near a stability cliff (k3). Measured at six gains with ``gamma3``: 3 (docs/results.md,
    "A longer step for Γ3"): lower on most seeds, and past a rare rig's cliff on some.
    """
    check_tunable(setup.base_gains, setup.names)
    x0 = jnp.log(jnp.asarray(flat_gains(setup.base_gains, setup.names)))
    lo, hi = x0 - math.log(box), x0 + math.log(box)
    if steps is None and budget_s is None:
        raise ValueError("tune needs steps, budget_s or both")
    if schedule not in ("constant", "cosine"):
        raise ValueError(f"schedule {schedule!r}: allowed: constant, cosine")
    # cosine over the steps where they are given, else over the budget's seconds (step_factor)
    by_steps = schedule == "cosine" and steps is not None
    sched = optax.cosine_decay_schedule(lr, max(steps, 1)) if by_steps else optax.constant_schedule(lr)
    # a divergent or exploding minibatch is skipped, the rest clipped; the box is a projection
    factors = jnp.asarray(coordinate_factors(setup.base_gains, setup.names, lr_factors or {}))
    opt = optax.chain(
        skip_outliers(outlier_factor if outlier_factor > 0 else math.inf, clip_factor=clip_median),
        optax.clip_by_global_norm(clip),
        optax.adam(sched),
        optax.stateless(lambda updates, params: jax.tree.map(lambda u: factors * u, updates)),
        step_scale(),
    )
    if retreat and not select_every:
        raise ValueError("retreat needs select_every > 0 (it watches the selection costs)")
    if setup.hard_rank not in ("cost", "slope"):
        raise ValueError(f"hard_rank {setup.hard_rank!r}: allowed: cost, slope")
    x, opt_state, history, start, spent_s = x0, opt.init(x0), [], 0, 0.0
    hard = minibatch(setup, jax.random.fold_in(key, HARD_STREAM), 0, setup.hard_rigs) if setup.hard_rigs > 0 else None
    if resume:
        if checkpoint is None or not checkpoint.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {checkpoint}")
        start, x, opt_state, history, saved_key, spent_s = _load_checkpoint(checkpoint, opt_state)
        if not np.array_equal(np.asarray(saved_key), np.asarray(key)):
            raise CheckpointError("--resume: the checkpoint was made with another --seed")
        hard = None if hard is None else _load_hard(checkpoint, hard)
    # the rows a step runs: its fresh minibatch, then the hard-rig memory's
    with_hard = lambda batch, hard: batch if hard is None else joined(batch, hard)  # noqa: E731
    t_compile = time.perf_counter()
    vg, _ = compiled_value_and_grad(setup, x, *with_hard(minibatch(setup, key, start), hard))
    mult = np.concatenate([[0.0], np.asarray(line_search, float)]) if len(line_search) else None
    if mult is not None:
        pop, _ = compiled_population_cost(
            setup,
            setup.grad_config,
            _shard_population(np.tile(np.asarray(x), (mult.size, 1))),
            *with_hard(minibatch(setup, key, start), hard),
        )
    choices = []
    sel = None
    if select_every:
        sel_rigs, sel_keys = minibatch(setup, jax.random.fold_in(key, 424_242), 0, select_batch)
        sel_cost = compiler.jit(batch_cost_fn(setup, select_config)).lower(x, sel_rigs, sel_keys).compile()
        sel = lambda z: float(sel_cost(z, sel_rigs, sel_keys))
    compile_s = time.perf_counter() - t_compile
    # the best scored iterate so far (a resumed run's earlier rows included)
    restored = History.from_rows(history, x0.size)
    best = min(((c, i) for i, c in enumerate(restored.selection) if np.isfinite(c)), default=(np.inf, None))
    # with a retreat the start counts as scored (scored here, before the budget's clock starts,
    # like the compilation): a retreat before any better iterate goes back to it
    start_score = None  # the start's selection cost, computed once (a deterministic batch)
    if retreat:
        start_score = sel(x0)
        best = best if best[0] < start_score else (start_score, None)

    alphas = []

    def step(state, index, rigs, keys, spent):
        x, opt_state, best, hard = state
        rigs, keys = with_hard((rigs, keys), hard)
        cost, grad, *extra = vg(x, rigs, keys)
        alpha = extra if setup.estimator == "mixed" else []
        alphas.extend(float(a) for a in alpha)
        if hard is not None:  # ranked at the gains the step started from
            ranked = extra[0] if setup.hard_rank == "cost" else extra[1]
            # a rig whose gradient is not finite ranks last by either score
            ranked = jnp.where(jnp.isfinite(extra[1]), ranked, jnp.nan)
            hard = hardest_rigs(rigs, keys, ranked, setup.hard_rigs)
        gnorm = float(jnp.linalg.norm(grad))
        # a diverged rollout's cost is not finite: its gradient must not count (skip_outliers)
        grad = jnp.where(jnp.isfinite(cost), grad, jnp.nan)
        updates, opt_state = opt.update(grad, opt_state, x)
        if schedule == "cosine" and not by_steps:
            updates = step_factor(spent, budget_s) * updates
        if mult is None:
            x = optax.projections.projection_box(optax.apply_updates(x, updates), lo, hi)
        else:
            cands = np.clip(np.asarray(x)[None] + mult[:, None] * np.asarray(updates)[None], np.asarray(lo), np.asarray(hi))
            fs = np.asarray(pop(_shard_population(cands), rigs, keys), float)
            j = int(np.argmin(np.where(np.isfinite(fs), fs, np.inf)))
            choices.append(float(mult[j]))
            x = jnp.asarray(cands[j])
        score = float("nan")
        # scored on a fixed schedule (not "and the last step"), so a run cut short and resumed
        # records exactly the same candidates as one that ran through
        scored = sel is not None and (index + 1) % select_every == 0
        if scored:
            score = sel(x)
            if np.isfinite(score) and score < best[0]:
                best = (score, len(history))
        history.append(History.row(index, cost, gnorm, x, score))
        if retreat and scored and not score <= retreat * best[0]:  # over a cliff (or diverged)
            x = x0 if best[1] is None else jnp.asarray(History.from_rows(history, x0.size).log_gains[best[1]])
            opt_state = retreated(opt, opt_state, x)
        postfix = f"cost {float(cost):.5g}, |grad| {gnorm:.3g}" + (f", α {alphas[-1]:.2f}" if alpha else "")
        if hard is not None:
            finite = np.asarray(ranked, float)[np.isfinite(np.asarray(ranked, float))]
            postfix += f", hardest {finite.max():.3g}" if finite.size else ", hardest: none finite"
        return (x, opt_state, best, hard), postfix

    def save(state, done, spent):  # the iterate, optimiser state, history and memory after ``done`` steps
        x, opt_state, _, hard = state
        settings_text = json.dumps(settings or {}, sort_keys=True)
        _save_checkpoint(checkpoint, done, x, opt_state, history, key, settings_text, spent, hard)

    (x, opt_state, best, _), times, step_count = optimise(
        Optimiser(step, save if checkpoint is not None and write_checkpoint else None, "tune", "step"),
        (x, opt_state, best, hard),
        setup=setup,
        key=key,
        start=start,
        steps=steps,
        budget_s=budget_s,
        checkpoint=checkpoint,
        checkpoint_every=checkpoint_every,
        progress=progress,
        spent_s=spent_s,
    )
    choice, selected_step = "last", None
    record = History.from_rows(history, x0.size)
    if sel is not None:
        # candidates: the scored iterates, the final one and the starting gains
        final_score = sel(x)
        start_score = sel(x0) if start_score is None else start_score
        if best[1] is not None and best[0] < min(final_score, start_score):
            choice, selected_step = "scored", int(record.step[best[1]])
            x = jnp.asarray(record.log_gains[best[1]])
        elif start_score < final_score:
            choice, x = "start", x0  # nothing beat the starting gains on the selection batch
        else:
            choice = "final"
    return TuneResult(
        gains=unflatten(setup.base_gains, setup.names, jnp.exp(x)),
        log_gains=np.asarray(x),
        history=record,
        lo=np.asarray(lo),
        hi=np.asarray(hi),
        selected=choice,
        selected_step=selected_step,
        times=tuple(times),
        compile_s=compile_s,
        steps_done=step_count,
        line_search_choices=tuple(choices),
        mixed_alpha=tuple(alphas),
        spent_s=spent_s,
    )


def _validator(setup: TuneSetup, config: SimConfig):
    """Jitted (rigs, keys, gains) → (costs, metrics); cached so before/after share one compile."""
    return _cached(setup, ("validator", config), lambda: _make_validator(setup, config))


def _make_validator(setup: TuneSetup, config: SimConfig):
    measure = _measure(setup)

    def both(tr, rig):
        return measure(tr, rig), rollout_metrics(tr, rig, config.control_period)

    return batched_rollout(scenario_of(setup, config), both)


# held-out rigs per validation call: bounds the traces held at once (the memory guard counts one
# chunk), and every full chunk shares one compile
VALIDATE_CHUNK = 64


def validate(
    setup: TuneSetup, gains, *, key, n: int, config: SimConfig = SimConfig(valve_mode="pwm"), nominal: bool = False
) -> Validation:
    """Metrics and objective of ``gains`` on ``n`` held-out rigs (or the nominal rig) on the exact
    path, :data:`VALIDATE_CHUNK` rigs per call."""
    base = nominal_rig() if setup.base_rig is None else setup.base_rig
    draws = None
    if nominal:
        n = 1
        rigs = jax.tree.map(lambda x: jnp.asarray(x)[None], base)
    else:
        rigs, draws = unc.sample(setup.uset, key, n, base)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, 10_000 + i))(jnp.arange(n))
    run = _validator(setup, config)
    parts = []
    for i in range(0, n, VALIDATE_CHUNK):  # every rig's draw depends on (key, n, i) only, not the chunk
        part = sweep_mod.shard_batch((jax.tree.map(lambda a, i=i: a[i : i + VALIDATE_CHUNK], rigs), keys[i : i + VALIDATE_CHUNK]))
        # sharded over every device (of every process, in a multi-process run): gather the results
        parts.append(distributed.gather(run(*part, gains)))
    costs, m = jax.tree.map(lambda *a: np.concatenate([np.asarray(x) for x in a]), *parts)
    return Validation.of(costs, m, draws)


def worst_rigs(costs, draws, paths, k: int = 3, shown: int = 3) -> list[dict]:
    """The ``k`` held-out rigs of highest cost (a diverged one, NaN, first) and where each lies in
    the uncertainty set: ``rig`` (its index among the held-out rigs), ``cost``, ``x_median`` (its
    cost over the median of all) and ``off_centre``, the ``shown`` parameters farthest from the
    held-out rigs' mean as [path, z] with z in standard deviations of those rigs' draws.

    Why: a tuned point that puts one rig in 100 into a limit cycle shows in the held-out mean
    only as a standard error, and the corner of the set it lies in says what to check on the
    rig (docs/results.md, "A longer step for Γ3"). ``draws`` (n, p): the uncertainty draws of
    :func:`pamjax.uncertainty.sample`, one column per path of ``paths``.
    """
    costs = np.asarray(costs, float)
    draws = np.asarray(draws, float).reshape(costs.size, -1)
    sd = draws.std(axis=0)
    z = np.where(sd > 0, (draws - draws.mean(axis=0)) / np.where(sd > 0, sd, 1.0), 0.0)
    median = float(np.nanmedian(costs))
    order = np.argsort(np.where(np.isnan(costs), -np.inf, -costs), kind="stable")[:k]
    out = []
    for i in order:
        far = np.argsort(-np.abs(z[i]), kind="stable")[:shown]
        out.append(
            {
                "rig": int(i),
                "cost": float(costs[i]),
                "x_median": float(costs[i] / median) if median > 0 else float("nan"),
                "off_centre": [[paths[j], round(float(z[i, j]), 2)] for j in far],
            }
        )
    return out


def check_gradient(setup: TuneSetup, gains_flat_log, key, rel=1e-3) -> list[dict]:
    """Autodiff gradient vs Richardson central differences, per tuned coordinate, on one minibatch.

    ``rel`` is the step in log-gain units, one value or one per coordinate: weakly sensitive gains
    (the adaptation rates move the cost by ~1e-12 relative per 1e-3 step) need a larger step to
    rise above rounding, strongly sensitive ones a smaller one to keep the truncation error down.
    """
    rel = np.broadcast_to(np.asarray(rel, float), np.shape(gains_flat_log))
    # the mixed estimator's first-order half is this gradient (of its + rollouts); its zeroth-order
    # half is made of costs only, so the exact gradients are what can be checked
    setup = dataclasses.replace(setup, estimator="first")
    rigs, keys = minibatch(setup, key, 0)
    f = compiler.jit(batch_cost_fn(setup, perturb=True))  # the function the tuner differentiates
    _, g = value_and_grad_fn(setup)(gains_flat_log, rigs, keys)
    rows = []
    for j in range(gains_flat_log.size):
        e = jnp.zeros_like(gains_flat_log).at[j].set(1.0)
        d = lambda h: (float(f(gains_flat_log + h * e, rigs, keys)) - float(f(gains_flat_log - h * e, rigs, keys))) / (2 * h)
        fd = (4 * d(rel[j] / 2) - d(rel[j])) / 3
        rows.append(
            {
                "index": j,
                "autodiff": float(g[j]),
                "finite_difference": fd,
                "rel_error": abs(float(g[j]) - fd) / max(abs(fd), 1e-300),
            }
        )
    return rows


def gains_to_json(gains, names=None) -> dict:
    """``{"gains": {name: value or list}}`` — the form ``--config`` reads."""
    out = {}
    for f in dataclasses.fields(gains):
        if names is not None and f.name not in names:
            continue
        v = np.asarray(getattr(gains, f.name))
        out[f.name] = float(v) if v.ndim == 0 else v.tolist()
    return {"gains": out}
