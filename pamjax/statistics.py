"""What a sweep's samples say: metric columns, their statistics, specifications and yield,
rank correlations of metrics with the drawn parameters."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from .params import ParameterError

SCALAR_METRICS = (
    "cost_deg2",
    "L2_deg",
    "eM_deg",
    "eF_deg",
    "u_tv_per_s",
    "u_reversals_per_s",
    "valve_switches_per_s",
    "pressure_rmse_kpa",
)


def metric_columns(metrics: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Flatten per-axis metrics into named columns (``L2_deg_x``, ``L2_deg_y``, ...)."""
    cols = {}
    for name in SCALAR_METRICS:
        v = np.asarray(metrics[name], float)
        if v.ndim == 2:
            cols[f"{name}_x"], cols[f"{name}_y"] = v[:, 0], v[:, 1]
        else:
            cols[name] = v
    return cols


def statistics(cols: Mapping[str, np.ndarray], ok: np.ndarray) -> dict:
    """mean, p50, p95, p99, max of each column over the non-diverged samples (None if none)."""
    out = {}
    for name, v in cols.items():
        x = v[ok & np.isfinite(v)]
        if x.size == 0:
            out[name] = {k: None for k in ("mean", "p50", "p95", "p99", "max")}
        else:
            out[name] = {
                "mean": float(x.mean()),
                "p50": float(np.percentile(x, 50)),
                "p95": float(np.percentile(x, 95)),
                "p99": float(np.percentile(x, 99)),
                "max": float(x.max()),
            }
    return out


def parse_spec(text: str) -> tuple[str, str, float]:
    """``"L2_deg<=0.3"`` → (metric, op, bound); ops ``<=``, ``<``, ``>=``, ``>``."""
    for op in ("<=", ">=", "<", ">"):
        if op in text:
            name, bound = text.split(op, 1)
            name = name.strip()
            if name not in SCALAR_METRICS and not any(name == f"{m}_{a}" for m in SCALAR_METRICS for a in "xy"):
                raise ParameterError(f"--spec {text!r}: unknown metric {name!r}; known: {', '.join(SCALAR_METRICS)}")
            try:
                value = float(bound)
            except ValueError:
                raise ParameterError(f"--spec {text!r}: bound {bound.strip()!r} is not a number") from None
            if not math.isfinite(value):
                raise ParameterError(f"--spec {text!r}: bound must be a finite number")
            return name, op, value
    raise ParameterError(f"--spec {text!r}: expected METRIC<=VALUE (or <, >=, >)")


def meets(metrics: Mapping[str, np.ndarray], specs: Sequence[tuple[str, str, float]]) -> np.ndarray:
    """Boolean (n,): not diverged and every spec holds (on every axis for per-axis metrics)."""
    ops = {"<=": np.less_equal, "<": np.less, ">=": np.greater_equal, ">": np.greater}
    ok = ~np.asarray(metrics["diverged"], bool)
    cols = metric_columns(metrics)
    for name, op, bound in specs:
        if name in cols:
            ok &= ops[op](np.nan_to_num(cols[name], nan=np.inf if op[0] == "<" else -np.inf), bound)
        else:
            for a in "xy":
                ok &= ops[op](np.nan_to_num(cols[f"{name}_{a}"], nan=np.inf if op[0] == "<" else -np.inf), bound)
    return ok


def rank_correlation(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Spearman's ρ (average ranks for ties) and its two-sided p-value, by ``scipy.stats.spearmanr``;
    (NaN, NaN) with fewer than 3 samples or a constant side."""
    from scipy.stats import spearmanr

    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan"), float("nan")
    res = spearmanr(x, y)
    return float(res.statistic), float(res.pvalue)
