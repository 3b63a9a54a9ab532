"""Whole jobs as library functions with typed results: one simulation, a Monte Carlo study.

Each returns a frozen result that holds the numbers (for Python callers) and can write the
files the command line writes (:meth:`write`), so ``pamjax simulate`` and ``pamjax sweep`` are
thin handlers over :func:`simulation` and :func:`sweep_study`, and a script gets the same
objects without going through files.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from . import metrics as metrics_mod
from . import statistics
from . import sweep as sweep_mod
from . import uncertainty as unc
from . import worst_case as worst_mod
from .outdir import write_json
from .params import Rig, nominal_rig, set_path
from .plant import SimConfig
from .simulate import Scenario, Trace, controller_model, model_name, simulate


@dataclasses.dataclass(frozen=True)
class SimulationResult:
    """One closed-loop run: its ``trace``, its ``metrics`` (:func:`pamjax.metrics.to_json` form),
    ``seconds`` it took (compilation included) and a ``title`` for its plot."""

    trace: Trace
    metrics: dict
    seconds: float
    title: str

    def write(self, folder: Path, run: dict | None = None, comment: str = "") -> list[str]:
        """``trace.csv``, ``metrics.json`` (with ``run``: how it was made) and ``trace.png``."""
        from .logs import write_trace_csv
        from .plotting import plot_trace

        write_trace_csv(folder / "trace.csv", self.trace, comment=comment)
        write_json(folder / "metrics.json", {**self.metrics, **({"run": run} if run is not None else {})})
        plot_trace(self.trace, folder / "trace.png", title=self.title)
        return ["trace.csv", "metrics.json", "trace.png"]

    def line(self) -> str:
        m = self.metrics
        return (
            f"done in {self.seconds:.1f} s: L2[e] = {m['L2_deg'][0]:.4f}°, {m['L2_deg'][1]:.4f}°; "
            f"e_M = {m['eM_deg'][0]:.4f}°, {m['eM_deg'][1]:.4f}°; diverged: {m['diverged']}"
        )


def simulation(
    controller, gains, rig: Rig, reference, *, duration: float, config: SimConfig, key, title: str = "", model="nominal"
):
    """Run ``controller`` on ``rig`` and measure it: a :class:`SimulationResult`.

    ``model``: the controller's model (:func:`pamjax.simulate.controller_model`: ``"nominal"``,
    the default of every command, ``"matched"`` or a rig)."""
    t0 = time.perf_counter()
    model = controller_model(model, rig)
    trace = simulate(controller, gains, rig, reference, duration=duration, model=model, config=config, key=key)
    trace.t.block_until_ready()
    seconds = time.perf_counter() - t0
    return SimulationResult(trace, metrics_mod.to_json(metrics_mod.metrics(trace, rig, config.control_period)), seconds, title)


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """A Monte Carlo study over an uncertainty set.

    paths: the uncertain parameters (P,); values (n, P) their draws; columns: metric name → (n,)
    (:func:`pamjax.statistics.metric_columns`); diverged (n,) bool and diverged_time_s (n,) s
    (inf if never), diverged_cause (n,) index into :data:`pamjax.metrics.DIVERGENCE_CAUSES`; rank: parameter → Spearman ρ with the tracking cost over the samples that did
    not diverge; summary: everything ``summary.json`` holds (statistics, yield, p-values, speed,
    and with them the sensitivity and worst case when asked for).
    """

    paths: tuple
    values: np.ndarray
    columns: dict
    diverged: np.ndarray
    diverged_time_s: np.ndarray
    diverged_cause: np.ndarray
    rank: dict
    summary: dict

    @property
    def n(self) -> int:
        return int(self.values.shape[0])

    def write(self, folder: Path, run: dict | None = None) -> list[str]:
        """``samples.csv`` (one row per sample, with whether, when and why it diverged),
        ``summary.json`` (with ``run``) and the plots."""
        from .metrics import DIVERGENCE_CAUSES
        from .plotting import plot_sweep

        with open(folder / "samples.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["sample", *self.paths, *self.columns, "diverged", "diverged_time_s", "diverged_cause"])
            for i in range(self.n):
                w.writerow(
                    [
                        i,
                        *map(repr, map(float, self.values[i])),
                        *(repr(float(self.columns[c][i])) for c in self.columns),
                        int(self.diverged[i]),
                        repr(float(self.diverged_time_s[i])),
                        DIVERGENCE_CAUSES[int(self.diverged_cause[i])],
                    ]
                )
        write_json(folder / "summary.json", {**self.summary, **({"run": run} if run is not None else {})})
        plot_sweep(self.columns, self.values, self.paths, self.diverged, folder, self.rank)
        return ["samples.csv", "summary.json", "histograms.png", "metric_vs_params.png", "sensitivity_ranking.png"]

    def line(self) -> str:
        s = self.summary
        return (
            f"{self.n} rollouts in {s['seconds']:.1f} s ({s['rollouts_per_s']:.1f}/s) after {s['compile_s']:.1f} s of "
            f"compilation, {s['n_diverged']} diverged" + (f", yield {s['yield']:.3f}" if s["yield"] is not None else "")
        )


def sweep_study(
    controller,
    gains,
    uset: unc.UncertaintySet,
    reference,
    *,
    n: int,
    key,
    duration: float,
    config: SimConfig = SimConfig(),
    chunk: int = 64,
    base: Rig | None = None,
    specs=(),
    sensitivity: bool = False,
    worst_case: bool = False,
    worst_starts: int = 4,
    worst_steps: int = 15,
    checkpoint_dir=None,
    progress: bool | None = None,
    writer: bool = True,
    model=None,
) -> SweepResult | None:
    """:func:`pamjax.sweep.sweep`, then the statistics, the yield against ``specs``
    (:func:`pamjax.statistics.parse_spec` triples), rank correlations with p-values, and, when
    asked for, the cost's gradient at the nominal point (``sensitivity``) and a projected-gradient
    worst case inside the box (``worst_case``, scored again on the exact path).

    With several processes every process runs the sweep; ``writer=False`` (the others) returns None
    after it. ``model``: the controller's model (:func:`pamjax.simulate.controller_model`;
    default: the set's ``mismatch`` decides).
    """
    base = nominal_rig() if base is None else base
    res = sweep_mod.sweep(
        controller,
        gains,
        uset,
        reference,
        n=n,
        key=key,
        duration=duration,
        config=config,
        chunk=chunk,
        base=base,
        checkpoint_dir=checkpoint_dir,
        progress=progress,
        model=model,
    )
    if not writer:
        return None
    cols = statistics.metric_columns(res.metrics)
    diverged = np.asarray(res.metrics["diverged"], bool)
    ok = ~diverged
    rank_p = {p: statistics.rank_correlation(res.values[ok, j], cols["cost_deg2"][ok]) for j, p in enumerate(uset.paths)}
    rank = {p: rho for p, (rho, _) in rank_p.items()}
    finite = lambda v: v if math.isfinite(v) else None  # noqa: E731
    summary: dict[str, Any] = {
        "n": n,
        "n_diverged": int(diverged.sum()),
        "seconds": res.seconds,  # the rollouts, compilation excluded
        "compile_s": res.compile_s,
        "rollouts_per_s": res.rollouts_per_s,
        "control_steps_per_s": res.rollouts_per_s * res.steps,
        "computed_this_run": res.computed,
        "devices": [str(d) for d in jax.devices()],
        "metrics": statistics.statistics(cols, ok),
        "yield": float(statistics.meets(res.metrics, specs).mean()) if specs else None,
        "spec": [f"{m}{op}{v:g}" for m, op, v in specs],
        "rank_correlation_with_cost": {k: finite(v) for k, v in rank.items()},
        # two-sided p-value of each ρ (scipy.stats.spearmanr); with 22 parameters, ~1 below 0.05 by chance
        "rank_correlation_p_value": {k: finite(pv) for k, (_, pv) in rank_p.items()},
        "mismatch": uset.mismatch,
        "model": model_name(model, uset.mismatch),
    }
    if worst_case or sensitivity:
        cfg_g = dataclasses.replace(config, valve_mode="average", smooth=True)
        sens = worst_mod.sensitivity(
            controller, gains, uset, reference, duration, cfg_g, base, key=jax.random.fold_in(key, 5), model=model
        )
        summary["sensitivity"] = {
            "cost_nominal_deg2": sens["cost"],
            "path": "average valves, smooth",
            "grad": dict(zip(uset.paths, map(float, sens["grad"]))),
            "grad_times_half_width": dict(zip(uset.paths, map(float, sens["scaled"]))),
        }
    if worst_case:
        wc = worst_mod.worst_case(
            controller,
            gains,
            uset,
            reference,
            duration,
            config,
            key=jax.random.fold_in(key, 7),
            starts=worst_starts,
            steps=worst_steps,
            base=base,
            progress=progress,
            model=model,
        )
        worst_rig = base
        for j, p in enumerate(uset.paths):
            worst_rig = set_path(worst_rig, p, float(wc["values"][j]))
        tr = Scenario(controller, gains, reference, duration, config, base, uset.mismatch, model).rollout(worst_rig, key)
        summary["worst_case"] = {
            "cost_deg2": wc["cost"],
            "values": dict(zip(uset.paths, map(float, wc["values"]))),
            "metrics": metrics_mod.to_json(metrics_mod.metrics(tr, worst_rig, config.control_period)),
            "sweep_max_cost_deg2": float(np.nanmax(cols["cost_deg2"][ok])) if ok.any() else None,
        }
    return SweepResult(
        tuple(uset.paths),
        np.asarray(res.values),
        cols,
        diverged,
        np.asarray(res.metrics["diverged_time_s"], float),
        np.asarray(res.metrics["diverged_cause"], int),
        rank,
        summary,
    )
