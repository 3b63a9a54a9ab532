"""experiments/tail_judge.py's pieces that need no tuning run: the rig-by-rig comparison, the
refusal of a folder that is not a finished run, and a run's problem rebuilt from its report."""

import json

import numpy as np
import pytest

from experiments import tail_judge as J


def test_against_compares_rig_by_rig_and_counts_each_ones_tails():
    own = np.array([1.0, 1.0, 2.0, 1.0, 50.0, 1.0, 1.0, 1.0, 1.0, 1.0, 30.0])
    other = np.array([1.0, 1.0, 2.0, 1.0, 1.5, 1.0, 1.0, 1.0, 1.0, 20.0, 40.0])
    c = J.against(own, other)
    assert c["ratio_median"] == 1.0 and c["ratio_min"] == pytest.approx(0.03) and c["ratio_max"] == pytest.approx(20.0)
    # the median of both is 1.0, so a tail is a rig above 10: own has rigs 4 and 10, other 9 and 10
    assert (c["tails_own"], c["tails_other"], c["tails_both"]) == (2, 2, 1)


def test_a_folder_that_is_not_a_finished_run_is_refused_with_exit_code_2(tmp_path, capsys):
    assert J.main([str(tmp_path), "--out", str(tmp_path / "j")]) == 2
    assert "not a finished pamjax tune folder (no report.json, gains.json)" in capsys.readouterr().err
    assert J.main([str(tmp_path), "--rigs", "1", "--out", str(tmp_path / "j")]) == 2


def _report(tmp_path, overrides):
    from pamjax.cli_parser import build_parser

    settings = vars(build_parser().parse_args(["tune", "--out", str(tmp_path), "--seed", "7"]))
    run = tmp_path / "run"
    run.mkdir(parents=True)
    meta = {"seed": 7, "settings": settings, "overrides": overrides, "model": "nominal"}
    (run / "report.json").write_text(json.dumps({"run": meta}))
    return run


def test_a_run_started_from_other_gains_is_rebuilt_with_them_and_a_rig_override_refused(tmp_path, capsys):
    # the record keeps arrays as their repr, "[a, b]"
    run = _report(tmp_path, {"gains.k": 120.0, "gains.gamma2": "[20.0, 3000000.0]"})
    problem, seed = J.problem_of(run)
    gains = problem.setup.base_gains
    assert seed == 7 and float(gains.k) == 120.0 and np.allclose(gains.gamma2, [20.0, 3e6])
    with pytest.raises(SystemExit) as e:
        J.problem_of(_report(tmp_path / "b", {"muscle.k": 1.1}))
    assert e.value.code == 2 and "without rig or sim overrides" in capsys.readouterr().err
