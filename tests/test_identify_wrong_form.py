"""fit rig on a plant whose force curve is not the model's (a file of its own, so the slow suite can
run it beside the other round trips, on the other worker)."""

import jax
import pytest

import pamjax as pj
from pamjax.tuning import identify as I


@pytest.mark.slow
def test_a_wrong_force_curve_is_flagged_and_the_flexible_model_predicts_better():
    """The plant's muscle force is not Tondu–Lopez (the datasheet's form error, 45 N RMS) and its
    three muscles differ by a few percent. The paper's curve cannot follow it: the adequacy
    verdict says so; the ε⁴ curve with per-muscle gains explains the log better and predicts
    held-out windows open loop from their logged state better than the starting rig.

    A 5 s log, held out on 3 s. Measured margins: the flexible fit's worst channel 0.07 of the
    plain fit's (limit 0.7), its open-loop error 0.11 of the starting rig's (limit 0.7), the
    gains' differences 0.056 and 0.041 (limits 0.02 and 0.01); on 7 s + 4 s the same within 0.01."""
    true = pj.realistic_rig(["force_map"])
    log = I.synthetic_rig_log(true, duration=5.0, key=jax.random.PRNGKey(4))
    val = I.synthetic_rig_log(true, duration=3.0, key=jax.random.PRNGKey(5))
    force = ("muscle.alpha0", "muscle.k", "muscle.c1", "muscle.c2")
    plain = I.identify(log, pj.nominal_rig(), free=force, validate=val, window_s=1.0, progress=False)
    flexible = I.identify(
        log, pj.nominal_rig(), free=force + I.FORCE_MODELS["tondu4"] + I.PER_MUSCLE, validate=val, window_s=1.0, progress=False
    )
    # both fits end on their own criterion, not on the evaluation limit: a tolerance tighter than
    # identify.FIT_FTOL (1e-10) keeps the flexible model creeping to the limit of 60 evaluations
    assert plain.report["converged"] and flexible.report["converged"]
    assert not plain.report["adequacy"]["adequate"], plain.report["adequacy"]
    worst = lambda r: max(c["rms_sigma"] for c in r.report["adequacy"]["channels"].values())  # noqa: E731
    assert worst(flexible) < 0.7 * worst(plain), (worst(flexible), worst(plain))
    ol = flexible.report["heldout"]["open_loop"]
    assert ol["theta_deg"] < 0.7 * ol["start_theta_deg"], ol
    assert ol["theta_deg"] < plain.report["heldout"]["open_loop"]["theta_deg"]
    # the muscles' differences (truth g = +2.5, −3, +1 %; a common gain trades with the curve's scale)
    g = [flexible.report["params"][f"muscle.force_gain_{i}"] for i in (1, 2, 3)]
    assert g[0] - g[1] > 0.02 and g[2] - g[1] > 0.01, g
