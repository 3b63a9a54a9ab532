"""Output folders that never lose the user's files.

Every ``--out`` folder pamjax completes holds a manifest, :data:`MANIFEST`, listing the entries
pamjax wrote there. The rules that follow from it:

- ``--out`` must be new or empty; ``--force`` replaces a non-empty one only when every entry in
  it is pamjax's own (listed in its manifest, or the resumable state of an interrupted run). A
  folder holding anything else is refused, naming what is in the way, so ``--force`` can never
  delete a file pamjax did not write.
- The working directory, ``$HOME``, the filesystem root and any folder that contains the working
  directory are refused as ``--out`` outright, whatever they hold.
- Every check happens before any work starts (:func:`check_out`): a path below an existing
  file, or a folder that cannot be written, is found at once, not after the simulation ran.
- Results are built in a hidden sibling folder and moved into place only when complete
  (:func:`staged_output`); a failure leaves the previous contents exactly as they were.
  Staging folders left behind by a killed run of the same ``--out`` are removed on the next run
  once the process that made them is gone.
- Folders are created with the permissions the umask allows (``mkdtemp`` alone gives 0700).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

from .errors import InputError

MANIFEST = ".pamjax-outputs.json"
# Resumable state of an interrupted run: pamjax's own even before a manifest exists.
RUN_STATE = (".partial", "checkpoint.npz", ".checkpoint.npz.tmp.npz")


class OutDirError(InputError):
    """An ``--out`` folder pamjax must not or cannot use (a usage error: exit code 2)."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _protected(path: Path) -> str | None:
    """Why ``path`` may never be an output folder, or None."""
    resolved = path.resolve()
    cwd = Path.cwd().resolve()
    home = Path.home().resolve()
    if resolved == Path(resolved.anchor):
        return "it is the filesystem root"
    if resolved == cwd:
        return "it is the working directory"
    if resolved == home:
        return "it is the home directory"
    if resolved in cwd.parents:
        return "it contains the working directory"
    return None


def owned_entries(path: Path) -> set[str]:
    """Names in ``path`` that pamjax wrote (its manifest, the entries listed there, run state)."""
    names = {MANIFEST, *RUN_STATE}
    try:
        listed = json.loads((path / MANIFEST).read_text(encoding="utf-8"))
        if isinstance(listed, list):
            names.update(str(n) for n in listed)
    except (OSError, ValueError):
        pass
    return names


def _writable_ancestor(path: Path) -> Path:
    """The nearest existing folder at or above ``path``; raises if a file is in the way."""
    probe = path.resolve()
    for candidate in (probe, *probe.parents):
        if candidate.exists():
            if not candidate.is_dir():
                raise OutDirError(f"--out {path}: {candidate} is a file, not a folder")
            return candidate
    return Path(probe.anchor)


def check_out(out: str, force: bool) -> Path:
    """The validated output folder; touches nothing on disk."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise OutDirError(f"--out {out}: exists and is not a directory")
    why = _protected(path)
    if why:
        raise OutDirError(f"--out {out}: refused, {why} (choose a new folder)")
    base = _writable_ancestor(path)
    if not os.access(base, os.W_OK | os.X_OK):
        raise OutDirError(f"--out {out}: cannot write in {base} (permission denied)")
    if path.is_dir():
        entries = sorted(p.name for p in path.iterdir())
        if entries and not force:
            if set(entries) <= set(RUN_STATE):
                raise OutDirError(f"--out {out}: holds an interrupted run (--resume continues it, --force starts over)")
            raise OutDirError(f"--out {out}: directory is not empty (use --force to replace pamjax's outputs there)")
        foreign = [n for n in entries if n not in owned_entries(path)]
        if foreign:
            shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
            raise OutDirError(f"--out {out}: --force refused, the folder holds files pamjax did not write ({shown})")
        if not os.access(path, os.W_OK | os.X_OK):
            raise OutDirError(f"--out {out}: cannot write in it (permission denied)")
    return path


def make_dirs(path: Path) -> None:
    """``mkdir -p`` honouring the umask (the default of ``Path.mkdir``, named for clarity)."""
    path.mkdir(parents=True, exist_ok=True)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_partials(path: Path) -> list[Path]:
    """Remove staging folders of ``path`` whose process is gone (a killed earlier run)."""
    parent = path.resolve().parent
    removed = []
    if not parent.is_dir():
        return removed
    for cand in parent.glob(f".{path.name}.partial-*"):
        try:
            pid = int(cand.name[len(f".{path.name}.partial-") :].split("-")[0])
        except ValueError:
            continue
        if pid != os.getpid() and not _pid_alive(pid):
            shutil.rmtree(cand, ignore_errors=True)
            removed.append(cand)
    return removed


def _write_manifest(folder: Path, names) -> None:
    (folder / MANIFEST).write_text(json.dumps(sorted(names), indent=0) + "\n", encoding="utf-8")


@contextlib.contextmanager
def staged_output(path: Path, keep=()):
    """Yield a fresh hidden folder; when the block finishes, its files become ``path``'s.

    If ``path`` already exists (``--force``, or a resumed run), the entries of its old manifest
    and its run state are removed and the new files moved in; anything else in it is left
    alone (:func:`check_out` has refused foreign files already; this is a second guard).
    ``keep``: names inside ``path`` not to remove (none by default).
    """
    clean_stale_partials(path)
    parent = path.resolve().parent
    make_dirs(parent)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.partial-{os.getpid()}-", dir=parent))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        yield tmp
        names = [p.name for p in tmp.iterdir()]
        _write_manifest(tmp, names)
        if not path.exists():
            os.replace(tmp, path)
            return
        for name in owned_entries(path) - set(keep):
            old = path / name
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old)
            elif old.exists() or old.is_symlink():
                old.unlink()
        for name in [*names, MANIFEST]:
            os.replace(tmp / name, path / name)
        tmp.rmdir()
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def json_clean(obj):
    """``obj`` with every non-finite float replaced by None (JSON has no NaN or infinity)."""
    if isinstance(obj, dict):
        return {k: json_clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: Path, obj) -> None:
    """Indented JSON, non-finite floats as null."""
    with open(path, "w") as fh:
        json.dump(json_clean(obj), fh, indent=2, allow_nan=False)
        fh.write("\n")
