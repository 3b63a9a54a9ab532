"""JAX hygiene of the rollout engine: jit, vmap, grad, caching, determinism, divergence flags."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pamjax as pj
from pamjax import plant, pneumatics
from pamjax.simulate import _rollout

FD_RTOL = 1e-5
STEP = pj.SmoothStep(jnp.zeros(2), jnp.deg2rad(jnp.array([1.5, -2.0])), 0.05, 0.3)
SMOOTH = pj.SimConfig(valve_mode="average", smooth=True)


def _pid(**kw):
    return dataclasses.replace(pj.default_pid_gains(), **{k: jnp.asarray(v, float) for k, v in kw.items()})


def test_step_period_jit_equals_eager(rig):
    x = plant.PlantState(jnp.array([0.01, -0.02]), jnp.array([0.1, 0.2]), jnp.array([3e5, 2.5e5, 3.5e5]))
    u = jnp.array([0.7, -0.4, 0.1])
    for cfg in (pj.SimConfig(), pj.SimConfig(valve_mode="average")):
        jitted = jax.jit(plant.step_period, static_argnums=3)(rig, x, u, cfg)
        with jax.disable_jit():
            eager = plant.step_period(rig, x, u, cfg)
        for a, b in zip(jax.tree_util.tree_leaves(jitted), jax.tree_util.tree_leaves(eager)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)


def test_vmap_over_rigs_equals_loop(rig, key):
    masses = jnp.linspace(6.0, 10.0, 8)
    rigs = jax.vmap(lambda m: dataclasses.replace(rig, body=dataclasses.replace(rig.body, mass=m)))(masses)
    run = lambda r: pj.simulate(pj.PID(), _pid(), r, STEP, duration=0.2, key=key, model=rig)
    batched = jax.vmap(run)(rigs)
    for i in range(8):
        single = run(jax.tree.map(lambda x: x[i], rigs))
        np.testing.assert_allclose(batched.theta[i], single.theta, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(batched.p[i], single.p, rtol=1e-12)
    assert float(jnp.std(batched.theta[:, -1, 1])) > 0  # the masses really changed the runs


def test_batched_rollout_equals_separate_simulate_calls(rig, key):
    """The public batched rollout (what the sweep, the tuner and the bench run) against one
    ``simulate`` per rig: shared gains with a reduction, per-rig gains, a start pressure."""
    masses = jnp.array([6.0, 8.0, 10.0])
    rigs = jax.vmap(lambda m: dataclasses.replace(rig, body=dataclasses.replace(rig.body, mass=m)))(masses)
    keys = jax.random.split(key, 3)
    p0 = jnp.array([3.1e5, 2.9e5, 3.0e5])
    scenario = pj.Scenario(pj.PID(), _pid(), STEP, 0.2, model=rig, p_init=p0)
    cost = lambda tr, r: (jnp.sum((tr.theta - tr.theta_ref) ** 2), r.body.mass)
    got, mass = pj.batched_rollout(scenario, cost)(rigs, keys)
    gains = jax.vmap(lambda kp: _pid(kp=kp))(jnp.array([200.0, 400.0, 800.0]))
    traces = pj.batched_rollout(scenario, per_rig_gains=True)(rigs, keys, gains)
    for i in range(3):
        one = jax.tree.map(lambda x: x[i], rigs)
        single = pj.simulate(pj.PID(), _pid(), one, STEP, duration=0.2, model=rig, key=keys[i], p_init=p0)
        np.testing.assert_allclose(got[i], jnp.sum((single.theta - single.theta_ref) ** 2), rtol=1e-12)
        own = pj.simulate(
            pj.PID(), jax.tree.map(lambda x: x[i], gains), one, STEP, duration=0.2, model=rig, key=keys[i], p_init=p0
        )
        np.testing.assert_allclose(traces.theta[i], own.theta, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(mass, masses)
    assert float(jnp.ptp(traces.theta[:, -1, 0])) > 1e-5  # the gains really differed


def _cost(c1, kp, rig):
    r = dataclasses.replace(rig, muscle=dataclasses.replace(rig.muscle, c1=c1))
    tr = pj.simulate(pj.PID(), _pid(kp=kp), r, STEP, duration=0.5, config=SMOOTH, model=rig, key=jax.random.PRNGKey(0))
    return jnp.mean((tr.theta - tr.theta_ref) ** 2) * 1e6


def _central(f, x, rel=1e-5):
    h = rel * abs(x)
    return (f(x + h) - f(x - h)) / (2 * h)


def test_grad_of_rollout_equals_central_differences(quiet_rig):
    rig = quiet_rig
    c1, kp = jnp.asarray(rig.muscle.c1), jnp.asarray(400.0)
    g_c1, g_kp = jax.grad(_cost, argnums=(0, 1))(c1, kp, rig)
    fd_c1 = _central(lambda v: _cost(v, kp, rig), float(c1))
    fd_kp = _central(lambda v: _cost(c1, v, rig), float(kp))
    assert abs(float(g_c1) - fd_c1) <= FD_RTOL * abs(fd_c1)
    assert abs(float(g_kp) - fd_kp) <= FD_RTOL * abs(fd_kp)
    assert abs(fd_c1) > 0 and abs(fd_kp) > 0


def test_vmap_grad_and_grad_vmap_agree_with_single(quiet_rig):
    rig = quiet_rig
    c1 = jnp.asarray(rig.muscle.c1)
    kps = jnp.array([300.0, 400.0, 500.0])
    grad_kp = jax.grad(_cost, argnums=1)
    vg = jax.jit(jax.vmap(grad_kp, in_axes=(None, 0, None)))(c1, kps, rig)
    gv = jax.jit(jax.grad(lambda k: jnp.sum(jax.vmap(_cost, in_axes=(None, 0, None))(c1, k, rig))))(kps)
    np.testing.assert_allclose(gv, vg, rtol=1e-10)
    for k, g in zip(kps, vg):
        fd = _central(lambda v: _cost(c1, v, rig), float(k))
        assert abs(float(g) - fd) <= FD_RTOL * abs(fd)


def test_second_call_does_not_retrace(rig, key):
    run = lambda g, r: pj.simulate(pj.PID(), g, r, STEP, duration=0.1, key=key)
    run(_pid(), rig)
    size = _rollout._cache_size()
    run(_pid(kp=123.0), pj.with_overrides(rig, {"body.mass": 9.0}))
    run(_pid(kd=3.0), rig)
    assert _rollout._cache_size() == size


def test_same_seed_same_trace_other_seed_other_noise(rig):
    run = lambda seed: pj.simulate(pj.PID(), _pid(), rig, STEP, duration=0.2, key=jax.random.PRNGKey(seed))
    a, b, c = run(5), run(5), run(6)
    np.testing.assert_array_equal(a.theta_meas, b.theta_meas)
    np.testing.assert_array_equal(a.p, b.p)
    assert float(jnp.max(jnp.abs(a.theta_meas - c.theta_meas))) > 0


def test_divergent_member_is_flagged_and_others_untouched(rig, key):
    kps = jnp.array([400.0, 300.0, -1e5, 500.0, 350.0, 450.0, 420.0, 380.0])  # one absurd (positive feedback)
    run = lambda kp: pj.simulate(pj.PID(), _pid(kp=kp, ki=0.0), rig, STEP, duration=1.5, key=key)
    batch = jax.vmap(run)(kps)
    flags = np.asarray(batch.diverged)
    assert flags.tolist() == [False, False, True, False, False, False, False, False]
    t_div = float(batch.diverged_time[2])
    assert 0 < t_div < 1.5 and int(batch.diverged_cause[2]) in (1, 2, 3)
    assert np.all(np.isinf(np.asarray(batch.diverged_time)[flags == False]))  # noqa: E712
    # after the flag, the diverged member is frozen and commands are zero
    k = int(round(t_div / 5e-3))
    assert float(jnp.max(jnp.abs(batch.u[2, k + 1 :]))) == 0.0
    assert bool(jnp.all(jnp.isfinite(batch.theta)))
    for i in (0, 5):
        single = run(kps[i])
        np.testing.assert_allclose(batch.theta[i], single.theta, rtol=1e-12, atol=1e-15)


def test_pwm_minimum_pulse_and_full_command(rig):
    """A pulse shorter than t_on never opens the valve; u = 1 opens it from t_on to the period end."""
    x = plant.PlantState(jnp.zeros(2), jnp.zeros(2), jnp.full(3, 3e5))
    cfg = pj.SimConfig()
    short = plant.step_period(rig, x, jnp.array([0.15, -0.15, 0.0]), cfg)  # 0.75 ms < t_on = 1 ms
    none = plant.step_period(rig, x, jnp.zeros(3), cfg)
    np.testing.assert_allclose(short.p, none.p, rtol=1e-13)
    close, inlet = pneumatics.valve_timing(jnp.array([1.0, -1.0, 0.5]), 5e-3, rig.valve)
    np.testing.assert_allclose(close, [5e-3, 5e-3, 2.5e-3 + 1.5e-3])
    np.testing.assert_array_equal(inlet, [1.0, 0.0, 1.0])
    # average and pwm modes agree closely on the pressure change of one period
    u = jnp.array([0.8, -0.6, 0.4])
    dp_pwm = plant.step_period(rig, x, u, cfg).p - x.p
    dp_avg = plant.step_period(rig, x, u, pj.SimConfig(valve_mode="average")).p - x.p
    np.testing.assert_allclose(dp_pwm, dp_avg, rtol=0.02)


def test_pwm_is_differentiable_in_u(rig):
    """Segment lengths depend on u: d p/d u by autodiff equals a central difference away from the jump."""
    x = plant.PlantState(jnp.zeros(2), jnp.zeros(2), jnp.full(3, 3e5))
    cfg = pj.SimConfig()
    f = lambda u: plant.step_period(rig, x, u, cfg).p
    u = jnp.array([0.6, -0.43, 0.35])  # closing times 4.5, 3.65, 3.25 ms: off the grid
    jac = jax.jacfwd(f)(u)
    h = 1e-6
    fd = jnp.stack([(f(u + h * e) - f(u - h * e)) / (2 * h) for e in jnp.eye(3)], axis=1)
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-3)
    # more u always means more air: inlet opens longer, or exhaust shorter
    assert float(jac[0, 0]) > 0 and float(jac[1, 1]) > 0
    # u2 chosen to close exactly on a grid point: the step structure changes there, so autodiff
    # must equal one of the one-sided differences (it once gave ≈ 0 at such ties)
    grid_point = 7 * cfg.control_period / cfg.substeps
    tie = jnp.array([0.6, -(grid_point - float(rig.valve.t_off)) / cfg.control_period, 0.35])
    d = jax.jacfwd(f)(tie)[:, 1]
    e = jnp.eye(3)[1]
    right, left = (f(tie + h * e) - f(tie)) / h, (f(tie) - f(tie - h * e)) / h
    assert any(np.allclose(d, side, rtol=1e-4, atol=1e-3) for side in (right, left)), (d, right, left)


def test_gradient_windows_cut_derivatives_at_window_starts_in_a_row_or_side_by_side(quiet_rig):
    """20-period truncated-gradient windows over 106 periods (five whole windows and a shorter
    last one). One after another: the values are those without windows; a sample in the first
    window has its whole derivative, a sample at a window start has none, a later sample sees only
    its own window, in reverse and forward mode alike. Side by side (``parallel_windows``): the
    trace and the reverse-mode derivatives are those of the windows in a row, and a rollout that a
    posture limit stops in its third window is flagged at the same time, with the same cause."""
    full = SMOOTH
    in_row = dataclasses.replace(SMOOTH, gradient_window=20)
    side = dataclasses.replace(in_row, parallel_windows=True)
    at = (19, 40, 59)  # inside the first window, at the third's start, inside the third

    def outputs(kp, rig, config):  # the samples, and a cost with samples in every window
        tr = pj.simulate(pj.PID(), _pid(kp=kp), rig, STEP, duration=0.53, config=config, model=rig, key=jax.random.PRNGKey(0))
        cost = jnp.sum((tr.theta - tr.theta_ref) ** 2) * 1e6 + jnp.sum(tr.p[::7]) * 1e-6
        return jnp.append(jnp.stack([jnp.sum(tr.theta[k]) for k in at]) * 1e3, cost), tr

    def pulled(kp, rig, config, ct):  # the trace and ct · d outputs / d kp, by reverse mode
        _, back, tr = jax.vjp(lambda k: outputs(k, rig, config), kp, has_aux=True)
        return back(ct)[0], tr

    # one compile per config and mode (the rig is traced, so the stopped rig reuses them); in
    # reverse mode the outputs' derivatives one cotangent at a time (a Jacobian's vmap over the
    # cotangents compiled longer), and without windows in forward mode only
    pull = jax.jit(pulled, static_argnums=2)

    def reverse(kp, rig, config):  # every output's derivative, and the trace
        pulls = [pull(kp, rig, config, e) for e in jnp.eye(len(at) + 1)]
        return jnp.stack([d for d, _ in pulls]), pulls[0][1]

    forward = jax.jit(jax.jacfwd(outputs, has_aux=True), static_argnums=2)
    kp = jnp.asarray(400.0)
    d_full, tr_full = forward(kp, quiet_rig, full)
    d_row, tr_row = reverse(kp, quiet_rig, in_row)
    np.testing.assert_allclose(tr_row.theta, tr_full.theta, rtol=1e-12, atol=1e-15)
    assert float(d_full[0]) != 0.0
    np.testing.assert_allclose(float(d_row[0]), float(d_full[0]), rtol=1e-12)
    assert float(d_row[1]) == 0.0 and float(d_full[1]) != 0.0
    assert float(d_row[2]) != 0.0 and abs(float(d_row[2] - d_full[2])) > 1e-3 * abs(float(d_full[2]))
    np.testing.assert_allclose(forward(kp, quiet_rig, in_row)[0], d_row, rtol=1e-10, atol=1e-14)

    # a posture limit of 1° stops the step response at 0.255 s, in the third window
    stopped = pj.with_overrides(quiet_rig, {"geometry.posture_limit": float(np.deg2rad(1.0))})
    for rig in (quiet_rig, stopped):
        d_row, row = reverse(kp, rig, in_row)
        d_side, side_run = reverse(kp, rig, side)
        for a, b in zip(jax.tree_util.tree_leaves(row), jax.tree_util.tree_leaves(side_run)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
        assert float(d_row[3]) != 0.0
        np.testing.assert_allclose(d_side, d_row, rtol=1e-10, atol=1e-14)
    assert bool(row.diverged) and 0.2 < float(row.diverged_time) < 0.3
    assert float(side_run.diverged_time) == float(row.diverged_time)
    assert int(side_run.diverged_cause) == int(row.diverged_cause) == int(pj.Divergence.POSTURE)


def test_a_plant_cut_keeps_the_controllers_derivative_across_windows(quiet_rig):
    """``window_cut = "plant"``: the values are those without windows; the plant's state has no
    derivative at a window start under either cut; the controller's state (the PID's integral
    and filter) carries one across it, so a later sample's derivative differs from the full
    cut's, the same in forward and reverse mode. For a controller whose state carries no
    derivative (the open loop's period counter) the two cuts give the same derivatives."""
    all_cut = dataclasses.replace(SMOOTH, gradient_window=20)
    plant_cut = dataclasses.replace(all_cut, window_cut="plant")
    at = (19, 40, 59)  # inside the first window, at the third's start, inside the third

    def samples(kp, config):
        tr = pj.simulate(
            pj.PID(), _pid(kp=kp), quiet_rig, STEP, duration=0.33, config=config, model=quiet_rig, key=jax.random.PRNGKey(0)
        )
        return jnp.stack([jnp.sum(tr.theta[k]) for k in at] + [jnp.sum(tr.u[40])]) * 1e3, tr

    kp = jnp.asarray(400.0)
    forward = jax.jit(jax.jacfwd(samples, has_aux=True), static_argnums=1)
    (d_all, tr_all), (d_plant, tr_plant), (d_full, tr_full) = (forward(kp, c) for c in (all_cut, plant_cut, SMOOTH))
    np.testing.assert_allclose(tr_plant.theta, tr_full.theta, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(tr_plant.u, tr_all.u, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(float(d_plant[0]), float(d_full[0]), rtol=1e-12)
    assert float(d_plant[1]) == float(d_all[1]) == 0.0 and float(d_full[1]) != 0.0
    assert abs(float(d_plant[2] - d_all[2])) > 1e-3 * abs(float(d_all[2]))
    # u at the window start: under the full cut only its direct dependence on kp (−e_dm at the
    # measured posture); under the plant cut also what the integral and the filter carry
    assert abs(float(d_plant[3] - d_all[3])) > 1e-3 * abs(float(d_all[3]))
    _, back = jax.vjp(lambda k: samples(k, plant_cut)[0], kp)
    reverse = jnp.stack([back(e)[0] for e in jnp.eye(len(at) + 1)])
    np.testing.assert_allclose(reverse, d_plant, rtol=1e-10, atol=1e-14)

    def open_loop(commands, config):
        tr = pj.simulate(
            pj.OpenLoop(),
            pj.OpenLoopGains(commands),
            quiet_rig,
            STEP,
            duration=0.33,
            config=config,
            model=quiet_rig,
            key=jax.random.PRNGKey(0),
        )
        return jnp.sum(tr.theta[59]) * 1e3

    commands = jnp.tile(jnp.array([0.3, -0.2, 0.1]), (66, 1))
    g_all, g_plant = (jax.grad(open_loop)(commands, c) for c in (all_cut, plant_cut))
    assert float(jnp.abs(g_all).max()) > 0.0
    np.testing.assert_array_equal(g_plant, g_all)
    with pytest.raises(ValueError, match="window_cut = 'state'; allowed: 'all', 'plant'"):
        pj.SimConfig(window_cut="state")
    with pytest.raises(ValueError, match="parallel_windows needs window_cut = 'all'"):
        dataclasses.replace(plant_cut, parallel_windows=True)


def test_scenario_gives_the_controller_the_base_rig_under_mismatch(rig):
    from pamjax.params import to_table

    heavy = pj.with_overrides(rig, {"body.mass": 9.0})
    base = pj.with_overrides(rig, {"body.mass": 7.0})
    s = pj.Scenario(pj.POARC(), pj.default_poarc_gains(), pj.paper_sine(), 1.0, base=base)
    assert to_table(s.model_for(heavy)) == to_table(base)
    assert to_table(pj.Scenario(pj.POARC(), None, None, 1.0).model_for(heavy)) == to_table(pj.nominal_rig())
    matched = pj.Scenario(pj.POARC(), None, None, 1.0, base=base, mismatch=False)
    assert matched.model_for(heavy) is heavy


@pytest.mark.slow
def test_checkpointing_changes_memory_not_numbers():
    """remat none and periods: the same rollout and the same reverse-mode gradient, and by chunks
    a smaller tape. The PID's program is a fraction of the POARC's, so the two reverse compiles
    stay short; the checkpointing wraps the chunks whatever the controller."""
    rig = pj.nominal_rig()
    key = jax.random.PRNGKey(0)

    def cost(log_kd, remat):
        g = pj.default_pid_gains()
        g = g.__class__(**{**g.__dict__, "kd": jnp.exp(log_kd)})
        config = pj.SimConfig(valve_mode="average", smooth=True, remat=remat, chunk=10)
        tr = pj.simulate(pj.PID(), g, rig, pj.paper_sine(), duration=0.15, model="nominal", config=config, key=key)
        return pj.metrics.tracking_cost(tr)

    x = jnp.log(8.0)
    compiled = {r: jax.jit(jax.value_and_grad(lambda v, r=r: cost(v, r))).lower(x).compile() for r in ("none", "periods")}
    values = {r: c(x) for r, c in compiled.items()}
    # by chunks the tape is three chunk states and one chunk's 10 periods, not all 30 periods
    temp = {r: c.memory_analysis().temp_size_in_bytes for r, c in compiled.items()}
    assert temp["periods"] < 0.6 * temp["none"], temp
    assert pj.SimConfig().remat == "auto" and pj.plant.REMAT_AUTO_MAX_PERIODS >= 30  # auto is "none" here
    for r in ("periods",):
        np.testing.assert_allclose(values[r][0], values["none"][0], rtol=1e-13)
        np.testing.assert_allclose(values[r][1], values["none"][1], rtol=1e-10)
    with pytest.raises(ValueError, match="remat = 'all'"):
        pj.SimConfig(remat="all")


def test_auto_remat_keeps_the_whole_tape_while_it_is_small():
    """``remat = "auto"``: the whole tape up to REMAT_AUTO_MAX_PERIODS periods whatever the
    batch, and beyond while the whole tape of the rollouts differentiated together (where their
    number is known) fits REMAT_AUTO_MAX_TAPE_BYTES."""
    from pamjax.plant import REMAT_AUTO_MAX_PERIODS as most
    from pamjax.plant import REMAT_AUTO_MAX_TAPE_BYTES as budget

    auto = pj.SimConfig()
    assert auto.remat_for(most, 10**6) == "none"
    long = 3 * most
    fits = budget // (long * auto.tape_bytes_per_period())
    assert fits >= 1
    assert (auto.remat_for(long, fits), auto.remat_for(long, fits + 1)) == ("none", "periods")
    # a rollout that may run under a caller's vmap of any size: the horizon alone decides
    assert (auto.remat_for(most), auto.remat_for(most + 1)) == ("none", "periods")
    assert pj.SimConfig(remat="periods").remat_for(30) == "periods"
    assert pj.SimConfig(remat="none").remat_for(10**6, 10**6) == "none"


def _plant_tape_per_period(rig, config, periods: int = 200) -> float:
    """XLA's temporary bytes per period of reverse mode through ``periods`` periods of the plant
    alone (held commands varying by period), from rest at 300 kPa."""
    from pamjax.simulate import initial_state

    def end(x, u):
        step = lambda y, k: (plant.step_period(rig, y, u * jnp.cos(0.02 * k), config), None)  # noqa: E731
        y, _ = jax.lax.scan(step, x, jnp.arange(periods))
        return jnp.sum(y.theta)

    x = initial_state(rig, jnp.full(3, 3e5), jnp.zeros(2), config)
    compiled = jax.jit(jax.value_and_grad(end, argnums=(0, 1))).lower(x, jnp.array([0.6, -0.4, 0.25])).compile()
    return compiled.memory_analysis().temp_size_in_bytes / periods


@pytest.mark.parametrize("path", ["pwm", "realistic"])
def test_tape_bound_holds_for_the_exact_path_and_the_realistic_plant(path):
    """``SimConfig.tape_bytes_per_period`` bounds reverse mode's tape of the plant per period,
    and not by more than 2× (or the tuner's guard would refuse tunes that fit), on the exact
    path (8 substeps and `pwm`'s switching instants: 12 integration steps) and for the realistic
    plant on the tuner's path (its hysteresis, spool and line states); the tuner's own path is
    the test below. The plant alone here: 12.6 KB (exact path), 4.4 KB (realistic); the POARC
    closed loop (4 rigs × 400 periods, measured once, 45 s of compile each) 13.7 and 4.7 KB
    (3.8 KB on the tuner's path), under the same bounds of 16, 7.5 and 6 KB."""
    rig = pj.realistic_rig() if path == "realistic" else pj.nominal_rig()
    settings = {"valve_mode": "average", "substeps": 4, "unmodelled": True} if path == "realistic" else {}
    config = pj.SimConfig(smooth=True, **settings)
    per_period = _plant_tape_per_period(rig, config)
    bound = config.tape_bytes_per_period()
    assert per_period < bound < 2 * per_period, (per_period, bound)


def test_batched_rollout_resolves_auto_remat_for_its_batch(monkeypatch):
    """The batch decides: the same scenario scans its periods whole for a small batch and by
    chunks for a large one (the scan lengths of the traced program say which), with the budget
    set so that the boundary falls between the two batches."""
    from jax.extend.core import jaxprs_in_params

    from pamjax import plant as plant_mod
    from pamjax import uncertainty as unc

    periods, chunk = 60, 20
    monkeypatch.setattr(plant_mod, "REMAT_AUTO_MAX_PERIODS", 10)
    config = pj.SimConfig(valve_mode="average", substeps=1, chunk=chunk)
    monkeypatch.setattr(plant_mod, "REMAT_AUTO_MAX_TAPE_BYTES", 3 * periods * config.tape_bytes_per_period())
    scenario = pj.Scenario(pj.PID(), pj.default_pid_gains(), pj.paper_sine(), periods * config.control_period, config)
    run = pj.batched_rollout(scenario, lambda tr, rig: pj.metrics.tracking_cost(tr), compile=False)

    def scan_lengths(batch):
        rigs, _ = unc.sample(unc.load_set("default"), jax.random.PRNGKey(0), batch, pj.nominal_rig())
        keys = jax.random.split(jax.random.PRNGKey(1), batch)
        jaxpr = jax.make_jaxpr(run)(rigs, keys)
        found = set()

        def walk(jx):
            for eqn in jx.eqns:
                if eqn.primitive.name == "scan":
                    found.add(eqn.params["length"])
                for sub in jaxprs_in_params(eqn.params):
                    walk(sub)

        walk(jaxpr.jaxpr)
        return found

    assert scenario.at_once(3).config.remat == "none" and scenario.at_once(4).config.remat == "periods"
    small, large = scan_lengths(3), scan_lengths(4)
    assert periods in small and periods // chunk not in small
    assert periods // chunk in large and chunk in large and periods not in large


def test_reverse_tape_holds_the_derivatives_inputs_not_their_intermediates():
    """Every evaluation of ẋ in the integrator is a checkpoint, so the tape reverse mode keeps
    per control period is the evaluations' inputs: XLA allocates 3.6 KB a period for 200 periods
    of the gradient path (4 substeps), 38 KB with the intermediates kept. The tuner's memory
    guard and ``remat = "auto"`` count on it: ``SimConfig.tape_bytes_per_period`` (controller
    included) must bound it."""
    from pamjax import inputs

    config = pj.SimConfig(valve_mode="average", smooth=True, substeps=4)
    per_period = _plant_tape_per_period(pj.nominal_rig(), config)
    assert per_period < config.tape_bytes_per_period() < 2 * per_period
    # by chunks the backward pass holds one chunk's whole tape: a chunk as long as the horizon
    # costs the guard what the whole tape does, the default chunk about the per-period bound
    whole = config.tape_bytes_per_period()
    by_chunks = dataclasses.replace(config, remat="periods")
    assert inputs.tape_bytes_per_step(dataclasses.replace(by_chunks, chunk=4000), 4000, 1) >= whole
    assert inputs.tape_bytes_per_step(config, 4000, 10**6) == inputs.tape_bytes_per_step(by_chunks, 4000, 1)
    assert inputs.tape_bytes_per_step(by_chunks, 4000, 1) == inputs.TAPE_BYTES_PER_CHUNKED_STEP + -(-whole * 100 // 4000)
    assert inputs.tape_bytes_per_step(config, 4000, 1) == whole  # auto keeps one rollout's whole tape
