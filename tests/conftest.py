"""Shared fixtures: float64 everywhere (gradient checks need it) and explicit PRNG keys."""

import jax
import matplotlib
import pytest

jax.config.update("jax_enable_x64", True)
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
