"""Rig logs: the time-series CSV of docs/architecture.md (what ``pamjax simulate`` writes).

Columns: ``t_s``; per muscle i = 1..3 ``l{i}_m``, ``p{i}_kpa``, ``u{i}``; ``theta_x_deg``,
``theta_y_deg`` and the reference ``theta_ref_x_deg``, ``theta_ref_y_deg``. ``#`` lines are comments.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math

import numpy as np

from .errors import InputError

TRACE_COLUMNS = (
    ["t_s"]
    + [f"l{i}_m" for i in (1, 2, 3)]
    + [f"p{i}_kpa" for i in (1, 2, 3)]
    + [f"u{i}" for i in (1, 2, 3)]
    + ["theta_x_deg", "theta_y_deg", "theta_ref_x_deg", "theta_ref_y_deg"]
)


class LogError(InputError):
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
    data, _ = _read_table(path, None)
    missing = [c for c in required if c not in data]
    if missing:
        raise LogError(f"{path}: missing column(s) {', '.join(missing)}")
    return data


# ---- static force tests ------------------------------------------------------------------------

PRESSURE_UNITS = {"pa": 1.0, "kpa": 1e3, "bar": 1e5, "mpa": 1e6}
CONTRACTION_RANGE = (-0.2, 0.45)  # stretched up to 20 %, contracted up to 45 %: beyond is not a muscle
# a muscle's tension and its end-stop compression, N: beyond it a column holds another unit or garbage
FORCE_RANGE = (-1e5, 1e5)
PRESSURE_RANGE = (-101325.0, 2e6)  # gauge Pa: no vacuum below absolute zero, no shop air above 20 bar


def parse_columns(spec: str) -> list[str]:
    """``--columns "contraction,pressure_kpa,force_n"``: names of a headerless file's columns, in order."""
    names = [c.strip() for c in spec.split(",")]
    if not names or any(not c for c in names) or len(set(names)) != len(names):
        raise LogError(f"--columns {spec!r}: expected distinct comma-separated column names")
    return names


def _read_table(path, columns: list[str] | None) -> tuple[dict[str, np.ndarray], dict[str, list[int]]]:
    """Columns of a CSV (header row, or ``columns`` for a headerless file) or an NPZ, with line numbers."""
    path = str(path)
    import os
    import zipfile

    if os.path.isdir(path):
        raise LogError(f"{path}: is a directory, not a log file")
    if not os.path.exists(path):
        raise LogError(f"{path}: file not found")
    if path.endswith(".npz"):
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: np.asarray(z[k], float) for k in z.files}
        except (OSError, ValueError, TypeError, EOFError, KeyError, zipfile.BadZipFile) as e:
            raise LogError(f"{path}: cannot read NPZ ({type(e).__name__}: {e})") from None
        for k, v in data.items():  # a column each: a table flattened row by row would interleave them
            if v.ndim != 1:
                raise LogError(f"{path}: array {k} has shape {v.shape}; each array of a log is one column (1-D)")
        sizes = {v.size for v in data.values()}
        if len(sizes) > 1:
            raise LogError(f"{path}: arrays have different lengths {sorted(sizes)}")
        for k, v in data.items():
            bad = np.nonzero(~np.isfinite(v))[0]
            if bad.size:
                raise LogError(f"{path}: array {k}: NaN or infinite value at index {bad[0]}")
        n = next(iter(sizes)) if sizes else 0
        return data, {k: list(range(n)) for k in data}
    try:
        # utf-8-sig: a byte-order mark (what spreadsheet programs write for "CSV UTF-8") is not data
        with open(path, newline="", encoding="utf-8-sig") as fh:
            lines = fh.read().splitlines()
    except UnicodeDecodeError as e:
        raise LogError(f"{path}: not a UTF-8 text file (byte {e.start}: {e.reason}); expected a CSV") from None
    except OSError as e:
        raise LogError(f"{path}: cannot read ({e.strerror})") from None
    numbered = [(n, s) for n, s in enumerate(lines, start=1) if s.strip() and not s.lstrip().startswith("#")]
    rows = list(csv.reader(io.StringIO("\n".join(s for _, s in numbered))))
    if columns is None:
        if not rows:
            raise LogError(f"{path}: no header row")
        header, body, body_lines = [h.strip() for h in rows[0]], rows[1:], [n for n, _ in numbered[1:]]
    else:
        header, body, body_lines = columns, rows, [n for n, _ in numbered]
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise LogError(f"{path}: duplicated column(s) {', '.join(dup)} in the header")
    if any(not c for c in header):
        raise LogError(f"{path}: empty column name in the header")
    data = {c: [] for c in header}
    for lineno, row in zip(body_lines, body):
        if len(row) != len(header):
            raise LogError(f"{path}: line {lineno}: {len(row)} cells, expected {len(header)}")
        for c, cell in zip(header, row):
            try:
                x = float(cell)
            except ValueError:
                raise LogError(f"{path}: line {lineno}: column {c}: non-numeric value {cell.strip()!r}") from None
            if not math.isfinite(x):
                raise LogError(f"{path}: line {lineno}: column {c}: NaN or infinite value")
            data[c].append(x)
    return {c: np.asarray(v) for c, v in data.items()}, {c: body_lines for c in header}


def _pressure_column(path, data, prefix="pressure"):
    found = [c for c in data if c.startswith(prefix + "_")]
    if not found:
        raise LogError(f"{path}: missing column {prefix}_kpa (or {prefix}_pa, _bar, _mpa)")
    col = found[0]
    unit = col[len(prefix) + 1 :].lower()
    if unit not in PRESSURE_UNITS:
        raise LogError(f"{path}: column {col}: unknown unit {unit!r}; known: {', '.join(PRESSURE_UNITS)}")
    return col, data[col] * PRESSURE_UNITS[unit]


def _check_range(path, name, values, lines, lo, hi, unit=""):
    bad = np.nonzero((values < lo) | (values > hi))[0]
    if bad.size:
        i = bad[0]
        raise LogError(
            f"{path}: line {lines[i]}: {name} = {values[i]:g}{unit} is outside the physical range [{lo:g}, {hi:g}]{unit}"
        )


def read_force_log(path, nominal_length: float | None = None, columns: str | None = None):
    """A static force test: returns (contraction (N,), gauge pressure (N,) Pa, force (N,) N).

    Columns: ``contraction`` (or ``length_m`` with ``nominal_length``), ``pressure_kpa`` (or
    ``_pa``, ``_bar``, ``_mpa``), ``force_n``. ``columns`` names the columns of a headerless file.
    """
    data, lines = _read_table(path, parse_columns(columns) if columns else None)
    if "contraction" in data:
        eps = data["contraction"]
        eps_lines = lines["contraction"]
    elif "length_m" in data:
        if nominal_length is None:
            raise LogError(f"{path}: column length_m needs --nominal-length (the muscle's rest length L0 in m)")
        eps = (nominal_length - data["length_m"]) / nominal_length
        eps_lines = lines["length_m"]
    else:
        raise LogError(f"{path}: missing column contraction (or length_m with --nominal-length)")
    if "force_n" not in data:
        raise LogError(f"{path}: missing column force_n")
    pcol, p = _pressure_column(path, data)
    _check_range(path, "contraction", eps, eps_lines, *CONTRACTION_RANGE)
    _check_range(path, pcol, p, lines[pcol], *PRESSURE_RANGE, unit=" Pa")
    _check_range(path, "force_n", data["force_n"], lines["force_n"], *FORCE_RANGE, unit=" N")
    return eps, p, data["force_n"]


def _time_column(path, data: dict, lines: dict, need: list[str], why: str = ""):
    """(t, its steps) of a time-series log that has every column of ``need`` and a time column
    ``t_s`` of at least two strictly increasing samples; LogError naming the line otherwise."""
    missing = [c for c in need if c not in data]
    if missing:
        raise LogError(f"{path}: missing column(s) {', '.join(missing)}{why}")
    t = data["t_s"]
    if t.size < 2:
        raise LogError(f"{path}: needs at least two samples")
    dt = np.diff(t)
    bad = np.nonzero(dt <= 0)[0]
    if bad.size:
        i = bad[0] + 1
        what = "duplicated" if dt[bad[0]] == 0 else "non-increasing"
        raise LogError(f"{path}: line {lines['t_s'][i]}: {what} time t_s = {t[i]:g} after {t[i - 1]:g}")
    return t, dt


def read_timeseries_log(path, columns: str | None = None):
    """A time-series rig log: dict with t (T,), l (T, 3) m, p (T, 3) Pa, u (T, 3)."""
    data, lines = _read_table(path, parse_columns(columns) if columns else None)
    need = ["t_s"] + [f"l{i}_m" for i in (1, 2, 3)] + [f"u{i}" for i in (1, 2, 3)]
    t, _ = _time_column(path, data, lines, need)
    p = []
    for i in (1, 2, 3):
        col, pi = _pressure_column(path, data, prefix=f"p{i}")
        _check_range(path, col, pi, lines[col], *PRESSURE_RANGE, unit=" Pa")
        p.append(pi)
    for i in (1, 2, 3):
        _check_range(path, f"u{i}", data[f"u{i}"], lines[f"u{i}"], -1.0, 1.0)
        _check_range(path, f"l{i}_m", data[f"l{i}_m"], lines[f"l{i}_m"], -1.0, 1.0, unit=" m")
    return {
        "t": t,
        "l": np.column_stack([data[f"l{i}_m"] for i in (1, 2, 3)]),
        "p": np.column_stack(p),
        "u": np.column_stack([data[f"u{i}"] for i in (1, 2, 3)]),
    }


# ---- rig logs (posture, commands, pressures) ---------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RigLog:
    """A rig log on a uniform grid: t (T,) s, theta (T, 2) rad, u (T, 3), p (T, 3) Pa or None."""

    t: np.ndarray
    theta: np.ndarray
    u: np.ndarray
    p: np.ndarray | None
    source: str = "log"

    @property
    def period(self) -> float:
        return float(self.t[1] - self.t[0])


def read_rig_log(path, columns: str | None = None) -> RigLog:
    """Read the rig-log CSV (``pamjax simulate``'s trace format; pressures optional)."""
    data, lines = _read_table(path, parse_columns(columns) if columns else None)
    need = ["t_s", "theta_x_deg", "theta_y_deg", "u1", "u2", "u3"]
    t, dt = _time_column(path, data, lines, need, " (posture and valve commands are required)")
    period = float(np.median(dt))
    if np.max(np.abs(dt - period)) > 1e-6 * period + 1e-9:
        i = int(np.argmax(np.abs(dt - period))) + 1
        raise LogError(
            f"{path}: line {lines['t_s'][i]}: non-uniform time step ({dt[i - 1]:g} s, the log's is {period:g} s); "
            "fit rig needs one sample per control period"
        )
    u = np.column_stack([data[f"u{i}"] for i in (1, 2, 3)])
    if np.any(np.abs(u) > 1):
        raise LogError(f"{path}: commands u1..u3 must lie in [-1, 1]")
    theta = np.deg2rad(np.column_stack([data["theta_x_deg"], data["theta_y_deg"]]))
    have_p = [any(c.startswith(f"p{i}_") for c in data) for i in (1, 2, 3)]
    if any(have_p) and not all(have_p):
        raise LogError(f"{path}: pressure columns for some muscles only; give all three or none")
    p = None
    if all(have_p):
        p = np.column_stack([_pressure_column(path, data, prefix=f"p{i}")[1] for i in (1, 2, 3)])
    return RigLog(t=t, theta=theta, u=u, p=p, source=str(path))


def write_rig_log(path, log: RigLog, comment: str = "") -> None:
    """Write a :class:`RigLog` as the rig-log CSV (``t_s``, ``p{i}_kpa`` if logged, ``u{i}``, posture)."""
    cols = (
        ["t_s"]
        + ([f"p{i}_kpa" for i in (1, 2, 3)] if log.p is not None else [])
        + ["u1", "u2", "u3", "theta_x_deg", "theta_y_deg"]
    )
    with open(path, "w", newline="", encoding="utf-8") as fh:
        for line in comment.splitlines():
            fh.write(f"# {line}\n")
        w = csv.writer(fh)
        w.writerow(cols)
        deg = np.rad2deg(log.theta)
        for k in range(log.t.size):
            row = [log.t[k]] + (list(log.p[k] / 1e3) if log.p is not None else []) + list(log.u[k]) + list(deg[k])
            w.writerow([repr(float(v)) for v in row])
