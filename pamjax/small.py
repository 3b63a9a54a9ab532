"""Products and inverses of the tiny (2×2, 3×2, 3×3) matrices of the model, written elementwise.

Why not ``@``: XLA on CPU lowers every ``dot`` to a separate kernel (and ``linalg.inv``/``solve``
to LAPACK custom calls), none of which fuse with the surrounding elementwise code. Under ``vmap``
over thousands of rigs that turns the plant derivative into dozens of small kernels that each
read and write the whole batch. Broadcast-multiply-and-sum is the same arithmetic but fuses into
one loop over the batch; on the 2-core benchmark machine this and the closed-form solves cut
the batched plant period from 52.6 to 36.3 µs per rig (BENCHMARKS.md, "What was fixed").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def matvec(a: jax.Array, x: jax.Array) -> jax.Array:
    """a @ x for a (m, n) and x (n,)."""
    return jnp.sum(a * x[None, :], axis=-1)


def vecmat(x: jax.Array, a: jax.Array) -> jax.Array:
    """x @ a = aᵀ x for x (m,) and a (m, n)."""
    return jnp.sum(x[:, None] * a, axis=0)


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """a @ b for a (m, k) and b (k, n)."""
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def inverse2(a: jax.Array) -> jax.Array:
    """Inverse of a 2×2 matrix in closed form (callers pass well-conditioned matrices such as M(θ))."""
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    return jnp.stack([jnp.stack([a[1, 1], -a[0, 1]]), jnp.stack([-a[1, 0], a[0, 0]])]) / det


def solve2(a: jax.Array, b: jax.Array) -> jax.Array:
    """x with a x = b for a (2, 2), b (2,), by Cramer's rule."""
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    return jnp.stack([a[1, 1] * b[0] - a[0, 1] * b[1], a[0, 0] * b[1] - a[1, 0] * b[0]]) / det
