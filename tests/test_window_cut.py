"""experiments/window_cut.py: the whole rollout's gradient predicts the cost's central differences,
the cuts change the derivative and not the cost, bad input is refused and a study resumes."""

import json

import numpy as np
import pytest

from experiments import tail_judge as J
from experiments import window_cut as WC
from pamjax.tuning import tune as T


def _run(folder):
    """A finished PID run's files for a short problem: 0.3 s of the paper sinusoid, windows of 0.1 s."""
    from pamjax.cli_parser import build_parser

    args = ["tune", "--out", str(folder), "--seed", "5", "--duration", "0.3", "--reference", "sine"]
    args += ["--controller", "pid", "--tune", "kp,kd", "--window", "0.1"]
    settings = vars(build_parser().parse_args(args))
    folder.mkdir(parents=True)
    meta = {"seed": 5, "settings": settings, "overrides": {}, "model": "nominal"}
    (folder / "report.json").write_text(json.dumps({"run": meta}))
    problem, _ = J.problem_of(folder)
    (folder / "gains.json").write_text(json.dumps(T.gains_to_json(problem.setup.base_gains)))
    with open(folder / "history.csv", "w") as f:
        f.write("step,cost,grad_norm,kp,kd,selection_cost\n0,1.0,1.0,500.0,10.0,nan\n")
    return folder


def test_the_full_gradient_predicts_the_differences_and_the_cuts_change_only_derivatives(tmp_path):
    run = _run(tmp_path / "run")
    problem, seed = J.problem_of(run)
    setup = problem.setup
    assert setup.grad_config.gradient_window == 20  # 0.1 s of 5 ms periods
    x = WC.iterate_of(run, setup, "returned")
    draws = WC.batches(setup, seed, rigs=2, batch=1)
    got = {c: WC.gradient(setup, c, x, draws) for c in WC.CUTS}
    # one cost whatever the cut; the derivative differs once the windows cut something
    assert got["all"]["cost"] == pytest.approx(got["full"]["cost"], rel=1e-12)
    assert got["plant"]["cost"] == pytest.approx(got["full"]["cost"], rel=1e-12)
    g_full = np.asarray(got["full"]["g"])
    for c in ("all", "plant"):
        assert np.linalg.norm(np.asarray(got[c]["g"]) - g_full) > 1e-3 * np.linalg.norm(g_full), c
    # the whole rollout's gradient is the derivative of the cost the differences measure
    (row,) = WC.slopes(setup, x, g_full, (1e-3,), draws)
    assert row["slope"] == pytest.approx(row["predicted"], rel=1e-4)
    assert row["predicted"] == pytest.approx(-np.linalg.norm(g_full), rel=1e-12)
    # a history row's iterate
    assert np.allclose(np.exp(WC.iterate_of(run, setup, "0")), [500.0, 10.0], rtol=1e-12)


def test_bad_input_is_refused_and_a_finished_cut_is_not_computed_again(tmp_path, capsys, monkeypatch):
    run = _run(tmp_path / "run")
    out = str(tmp_path / "o")
    assert WC.main([str(tmp_path / "nothing"), "--out", out]) == 2
    assert WC.main([str(run), "--cuts", "some", "--out", out]) == 2
    assert "--cuts some" in capsys.readouterr().err
    assert WC.main([str(run), "--rigs", "6", "--batch", "4", "--out", out]) == 2
    assert WC.main([str(run), "--h", "0,0.1", "--out", out]) == 2
    assert WC.main([str(run), "--iterate", "7", "--out", out]) == 2
    assert "no step 7" in capsys.readouterr().err

    calls = []

    def fake_gradient(setup, cut, x, draws, bar=None):
        calls.append(cut)
        return {"cost": 1.0, "g": [1.0, 2.0] if cut == "all" else [2.0, 1.0], "se": [0.1, 0.1]}

    fake_slopes = lambda setup, x, g, hs, draws, bar=None: [
        {"h": h, "plus": 1, "minus": 1, "slope": 0.0, "predicted": -1.0} for h in hs
    ]  # noqa: E731
    monkeypatch.setattr(WC, "gradient", fake_gradient)
    monkeypatch.setattr(WC, "slopes", fake_slopes)
    argv = [str(run), "--rigs", "2", "--batch", "1", "--cuts", "all,plant", "--out", out]
    assert WC.main(argv) == 0 and calls == ["all", "plant"]
    saved = json.loads((tmp_path / "o" / "window_cut.json").read_text())
    assert saved["names"] == ["kp", "kd"] and saved["cosines"]["all/plant"] == pytest.approx(0.8)
    assert (tmp_path / "o" / "window_cut.png").stat().st_size > 0
    more = [str(run), "--rigs", "2", "--batch", "1", "--cuts", "all,plant,full", "--out", out]
    assert WC.main(more) == 0 and calls == ["all", "plant", "full"]  # only the new cut
