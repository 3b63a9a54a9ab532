"""Where a closed-loop control step spends its time: plant period, controller step, sensors.

``python -m experiments.step_breakdown [BATCH]`` (default 1024) times each part alone, batched and
sharded like ``pamjax bench`` (one XLA host device per core), N periods in one jitted loop, and
prints microseconds per sample and period. The parts are timed separately, so their sum is
only close to the full step (the full step also stores the trace and checks divergence).
"""

from __future__ import annotations

import sys
import time

from pamjax.distributed import use_all_cores

use_all_cores()  # before JAX creates its backend, as the pamjax command does

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from pamjax import controllers, plant, sensors  # noqa: E402
from pamjax.bench import _setup  # noqa: E402
from pamjax.controllers.common import Measurement  # noqa: E402
from pamjax.plant import SimConfig  # noqa: E402
from pamjax.reference import paper_sine  # noqa: E402
from pamjax.simulate import configured, initial_state  # noqa: E402

N = 50


def _time(fn, *args) -> float:
    fn = jax.jit(fn)
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def main(batch: int = 1024) -> dict:
    config = SimConfig()
    rigs, model, gains, keys, p0 = _setup(batch, jnp.float64)
    ref = paper_sine()
    ctrl = configured(controllers.POARC(), config)
    x0 = jax.vmap(lambda r, p: initial_state(r, p, ref.posture(0.0)))(rigs, p0)
    meas = jax.vmap(lambda x: Measurement(jnp.zeros(()), x.theta, x.p))(x0)
    state = jax.vmap(lambda m: ctrl.init(gains, model, m))(meas)
    u = jnp.tile(jnp.array([0.6, -0.4, 0.25]), (batch, 1))

    def plant_loop(x):
        step = jax.vmap(lambda r, xx, uu: plant.step_period(r, xx, uu, config))
        return jax.lax.fori_loop(0, N, lambda i, y: step(rigs, y, u), x)

    def ctrl_loop(s):
        step = jax.vmap(lambda ss, m: ctrl.step(gains, model, ss, m, ref)[1])
        return jax.lax.fori_loop(0, N, lambda i, y: step(y, meas), s)

    def sensor_loop(th):
        def body(i, y):
            ks = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, i))[0])(keys)
            return jax.vmap(lambda t, k, r: sensors.measure_angles(t, 0.0, k, r.sensors))(y, ks, rigs)

        return jax.lax.fori_loop(0, N, body, th)

    parts = {
        "plant period (8 RK4 steps)": _time(plant_loop, x0),
        "POARC step": _time(ctrl_loop, state),
        "angle sensors (noise keys + quantization)": _time(sensor_loop, x0.theta),
    }
    out = {name: 1e6 * t / (N * batch) for name, t in parts.items()}
    for name, us in out.items():
        print(f"{name:45s} {us:7.3f} µs per sample and period")
    return out


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1024)
