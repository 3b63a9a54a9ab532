"""The typed results the command line writes, used from Python: a sweep study with diverging
samples (their cause and time reach the result and samples.csv), one simulation, the fit verdict
and the one input-error base class."""

import csv

import jax.numpy as jnp
import numpy as np
import pytest

import pamjax as pj
from pamjax import errors, inputs
from pamjax import uncertainty as unc
from pamjax.metrics import DIVERGENCE_CAUSES
from pamjax.simulate import DIVERGED_POSTURE
from pamjax.studies import simulation, sweep_study


def _toppling_set():
    # 600 kg at com_z = 0.3 m topples: the posture limit is passed (docs/model.md), the 7 kg rigs track
    return unc.parse_set({"param": [{"path": "body.mass", "dist": "choice", "values": [7.0, 600.0]}]})


def test_sweep_study_reports_why_and_when_samples_diverged(key, tmp_path):
    base = pj.with_overrides(pj.nominal_rig(), {"body.com_z": 0.3})
    uset = _toppling_set()
    step = pj.SmoothStep(jnp.zeros(2), jnp.deg2rad(jnp.array([1.5, -2.0])), 0.05, 0.3)  # a step within the second
    res = sweep_study(pj.PID(), pj.default_pid_gains(), uset, step, n=6, key=key, duration=1.0, chunk=3, base=base)
    heavy = res.values[:, 0] == 600.0
    assert 0 < heavy.sum() < 6
    np.testing.assert_array_equal(res.diverged, heavy)
    np.testing.assert_array_equal(res.diverged_cause, np.where(heavy, DIVERGED_POSTURE, 0))
    assert np.all(np.isfinite(res.diverged_time_s[heavy])) and np.all(res.diverged_time_s[heavy] <= 1.0)
    assert np.all(np.isinf(res.diverged_time_s[~heavy]))
    assert res.summary["n_diverged"] == int(heavy.sum())
    names = res.write(tmp_path)
    assert {"samples.csv", "summary.json"} <= set(names)
    with open(tmp_path / "samples.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["diverged_cause"] for r in rows] == [DIVERGENCE_CAUSES[DIVERGED_POSTURE] if h else "none" for h in heavy]
    np.testing.assert_allclose([float(r["diverged_time_s"]) for r in rows], res.diverged_time_s)


def test_simulation_result_equals_simulate_and_gives_the_controller_the_nominal_model(key):
    """On a rig that is not the nominal one, the study's default ``model="nominal"`` is simulate
    with the nominal rig as the controller's model — not with the true rig (``matched``)."""
    rig = pj.with_overrides(pj.nominal_rig(), {"body.mass": 9.5, "muscle.friction_viscous": 60.0})
    config = pj.SimConfig()
    args = (pj.POARC(), pj.default_poarc_gains(), rig, pj.paper_sine())
    res = simulation(*args, duration=0.5, config=config, key=key)
    l2 = lambda model: np.asarray(  # noqa: E731
        pj.compute_metrics(pj.simulate(*args, duration=0.5, model=model, config=config, key=key), rig, 5e-3)["L2_deg"]
    )
    np.testing.assert_allclose(res.metrics["L2_deg"], l2(pj.nominal_rig()), rtol=1e-12)
    assert not np.allclose(res.metrics["L2_deg"], l2(rig), rtol=1e-6)  # the matched model differs
    assert res.metrics["diverged_cause"] == "none"


def test_every_input_error_is_one_class():
    from pamjax.distributed import ClusterError
    from pamjax.logs import LogError
    from pamjax.outdir import OutDirError
    from pamjax.tuning.fit import FitError
    from pamjax.tuning.identify import IdentifyError

    for cls in (pj.ParameterError, LogError, OutDirError, errors.CheckpointError, ClusterError, FitError, IdentifyError):
        assert issubclass(cls, errors.InputError), cls
    with pytest.raises(errors.InputError, match=r"gains.k = .*outside the allowed range"):
        inputs.apply_gain_overrides(pj.default_poarc_gains(), {"k": -1.0})
    with pytest.raises(errors.InputError, match="--lr -1"):
        from pamjax.tuning.session import TuneOptions

        TuneOptions(lr=-1.0)


def test_fit_verdict_exit_codes():
    from pamjax.tuning.jobs import FitReport

    ok = FitReport("force", {"converged": True, "at_bounds": []}, (), None, lambda p: None)
    bad = FitReport("force", {"converged": False, "at_bounds": ["muscle.alpha0"]}, (), None, lambda p: None)
    assert ok.verdict(False) == (0, None)
    code, warning = bad.verdict(False)
    assert code == 3 and "did not converge" in warning and "muscle.alpha0" in warning
    assert bad.verdict(True)[0] == 0


def test_run_json_records_the_invocation(tmp_path):
    from pamjax.cli import main

    argv = ["simulate", "--duration", "0.2", "--set", "gains.k=30", "--seed", "3", "--out", str(tmp_path / "o")]
    assert main(argv) == 0
    import json

    run = json.loads((tmp_path / "o" / "run.json").read_text())
    assert run["argv"] == ["pamjax", *argv] and run["seed"] == 3 and run["set"] == ["gains.k=30"]
    assert run["overrides"] == {"gains.k": "30"} or run["overrides"] == {"gains.k": 30}
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["run"]["seed"] == 3 and m["run"]["settings"]["duration"] == 0.2


def test_one_enumeration_names_and_explains_every_divergence_code():
    from pamjax.divergence import MESSAGES, Divergence

    assert DIVERGENCE_CAUSES == tuple(c.label for c in Divergence) == ("none", "nan", "pressure", "posture")
    assert int(Divergence.POSTURE) == DIVERGED_POSTURE and set(MESSAGES) == set(Divergence)
    assert "posture_limit" in Divergence.POSTURE.message and pj.Divergence is Divergence
