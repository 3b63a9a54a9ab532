"""The mixed first- and zeroth-order gradient estimate of a Gaussian-smoothed cost.

Notation: the smoothed cost F(x) = E_ε[f(x + σε)], ε ~ N(0, I), x ∈ ℝᴾ (log-gains), estimated
from N antithetic pairs on N sampled rigs: rollout i⁺ runs at x + σεᵢ and i⁻ at x − σεᵢ, same rig,
same sensor noise (common random numbers, so a pair's difference holds no rig-to-rig spread).
Per pair:

- first order (reparameterised, exact gradients):  g¹ᵢ = ½ [∇fᵢ(x + σεᵢ) + ∇fᵢ(x − σεᵢ)]
- zeroth order (antithetic Gaussian differences):   g⁰ᵢ = [fᵢ(x + σεᵢ) − fᵢ(x − σεᵢ)] / (2σ) · εᵢ

Both are unbiased for ∇F where f is differentiable with an integrable gradient; where f jumps (a
stability cliff inside the perturbation's reach) the exact gradients do not see the jump and g¹
is biased, g⁰ is not (Suh, Simchowitz, Zhang and Tedrake, "Do Differentiable Simulators Give Better
Policy Gradients?", ICML 2022, §4). The estimate is the α-blend ĝ = α ḡ¹ + (1 − α) ḡ⁰ of their
means with α = v⁰ / (v⁰ + v¹) (vᵏ: the trace of gᵏ's sample covariance over N, the variance of
ḡᵏ), which minimises ĝ's variance when the two are independent; and α is shrunk when the two
means disagree by more than their noise allows: with d = ‖ḡ¹ − ḡ⁰‖ and s = √(v⁰ + v¹), a
d > z·s is read as first-order bias and α is multiplied by z·s / d, so the bias α·d that ĝ can
carry stays within z·s. (Suh et al. bound the bias by a fixed tolerance γ; a bound in units of the
estimates' own noise needs no tuning per cost scale.)
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

BIAS_Z = 2.0  # z of the bias test: the means may differ by z standard errors of their difference


class MixedEstimate(NamedTuple):
    """One step's mixed estimate and what it was made of (shapes: P, the tuned numbers)."""

    grad: jnp.ndarray  # (P,) ĝ = α ḡ¹ + (1 − α) ḡ⁰
    alpha: jnp.ndarray  # () the weight of the first-order mean, in [0, 1]
    first: jnp.ndarray  # (P,) ḡ¹
    zeroth: jnp.ndarray  # (P,) ḡ⁰
    var_first: jnp.ndarray  # () v¹, the variance of ḡ¹ (trace over the P components)
    var_zeroth: jnp.ndarray  # () v⁰
    biased: jnp.ndarray  # () bool: the bias test fired (α shrunk)


def _mean_and_variance(samples):
    """Mean (P,) of N samples (N, P) and the variance of that mean, traced over P (N ≥ 2)."""
    n = samples.shape[0]
    mean = jnp.mean(samples, axis=0)
    return mean, jnp.sum((samples - mean[None]) ** 2) / (n * (n - 1))


def mixed(f_plus, f_minus, g_plus, g_minus, eps, sigma, z: float = BIAS_Z) -> MixedEstimate:
    """The mixed estimate from N antithetic pairs (module docstring).

    f_plus, f_minus: (N,) costs at x ± σεᵢ; g_plus, g_minus: (N, P) their exact gradients in x;
    eps: (N, P) the standard normal draws εᵢ; sigma: σ > 0; N ≥ 2 (variances need two pairs).
    """
    if eps.shape[0] < 2:
        raise ValueError(f"the mixed estimate needs at least 2 antithetic pairs, got {eps.shape[0]}")
    first, v1 = _mean_and_variance(0.5 * (g_plus + g_minus))
    zeroth, v0 = _mean_and_variance(((f_plus - f_minus) / (2.0 * sigma))[:, None] * eps)
    total = v0 + v1
    # both variances zero (identical pairs): the two means are then exact, trust the first order
    alpha = jnp.where(total > 0, v0 / jnp.where(total > 0, total, 1.0), 1.0)
    d = jnp.linalg.norm(first - zeroth)
    bound = z * jnp.sqrt(total)
    biased = d > bound
    alpha = jnp.where(biased, alpha * bound / jnp.where(biased, d, 1.0), alpha)
    return MixedEstimate(alpha * first + (1 - alpha) * zeroth, alpha, first, zeroth, v1, v0, biased)
