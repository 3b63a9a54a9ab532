"""Per-muscle gains: the POARC's three SISO loops each with their own gains (tune --per-muscle)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pamjax as pj
from pamjax import inputs
from pamjax.cli import main

NAMES = ("k", "kc", "k2", "k3", "gamma2", "gamma3")


def test_equal_per_muscle_gains_are_the_shared_gains():
    """Broadcast to one value per muscle, the loop is the same to rounding; one muscle's own gain changes it."""
    g = pj.default_poarc_gains()
    per = inputs.per_muscle_gains(g, NAMES, g)
    assert per.k.shape == (3,) and per.gamma2.shape == (3, 2)
    run = lambda gains: pj.simulate(
        pj.POARC(), gains, pj.nominal_rig(), pj.paper_sine(), duration=0.5, model="nominal", key=jax.random.PRNGKey(0)
    )
    a, b = run(g), run(per)
    np.testing.assert_allclose(b.theta, a.theta, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(b.u, a.u, rtol=1e-9, atol=1e-12)
    c = run(dataclasses.replace(per, k2=jnp.array([60.0, 90.0, 40.0])))
    assert float(jnp.max(jnp.abs(c.theta - a.theta))) > 1e-6 and not bool(c.diverged)
    with pytest.raises(pj.InputError, match="--per-muscle: the smc controller has no per-muscle gains"):
        inputs.per_muscle_gains(pj.default_smc_gains(), ("k",), pj.default_smc_gains(), "smc")


def test_gains_json_with_one_value_per_muscle_loads_everywhere():
    g = pj.default_poarc_gains()
    loaded = inputs.apply_gain_overrides(g, {"k2": [50.0, 60.0, 70.0], "gamma2": [1, 2, 3, 4, 5, 6]})
    assert loaded.k2.tolist() == [50.0, 60.0, 70.0] and loaded.gamma2.shape == (3, 2)
    with pytest.raises(pj.InputError, match=r"gains.k2: expected 1 value\(s\), shape \(\), or 3 \(one set per muscle\)"):
        inputs.apply_gain_overrides(g, {"k2": [1.0, 2.0]})
    with pytest.raises(pj.InputError, match="gains.k2 = .* is outside the allowed range"):
        inputs.apply_gain_overrides(g, {"k2": [50.0, -1.0, 70.0]})


def test_tune_per_muscle_writes_15_gains_that_simulate_loads(tmp_path, capsys):
    out = tmp_path / "t"
    argv = ["tune", "--method", "cmaes", "--steps", "2", "--popsize", "4", "--batch", "1", "--duration", "0.2"]
    argv += ["--validate", "1", "--no-paper-check", "--tune", "k,kc,k2,k3,gamma3", "--per-muscle", "--out", str(out)]
    assert main(argv) == 0, capsys.readouterr().err
    gains = json.loads((out / "gains.json").read_text())["gains"]
    for n in ("k", "kc", "k2", "k3", "gamma3"):
        assert len(gains[n]) == 3, n
    tuned = np.array([gains[n] for n in ("k", "kc", "k2", "k3", "gamma3")])
    assert np.ptp(tuned, axis=1).max() > 0  # the muscles got their own values
    with open(out / "history.csv") as fh:
        assert len(fh.readline().split(",")) == 3 + 15 + 1  # step, cost, |∇|, 15 gains, selection
    assert main(["simulate", "--duration", "0.2", "--config", str(out / "gains.json"), "--out", str(tmp_path / "s")]) == 0
