"""The paper's controllers: observer, projection, robust terms, v̇_dc, and closed-loop claims."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pamjax as pj
from pamjax import controllers as c
from pamjax.controllers import poarc as P
from pamjax.controllers.common import Measurement, project

# ---- differential filter ---------------------------------------------------------------------


@pytest.mark.parametrize("bandwidth,period", [(150.0, 5e-3), (40.0, 1e-3), (600.0, 1e-2)])
def test_filter_closed_form_equals_matrix_exponential(bandwidth, period):
    """The closed-form ZOH of the ζ = 1/√2 filter against expm of the augmented system [y, ẏ, θ]."""
    w, zeta = bandwidth, 1.0 / np.sqrt(2.0)
    a = jnp.array([[0.0, 1.0, 0.0], [-w * w, -2 * zeta * w, w * w], [0.0, 0.0, 0.0]])
    phi = jax.scipy.linalg.expm(a * period)
    ad, bd = c.common.filter_matrices(jnp.asarray(bandwidth), period)
    np.testing.assert_allclose(ad, phi[:2, :2], rtol=1e-12, atol=1e-12 * w)
    np.testing.assert_allclose(bd, phi[:2, 2], rtol=1e-12, atol=1e-12 * w)


# ---- observer --------------------------------------------------------------------------------


def test_observer_error_decays_at_rate_k(rig):
    """Driven by the SISO model Eq. (8) itself (constant terms, d_x0 and d_p0 given), x̂3 − x3 ∝ e^{−kt}."""
    k, dt, steps = 80.0, 1e-4, 600
    terms0 = c.siso_terms(rig, jnp.zeros(2), jnp.zeros(2), c.flow_gain(rig, 3e5))
    i = 0
    n_a, f_b, g_a, g_b, g_c = (float(getattr(terms0, n)[i]) for n in ("n_a", "f_b", "g_a", "g_b", "g_c"))
    p_eq, dp0 = 3e5, 2e3
    dx0 = -n_a * p_eq - f_b
    u = lambda t: 0.3 * np.sin(2 * np.pi * 7 * t)

    def truth_rhs(t, s):
        x2, x3 = s
        return np.array([n_a * x3 + f_b + dx0, g_a * u(t) + g_b * x2 * x3 + g_c * x2 + dp0])

    def terms_at(x2):
        return dataclasses.replace(
            terms0,
            x2=jnp.asarray(x2),
            n_a=jnp.asarray(n_a),
            f_b=jnp.asarray(f_b),
            g_a=jnp.asarray(g_a),
            g_b=jnp.asarray(g_b),
            g_c=jnp.asarray(g_c),
        )

    beta = jnp.array([dx0, dp0])
    s = np.array([0.0, p_eq])
    omega0, _ = P.observer_omega(terms_at(0.0), k)
    zetas = (jnp.asarray(0.0), p_eq + 5e4 - omega0, jnp.asarray(0.0), jnp.asarray(0.0))  # 50 kPa initial error
    errs = []
    for n in range(steps):
        t = n * dt
        tm = terms_at(s[0])
        omega, _ = P.observer_omega(tm, k)
        errs.append(float(P.pressure_estimate(*zetas, beta, omega)) - s[1])
        eta02, eta1 = P.observer_inputs(tm, k, 0.0)  # ∂ω/∂x1 = 0: the terms are constant
        zetas = P.propagate_filters(zetas, (g_a * u(t), eta02, eta1, 1.0), k, dt)
        # truth by RK4 over the same step
        k1 = truth_rhs(t, s)
        k2 = truth_rhs(t + dt / 2, s + dt / 2 * k1)
        k3 = truth_rhs(t + dt / 2, s + dt / 2 * k2)
        k4 = truth_rhs(t + dt, s + dt * k3)
        s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    errs = np.abs(np.array(errs))
    t = np.arange(steps) * dt
    slope = np.polyfit(t, np.log(errs), 1)[0]
    assert abs(slope + k) < 0.1 * k, slope
    assert errs[-1] < 0.01 * errs[0]


# ---- projection and robust terms ---------------------------------------------------------------


@pytest.mark.parametrize("smooth", [False, True])
def test_projection_keeps_estimates_in_bounds_and_p2_holds(smooth):
    rng = np.random.default_rng(0)
    lo, hi = np.array([-3000.0, -2e6]), np.array([3000.0, 2e6])
    for _ in range(2000):
        beta_hat = rng.uniform(lo, hi)
        beta_true = rng.uniform(lo, hi)
        sigma = rng.normal(size=2) * 10 ** rng.uniform(-3, 12, size=2)
        gamma = 10 ** rng.uniform(-2, 8, size=2)
        dt = 5e-3
        new = np.asarray(project(jnp.asarray(beta_hat), jnp.asarray(gamma * sigma), lo, hi, dt, smooth))
        assert np.all(new >= lo) and np.all(new <= hi)
        if not smooth:
            # discrete form of P2, Eq. (11): (β̂⁺ − β)ᵀ[Γ⁻¹ (β̂⁺ − β̂)/dt − σ] ≤ 0 for every σ,
            # up to the rounding of (β̂⁺ − β̂)/(dt Γ) when nothing was clipped
            rate = (new - beta_hat) / dt
            terms = (new - beta_true) * (rate / gamma - sigma)
            rounding = np.abs(new - beta_true) * 1e-13 * (np.abs(beta_hat) + np.abs(new)) / (dt * gamma)
            assert np.all(terms <= rounding), (terms, rounding)
            assert np.sum(terms) <= np.sum(rounding)


def test_robust_terms_satisfy_conditions_26_and_31():
    rng = np.random.default_rng(1)
    g = c.default_poarc_gains()
    width2 = np.asarray(g.beta2_max - g.beta2_min)
    for _ in range(5000):
        n_a, g_a = 10 ** rng.uniform(-4, -2), 10 ** rng.uniform(4, 6)
        phi2 = rng.normal(size=2) * 10 ** rng.uniform(-6, 0, size=2)
        z2, z3 = rng.normal() * 10 ** rng.uniform(-6, 0), rng.normal() * 10 ** rng.uniform(0, 5)
        beta_err2 = rng.uniform(-1, 1, 2) * width2
        zeta_err = rng.uniform(-1, 1) * float(g.zeta_err_max)
        h2 = float(P.h2_bound(jnp.asarray(phi2), n_a, g))
        v_ds2 = -float(P.robust_gain(h2, g.eps2)) * z2 / n_a
        assert z2 * (n_a * v_ds2 - phi2 @ beta_err2 - n_a * zeta_err) <= float(g.eps2) * (1 + 1e-12)
        assert z2 * v_ds2 <= 0
        beta_err3 = rng.uniform(-1, 1) * float(g.beta3_max - g.beta3_min)
        dv_err = rng.uniform(-1, 1) * float(g.dv_max)
        u_ds2 = -float(P.robust_gain(P.h3_bound(g), g.eps3)) * z3 / g_a
        assert z3 * (g_a * u_ds2 + beta_err3 - dv_err) <= float(g.eps3) * (1 + 1e-12)
        assert z3 * u_ds2 <= 0


# ---- conditional integration of β̂3 (poarc-aw) ------------------------------------------------


def _random_steps(rig, n=40, seed=0):
    """(gains, state, measurement) triples spread over unsaturated and saturated commands: the
    state's ζθ01 (the observer's flow term) displaced so that z3 and u take both signs."""
    rng = np.random.default_rng(seed)
    g = c.default_poarc_gains()
    out = []
    for _ in range(n):
        theta = jnp.asarray(rng.uniform(-0.03, 0.03, 2))
        state = c.POARC().init(g, rig, Measurement(jnp.asarray(0.0), theta, jnp.full(3, 3e5)))
        state = dataclasses.replace(
            state,
            zeta01=jnp.asarray(rng.uniform(-2e4, 2e4, 3)),
            beta3=jnp.asarray(rng.uniform(-1e6, 1e6, 3)),
        )
        meas = Measurement(jnp.asarray(0.005), theta + jnp.asarray(rng.uniform(-1e-4, 1e-4, 2)), jnp.full(3, 3e5))
        out.append((g, state, meas))
    return out


def test_conditional_integration_holds_only_the_update_that_winds_a_saturated_command(rig):
    """poarc-aw against the paper's law, step by step: the command and every state but β̂3 are
    the same; β̂3 keeps its value exactly where u sits at a stop and the paper's update
    −Γ3 z3 would drive u (through β̂3/g_a, g_a > 0) further past it, and takes the paper's step
    everywhere else. All three cases occur, so the test can tell the laws apart."""
    paper, aw = c.POARC(), c.FEEDBACK["poarc-aw"][0]
    assert aw.antiwindup and not paper.antiwindup
    seen = {"held": 0, "saturated, unwinding": 0, "free": 0}
    step0, step1 = jax.jit(paper.step), jax.jit(aw.step)
    for g, state, meas in _random_steps(rig):
        u0, s0, d0 = step0(g, rig, state, meas, pj.paper_sine())
        u1, s1, _ = step1(g, rig, state, meas, pj.paper_sine())
        # two compiled programs: equal to rounding
        np.testing.assert_allclose(u1, u0, rtol=1e-12, atol=1e-15)
        for name in ("zeta01", "zeta02", "zeta1", "zeta2", "beta2"):
            np.testing.assert_allclose(getattr(s1, name), getattr(s0, name), rtol=1e-12)
        g_a = c.siso_terms(rig, meas.theta, jnp.zeros(2), c.flow_gain(rig, g.p_ref)).g_a
        assert np.all(np.asarray(g_a) > 0)
        push = -np.asarray(d0.z3)  # the sign of β̂3's update, and (g_a > 0) of its effect on u
        for i in range(3):
            winding = (u0[i] == 1.0 and push[i] > 0) or (u0[i] == -1.0 and push[i] < 0)
            if winding:
                seen["held"] += 1
                assert s1.beta3[i] == state.beta3[i]
                assert abs(s0.beta3[i] - state.beta3[i]) > 1.0  # Pa/s: the paper's law moves it
            else:
                seen["saturated, unwinding" if abs(u0[i]) == 1.0 else "free"] += 1
                np.testing.assert_allclose(s1.beta3[i], s0.beta3[i], rtol=1e-12)
    assert all(v > 0 for v in seen.values()), seen


def test_windup_hold_smooth_form_tends_to_the_exact_one_off_the_corner():
    """The smooth hold is a sigmoid at the stops: within 1e-4 of the exact 0/1 hold wherever u is
    0.2 or more from a stop, 1/2 at the stop itself, and the same on both sides of push = 0."""
    u = jnp.concatenate([jnp.linspace(-3.0, -1.2, 7), jnp.linspace(-0.8, 0.8, 9), jnp.linspace(1.2, 3.0, 7)])
    for push in (-5.0, 5.0):
        exact = P.windup_hold(u, jnp.full_like(u, push), smooth=False)
        smooth = P.windup_hold(u, jnp.full_like(u, push), smooth=True)
        np.testing.assert_allclose(smooth, exact, atol=1e-4)
        assert set(np.asarray(exact).tolist()) == {0.0, 1.0}
    np.testing.assert_allclose(P.windup_hold(jnp.array([1.0, -1.0]), jnp.array([1.0, -1.0]), smooth=True), 0.5)


# A rig of the default uncertainty set on which the paper's law, at gains CMA-ES tuned
# (`pamjax tune --method cmaes --budget-s 60 --seed 16`), falls into the β̂3 limit cycle: rig 1172 of
# the tail judge's 2048 (experiments/tail_judge.py), its draw written out.
WINDUP_RIG = {
    "body.mass": 8.17833,
    "body.inertia_xx": 0.0748118,
    "body.inertia_yy": 0.0914455,
    "body.com_z": 0.00994952,
    "muscle.alpha0": 0.425434,
    "muscle.k": 1.02678,
    "muscle.c1": -5624.52,
    "muscle.c2": 19144.4,
    "muscle.volume_scale": 0.919364,
    "muscle.dead_volume": 2.88094e-05,
    "muscle.friction_coulomb": 7.8338,
    "muscle.friction_viscous": 225.196,
    "valve.conductance": 4.22844e-09,
    "valve.critical_ratio": 0.367155,
    "valve.t_on": 0.000707189,
    "valve.t_off": 0.00170008,
    "gas.supply": 552964,
    "gas.lambda_a": 1.0582,
    "gas.lambda_b_charge": 1.35668,
    "geometry.r_base": 0.118248,
    "geometry.pole_height": 0.698863,
    "sensors.angle_noise": 3.07203e-06,
}
WINDUP_GAINS = {"k": 135.794, "kc": 50.7369, "k2": 58.3404, "k3": 35.4578, "gamma2": [27.2694, 7.80972e6], "gamma3": 4424.33}


def _windup_gains():
    """The POARC's default gains with :data:`WINDUP_GAINS` in place."""
    return dataclasses.replace(c.default_poarc_gains(), **{n: jnp.asarray(v, float) for n, v in WINDUP_GAINS.items()})


@pytest.mark.slow
def test_conditional_integration_breaks_the_windup_limit_cycle():
    """On the windup rig the paper's law keeps two valves at a stop a third of the time or more
    and tracks θy more than 3× worse; with β̂3 held while a valve is at a stop, its excursion
    in those two muscles is under 0.6 of the paper's and the valves sit at a stop in at most
    1 period in 10."""
    rig = pj.with_overrides(pj.nominal_rig(), WINDUP_RIG)
    gains = _windup_gains()
    out = {}
    for name in ("poarc", "poarc-aw"):
        tr = pj.simulate(
            c.FEEDBACK[name][0], gains, rig, pj.paper_sine(), duration=10.0, model="nominal", key=jax.random.PRNGKey(0)
        )
        m = pj.compute_metrics(tr, rig, 5e-3)
        assert not bool(m["diverged"])
        out[name] = (
            np.mean(np.abs(np.asarray(tr.u)) >= 0.999, axis=0),
            np.asarray(m["L2_deg"]),
            np.abs(np.asarray(tr.diagnostics.d_hat_v)).max(0),
        )
    (sat0, l2_0, b0), (sat1, l2_1, b1) = out["poarc"], out["poarc-aw"]
    assert np.all(sat0[1:] > 0.3) and np.all(sat1 <= 0.1), (sat0, sat1)
    assert l2_0[1] > 3 * l2_1[1], (l2_0, l2_1)
    assert np.all(b1[1:] < 0.6 * b0[1:]), (b0, b1)


# ---- v̇_dc ----------------------------------------------------------------------------------


def test_vdot_dc_equals_finite_difference_of_vd_along_a_trajectory(rig):
    """Every argument of v_d follows a known smooth path; jvp tangent = d/dt of v_d by central FD."""
    g = c.default_poarc_gains()
    ctrl = c.POARC()
    chi = c.flow_gain(rig, g.p_ref)
    ref = pj.paper_sine()

    def path(t):
        theta = jnp.array([0.02 * jnp.sin(3 * t), 0.03 * jnp.cos(2 * t)])
        zeta02 = 3e5 + 1e4 * jnp.sin(5 * t + jnp.arange(3))
        zeta1 = -700.0 + 50 * jnp.cos(4 * t + jnp.arange(3))
        zeta2 = 0.0125 + 1e-3 * jnp.sin(t + jnp.arange(3))
        beta2 = jnp.stack([-400 + 10 * t + jnp.arange(3.0), 1e3 * jnp.sin(2 * t) + jnp.arange(3.0)], -1)
        return theta, zeta02, zeta1, zeta2, beta2

    def primals_and_tangents(t):
        (theta, z02, z1, z2, b2), (dtheta, dz02, dz1, dz2, db2) = jax.jvp(path, (t,), (1.0,))
        ddtheta = jax.jvp(lambda s: jax.jvp(path, (s,), (1.0,))[1][0], (t,), (1.0,))[1]
        return (theta, dtheta, z02, z1, z2, b2, t), (dtheta, ddtheta, dz02, dz1, dz2, db2, jnp.ones_like(t))

    def vd_at(t):
        prim, _ = primals_and_tangents(t)
        return ctrl._virtual(g, rig, chi, ref, *prim)[0]

    for t in (0.7, 2.3, 5.1):
        prim, tang = primals_and_tangents(jnp.asarray(t))
        _, vdot, _ = ctrl.virtual_and_rate(g, rig, chi, ref, prim, tang)
        h = 1e-5
        fd = (vd_at(jnp.asarray(t + h)) - vd_at(jnp.asarray(t - h))) / (2 * h)
        np.testing.assert_allclose(vdot, fd, rtol=1e-6)


def test_poarc_step_jit_equals_eager(rig):
    g = c.default_poarc_gains()
    ctrl = c.POARC()
    meas = Measurement(jnp.asarray(0.0), jnp.array([0.001, -0.002]), jnp.full(3, 3e5))
    state = ctrl.init(g, rig, meas)
    meas2 = Measurement(jnp.asarray(0.005), jnp.array([0.0012, -0.0021]), jnp.full(3, 3e5))
    u_jit, s_jit, _ = jax.jit(ctrl.step)(g, rig, state, meas2, pj.paper_sine())
    with jax.disable_jit():
        u_eager, s_eager, _ = ctrl.step(g, rig, state, meas2, pj.paper_sine())
    np.testing.assert_allclose(u_jit, u_eager, rtol=1e-10)
    np.testing.assert_allclose(s_jit.zeta02, s_eager.zeta02, rtol=1e-12)


def test_init_matches_prior_and_equal_pressures_estimate(rig):
    g = c.default_poarc_gains()
    state = c.POARC().init(g, rig, Measurement(jnp.asarray(0.0), jnp.zeros(2), jnp.zeros(3)))
    terms = c.siso_terms(rig, jnp.zeros(2), jnp.zeros(2), c.flow_gain(rig, g.p_ref))
    omega, _ = P.observer_omega(terms, g.k)
    p_hat = P.pressure_estimate(state.zeta01, state.zeta02, state.zeta1, state.zeta2, state.beta2, omega)
    np.testing.assert_allclose(p_hat, 3e5, rtol=1e-12)
    # the prior is the MIMO coupling: Σ_{j≠i}(H_a)_ij A_j p_ref; at home H_a's off-diagonals are J_i·J_j/I
    jac = np.asarray(pj.kinematics.jacobian(jnp.zeros(2), rig.geometry, rig.muscle))
    h_a = jac @ np.diag([1 / 0.08, 1 / 0.08]) @ jac.T
    area = float(terms.area[0])
    expected = (h_a.sum(1) - np.diag(h_a)) * area * 3e5
    np.testing.assert_allclose(state.beta2[:, 0], expected, rtol=1e-9)


# ---- closed loop -----------------------------------------------------------------------------


def test_matched_model_poarc_tracks_sinusoid_below_0_05_deg(quiet_rig):
    """Controller model = plant, no noise, average valves (the MIMO coupling remains)."""
    rig = pj.with_overrides(quiet_rig, {"sensors.pressure_noise": 0.0})
    tr = pj.simulate(
        c.POARC(),
        c.default_poarc_gains(),
        rig,
        pj.paper_sine(),
        duration=15.0,
        config=pj.SimConfig(valve_mode="average"),
        model=rig,
        key=jax.random.PRNGKey(0),
    )
    m = pj.compute_metrics(tr, rig, 5e-3)
    assert not bool(m["diverged"])
    assert np.all(np.asarray(m["L2_deg"]) < 0.05), m["L2_deg"]


@pytest.mark.slow
def test_full_plant_30s_poarc_arc_smc(rig, key):
    """Nominal plant (delays, friction, quantization, PWM, noise): the paper's three claims."""
    nominal = pj.nominal_rig()
    runs = {}
    for name, ctrl, gains in (
        ("poarc", c.POARC(), c.default_poarc_gains()),
        ("arc", c.ARC(), c.default_arc_gains()),
        ("smc", c.SMC(), c.default_smc_gains()),
    ):
        tr = pj.simulate(ctrl, gains, rig, pj.paper_sine(), duration=30.0, model=nominal, key=key)
        runs[name] = pj.compute_metrics(tr, rig, 5e-3)
        assert not bool(runs[name]["diverged"]), name
        if name == "poarc":
            p_hat, p = np.asarray(tr.diagnostics.p_hat), np.asarray(tr.p)
    # pinned to the run measured on 2026-12-13 (key 1234): L2 0.0184° / 0.0318°, estimate RMS
    # 17.2 kPa; MEASURED_RTOL absorbs rounding across machines in a closed loop with noise
    np.testing.assert_allclose(runs["poarc"]["L2_deg"], [0.0184, 0.0318], rtol=MEASURED_RTOL)
    assert np.all(np.asarray(runs["arc"]["L2_deg"]) <= np.asarray(runs["poarc"]["L2_deg"]))
    assert float(runs["smc"]["u_tv_per_s"]) >= 3 * float(runs["poarc"]["u_tv_per_s"])
    # the observer's estimate against the plant's true pressure: the metric is that RMS, and the
    # estimate stays within 6 % of the operating pressure (about 310 kPa)
    rms_kpa = np.sqrt(np.mean((p_hat - p) ** 2)) / 1e3
    np.testing.assert_allclose(float(runs["poarc"]["pressure_rmse_kpa"]), rms_kpa, rtol=1e-12)
    np.testing.assert_allclose(rms_kpa, 17.2, rtol=MEASURED_RTOL)
    assert rms_kpa < 0.06 * np.mean(p) / 1e3


MEASURED_RTOL = 0.10

POARC_TUNED = ("k", "kc", "k2", "k3", "gamma2", "gamma3", "eps2", "eps3", "bandwidth")


@pytest.mark.slow
def test_poarc_gradients_match_finite_differences(quiet_rig):
    """10 s sinusoid, smooth path, float64: d cost / d gain for every tuned POARC gain."""
    rig = quiet_rig
    cfg = pj.SimConfig(valve_mode="average", smooth=True)
    base = c.default_poarc_gains()

    def cost(gains):
        tr = pj.simulate(
            c.POARC(), gains, rig, pj.paper_sine(), duration=10.0, config=cfg, model=pj.nominal_rig(), key=jax.random.PRNGKey(0)
        )
        return jnp.mean(jnp.sum(jnp.rad2deg(tr.theta - tr.theta_ref) ** 2, -1))

    grads = jax.grad(cost)(base)
    for name in POARC_TUNED:
        value = np.asarray(getattr(base, name), float)
        grad = np.asarray(getattr(grads, name)).reshape(-1)
        for j in range(value.size):

            def at(x):
                v = value.copy().reshape(-1)
                v[j] = x
                return float(cost(dataclasses.replace(base, **{name: jnp.asarray(v.reshape(value.shape))})))

            x0 = value.reshape(-1)[j]
            # Richardson-extrapolated central differences: some gains (the adaptation rates)
            # move the cost by ~1e-9 relative, so the step must be large enough to beat
            # rounding and the extrapolation removes the O(h²) truncation that comes with it
            h = 1e-2 * abs(x0)
            d = lambda s: (at(x0 + s) - at(x0 - s)) / (2 * s)
            fd = (4 * d(h / 2) - d(h)) / 3
            assert abs(grad[j] - fd) <= 1e-4 * abs(fd), (name, j, grad[j], fd)


@pytest.mark.slow
def test_conditional_integration_gradients_match_finite_differences():
    """poarc-aw on the smooth path where its hold acts (the windup rig and gains, the paper's
    step, which puts the valves at a stop): d cost / d (k3, Γ3) against Richardson central
    differences, float64. The path is stiff in Γ3 (a relative step of 1e-3 is 80 % off, 1e-4
    half a percent), so the step is 1e-5 of the gain."""
    rig = pj.with_overrides(pj.nominal_rig(), WINDUP_RIG | {"sensors.angle_noise": 0.0, "sensors.angle_quantum": 0.0})
    cfg = pj.SimConfig(valve_mode="average", smooth=True)
    base = _windup_gains()

    def cost(gains, ctrl=c.FEEDBACK["poarc-aw"][0]):
        tr = pj.simulate(ctrl, gains, rig, pj.paper_step(), duration=2.0, config=cfg, model="nominal", key=jax.random.PRNGKey(0))
        return jnp.mean(jnp.sum(jnp.rad2deg(tr.theta - tr.theta_ref) ** 2, -1))

    # the hold is at work on this path: the paper's law gives another cost (1.3 % higher)
    assert abs(float(cost(base)) / float(cost(base, c.POARC())) - 1) > 5e-3
    grads = jax.grad(cost)(base)
    for name in ("k3", "gamma3"):
        x0 = float(getattr(base, name))
        at = lambda x, name=name: float(cost(dataclasses.replace(base, **{name: jnp.asarray(x)})))  # noqa: E731
        h = 1e-5 * abs(x0)
        d = lambda s, at=at, x0=x0: (at(x0 + s) - at(x0 - s)) / (2 * s)  # noqa: E731
        fd = (4 * d(h / 2) - d(h)) / 3
        assert abs(float(getattr(grads, name)) - fd) <= 1e-5 * abs(fd), (name, float(getattr(grads, name)), fd)


def test_every_controller_meets_the_protocol_and_reports_typed_diagnostics(rig):
    import jax.numpy as jnp

    from pamjax import controllers as C

    cases = [
        (C.POARC(), C.default_poarc_gains(), C.POARCDiagnostics),
        (C.ARC(), C.default_arc_gains(), C.ARCDiagnostics),
        (C.SMC(), C.default_smc_gains(), C.SMCDiagnostics),
        (C.PID(), C.default_pid_gains(), C.PIDDiagnostics),
        (C.OpenLoop(), C.OpenLoopGains(jnp.zeros((4, 3))), C.NoDiagnostics),
    ]
    meas = C.Measurement(jnp.zeros(()), jnp.zeros(2), jnp.full(3, 3e5))
    for ctrl, gains, kind in cases:
        assert isinstance(ctrl, C.Controller)
        state = ctrl.init(gains, rig, meas)
        u, _, diag = ctrl.step(gains, rig, state, meas, pj.paper_sine())
        assert u.shape == (3,) and type(diag) is kind
        assert (C.pressure_estimate(diag) is not None) == (kind is C.POARCDiagnostics)
