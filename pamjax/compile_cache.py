"""A persistent cache of compiled XLA programs, so that a command compiles each program once per machine.

Compilation is most of a short ``pamjax`` run: the gradient tuner's cost and gradient take
20–55 s to compile on a 2-core CPU, the sweeps and the identification 10–30 s each, and every new
process compiles them again. JAX can store what XLA compiled on disk, keyed by the program, the
XLA flags, the devices and the JAX version, and load it in the next process instead of compiling
(``jax_compilation_cache_dir``); the loaded program is the same machine code, so results are the
same to the bit. The ``pamjax`` command switches it on (:func:`enable`); the library does not, since
a library's import should not decide where its caller's files go (``pamjax.compile_cache.enable()``
does it for a script).

Where: ``$PAMJAX_COMPILE_CACHE`` if set (a folder; ``off`` switches the cache off), else
``$XDG_CACHE_HOME/pamjax/xla`` (``~/.cache/pamjax/xla``). Programs that compile in under
:data:`MIN_COMPILE_S` are not stored (loading them would not pay); the folder is kept under
:data:`MAX_BYTES` by evicting the least recently used programs, under a file lock, so several
processes may share it. A program compiled on another CPU (other instruction-set features) is
refused by XLA's loader and compiled afresh, so a folder shared between machines is safe, if not useful.

``pamjax bench`` does not use it: it measures compilation.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV = "PAMJAX_COMPILE_CACHE"
OFF = ("off", "0", "false", "no", "")
MIN_COMPILE_S = 1.0  # s: programs that compile faster than this are not stored
MAX_BYTES = 2 * 2**30  # the folder's size bound; the tuner's largest program is about 1.3 MB


def default_dir() -> Path:
    """``$XDG_CACHE_HOME/pamjax/xla``, or ``~/.cache/pamjax/xla`` without it."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pamjax" / "xla"


def configured_dir() -> Path | None:
    """The folder :func:`enable` would use with no argument: ``$PAMJAX_COMPILE_CACHE`` or the
    default; None where the variable says ``off``."""
    value = os.environ.get(ENV)
    if value is None:
        return default_dir()
    if value.strip().lower() in OFF:
        return None
    return Path(value).expanduser()


def active_dir() -> Path | None:
    """The folder JAX's persistent cache uses in this process (None: none)."""
    import jax

    path = jax.config.jax_compilation_cache_dir
    return Path(path) if path and jax.config.jax_enable_compilation_cache else None


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Store compiled programs in ``path`` (default :func:`configured_dir`) and load them from there.

    Returns the folder, or None where the cache is off (``$PAMJAX_COMPILE_CACHE=off``) or the
    folder cannot be created or written (a warning on stderr names it; the run goes on without a
    cache). JAX reads the setting once, at the process's first compilation: a process that has
    compiled already, or whose cache is set already, keeps the folder it has (returned).
    """
    import jax

    current = active_dir()
    if current is not None:
        return current
    folder = configured_dir() if path is None else Path(path).expanduser()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        print(f"pamjax: compile cache {folder} is not writable ({e.strerror}); compiling without it", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return folder


def disable() -> None:
    """No persistent cache in this process, whatever the environment sets (``JAX_COMPILATION_CACHE_DIR``
    included); effective before the process's first compilation."""
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
