"""The distributions of an uncertainty set's entries: their arguments, checks, draws and supports.

``nominal`` is the base rig's value of the entry's parameter: relative distributions scale it
(:data:`RELATIVE`), and ``normal``/``lognormal`` centre on it unless given a mean/median.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from . import compiler
from .params import ParameterError

DISTRIBUTIONS = {
    "uniform": ("lo", "hi"),
    "uniform_rel": ("rel",),
    "normal": ("sigma",),
    "normal_rel": ("sigma_rel",),
    "lognormal": ("sigma",),
    "choice": ("values",),
}
OPTIONAL = {"normal": ("mean",), "lognormal": ("median",)}
RELATIVE = ("uniform_rel", "normal_rel", "lognormal")  # ranges that scale the base rig's value


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One uncertain parameter: ``path``, distribution ``dist`` and its arguments, and why."""

    path: str
    dist: str
    args: tuple[tuple[str, Any], ...]
    why: str = ""

    def arg(self, name, default=None):
        return dict(self.args).get(name, default)


def _num(where, name, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ParameterError(f"{where}: {name} = {value!r} must be a finite number")
    return float(value)


def parse_entry(e: Mapping[str, Any], path: str, where: str) -> ParamSpec:
    """The :class:`ParamSpec` of one ``[[param]]`` table whose ``path`` is already checked; errors
    name ``where`` (the file and the path), the key and the allowed values."""
    dist = e.get("dist")
    if dist not in DISTRIBUTIONS:
        raise ParameterError(f"{where}: dist = {dist!r}; allowed: {', '.join(DISTRIBUTIONS)}")
    allowed = set(DISTRIBUTIONS[dist]) | set(OPTIONAL.get(dist, ())) | {"path", "dist", "why"}
    extra = set(e) - allowed
    if extra:
        raise ParameterError(f"{where}: unknown key(s) {', '.join(sorted(extra))} for dist {dist!r}")
    missing = [k for k in DISTRIBUTIONS[dist] if k not in e]
    if missing:
        raise ParameterError(f"{where}: dist {dist!r} needs {', '.join(missing)}")
    args = {}
    if dist == "choice":
        values = e["values"]
        if not isinstance(values, list) or not values:
            raise ParameterError(f"{where}: values must be a non-empty list")
        args["values"] = tuple(_num(where, "values[]", v) for v in values)
    else:
        for k in DISTRIBUTIONS[dist] + OPTIONAL.get(dist, ()):
            if k in e:
                args[k] = _num(where, k, e[k])
    if dist == "uniform" and not args["lo"] < args["hi"]:
        raise ParameterError(f"{where}: inverted bounds lo = {args['lo']} ≥ hi = {args['hi']}")
    if dist == "uniform_rel" and not 0 < args["rel"] < 1:
        raise ParameterError(f"{where}: rel = {args['rel']} must lie in (0, 1)")
    for k in ("sigma", "sigma_rel"):
        if k in args and not args[k] > 0:
            raise ParameterError(f"{where}: {k} = {args[k]} must be positive")
    if dist == "lognormal" and args.get("median", 1.0) <= 0:
        raise ParameterError(f"{where}: median must be positive")
    return ParamSpec(path, dist, tuple(sorted(args.items())), str(e.get("why", "")))


def draw(spec: ParamSpec, nominal: float, key, n: int, dtype) -> jax.Array:
    """``n`` draws (n,) of one entry; draw i uses ``fold_in(key, i)`` alone."""
    keys, u, z = standard_draws(key, n, dtype)
    d = spec.dist
    if d == "uniform":
        lo, hi = spec.arg("lo"), spec.arg("hi")
        return lo + (hi - lo) * u
    if d == "uniform_rel":
        return nominal * (1 + spec.arg("rel") * (2 * u - 1))
    if d == "normal":
        return spec.arg("mean", nominal) + spec.arg("sigma") * z
    if d == "normal_rel":
        return nominal * (1 + spec.arg("sigma_rel") * z)
    if d == "lognormal":
        return spec.arg("median", nominal) * jnp.exp(spec.arg("sigma") * z)
    values = jnp.asarray(spec.arg("values"), dtype)
    return values[jax.vmap(lambda k: jax.random.randint(k, (), 0, values.shape[0]))(keys)]


@functools.partial(compiler.jit, static_argnums=(1, 2))
def standard_draws(key, n: int, dtype) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The keys ``fold_in(key, i)`` (n,) of an entry's draws and each key's standard uniform and
    normal draw (n,), in one compiled call (one program per n and dtype). Why compiled: an
    uncertainty set's draws are made for every minibatch the tuner takes, and run op by op (a
    ``vmap`` per draw) the default set's 47 entries took 0.14 s for 8 rigs."""
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    u, z = jax.vmap(lambda k: (jax.random.uniform(k, (), dtype), jax.random.normal(k, (), dtype)))(keys)
    return keys, u, z


def support(spec: ParamSpec, nominal: float) -> tuple[float, float]:
    """(lo, hi) of an entry's support, ±3σ for the unbounded distributions (not yet clipped to the
    parameter's allowed range)."""
    nom = nominal
    if spec.dist == "uniform":
        a, b = spec.arg("lo"), spec.arg("hi")
    elif spec.dist == "uniform_rel":
        a, b = nom * (1 - spec.arg("rel")), nom * (1 + spec.arg("rel"))
    elif spec.dist == "normal":
        m = spec.arg("mean", nom)
        a, b = m - 3 * spec.arg("sigma"), m + 3 * spec.arg("sigma")
    elif spec.dist == "normal_rel":
        a, b = nom * (1 - 3 * spec.arg("sigma_rel")), nom * (1 + 3 * spec.arg("sigma_rel"))
    elif spec.dist == "lognormal":
        m = spec.arg("median", nom)
        a, b = m * math.exp(-3 * spec.arg("sigma")), m * math.exp(3 * spec.arg("sigma"))
    else:
        a, b = min(spec.arg("values")), max(spec.arg("values"))
    a, b = sorted((a, b))
    return a, b
