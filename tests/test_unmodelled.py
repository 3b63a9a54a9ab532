"""The unmodelled effects of the truth plant (docs/model.md §9), each against an independent fact."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import pamjax as pj
from pamjax import plant, unmodelled, valve_schedule
from pamjax.params import EFFECTS, ParameterError, active_effects, realistic_rig, to_table, with_overrides, without_effects
from pamjax.simulate import initial_state

EXACT_RTOL = 1e-12  # "exactly today's plant": equal to rounding
ODE_RTOL = 1e-7  # against scipy's integrator at rtol 1e-10


def _extended(rig, x, config):
    return dataclasses.replace(x, z=jnp.zeros(3), valves=unmodelled.initial_history(config.control_period, x.p.dtype))


def _run_periods(rig, x, commands, config, t0=0.0):
    step = jax.jit(lambda x, u, t: plant.step_period(rig, x, u, config, t=t))
    out = []
    for k, u in enumerate(commands):
        x = step(x, u, t0 + k * config.control_period)
        out.append(x)
    return out


@pytest.mark.parametrize("mode", ["pwm", "average"])
def test_every_effect_at_zero_is_the_nominal_plant(rig, mode):
    config = pj.SimConfig(valve_mode=mode)
    x0 = pj.PlantState(jnp.array([0.01, -0.02]), jnp.array([0.05, 0.02]), jnp.array([3e5, 2.5e5, 3.5e5]))
    commands = jax.random.uniform(jax.random.PRNGKey(3), (12, 3), minval=-1.0, maxval=1.0)
    nominal = _run_periods(rig, x0, commands, config)
    extended = _run_periods(rig, _extended(rig, x0, config), commands, config)
    for a, b in zip(nominal, extended):
        for name in ("theta", "theta_dot", "p"):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=EXACT_RTOL, atol=1e-15)
    assert np.all(np.asarray(extended[-1].valves.commands[0]) == np.asarray(commands[-1]))


def test_closed_loop_with_every_effect_at_zero_is_the_nominal_loop(rig):
    args = (pj.POARC(), pj.default_poarc_gains(), rig, pj.paper_sine())
    a = pj.simulate(*args, duration=0.5, key=jax.random.PRNGKey(0))
    b = pj.simulate(*args, duration=0.5, config=pj.SimConfig(unmodelled=True), key=jax.random.PRNGKey(0))
    for name in ("theta", "p", "u", "theta_meas"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=EXACT_RTOL, atol=1e-15)


def test_presets_and_their_errors():
    assert active_effects(pj.nominal_rig()) == []
    assert active_effects(realistic_rig()) == list(EFFECTS)
    assert active_effects(realistic_rig(["hysteresis"])) == ["hysteresis"]
    assert to_table(without_effects(realistic_rig())) == to_table(pj.nominal_rig())
    with pytest.raises(ParameterError, match="unknown effect.*friction"):
        realistic_rig(["friction"])
    with pytest.raises(ParameterError, match="line.length = 9.0 is outside the allowed range \\[0, 6\\] m"):
        with_overrides(pj.nominal_rig(), {"line.length": 9.0})
    assert pj.simulate.__doc__ and unmodelled.config_for(realistic_rig(), pj.SimConfig()).unmodelled


def test_vmap_over_realistic_rigs_integrates_the_realistic_plant(key):
    """The rig's static marker survives vmap: a batch of 4 drawn realistic rigs equals 4 calls
    (a traced rig's values cannot say which plant to integrate), and differs from the nominal plant."""
    from pamjax import uncertainty as unc

    base = realistic_rig()
    rigs, _ = unc.sample(unc.load_set("default").free_on(base)[0], key, 4, base)
    assert rigs.unmodelled and base.unmodelled and not pj.nominal_rig().unmodelled
    run = lambda r: pj.simulate(pj.POARC(), pj.default_poarc_gains(), r, pj.paper_sine(), duration=0.3, model="nominal", key=key)
    batch = jax.jit(jax.vmap(run))(rigs)
    for i in range(4):
        one = run(jax.tree.map(lambda a: a[i], rigs))
        np.testing.assert_allclose(batch.theta[i], one.theta, rtol=1e-12, atol=1e-15)
    plain = jax.vmap(run)(pj.params.mark_effects(rigs, on=False))  # the same values on the nominal plant
    assert float(jnp.max(jnp.abs(plain.theta - batch.theta))) > 1e-4


def test_the_static_marker_follows_the_values():
    assert with_overrides(pj.nominal_rig(), {"hysteresis.fraction": 0.05}).unmodelled
    assert not without_effects(realistic_rig()).unmodelled
    assert "unmodelled" not in to_table(realistic_rig())  # structure, not a parameter
    traced = jax.jit(lambda r: pj.params.set_path(r, "body.mass", 9.0))(realistic_rig())
    assert traced.unmodelled


# ---- line -------------------------------------------------------------------------------------


def test_speed_of_sound_is_the_textbook_value(rig):
    assert float(unmodelled.speed_of_sound(rig)) == pytest.approx(343.2, rel=1e-3)  # dry air, 20 °C


def _open_at(times, lengths, opening):
    """Opening of each valve at absolute times within one period, from a step schedule."""
    ends = np.cumsum(np.asarray(lengths))
    idx = np.searchsorted(ends, times, side="right")
    return np.asarray(opening)[np.minimum(idx, len(ends) - 1)]


def test_line_delay_shifts_the_valve_schedule_by_length_over_c(rig):
    period = 5e-3
    config = pj.SimConfig(control_period=period)
    line_rig = with_overrides(rig, {"line.length": 2.4})
    delay = 2.4 / 343.24  # 7.0 ms: one whole period and a fraction
    whole = int(delay // period)
    shift = delay - whole * period
    commands = np.array(jax.random.uniform(jax.random.PRNGKey(5), (10, 3), minval=-1.0, maxval=1.0))
    commands[3] = [0.95, -0.95, 0.5]  # long pulses, so some spill over the period's end
    # sample times away from every switching instant's neighbourhood are compared exactly
    rng = np.random.default_rng(0)
    for k in range(whole + 1, len(commands)):
        t_local = np.sort(rng.uniform(0.0, period, 400))
        lengths, o_in, o_out = valve_schedule.delayed_segments(
            jnp.asarray(commands[k - whole - 1]), jnp.asarray(commands[k - whole]), shift, line_rig, config
        )
        got_in, got_out = _open_at(t_local, lengths, o_in), _open_at(t_local, lengths, o_out)
        # undelayed schedule at t − δ: the period it falls in and its own (plain) segments
        t_src = k * period + t_local - float(unmodelled.line_delay(line_rig))
        for i, ts in enumerate(t_src):
            j = int(ts // period)
            lengths0, i0, e0 = valve_schedule.segments(jnp.asarray(commands[j]), rig, config)
            want_in, want_out = (
                _open_at(np.array([ts - j * period]), lengths0, i0),
                _open_at(np.array([ts - j * period]), lengths0, e0),
            )
            edges = np.concatenate([[0.0], np.cumsum(np.asarray(lengths0))])
            if np.min(np.abs(edges - (ts - j * period))) < 1e-9:
                continue  # on a switching instant itself
            np.testing.assert_array_equal(got_in[i], want_in[0])
            np.testing.assert_array_equal(got_out[i], want_out[0])


def test_line_is_a_delay_plus_volume_plus_series_conductance(quiet_rig):
    """One whole period of delay (L = c T): the plant equals the lumped equivalent without delay —
    dead volume + the line's volume, conductance × the line's factor — fed the commands one period late."""
    config = pj.SimConfig()
    period = config.control_period
    length = float(unmodelled.speed_of_sound(quiet_rig)) * period * (1 + 1e-12)
    line_rig = with_overrides(quiet_rig, {"line.length": length})
    factor = float(unmodelled.line_conductance_factor(quiet_rig.valve.conductance, line_rig))
    lumped = with_overrides(
        quiet_rig,
        {
            "muscle.dead_volume": float(quiet_rig.muscle.dead_volume + unmodelled.line_volume(line_rig)),
            "valve.conductance": float(quiet_rig.valve.conductance) * factor,
        },
    )
    x0 = initial_state(quiet_rig, jnp.full(3, 3e5))
    commands = jnp.concatenate([jax.random.uniform(jax.random.PRNGKey(7), (10, 3), minval=-1.0, maxval=1.0), jnp.zeros((1, 3))])
    delayed = _run_periods(line_rig, _extended(line_rig, x0, config), commands, config)
    lumped_run = _run_periods(lumped, x0, jnp.concatenate([jnp.zeros((1, 3)), commands[:-1]]), config)
    for a, b in zip(lumped_run, delayed):
        np.testing.assert_allclose(b.p, a.p, rtol=1e-9)
        np.testing.assert_allclose(b.theta, a.theta, rtol=1e-9, atol=1e-14)


def test_line_conductance_agrees_with_the_catalogue_rule(rig):
    line_rig = with_overrides(rig, {"line.length": 1.5, "line.diameter": 4e-3, "line.friction_factor": 0.03})
    c_v = float(rig.valve.conductance)
    # rule of thumb S [mm²] ≈ 5 C [dm³/(s·bar)] for the tube's friction-limited effective area
    area_mm2 = math.pi * 4.0**2 / 4.0 / math.sqrt(0.03 * 1.5 / 4e-3)
    c_t = area_mm2 / 5.0 * 1e-3 / 1e5
    want = (1.0 + (c_v / c_t) ** 3) ** (-1.0 / 3.0)
    assert float(unmodelled.line_conductance_factor(c_v, line_rig)) == pytest.approx(want, rel=0.01)
    assert float(unmodelled.line_conductance_factor(c_v, rig)) == 1.0  # no line: exactly the valve


# ---- valves -----------------------------------------------------------------------------------


def test_spool_lag_is_the_exact_first_order_response():
    s0, cmd, h, tau = 0.2, 1.0, 0.7e-3, 0.5e-3
    sol = solve_ivp(lambda t, y: [(cmd - y[0]) / tau, y[0]], (0.0, h), [s0, 0.0], rtol=1e-10, atol=1e-14)
    mean, end = unmodelled.spool_lag(jnp.asarray(s0), jnp.asarray(cmd), jnp.asarray(h), jnp.asarray(tau))
    assert float(end) == pytest.approx(sol.y[0, -1], rel=ODE_RTOL)
    assert float(mean) == pytest.approx(sol.y[1, -1] / h, rel=ODE_RTOL)
    assert [float(v) for v in unmodelled.spool_lag(jnp.asarray(s0), jnp.asarray(cmd), jnp.asarray(h), 0.0)] == [cmd, cmd]
    np.testing.assert_allclose(
        unmodelled.spool_lag(jnp.asarray(s0), jnp.asarray(cmd), jnp.asarray(0.0), tau), [s0, s0], rtol=1e-15
    )
    g = jax.grad(lambda t: unmodelled.spool_lag(jnp.asarray(s0), jnp.asarray(cmd), jnp.asarray(0.0), t)[0])(0.0)
    assert np.isfinite(g)


def test_valve_spread_scales_each_valves_flow(rig):
    spread = with_overrides(rig, {"valve_dynamics.spread_in_2": 0.1, "valve_dynamics.spread_out_3": -0.2})
    c_in, c_out = unmodelled.valve_conductances(spread)
    c = float(rig.valve.conductance)
    np.testing.assert_allclose(c_in, [c, 1.1 * c, c], rtol=1e-15)
    np.testing.assert_allclose(c_out, [c, c, 0.8 * c], rtol=1e-15)


def test_each_valve_switches_at_its_own_times(rig):
    """With no line, valve i of a command is open on [t_on (1 + τ_i), |u| T + t_off (1 + τ_i)]:
    the steps the schedule marks open add up to exactly that, per valve and direction."""
    config = pj.SimConfig()
    tau = {"valve_dynamics.timing_in_1": -0.2, "valve_dynamics.timing_out_2": 0.1, "valve_dynamics.timing_in_3": 0.05}
    r = with_overrides(realistic_rig(["valve_dynamics"], base=rig), tau)
    u = jnp.array([0.5, -0.6, 0.7])  # each pulse longer than its valve's t_on (a shorter one never opens)
    lengths, open_in, open_out = valve_schedule.delayed_segments(jnp.zeros(3), u, 0.0, r, config)
    factor = np.array([0.8, 1.1, 1.05])
    t_on, t_off, period = 1.9e-3 * factor, 1.7e-3 * factor, config.control_period
    expected = np.minimum(np.abs(np.asarray(u)) * period + t_off, period) - t_on
    opened = np.asarray(lengths @ (open_in + open_out))
    np.testing.assert_allclose(opened, expected, rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(jnp.sum(open_in, 0) > 0), [True, False, True])


def test_realistic_valves_switch_at_the_datasheet_times_without_an_extra_lag():
    r = realistic_rig()
    assert (float(r.valve.t_on), float(r.valve.t_off)) == (1.9e-3, 1.7e-3)  # Festo MHE2: 1.9 / 1.7 ms
    assert float(r.valve_dynamics.spool_lag) == 0.0  # the spool's travel is inside those times
    f_in, f_out = unmodelled.valve_timing_factors(r)
    assert np.all((np.concatenate([f_in, f_out]) >= 0.7) & (np.concatenate([f_in, f_out]) <= 1.1))
    nominal = without_effects(r)
    assert (float(nominal.valve.t_on), float(nominal.valve.t_off)) == (1.0e-3, 1.5e-3)  # the model's own


def test_default_set_ranges_around_the_realistic_sizes():
    """Hysteresis 8–12 % of A(l)p; every valve's switching-time factor within 0.7–1.1."""
    from pamjax import uncertainty as unc

    base = realistic_rig()
    uset = unc.load_set("default").free_on(base)[0]
    lo, hi = unc.box(uset, base)
    span = dict(zip(uset.paths, zip(lo, hi)))
    np.testing.assert_allclose(span["hysteresis.fraction"], (0.08, 0.12), rtol=1e-12)
    for d in ("in", "out"):
        for i in (1, 2, 3):
            a, b = span[f"valve_dynamics.timing_{d}_{i}"]
            assert -0.3 <= min(a, b) and max(a, b) <= 0.1


# ---- static force map -------------------------------------------------------------------------


def test_force_map_shape_is_the_tondu_lopez_residual_on_the_datasheet():
    """Regenerated from the shipped DMSP-20 points: fit the model's form, smooth its residual as the
    degree-(4, 2) Chebyshev series and scale it to unit RMS; the coefficients in the code are those."""
    from importlib import resources

    from numpy.polynomial import chebyshev as C

    from pamjax.logs import read_force_log
    from pamjax.tuning import fit as F

    eps, p, f = (
        np.asarray(a, float) for a in read_force_log(str(resources.files("pamjax") / "data" / "festo-dmsp20-datasheet.csv"))[:3]
    )
    keep = (eps >= 0) & (eps <= 0.25)
    eps, p, f = eps[keep], p[keep], f[keep]
    fit = F.fit_force(eps, p, f, model="tondu", diameter=0.02)
    theta = jnp.array([fit.params[k] for k in ("alpha0", "k", "c1", "c2")])
    residual = f - np.asarray(F.MODELS["tondu"].predict(theta, jnp.asarray(eps), jnp.asarray(p), 0.02))
    basis = C.chebvander2d(2 * eps / 0.25 - 1, 2 * p / 6e5 - 1, [4, 2])
    c = np.linalg.lstsq(basis, residual, rcond=None)[0]
    c = c / np.sqrt(np.mean((basis @ c) ** 2))
    np.testing.assert_allclose(np.asarray(unmodelled.FORCE_MAP_SHAPE).ravel(), c, atol=2e-6)
    shape = np.asarray(unmodelled.force_map_shape(jnp.asarray(eps), jnp.asarray(p)))
    np.testing.assert_allclose(shape, C.chebval2d(2 * eps / 0.25 - 1, 2 * p / 6e5 - 1, c.reshape(5, 3)), atol=1e-5)
    assert np.sqrt(np.mean(shape**2)) == pytest.approx(1.0, abs=1e-5)


def test_truth_static_force_is_off_the_model_by_the_map_and_the_muscle_gains(rig):
    r = with_overrides(rig, {"force_map.rms": 45.0, "force_map.gain_1": 0.03, "force_map.gain_3": -0.02})
    l = jnp.array([0.03, 0.06, 0.12])
    p = jnp.array([2e5, 4e5, 5.5e5])
    model = pj.muscle.static_force(l, p, r.muscle)
    truth = plant.muscle_forces(r, l, jnp.zeros(3), p, friction_on=False, z=jnp.zeros(3)) - pj.muscle.end_stop_force(l, r.muscle)
    shape = unmodelled.force_map_shape(l / r.muscle.rest_length, p)
    np.testing.assert_allclose(truth, np.array([1.03, 1.0, 0.98]) * model + 45.0 * shape, rtol=1e-13)
    # the model's error over the working range is the map's size: RMS over a grid of (ε, p) ≈ 45 N
    e, q = np.meshgrid(np.linspace(0, 0.25, 26), np.linspace(0, 6e5, 13))
    err = 45.0 * np.asarray(unmodelled.force_map_shape(jnp.asarray(e), jnp.asarray(q)))
    assert 30.0 < np.sqrt(np.mean(err**2)) < 60.0


def test_the_realistic_rig_starts_at_rest_under_its_own_static_force():
    """J(θ)ᵀF_truth = G(θ) at the start: θ̈ = 0 with the valves shut, though the model's curve is off."""
    r = realistic_rig()
    config = unmodelled.config_for(r, pj.SimConfig())
    x0 = initial_state(r, jnp.full(3, 3e5), None, config)
    dx = plant.derivative(r, x0, jnp.zeros(3), jnp.zeros(3))
    np.testing.assert_allclose(dx.theta_dot, 0.0, atol=1e-9)
    np.testing.assert_allclose(plant.static_residual(x0.theta, r, x0.p, truth=True), 0.0, atol=1e-9)
    assert float(jnp.max(jnp.abs(plant.static_residual(x0.theta, r, x0.p)))) > 1.0  # the model's curve is not at rest there


# ---- hysteresis, stiction ---------------------------------------------------------------------


@pytest.mark.parametrize("period", [0.5, 5.0])
def test_dahl_loop_area_matches_its_closed_form_at_any_rate(rig, period):
    h_rig = with_overrides(rig, {"hysteresis.width": 2e-3})
    amp, force = 6e-3, 25.0
    w = 2 * math.pi / period

    def rhs(t, y):
        l_dot = amp * w * math.cos(w * t)
        z = y[0]
        return [float(unmodelled.hysteresis_rate(jnp.asarray(z), jnp.asarray(l_dot), h_rig)), force * z * l_dot]

    sol = solve_ivp(rhs, (0.0, 4 * period), [0.0, 0.0], t_eval=[3 * period, 4 * period], rtol=1e-10, atol=1e-12)
    loop = sol.y[1, 1] - sol.y[1, 0]  # ∮ F_h dl over the fourth (steady) cycle
    assert loop == pytest.approx(unmodelled.dahl_loop_area(force, 2e-3, amp), rel=1e-6)
    assert np.max(np.abs(sol.y[0])) <= 1.0


def test_hysteresis_force_is_a_fraction_of_the_pressure_force(rig):
    h_rig = with_overrides(rig, {"hysteresis.fraction": 0.03})
    area = pj.muscle.area(jnp.full(3, 0.05), rig.muscle)
    p = jnp.array([3e5, -1e4, 5e5])
    f = unmodelled.hysteresis_force(area, p, jnp.ones(3), h_rig)
    np.testing.assert_allclose(f, 0.03 * area * jnp.maximum(p, 0.0), rtol=1e-15)


def test_stiction_raises_the_coulomb_level_at_rest_only(rig):
    s_rig = with_overrides(rig, {"stiction.ratio": 0.5, "stiction.velocity": 0.01})
    k = unmodelled.stiction_factor(jnp.array([0.0, 0.01, 0.1]), s_rig)
    np.testing.assert_allclose(k, [1.5, 1.0 + 0.5 / math.e, 1.0], rtol=1e-12, atol=1e-40)


# ---- sensors, supply --------------------------------------------------------------------------


def test_the_controller_sees_the_miscalibrated_posture(quiet_rig):
    """Noise and quantization off: what the controller saw at t_k is (1 + s) θ(t_{k−1}) + b exactly."""
    bias, scale = math.radians(0.05), 0.01
    b_rig = with_overrides(quiet_rig, {"sensor_error.bias_x": bias, "sensor_error.scale_y": scale})
    tr = pj.simulate(
        pj.POARC(),
        pj.default_poarc_gains(),
        b_rig,
        pj.paper_sine(),
        duration=0.5,
        model=pj.nominal_rig(),
        key=jax.random.PRNGKey(0),
    )
    theta = np.asarray(tr.theta)
    want = np.stack([theta[:-1, 0] + bias, (1 + scale) * theta[:-1, 1]], axis=1)
    np.testing.assert_allclose(np.asarray(tr.theta_meas)[1:], want, rtol=1e-14, atol=1e-18)
    # and the posture error it leaves differs from the calibrated rig's (the loop acts on what it sees)
    plain = pj.simulate(pj.POARC(), pj.default_poarc_gains(), quiet_rig, pj.paper_sine(), duration=0.5, key=jax.random.PRNGKey(0))
    assert np.max(np.abs(np.asarray(tr.theta - plain.theta))) > 0.1 * bias


def test_supply_ripple_is_the_supply_at_the_periods_start(rig):
    r_rig = with_overrides(rig, {"supply_ripple.amplitude": 0.05, "supply_ripple.frequency": 2.0})
    t = 0.3
    fixed = with_overrides(rig, {"gas.supply": float(rig.gas.supply) * (1 + 0.05 * math.sin(2 * math.pi * 2.0 * t))})
    config = pj.SimConfig()
    x0 = _extended(rig, pj.PlantState(jnp.zeros(2), jnp.zeros(2), jnp.full(3, 3e5)), config)
    u = jnp.array([0.8, 0.4, -0.3])
    a = plant.step_period(r_rig, x0, u, config, t=t)
    b = plant.step_period(fixed, x0, u, config, t=0.0)
    np.testing.assert_allclose(a.p, b.p, rtol=1e-14)


# ---- gradients --------------------------------------------------------------------------------


def test_gradients_through_every_effect_equal_central_differences(quiet_rig):
    """The smooth path, 0.3 s of POARC on the realistic rig: d cost / d (each effect's size)."""
    rig = realistic_rig(base=quiet_rig)
    config = pj.SimConfig(smooth=True, unmodelled=True)
    rig = with_overrides(rig, {"valve_dynamics.spool_lag": 0.5e-3})  # the preset's is 0 (in the datasheet times)
    paths = [
        "line.length",
        "valve_dynamics.spool_lag",
        "valve_dynamics.timing_out_2",
        "hysteresis.fraction",
        "force_map.rms",
        "force_map.gain_1",
        "stiction.ratio",
        "sensor_error.bias_x",
    ]

    def cost(values):
        r = rig
        for p, v in zip(paths, values):
            r = pj.params.set_path(r, p, v)
        tr = pj.simulate(
            pj.POARC(),
            pj.default_poarc_gains(),
            r,
            pj.paper_sine(),
            duration=0.3,
            model=pj.nominal_rig(),
            config=config,
            key=jax.random.PRNGKey(0),
        )
        return pj.metrics.tracking_cost(tr)

    x = jnp.array([float(pj.params.get_path(rig, p)) for p in paths])
    f = jax.jit(cost)
    grad = np.asarray(jax.jit(jax.jacfwd(cost))(x))  # forward mode: one compile, one tangent per path
    assert np.all(np.isfinite(grad))
    for i in range(len(paths)):
        h = 1e-4 * abs(float(x[i]))
        e = jnp.zeros_like(x).at[i].set(h)
        fd = (float(f(x + e)) - float(f(x - e))) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-5, abs=1e-9 * abs(float(f(x)))), paths[i]


def test_a_realistic_tuning_setup_compiles_its_validator_once():
    from pamjax import uncertainty as unc
    from pamjax.tuning import tune as T

    base = realistic_rig()
    uset, fixed = unc.load_set("default").free_on(base)
    assert fixed == ["valve_dynamics.spool_lag"] and "line.length" in uset.paths  # no extra lag: see §9.2
    nominal_set, dropped = unc.load_set("default").free_on(pj.nominal_rig())
    assert "line.length" in dropped and "line.length" not in nominal_set.paths and "body.mass" in nominal_set.paths
    setup = T.TuneSetup(pj.POARC(), pj.default_poarc_gains(), ("k",), uset, pj.paper_sine(), 1.0, base_rig=base)
    config = pj.SimConfig()
    assert unc.config_for_set(config, uset, base).unmodelled
    assert not unc.config_for_set(config, nominal_set, pj.nominal_rig()).unmodelled
    assert T._validator(setup, config) is T._validator(setup, config)


def test_attribution_table_shares_of_the_gap():
    from pamjax.reproduce import PAPER, attribution_table

    def result(step_ef_x):
        exp = {k: [0.01, 0.01] for k in ("eF_deg", "eM_deg", "L2_deg")}
        step = dict(exp, eF_deg=[step_ef_x, 0.01])
        return {"step": step, "sine": exp}

    paper = PAPER["step"]["poarc"]["eF_deg"][0]
    gap = paper - 0.01
    table = attribution_table({"nominal": result(0.01), "line": result(0.01 + gap / 2), "all": result(paper)})
    row = next(r for r in table.splitlines() if r.startswith("| step e_F x |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "0.0100°" and cells[2].endswith("(+50 %)") and cells[3].endswith("(+100 %)")
    assert cells[4] == f"{paper:.4f}°"
    assert table.splitlines()[0].startswith("| quantity | nominal | line alone | all effects | paper |")


def test_a_pure_lag_is_read_back_as_that_lag():
    """sinusoid_lag on the L2 of a sinusoid and its copy delayed by τ: each axis and the amplitude
    slope give τ back (to the small-angle error of 2 sin(ωτ/2) ≈ ωτ), the intercept is zero."""
    from pamjax.metrics import sinusoid_lag

    period, tau = 15.0, 0.1
    t = np.linspace(0.0, 2 * period, 200_001)
    amp = np.array([2.0, 5.0])
    w = 2 * np.pi / period
    l2 = np.sqrt(np.mean((amp[:, None] * (np.sin(w * t) - np.sin(w * (t - tau)))) ** 2, axis=1))
    lag = sinusoid_lag(l2, amp, period)
    assert lag["lag_s"] == pytest.approx([tau, tau], rel=1e-3) and lag["slope_lag_s"] == pytest.approx(tau, rel=1e-3)
    assert abs(lag["intercept_deg"]) < 1e-9
    offset = sinusoid_lag(l2 + 0.05, amp, period)  # a constant error adds to the intercept, not to the slope
    assert offset["slope_lag_s"] == pytest.approx(tau, rel=1e-3) and offset["intercept_deg"] == pytest.approx(0.05)


def test_the_measured_frame_is_what_the_sensors_reported_against_the_reference_then():
    from types import SimpleNamespace

    from pamjax.metrics import measured_frame

    k = np.arange(400)
    ref = np.deg2rad(np.stack([np.sin(k / 50), np.cos(k / 50)], axis=1))
    bias = np.deg2rad([0.05, -0.02])
    seen = np.concatenate([ref[:1], ref[:-1]]) + bias  # row k holds the sample of row k − 1
    m = measured_frame(SimpleNamespace(theta_meas=jnp.asarray(seen), theta_ref=jnp.asarray(ref)), 5e-3, delay=1)
    np.testing.assert_allclose(m["L2_meas_deg"], [0.05, 0.02], rtol=1e-12)
    np.testing.assert_allclose(m["eM_meas_deg"], [0.05, 0.02], rtol=1e-12)


@pytest.mark.slow
def test_reproduce_on_the_realistic_rig_attributes_the_gap(tmp_path):
    """`reproduce --rig realistic --quick`: nominal, each effect alone, all, paper in report.md."""
    from pamjax.cli import main

    out = tmp_path / "r"
    assert main(["reproduce", "--quick", "--rig", "realistic", "--out", str(out)]) == 0
    import json

    m = json.loads((out / "metrics.json").read_text())
    assert m["effects"] == list(EFFECTS)
    assert list(m["attribution"]) == ["nominal", *EFFECTS, "all", "all_100Hz"]
    # the paper's own lags, from its L2 on the 2° and 5° axes of a 15 s sinusoid: √2 L2/(ω A)
    assert m["lag"]["paper"]["lag_s"] == pytest.approx([0.1206, 0.1029], abs=5e-4)
    assert m["attribution"]["all"]["sine"] == m["experiments"]["sine"]["poarc"]
    report = (out / "report.md").read_text()
    assert "| quantity | nominal | line alone |" in report and "| all effects | paper |" in report
    assert "| sine L2 x, measured |" in report and "| lag of the amplitude slope |" in report and "all 100Hz" in report
    assert (out / "attribution.png").stat().st_size > 10_000
    # the nominal column is the nominal rig's own run
    plain = tmp_path / "p"
    assert main(["reproduce", "--quick", "--out", str(plain)]) == 0
    nominal = json.loads((plain / "metrics.json").read_text())["experiments"]["sine"]["poarc"]
    assert m["attribution"]["nominal"]["sine"]["L2_deg"] == pytest.approx(nominal["L2_deg"], rel=1e-12)
