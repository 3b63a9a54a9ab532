"""`pamjax fit rig` feeding simulate, sweep and tune (a file of its own so the slow suite can run it
on the other worker than the round trips of test_identify.py: pytest-xdist deals out whole files)."""

import json

import jax
import pytest
from test_identify import Z_MAX

import pamjax as pj
from pamjax import logs
from pamjax.cli import main
from pamjax.tuning import identify as I


@pytest.mark.slow
def test_fit_rig_command_feeds_simulate_sweep_and_tune(tmp_path, capsys):
    # only the two freed parameters differ from the starting rig, so a short log identifies them
    true = pj.with_overrides(pj.nominal_rig(), {"muscle.volume_scale": 1.2, "muscle.friction_viscous": 375.0})
    log = I.synthetic_rig_log(true, duration=4.0, key=jax.random.PRNGKey(2))
    logs.write_rig_log(tmp_path / "log.csv", log, comment="synthetic identification run")
    out = tmp_path / "fit"
    code = main(
        [
            "fit",
            "rig",
            str(tmp_path / "log.csv"),
            "--free",
            "muscle.volume_scale,muscle.friction_viscous",
            "--window",
            "0.5",
            "--quiet",
            "--out",
            str(out),
        ]
    )
    assert code == 0, capsys.readouterr().err
    assert {"fit.json", "rig.toml", "uncertainty.toml", "fit.png"} <= {p.name for p in out.iterdir()}
    rep = json.loads((out / "fit.json").read_text())
    assert {
        "params",
        "stderr",
        "correlation",
        "identifiability",
        "rms",
        "nominal",
        "heldout",
        "n_windows",
        "converged",
        "seconds",
    } <= set(rep)
    for name, truth in (("muscle.volume_scale", 1.2), ("muscle.friction_viscous", 375.0)):
        assert abs(rep["params"][name] - truth) <= Z_MAX * rep["stderr"][name], (name, rep["params"][name])
    cfg, unc = str(out / "rig.toml"), str(out / "uncertainty.toml")
    assert main(["simulate", "--duration", "0.2", "--config", cfg, "--out", str(tmp_path / "sim")]) == 0
    assert (
        main(["sweep", "--n", "2", "--duration", "0.2", "--config", cfg, "--uncertainty", unc, "--out", str(tmp_path / "sweep")])
        == 0
    )
    assert (
        main(
            [
                "tune",
                "--steps",
                "1",
                "--batch",
                "1",
                "--duration",
                "0.2",
                "--validate",
                "1",
                "--no-paper-check",
                "--method",  # CMA-ES: the fitted rig feeds the tuner all the same, without the
                "cmaes",  # minute-long compile of a reverse pass this test does not need
                "--popsize",
                "2",
                "--tune",
                "k",
                "--config",
                cfg,
                "--uncertainty",
                unc,
                "--out",
                str(tmp_path / "tune"),
            ]
        )
        == 0
    )
