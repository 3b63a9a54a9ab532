"""The mixed first- and zeroth-order estimate (pamjax.tuning.estimator) against closed forms of
Gaussian-smoothed costs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.stats import norm

from pamjax.tuning import estimator as EST


def _pairs(f, grad, x, sigma, key, n):
    """Costs and exact gradients of the antithetic pairs x ± σεᵢ of a cost f with gradient ``grad``."""
    eps = jax.random.normal(key, (n, x.size), x.dtype)
    plus, minus = x[None] + sigma * eps, x[None] - sigma * eps
    return jax.vmap(f)(plus), jax.vmap(f)(minus), jax.vmap(grad)(plus), jax.vmap(grad)(minus), eps


def test_a_quadratic_gives_the_exact_gradient_and_full_weight_to_the_first_order(key):
    """f(y) = ½ yᵀAy + bᵀy: each pair's first-order term is Ax + b exactly (the ±σε parts cancel),
    so its variance is zero, α = 1 and the estimate is the smoothed cost's gradient, Ax + b; the
    zeroth-order mean scatters around it by its own standard error."""
    a = jnp.array([[2.0, 0.5, 0.0], [0.5, 1.0, 0.2], [0.0, 0.2, 3.0]])
    b = jnp.array([0.3, -1.0, 0.5])
    f = lambda y: 0.5 * y @ a @ y + b @ y  # noqa: E731
    x = jnp.array([0.1, -0.2, 0.4])
    e = EST.mixed(*_pairs(f, jax.grad(f), x, 0.3, key, 64), 0.3)
    np.testing.assert_allclose(np.asarray(e.grad), np.asarray(a @ x + b), rtol=1e-12)
    assert float(e.alpha) == 1.0 and float(e.var_first) < 1e-25 and not bool(e.biased)
    assert float(jnp.linalg.norm(e.zeroth - (a @ x + b))) < 4 * float(jnp.sqrt(e.var_zeroth))


def test_a_smooth_cost_weights_the_lower_variance_estimate(key):
    """f(y) = Σ sin(yⱼ): the smoothed gradient is cos(x)·e^(−σ²/2) (closed form). Both means land
    within four standard errors of it; the first order, whose variance is far smaller here, gets
    α > 0.9, and the blend is at least as close as the zeroth order alone."""
    f = lambda y: jnp.sum(jnp.sin(y))  # noqa: E731
    x, sigma = jnp.array([0.3, 1.2, -0.7, 2.0]), 0.4
    want = jnp.cos(x) * jnp.exp(-(sigma**2) / 2)
    e = EST.mixed(*_pairs(f, jax.grad(f), x, sigma, key, 400), sigma)
    assert float(jnp.linalg.norm(e.first - want)) < 4 * float(jnp.sqrt(e.var_first))
    assert float(jnp.linalg.norm(e.zeroth - want)) < 4 * float(jnp.sqrt(e.var_zeroth))
    assert float(e.alpha) == pytest.approx(float(e.var_zeroth / (e.var_zeroth + e.var_first)))
    assert float(e.alpha) > 0.9 and not bool(e.biased)
    assert float(jnp.linalg.norm(e.grad - want)) <= float(jnp.linalg.norm(e.zeroth - want))


def test_a_jump_the_exact_gradients_cannot_see_moves_the_weight_to_the_zeroth_order(key):
    """f(y) = 1[y₀ > c], a step (a cost that jumps where a loop loses stability): its exact
    gradient is zero wherever it exists, so the first-order mean is 0 with zero variance and would
    get α = 1; the smoothed gradient is φ((x₀ − c)/σ)/σ along y₀ (closed form). The bias test sees
    the two means disagree by many standard errors and shrinks α, and the estimate lands within
    four standard errors of the truth."""
    c, sigma = 0.05, 0.1
    f = lambda y: jnp.where(y[0] > c, 1.0, 0.0)  # noqa: E731
    x = jnp.array([0.0, 0.0])
    want = jnp.array([norm.pdf((x[0] - c) / sigma) / sigma, 0.0])
    e = EST.mixed(*_pairs(f, jax.grad(f), x, sigma, key, 4000), sigma)
    assert float(jnp.max(jnp.abs(e.first))) == 0.0 and float(e.var_first) == 0.0
    assert bool(e.biased) and float(e.alpha) < 0.1
    assert float(jnp.linalg.norm(e.grad - want)) < 4 * float(jnp.sqrt(e.var_zeroth)) + float(e.alpha) * float(
        jnp.linalg.norm(want)
    )
    # the blend's bias, α‖ḡ¹ − ḡ⁰‖, is held to z standard errors of the two means' difference
    bias = float(e.alpha * jnp.linalg.norm(e.first - e.zeroth))
    assert bias == pytest.approx(EST.BIAS_Z * float(jnp.sqrt(e.var_first + e.var_zeroth)), rel=1e-9)


def test_one_pair_is_refused():
    z = jnp.zeros((1, 2))
    with pytest.raises(ValueError, match="at least 2 antithetic pairs"):
        EST.mixed(jnp.zeros(1), jnp.zeros(1), z, z, z, 0.1)
