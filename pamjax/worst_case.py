"""Which parameters of an uncertainty set matter, and the worst rig inside it: the tracking cost
as a differentiable function of the set's parameter values, its gradient at the nominal point,
and projected gradient ascent in the set's box."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import compiler
from . import progress as progress_mod
from .metrics import tracking_cost
from .params import Rig, get_path, nominal_rig, set_path
from .simulate import Scenario
from .uncertainty import UncertaintySet, box, config_for_set


def cost_of_values(
    controller, gains, uset: UncertaintySet, reference, duration, config, base: Rig | None = None, *, key, model=None
) -> Callable:
    """values (P,) → tracking cost of the rig with those parameter values (differentiable); ``key``:
    the rollout's sensor noise, the same for every value."""
    base = nominal_rig() if base is None else base
    config = config_for_set(config, uset, base)

    scenario = Scenario(controller, gains, reference, duration, config, base, uset.mismatch, model)

    def f(values):
        rig = base
        for j, s in enumerate(uset.params):
            rig = set_path(rig, s.path, values[j])
        return tracking_cost(scenario.rollout(rig, key))

    return f


def sensitivity(controller, gains, uset, reference, duration, config, base=None, *, key, model=None) -> dict:
    """∂cost/∂p_j at the nominal point, and the same scaled by each parameter's box half-width;
    ``key``: the rollout's sensor noise."""
    base = nominal_rig() if base is None else base
    nominal = jnp.asarray([float(get_path(base, p)) for p in uset.paths])
    f = cost_of_values(controller, gains, uset, reference, duration, config, base, key=key, model=model)
    cost, grad = compiler.jit(jax.value_and_grad(f), reverse=True)(nominal)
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
    f = cost_of_values(controller, gains, uset, reference, duration, config, base, key=jax.random.fold_in(key, 1), model=model)
    g = compiler.jit(jax.value_and_grad(lambda u: f(jnp.asarray(lo) + u * jnp.asarray(hi - lo))), reverse=True)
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
