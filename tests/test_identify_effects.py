"""fit rig frees an unmodelled effect and shoots the extended plant (a file of its own for the slow
suite's balance over the two workers)."""

import jax
import pytest

import pamjax as pj
from pamjax.tuning import identify as I

Z_MAX = 3.0  # the fitted value within this many standard errors of the truth


@pytest.mark.slow
def test_fit_rig_finds_the_braid_hysteresis_it_is_given_to_free():
    """A nominal rig with 10 % hysteresis: freeing hysteresis.fraction makes the fit shoot the plant
    with the effect (the braid state of each window a nuisance) and recover it; the adequacy
    verdict then says the model explains the log (a fit that cannot free η says it does not:
    test_identify_wrong_form.py shows the verdict on a model of the wrong form)."""
    true = pj.realistic_rig(["hysteresis"])
    log = I.synthetic_rig_log(true, duration=3.0, key=jax.random.PRNGKey(2))
    res = I.identify(log, pj.nominal_rig(), free=("hysteresis.fraction",), window_s=0.5, progress=False)
    assert res.report["plant"].startswith("with the unmodelled effects")
    eta, se = res.report["params"]["hysteresis.fraction"], res.report["stderr"]["hysteresis.fraction"]
    assert abs(eta - 0.10) <= Z_MAX * se and se < 0.01, (eta, se)
    assert res.report["adequacy"]["adequate"], res.report["adequacy"]
    assert res.report["rms"]["theta_deg"] < 0.2 * res.report["nominal"]["theta_deg"]  # the starting rig (η = 0) is far off
