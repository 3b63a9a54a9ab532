"""Output folders that never lose the user's files.

Every ``--out`` folder pamjax completes holds a manifest, :data:`MANIFEST`, listing the entries
pamjax wrote there. The rules that follow from it:

- ``--out`` must be new or empty; ``--force`` replaces a non-empty one only when every entry in
  it is pamjax's own: listed in its manifest, or in its run-state record (:data:`RUN_STATE_RECORD`:
  the checkpoints and staging folders pamjax creates there, recorded *before* it creates them, so
  an interrupted run's state is pamjax's even without a manifest). A name pamjax could have
  written is not enough: a user's own ``checkpoint.npz`` is refused like any other file. A folder
  holding anything else is refused, naming what is in the way, so ``--force`` can never delete a
  file pamjax did not write. Records are data read from disk: only plain names inside the folder
  count (no ``..``, no path separators, no absolute paths), and a run-state folder counts only
  while it holds nothing but what pamjax writes there.
- One process at a time: a folder another live pamjax process is writing is refused (a lock file
  beside it with the owner's pid, :func:`lock`; a lock whose process is gone is taken over).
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
# The resumable state pamjax created in a folder (checkpoints, a sweep's .partial/), recorded
# before each is created: pamjax's own even before a manifest exists.
RUN_STATE_RECORD = ".pamjax-run-state.json"
# what pamjax writes inside a run-state folder (anything else in it belongs to someone else)
RUN_STATE_FOLDERS = {".partial": ("signature.json", "chunk-*.npz")}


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


def _plain_name(name) -> bool:
    """A name that stays inside its folder: no separator, not ``.``/``..``, not absolute, no NUL."""
    return (
        isinstance(name, str)
        and name not in ("", ".", "..")
        and "/" not in name
        and "\\" not in name
        and "\0" not in name
        and not os.path.isabs(name)
    )


def _recorded(path: Path) -> set[str]:
    """The plain names a pamjax record (a JSON list) at ``path`` lists; nothing if unreadable."""
    try:
        listed = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return set()
    return {n for n in listed if _plain_name(n)} if isinstance(listed, list) else set()


def run_state(path: Path) -> set[str]:
    """Names of the resumable state pamjax recorded creating in ``path``."""
    return _recorded(path / RUN_STATE_RECORD)


def record_run_state(path: Path, *names: str) -> None:
    """Record, before creating them, that pamjax's run state ``names`` lives in ``path``."""
    make_dirs(path)
    have = run_state(path)
    if set(names) <= have:
        return
    tmp = path / (RUN_STATE_RECORD + ".tmp")
    tmp.write_text(json.dumps(sorted(have | set(names))) + "\n", encoding="utf-8")
    os.replace(tmp, path / RUN_STATE_RECORD)


def owned_entries(path: Path) -> set[str]:
    """Names in ``path`` that pamjax wrote: its records, the entries its manifest lists, its run state."""
    names = {MANIFEST, RUN_STATE_RECORD} | _recorded(path / MANIFEST) | run_state(path)
    return {n for n in names if not (path / n).is_symlink() or n in (MANIFEST, RUN_STATE_RECORD)}


def _foreign_inside(path: Path, owned: set[str]) -> list[str]:
    """Files a user put inside pamjax's run-state folders (``.partial/draft.txt``)."""
    import fnmatch

    out = []
    for name, patterns in RUN_STATE_FOLDERS.items():
        folder = path / name
        if name in owned and folder.is_dir() and not folder.is_symlink():
            out += [f"{name}/{p.name}" for p in folder.iterdir() if not any(fnmatch.fnmatch(p.name, pat) for pat in patterns)]
    return out


def _writable_ancestor(path: Path) -> Path:
    """The nearest existing folder at or above ``path``; raises if a file is in the way."""
    probe = path.resolve()
    for candidate in (probe, *probe.parents):
        if candidate.exists():
            if not candidate.is_dir():
                raise OutDirError(f"--out {path}: {candidate} is a file, not a folder")
            return candidate
    return Path(probe.anchor)


def check_out(out: str, force: bool, lock_it: bool = True) -> Path:
    """The validated output folder, locked for this process (``lock_it``); writes nothing else."""
    path = Path(out)
    if path.is_symlink() and not path.exists():
        raise OutDirError(f"--out {out}: a symbolic link to {os.readlink(path)}, which does not exist")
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
        owned = owned_entries(path)
        if entries and not force:
            if set(entries) <= run_state(path) | {RUN_STATE_RECORD}:
                raise OutDirError(f"--out {out}: holds an interrupted run (--resume continues it, --force starts over)")
            raise OutDirError(f"--out {out}: directory is not empty (use --force to replace pamjax's outputs there)")
        foreign = [n for n in entries if n not in owned] + _foreign_inside(path, owned)
        if foreign:
            shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
            raise OutDirError(f"--out {out}: --force refused, the folder holds files pamjax did not write ({shown})")
        if not os.access(path, os.W_OK | os.X_OK):
            raise OutDirError(f"--out {out}: cannot write in it (permission denied)")
    if lock_it:
        lock(path)
    return path


_HELD: dict[Path, Path] = {}  # output folder -> its lock file, held by this process


def _lock_name(folder: Path, ancestor: Path) -> Path:
    return ancestor / ("." + "%".join(folder.relative_to(ancestor).parts) + ".pamjax-lock")


def _lock_file(path: Path) -> Path:
    """Where ``path``'s lock goes: beside it in its parent, or, where the parent does not exist yet,
    in the nearest folder above that does (so that a refused run creates no folder)."""
    resolved = path.resolve()
    return _lock_name(resolved, next(a for a in resolved.parents if a.is_dir()))


def _lock_holder(lf: Path) -> int:
    """The live process other than this one that holds lock file ``lf`` (0: none)."""
    try:
        pid = int(lf.read_text().strip() or "0")
    except (OSError, ValueError):
        return 0
    return pid if pid and pid != os.getpid() and _pid_alive(pid) else 0


def lock(path: Path) -> None:
    """Take ``path``'s lock for this process until :func:`release` (or the process ends): a lock
    file holding the owner's pid (:func:`_lock_file`). Held by another live process — where the
    lock sits now or where another run put it before the folders existed — refused; by a process
    that is gone: taken over."""
    import atexit

    resolved = path.resolve()
    if resolved in _HELD:
        return
    lf = _lock_file(path)
    for other in (_lock_name(resolved, a) for a in resolved.parents if a.is_dir()):
        pid = _lock_holder(other) if other != lf else 0
        if pid:
            raise OutDirError(
                f"--out {path}: another pamjax process (pid {pid}) is writing it; wait for it or choose another folder"
            )
    for _ in range(2):
        try:
            fd = os.open(lf, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            pid = _lock_holder(lf)
            if pid:
                raise OutDirError(
                    f"--out {path}: another pamjax process (pid {pid}) is writing it; wait for it or choose another folder"
                ) from None
            with contextlib.suppress(OSError):
                lf.unlink()  # stale: its process is gone
            continue
        except OSError as e:  # a read-only or virtual file system, a permission
            raise OutDirError(f"--out {path}: cannot create its lock file {lf} ({e.strerror})") from None
        with os.fdopen(fd, "w") as fh:
            fh.write(f"{os.getpid()}\n")
        _HELD[resolved] = lf
        if len(_HELD) == 1:
            atexit.register(release)
        return
    raise OutDirError(f"--out {path}: cannot take its lock file {lf}")


def release() -> None:
    """Drop every lock this process holds."""
    while _HELD:
        _, lf = _HELD.popitem()
        with contextlib.suppress(OSError):
            if lf.read_text().strip() == str(os.getpid()):
                lf.unlink()


def record_run_state_exact(path: Path, names) -> None:
    """Replace ``path``'s run-state record by exactly ``names``."""
    tmp = path / (RUN_STATE_RECORD + ".tmp")
    tmp.write_text(json.dumps(sorted(names)) + "\n", encoding="utf-8")
    os.replace(tmp, path / RUN_STATE_RECORD)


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
        for name in owned_entries(path) - set(keep) - {RUN_STATE_RECORD}:
            old = path / name
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old)
            elif old.exists() or old.is_symlink():
                old.unlink()
        for name in [*names, MANIFEST]:
            os.replace(tmp / name, path / name)
        kept_state = run_state(path) & set(keep) & {p.name for p in path.iterdir()}
        if kept_state:  # what a --resume can extend stays recorded as pamjax's
            record_run_state_exact(path, kept_state)
        else:
            with contextlib.suppress(FileNotFoundError):
                (path / RUN_STATE_RECORD).unlink()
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


def write_json_atomic(path: Path, obj) -> None:
    """:func:`write_json` to a ``.json.partial`` beside ``path``, then renamed over it: a study
    interrupted mid-write keeps its previous file whole."""
    path = Path(path)
    tmp = path.with_suffix(".json.partial")
    write_json(tmp, obj)
    os.replace(tmp, path)
