"""Shared fixtures: float64 everywhere (gradient checks need it) and explicit PRNG keys."""

import os
import subprocess
import sys
from pathlib import Path

# The tests' own programs (their jax.jit, grad and vmap around pamjax's functions, compiled as the
# caller's programs) get the code generator pamjax gives its own forward programs
# (pamjax/compiler.py), for all of them through XLA_FLAGS, set before JAX starts its backend and
# inherited by the workers and every subprocess: compiling is most of the suite's time, and this
# generator takes about two thirds of it for the same numbers. XLA aborts on a flag it does not
# know, so a child process asks this JAX first; the controller asks once, the workers inherit.
# The flag is pamjax.compiler.CANDIDATE and PAMJAX_XLA_DEFAULTS is read as compiler.options reads
# it, written out here because importing pamjax before x64 is switched on below would not do.
_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
_DEFAULTS = os.environ.get("PAMJAX_XLA_DEFAULTS", "").strip().lower() in ("1", "true", "yes", "on")
if _EMITTERS not in os.environ.get("XLA_FLAGS", "") and not _DEFAULTS:
    _flags = f"{os.environ.get('XLA_FLAGS', '')} {_EMITTERS}".strip()
    _probe = [sys.executable, "-c", "import jax; jax.numpy.zeros(1).block_until_ready()"]
    if subprocess.run(_probe, env=dict(os.environ, XLA_FLAGS=_flags), capture_output=True).returncode == 0:
        os.environ["XLA_FLAGS"] = _flags

import jax  # noqa: E402
import matplotlib  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
# an implicit broadcast between arrays of different ranks ((3,) against (3, 1), the per-muscle
# gains against the muscles' arrays) is an error, here and in every process a test starts
os.environ.setdefault("JAX_NUMPY_RANK_PROMOTION", "raise")
jax.config.update("jax_numpy_rank_promotion", os.environ["JAX_NUMPY_RANK_PROMOTION"])
# One persistent XLA compilation cache for the run: both xdist workers and every subprocess a test
# starts (they inherit the environment) share it. The suites compile the same rollouts many times
# over, and a hit replaces XLA's 10–20 s by a file read; the key is the program itself, its
# compile options and the jax version, so a hit is the same executable.
_CACHE = os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
matplotlib.use("Agg")  # the library chooses no backend; the tests write files only

import pamjax as pj  # noqa: E402


@pytest.fixture
def key():
    return jax.random.PRNGKey(1234)


@pytest.fixture(scope="session")
def rig():
    return pj.nominal_rig()


@pytest.fixture(scope="session")
def quiet_rig():
    """The nominal rig without angle noise or any quantization: finite differences of a staircase
    disagree with the straight-through gradient by design (see pamjax.sensors)."""
    return pj.with_overrides(
        pj.nominal_rig(), {"sensors.angle_noise": 0.0, "sensors.angle_quantum": 0.0, "sensors.pressure_quantum": 0.0}
    )


def terminal_sigint():
    """``preexec_fn`` of a child a test interrupts: SIGINT as a terminal's foreground job has it
    (a test runner started in the background hands its children SIGINT ignored, which pamjax,
    like Python, then keeps ignoring)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)
