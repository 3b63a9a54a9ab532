"""The `pamjax` command: bad input is one clear line and exit code 2; good input writes its files."""

import json
import math

import numpy as np
import pytest
from conftest import terminal_sigint

from pamjax.cli import main
from pamjax.logs import TRACE_COLUMNS, read_csv_columns


def _fails(capsys, argv, pattern):
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("pamjax: error:"), err
    assert pattern in err[0], err[0]


@pytest.mark.parametrize(
    "extra, pattern",
    [
        (["--set", "muscle.alpa0=0.4"], "did you mean muscle.alpha0"),
        (["--set", "muscle.alpha0=abc"], "muscle.alpha0: value 'abc' is not a number"),
        (["--set", "muscle.alpha0=7"], "outside the allowed range"),
        (["--set", "gains.kk=1"], "unknown gain 'gains.kk'"),
        (["--set", "sim.substeps=0"], "substeps"),
        (["--duration", "-1"], "--duration -1.0: must be a positive"),
        (["--reference", "no/such/file.csv"], "file not found: no/such/file.csv"),
        (["--config", "no/such.toml"], "file not found: no/such.toml"),
        (["--controller", "lqr"], "invalid choice"),
    ],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, extra, pattern):
    out = tmp_path / "out"
    _fails(capsys, ["simulate", "--out", str(out), "--duration", "0.1", *extra], pattern)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no partial folder either


def test_non_empty_out_needs_force(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("x")
    _fails(capsys, ["simulate", "--out", str(tmp_path), "--duration", "0.1"], "not empty (use --force")
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


def test_bad_toml_key_and_syntax(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[muscle]\nalpha_zero = 0.4\n")
    _fails(capsys, ["simulate", "--out", str(tmp_path / "o"), "--config", str(cfg)], "unknown parameter 'muscle.alpha_zero'")
    cfg.write_text("[muscle\n")
    _fails(capsys, ["simulate", "--out", str(tmp_path / "o"), "--config", str(cfg)], "invalid TOML")
    assert not (tmp_path / "o").exists()


def test_simulate_writes_trace_metrics_and_plot(tmp_path, capsys):
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[body]\nmass = 9.0\n[gains]\nkp = 350.0\n")
    out = tmp_path / "run"
    code = main(
        [
            "simulate",
            "--out",
            str(out),
            "--controller",
            "pid",
            "--duration",
            "0.5",
            "--reference",
            "step",
            "--config",
            str(cfg),
            "--set",
            "gains.kd=7",
            "--seed",
            "3",
        ]
    )
    assert code == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == [".pamjax-outputs.json", "metrics.json", "run.json", "trace.csv", "trace.png"]
    assert json.loads((out / ".pamjax-outputs.json").read_text()) == ["metrics.json", "run.json", "trace.csv", "trace.png"]
    run = json.loads((out / "run.json").read_text())
    assert run["argv"][:2] == ["pamjax", "simulate"] and run["seed"] == 3 and run["command"] == "simulate"
    assert run["overrides"] == {"body.mass": 9.0, "gains.kp": 350.0, "gains.kd": "7"}
    assert run["config_files"][str(cfg)] == cfg.read_text() and run["versions"]["jax"] and run["devices"]
    assert run["started"] <= run["finished"]
    cols = read_csv_columns(out / "trace.csv", TRACE_COLUMNS)
    assert cols["t_s"].size == 100 and np.all(np.diff(cols["t_s"]) > 0)
    assert np.all((cols["p1_kpa"] > 0) & (cols["p1_kpa"] < 700))
    m = json.loads((out / "metrics.json").read_text())
    for key in ("L2_deg", "eM_deg", "eF_deg"):
        assert len(m[key]) == 2 and all(math.isfinite(v) for v in m[key])
    assert m["pressure_rmse_kpa"] is None and m["diverged"] is False
    # the metrics are those of the written trace (csv rounding only)
    for axis, a in enumerate("xy"):
        e = cols[f"theta_{a}_deg"] - cols[f"theta_ref_{a}_deg"]
        np.testing.assert_allclose(m["L2_deg"][axis], np.sqrt(np.mean(e**2)), rtol=1e-6)
        np.testing.assert_allclose(m["eM_deg"][axis], np.max(np.abs(e)), rtol=1e-6)
    assert m["run"]["seed"] == 3 and m["run"]["settings"]["controller"] == "pid"
    assert m["run"]["overrides"]["body.mass"] == 9.0


def test_simulate_runs_the_conditional_integration_variant(tmp_path, capsys):
    """--controller poarc-aw takes the POARC's gains (the same config keys) and is recorded."""
    out = tmp_path / "aw"
    code = main(["simulate", "--out", str(out), "--controller", "poarc-aw", "--duration", "0.3", "--set", "gains.k3=40"])
    assert code == 0, capsys.readouterr().err
    m = json.loads((out / "metrics.json").read_text())
    assert m["run"]["settings"]["controller"] == "poarc-aw" and m["diverged"] is False
    assert all(v < 0.5 for v in m["L2_deg"]), m["L2_deg"]


def test_reference_file_is_read(tmp_path, capsys):
    ref = tmp_path / "ref.csv"
    ref.write_text("# my trajectory\nt_s,theta_x_deg,theta_y_deg\n0,0,0\n0.2,0.5,-0.5\n0.4,1,0\n")
    code = main(["simulate", "--out", str(tmp_path / "o"), "--controller", "pid", "--duration", "0.4", "--reference", str(ref)])
    assert code == 0, capsys.readouterr().err
    cols = read_csv_columns(tmp_path / "o" / "trace.csv", TRACE_COLUMNS)
    np.testing.assert_allclose(cols["theta_ref_x_deg"][40], 0.5, atol=1e-9)  # the knot at t = 0.2 s
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,theta_x_deg,theta_y_deg\n0,0,0\n0.2,x,1\n")
    _fails(
        capsys, ["simulate", "--out", str(tmp_path / "o2"), "--reference", str(bad)], "line 3: column theta_x_deg: non-numeric"
    )


def test_reproduce_quick_end_to_end_and_deterministic(tmp_path, capsys):
    from pamjax import reproduce

    out = tmp_path / "r"
    assert main(["reproduce", "--quick", "--out", str(out), "--seed", "1"]) == 0
    printed = capsys.readouterr().out
    assert "| sine L2[e] x |" in printed
    names = {p.name for p in out.iterdir()}
    assert {
        "metrics.json",
        "report.md",
        "fig2_step.png",
        "fig3_step_estimates.png",
        "fig4_sine.png",
        "fig5_sine_pressures.png",
        "fig6_sine_inputs.png",
        "fig7_smc.png",
        "fig8_dither.png",
    } <= names
    m = json.loads((out / "metrics.json").read_text())
    exp = m["experiments"]
    assert set(exp) == {"step", "sine", "dither"} and set(exp["sine"]) == {"poarc", "arc", "smc"}
    for group in exp.values():
        for metrics in group.values():
            assert all(math.isfinite(v) for v in metrics["L2_deg"] + metrics["eM_deg"] + metrics["eF_deg"])
            assert math.isfinite(metrics["u_tv_per_s"]) and metrics["diverged"] is False
    assert math.isfinite(exp["sine"]["poarc"]["pressure_rmse_kpa"])
    assert "recovery_s" in exp["dither"]["poarc"] and "paper" in m
    assert m["run"]["seed"] == 1 and m["run"]["settings"]["quick"] is True
    # same seed, same numbers (second run in-process, compiled functions reused)
    again = tmp_path / "r2"
    reproduce.run(again.mkdir() or again, quick=True, seed=1, log=lambda *a, **k: None)
    m2 = json.loads((again / "metrics.json").read_text())
    assert m2["experiments"] == m["experiments"]


def test_sweep_command_writes_samples_summary_and_plots(tmp_path, capsys):
    uset = tmp_path / "u.toml"
    uset.write_text(
        '[[param]]\npath = "body.mass"\ndist = "uniform_rel"\nrel = 0.2\nwhy = "payload"\n'
        '[[param]]\npath = "valve.t_on"\ndist = "uniform"\nlo = 0.8e-3\nhi = 1.2e-3\n'
    )
    out = tmp_path / "s"
    argv = [
        "sweep",
        "--n",
        "6",
        "--chunk",
        "3",
        "--duration",
        "0.4",
        "--controller",
        "pid",
        "--reference",
        "step",
        "--uncertainty",
        str(uset),
        "--spec",
        "L2_deg<=0.3",
        "--out",
        str(out),
    ]
    assert main(argv) == 0, capsys.readouterr().err
    names = {p.name for p in out.iterdir()}
    assert {"samples.csv", "summary.json", "histograms.png", "metric_vs_params.png", "sensitivity_ranking.png"} <= names
    s = json.loads((out / "summary.json").read_text())
    assert s["n"] == 6 and s["n_diverged"] == 0 and s["rollouts_per_s"] > 0 and s["yield"] == 1.0
    assert set(s["rank_correlation_p_value"]) == {"body.mass", "valve.t_on"}
    assert all(0 <= v <= 1 for v in s["rank_correlation_p_value"].values())
    assert s["run"]["seed"] == 0 and s["run"]["settings"]["n"] == 6
    assert set(s["metrics"]["L2_deg_x"]) == {"mean", "p50", "p95", "p99", "max"}
    import csv

    with open(out / "samples.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 and {"sample", "body.mass", "valve.t_on", "L2_deg_x", "diverged"} <= set(rows[0])
    mass = np.array([float(r["body.mass"]) for r in rows])
    assert np.all(np.abs(mass / 8.0 - 1) <= 0.2) and np.ptp(mass) > 0
    assert all(r["pressure_rmse_kpa"] == "nan" for r in rows)  # the PID has no pressure estimate
    # same seed, same samples.csv
    again = tmp_path / "s2"
    assert main([*argv[:-1], str(again)]) == 0
    assert (out / "samples.csv").read_text() == (again / "samples.csv").read_text()
    assert not (out / ".partial").exists()  # the checkpoint is gone once the sweep is complete
    # --resume needs an interrupted sweep of the same settings
    assert main([*argv[:-1], str(out), "--resume"]) == 2
    assert "no interrupted sweep" in capsys.readouterr().err


@pytest.mark.parametrize(
    "extra, pattern",
    [
        (["--n", "0"], "--n 0: must be at least 1"),
        (["--uncertainty", "nope.toml"], "file not found: nope.toml"),
        (["--spec", "L2<=1"], "unknown metric 'L2'"),
    ],
)
def test_sweep_bad_input(tmp_path, capsys, extra, pattern):
    _fails(capsys, ["sweep", "--out", str(tmp_path / "o"), *extra], pattern)
    assert not (tmp_path / "o").exists()


def test_tune_window_longer_than_the_rollout_is_refused(tmp_path, capsys):
    _fails(
        capsys,
        ["tune", "--out", str(tmp_path / "t"), "--duration", "2", "--window", "5"],
        "--window 5.0: must be 0 (the whole rollout) or lie in (0,",
    )
    assert not (tmp_path / "t").exists()


def test_rig_realistic_on_the_command_line(tmp_path, capsys):
    """--rig realistic: params lists its effects, a sweep of the default set varies them (and the
    nominal rig's sweep leaves them out), a bad preset is one line and exit 2."""
    assert main(["params", "--rig", "realistic", "--format", "toml"]) == 0
    text = capsys.readouterr().out
    assert "[line]\nlength = 1.5" in text and "[hysteresis]\nfraction = 0.1" in text and "[force_map]\nrms = 45.0" in text
    _fails(capsys, ["simulate", "--out", str(tmp_path / "o"), "--rig", "real"], "invalid choice: 'real'")
    out = tmp_path / "s"
    argv = ["sweep", "--n", "2", "--chunk", "2", "--duration", "0.2", "--worst-starts", "1", "--worst-steps", "1"]
    assert main([*argv, "--rig", "realistic", "--out", str(out)]) == 0, capsys.readouterr().err
    import csv

    with open(out / "samples.csv") as fh:
        rows = list(csv.DictReader(fh))
    lengths = np.array([float(r["line.length"]) for r in rows])
    assert np.all((lengths >= 0.75) & (lengths <= 2.25)) and np.ptp(lengths) > 0
    assert json.loads((out / "run.json").read_text())["rig"] == "realistic"
    assert main([*argv, "--out", str(tmp_path / "n")]) == 0
    with open(tmp_path / "n" / "samples.csv") as fh:
        assert "line.length" not in next(csv.reader(fh))


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the point of the test
def test_a_ctrl_c_swallowed_by_a_finalizer_still_exits_130(monkeypatch, capsys):
    """Where a KeyboardInterrupt lands in a ``__del__``, Python prints "Exception ignored" and the
    command carries on to its end; the run must not then report success."""
    import os
    import signal

    from pamjax import cli

    class Finalized:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)  # the interrupt arrives while a finalizer runs

    def command(args, inv):
        Finalized()  # dropped at once: its finalizer swallows the KeyboardInterrupt
        return 0

    monkeypatch.setitem(cli.HANDLERS, "params", command)
    # as in a terminal: a worker started in the background inherits SIGINT ignored
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        assert main(["params"]) == 130
        err = capsys.readouterr().err
        assert "interrupted as the run finished" in err and "Traceback" not in err
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is put back
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_process_that_ignores_sigint_keeps_ignoring_it():
    """Under nohup or as a background job SIGINT is ignored: the loops' handlers leave it so."""
    import signal

    from pamjax import interrupts

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        for block in (interrupts.deferred, interrupts.watched):
            with block() as state:
                assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
                signal.raise_signal(signal.SIGINT)  # ignored: neither counted nor raised
            assert not state.requested()
    finally:
        signal.signal(signal.SIGINT, previous)


def test_ctrl_c_mid_sweep_exits_130_keeps_its_chunks_and_resume_gives_the_uninterrupted_samples(tmp_path):
    """SIGINT while a sweep's chunks run: the chunk in hand finishes or is dropped, the command
    exits 130 naming the chunks it kept, and --resume ends on the samples of a sweep never stopped."""
    import signal
    import subprocess
    import sys
    import time

    args = ["sweep", "--n", "600", "--chunk", "2", "--duration", "0.1", "--controller", "pid", "--reference", "step"]
    args += ["--worst-starts", "1", "--worst-steps", "1"]
    cut = tmp_path / "cut"
    code = "import sys; from pamjax.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *args, "--out", str(cut)], stderr=subprocess.PIPE, text=True, preexec_fn=terminal_sigint
    )
    deadline = time.time() + 600
    while not list((cut / ".partial").glob("chunk-*.npz")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=600)[1]
    assert proc.returncode == 130, err
    assert "interrupted; kept" in err and "chunks in" in err and "--resume continues it" in err, err
    assert "Traceback" not in err, err
    kept = len(list((cut / ".partial").glob("chunk-*.npz")))
    assert 0 < kept < 300  # interrupted part way
    # in processes like the one interrupted: its device count is part of the sweep's signature,
    # and the last bits of a sharded rollout's numbers depend on it
    for extra, out in ((["--resume"], cut), ([], tmp_path / "whole")):
        done = subprocess.run([sys.executable, "-c", code, *args, *extra, "--out", str(out)], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
    assert (cut / "samples.csv").read_text() == (tmp_path / "whole" / "samples.csv").read_text()
