"""The persistent compile cache of the ``pamjax`` command (pamjax/compile_cache.py).

The cache is per process (JAX reads its folder at the first compilation), so each case runs in a
fresh interpreter, without the test suite's own cache variable."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pamjax import compile_cache

# a short POARC rollout, compiled with every program stored (the module's 1 s floor would skip
# a program this small), then its value and the persistent cache's hits in this process
ROLLOUT = """
import json, sys, jax
jax.config.update("jax_enable_x64", True)
from pamjax import compile_cache
compile_cache.MIN_COMPILE_S = 0.0
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name.rsplit("/", 1)[-1]))
folder = compile_cache.enable()
import pamjax as pj
trace = pj.simulate(pj.POARC(), pj.default_poarc_gains(), pj.nominal_rig(), pj.paper_sine(), duration=0.05,
                    key=jax.random.PRNGKey(3))
print(json.dumps({"folder": None if folder is None else str(folder), "hits": events.count("cache_hits"),
                  "requests": events.count("compile_requests_use_cache"),
                  "theta": trace.theta[-1].tolist()}))
"""


def _run(code: str, env_extra: dict, args=()) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE") and k != compile_cache.ENV}
    env.update(env_extra)
    return subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, timeout=600)


def _rollout(env_extra: dict) -> dict:
    proc = _run(ROLLOUT, env_extra)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_configured_dir_follows_the_variable(monkeypatch, tmp_path):
    monkeypatch.delenv(compile_cache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache.configured_dir() == tmp_path / "pamjax" / "xla"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert compile_cache.configured_dir() == Path.home() / ".cache" / "pamjax" / "xla"
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "mine"))
    assert compile_cache.configured_dir() == tmp_path / "mine"
    for off in ("off", "OFF", "0", " no "):
        monkeypatch.setenv(compile_cache.ENV, off)
        assert compile_cache.configured_dir() is None


def test_second_process_loads_what_the_first_compiled(tmp_path):
    """The first process stores its programs, the second loads every program it asks for (as
    many hits as requests, no new files) and gets the same posture to the bit."""
    folder = tmp_path / "xla"
    first = _rollout({compile_cache.ENV: str(folder)})
    assert first["folder"] == str(folder) and first["hits"] == 0
    stored = sorted(p.name for p in folder.glob("*-cache"))
    assert stored, "nothing was stored"
    second = _rollout({compile_cache.ENV: str(folder)})
    assert second["hits"] == second["requests"] >= 1
    assert sorted(p.name for p in folder.glob("*-cache")) == stored
    assert second["theta"] == first["theta"]


def test_off_and_unwritable_folders_compile_without_a_cache(tmp_path):
    off = _rollout({compile_cache.ENV: "off"})
    assert off["folder"] is None and off["hits"] == 0
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    proc = _run(ROLLOUT, {compile_cache.ENV: str(blocker / "xla")})
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["folder"] is None
    assert f"compile cache {blocker / 'xla'} is not writable" in proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["theta"] == off["theta"]


CLI = """
import sys
from pamjax.cli import main
import jax
code = main(sys.argv[1:])
print(jax.config.jax_compilation_cache_dir, jax.config.jax_enable_compilation_cache)
sys.exit(code)
"""


@pytest.mark.parametrize("command", ["simulate", "bench"])
def test_the_command_uses_it_except_the_bench(tmp_path, command):
    """Every ``pamjax`` command but ``bench`` (which measures compilation) turns the cache on;
    ``bench`` with bad input stops before compiling anything, which is enough to see its setting."""
    folder = tmp_path / "xla"
    args = ["simulate", "--duration", "0.05", "--out", str(tmp_path / "out")] if command == "simulate" else ["bench"]
    proc = _run(CLI, {compile_cache.ENV: str(folder)}, args)
    last = proc.stdout.strip().splitlines()[-1]
    if command == "simulate":
        assert proc.returncode == 0, proc.stderr
        assert last == f"{folder} True"
        assert any(folder.glob("*-cache"))
    else:
        assert proc.returncode == 2  # no --out
        assert last == "None False"
