"""``--out`` folders: ``--force`` never deletes what pamjax did not write; failures change nothing."""

import json
import os

import pytest

from pamjax import outdir
from pamjax.cli import main


def _snapshot(root):
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


def _staged(path, files):
    with outdir.staged_output(path) as tmp:
        for name, text in files.items():
            (tmp / name).write_text(text)


def test_force_replaces_only_pamjax_outputs(tmp_path):
    out = tmp_path / "o"
    _staged(out, {"a.csv": "1", "b.json": "2"})
    assert json.loads((out / outdir.MANIFEST).read_text()) == ["a.csv", "b.json"]
    outdir.check_out(str(out), force=True)  # all of it is pamjax's: allowed
    _staged(out, {"a.csv": "3"})
    assert sorted(p.name for p in out.iterdir()) == [outdir.MANIFEST, "a.csv"]  # b.json was pamjax's: replaced
    (out / "notes.txt").write_text("mine")
    with pytest.raises(outdir.OutDirError, match=r"--force refused, the folder holds files pamjax did not write \(notes.txt\)"):
        outdir.check_out(str(out), force=True)
    # even when asked to stage over it, a foreign file survives
    _staged(out, {"c.csv": "4"})
    assert (out / "notes.txt").read_text() == "mine" and not (out / "a.csv").exists()


def test_a_failing_block_leaves_the_folder_as_it_was(tmp_path):
    out = tmp_path / "o"
    _staged(out, {"a.csv": "1"})
    before = _snapshot(tmp_path)
    with pytest.raises(RuntimeError):
        with outdir.staged_output(out) as tmp:
            (tmp / "a.csv").write_text("new")
            raise RuntimeError("boom")
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("where", ["cwd", "parent", "home"])
def test_protected_folders_are_refused(tmp_path, monkeypatch, where):
    work = tmp_path / "work" / "repo"
    work.mkdir(parents=True)
    (work / "precious.py").write_text("x")
    monkeypatch.chdir(work)
    monkeypatch.setenv("HOME", str(tmp_path / "work"))
    target = {"cwd": ".", "parent": "..", "home": str(tmp_path / "work")}[where]
    with pytest.raises(outdir.OutDirError, match="refused"):
        outdir.check_out(target, force=True)


def test_simulate_force_in_the_working_directory_deletes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "thesis.tex").write_text("years of work")
    before = _snapshot(tmp_path)
    assert main(["simulate", "--out", ".", "--force", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "it is the working directory" in err[0]
    assert _snapshot(tmp_path) == before


def test_tune_force_with_bad_arguments_keeps_the_existing_folder(tmp_path, capsys):
    out = tmp_path / "t"
    _staged(out, {"gains.json": "{}"})
    before = _snapshot(tmp_path)
    assert main(["tune", "--force", "--steps", "0", "--out", str(out)]) == 2
    assert "--steps 0" in capsys.readouterr().err
    assert _snapshot(tmp_path) == before


def test_out_below_a_file_is_refused_before_any_work(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert main(["simulate", "--out", str(tmp_path / "f" / "run"), "--duration", "0.1"]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


def test_stale_staging_folders_of_a_dead_process_are_cleaned(tmp_path):
    out = tmp_path / "o"
    dead = tmp_path / f".o.partial-{2**22 + 12345}-abc"  # above the default pid_max: no such process
    dead.mkdir()
    mine_alive = tmp_path / f".o.partial-{os.getppid()}-xyz"  # a live process's: kept
    mine_alive.mkdir()
    _staged(out, {"a": "1"})
    assert not dead.exists() and mine_alive.exists()


def test_folders_honour_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        _staged(tmp_path / "o", {"a": "1"})
    finally:
        os.umask(old)
    assert (tmp_path / "o").stat().st_mode & 0o777 == 0o755


# ---- ownership that cannot be fooled, one writer at a time --------------------------------------

SIM = ["simulate", "--duration", "0.05", "--force"]


def _refused(capsys, argv, text):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0], err


def test_a_name_pamjax_could_have_written_is_not_enough(tmp_path, capsys):
    """A user's own checkpoint.npz, or a .partial/ pamjax did not record, is theirs."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "checkpoint.npz").write_bytes(b"my data")
    before = _snapshot(tmp_path)
    _refused(capsys, [*SIM, "--out", str(mine)], "holds files pamjax did not write (checkpoint.npz)")
    assert _snapshot(tmp_path) == before  # nothing deleted, nothing left (no lock, no staging)
    (mine / "checkpoint.npz").unlink()
    (mine / ".partial").mkdir()
    (mine / ".partial" / "draft.txt").write_text("mine")
    _refused(capsys, [*SIM, "--out", str(mine)], "(.partial)")
    outdir.record_run_state(mine, ".partial")  # pamjax's .partial, with the user's file inside
    _refused(capsys, [*SIM, "--out", str(mine)], "(.partial/draft.txt)")
    assert (mine / ".partial" / "draft.txt").read_text() == "mine"


def test_a_manifest_never_reaches_outside_its_folder(tmp_path):
    out, victim = tmp_path / "o", tmp_path / "victim.txt"
    victim.write_text("keep me")
    _staged(out, {"a.csv": "1"})
    (out / outdir.MANIFEST).write_text(json.dumps(["a.csv", "../victim.txt", str(victim), "..", "sub/x"]))
    assert outdir.owned_entries(out) == {outdir.MANIFEST, outdir.RUN_STATE_RECORD, "a.csv"}
    outdir.check_out(str(out), force=True, lock_it=False)
    _staged(out, {"b.csv": "2"})
    assert victim.read_text() == "keep me" and (out / "b.csv").exists()


def test_one_writer_per_folder_and_stale_locks_are_taken_over(tmp_path, capsys):
    import subprocess
    import sys

    out = tmp_path / "o"
    lock = tmp_path / ".o.pamjax-lock"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock.write_text(f"{sleeper.pid}\n")
        _refused(capsys, [*SIM, "--out", str(out)], f"another pamjax process (pid {sleeper.pid}) is writing it")
        assert not out.exists() and lock.read_text().strip() == str(sleeper.pid)
    finally:
        sleeper.kill()
        sleeper.wait()
    # its process is gone: the lock is stale, the run goes ahead and leaves no lock behind
    assert main([*SIM, "--out", str(out)]) == 0
    assert (out / "trace.csv").exists() and not lock.exists()
    # within one process a second lock of the same folder is the same lock
    outdir.lock(out)
    outdir.lock(out)
    outdir.release()
    assert not lock.exists()


def test_a_refused_nested_out_creates_no_folder_and_its_early_lock_still_counts(tmp_path, capsys):
    """--out a/b/c refused after its lock was taken leaves the tree as it was (the lock went to
    the nearest existing folder and is gone); a run that locked a/b/c before a/b existed still
    keeps a second run out once the folders exist."""
    import subprocess
    import sys

    nested = tmp_path / "a" / "b" / "c"
    before = _snapshot(tmp_path)
    _refused(capsys, [*SIM[:1], "--duration", "-1", "--out", str(nested)], "--duration")
    assert _snapshot(tmp_path) == before
    early = tmp_path / ".a%b%c.pamjax-lock"  # where a run that started before a/b existed put its lock
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        early.write_text(f"{sleeper.pid}\n")
        nested.parent.mkdir(parents=True)
        _refused(capsys, [*SIM, "--out", str(nested)], f"another pamjax process (pid {sleeper.pid}) is writing it")
    finally:
        sleeper.kill()
        sleeper.wait()


def test_an_atomic_json_write_replaces_the_file_whole_or_not_at_all(tmp_path):
    path = tmp_path / "study.json"
    outdir.write_json_atomic(path, {"cuts": {"all": [1.0, float("nan")]}})
    assert json.loads(path.read_text()) == {"cuts": {"all": [1.0, None]}}
    before = path.read_bytes()
    with pytest.raises(TypeError):
        outdir.write_json_atomic(path, {"cuts": {"plant": object()}})  # fails mid-write
    assert path.read_bytes() == before
    outdir.write_json_atomic(path, {"cuts": {}})
    assert json.loads(path.read_text()) == {"cuts": {}}
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix == ".json") == ["study.json"]
