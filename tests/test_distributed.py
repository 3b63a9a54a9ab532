"""Several processes on one machine (loopback, gloo): the same numbers as one process."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pamjax import distributed
from pamjax.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int = 1) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PAMJAX_", "JAX_COORDINATOR", "SLURM_"))}
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return env


def _launch(argv: list, processes: int, timeout: float = 600) -> list:
    """Run ``pamjax ARGV`` as ``processes`` cooperating processes; returns their CompletedProcess."""
    port = _free_port()
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pamjax.cli",
                *argv,
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                str(processes),
                "--process-id",
                str(i),
                "--dist-timeout",
                "60",
            ],
            cwd=ROOT,
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(processes)
    ]
    done = []
    for p in procs:
        out, err = p.communicate(timeout=timeout)
        done.append(subprocess.CompletedProcess(p.args, p.returncode, out, err))
    return done


def _one_and_two(argv: list, tmp_path: Path, timeout: float = 900):
    """``pamjax ARGV`` once as one process (two devices, --out one) and once as two cooperating
    processes (one device each, --out two); returns the two processes' results."""
    one = subprocess.run(
        [sys.executable, "-m", "pamjax.cli", *argv, "--out", str(tmp_path / "one")],
        cwd=ROOT,
        env=_env(devices=2),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert one.returncode == 0, one.stderr[-2000:]
    p0, p1 = _launch([*argv, "--out", str(tmp_path / "two")], 2, timeout=timeout)
    assert p0.returncode == 0 and p1.returncode == 0, (p0.stderr[-2000:], p1.stderr[-2000:])
    return p0, p1


@pytest.mark.parametrize(
    "kwargs, env, pattern",
    [
        ({"coordinator": "127.0.0.1:1234"}, {}, "missing from the flags: --num-processes, --process-id"),
        ({}, {"PAMJAX_NUM_PROCESSES": "2"}, "missing from the environment: --coordinator, --process-id"),
        ({"coordinator": "host", "num_processes": 2, "process_id": 0}, {}, "must be HOST:PORT"),
        ({"coordinator": "h:1", "num_processes": 2, "process_id": 2}, {}, "must be in 0 … 1"),
        ({"coordinator": "h:1", "num_processes": 0, "process_id": 0}, {}, "must be at least 1"),
        ({}, {"PAMJAX_PROCESS_ID": "x"}, "PAMJAX_PROCESS_ID='x': must be an integer"),
        ({"timeout": 0}, {}, "--dist-timeout 0"),
    ],
)
def test_bad_cluster_descriptions_are_refused(monkeypatch, kwargs, env, pattern):
    for k in ("JAX_COORDINATOR_ADDRESS", "PAMJAX_NUM_PROCESSES", "PAMJAX_PROCESS_ID", "SLURM_STEP_ID"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(distributed.ClusterError, match=pattern):
        distributed.from_flags_and_env(**kwargs)


def test_cluster_from_environment_and_slurm(monkeypatch):
    for k in ("JAX_COORDINATOR_ADDRESS", "PAMJAX_NUM_PROCESSES", "PAMJAX_PROCESS_ID", "SLURM_STEP_ID", "SLURM_NTASKS"):
        monkeypatch.delenv(k, raising=False)
    assert distributed.from_flags_and_env() is None  # nothing set: one process
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "10.0.0.1:4321")
    monkeypatch.setenv("PAMJAX_NUM_PROCESSES", "4")
    monkeypatch.setenv("PAMJAX_PROCESS_ID", "3")
    assert distributed.from_flags_and_env(timeout=9) == distributed.Cluster("10.0.0.1:4321", 4, 3, 9)
    assert distributed.from_flags_and_env(process_id=1).process_id == 1  # a flag beats the environment
    for k in ("JAX_COORDINATOR_ADDRESS", "PAMJAX_NUM_PROCESSES", "PAMJAX_PROCESS_ID"):
        monkeypatch.delenv(k)
    monkeypatch.setenv("SLURM_STEP_ID", "0")
    monkeypatch.setenv("SLURM_NTASKS", "1")
    assert distributed.from_flags_and_env() is None  # one task: alone
    monkeypatch.setenv("SLURM_NTASKS", "8")
    assert distributed.from_flags_and_env() == distributed.Cluster(None, None, None, 120)  # JAX detects the rest


def test_bad_cluster_flag_exits_2_before_anything(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("PAMJAX_NUM_PROCESSES", raising=False)
    assert main(["sweep", "--n", "2", "--out", str(tmp_path / "o"), "--coordinator", "127.0.0.1:9"]) == 2
    assert "--num-processes" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_a_process_without_its_peers_stops_with_a_message(tmp_path):
    """Process 0 of 2 alone: it gives up after --dist-timeout instead of waiting forever (JAX's
    runtime ends it; pamjax's line before says whom it waited for and how long)."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pamjax.cli",
            "sweep",
            "--n",
            "2",
            "--duration",
            "0.1",
            "--out",
            str(tmp_path / "o"),
            "--coordinator",
            f"127.0.0.1:{_free_port()}",
            "--num-processes",
            "2",
            "--process-id",
            "0",
            "--dist-timeout",
            "3",
        ],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0, proc.stderr[-2000:]
    assert "process 0 of 2: joining the cluster at 127.0.0.1:" in proc.stderr and "within 3 s (--dist-timeout)" in proc.stderr
    assert "DEADLINE_EXCEEDED" in proc.stderr or "could not join" in proc.stderr
    assert time.perf_counter() - t0 < 60
    assert not (tmp_path / "o").exists()


def test_two_process_sweep_equals_one_process(tmp_path):
    """Same seed: samples.csv byte for byte and summary.json's numbers; only process 0 writes."""
    argv = [
        "sweep",
        "--n",
        "6",
        "--chunk",
        "4",
        "--duration",
        "1",
        "--controller",
        "pid",
        "--reference",
        "step",
        "--spec",
        "L2_deg<=0.3",
        "--seed",
        "5",
    ]
    p0, p1 = _one_and_two(argv, tmp_path)
    assert "process 1 of 2: done; process 0 writes" in p1.stderr
    assert "2 devices in all, 1 here" in p0.stderr
    assert (tmp_path / "one" / "samples.csv").read_bytes() == (tmp_path / "two" / "samples.csv").read_bytes()
    s1, s2 = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("one", "two"))
    for k in ("n", "n_diverged", "metrics", "yield", "rank_correlation_with_cost", "rank_correlation_p_value"):
        assert s1[k] == s2[k], k
    assert len(s2["devices"]) == 2


@pytest.mark.slow
def test_two_process_tune_validation_equals_one_process(tmp_path):
    argv = [
        "tune",
        "--method",
        "gradient",
        "--controller",
        "pid",
        "--tune",
        "kp,kd",
        "--steps",
        "1",
        "--batch",
        "2",
        "--duration",
        "0.3",
        "--reference",
        "step",
        "--validate",
        "4",
        "--no-paper-check",
        "--select-every",
        "0",
        "--seed",
        "2",
    ]
    p0, p1 = _one_and_two(argv, tmp_path)
    r1, r2 = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("one", "two"))
    assert r1["before"] == r2["before"] and r1["after"] == r2["after"]
    assert (tmp_path / "one" / "gains.json").read_text() == (tmp_path / "two" / "gains.json").read_text()
