"""The plant's default integration: stable over the envelope, RK4 where RK4 is stable, convergent.

The stiff term is the muscle friction's Coulomb tanh (slope (f_c0 + f_c1 p)/v_s near l̇ = 0);
explicit RK4 turns its fast mode into a numerical limit cycle once h|λ| > 2.79. The default
scheme (:func:`pamjax.integrators.lawson_rk4_step`) takes the excess out as an integrating factor.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import pamjax as pj
from pamjax import integrators, plant
from pamjax import uncertainty as unc
from pamjax.plant import PlantState, SimConfig

KICK_TOL = 1e-6  # rad/s: largest |θ̇| over the last 0.5 s of 2 s after a 1e-4 rad/s kick
CONVERGENCE_RTOL = 0.03  # metrics at the default step vs the step refined 4×


def _kick_residual(rig, p_mean, config):
    p = jnp.full(3, p_mean)
    x = PlantState(plant.equilibrium(rig, p), jnp.array([1e-4, 0.0]), p)
    n = int(round(2.0 / config.control_period))

    def body(x, _):
        x = plant.step_period(rig, x, jnp.zeros(3), config)
        return x, jnp.max(jnp.abs(x.theta_dot))

    _, rates = jax.lax.scan(body, x, None, length=n)
    return rates[-n // 4 :].max()


@pytest.mark.parametrize("kpa", [200, 300, 400, 520])
def test_kick_at_rest_decays_on_the_nominal_rig(rig, kpa):
    assert float(_kick_residual(rig, kpa * 1e3, SimConfig())) < KICK_TOL


def test_kick_decays_on_rigs_of_the_default_set_where_rk4_does_not(key):
    rigs, _ = unc.sample(unc.load_set("default"), key, 16)
    p_mean = 0.85 * rigs.gas.supply  # high pressure: the stiffest regime
    got = jax.jit(jax.vmap(lambda r, p: _kick_residual(r, p, SimConfig())))(rigs, p_mean)
    assert float(got.max()) < KICK_TOL, np.asarray(got)
    # the test can fail: plain RK4 at the same step keeps a limit cycle on these rigs
    rk4 = jax.jit(jax.vmap(lambda r, p: _kick_residual(r, p, SimConfig(integrator="rk4"))))(rigs, p_mean)
    assert float(rk4.max()) > 1e3 * KICK_TOL


def test_step_is_plain_rk4_where_rk4_is_stable(quiet_rig):
    """Below the stiffness margin the integrating factor is the identity: the two schemes agree."""
    rig = pj.with_overrides(quiet_rig, {"muscle.friction_coulomb": 2.0, "muscle.friction_coulomb_per_pa": 2e-5})
    x = PlantState(jnp.array([0.02, -0.01]), jnp.array([0.01, -0.02]), jnp.array([2.5e5, 3.5e5, 3e5]))
    u = jnp.array([0.63, -0.41, 0.27])
    a = plant.step_period(rig, x, u, SimConfig())
    b = plant.step_period(rig, x, u, SimConfig(integrator="rk4"))
    for got, want in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-300)


def test_stiff_part_is_zero_below_the_margin_and_leaves_the_margin_above(rig):
    x = PlantState(jnp.zeros(2), jnp.zeros(2), jnp.full(3, 4e5))
    jac = pj.kinematics.jacobian(x.theta, rig.geometry, rig.muscle)
    a = plant.friction_damping(rig, x.theta, jac, jnp.zeros(3), x.p)
    lam = float(jnp.max(jnp.abs(jnp.linalg.eigvals(a))))
    assert 2500 < lam < 3100  # ≈ −2780 s⁻¹ at 400 kPa: the figure the stability analysis rests on
    h_small = 0.9 * integrators.RK4_STIFFNESS_MARGIN / lam
    assert float(jnp.max(jnp.abs(integrators.stiff_part(a, h_small)))) == 0.0
    h = 1e-3
    left = a - integrators.stiff_part(a, h)
    lam_left = float(jnp.max(jnp.abs(jnp.linalg.eigvals(left))))
    assert lam_left * h == pytest.approx(integrators.RK4_STIFFNESS_MARGIN, rel=2e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_expm2_matches_scipy_and_has_finite_gradients_at_equal_eigenvalues(seed):
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((2, 2))
    d = d @ d.T + 0.1 * np.eye(2)  # symmetric positive definite damping
    minv = np.diag(rng.uniform(0.5, 3.0, 2))
    m = -3.0 * minv @ d
    np.testing.assert_allclose(integrators.expm2_real(jnp.asarray(m)), scipy.linalg.expm(m), rtol=1e-12, atol=1e-15)
    equal = jnp.array([[-2.0, 0.0], [0.0, -2.0]])  # the nominal rig at θ = 0
    np.testing.assert_allclose(integrators.expm2_real(equal), scipy.linalg.expm(np.asarray(equal)), rtol=1e-14)
    g = jax.grad(lambda s: jnp.sum(integrators.expm2_real(equal * s)))(1.0)
    fd = (
        np.sum(scipy.linalg.expm(np.asarray(equal) * (1 + 1e-6))) - np.sum(scipy.linalg.expm(np.asarray(equal) * (1 - 1e-6)))
    ) / 2e-6
    assert np.isfinite(float(g)) and float(g) == pytest.approx(fd, rel=1e-7)


def test_gradient_through_the_stiff_step_matches_finite_differences(rig):
    """Reverse mode through a period in the integrating-factor regime (520 kPa, h = 1.25 ms), with
    respect to the command (which moves the switching instants) and to the starting pressure."""
    x = PlantState(jnp.array([0.01, -0.02]), jnp.array([0.002, 0.001]), jnp.array([5.2e5, 5.0e5, 5.4e5]))
    u = jnp.array([0.43, -0.37, 0.57])  # pulses well past t_on, closing times off the grid points

    def f(s, q):
        y = plant.step_period(rig, PlantState(x.theta, x.theta_dot, x.p * q), u * s, SimConfig(substeps=4))
        return jnp.sum(y.theta_dot) + 1e-7 * jnp.sum(y.p)

    for arg in (0, 1):
        g = jax.grad(f, argnums=arg)(1.0, 1.0)
        eps = 1e-6
        hi, lo = (f(1.0 + eps, 1.0), f(1.0 - eps, 1.0)) if arg == 0 else (f(1.0, 1.0 + eps), f(1.0, 1.0 - eps))
        assert float(g) == pytest.approx(float((hi - lo) / (2 * eps)), rel=1e-5)


@pytest.mark.slow
def test_closed_loop_metrics_converge_at_the_default_step(rig):
    """The reproduce metrics (POARC, paper sine and step, 8 s) at the default step are within 3 % of
    the same runs with the step refined 4× (substeps 8 → 32)."""
    from pamjax import metrics as M

    def run(ref, substeps):
        cfg = SimConfig(substeps=substeps)
        tr = pj.simulate(
            pj.POARC(), pj.default_poarc_gains(), rig, ref, duration=8.0, model=rig, config=cfg, key=jax.random.PRNGKey(0)
        )
        m = M.metrics(tr, rig, cfg.control_period)
        return np.array([*m["L2_deg"], *m["eM_deg"], m["pressure_rmse_kpa"]])

    for ref in (pj.paper_sine(), pj.paper_step()):
        coarse, fine = run(ref, SimConfig().substeps), run(ref, 4 * SimConfig().substeps)
        np.testing.assert_allclose(coarse, fine, rtol=CONVERGENCE_RTOL)
