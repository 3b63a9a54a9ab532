"""Progress on stderr for the long jobs: a tqdm bar (count, rate, ETA) where a person watches.

Bars are drawn only when stderr is a terminal (and the caller did not ask for quiet), so logs,
pipes and CI stay clean. The first call of a jitted function compiles: callers label that
phase (``desc`` "compiling …") so its minutes are not mistaken for the rate of the real work.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


def wanted(quiet: bool = False) -> bool:
    """True when progress should be drawn: not ``quiet`` and stderr is a terminal."""
    stream = sys.stderr
    return not quiet and bool(getattr(stream, "isatty", lambda: False)())


def bar(total: int, desc: str, unit: str, enabled: bool = True, initial: int = 0) -> tqdm:
    """A progress bar on stderr (disabled: every call is a no-op)."""
    return tqdm(
        total=total, desc=desc, unit=unit, initial=initial, disable=not enabled, file=sys.stderr, dynamic_ncols=True, leave=True
    )
