"""The one base class of every error caused by what a user gave pamjax.

A parameter path or value out of range, a malformed log, a fit the data cannot support, an
``--out`` folder pamjax must not touch, a checkpoint of another run, a bad cluster description:
each raises a subclass of :class:`InputError`, whose message names the field (or file) and the
allowed range. The command line catches this one class, prints the message as one line and exits
with code 2; Python callers can catch it the same way, or the specific subclass.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input: the message names the field or file and what is allowed (exit code 2 at the command line)."""


class UsageError(InputError):
    """A command-line option or setting that is not one of the specific kinds below."""


class CheckpointError(InputError):
    """A saved chunk or checkpoint cannot be read (corrupt, truncated, or another run's)."""
