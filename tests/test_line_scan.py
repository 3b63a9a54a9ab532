"""experiments/line_scan.py: the line is straight in log-gain space, its points are the tuner's
own validation, the parts add up, a mismatched pair of runs is refused, and a scan resumes."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from experiments import line_scan as LS
from experiments import tail_judge as J
from pamjax.controllers import FEEDBACK
from pamjax.tuning import session as S
from pamjax.tuning import tune as T


def _run(folder, gains, tune="k,kc,k2,k3,gamma2,gamma3"):
    """A finished run's two files for a short problem (0.3 s of the step): its report's settings
    and its returned gains."""
    from pamjax.cli_parser import build_parser

    args = ["tune", "--out", str(folder), "--seed", "5", "--duration", "0.3", "--reference", "step", "--tune", tune]
    settings = vars(build_parser().parse_args(args))
    folder.mkdir(parents=True)
    meta = {"seed": 5, "settings": settings, "overrides": {}, "model": "nominal"}
    (folder / "report.json").write_text(json.dumps({"run": meta}))
    (folder / "gains.json").write_text(json.dumps(T.gains_to_json(gains)))
    return folder


def _defaults():
    return FEEDBACK["poarc"][1]()


def test_the_scan_is_straight_in_log_gains_and_its_parts_add_up(tmp_path):
    problem, seed = J.problem_of(_run(tmp_path / "a", _defaults()))
    setup = problem.setup
    far = dataclasses.replace(setup.base_gains, k=4.0 * setup.base_gains.k, k3=0.25 * setup.base_gains.k3)
    b = _run(tmp_path / "b", far)
    xa = LS.start_point(b, setup, "start")
    xb = J.log_gains(b, setup, "returned")
    rows = LS.scan(problem, seed, xa, xb, [0.0, 0.5], ("smooth",), rigs=2)
    # the midpoint is the geometric mean of the ends: k doubled, k3 halved, the rest as they were
    mid = dataclasses.replace(setup.base_gains, k=2.0 * setup.base_gains.k, k3=0.5 * setup.base_gains.k3)
    key = jax.random.fold_in(S.heldout_key(seed), LS.LINE_STREAM)
    for row, gains in ((rows[0], setup.base_gains), (rows[1], mid)):
        v = T.validate(setup, gains, key=key, n=2, config=setup.grad_config)
        assert row["smooth"]["mean"] == pytest.approx(v.cost_mean, rel=1e-12)
        p = row["smooth"]
        assert p["tracking_and_pressure"] + p["chattering_penalty"] == pytest.approx(p["mean"], rel=1e-12)
        # pressures stay inside [0, supply] on this short step: no pressure penalty is left over
        assert p["tracking"] > 0 and p["chattering_penalty"] > 0
        assert p["tracking"] == pytest.approx(p["tracking_and_pressure"], rel=1e-9)
    assert rows[0]["smooth"]["mean"] != rows[1]["smooth"]["mean"]
    assert np.allclose(np.exp(0.5 * (xa + xb)), T.flat_gains(mid, setup.names), rtol=1e-12)


def test_runs_of_other_gains_are_refused_and_a_finished_line_is_not_scored_again(tmp_path, capsys, monkeypatch):
    gains = _defaults()
    b = _run(tmp_path / "b", gains)
    other = _run(tmp_path / "other", gains, tune="k,k3")
    assert LS.main(["--to", str(b), "--from", str(other), "--out", str(tmp_path / "o")]) == 2
    assert "the line needs the same gains" in capsys.readouterr().err
    assert LS.main(["--to", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert LS.main(["--to", str(b), "--paths", "rough", "--out", str(tmp_path / "o")]) == 2
    assert "--paths rough" in capsys.readouterr().err

    calls = []

    def fake_scan(problem, seed, xa, xb, ts, paths, rigs, bar=None):
        calls.append(len(ts))
        part = {
            "mean": 2.0,
            "se": 0.1,
            "median": 1.9,
            "n_tail": 0,
            "tracking": 1.0,
            "chattering_penalty": 1.0,
            "tracking_and_pressure": 1.0,
        }
        return [{"t": float(t), **{p: part for p in paths}} for t in ts]

    monkeypatch.setattr(LS, "scan", fake_scan)
    out = tmp_path / "scan"
    argv = ["--to", str(b), "--points", "3", "--rigs", "4", "--out", str(out)]
    assert LS.main(argv) == 0 and calls == [3]
    saved = json.loads((out / "line_scan.json").read_text())
    assert list(saved["lines"]) == ["start"] and len(saved["lines"]["start"]["rows"]) == 3
    assert (out / "line_scan.png").stat().st_size > 0
    assert LS.main(argv) == 0 and calls == [3]  # the line is in the file: not scored again
    more = ["--to", str(b), "--points", "4", "--rigs", "4", "--out", str(out)]
    assert LS.main(more) == 0 and calls == [3, 4]  # other points: scored again
