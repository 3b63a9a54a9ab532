"""CMA-ES tuning (tuning.cmaes): the same problem as the gradient tuner, one batch per generation."""

import json

import jax
import numpy as np
import pytest

import pamjax as pj
from pamjax.cli import main
from pamjax.tuning import cmaes as CM
from pamjax.tuning import tune as T

pytest.importorskip("cma")
from test_tune import _setup  # noqa: E402


def test_a_generation_is_one_batch_equal_to_its_candidates_one_by_one():
    setup = _setup(duration=0.2)
    rigs, keys = T.minibatch(setup, jax.random.PRNGKey(0), 0)
    x0 = np.log(T.flat_gains(setup.base_gains, setup.names))
    xs = x0 + 0.2 * np.random.default_rng(0).standard_normal((4, x0.size))
    batched = np.asarray(T.population_cost_fn(setup, CM.EXACT)(xs, rigs, keys))
    one = jax.jit(T.batch_cost_fn(setup, CM.EXACT))
    np.testing.assert_allclose(batched, [float(one(x, rigs, keys)) for x in xs], rtol=1e-12)
    assert np.ptp(batched) > 0


def test_cmaes_lowers_the_cost_and_resumes_to_the_same_gains(tmp_path):
    setup = _setup(duration=0.2)
    key = jax.random.PRNGKey(4)
    full = CM.tune_cmaes(setup, key=key, steps=6, popsize=4, progress=False)
    ckpt = tmp_path / "checkpoint-cmaes.npz"
    CM.tune_cmaes(setup, key=key, steps=3, popsize=4, checkpoint=ckpt, checkpoint_every=3, progress=False)
    resumed = CM.tune_cmaes(setup, key=key, steps=6, popsize=4, checkpoint=ckpt, resume=True, progress=False)
    np.testing.assert_array_equal(full.log_gains, resumed.log_gains)
    assert list(resumed.history.step) == list(range(6)) and full.n_rollouts == 6 * 4 * 2
    # the mean moved away from the start, inside the box
    x0 = np.log(T.flat_gains(setup.base_gains, setup.names))
    assert np.all(full.log_gains >= full.lo) and np.all(full.log_gains <= full.hi)
    assert np.max(np.abs(full.log_gains - x0)) > 1e-3
    # and the cost fell: the final mean against the start on 8 rigs the run never drew, exact path
    rigs, keys = T.minibatch(setup, jax.random.fold_in(key, 999), 0, 8)
    cost = jax.jit(T.batch_cost_fn(setup, CM.EXACT))
    assert float(cost(full.log_gains, rigs, keys)) < 0.9 * float(cost(x0, rigs, keys))
    with pytest.raises(ValueError, match="another --seed"):
        CM.tune_cmaes(setup, key=jax.random.PRNGKey(5), steps=6, popsize=4, checkpoint=ckpt, resume=True, progress=False)
    # the checkpoint is numbers only; one whose told values were altered does not replay to its
    # own mean, and is refused rather than continued from a strategy it does not describe
    with np.load(ckpt, allow_pickle=False) as z:
        state = {k: z[k] for k in z.files}
    assert state["told"].shape == (6, 4)  # the resumed run's, written at its end
    np.savez(ckpt, **{**state, "told": state["told"][:, ::-1].copy()})
    with pytest.raises(ValueError, match="does not reproduce its strategy"):
        CM.tune_cmaes(setup, key=key, steps=6, popsize=4, checkpoint=ckpt, resume=True, progress=False)


def test_budget_counts_optimisation_time_only():
    """A tiny budget: exactly one generation/step, and the compile time is reported apart."""
    setup = _setup(duration=0.2)
    key = jax.random.PRNGKey(1)
    for res in (
        CM.tune_cmaes(setup, key=key, budget_s=1e-9, popsize=4, progress=False),
        T.tune(setup, steps=None, key=key, budget_s=1e-9, progress=False),
    ):
        assert res.steps_done == 1 and len(res.times) == 1 and res.compile_s >= 0
    capped = T.tune(setup, steps=3, key=key, budget_s=1e6, progress=False)  # steps end it first
    assert capped.steps_done == 3 and list(capped.times) == sorted(capped.times)


def test_tune_command_with_cmaes(tmp_path, capsys):
    out = tmp_path / "c"
    argv = [
        "tune",
        "--method",
        "cmaes",
        "--controller",
        "pid",
        "--tune",
        "kp,kd",
        "--steps",
        "2",
        "--popsize",
        "4",
        "--batch",
        "2",
        "--duration",
        "0.3",
        "--reference",
        "step",
        "--validate",
        "2",
        "--no-paper-check",
        "--out",
        str(out),
    ]
    assert main(argv) == 0, capsys.readouterr().err
    rep = json.loads((out / "report.json").read_text())
    assert rep["method"] == "cmaes" and rep["n_rollouts"] == 2 * 4 * 2 and rep["steps_done"] == 2
    assert rep["selected"] == "final (CMA-ES mean)" and np.isfinite(rep["after"]["cost"])
    assert (out / "checkpoint-cmaes.npz").exists() and not (out / "checkpoint.npz").exists()
    assert rep["run"]["settings"]["method"] == "cmaes"


def test_auto_method_runs_cmaes_for_the_held_beta3_at_shared_gains_unless_a_gradient_option_is_given():
    from pamjax.tuning.session import TuneOptions

    # under poarc-aw CMA-ES won the six-gain race (docs/results.md, "Conditional integration")
    aw = TuneOptions(budget_s=60, controller="poarc-aw")
    assert aw.method == "cmaes" and aw.checkpoint_name == "checkpoint-cmaes.npz" and aw.select_every == 0
    # a gradient option asks for the gradient, which auto then runs rather than refuses
    for asked in (
        dict(lr_factor="gamma3=3"),
        dict(outlier_skip=0),
        dict(window=2.5),
        dict(check_grad=True),
        dict(select_every=5),
    ):
        assert TuneOptions(budget_s=60, controller="poarc-aw", **asked).method == "gradient", asked
    assert TuneOptions(budget_s=60, controller="poarc").method == "gradient"
    assert TuneOptions(budget_s=60, controller="poarc-aw", method="gradient").method == "gradient"
    assert TuneOptions(budget_s=90, controller="poarc-aw", per_muscle=True).method == "gradient"


def test_auto_method_is_the_gradient_at_six_gains_cmaes_per_muscle_and_the_step_is_cosine():
    from pamjax.errors import UsageError
    from pamjax.tuning.session import DEFAULT_CLIP_MEDIAN, DEFAULT_LR, TuneOptions

    # the races: level with CMA-ES at six gains (the gradient), behind it on fresh seeds at fifteen
    # per-muscle numbers (CMA-ES), unless a gradient option asks for the gradient
    for opts in (dict(), dict(budget_s=60), dict(steps=5)):
        assert TuneOptions(**opts).method == "gradient" and TuneOptions(**opts).checkpoint_name == "checkpoint.npz", opts
    for opts in (dict(budget_s=90, per_muscle=True), dict(steps=5, per_muscle=True)):
        assert TuneOptions(**opts).method == "cmaes" and TuneOptions(**opts).checkpoint_name == "checkpoint-cmaes.npz", opts
        assert TuneOptions(**opts, batch=24).method == "cmaes"  # --batch is both methods' option
        assert TuneOptions(**opts, hard_rigs=8).method == "gradient"
    assert TuneOptions(budget_s=60, per_muscle=True, method="cmaes").method == "cmaes"
    assert TuneOptions(budget_s=60, method="cmaes").checkpoint_name == "checkpoint-cmaes.npz"
    g = TuneOptions(method="gradient")
    assert g.lr == DEFAULT_LR == 0.1 and g.clip_median == DEFAULT_CLIP_MEDIAN == 1.0
    # one step for every gain and the skip at 100× unless asked (their race: docs/results.md)
    assert g.lr_factors == {} and g.outlier_skip == 100.0 and TuneOptions(outlier_skip=0).outlier_skip == 0
    assert TuneOptions(lr_factor="k=2, gamma3=1").lr_factors == {"k": 2.0, "gamma3": 1.0}
    assert TuneOptions(lr_factor="gamma3=3", tune="k,gamma3").lr_factors == {"gamma3": 3.0}
    assert TuneOptions().mode == "auto" and TuneOptions().schedule == "cosine"
    assert TuneOptions(schedule="constant").schedule == "constant"
    with pytest.raises(UsageError, match="--schedule 'linear': allowed: constant, cosine"):
        TuneOptions(schedule="linear")
    assert TuneOptions().margin == 0.0 and TuneOptions().estimator == "first"
    # the gradient's window: 2.5 s unless given, off (0) where the rollout is not longer, none for CMA-ES
    grad = dict(method="gradient")
    assert TuneOptions(**grad).window == 2.5 and TuneOptions(window=0).window == 0 and TuneOptions(window=4).window == 4
    assert (
        TuneOptions(duration=2.0, **grad).window == 0.0
        and TuneOptions(method="cmaes", budget_s=60, per_muscle=True).window is None
    )
    # the window cuts the whole carry unless asked; only the plant's state with --window-cut plant
    assert TuneOptions(**grad).window_cut == "all" and TuneOptions(window_cut="plant").window_cut == "plant"
    with pytest.raises(UsageError, match="--window-cut 'state': allowed: all, plant"):
        TuneOptions(window_cut="state")
    # the mixed estimator's pairs need a σ: 0.1 unless --smoothing says otherwise
    assert TuneOptions(estimator="mixed").smoothing == 0.1 and TuneOptions(estimator="mixed", smoothing=0.2).smoothing == 0.2
    for flag, option in (
        ("--lr", dict(lr=0.1)),
        ("--mode", dict(mode="forward")),
        ("--schedule", dict(schedule="cosine")),
        ("--margin", dict(margin=0.1)),
        ("--window-cut", dict(window_cut="plant")),
    ):
        with pytest.raises(pj.InputError, match=f"{flag}: a gradient option; --method cmaes does not use gradients"):
            TuneOptions(method="cmaes", budget_s=60, **option)


def test_auto_mode_is_forward_for_few_tuned_numbers_and_reverse_for_many(rig):
    """``--mode auto`` resolves on the count of tuned numbers (per-muscle gains count three each);
    the setup, the settings a checkpoint records and the header carry the mode that runs."""
    from pamjax import inputs
    from pamjax.tuning import session as S

    assert S.gradient_mode("auto", S.FORWARD_MODE_MAX_NUMBERS) == "forward"
    assert S.gradient_mode("auto", S.FORWARD_MODE_MAX_NUMBERS + 1) == "reverse"
    assert S.gradient_mode("reverse", 1) == "reverse" and S.gradient_mode("forward", 99) == "forward"
    for per_muscle, numbers in ((False, 7), (True, 15)):
        tuned = "k,kc,k2,k3,gamma2,gamma3" if not per_muscle else "k,kc,k2,k3,gamma3"
        opts = S.TuneOptions(method="gradient", tune=tuned, per_muscle=per_muscle)
        problem = S.prepare(opts, rig, inputs.Overrides.collect())
        assert T.flat_gains(problem.gains, problem.names).size == numbers
        want = "forward" if numbers <= S.FORWARD_MODE_MAX_NUMBERS else "reverse"
        assert problem.setup.mode == problem.settings["mode"] == want and f"gradient, {want} mode" in problem.header()
