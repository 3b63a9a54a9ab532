"""The gradient tuner: gradients, aggregation, bounds, checkpoints and resume, the command."""

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import terminal_sigint

import pamjax as pj
from pamjax import plotting
from pamjax import uncertainty as unc
from pamjax.cli import main
from pamjax.errors import CheckpointError
from pamjax.tuning import tune as T

STEP = pj.SmoothStep(jnp.zeros(2), jnp.deg2rad(jnp.array([1.5, -2.0])), 0.05, 0.2)
USET = unc.parse_set(
    {
        "param": [
            {"path": "body.mass", "dist": "uniform_rel", "rel": 0.3},
            {"path": "valve.t_on", "dist": "uniform", "lo": 0.8e-3, "hi": 1.2e-3},
        ]
    }
)


def _setup(mode="forward", rig=None, duration=0.3):
    # forward mode: what --mode auto picks for two gains, and half reverse mode's compile
    return T.TuneSetup(pj.PID(), pj.default_pid_gains(), ("kp", "kd"), USET, STEP, duration, batch=2, mode=mode, base_rig=rig)


def test_aggregations_match_their_definitions():
    costs = jnp.array([1.0, 5.0, 2.0, 8.0, 3.0])
    assert float(T.aggregate(costs, T.Objective())) == pytest.approx(3.8)
    assert float(T.aggregate(costs, T.Objective(aggregate="cvar", alpha=0.4))) == pytest.approx(6.5)  # worst two
    sm = float(T.aggregate(costs, T.Objective(aggregate="softmax", temperature=0.5)))
    assert sm == pytest.approx(0.5 * np.log(np.mean(np.exp(np.asarray(costs) / 0.5))))
    assert 3.8 < sm < 8.0
    with pytest.raises(ValueError, match="aggregate"):
        T.Objective(aggregate="median")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["reverse", "forward"])
def test_objective_gradient_matches_finite_differences(quiet_rig, mode):
    setup = _setup(mode, quiet_rig)
    rows = T.check_gradient(setup, jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, setup.names))), jax.random.PRNGKey(3))
    for r in rows:
        assert r["rel_error"] < 1e-4, r
        assert abs(r["finite_difference"]) > 0


def test_reverse_steps_run_the_windows_side_by_side(monkeypatch):
    """With a truncated-gradient window the reverse-mode step builds its objective on the path
    with the windows side by side (``SimConfig.parallel_windows``, whose values and derivatives
    tests/test_engine.py checks against the windows in a row); forward mode, a whole-rollout
    gradient and the value alone (selection, validation) keep the windows in a row."""
    import dataclasses

    base = _setup("reverse")
    setup = dataclasses.replace(base, grad_config=dataclasses.replace(base.grad_config, gradient_window=20))
    assert T.differentiated_config(setup) == dataclasses.replace(setup.grad_config, parallel_windows=True)
    assert not T.differentiated_config(dataclasses.replace(setup, mode="forward")).parallel_windows
    assert not T.differentiated_config(base).parallel_windows
    assert not setup.grad_config.parallel_windows
    built = []
    real = T.batch_cost_fn
    monkeypatch.setattr(
        T, "batch_cost_fn", lambda s, config=None, perturb=False: built.append(config) or real(s, config, perturb)
    )
    for mode in ("reverse", "forward"):
        T._make_value_and_grad(dataclasses.replace(setup, mode=mode))  # built, not compiled
    assert [c.parallel_windows for c in built] == [True, False]


def test_smoothed_gradient_is_the_gradient_of_the_cost_at_the_perturbed_gains(quiet_rig):
    """With smoothing σ, rollout i runs at x + σεᵢ (εᵢ from its own key): the batch cost equals
    the mean of one-rig costs at those gains, evaluated separately, and the tuner's gradient is
    the central difference of that perturbed cost."""
    import dataclasses

    sigma = 0.2
    setup = dataclasses.replace(_setup(rig=quiet_rig, duration=0.2), smoothing=sigma)
    x = jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, setup.names)))
    rigs, keys = T.minibatch(setup, jax.random.PRNGKey(5), 0)
    perturbed = jax.jit(T.batch_cost_fn(setup, perturb=True))
    plain = jax.jit(T.batch_cost_fn(setup))
    one = lambda i, z: float(plain(z, jax.tree.map(lambda a: a[i : i + 1], rigs), keys[i : i + 1]))  # noqa: E731
    eps = [jax.random.normal(jax.random.fold_in(keys[i], T.PERTURB_STREAM), x.shape, x.dtype) for i in range(setup.batch)]
    expected = np.mean([one(i, x + sigma * eps[i]) for i in range(setup.batch)])
    assert float(perturbed(x, rigs, keys)) == pytest.approx(expected, rel=1e-12)
    assert float(plain(x, rigs, keys)) != pytest.approx(expected, rel=1e-6)  # the perturbation moved the cost
    _, g = T.value_and_grad_fn(setup)(x, rigs, keys)
    for j in range(x.size):
        e = jnp.zeros_like(x).at[j].set(1e-4)
        fd = (float(perturbed(x + e, rigs, keys)) - float(perturbed(x - e, rigs, keys))) / 2e-4
        assert float(g[j]) == pytest.approx(fd, rel=1e-5)


def test_margin_objective_is_the_mean_of_the_cost_at_the_gains_and_above_them(quiet_rig):
    """With margin δ the step's objective is ½ [J(x) + J(x + δ)] on the same rigs and noise, each
    term the plain batch cost evaluated on its own, and the tuner's gradient is the mean of the
    plain gradients at the two points (forward mode: the cheaper compile; both modes
    differentiate the same function, checked against finite differences elsewhere)."""
    import dataclasses

    delta = 0.15
    setup = dataclasses.replace(_setup(rig=quiet_rig, duration=0.2), margin=delta)
    x = jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, setup.names)))
    rigs, keys = T.minibatch(setup, jax.random.PRNGKey(5), 0)
    plain = jax.jit(T.batch_cost_fn(setup))
    low, high = float(plain(x, rigs, keys)), float(plain(x + delta, rigs, keys))
    assert abs(high - low) > 1e-3 * abs(low)  # the raised gains change the cost
    grad_plain = jax.jit(jax.jacfwd(T.batch_cost_fn(setup)))
    want = 0.5 * (grad_plain(x, rigs, keys) + grad_plain(x + delta, rigs, keys))
    value, g = T.value_and_grad_fn(dataclasses.replace(setup, mode="forward"))(x, rigs, keys)
    assert float(value) == pytest.approx(0.5 * (low + high), rel=1e-12)
    np.testing.assert_allclose(np.asarray(g), np.asarray(want), rtol=1e-9)
    assert np.all(np.abs(np.asarray(want)) > 0)


def test_mixed_estimator_runs_antithetic_pairs_and_blends_their_exact_gradients(quiet_rig):
    """--estimator mixed: rig i runs at x + σεᵢ (the smoothed gradient's own rollout) and at
    x − σεᵢ (the same rig and noise, evaluated here on its own); each rollout's exact gradient is
    the central difference of its own cost; the tuner's step returns the mean of the 2B costs and
    the blend of pamjax.tuning.estimator made of exactly these pairs (forward mode; reverse mode
    in the slow test below)."""
    import dataclasses

    from pamjax.tuning import estimator as EST

    sigma = 0.2
    setup = dataclasses.replace(_setup(rig=quiet_rig, duration=0.2), smoothing=sigma, estimator="mixed")
    assert T.rollouts_per_rig(setup.margin, setup.estimator) == 2
    x = jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, setup.names)))
    rigs, keys = T.minibatch(setup, jax.random.PRNGKey(5), 0)
    n = setup.batch
    pairs = jax.jit(T.pair_costs_fn(setup))
    f, eps = pairs(x, rigs, keys)
    assert float(jnp.mean(f[:n])) == pytest.approx(float(jax.jit(T.batch_cost_fn(setup, perturb=True))(x, rigs, keys)), rel=1e-12)
    plain = jax.jit(T.batch_cost_fn(setup))
    for i in range(n):
        alone = float(plain(x - sigma * eps[i], jax.tree.map(lambda a: a[i : i + 1], rigs), keys[i : i + 1]))
        assert float(f[n + i]) == pytest.approx(alone, rel=1e-12)
    assert abs(float(f[0] - f[n])) > 1e-6 * abs(float(f[0]))  # the pair's two gains differ in cost
    f2, g, _ = jax.jit(T.pair_gradients_fn(setup))(x, rigs, keys)
    np.testing.assert_array_equal(np.asarray(f2), np.asarray(f))
    for j in range(x.size):
        e = jnp.zeros_like(x).at[j].set(1e-4)
        fd = (np.asarray(pairs(x + e, rigs, keys)[0]) - np.asarray(pairs(x - e, rigs, keys)[0])) / 2e-4
        np.testing.assert_allclose(np.asarray(g[:, j]), fd, rtol=1e-5)
    want = EST.mixed(f[:n], f[n:], g[:n], g[n:], eps, sigma)
    cost, grad, alpha = T.value_and_grad_fn(setup)(x, rigs, keys)
    assert float(cost) == pytest.approx(float(jnp.mean(f)), rel=1e-12)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(want.grad), rtol=1e-12)
    assert float(alpha) == pytest.approx(float(want.alpha), rel=1e-12)


def test_rollout_costs_are_each_rig_alone_at_its_own_gains(quiet_rig):
    """rollout_costs_fn (what the mixed estimator's pairs and experiments.window_study
    differentiate row by row): row i's cost is the plain batch cost of rig i with its noise,
    evaluated on its own at row i's gains."""
    setup = _setup(rig=quiet_rig, duration=0.2)
    x = jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, setup.names)))
    rigs, keys = T.minibatch(setup, jax.random.PRNGKey(5), 0)
    rows = jnp.stack([x, x + jnp.array([0.3, -0.2])])
    costs = jax.jit(T.rollout_costs_fn(setup))(rows, rigs, keys)
    plain = jax.jit(T.batch_cost_fn(setup))
    for i in range(setup.batch):
        alone = float(plain(rows[i], jax.tree.map(lambda a: a[i : i + 1], rigs), keys[i : i + 1]))
        assert float(costs[i]) == pytest.approx(alone, rel=1e-12)
    assert abs(float(costs[0] - plain(rows[1], jax.tree.map(lambda a: a[:1], rigs), keys[:1]))) > 1e-6 * float(costs[0])


def test_validation_in_chunks_scores_the_same_rigs_and_reports_the_means_standard_error(quiet_rig, monkeypatch):
    """validate() runs VALIDATE_CHUNK rigs per call: 5 rigs in chunks of 2 (two shapes, the last
    odd) give every rollout's cost of one 5-rig call, and cost_se is the sample standard
    deviation over √n."""
    setup = _setup(rig=quiet_rig, duration=0.2)
    key = jax.random.PRNGKey(11)
    whole = T.validate(setup, setup.base_gains, key=key, n=5)
    monkeypatch.setattr(T, "VALIDATE_CHUNK", 2)
    chunked = T.validate(setup, setup.base_gains, key=key, n=5)
    np.testing.assert_allclose(chunked.costs, whole.costs, rtol=1e-12)
    assert np.ptp(whole.costs) > 0  # five different rigs
    assert whole.cost_se == pytest.approx(np.std(whole.costs, ddof=1) / np.sqrt(5), rel=1e-12)
    for name, value in whole.summary().items():
        np.testing.assert_allclose(chunked.summary()[name], value, rtol=1e-12, err_msg=name)


@pytest.mark.slow
def test_mixed_estimator_is_the_same_in_reverse_mode(quiet_rig):
    """Reverse mode takes each rollout's gradient as the cotangent of its own row of the (2B, P)
    per-rollout log-gains; forward mode carries P tangents of x: the same per-rollout gradients,
    so the same step (slow: reverse mode's compile)."""
    import dataclasses

    setup = dataclasses.replace(_setup(rig=quiet_rig, duration=0.2), smoothing=0.2, estimator="mixed")
    x = jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, setup.names)))
    rigs, keys = T.minibatch(setup, jax.random.PRNGKey(5), 0)
    fwd = jax.jit(T.pair_gradients_fn(setup))(x, rigs, keys)
    rev = jax.jit(T.pair_gradients_fn(dataclasses.replace(setup, mode="reverse")))(x, rigs, keys)
    np.testing.assert_allclose(np.asarray(rev[0]), np.asarray(fwd[0]), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(rev[1]), np.asarray(fwd[1]), rtol=1e-9)
    assert np.all(np.abs(np.asarray(fwd[1])) > 0)


def test_line_search_never_raises_the_cost_of_its_own_minibatch(quiet_rig):
    """With --line-search, every step moves to the best scored candidate of its own rigs and noise
    (c = 0, staying put, among them): on that minibatch the cost after the step is never higher
    than before it, and the step taken is one of the multipliers of the update."""
    setup = _setup(rig=quiet_rig, duration=0.2)
    key = jax.random.PRNGKey(11)
    mult = (0.5, 1.0, 4.0, 16.0)
    res = T.tune(setup, steps=4, key=key, lr=0.3, line_search=mult, progress=False)
    f = jax.jit(T.batch_cost_fn(setup))
    xs = [jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, setup.names)))] + [jnp.asarray(g) for g in res.history.log_gains]
    for step in range(4):
        rigs, keys = T.minibatch(setup, key, step)
        assert float(f(xs[step + 1], rigs, keys)) <= float(f(xs[step], rigs, keys)) + 1e-15
    assert set(res.line_search_choices) <= {0.0, *mult} and len(res.line_search_choices) == 4
    assert any(c > 0 for c in res.line_search_choices)  # it moved


def test_kill_and_resume_gives_the_same_gains(tmp_path):
    setup = _setup(duration=0.2)
    key = jax.random.PRNGKey(7)
    # with selection on, so resuming must also reproduce the selected iterate
    full = T.tune(setup, steps=20, key=key, lr=0.2, select_every=4, progress=False)
    ckpt = tmp_path / "checkpoint.npz"
    T.tune(setup, steps=10, key=key, lr=0.2, checkpoint=ckpt, checkpoint_every=5, select_every=4, progress=False)
    resumed = T.tune(setup, steps=20, key=key, lr=0.2, checkpoint=ckpt, resume=True, select_every=4, progress=False)
    np.testing.assert_allclose(resumed.log_gains, full.log_gains, rtol=0, atol=1e-12)
    np.testing.assert_allclose(resumed.history.to_array(), full.history.to_array(), rtol=0, atol=1e-12)
    assert len(resumed.history) == 20 and resumed.selected_step == full.selected_step
    assert np.ptp(full.history.log_gains[:, 0]) > 0  # it really moved
    with pytest.raises(ValueError, match="another --seed"):
        T.tune(setup, steps=20, key=jax.random.PRNGKey(8), checkpoint=ckpt, resume=True, progress=False)


def test_step_factor_is_the_half_cosine_of_the_budget_spent():
    assert T.step_factor(0.0, 90.0) == 1.0 and T.step_factor(90.0, 90.0) == pytest.approx(0.0, abs=1e-16)
    assert T.step_factor(45.0, 90.0) == pytest.approx(0.5, rel=1e-15)
    assert T.step_factor(30.0, 90.0) == pytest.approx(0.75, rel=1e-15)  # ½(1 + cos 60°)
    assert T.step_factor(200.0, 90.0) == T.step_factor(90.0, 90.0)  # past the budget: no step


class _Clock:
    """A perf_counter that moves only when a fake step says so: one second per step."""

    def __init__(self):
        self.now = 100.0

    def perf_counter(self):
        return self.now


def test_optimise_hands_each_step_the_seconds_spent_and_a_resumed_run_counts_the_earlier_ones(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(T, "time", clock)
    setup = _setup()

    def run(spent_s, budget_s):
        seen, saved = [], []

        def step(state, index, rigs, keys, spent):
            seen.append(spent)
            clock.now += 1.0
            return state + 1, ""

        opt = T.Optimiser(step, lambda state, done, spent: saved.append((done, spent)), "t", "step")
        state, times, done = T.optimise(
            opt, 0, setup=setup, key=jax.random.PRNGKey(0), start=0, steps=None, budget_s=budget_s,
            checkpoint=None, checkpoint_every=100, progress=False, spent_s=spent_s,
        )  # fmt: skip
        return seen, times, saved

    assert run(0.0, 3.5) == ([0.0, 1.0, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0], [(4, 4.0)])
    # resumed after 2 s of a 3.5 s budget: two more steps, told the run's seconds, not the call's
    assert run(2.0, 3.5) == ([2.0, 3.0], [3.0, 4.0], [(2, 4.0)])
    assert run(4.0, 3.5) == ([], [], [])  # the budget was spent before the checkpoint: no step


def test_the_cosine_schedule_with_a_budget_scales_each_step_by_the_budgets_factor(monkeypatch, tmp_path):
    """With a budget and no step count the cosine schedule multiplies Adam's update by
    step_factor(seconds spent, budget): a factor of ½ halves the first step of the constant
    schedule, one of 0 leaves the gains where they are; the checkpoint keeps the seconds spent."""
    setup = _setup(duration=0.2)
    key = jax.random.PRNGKey(7)
    x0 = np.log(T.flat_gains(setup.base_gains, setup.names))
    run = lambda schedule, **kw: T.tune(
        setup, steps=None, budget_s=1e-9, key=key, lr=0.2, schedule=schedule, progress=False, **kw
    )  # noqa: E731
    constant = run("constant").history.log_gains[0] - x0
    assert np.all(np.abs(constant) > 0.1)  # Adam's first step: lr along every coordinate
    factors = []
    monkeypatch.setattr(T, "step_factor", lambda spent, budget: factors.append((spent, budget)) or 0.5)
    np.testing.assert_allclose(run("cosine").history.log_gains[0] - x0, 0.5 * constant, rtol=1e-12)
    assert len(factors) == 1 and factors[0][1] == 1e-9 and 0 <= factors[0][0] < 60
    monkeypatch.setattr(T, "step_factor", lambda spent, budget: 0.0)
    ckpt = tmp_path / "checkpoint.npz"
    still = run("cosine", checkpoint=ckpt)
    np.testing.assert_array_equal(still.history.log_gains[0], x0)
    assert float(np.load(ckpt)["spent_s"]) == pytest.approx(still.times[-1])
    resumed = run("cosine", checkpoint=ckpt, resume=True)  # its budget was spent: nothing more
    assert resumed.steps_done == 1 and len(resumed.history) == 1 and resumed.times == ()
    assert resumed.optimisation_s == still.optimisation_s == still.times[-1]  # the run's seconds, kept


def test_gains_never_leave_their_box_even_with_a_huge_learning_rate():
    setup = _setup(duration=0.2)
    res = T.tune(setup, steps=6, key=jax.random.PRNGKey(1), lr=1e3, clip=1e6, box=3.0, progress=False)
    h = res.history.log_gains
    assert np.all(h >= res.lo - 1e-12) and np.all(h <= res.hi + 1e-12)
    assert np.any(np.isclose(h, res.lo) | np.isclose(h, res.hi))  # it did hit the box


def test_lr_factors_set_each_gains_step_and_leave_the_others_alone():
    """Adam's first step is lr · g / (|g| + ε) in every coordinate, a step of lr whatever the
    gradient's size: with lr_factors {kd: 3}, kd moves 3 lr and kp lr, the same way as without."""
    setup = _setup(duration=0.2)
    kw = dict(steps=1, key=jax.random.PRNGKey(2), lr=0.01, clip=1e6, progress=False)
    x0 = np.log(T.flat_gains(setup.base_gains, setup.names))
    plain = T.tune(setup, **kw).history.log_gains[0] - x0
    scaled = T.tune(setup, lr_factors={"kd": 3.0}, **kw).history.log_gains[0] - x0
    np.testing.assert_allclose(np.abs(plain), [0.01, 0.01], rtol=1e-4)
    np.testing.assert_allclose(scaled, plain * [1.0, 3.0], rtol=1e-9)
    np.testing.assert_array_equal(
        T.coordinate_factors(pj.default_poarc_gains(), ("k", "gamma2", "gamma3"), {"gamma3": 3}), [1, 1, 1, 3]
    )
    with pytest.raises(ValueError, match="step factors for ki: not among the tuned gains"):
        T.tune(setup, lr_factors={"ki": 2.0}, **kw)


def test_worst_rigs_ranks_by_cost_and_names_the_draws_farthest_from_the_centre():
    costs = np.array([1.0, 2.0, 1.0, 30.0, 1.5, np.nan])
    draws = np.array([[0.0, 10.0], [1.0, 10.0], [0.0, 10.0], [0.0, 40.0], [1.0, 10.0], [0.0, 10.0]])
    rows = T.worst_rigs(costs, draws, ["a", "b"], k=3, shown=1)
    assert [r["rig"] for r in rows] == [5, 3, 1]  # the diverged rig first, then by cost
    mean, sd = draws.mean(axis=0), draws.std(axis=0)
    assert rows[1]["x_median"] == pytest.approx(30.0 / 1.5)
    assert rows[1]["off_centre"] == [["b", round((40.0 - mean[1]) / sd[1], 2)]]
    assert rows[2]["off_centre"] == [["a", round((1.0 - mean[0]) / sd[0], 2)]]
    one = T.worst_rigs(np.array([2.0]), np.array([[3.0]]), ["a"])  # one rig: no spread, z = 0
    assert one == [{"rig": 0, "cost": 2.0, "x_median": 1.0, "off_centre": [["a", 0.0]]}]


def test_the_end_line_warns_of_a_rig_far_above_the_median_only():
    from pamjax.tuning.result import TAIL_FACTOR
    from pamjax.tuning.session import TuneReport

    def line(x_median):
        worst = [{"rig": 7, "cost": 0.1, "x_median": x_median, "off_centre": [["body.com_z", 1.62], ["valve.conductance", -1.5]]}]
        side = {"cost": 0.004, "metrics": {"cost_se": 1e-4}}
        report = {"before": side, "after": {**side, "worst_rigs": worst}, "improvement": 0.0}
        return TuneReport(None, report, None, (), np.zeros(2), np.zeros(2)).line()

    assert line(25.0).endswith(
        "\ntail: held-out rig 7 costs 25× the median (body.com_z +1.6 sd, valve.conductance -1.5 sd); "
        "the tuned gains may not hold that corner of the set (report.json: after.worst_rigs)"
    )
    assert "tail" not in line(TAIL_FACTOR) and "\n" not in line(1.9)
    # under the paper's β̂3 law the line points at the variant that holds it at a valve's stop
    side = {"cost": 0.004, "metrics": {"cost_se": 1e-4}}
    worst = [{"rig": 7, "cost": 0.1, "x_median": 25.0, "off_centre": [["body.com_z", 1.62]]}]
    for controller, hint in (("poarc", True), ("poarc-aw", False), ("arc", False)):
        report = {"before": side, "after": {**side, "worst_rigs": worst}, "improvement": 0.0, "controller": controller}
        text = TuneReport(None, report, None, (), np.zeros(2), np.zeros(2)).line()
        assert text.endswith("--controller poarc-aw holds it") == hint, (controller, text)


def test_the_end_line_counts_the_tail_rigs_and_bounds_their_rate():
    from pamjax.tuning.session import TuneReport

    side = lambda n_tail, upper: {"cost": 0.004, "metrics": {"cost_se": 1e-4, "n_tail": n_tail, "tail_rate_upper": upper}}  # noqa: E731
    report = {"before": side(2, 0.024), "after": side(0, 0.0116), "improvement": 0.0, "validation": {"n": 256}}
    line = TuneReport(None, report, None, (), np.zeros(2), np.zeros(2)).line()
    assert line.endswith("\ntail rigs (over 10× the median): 2 → 0 of 256; the set's tail rate after ≤ 1.2 % (95 %)")


def test_unknown_or_non_positive_gain_is_refused():
    with pytest.raises(ValueError, match="did you mean kp"):
        T.check_tunable(pj.default_pid_gains(), ("kpp",))


def test_user_objective_plugs_in(tmp_path):
    # a user's own objective on the Trace: only the x axis, squared, in deg²
    user = lambda tr: jnp.mean(jnp.rad2deg(tr.theta[:, 0] - tr.theta_ref[:, 0]) ** 2)
    setup = T.TuneSetup(pj.PID(), pj.default_pid_gains(), ("kp",), USET, STEP, 0.2, batch=2, user_objective=user)
    res = T.tune(setup, steps=2, key=jax.random.PRNGKey(0), progress=False)
    rigs, keys = T.minibatch(setup, jax.random.PRNGKey(0), 0)
    direct = float(
        jnp.mean(
            jax.vmap(
                lambda r, k: user(
                    pj.simulate(
                        pj.PID(),
                        pj.default_pid_gains(),
                        r,
                        STEP,
                        duration=0.2,
                        model=pj.nominal_rig(),
                        config=setup.grad_config,
                        key=k,
                    )
                )
            )(rigs, keys)
        )
    )
    assert res.history.cost[0] == pytest.approx(direct, rel=1e-12)


def test_tune_command_writes_its_files_and_gains_load_as_config(tmp_path, capsys, monkeypatch):
    out = tmp_path / "t"
    argv = [
        "tune",
        "--method",
        "gradient",
        "--controller",
        "pid",
        "--tune",
        "kp,kd",
        "--steps",
        "2",
        "--batch",
        "2",
        "--duration",
        "0.3",
        "--reference",
        "step",
        "--validate",
        "2",
        "--no-paper-check",
        "--select-every",
        "0",
        "--window",
        "0.1",
        "--out",
        str(out),
    ]
    assert main(argv) == 0, capsys.readouterr().err
    assert {"gains.json", "history.csv", "report.json", "tuning.png", "checkpoint.npz"} <= {p.name for p in out.iterdir()}
    rep = json.loads((out / "report.json").read_text())
    assert {"before", "after", "n_rollouts", "validation"} <= set(rep) and rep["n_rollouts"] == 4
    assert rep["validation"]["n"] == 2 and "exact" in rep["validation"]["mode"]
    assert np.isfinite(rep["before"]["cost"]) and np.isfinite(rep["after"]["cost"])
    assert rep["gradient_window_s"] == 0.1 and rep["gradient_window_cut"] == "all"
    # the held-out rigs from worst to best, their costs those the mean is over
    worst = rep["after"]["worst_rigs"]
    assert sorted(r["rig"] for r in worst) == [0, 1] and worst[0]["cost"] >= worst[1]["cost"]
    assert np.mean([r["cost"] for r in worst]) == pytest.approx(rep["after"]["cost"], rel=1e-12)
    for when in ("before", "after"):  # the breakdown adds up to the cost it explains
        parts = rep["breakdown"][when]
        assert parts["tracking_and_pressure"] + parts["chattering_penalty"] == pytest.approx(rep[when]["cost"], rel=1e-12)
        # the tracking term from the per-axis L2 errors: with the pressures inside [0, supply] the
        # pressure penalty is zero, so it is all of tracking_and_pressure
        assert parts["tracking"] == pytest.approx(parts["tracking_and_pressure"], rel=1e-9) and parts["tracking"] > 0
    assert rep["run"]["seed"] == 0 and rep["run"]["settings"]["steps"] == 2 and "goal" not in rep
    sim = tmp_path / "sim"
    assert (
        main(["simulate", "--controller", "pid", "--duration", "0.1", "--config", str(out / "gains.json"), "--out", str(sim)])
        == 0
    )
    assert main(["tune", "--method", "gradient", "--out", str(tmp_path / "empty"), "--resume"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    # history.csv holds plain numbers, also after a resume restores rows from the checkpoint
    with open(out / "history.csv") as fh:
        rows = list(csv.reader(fh))[1:]
    values = np.array([[float(v) for v in r] for r in rows])  # every cell parses as a number
    assert values.shape[0] == 2 and np.all(np.isfinite(values[:, :-1]))  # selection_cost is nan without selection
    # a crash while writing the outputs of a --force rerun leaves the previous outputs as they were
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}

    def broken_plot(*a, **k):
        raise RuntimeError("plotting failed")

    monkeypatch.setattr(plotting, "plot_tuning", broken_plot)
    with pytest.raises(RuntimeError, match="plotting failed"):
        main([*argv, "--force", "--seed", "5"])
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    state = ("checkpoint.npz", ".pamjax-run-state.json")  # the rerun's resumable state moves on; its outputs do not
    assert set(after) == set(before) and all(after[n] == before[n] for n in before if n not in state)
    assert [p.name for p in tmp_path.iterdir() if ".partial" in p.name] == []


@pytest.mark.slow
def test_poarc_tuning_gradient_forward_mode_matches_finite_differences(quiet_rig):
    """The tuner's forward mode on the POARC gains (reverse mode on every gain is checked in
    test_controllers.test_poarc_gradients_match_finite_differences). Γ2 is left out: over 1 s it
    moves the cost by ~1e-13 relative per percent, below what finite differences can resolve."""
    from pamjax import controllers as c

    names = ("k", "kc", "k2", "k3", "gamma3")
    setup = T.TuneSetup(
        c.POARC(), c.default_poarc_gains(), names, USET, pj.paper_sine(), 1.0, batch=2, mode="forward", base_rig=quiet_rig
    )
    x = jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, names)))
    # feedback gains: small steps (truncation); adaptation rates: large steps (rounding)
    rel = [3e-4] * 4 + [1e-2]
    for r in T.check_gradient(setup, x, jax.random.PRNGKey(4), rel=rel):
        assert r["rel_error"] < 1e-4, r


def test_skip_outliers_zeroes_non_finite_and_exploding_updates():
    import jax.numpy as jnp

    from pamjax.tuning.tune import skip_outliers

    t = skip_outliers(100.0, window=8)
    state = t.init(jnp.zeros(2))
    seen = []
    for g in ([3.0, 4.0], [0.6, 0.8], [jnp.nan, 1.0], [600.0, 800.0], [30.0, 40.0], [3e4, 4e4]):
        out, state = t.update(jnp.asarray(g), state)
        seen.append([float(v) for v in out])
    # |g| = 5, 1, NaN, 1000 (> 100 × median(5, 1) = 300), 50 (< 100 × median(5, 1, 1000)), 5e4 (> 100 × 27.5)
    assert seen[0] == [3.0, 4.0] and seen[1] == [0.6, 0.8]
    assert seen[2] == [0.0, 0.0] and seen[3] == [0.0, 0.0]
    assert seen[4] == [30.0, 40.0] and seen[5] == [0.0, 0.0]
    assert int(state.count) == 5  # every finite norm counts, the skipped outliers' too


def test_skip_outliers_clip_caps_a_kept_update_at_the_factor_times_the_median_norm():
    import jax.numpy as jnp
    import numpy as np

    from pamjax.tuning.tune import skip_outliers

    t = skip_outliers(100.0, window=8, clip_factor=2.0)
    state = t.init(jnp.zeros(2))
    seen = []
    for g in ([30.0, 40.0], [0.6, 0.8], [3.0, 4.0], [0.3, 0.4], [6e3, 8e3], [jnp.nan, 1.0]):
        out, state = t.update(jnp.asarray(g), state)
        seen.append(np.asarray(out, float))
    # |g| = 50 (no history: kept whole), 1 (< 2 × 50), 5 (< 2 × median(50, 1) = 51), 0.5, all
    # kept whole; 1e4 (> 100 × median(50, 1, 5, 0.5) = 300: skipped), NaN (skipped)
    np.testing.assert_allclose(seen[0], [30.0, 40.0])
    np.testing.assert_allclose(seen[1], [0.6, 0.8])
    np.testing.assert_allclose(seen[2], [3.0, 4.0])
    np.testing.assert_allclose(seen[3], [0.3, 0.4])
    assert not seen[4].any() and not seen[5].any()
    # now the median of (50, 1, 5, 0.5, 1e4) is 5: a norm of 25 is cut to 2 × 5 = 10, direction kept
    out, state = t.update(jnp.asarray([15.0, 20.0]), state)
    np.testing.assert_allclose(np.asarray(out), [6.0, 8.0], rtol=1e-12)
    out, state = t.update(jnp.asarray([4.8, 6.4]), state)  # 8 < 2 × median(…, 25) = 2 × 15 = 30: whole
    np.testing.assert_allclose(np.asarray(out), [4.8, 6.4], rtol=1e-12)


def test_skip_outliers_with_an_infinite_factor_clips_every_finite_gradient_and_skips_none():
    """--outlier-skip 0 (the tuner's factor inf): a minibatch 200× the median is kept, scaled to
    the cap, direction kept; only a non-finite one is zeroed."""
    import math

    import jax.numpy as jnp
    import numpy as np

    from pamjax.tuning.tune import skip_outliers

    t = skip_outliers(math.inf, window=8, clip_factor=1.0)
    state = t.init(jnp.zeros(2))
    seen = []
    for g in ([30.0, 40.0], [6e3, 8e3], [jnp.nan, 1.0]):
        out, state = t.update(jnp.asarray(g), state)
        seen.append(np.asarray(out, float))
    np.testing.assert_allclose(seen[0], [30.0, 40.0])
    np.testing.assert_allclose(seen[1], [30.0, 40.0], rtol=1e-12)  # |g| = 1e4 cut to 1 × median(50)
    assert not seen[2].any()


def test_ctrl_c_mid_tune_exits_130_keeps_a_checkpoint_and_resume_gives_the_uninterrupted_gains(tmp_path):
    """SIGINT while the gradient loop runs: the step finishes, the checkpoint is written, the
    command exits 130 naming it, and --resume ends on exactly the gains of a run never stopped."""
    import signal
    import subprocess
    import sys
    import time

    # ~0.1 s a step (checkpointed each step): the 99 steps after the first checkpoint leave the
    # signal, sent within 0.2 s of it, seconds to land mid-run
    args = ["tune", "--controller", "pid", "--tune", "kp,kd", "--steps", "100", "--duration", "0.1", "--batch", "2"]
    args += ["--validate", "2", "--no-paper-check", "--checkpoint-every", "1", "--seed", "3", "--select-every", "0"]
    cut = tmp_path / "cut"
    code = "import sys; from pamjax.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *args, "--out", str(cut)], stderr=subprocess.PIPE, text=True, preexec_fn=terminal_sigint
    )
    deadline = time.time() + 600
    while not (cut / "checkpoint.npz").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=600)[1]
    assert proc.returncode == 130, err
    assert "interrupted; kept" in err and "--resume continues it" in err and "Traceback" not in err, err
    assert T.checkpoint_settings(cut / "checkpoint.npz")["seed"] == 3
    assert main([*args, "--out", str(cut), "--resume"]) == 0
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0
    assert (cut / "gains.json").read_text() == (tmp_path / "whole" / "gains.json").read_text()


def test_compiled_functions_are_cached_per_setup_until_cleared():
    setup = _setup()
    make = lambda: jax.jit(lambda a: a + 1.0)
    first, seconds = T.compile_cached(setup, "t", make, jnp.zeros(3))
    again, cached = T.compile_cached(setup, "t", make, jnp.zeros(3))
    assert again is first and cached == 0.0 and seconds > 0
    other, _ = T.compile_cached(setup, "t", make, jnp.zeros(4))  # another shape compiles apart
    assert other is not first
    T.clear_compiled()
    fresh, seconds = T.compile_cached(setup, "t", make, jnp.zeros(3))
    assert fresh is not first and seconds > 0


def test_retreat_goes_back_to_the_best_iterate_with_half_the_step(tmp_path):
    """With ``retreat`` r, a scored iterate whose selection cost exceeds r × the best so far (the
    start's included) sends the tuner back to the best one with Adam restarted and its step
    halved: Adam's first step moves every coordinate by its learning rate (m̂/√v̂ = ±1), so the
    iterate after a retreat lies exactly lr · 0.5^n (n retreats so far) from the best per
    coordinate. A run cut short and resumed makes the same retreats."""
    setup = _setup(duration=0.2)
    key, lr, r = jax.random.PRNGKey(7), 1.0, 1.0 + 1e-9  # r just above 1: any worse iterate retreats
    kw = dict(key=key, lr=lr, select_every=1, retreat=r, box=1e3, progress=False)  # steps long enough to overshoot
    res = T.tune(setup, steps=10, **kw)
    x0 = jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, setup.names)))
    sel_rigs, sel_keys = T.minibatch(setup, jax.random.fold_in(key, 424_242), 0, 8)
    best_cost, best_x = float(jax.jit(T.batch_cost_fn(setup))(x0, sel_rigs, sel_keys)), np.asarray(x0)
    h, retreats = res.history, 0
    for i in range(len(h) - 1):
        if h.selection[i] < best_cost:
            best_cost, best_x = h.selection[i], h.log_gains[i]
        elif not h.selection[i] <= r * best_cost:  # worse, or not finite
            retreats += 1
            np.testing.assert_allclose(np.abs(h.log_gains[i + 1] - best_x), lr * 0.5**retreats, rtol=1e-4)
    assert retreats >= 2
    ckpt = tmp_path / "checkpoint.npz"
    T.tune(setup, steps=5, checkpoint=ckpt, checkpoint_every=5, **kw)
    resumed = T.tune(setup, steps=10, checkpoint=ckpt, resume=True, **kw)
    np.testing.assert_allclose(resumed.history.to_array(), h.to_array(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(resumed.log_gains, res.log_gains, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="select_every"):
        T.tune(setup, steps=1, key=key, retreat=1.5, progress=False)


def test_the_window_cut_reaches_the_gradient_path_and_a_plant_cut_keeps_the_windows_in_a_row(rig):
    """``--window-cut plant`` sets the gradient path's cut, is a setting a checkpoint records, and
    turns the reverse pass's windows side by side off (each window's derivative then starts in
    the one before); the default cuts everything and keeps them side by side."""
    from pamjax import inputs
    from pamjax.tuning import session as S

    for cut, side_by_side in (("all", True), ("plant", False)):
        opts = S.TuneOptions(method="gradient", mode="reverse", **({} if cut == "all" else {"window_cut": cut}))
        problem = S.prepare(opts, rig, inputs.Overrides.collect())
        assert problem.setup.grad_config.window_cut == cut and problem.settings["window_cut"] == cut
        assert T.differentiated_config(problem.setup).parallel_windows is side_by_side
    # without windows there is nothing to cut
    problem = S.prepare(S.TuneOptions(method="gradient", window=0, window_cut="plant"), rig, inputs.Overrides.collect())
    assert problem.setup.grad_config.window_cut == "all" and problem.setup.grad_config.gradient_window == 0


def test_the_per_rig_cap_is_the_mean_of_each_rigs_own_capped_gradient(rig):
    """``--rig-clip F``: the step's gradient is the mean of the rigs' own gradients, each scaled
    down to F × their median norm where longer, in reverse and forward mode alike; the rigs' own
    gradients come from one rollout each (batches of one), the cap applied by hand; with a
    factor above every ratio it is the plain mean of the rigs' gradients (reverse mode)."""
    from pamjax import inputs
    from pamjax.tuning import session as S

    def setup_for(factor, mode):
        opts = S.TuneOptions(
            method="gradient",
            controller="pid",
            tune="kp,kd,ki",
            duration=0.3,
            reference="sine",
            batch=3,
            window=0.1,
            rig_clip=factor,
            mode=mode,
        )
        return S.prepare(opts, rig, inputs.Overrides.collect()).setup

    plain = setup_for(0, "reverse")
    rigs, keys = T.minibatch(plain, jax.random.PRNGKey(3), 0)
    x = jnp.log(jnp.asarray(T.flat_gains(plain.base_gains, plain.names))) + jnp.array([0.3, -0.2, 0.1])
    one = jax.jit(jax.value_and_grad(T.batch_cost_fn(plain, T.differentiated_config(plain), perturb=True)))
    own = [one(x, jax.tree.map(lambda a: a[i : i + 1], rigs), keys[i : i + 1]) for i in range(3)]
    values = np.array([float(v) for v, _ in own])
    grads = np.stack([np.asarray(g) for _, g in own])
    norms = np.linalg.norm(grads, axis=1)
    assert norms.max() > 1.05 * np.median(norms)  # the cap at 1 × the median has something to cut
    capped = grads * np.minimum(1.0, np.median(norms) / norms)[:, None]
    for mode in ("reverse", "forward"):
        v, g, each, each_norm = T.value_and_grad_fn(setup_for(1, mode))(x, rigs, keys)
        assert float(v) == pytest.approx(values.mean(), rel=1e-12)
        np.testing.assert_allclose(np.asarray(each), values, rtol=1e-12)
        np.testing.assert_allclose(np.asarray(each_norm), norms, rtol=1e-9)  # before the cap
        np.testing.assert_allclose(np.asarray(g), capped.mean(axis=0), rtol=1e-9)
        assert np.linalg.norm(capped.mean(axis=0) - grads.mean(axis=0)) > 1e-3 * np.linalg.norm(grads.mean(axis=0))
    # the batch's gradient of the mean cost is the mean of the rigs' own (the rollouts are independent)
    v, g, _, _ = T.value_and_grad_fn(setup_for(100, "reverse"))(x, rigs, keys)
    np.testing.assert_allclose(np.asarray(g), grads.mean(axis=0), rtol=1e-9)
    assert float(v) == pytest.approx(values.mean(), rel=1e-12)
    with pytest.raises(pj.InputError, match="does not combine with --margin"):
        S.TuneOptions(method="gradient", rig_clip=3, margin=0.1)


def test_hardest_rigs_keeps_the_costliest_rows_first_and_ranks_a_diverged_rig_last():
    rigs = {"a": jnp.arange(5.0), "b": jnp.arange(10.0).reshape(5, 2)}
    keys = jnp.arange(10, dtype=jnp.uint32).reshape(5, 2)
    costs = np.array([0.2, np.nan, 0.5, 0.2, np.inf])
    kept, kept_keys = T.hardest_rigs(rigs, keys, costs, 3)
    np.testing.assert_array_equal(kept["a"], [2.0, 0.0, 3.0])  # 0.5, then the tie in row order
    np.testing.assert_array_equal(kept["b"], np.asarray(rigs["b"])[[2, 0, 3]])
    np.testing.assert_array_equal(kept_keys, np.asarray(keys)[[2, 0, 3]])


def test_hard_rig_memory_runs_the_kept_rigs_beside_each_minibatch_and_resumes_exactly(tmp_path):
    """``hard_rigs`` M: step i's cost is the mean over its fresh minibatch and the memory's M
    rigs (the first M from their own draw), and the memory after it holds the M of those rows
    costliest at the step's starting gains (``hard_rank`` "cost") or with the longest own
    gradients ("slope"); recomputed here by hand from each rig's own cost and forward-mode
    gradient. The step's gradient is the batch objective's. Cut and resumed from a checkpoint,
    the run makes the same steps as one that ran through."""
    import dataclasses

    key = jax.random.PRNGKey(7)
    kw = dict(key=key, lr=0.2, select_every=0, progress=False)
    for rank in ("cost", "slope"):
        setup = dataclasses.replace(_setup(duration=0.2), hard_rigs=2, hard_rank=rank)
        res = T.tune(setup, steps=3, **kw)
        costs = T.rollout_costs_fn(setup, T.differentiated_config(setup))
        own = jax.jit(
            lambda x, r, k: (
                costs(jnp.broadcast_to(x, (4, x.size)), r, k),
                jax.jacfwd(lambda y: costs(jnp.broadcast_to(y, (4, y.size)), r, k))(x),
            )
        )  # noqa: E731, B023
        hard = T.minibatch(setup, jax.random.fold_in(key, T.HARD_STREAM), 0, 2)
        x = jnp.log(jnp.asarray(T.flat_gains(setup.base_gains, setup.names)))
        plain = jax.jit(jax.value_and_grad(T.batch_cost_fn(setup, T.differentiated_config(setup), perturb=True)))
        kept_other = False  # the two ranks kept different rigs at some step
        for i in range(3):
            rigs, keys = T.joined(T.minibatch(setup, key, i), hard)
            each, grads = (np.asarray(a) for a in own(x, rigs, keys))
            assert res.history.cost[i] == pytest.approx(each.mean(), rel=1e-10)
            if i == 0:  # the per-rig step's gradient is the plain batch objective's
                v, g, _, norms = T.value_and_grad_fn(setup)(x, rigs, keys)
                v2, g2 = plain(x, rigs, keys)
                assert float(v) == pytest.approx(float(v2), rel=1e-12)
                np.testing.assert_allclose(np.asarray(g), np.asarray(g2), rtol=1e-9)
                np.testing.assert_allclose(np.asarray(norms), np.linalg.norm(grads, axis=1), rtol=1e-9)
            score = each if rank == "cost" else np.linalg.norm(grads, axis=1)
            rows = np.argsort(-score, kind="stable")[:2]
            kept_other |= set(rows) != set(np.argsort(-each, kind="stable")[:2])
            hard = jax.tree.map(lambda a: a[rows], rigs), keys[rows]  # noqa: B023
            x = jnp.asarray(res.history.log_gains[i])
        assert kept_other == (rank == "slope")  # the slope ranking is not the cost's in disguise
    assert np.ptp(res.history.log_gains[:, 0]) > 0  # it really moved
    setup = dataclasses.replace(_setup(duration=0.2), hard_rigs=2)
    ckpt = tmp_path / "checkpoint.npz"
    full = T.tune(setup, steps=4, **kw)
    T.tune(setup, steps=2, checkpoint=ckpt, checkpoint_every=2, **kw)
    resumed = T.tune(setup, steps=4, checkpoint=ckpt, resume=True, **kw)
    np.testing.assert_allclose(resumed.history.to_array(), full.history.to_array(), rtol=0, atol=1e-12)
    T.tune(_setup(duration=0.2), steps=2, checkpoint=ckpt, checkpoint_every=2, **kw)
    with pytest.raises(CheckpointError, match="no hard-rig memory"):
        T.tune(setup, steps=4, checkpoint=ckpt, resume=True, **kw)


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--hard-rigs", "-1"], "--hard-rigs -1: must be a whole number of rigs in [0, 256]"),
        (
            ["--hard-rigs", "8", "--margin", "0.1"],
            "--hard-rigs ranks each rig's own cost: it does not combine with --margin",
        ),
        (["--method", "cmaes", "--hard-rigs", "8"], "--hard-rigs: a gradient option"),
        (["--hard-rank", "slope"], "--hard-rank ranks the rigs of the --hard-rigs memory: give --hard-rigs M > 0"),
    ],
)
def test_hard_rigs_refusals_name_the_flag_and_exit_2(tmp_path, capsys, flags, message):
    assert main(["tune", *flags, "--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err
