"""pamjax.compiler: the XLA options pamjax's programs are compiled with, and where they apply."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

import pamjax as pj
from pamjax import compiler, plant
from pamjax.simulate import initial_state

SAME_NUMBERS_RTOL = 1e-12  # another code generator may round differently, never compute differently


def test_the_options_are_used_exactly_where_this_jax_accepts_them():
    """options() is the candidate where XLA compiles with it, and empty where XLA refuses it."""
    try:
        jax.jit(lambda x: x * 2, compiler_options=compiler.CANDIDATE).lower(1.0).compile()
        accepted = True
    except Exception:
        accepted = False
    assert compiler.options() == (compiler.CANDIDATE if accepted else {})


def test_the_options_change_the_code_generator_not_the_numbers(rig):
    """Ten control periods of the plant under a held command, compiled with XLA's defaults and with
    pamjax's options: the same state to rounding."""
    x0 = initial_state(rig, jnp.full(3, 3e5))
    u = jnp.array([0.6, -0.4, 0.25])

    def run(x):
        return jax.lax.fori_loop(0, 10, lambda i, y: plant.step_period(rig, y, u, pj.SimConfig()), x)

    lowered = jax.jit(run).lower(x0)
    # the fusion emitters asked for by name: the tests' XLA_FLAGS turn them off (conftest.py)
    plain = lowered.compile(compiler_options={k: not v for k, v in compiler.CANDIDATE.items()} if compiler.options() else None)(
        x0
    )
    tuned = lowered.compile(compiler_options=compiler.options() or None)(x0)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(tuned)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=SAME_NUMBERS_RTOL, atol=0)
    assert float(jnp.max(jnp.abs(plain.theta - x0.theta))) > 1e-4  # the plant moved: a real comparison


def test_a_pamjax_jit_runs_alone_and_inside_every_transformation():
    """Its own program at top level (options on, one compile reused); inside a caller's jit, grad,
    vmap and grad of a jit it is traced into the caller's program (JAX refuses options on a
    nested jit), with the same numbers as plain jax.jit."""
    f = compiler.jit(lambda x, n: jnp.sin(x) * n, static_argnames="n")
    g = jax.jit(lambda x, n: jnp.sin(x) * n, static_argnames="n")
    x = jnp.linspace(0.1, 1.0, 4)
    np.testing.assert_array_equal(f(x, n=3), g(x, n=3))
    size = f._cache_size()
    f(x + 1, n=3)
    assert f._cache_size() == size  # new values, same program
    # the top-level program carries the options (JAX keeps them with the lowering)
    assert dict(f.lower(x, n=3)._lowering._compiler_options_kvs) == compiler.options()
    cases = (
        (lambda h: jax.jit(lambda v: h(v, n=2) + 1)(x)),
        (lambda h: jax.grad(lambda v: jnp.sum(h(v, n=2) ** 2))(x)),
        (lambda h: jax.vmap(lambda v: h(v, n=2))(x[:, None])),
        (lambda h: jax.jit(jax.grad(lambda v: jnp.sum(h(v, n=2) ** 2)))(x)),
    )
    for case in cases:
        np.testing.assert_allclose(case(f), case(g), rtol=1e-15)


def test_the_environment_switches_the_options_off():
    code = "from pamjax import compiler; print(compiler.options())"
    env = dict(os.environ, **{compiler.ENV: "1"})
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "{}"
