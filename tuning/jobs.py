"""The three fits of ``pamjax fit`` as library calls with one typed result, :class:`FitReport`.

* :func:`force_fit`: the static force curve A(l)p + F_r(l) from a bench log (:func:`pamjax.tuning.fit.fit_force`);
* :func:`volume_fit`: the volume curve (and optionally valve and gas constants) from pressure
  transients (:func:`pamjax.tuning.fit.fit_volume`);
* :func:`rig_fit`: the rig's parameters from its own running log (:func:`pamjax.tuning.identify.identify`).

Each reads its log, checks the request (raising :class:`pamjax.errors.InputError` subclasses),
fits, and returns a :class:`FitReport` that holds the numbers and writes the files of ``--out``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pamjax import inputs
from pamjax.errors import UsageError
from pamjax.logs import read_force_log, read_rig_log, read_timeseries_log
from pamjax.outdir import write_json
from pamjax.plant import control_period_problem
from pamjax.plotting import plot_rig_fit

from . import fit as fitting
from . import identify as ident


@dataclasses.dataclass(frozen=True)
class FitReport:
    """A finished fit. kind: force | volume | rig; result: the fit's numbers (params, stderr,
    RMS, held-out RMS, convergence, parameters at a bound, …: what ``fit.json`` holds); lines: what
    the command prints; rig_toml: (parameters, comment) of the fitted rig file, or None; extra:
    further files (name → text); plot: draws ``fit.png`` into a path."""

    kind: str
    result: dict
    lines: tuple
    rig_toml: tuple | None
    plot: Callable
    extra: dict = dataclasses.field(default_factory=dict)
    record: dict = dataclasses.field(default_factory=dict)  # settings fit.json keeps besides the result

    def write(self, folder: Path, run: dict | None = None) -> list[str]:
        """``fit.json`` (with ``run``), ``fit.png``, ``rig.toml`` when there is one, and the extras."""
        write_json(folder / "fit.json", {**self.result, **self.record, **({"run": run} if run is not None else {})})
        self.plot(folder / "fit.png")
        names = ["fit.json", "fit.png"]
        if self.rig_toml is not None:
            fitting.write_rig_toml(folder / "rig.toml", *self.rig_toml)
            names.append("rig.toml")
        for name, text in self.extra.items():
            (folder / name).write_text(text, encoding="utf-8")
            names.append(name)
        return names

    def verdict(self, allow: bool) -> tuple[int, str | None]:
        """The exit code of a finished fit and the warning to print: 0, or 3 when it did not converge
        or a parameter sits on a bound, unless ``allow`` (``--allow-unconverged``)."""
        problems = self.problems()
        if not problems:
            return 0, None
        return 0 if allow else 3, (
            f"pamjax: warning: fit not trustworthy: {'; '.join(problems)}. Check the log's units and columns"
            + ("" if allow else "; outputs written, exit code 3 (--allow-unconverged accepts them)")
        )

    def problems(self) -> list[str]:
        """Why the fit should not be trusted: no convergence, a parameter on a bound (empty: none)."""
        out = []
        if not self.result.get("converged", True):
            out.append("the solver did not converge")
        if self.result.get("at_bounds"):
            out.append(
                f"{', '.join(self.result['at_bounds'])} ended on a bound of the allowed range (the box, not the data, set it)"
            )
        return out


def _params_line(result: dict) -> str:
    return ", ".join(f"{k} = {v:.6g} ± {result['stderr'][k]:.2g}" for k, v in result["params"].items())


def force_fit(
    log,
    base,
    *,
    model: str = "tondu",
    diameter: float | None = None,
    nominal_length: float | None = None,
    length_from_rig: bool = False,
    columns: str | None = None,
    huber: float | None = None,
    folds: int = 5,
    contraction_range: str | None = None,
    seed: int = 0,
    progress: bool = False,
) -> FitReport:
    """The muscle force model fitted to a static bench log (contraction or length, pressure, force).

    ``diameter`` and ``nominal_length`` default to ``base``'s (the length only with
    ``length_from_rig``: a log in absolute lengths needs the rest length it was measured from)."""
    if diameter is not None and not 1e-3 <= diameter <= 0.5:
        raise UsageError(f"--nominal-diameter {diameter}: outside the allowed range [0.001, 0.5] m")
    if nominal_length is not None and not 0.01 <= nominal_length <= 10:
        raise UsageError(f"--nominal-length {nominal_length}: outside the allowed range [0.01, 10] m")
    if huber is not None and not huber > 0:
        raise UsageError(f"--huber {huber}: must be a positive force in N")
    inputs.at_least("--folds", folds, 2)
    if nominal_length is None and length_from_rig:
        nominal_length = float(base.muscle.rest_length)
    eps, p, force = read_force_log(log, nominal_length, columns)
    if contraction_range:
        lo, hi = inputs.value_range(contraction_range, "--contraction-range")
        keep = (eps >= lo) & (eps <= hi)
        eps, p, force = eps[keep], p[keep], force[keep]
    diameter = float(base.muscle.diameter) if diameter is None else diameter
    fit = fitting.fit_force(eps, p, force, model=model, diameter=diameter, huber=huber, folds=folds, seed=seed, progress=progress)
    overrides = fitting.rig_overrides(fit)
    result = fit.report
    comment = (
        f"muscle force fit ({result['model']}) of {log}\n"
        f"RMS {result['rms_n']:.1f} N, held-out RMS {result['heldout_rms_n']:.1f} N, n = {result['n']}"
    )
    lines = (
        f"{result['model']}: {_params_line(result)}",
        f"RMS {result['rms_n']:.1f} N, R² {result['r2']:.4f}, held-out RMS {result['heldout_rms_n']:.1f} N "
        f"({result['folds']}-fold), n = {result['n']}",
    )
    return FitReport(
        "force",
        result,
        lines,
        (overrides, comment) if overrides else None,
        lambda path: fitting.plot_force_fit(path, eps, p, force, fit),
    )


def volume_fit(
    log,
    base,
    *,
    rig_overrides: dict | None = None,
    free: str | None = None,
    segment: int = 20,
    valve_mode: str = "pwm",
    columns: str | None = None,
    progress: bool = False,
) -> FitReport:
    """The volume curve (default free parameters :data:`pamjax.tuning.fit.VOLUME_DEFAULT`) fitted to
    pressure transients by multiple shooting over windows of ``segment`` control periods;
    ``rig.toml`` keeps the ``rig_overrides`` the fit started from, so it describes the whole rig."""
    names = inputs.free_names(free, fitting.VOLUME_DEFAULT)
    if segment < 2:
        raise UsageError(f"--segment {segment}: must be at least 2 control periods")
    data = read_timeseries_log(log, columns)
    period = float(np.median(np.diff(data["t"]))) if len(data["t"]) > 1 else float("nan")
    if problem := control_period_problem(period, str(log)):
        raise UsageError(problem)
    fit = fitting.fit_volume(data, base, free=names, segment=segment, valve_mode=valve_mode, progress=progress)
    result = fit.report
    start = {k: float(v) for k, v in (rig_overrides or {}).items()}
    comment = f"volume fit of {log}\nRMS {result['rms_kpa']:.3f} kPa, held-out RMS {result['heldout_rms_kpa']:.3f} kPa, n = {result['n']}"
    lines = (
        _params_line(result),
        f"RMS {result['rms_kpa']:.3g} kPa, held-out RMS {result['heldout_rms_kpa']:.3g} kPa, n = {result['n']}",
    )
    return FitReport(
        "volume", result, lines, ({**start, **result["params"]}, comment), lambda path: fitting.plot_volume_fit(path, fit)
    )


def rig_fit(
    log,
    base,
    *,
    free: str | None = None,
    window: float | None = None,
    validate=None,
    valve_mode: str = "pwm",
    loss: str = "linear",
    columns: str | None = None,
    seed: int = 0,
    progress: bool = False,
    force_model: str = "tondu",
    per_muscle: bool = False,
) -> FitReport:
    """The rig's parameters (default :data:`pamjax.tuning.identify.RIG_DEFAULT_FREE`) from its own log,
    with identifiability, a held-out score on ``validate`` (a second log; default every fifth window)
    and the model's adequacy. ``force_model`` ``"tondu4"`` also frees the curve's ε³, ε⁴ terms
    (:data:`pamjax.tuning.identify.FORCE_MODELS`), ``per_muscle`` one force gain per muscle."""
    from pamjax.params import to_table

    window = 1.0 if window is None else window
    if not (window > 0 and math.isfinite(window)):
        raise UsageError(f"--window {window}: must be a positive number of seconds")
    if force_model not in ident.FORCE_MODELS:
        raise UsageError(f"--force-model {force_model!r}: allowed: {', '.join(ident.FORCE_MODELS)}")
    listed = inputs.free_names(free, ident.RIG_DEFAULT_FREE)
    extra = ident.FORCE_MODELS[force_model] + (ident.PER_MUSCLE if per_muscle else ())
    names = ident.check_free(tuple(listed) + tuple(n for n in extra if n not in listed), base)
    data = read_rig_log(log, columns)
    val = read_rig_log(validate, columns) if validate else None
    ident.check_request(data, window, val)
    fit = ident.identify(
        data, base, free=names, window_s=window, validate=val, valve_mode=valve_mode, loss=loss, progress=progress
    )
    result = fit.report
    held = result["heldout"] or {}
    comment = (
        f"rig identified by pamjax fit rig from {log}\nfree: {', '.join(names)}\n"
        f"held-out posture RMS {held.get('theta_deg', float('nan')):.4g} deg "
        f"(start {held.get('start_theta_deg', float('nan')):.4g} deg)"
    )
    und = result["identifiability"]["undetermined"]
    lines = (
        *(f"{f} = {result['params'][f]:.6g} ± {result['stderr'][f]:.2g} (start {result['start'][f]:.6g})" for f in names),
        f"posture RMS {result['rms']['theta_deg']:.4g}° (start {result['nominal']['theta_deg']:.4g}°)"
        + (f"; held-out {held['theta_deg']:.4g}° (start {held['start_theta_deg']:.4g}°)" if held else ""),
        f"determined: {', '.join(result['identifiability']['determined']) or 'none'}"
        + (f"; not determined by this log: {', '.join(und)}" if und else ""),
        *(
            [
                f"open loop from the logged state, {ol['horizon_s']:g} s ahead: posture RMS {ol['theta_deg']:.4g}° "
                f"(start {ol['start_theta_deg']:.4g}°)"
            ]
            if (ol := held.get("open_loop"))
            else []
        ),
        f"model adequacy: {result['adequacy']['verdict']}",
        f"identified in {result['seconds']:.0f} s",
    )
    record = {
        "log": str(log),
        "validate": validate,
        "window_s": window,
        "seed": seed,
        "loss": loss,
        "free": list(names),
        "force_model": force_model,
        "per_muscle": per_muscle,
    }
    return FitReport(
        "rig",
        result,
        lines,
        (to_table(fit.rig), comment),
        lambda path: plot_rig_fit(path, fit, base),
        {"uncertainty.toml": ident.uncertainty_toml(result)},
        record,
    )
