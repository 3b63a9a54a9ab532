"""How a result was made: the ``run.json`` of every output folder and the ``run`` entry of result files.

An :class:`Invocation` is one command as the user gave it (argv, the parsed options, the
override sources, the start time). ``run.json`` (:meth:`Invocation.record`) adds what the
result depends on outside the options: config file contents, package versions, the git
revision, the devices and the end time. Result files (``summary.json``, ``report.json``,
``metrics.json``, ``fit.json``) carry :meth:`Invocation.provenance`: the seed, every option and
every override.
"""

from __future__ import annotations

import contextlib
import dataclasses
import subprocess
import sys
import time
from pathlib import Path

from . import outdir
from .inputs import Overrides


def now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def versions() -> dict:
    from importlib import metadata

    out = {}
    for name in ("pamjax", "jax", "jaxlib", "numpy", "scipy", "optax", "matplotlib"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_revision() -> str | None:
    """The checkout's commit (``+dirty`` with uncommitted changes to tracked files), or None."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=here, capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if rev.returncode != 0:
        return None
    return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def _plain(v) -> bool:
    return v is None or isinstance(v, (bool, int, float, str))


@dataclasses.dataclass(frozen=True)
class Invocation:
    """One command: ``argv`` (without the program name), its parsed ``options`` (plain values only),
    the ``overrides`` it collected, its ``config_files`` and its start time."""

    argv: tuple
    command: str | None
    options: dict
    overrides: Overrides
    config_files: tuple = ()
    sets: tuple = ()
    started: str = dataclasses.field(default_factory=now)
    model: dict | None = None  # the controller's model as resolved (inputs.ControllerModel.record)

    @classmethod
    def from_args(cls, args, argv) -> Invocation:
        """From an argparse namespace: every option whose value is plain (or a list of plain values)."""
        options = {
            k: v
            for k, v in vars(args).items()
            if k not in ("func", "handler", "set", "config")
            and (_plain(v) or (isinstance(v, (list, tuple)) and all(map(_plain, v))))
        }
        files = tuple(getattr(args, "config", None) or ())
        over = Overrides.collect(files, getattr(args, "set", None) or ()) if hasattr(args, "set") else Overrides({}, {}, {}, {})
        sets = tuple(getattr(args, "set", None) or ())
        return cls(tuple(argv), getattr(args, "command", None), options, over, files, sets, now())

    def provenance(self) -> dict:
        """What a result file records of its making: seed, every option, every override."""
        return {
            "seed": self.options.get("seed"),
            "settings": dict(self.options),
            "overrides": self.overrides.for_record(),
            **(self.model or {}),
        }

    def record(self) -> dict:
        """The contents of ``run.json``."""
        configs = {}
        for path in self.config_files:
            try:
                configs[path] = Path(path).read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError):
                configs[path] = None
        devices = [str(d) for d in sys.modules["jax"].devices()] if "jax" in sys.modules else None
        return {
            "argv": ["pamjax", *self.argv],
            "command": self.command,
            "seed": self.options.get("seed"),
            "rig": self.options.get("rig"),
            **(self.model or {}),
            "set": list(self.sets),
            "config_files": configs,
            "overrides": self.overrides.for_record(),
            "versions": versions(),
            "git_revision": git_revision(),
            "devices": devices,
            "started": self.started,
            "finished": now(),
        }


@contextlib.contextmanager
def staged(path: Path, invocation: Invocation | None, keep=()):
    """:func:`pamjax.outdir.staged_output`, with the invocation's ``run.json`` added to the outputs."""
    with outdir.staged_output(path, keep=keep) as tmp:
        yield tmp
        if invocation is not None:
            outdir.write_json(tmp / "run.json", invocation.record())
