"""A feedback controller with a pseudo-random binary dither on its command, for identification runs.

The dither excites the plant beyond what tracking alone does, so a log of it carries the
information a fit of the rig needs (docs/results.md, "Fitting the rig from its own log").
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class Dithered:
    """A feedback controller plus a pseudo-random binary dither on its command (identification runs).

    The dither table lives in the gains (:class:`DitheredGains`), so the wrapper stays a static,
    hashable controller like the others.
    """

    inner: object
    period: float = 5e-3
    smooth: bool = False
    name: str = "dithered"

    def _inner(self):
        return dataclasses.replace(self.inner, period=self.period, smooth=self.smooth)

    def init(self, gains, model, measurement):
        return (self._inner().init(gains.inner, model, measurement), jnp.zeros((), jnp.int32))

    def step(self, gains, model, state, measurement, reference):
        inner_state, k = state
        u, inner_state, diag = self._inner().step(gains.inner, model, inner_state, measurement, reference)
        d = gains.table[jnp.minimum(k, gains.table.shape[0] - 1)]
        return jnp.clip(u + d, -1.0, 1.0), (inner_state, k + 1), diag


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DitheredGains:
    inner: object
    table: jax.Array  # (T, 3) dither added to u at each period


def prbs(steps: int, key, amplitude: float = 0.15, hold: int = 6) -> np.ndarray:
    """Pseudo-random binary dither ±amplitude, each muscle switching at random multiples of ``hold`` periods."""
    n = -(-steps // hold)
    signs = np.where(np.asarray(jax.random.bernoulli(key, 0.5, (n, 3))), 1.0, -1.0)
    return amplitude * np.repeat(signs, hold, axis=0)[:steps]
