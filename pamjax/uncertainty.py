"""Uncertainty sets over rig parameters and their samplers.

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
a physical bound). The Monte Carlo sweep over a set is :mod:`pamjax.sweep`, its statistics
:mod:`pamjax.statistics`, the sensitivity and worst-case search :mod:`pamjax.worst_case`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import compiler, unmodelled
from .distributions import RELATIVE, ParamSpec, draw, parse_entry, support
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
    rigs = _broadcast(base, n, dtype)
    for spec, col in zip(uset.params, cols):
        rigs = set_path(rigs, spec.path, col)
    rigs = mark_effects(rigs, on=config_for_set(SimConfig(), uset, base).unmodelled)
    return rigs, np.column_stack([np.asarray(c) for c in cols])


@functools.partial(compiler.jit, static_argnums=(1, 2))
def _broadcast(base: Rig, n: int, dtype) -> Rig:
    """Every leaf of ``base`` as an (n,) array of ``dtype``, in one call (op by op, one per leaf,
    it took a fifth of a minibatch's draws)."""
    return jax.tree.map(lambda leaf: jnp.broadcast_to(jnp.asarray(leaf, dtype), (n,)), base)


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
