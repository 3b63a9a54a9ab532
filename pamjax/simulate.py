"""The sampled-data closed loop as one ``lax.scan``, and the :class:`Trace` it returns.

At each sample k (t_k = k·T, T the control period): the angle sensors sample θ(t_k) (noise,
quantization, dither), the controller sees the sample from ``measurement_delay`` periods earlier,
computes u_k, and the plant integrates one period under the held u_k (:func:`pamjax.plant.step_period`).

Divergence — a non-finite state, a pressure below vacuum or above 1.5 p_s, or |θ| past
``geometry.posture_limit`` — is *flagged*, never raised: from that period on the state is frozen
and the command is zero, so a batch member that diverges leaves the others untouched.

Reverse mode stores, for each period, the inputs of the controller's step and of every evaluation
of the plant's derivative, each a ``jax.checkpoint`` whose intermediates the backward pass
recomputes (about 4 KB per rig and period on the tuner's path instead of 47 KB, and the reverse
pass 20–40 % faster: :data:`pamjax.plant._derivative_checkpointed`). For memory over long horizons
(``config.remat``: by default beyond :data:`pamjax.plant.REMAT_AUTO_MAX_PERIODS` periods where the
rollouts differentiated together would store more than :data:`pamjax.plant.REMAT_AUTO_MAX_TAPE_BYTES`;
smaller tapes are kept whole, which runs and compiles faster) the scan runs over chunks of ``config.chunk`` periods,
each wrapped in ``jax.checkpoint``: the tape holds one state per chunk, and the backward pass of a
chunk recomputes it once, keeping that chunk's small per-period tape (100 periods × 4 KB per rig).
The periods inside a chunk are not checkpointed again: that level paid when a period's tape was
47 KB, and with the derivative's own checkpoints it is one more forward pass for nothing (64 rigs ×
30 s: reverse 90 s against 105 s, XLA peak 94 MB against 25 MB; BENCHMARKS.md). With
``config.gradient_window`` the carry passes through ``stop_gradient`` at every window start.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp

from . import compiler, kinematics, plant, unmodelled
from . import sensors as sensor_model
from .controllers.common import Measurement
from .divergence import Divergence
from .params import Rig, pytree_dataclass
from .plant import PlantState, SimConfig

# the codes as plain ints, for the traced arithmetic of the rollout
DIVERGED_NONE, DIVERGED_NAN, DIVERGED_PRESSURE, DIVERGED_POSTURE = (int(c) for c in Divergence)


@pytree_dataclass
class Trace:
    """A rollout. Leading axis T = number of control periods (samples at t_k, before step k).

    t (T,) s; theta, theta_ref, theta_meas (T, 2) rad (true, reference, what the controller saw);
    theta_dot (T, 2) rad/s; l, l_ref (T, 3) m; p (T, 3) Pa gauge; u (T, 3) duty in [−1, 1];
    diagnostics: the controller's diagnostics dataclass (e.g. :class:`pamjax.controllers.POARCDiagnostics`),
    every field (T, ...); diverged () bool; diverged_time () s
    (inf if never); diverged_cause () int, a :class:`pamjax.divergence.Divergence` code.
    """

    t: jax.Array
    theta: jax.Array
    theta_ref: jax.Array
    theta_meas: jax.Array
    theta_dot: jax.Array
    l: jax.Array
    l_ref: jax.Array
    p: jax.Array
    u: jax.Array
    diagnostics: Any
    diverged: jax.Array
    diverged_time: jax.Array
    diverged_cause: jax.Array


@pytree_dataclass
class _Carry:
    x: PlantState
    ctrl: Any
    buffer: jax.Array  # (delay + 1, 2) most recent angle samples, oldest first
    diverged: jax.Array
    diverged_time: jax.Array
    cause: jax.Array


def _where(cond, a, b):
    return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)


def divergence_cause(x: PlantState, rig: Rig):
    finite = jnp.all(jnp.isfinite(jnp.concatenate([x.theta, x.theta_dot, x.p])))
    p_bad = jnp.any(x.p < -rig.gas.p_atm) | jnp.any(x.p > 1.5 * rig.gas.supply)
    posture_bad = jnp.any(jnp.abs(x.theta) > rig.geometry.posture_limit)
    return jnp.where(
        ~finite, DIVERGED_NAN, jnp.where(p_bad, DIVERGED_PRESSURE, jnp.where(posture_bad, DIVERGED_POSTURE, DIVERGED_NONE))
    )


def initial_state(rig: Rig, p_init, theta_guess=None, config: SimConfig | None = None) -> PlantState:
    """Rest at the static equilibrium J(θ)ᵀF = G(θ) + d_t for the initial pressures (3,).

    With ``config.unmodelled`` the state of the unmodelled plant, at rest under its own (truth)
    static force: hysteresis z = 0 (a braid that has not moved yet), valves shut, no command yet.
    """
    theta0 = plant.equilibrium(rig, p_init, theta_guess, truth=_truth(config))
    return _at_rest(PlantState(theta0, jnp.zeros_like(theta0), jnp.asarray(p_init, theta0.dtype)), config)


def _truth(config: SimConfig | None) -> bool:
    """Whether the rest is under the unmodelled plant's own static force."""
    return config is not None and config.unmodelled


def _at_rest(x: PlantState, config: SimConfig | None) -> PlantState:
    """``x`` with the unmodelled plant's state where ``config`` asks for it: a braid that has not
    moved yet (hysteresis z = 0), valves shut, no command yet."""
    if not _truth(config):
        return x
    dtype = x.theta.dtype
    return dataclasses.replace(x, z=jnp.zeros(3, dtype), valves=unmodelled.initial_history(config.control_period, dtype))


def _sensed(theta, rig: Rig, config: SimConfig):
    """The posture the sensors see before noise: with their calibration error in the unmodelled plant."""
    return unmodelled.sensed_posture(theta, rig.sensor_error) if config.unmodelled else theta


def configured(controller, config: SimConfig):
    """The controller's static period and smoothing follow the simulation's config."""
    return dataclasses.replace(controller, period=config.control_period, smooth=config.smooth)


def n_periods(duration: float, config: SimConfig) -> int:
    """Control periods in ``duration`` s (rounded); at least one: a shorter duration is refused."""
    from .errors import UsageError

    if not duration > 0:
        raise UsageError(f"duration = {duration} s must be positive")
    steps = int(round(duration / config.control_period))
    if steps < 1:
        raise UsageError(f"--duration {duration:g}: shorter than one control period ({config.control_period:g} s)")
    return steps


def rest_state(rig: Rig, theta, config: SimConfig | None = None, p_mean=plant.REST_PRESSURE) -> PlantState:
    """Rest at posture θ (2,): the pressures of mean ``p_mean`` that hold it there
    (:func:`pamjax.plant.rest_pressures`, with the truth plant's own static force on the
    unmodelled plant), as an operator brings a rig to its start posture before a run."""
    theta = jnp.asarray(theta)
    p0 = plant.rest_pressures(rig, theta, p_mean, _truth(config))
    return _at_rest(PlantState(theta, jnp.zeros_like(theta), p0), config)


def _start(controller, config: SimConfig, gains, rig: Rig, model: Rig, reference, key, p_init) -> _Carry:
    """The loop's state before period 0: at rest (at the reference's start posture, or where the
    given pressures hold it), the first samples, the controller's init."""
    dtype = jnp.result_type(float) if p_init is None else jnp.asarray(p_init).dtype
    theta_ref0 = reference.posture(jnp.zeros((), dtype))
    x0 = rest_state(rig, theta_ref0, config) if p_init is None else initial_state(rig, p_init, theta_ref0, config)
    key_init, _ = jax.random.split(key)
    k_a, k_p = jax.random.split(key_init)
    t0 = jnp.zeros((), dtype)
    theta0 = sensor_model.measure_angles(_sensed(x0.theta, rig, config), t0, k_a, rig.sensors, config.smooth)
    meas0 = Measurement(t0, theta0, sensor_model.measure_pressures(x0.p, k_p, rig.sensors, config.smooth))
    carry = _Carry(
        x=x0,
        ctrl=controller.init(gains, model, meas0),
        buffer=jnp.tile(theta0, (config.measurement_delay + 1, 1)),
        diverged=jnp.zeros((), bool),
        diverged_time=jnp.full((), jnp.inf, dtype),
        cause=jnp.zeros((), jnp.int32),
    )
    return carry


def _advance(controller, config: SimConfig, carry: _Carry, ks, gains, rig: Rig, model: Rig, reference, key):
    """Periods ``ks`` (consecutive indices) from ``carry``: the new carry and their trace rows.

    Running all periods at once or in consecutive pieces gives the same numbers: each period's
    noise comes from ``fold_in(key, k)`` and its time from k."""
    period = config.control_period
    dtype = carry.diverged_time.dtype
    _, key_run = jax.random.split(key)

    def one_period(c: _Carry, k):
        if config.gradient_window:
            cut = (k % config.gradient_window == 0) & (k > 0)
            if config.window_cut == "plant":
                cut_c = dataclasses.replace(c, x=jax.lax.stop_gradient(c.x), buffer=jax.lax.stop_gradient(c.buffer))
            else:
                cut_c = jax.lax.stop_gradient(c)
            c = _where(cut, cut_c, c)
        t = k.astype(dtype) * period
        ka, kp = jax.random.split(jax.random.fold_in(key_run, k))
        sample = sensor_model.measure_angles(_sensed(c.x.theta, rig, config), t, ka, rig.sensors, config.smooth)
        buffer = jnp.concatenate([c.buffer[1:], sample[None]], axis=0)
        meas = Measurement(t, buffer[0], sensor_model.measure_pressures(c.x.p, kp, rig.sensors, config.smooth))
        # a checkpoint for the same reason as the plant's derivative (plant._derivative_checkpointed):
        # reverse mode stores the step's inputs, not its hundreds of intermediates
        u, ctrl, diag = jax.checkpoint(controller.step)(gains, model, c.ctrl, meas, reference)
        u = jnp.where(c.diverged, 0.0, u)
        x_new = plant.step_period(rig, c.x, u, config, t=t)
        cause = divergence_cause(x_new, rig)
        newly = (cause != DIVERGED_NONE) & ~c.diverged
        diverged = c.diverged | newly
        out = dict(
            t=t,
            theta=c.x.theta,
            theta_ref=reference.posture(t),
            theta_meas=meas.theta,
            theta_dot=c.x.theta_dot,
            l=kinematics.lengths(c.x.theta, rig.geometry, rig.muscle),
            l_ref=kinematics.lengths(reference.posture(t), rig.geometry, rig.muscle),
            p=c.x.p,
            u=u,
            diagnostics=diag,
        )
        new = _Carry(
            x=_where(diverged, c.x, x_new),
            ctrl=_where(diverged, c.ctrl, ctrl),
            buffer=buffer,
            diverged=diverged,
            diverged_time=jnp.where(newly, t + period, c.diverged_time),
            cause=jnp.where(newly, cause, c.cause),
        )
        return new, out

    steps = ks.shape[0]
    if config.remat_for(steps) == "none":
        carry, out = jax.lax.scan(one_period, carry, ks)
        return carry, out

    @jax.checkpoint
    def chunk(c, ks):
        return jax.lax.scan(one_period, c, ks)

    n_chunks, rest = divmod(steps, config.chunk)
    pieces = []
    if n_chunks:
        carry, out = jax.lax.scan(chunk, carry, ks[: n_chunks * config.chunk].reshape(n_chunks, config.chunk))
        pieces.append(jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), out))
    if rest:
        carry, out = chunk(carry, ks[n_chunks * config.chunk :])
        pieces.append(out)
    return carry, _concat(pieces)


def _concat(pieces):
    """Trace rows of consecutive pieces joined along time."""
    return jax.tree.map(lambda *a: jnp.concatenate(a, axis=0), *pieces) if len(pieces) > 1 else pieces[0]


def _prepare(controller, rig: Rig, config: SimConfig, p_init=None):
    """What every rollout of ``rig`` starts from: the config with the unmodelled switch set for it,
    the controller configured by it, the initial gauge pressures (None: rest at the reference's
    start posture with a mean pressure of 300 kPa, :func:`rest_state`)."""
    config = unmodelled.config_for(rig, config)
    p_init = None if p_init is None else jnp.asarray(p_init, jnp.result_type(float))
    return configured(controller, config), config, p_init


def _trace(carry: _Carry, rows) -> Trace:
    return Trace(**rows, diverged=carry.diverged, diverged_time=carry.diverged_time, diverged_cause=carry.cause)


@functools.partial(compiler.jit, static_argnames=("controller", "config", "steps"))
def _rollout(controller, config: SimConfig, steps: int, gains, rig: Rig, model: Rig, reference, key, p_init):
    carry = _start(controller, config, gains, rig, model, reference, key, p_init)
    window = config.gradient_window
    if config.parallel_windows and 0 < window < steps:
        carry, rows = _advance_windows(controller, config, carry, steps, gains, rig, model, reference, key)
    else:
        carry, rows = _advance(controller, config, carry, jnp.arange(steps), gains, rig, model, reference, key)
    return _trace(carry, rows)


def _advance_windows(controller, config: SimConfig, carry: _Carry, steps: int, gains, rig: Rig, model: Rig, reference, key):
    """Periods 0 … ``steps`` − 1 from ``carry`` with the truncated-gradient windows side by side
    (``config.parallel_windows``): the new carry and the trace rows, the numbers of
    :func:`_advance` over all periods, and its derivatives.

    A first pass, on inputs behind ``stop_gradient`` (so neither mode carries a derivative
    through it), runs the windows one after another and keeps the carry at each window start.
    Then every full window runs from its start at once, under ``vmap``: window 0 from ``carry``
    itself (its derivative reaches the controller's init, as in one pass), the others from
    the first pass's carries, where one pass would cut the derivative anyway. The last,
    shorter window, if any, runs after them from the carry the full windows end in."""
    window = config.gradient_window
    full = steps // window
    ks = jnp.arange(full * window).reshape(full, window)
    frozen = jax.lax.stop_gradient((carry, gains, rig, model))

    def plain(c, ks_w):
        c, _ = _advance(controller, config, c, ks_w, *frozen[1:], reference, key)
        return c, c

    _, ends = jax.lax.scan(plain, frozen[0], ks[:-1])
    starts = jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), carry, ends)
    run = lambda c, ks_w: _advance(controller, config, c, ks_w, gains, rig, model, reference, key)  # noqa: E731
    finals, rows = jax.vmap(run)(starts, ks)
    carry = jax.tree.map(lambda a: a[-1], finals)
    rows = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), rows)
    if steps > full * window:
        carry, tail = _advance(controller, config, carry, jnp.arange(full * window, steps), gains, rig, model, reference, key)
        rows = _concat([rows, tail])
    return carry, rows


def simulate(
    controller,
    gains,
    rig: Rig,
    reference,
    *,
    duration: float,
    model: Rig | str | None = None,
    config: SimConfig = SimConfig(),
    key: jax.Array,
    p_init=None,
) -> Trace:
    """Run the closed loop for ``duration`` seconds and return its :class:`Trace`.

    controller: a controller object (``init``/``step``), e.g. ``pamjax.POARC()``.
    gains: its gains pytree. rig: the true plant. model: the controller's copy (default: ``rig``,
    i.e. a matched model; ``"nominal"``, ``"matched"`` or a rig: :func:`controller_model`; the
    ``pamjax`` commands default to ``"nominal"``). reference: a posture reference. key: PRNG key for
    the sensor noise (required: the same key gives the same numbers).
    p_init: initial gauge pressures (3,) Pa; the platform starts at rest at the static equilibrium
    for them. Default: at rest at the reference's start posture, held there by pressures of mean
    300 kPa (:func:`rest_state`; on the symmetric nominal rig 300 kPa each). Jitted; batch with ``jax.vmap`` over rig, model or gains.
    A rig with an unmodelled effect on (:func:`pamjax.realistic_rig`) switches
    ``config.unmodelled`` on; under ``jax.vmap`` the rig is traced, so pass it set.
    """
    ctrl, config, p_init = _prepare(controller, rig, config, p_init)
    model = rig if model is None else controller_model(model, rig)
    return _rollout(ctrl, config, n_periods(duration, config), gains, rig, model, reference, key, p_init)


MODEL_CHOICES = ("nominal", "matched")


def controller_model(model, rig: Rig) -> Rig:
    """The rig the controller's equations use when the plant is ``rig``.

    ``model``: ``"nominal"`` → :func:`pamjax.nominal_rig`; ``"matched"`` → ``rig`` itself; a
    :class:`Rig` → that rig (a fitted rig, say). Only the parameters the controller's equations
    contain matter (geometry, body, muscle curves, valves, gas); the unmodelled effects of a
    model rig are never seen by the controller.
    """
    if isinstance(model, Rig):
        return model
    if model == "matched":
        return rig
    if model == "nominal":
        from .params import nominal_rig

        return nominal_rig()
    raise ValueError(f"controller model {model!r}: allowed: a Rig, {', '.join(map(repr, MODEL_CHOICES))}")


def model_name(model, mismatch: bool = True) -> str:
    """How a report names the controller's model: ``"nominal"``, ``"matched"``, ``"base"`` (the
    study's base rig, the uncertainty sets' ``mismatch = true`` without ``model``) or ``"rig"``
    (a rig given as an object; the command line records its file instead)."""
    if model is None:
        return "base" if mismatch else "matched"
    return model if isinstance(model, str) else "rig"


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One closed-loop experiment short of its plant: what every batched study varies rigs under.

    controller, gains (its gains pytree), reference, duration (s), config; ``base``: the rig the
    study is built around (default the nominal one); ``model``: the controller's model
    (:data:`MODEL_CHOICES`): ``"nominal"`` (:func:`pamjax.nominal_rig`), ``"matched"`` (each plant
    is its own model: the controller knows every parameter its equations use, never the
    unmodelled effects), or a :class:`Rig` (e.g. a fitted one). Without ``model``, ``mismatch``
    decides as the uncertainty sets' ``mismatch`` key does: True keeps ``base`` as the model while
    the plant varies, False is ``"matched"``. :meth:`rollout` is the one place where a sweep, the
    sensitivities, the tuner and its validation turn a rig into a :class:`Trace`.
    """

    controller: Any
    gains: Any
    reference: Any
    duration: float
    config: SimConfig = SimConfig()
    base: Rig | None = None
    mismatch: bool = True
    model: Rig | str | None = None
    p_init: Any = None

    def model_for(self, rig: Rig) -> Rig:
        """The controller's model when the plant is ``rig``."""
        if self.model is None:
            default = self.base if self.base is not None else "nominal"
            return controller_model(default if self.mismatch else "matched", rig)
        return controller_model(self.model, rig)

    def _parts(self, rig: Rig, gains):
        ctrl, config, p_init = _prepare(self.controller, rig, self.config, self.p_init)
        return ctrl, config, self.gains if gains is None else gains, self.model_for(rig), p_init

    def start(self, rig: Rig, key, gains=None):
        """The closed loop's state before period 0 (for a rollout run in pieces: :meth:`advance`)."""
        ctrl, config, gains, model, p_init = self._parts(rig, gains)
        return _start(ctrl, config, gains, rig, model, self.reference, key, p_init)

    def advance(self, carry, ks, rig: Rig, key, gains=None):
        """Periods ``ks`` (consecutive indices) from ``carry``: (new carry, trace rows). Pieces run
        one after another give the numbers of one :meth:`rollout` (tested); :meth:`finish` joins them."""
        ctrl, config, gains, model, _ = self._parts(rig, gains)
        return _advance(ctrl, config, carry, ks, gains, rig, model, self.reference, key)

    @staticmethod
    def finish(carry, pieces) -> Trace:
        """The :class:`Trace` of the pieces' rows (in order) and the final carry."""
        return _trace(carry, _concat(pieces))

    def at_once(self, rollouts: int, rig: Rig | None = None) -> Scenario:
        """The scenario with ``config.remat`` resolved (:meth:`SimConfig.remat_for`) for
        ``rollouts`` rollouts of its duration differentiated together (of ``rig``, batched or not,
        whose unmodelled effects enlarge the tape); itself where ``remat`` is not ``"auto"``."""
        if self.config.remat != "auto":
            return self
        config = self.config if rig is None else unmodelled.config_for(rig, self.config)
        remat = config.remat_for(n_periods(self.duration, config), rollouts)
        return dataclasses.replace(self, config=dataclasses.replace(self.config, remat=remat))

    def rollout(self, rig: Rig, key, gains=None) -> Trace:
        """The closed loop on plant ``rig`` with sensor-noise ``key`` (and ``gains`` instead of the scenario's)."""
        return simulate(
            self.controller,
            self.gains if gains is None else gains,
            rig,
            self.reference,
            duration=self.duration,
            model=self.model_for(rig),
            config=self.config,
            key=key,
            p_init=self.p_init,
        )


def batched_rollout(scenario: Scenario, measure=None, *, per_rig_gains: bool = False, compile: bool = True):
    """The scenario's closed loop over a batch of rigs: ``f(rigs, keys, gains=None)``.

    rigs: a :class:`Rig` whose leaves carry a leading batch axis B (:func:`pamjax.uncertainty.sample`);
    keys: (B,) PRNG keys, one sensor-noise stream per rollout; gains: the controller's gains
    pytree shared by the batch (default the scenario's), or with ``per_rig_gains`` one per rig
    (leading axis B). Returns ``measure(trace, rig)`` for each rollout, stacked along B (default
    ``measure``: the :class:`Trace` itself), so a reduction to a few numbers per rig keeps the
    (B, T) trace out of memory. With ``compile`` (default) the function is ``jax.jit``-ed: call
    ``.lower(rigs, keys, gains).compile()`` to compile ahead, or call it; without, it is the
    plain ``vmap`` to compose under ``jax.grad`` or another ``jit``.

    The Monte Carlo sweep, the gain tuner's objective and validation and ``pamjax bench`` all run
    their rollouts through this function. Rigs with an unmodelled effect on carry it in their
    static structure (``Rig.unmodelled``), so the batch integrates the realistic plant. A
    ``config.remat`` of ``"auto"`` is resolved for the batch (:meth:`Scenario.at_once`); a caller
    that maps this function over more rollouts resolves it for all of them first.
    """
    measure = (lambda trace, rig: trace) if measure is None else measure

    def run(rigs, keys, gains=None):
        if gains is None:
            gains = scenario.gains
        # the batch is differentiated at once: its size decides what reverse mode stores
        at_once = scenario.at_once(keys.shape[0], rigs)

        def one(rig, key, gains):
            return measure(at_once.rollout(rig, key, gains), rig)

        return jax.vmap(one, in_axes=(0, 0, 0 if per_rig_gains else None))(rigs, keys, gains)

    return compiler.jit(run) if compile else run
