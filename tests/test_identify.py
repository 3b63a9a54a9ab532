"""Identifying the rig from its own logs (pamjax fit rig): round trips with known ground truth."""

import jax
import numpy as np
import pytest

import pamjax as pj
from pamjax import logs
from pamjax.controllers.dither import prbs
from pamjax.tuning import identify as I

# the eight default free parameters, each moved by 15–30 % from the nominal rig
MOVES = {
    "muscle.alpha0": 1.15,
    "muscle.k": 0.85,
    "muscle.c1": 1.25,
    "muscle.c2": 0.8,
    "muscle.volume_scale": 1.2,
    "muscle.friction_coulomb": 1.3,
    "muscle.friction_coulomb_per_pa": 0.75,
    "muscle.friction_viscous": 1.25,
}
Z_MAX = 3.0  # a determined parameter must lie within this many standard errors of the truth


def _true_rig():
    nominal = pj.nominal_rig()
    return pj.with_overrides(nominal, {k: float(pj.params.get_path(nominal, k)) * v for k, v in MOVES.items()})


def test_read_rig_log_round_trip(tmp_path):
    log = logs.RigLog(
        t=np.arange(5) * 0.005,
        theta=np.deg2rad(np.tile([0.5, -1.0], (5, 1))),
        u=np.tile([0.2, -0.3, 0.0], (5, 1)),
        p=np.full((5, 3), 3e5),
    )
    logs.write_rig_log(tmp_path / "log.csv", log, comment="test")
    back = logs.read_rig_log(tmp_path / "log.csv")
    np.testing.assert_allclose(back.theta, log.theta, rtol=1e-12)
    np.testing.assert_allclose(back.p, log.p, rtol=1e-12)
    assert back.period == pytest.approx(0.005)


def test_prbs_is_binary_and_reproducible():
    a = prbs(100, jax.random.PRNGKey(3), 0.2, hold=5)
    assert set(np.unique(np.abs(a))) == {0.2} and a.shape == (100, 3)
    np.testing.assert_array_equal(a, prbs(100, jax.random.PRNGKey(3), 0.2, hold=5))
    assert np.all(a[:5] == a[0])  # held for `hold` periods


@pytest.mark.slow
def test_round_trip_recovers_the_rig_from_posture_and_pressures():
    check_round_trip(with_pressures=True, ratio=1 / 5)


def check_round_trip(with_pressures, ratio):
    """A 12 s log of a rig with the eight default parameters moved; held out on a second 6 s log.

    Measured margins (posture and pressures / posture alone): the largest |z| 1.9 / 1.25 against
    3, the held-out error 0.06 / 0.10 of the starting rig's against 1/5 / 1/3, all eight
    parameters determined."""
    true = _true_rig()
    log = I.synthetic_rig_log(true, duration=12.0, key=jax.random.PRNGKey(0), with_pressures=with_pressures)
    val = I.synthetic_rig_log(true, duration=6.0, key=jax.random.PRNGKey(1), with_pressures=with_pressures)
    res = I.identify(log, pj.nominal_rig(), validate=val, window_s=1.0, progress=False)
    held = res.report["heldout"]
    assert held["theta_deg"] <= ratio * held["start_theta_deg"], held
    ident = res.report["identifiability"]
    assert set(ident["determined"]) | set(ident["undetermined"]) == set(MOVES)
    for name in ident["determined"]:
        truth = float(pj.params.get_path(true, name))
        z = (res.report["params"][name] - truth) / res.report["stderr"][name]
        assert abs(z) <= Z_MAX, (name, res.report["params"][name], truth, res.report["stderr"][name])
    if with_pressures:
        assert res.report["rms"]["p_kpa"] < res.report["nominal"]["p_kpa"]


def test_adequacy_tells_sensor_noise_from_a_model_that_cannot_follow(key):
    """White residuals of one sigma are adequate; a slow 5σ error (what a wrong curve leaves) is not."""
    sig_theta, sig_p = 1e-4, 500.0
    k1, k2 = jax.random.split(key)
    e_th = sig_theta * np.asarray(jax.random.normal(k1, (6, 200, 2)))
    e_p = sig_p * np.asarray(jax.random.normal(k2, (6, 200, 3)))
    ok = I.adequacy(e_th, e_p, sig_theta, sig_p)
    assert ok["adequate"] and all(abs(r["rms_sigma"] - 1.0) < 0.1 for r in ok["channels"].values())
    assert all(abs(r["autocorrelation"]) < 0.1 for r in ok["channels"].values())
    slow = 5 * sig_p * np.sin(np.linspace(0, 3, 200))[None, :, None]
    bad = I.adequacy(e_th, e_p + slow, sig_theta, sig_p)
    assert (
        not bad["adequate"]
        and bad["channels"]["p1"]["rms_sigma"] > 3
        and bad["channels"]["p1"]["autocorrelation"] > I.ADEQUATE_AUTOCORRELATION
    )
    assert bad["verdict"].startswith("the model does not explain this log: the p")
    assert I.adequacy(e_th, None, sig_theta, sig_p)["adequate"]  # posture-only logs: two channels


def test_standard_errors_are_the_schur_complement_and_unseen_directions_are_infinite():
    """The covariance from the projected Jacobian equals the parameter block of (JᵀJ)⁻¹ of the full
    problem (the Schur complement); a parameter the data cannot tell from another gets an infinite
    standard error, never a zero one."""
    rng = np.random.default_rng(0)
    k, nn, m = 4, 12, 200
    jac = rng.normal(size=(m, k + nn))

    def projected(j):
        q, _ = np.linalg.qr(j[:, k:])
        jp = j[:, :k] - q @ (q.T @ j[:, :k])
        return np.linalg.svd(jp, full_matrices=False)[1:]

    cov, unseen = I._covariance(*projected(jac), 2.0)
    np.testing.assert_allclose(cov, 2.0 * np.linalg.inv(jac.T @ jac)[:k, :k], rtol=1e-10)
    assert not unseen.any()
    twin = jac.copy()
    twin[:, 1] = twin[:, 0]  # parameters 0 and 1 act the same way: only their sum is seen
    _, unseen = I._covariance(*projected(twin), 2.0)
    assert unseen.tolist() == [True, True, False, False]


def test_the_fit_jacobian_is_the_central_difference_of_its_residuals():
    """Both blocks of the multiple-shooting Jacobian (rig parameters; window nuisance, one column
    per nuisance kind for all windows at once) against central differences of the residuals in
    float64."""
    base = pj.nominal_rig()
    log = I.synthetic_rig_log(_true_rig(), duration=0.3, key=jax.random.PRNGKey(2))
    theta, u, p = (jax.numpy.asarray(a) for a in I.windows(log, 20))
    free = ("muscle.alpha0", "muscle.volume_scale", "muscle.friction_viscous")
    scale = np.array([float(pj.params.get_path(base, f)) for f in free])
    prob = I._Problem(free, scale, base, pj.SimConfig(control_period=log.period), with_p=True)
    kern = I._Kernels(prob, *I._sigmas(base), log.period)
    x = np.array([1.1, 0.9, 1.2])
    nu = I._initial_nuisance(np.asarray(theta), np.asarray(p), log.period)
    nu[:, :2] = 3.0  # a θ0 offset away from zero
    jx, jn = (np.asarray(a) for a in kern.jac(x, nu, theta, u, p))

    def fd(move, h):
        return (np.asarray(kern.residuals(*move(h), theta, u, p)) - np.asarray(kern.residuals(*move(-h), theta, u, p))) / (2 * h)

    for j in range(x.size):
        col = fd(lambda h: (x + h * np.eye(x.size)[j], nu), 1e-6)
        np.testing.assert_allclose(jx[..., j], col, rtol=1e-5, atol=1e-5 * np.abs(col).max())
    for c in range(nu.shape[1]):
        col = fd(lambda h: (x, nu + h * np.eye(nu.shape[1])[c]), 1e-6)
        np.testing.assert_allclose(jn[..., c], col, rtol=1e-5, atol=1e-5 * np.abs(col).max())
