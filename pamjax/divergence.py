"""Why a rollout stopped: one enumeration of the divergence causes, their names and messages.

A rollout that diverges is flagged, never raised (:mod:`pamjax.simulate`): its trace carries the
cause as an integer code (traced, so a batch keeps going), and reports turn the code into the
name and message here. The model is diffrax's ``RESULTS``: one place that says what each code means.
"""

from __future__ import annotations

import enum


class Divergence(enum.IntEnum):
    """The codes of ``Trace.diverged_cause``; ``name.lower()`` is what reports and samples.csv write."""

    NONE = 0
    NAN = 1
    PRESSURE = 2
    POSTURE = 3

    @property
    def label(self) -> str:
        return self.name.lower()

    @property
    def message(self) -> str:
        return MESSAGES[self]


MESSAGES = {
    Divergence.NONE: "did not diverge",
    Divergence.NAN: "the state became non-finite (NaN or infinite)",
    Divergence.PRESSURE: "a chamber pressure left [−p_atm, 1.5 p_s] (below vacuum or above 1.5 × the supply)",
    Divergence.POSTURE: "the posture passed geometry.posture_limit",
}

# names in code order: what metrics.json and samples.csv write for each code
NAMES = tuple(c.label for c in Divergence)
