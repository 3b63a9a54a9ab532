"""The XLA options pamjax's own programs are compiled with, and :func:`jit`, which applies them.

XLA's CPU backend writes each fused loop with its MLIR "fusion emitters" by default. pamjax's
programs are hundreds of small elementwise fusions over (batch, 3) arrays inside nested loops
(a rollout's forward program holds ~360 of them), and for those the older elemental emitters
(``xla_cpu_use_fusion_emitters=False``) compile in about two thirds of the time, with the same
numbers to rounding (BENCHMARKS.md, "XLA's fusion emitters"; jax 0.10.2, 2-core CPU, compile
with the default emitters → without them, ``experiments/xla_emitters.py``):

- the closed-loop rollout (POARC + plant, 1 s) at batch 1 / 64 / 1024: 5.5 / 9.2 / 9.0 s →
  3.9 / 6.1 / 6.2 s, the same run time within the machine's noise;
- a forward-mode gradient (4 rigs × 0.5 s, seven gains): 16.1 → 11.8 s, the same run time;
- the reverse-mode gradient of the same: 29.2 → 23.9 s, but it ran 5–40 % slower.

Compilation is most of a short run (a sweep, a fit, a test, ``pamjax reproduce``), so every
program pamjax jits gets the option, except those holding a reverse-mode derivative
(``jit(..., reverse=True)``): the tuner runs its gradient hundreds of times, where the run time
counts. The option only steers the CPU code generator; XLA takes any of its options on any backend
(a GPU option compiles on the CPU here; no GPU was at hand to check the converse), and the probe
below would catch a backend that refused it.
A jax whose XLA does not know it (older than the option, or newer, once the older emitters are
retired) is detected on first use by compiling a one-line probe, and the programs then get XLA's
defaults; so does every program where ``PAMJAX_XLA_DEFAULTS=1`` (for comparisons).

Programs a caller jits around pamjax's functions are compiled with the caller's options (an inner
``jit`` is inlined into the outer program): use :func:`jit` there for the same compile times.
"""

from __future__ import annotations

import functools
import os

import jax

CANDIDATE = {"xla_cpu_use_fusion_emitters": False}
ENV = "PAMJAX_XLA_DEFAULTS"  # set to 1 (or true, yes, on): compile with XLA's defaults


@functools.cache
def options() -> dict:
    """The compile options pamjax's programs get: :data:`CANDIDATE` where this jax accepts it and
    ``$PAMJAX_XLA_DEFAULTS`` is not set, else none. Decided once per process, on first use
    (the probe compiles on the default backend, so it runs after the caller chose one)."""
    if os.environ.get(ENV, "").strip().lower() in ("1", "true", "yes", "on"):
        return {}
    try:
        jax.jit(lambda x: x + 1, compiler_options=CANDIDATE).lower(0).compile()
    except Exception:  # XLA names an unknown option in a runtime error; any failure means "not here"
        return {}
    return dict(CANDIDATE)


def _staging() -> bool:
    """Whether this call is traced by a transformation (another jit, ``grad``, ``vmap``), which then
    stages it into a program whose options hold: JAX refuses options on a nested jit. Read from
    JAX's trace state; where that moves in a later JAX, the answer is "no" and
    :meth:`_Jitted.__call__` learns it from JAX's error instead."""
    try:
        from jax._src import core

        return not isinstance(core.trace_ctx.trace, core.EvalTrace)
    except (ImportError, AttributeError):
        return False


class _Jitted:
    """``jax.jit(fun, **kwargs)`` with :func:`options` where it is compiled as a program of its
    own, and without them where it is traced into another program. Built on first use, so that
    importing pamjax neither compiles nor starts a backend. Calls and attributes (``lower``,
    ``trace``, ``_cache_size``, ...) go to the top-level version."""

    def __init__(self, fun, kwargs):
        self._fun, self._kwargs = fun, kwargs
        functools.update_wrapper(self, fun)

    @functools.cached_property
    def top(self):
        return jax.jit(self._fun, compiler_options=options() or None, **self._kwargs)

    @functools.cached_property
    def nested(self):
        return jax.jit(self._fun, **self._kwargs)

    def __call__(self, *args, **kwargs):
        if not options() or not _staging():
            try:
                return self.top(*args, **kwargs)
            except ValueError:
                if not options():
                    raise
                # staged after all (a JAX whose trace state _staging cannot read): the plain
                # version below, which raises again if the error was the caller's
        return self.nested(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("__") or name in ("_fun", "_kwargs"):
            raise AttributeError(name)
        return getattr(self.top, name)


def jit(fun=None, *, reverse: bool = False, **kwargs):
    """:func:`jax.jit` with pamjax's compile options (:func:`options`); the same arguments, and
    usable as a decorator with or without them (``@jit``, ``@jit(static_argnames=...)``).
    ``reverse``: the program holds a reverse-mode derivative, and gets XLA's defaults (with the
    options it compiled in 75–95 % of the time, but ran 5–40 % slower: a tuner runs it hundreds
    of times)."""
    make = (lambda f: jax.jit(f, **kwargs)) if reverse else (lambda f: _Jitted(f, kwargs))
    return make if fun is None else make(fun)
