"""References: the sampled spline against an independent construction, derivatives by jvp."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import make_interp_spline

import pamjax as pj
from pamjax.reference import load_samples, posture_derivatives

SPLINE_TOL = 1e-12  # rad: two constructions of one natural spline, rounding only


def _file(tmp_path, n=6000, dt=5e-3):
    """A 30 s reference file at 5 ms: 6000 knots (the dense solve it replaced needed 290 MB)."""
    t = np.arange(n) * dt
    rng = np.random.default_rng(0)
    theta = np.stack([2 * np.sin(2 * np.pi * t / 15), 5 * np.sin(2 * np.pi * t / 7 + 1)], -1)
    theta += 0.01 * np.cumsum(rng.standard_normal((n, 2)), 0) * np.sqrt(dt)  # not a smooth curve
    path = tmp_path / "ref.csv"
    np.savetxt(path, np.column_stack([t, theta]), delimiter=",", header="t_s,theta_x_deg,theta_y_deg", comments="")
    return path, t, np.deg2rad(theta)


def test_spline_of_6000_samples_equals_an_independent_natural_spline(tmp_path):
    path, t, theta = _file(tmp_path)
    ref = load_samples(str(path))
    # B-spline interpolation with natural end conditions: another algorithm, same spline
    other = make_interp_spline(t, theta, k=3, bc_type="natural")
    query = np.concatenate([t[:50], np.random.default_rng(1).uniform(t[0], t[-1], 500), t[-50:]])
    got = np.asarray(jax.jit(jax.vmap(ref.posture))(jnp.asarray(query)))
    np.testing.assert_allclose(got, other(query), rtol=0, atol=SPLINE_TOL)
    np.testing.assert_allclose(np.asarray(ref.posture(t[1234])), theta[1234], rtol=0, atol=SPLINE_TOL)  # knots
    # its derivatives by jvp are the spline's own
    _, d1, d2 = jax.vmap(lambda s: posture_derivatives(ref, s))(jnp.asarray(query[60:70]))
    np.testing.assert_allclose(np.asarray(d1), other.derivative(1)(query[60:70]), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(d2), other.derivative(2)(query[60:70]), rtol=1e-7, atol=1e-7)


def test_spline_is_natural_and_clamps_outside(tmp_path):
    path, t, theta = _file(tmp_path, n=50)
    ref = load_samples(str(path))
    _, _, d2 = posture_derivatives(ref, jnp.asarray(t[0]))
    np.testing.assert_allclose(np.asarray(d2), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(ref.posture(t[-1] + 3.0)), theta[-1], atol=SPLINE_TOL)


@pytest.mark.parametrize("bad", [[0.0, 0.0, 1.0], [0.0, np.nan, 1.0]])
def test_bad_sample_times_are_refused(bad):
    with pytest.raises(ValueError, match="strictly increasing|finite"):
        pj.Samples.from_arrays(np.asarray(bad), np.zeros((3, 2)))


def test_sinusoid_and_step_derivatives_match_closed_forms():
    ref = pj.paper_sine()
    t = 3.7
    w = 2 * np.pi / 15
    th, d1, d2 = posture_derivatives(ref, t)
    amp = np.deg2rad([2.0, 5.0])
    np.testing.assert_allclose(np.asarray(d1), amp * w * np.cos(w * t), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(d2), -amp * w * w * np.sin(w * t), rtol=1e-12)
    step = pj.paper_step()
    np.testing.assert_allclose(np.asarray(step.posture(1.0)), 0.0, atol=0)
    np.testing.assert_allclose(np.asarray(step.posture(3.0)), np.deg2rad([3.0, -3.0]), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(step.posture(2.0)), np.deg2rad([1.5, -1.5]), rtol=1e-14)  # symmetric blend
