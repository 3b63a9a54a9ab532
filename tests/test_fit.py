"""Fitting the force curve, and the rig-log readers' errors."""

from importlib import resources

import jax
import numpy as np
import pytest

import pamjax as pj
from pamjax.cli import main
from pamjax.logs import LogError, read_force_log, read_timeseries_log
from pamjax.tuning import fit as F

DATASHEET = str(resources.files("pamjax") / "data" / "festo-dmsp20-datasheet.csv")  # shipped with the package
TRUE = {"alpha0": 0.4386, "k": 1.035, "c1": -5729.0, "c2": 16686.0}
EPS, PRESS = np.linspace(0.0, 0.25, 11), np.linspace(0.0, 6e5, 7)


def test_noise_free_synthetic_force_recovered_to_one_percent(rig):
    e, p, f = F.synthetic_force_log(rig, EPS, PRESS)
    r = F.fit_force(e, p, f)
    for k, v in TRUE.items():
        assert abs(r.params[k] / v - 1) < 0.01, (k, r.params[k])
    assert r.report["rms_n"] < 1e-6 and r.report["r2"] > 1 - 1e-12


def test_noisy_synthetic_force_truth_within_three_standard_errors(rig):
    e, p, f = F.synthetic_force_log(rig, EPS, PRESS, noise_n=20.0, key=jax.random.PRNGKey(11))
    r = F.fit_force(e, p, f)
    for k, v in TRUE.items():
        assert abs(r.params[k] - v) < 3 * r.stderr[k], (k, r.params[k], r.stderr[k])
    assert 15.0 < r.report["rms_n"] < 25.0  # the noise level comes back
    assert r.report["heldout_rms_n"] >= r.report["rms_n"]


def test_poly_model_reproduces_a_polynomial_exactly():
    e, p = np.meshgrid(EPS, PRESS, indexing="ij")
    e, p = e.ravel(), p.ravel()
    coef = np.array([10.0, -3000.0, 9000.0, 250.0, -400.0, 100.0])
    q = p / 1e5
    f = coef @ np.stack([np.ones_like(e), e, e**2, q, e * q, e**2 * q])
    r = F.fit_force(e, p, f, model="poly")
    np.testing.assert_allclose(list(r.params.values()), coef, rtol=1e-8, atol=1e-6)


def test_huber_resists_outliers(rig):
    e, p, f = F.synthetic_force_log(rig, EPS, PRESS, noise_n=5.0, key=jax.random.PRNGKey(2))
    f = f.copy()
    f[[3, 20, 41]] += 2000.0  # three gross outliers
    plain = F.fit_force(e, p, f)
    robust = F.fit_force(e, p, f, huber=15.0)
    err = lambda r: max(abs(r.params[k] / v - 1) for k, v in TRUE.items())
    assert err(robust) < 0.02 < err(plain)


def test_real_datasheet_fits(tmp_path, capsys):
    out = tmp_path / "fit"
    assert main(["fit", "force", DATASHEET, "--nominal-diameter", "0.02", "--out", str(out)]) == 0
    import json

    r = json.loads((out / "fit.json").read_text())
    assert set(r) >= {"model", "params", "stderr", "rms_n", "r2", "heldout_rms_n", "n"}
    assert r["n"] == 58 and r["r2"] > 0.95 and r["converged"]
    # restricted to the model's range 0 ≤ ε ≤ 0.25 the fit is far better: the stretched points
    # follow a steeper elastic force than c1 ε + c2 ε² can
    out2 = tmp_path / "fit2"
    assert (
        main(["fit", "force", DATASHEET, "--nominal-diameter", "0.02", "--contraction-range", "0,0.25", "--out", str(out2)]) == 0
    )
    r2 = json.loads((out2 / "fit.json").read_text())
    assert r2["n"] == 39 and r2["rms_n"] < 0.5 * r["rms_n"]
    # fit → simulate closes the loop: rig.toml is an override file the other commands accept
    sim = tmp_path / "sim"
    assert (
        main(["simulate", "--controller", "pid", "--duration", "0.2", "--config", str(out2 / "rig.toml"), "--out", str(sim)]) == 0
    )
    # the simulation ran on the fitted muscle: its run record carries the fitted values, and its
    # trajectory is not the nominal rig's
    run = json.loads((sim / "run.json").read_text())
    for name, value in r2["params"].items():
        assert run["overrides"][f"muscle.{name}"] == pytest.approx(value, rel=1e-12), name
    nominal = tmp_path / "nominal"
    assert main(["simulate", "--controller", "pid", "--duration", "0.2", "--out", str(nominal)]) == 0
    fitted_m, nominal_m = (json.loads((d / "metrics.json").read_text()) for d in (sim, nominal))
    assert fitted_m["L2_deg"] != pytest.approx(nominal_m["L2_deg"], rel=1e-6)


def _write(tmp_path, text, name="log.csv"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


FORCE_HEADER = "contraction,pressure_kpa,force_n\n"
GOOD_ROWS = "".join(f"{e},{p},{100 + e * p}\n" for e in (0.0, 0.05, 0.1) for p in (0, 200, 400))


@pytest.mark.parametrize(
    "text, extra, pattern",
    [
        ("pressure_kpa,force_n\n0,1\n", [], "missing column contraction"),
        ("contraction,pressure_kpa\n0,1\n", [], "missing column force_n"),
        ("contraction,force_n\n0,1\n", [], "missing column pressure_kpa"),
        (FORCE_HEADER + "0.1,abc,3\n", [], "line 2: column pressure_kpa: non-numeric value 'abc'"),
        (FORCE_HEADER + "0.1,100,nan\n", [], "line 2: column force_n: NaN or infinite value"),
        ("contraction,pressure_psi,force_n\n0,1,2\n", [], "unknown unit 'psi'"),
        (FORCE_HEADER + "0.1,9000,2\n", [], "line 2: pressure_kpa = 9e+06 Pa is outside the physical range"),
        (FORCE_HEADER + "0.9,100,2\n", [], "line 2: contraction = 0.9 is outside the physical range"),
        (FORCE_HEADER + "0.1,100,2\n0.2,100\n", [], "line 3: 2 cells, expected 3"),
        (FORCE_HEADER + "0.1,100,2\n0.2,200,3\n", [], "2 points cannot determine the 4 parameters"),
        ("length_m,pressure_kpa,force_n\n0.5,100,2\n", [], "length_m needs --nominal-length"),
        ("# comment\n" + GOOD_ROWS, ["--columns", "contraction,pressure_kpa"], "line 2: 3 cells, expected 2"),
        (GOOD_ROWS, ["--columns", "contraction,,force_n"], "expected distinct comma-separated column names"),
    ],
)
def test_bad_force_logs_exit_2_naming_the_problem(tmp_path, capsys, text, extra, pattern):
    log = _write(tmp_path, text)
    out = tmp_path / "out"
    code = main(["fit", "force", log, "--out", str(out), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and pattern in err[0], err
    assert not out.exists()


def test_missing_file_and_headerless_and_npz(tmp_path, capsys):
    assert main(["fit", "force", str(tmp_path / "none.csv"), "--out", str(tmp_path / "o")]) == 2
    assert "none.csv: file not found" in capsys.readouterr().err
    e, p, f = read_force_log(_write(tmp_path, GOOD_ROWS), columns="contraction,pressure_kpa,force_n")
    assert e.size == 9 and p.max() == 4e5
    np.savez(tmp_path / "bad.npz", contraction=np.array([0.0, np.nan]), pressure_kpa=np.zeros(2), force_n=np.zeros(2))
    with pytest.raises(LogError, match="array contraction: NaN or infinite value at index 1"):
        read_force_log(str(tmp_path / "bad.npz"))
    np.savez(tmp_path / "good.npz", length_m=np.array([0.6, 0.57]), pressure_bar=np.array([1.0, 2.0]), force_n=np.ones(2))
    e, p, _ = read_force_log(str(tmp_path / "good.npz"), nominal_length=0.6)
    np.testing.assert_allclose(e, [0.0, 0.05])
    np.testing.assert_allclose(p, [1e5, 2e5])


TS_HEADER = "t_s,l1_m,l2_m,l3_m,p1_kpa,p2_kpa,p3_kpa,u1,u2,u3\n"


@pytest.mark.parametrize(
    "rows, pattern",
    [
        ("0,0.05,0.05,0.05,300,300,300,0,0,0\n0,0.05,0.05,0.05,300,300,300,0,0,0\n", "line 3: duplicated time"),
        ("0.1,0.05,0.05,0.05,300,300,300,0,0,0\n0.05,0.05,0.05,0.05,300,300,300,0,0,0\n", "line 3: non-increasing time"),
        ("0,0.05,0.05,0.05,300,300,300,0,1.5,0\n0.1,0.05,0.05,0.05,300,300,300,0,0,0\n", "line 2: u2 = 1.5"),
        ("0,0.05,0.05,0.05,300,-300,300,0,0,0\n0.1,0.05,0.05,0.05,300,300,300,0,0,0\n", "p2_kpa = -300000 Pa"),
        ("0,0.05,0.05,0.05,300,300,300,0,0,0\n", "needs at least two samples"),
    ],
)
def test_bad_timeseries_logs(tmp_path, rows, pattern):
    with pytest.raises(LogError) as e:
        read_timeseries_log(_write(tmp_path, TS_HEADER + rows))
    assert pattern in str(e.value), str(e.value)


def test_timeseries_reads_what_simulate_writes(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "--controller", "open-loop", "--duration", "0.2", "--out", str(out)]) == 0
    log = read_timeseries_log(str(out / "trace.csv"))
    assert log["p"].shape == (40, 3) and np.all(np.diff(log["t"]) > 0)
    np.testing.assert_allclose(log["p"][0], 3e5)


# ---- volume ------------------------------------------------------------------------------------

VOL_TRUE = {"muscle.volume_scale": 1.15, "muscle.volume_curvature": 2.0, "muscle.dead_volume": 8e-5}


@pytest.mark.parametrize("moving", [True, False])
def test_noise_free_volume_recovered_to_one_percent(moving):
    true = pj.with_overrides(pj.nominal_rig(), VOL_TRUE)
    log = F.synthetic_volume_log(true, duration=4.0, moving=moving, key=jax.random.PRNGKey(0))
    assert not log["diverged"]
    r = F.fit_volume(log, pj.nominal_rig())
    for k, v in VOL_TRUE.items():
        assert abs(r.params[k] / v - 1) < 0.01, (k, r.params[k])


def test_noisy_volume_truth_within_three_standard_errors():
    true = pj.with_overrides(pj.nominal_rig(), VOL_TRUE)
    log = F.synthetic_volume_log(true, duration=4.0, pressure_noise=500.0, key=jax.random.PRNGKey(5))
    r = F.fit_volume(log, pj.nominal_rig())
    for k, v in VOL_TRUE.items():
        assert abs(r.params[k] - v) < 3 * r.stderr[k], (k, r.params[k], r.stderr[k])
    assert r.report["converged"]
    # three correlated volume parameters from a 4 s log are loosely determined; with the curvature
    # known, the scale is pinned down and still honest
    known = pj.with_overrides(pj.nominal_rig(), {"muscle.volume_curvature": 2.0})
    r2 = F.fit_volume(log, known, free=("muscle.volume_scale", "muscle.dead_volume"))
    for k in r2.params:
        assert abs(r2.params[k] - VOL_TRUE[k]) < 3 * r2.stderr[k], (k, r2.params[k], r2.stderr[k])
    assert r2.stderr["muscle.volume_scale"] < 0.05 < r.stderr["muscle.volume_scale"]
    assert 0.3 < r.report["rms_kpa"] < 1.0  # about the noise level


def test_volume_round_trip_through_simulate_and_the_log(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert (
        main(["simulate", "--controller", "open-loop", "--duration", "3", "--set", "muscle.volume_scale=1.15", "--out", str(sim)])
        == 0
    )
    out = tmp_path / "fit"
    assert main(["fit", "volume", str(sim / "trace.csv"), "--out", str(out)]) == 0
    import json

    r = json.loads((out / "fit.json").read_text())
    assert abs(r["params"]["muscle.volume_scale"] / 1.15 - 1) < 0.03
    assert {"rms_kpa", "heldout_rms_kpa", "n", "stderr"} <= set(r)
    assert "volume_scale = 1.15" in (out / "rig.toml").read_text()[:400] or "volume_scale = 1.1" in (out / "rig.toml").read_text()


def test_volume_fit_errors(tmp_path, capsys):
    log = _write(tmp_path, TS_HEADER + "".join(f"{t},0.05,0.05,0.05,300,300,300,0,0,0\n" for t in (0, 0.005, 0.012, 0.02)))
    code = main(["fit", "volume", log, "--out", str(tmp_path / "o"), "--segment", "2"])
    assert code == 2 and "not uniform" in capsys.readouterr().err
    log = _write(tmp_path, TS_HEADER + "".join(f"{k * 0.005},0.05,0.05,0.05,300,300,300,0,0,0\n" for k in range(30)), "b.csv")
    code = main(["fit", "volume", log, "--out", str(tmp_path / "o"), "--free", "muscle.alpha0"])
    assert code == 2 and "cannot fit 'muscle.alpha0'" in capsys.readouterr().err
    code = main(["fit", "volume", log, "--out", str(tmp_path / "o"), "--segment", "40"])
    assert code == 2 and "one segment needs 41" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
