"""Rig logs: the time-series CSV of ARCHITECTURE.md (what ``pamjax simulate`` writes).

Columns: ``t_s``; per muscle i = 1..3 ``l{i}_m``, ``p{i}_kpa``, ``u{i}``; ``theta_x_deg``,
``theta_y_deg`` and the reference ``theta_ref_x_deg``, ``theta_ref_y_deg``. ``#`` lines are comments.
"""

from __future__ import annotations

import csv
import io
import math

import numpy as np

TRACE_COLUMNS = (
    ["t_s"]
    + [f"l{i}_m" for i in (1, 2, 3)]
    + [f"p{i}_kpa" for i in (1, 2, 3)]
    + [f"u{i}" for i in (1, 2, 3)]
    + ["theta_x_deg", "theta_y_deg", "theta_ref_x_deg", "theta_ref_y_deg"]
)


class LogError(ValueError):
    """A log file is malformed; the message names the file and line."""


def trace_table(trace) -> np.ndarray:
    """The columns of :data:`TRACE_COLUMNS` as a (T, 14) float array."""
    return np.column_stack(
        [
            np.asarray(trace.t),
            np.asarray(trace.l),
            np.asarray(trace.p) / 1e3,
            np.asarray(trace.u),
            np.rad2deg(np.asarray(trace.theta)),
            np.rad2deg(np.asarray(trace.theta_ref)),
        ]
    )


def write_trace_csv(path, trace, comment: str = "") -> None:
    table = trace_table(trace)
    with open(path, "w", newline="") as fh:
        for line in comment.splitlines():
            fh.write(f"# {line}\n")
        w = csv.writer(fh)
        w.writerow(TRACE_COLUMNS)
        for row in table:
            w.writerow([repr(float(x)) for x in row])


def read_csv_columns(path, required) -> dict[str, np.ndarray]:
    """Read a headed CSV with ``#`` comments; check required columns, numbers, finiteness."""
    try:
        with open(path, newline="") as fh:
            lines = fh.read().splitlines()
    except OSError as e:
        raise LogError(f"{path}: cannot read ({e.strerror})") from None
    numbered = [(n, s) for n, s in enumerate(lines, start=1) if s.strip() and not s.lstrip().startswith("#")]
    if not numbered:
        raise LogError(f"{path}: no header row")
    reader = csv.reader(io.StringIO("\n".join(s for _, s in numbered)))
    rows = list(reader)
    header = [h.strip() for h in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise LogError(f"{path}: line {numbered[0][0]}: missing column(s) {', '.join(missing)}")
    data = {c: [] for c in header}
    for (lineno, _), row in zip(numbered[1:], rows[1:]):
        if len(row) != len(header):
            raise LogError(f"{path}: line {lineno}: {len(row)} cells, header has {len(header)}")
        for c, cell in zip(header, row):
            try:
                x = float(cell)
            except ValueError:
                raise LogError(f"{path}: line {lineno}: column {c}: non-numeric value {cell!r}") from None
            if not math.isfinite(x):
                raise LogError(f"{path}: line {lineno}: column {c}: NaN or infinite value")
            data[c].append(x)
    return {c: np.asarray(v) for c, v in data.items()}
