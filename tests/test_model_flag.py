"""--model: the controller's model is the one the flags say, the same for simulate, sweep and tune."""

import importlib
import json

import jax
import pytest

import pamjax as pj
from pamjax import inputs
from pamjax.cli import main

sim_module = importlib.import_module("pamjax.simulate")  # the module (pamjax.simulate is also the function)
FITTED_ALPHA0 = 0.45  # a "fitted" braid angle, far from the nominal 0.4386 rad


@pytest.fixture
def models_seen(monkeypatch):
    """The braid angle of every controller model that reaches a rollout (None where it is traced)."""
    seen = []
    original = sim_module._rollout

    def spy(controller, config, steps, gains, rig, model, *rest):
        a = model.muscle.alpha0
        seen.append(None if isinstance(a, jax.core.Tracer) else float(a))
        return original(controller, config, steps, gains, rig, model, *rest)

    monkeypatch.setattr(sim_module, "_rollout", spy)
    return seen


def _commands(tmp_path, extra):
    short = ["--duration", "0.1"]
    return {
        "simulate": ["simulate", *short, *extra, "--out", str(tmp_path / "simulate")],
        "sweep": ["sweep", "--n", "2", "--chunk", "2", *short, *extra, "--out", str(tmp_path / "sweep")],
        "tune": [
            "tune", "--method", "cmaes", "--steps", "1", "--popsize", "2", "--batch", "1", "--validate", "1",
            "--no-paper-check", *short, *extra, "--out", str(tmp_path / "tune"),
        ],
    }  # fmt: skip


@pytest.mark.parametrize("which", ["file", "default"])
def test_simulate_sweep_and_tune_give_the_controller_the_same_model(tmp_path, models_seen, which):
    cfg = tmp_path / "fitted.toml"
    cfg.write_text(f"[muscle]\nalpha0 = {FITTED_ALPHA0}\n[gains]\nk = 25.0\n")
    extra = ["--model", str(cfg)] if which == "file" else ["--set", f"muscle.alpha0={FITTED_ALPHA0}"]
    want = FITTED_ALPHA0 if which == "file" else float(pj.nominal_rig().muscle.alpha0)
    for name, argv in _commands(tmp_path, extra).items():
        models_seen.clear()
        assert main(argv) == 0, name
        assert models_seen and all(a == pytest.approx(want, abs=0) for a in models_seen), (name, models_seen)
        record = json.loads((tmp_path / name / "run.json").read_text())
        assert record["model"] == (str(cfg) if which == "file" else "nominal"), name
        if which == "file":  # the file's rig values, not its gains
            assert record["model_values"] == {"muscle.alpha0": FITTED_ALPHA0}


def test_model_words_and_bad_files(tmp_path):
    assert inputs.controller_model(None).model == "nominal"
    assert inputs.controller_model(None, mismatch=False).model == "matched"
    rig = pj.realistic_rig()
    assert sim_module.controller_model("matched", rig) is rig
    assert pj.params.to_table(sim_module.controller_model("nominal", rig)) == pj.params.to_table(pj.nominal_rig())
    only_gains = tmp_path / "g.toml"
    only_gains.write_text("[gains]\nk = 3.0\n")
    for text, pattern in (
        ("nope", "not nominal, matched or an existing rig config file"),
        (str(only_gains), "holds no rig parameter"),
    ):
        with pytest.raises(pj.InputError, match=pattern):
            inputs.controller_model(text)
    bad = tmp_path / "bad.toml"
    bad.write_text("[muscle]\nalpha0 = 7.0\n")
    with pytest.raises(pj.InputError, match=r"--model .*bad.toml: muscle.alpha0 = 7.0 is outside the allowed range"):
        inputs.controller_model(str(bad))
