"""What a user types, turned into typed settings: overrides, gains, simulation config, references.

Every function here raises :class:`pamjax.errors.InputError` (a subclass) with a message that
names the field or flag and what is allowed, so the command line prints it as one line and exits
with code 2, and a Python caller gets the same check.

Overrides are dotted paths: rig parameters (``muscle.alpha0``), controller gains (``gains.k``;
vectors as ``gains.gamma2=20,2e6``) or simulation settings (``sim.substeps``). They come from
TOML files (or the ``gains.json`` that ``pamjax tune`` writes) and ``--set PATH=VALUE``; later
sources win.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

from .controllers import FEEDBACK
from .errors import InputError, UsageError


def _exact_int(value):
    """An integer setting: 10 and 10.0 are fine; 10.7, true and "ten" are not."""
    if isinstance(value, bool):
        raise ValueError(value)
    x = float(value)
    if not x.is_integer():
        raise ValueError(value)
    return int(x)


def _real(value):
    if isinstance(value, bool):
        raise ValueError(value)
    return float(value)


_exact_int.__name__ = "integer"
_real.__name__ = "number"
SIM_FIELDS = {
    "control_period": _real,
    "substeps": _exact_int,
    "measurement_delay": _exact_int,
    "chunk": _exact_int,
    "integrator": str,
    "remat": str,
}


def _looks_numeric(text: str) -> bool:
    """Whether ``text`` starts with a number ("8", "1e-3", "1,2,3")."""
    try:
        float(text.replace(",", " ").split()[0])
    except (IndexError, ValueError):
        return False
    return True


MAX_SEED = 2**63 - 1
MUSCLES = 3
MAX_DURATION_S = 3600.0
TRACE_BYTES_PER_STEP = 8 * 64  # a Trace row with the controller's diagnostics, float64, rounded up
# reverse mode's tape per rollout and control period checkpointed by chunks (remat "periods"): a
# bound on the state kept per period (0.4 KB per rig and period measured on the tuner's path, the
# default 100-period chunk: 11.5 MB for 8 rigs × 4000 periods), besides one chunk's whole tape;
# the whole tape's own bound is :meth:`pamjax.plant.SimConfig.tape_bytes_per_period`
TAPE_BYTES_PER_CHUNKED_STEP = 2 * 1024
SAMPLE_BYTES = 8 * 64  # one sweep sample's drawn parameters and metrics, float64, rounded up


def tape_bytes_per_step(config, steps: int, rollouts: int) -> int:
    """Reverse mode's tape per rollout and period for ``rollouts`` rollouts of ``steps`` periods
    under ``config`` (a :class:`pamjax.plant.SimConfig`, its ``remat`` resolved by
    :meth:`~pamjax.plant.SimConfig.remat_for`). By chunks the backward pass holds one chunk's
    whole tape at a time, so a chunk as long as the horizon costs what "none" does; that chunk is
    spread over the horizon here."""
    whole = config.tape_bytes_per_period()
    if config.remat_for(steps, rollouts) == "none":
        return whole
    one_chunk = whole * min(steps, config.chunk)
    return TAPE_BYTES_PER_CHUNKED_STEP + -(-one_chunk // max(steps, 1))


def seed_arg(text: str) -> int:
    """--seed: an integer in [0, 2^63 − 1] (what a JAX PRNG key holds)."""
    try:
        value = int(text)
    except ValueError:
        raise UsageError(f"--seed {text!r}: must be an integer in [0, {MAX_SEED}]") from None
    if not 0 <= value <= MAX_SEED:
        raise UsageError(f"--seed {text}: outside the allowed range [0, {MAX_SEED}]")
    return value


def load_table(path: str, flag: str = "--config") -> dict:
    """A --config file: TOML, or the JSON that ``pamjax tune`` writes (``gains.json``)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    from .params import read_text_file

    text = read_text_file(path, flag, "a TOML or JSON file")
    if path.endswith(".json"):
        try:
            table = json.loads(text)
        except json.JSONDecodeError as e:
            raise UsageError(f"{flag} {path}: invalid JSON: {e}") from None
        if not isinstance(table, dict):
            raise UsageError(f"{flag} {path}: expected an object of tables")
        return table
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"{flag} {path}: invalid TOML: {e}") from None


@dataclasses.dataclass(frozen=True)
class Overrides:
    """Dotted path → value (text or number), split by what it sets: ``rig``, ``gains`` (without the
    ``gains.`` prefix), ``sim`` (without ``sim.``); ``all`` keeps every path as given."""

    all: dict
    rig: dict
    gains: dict
    sim: dict

    @classmethod
    def collect(cls, config_files=(), sets=()) -> Overrides:
        """From TOML/JSON files first (merged in order), then ``PATH=VALUE`` assignments (which win)."""
        from .params import flatten_table, parse_assignment

        out: dict = {}
        for path in config_files or ():
            table = flatten_table(load_table(path))
            for key, value in table.items():
                # a file has types: a quoted number ("8") is a typo there, not a number (--set is text by nature)
                textual = key.startswith("sim.") and SIM_FIELDS.get(key[4:]) is str
                if isinstance(value, str) and not textual and _looks_numeric(value):
                    raise UsageError(f"{path}: {key} = {value!r} is a string; write the number without quotes ({key} = {value})")
            out.update(table)
        for item in sets or ():
            path, value = parse_assignment(item)
            out[path] = value
        rig, gains, sim = {}, {}, {}
        for path, value in out.items():
            if path.startswith("gains."):
                gains[path[6:]] = value
            elif path.startswith("sim."):
                sim[path[4:]] = value
            else:
                rig[path] = value
        return cls(out, rig, gains, sim)

    def for_record(self) -> dict:
        """JSON-safe copy of ``all`` (what ``run.json`` and the result files keep)."""
        return {k: (v if isinstance(v, (int, float, str, bool)) else repr(v)) for k, v in self.all.items()}

    def only_rig(self, what: str) -> None:
        """Refuse gain and simulation overrides where they would be ignored (``what`` names the job)."""
        if self.gains or self.sim:
            which = ", ".join(sorted([f"gains.{k}" for k in self.gains] + [f"sim.{k}" for k in self.sim]))
            raise UsageError(
                f"{what}: {which}: controller gains and simulation settings do not enter a fit (only rig parameters do)"
            )


def apply_gain_overrides(gains, overrides: dict):
    """``gains`` with ``name → value`` replaced, each checked against its declared range."""
    import jax.numpy as jnp
    import numpy as np

    from .params import check_path

    names = {f"gains.{f.name}": f for f in dataclasses.fields(gains)}
    for name, value in overrides.items():
        check_path(f"gains.{name}", names, what="gain")
        current = np.asarray(getattr(gains, name))
        items = value.split(",") if isinstance(value, str) else value if isinstance(value, (list, tuple)) else [value]
        try:
            arr = np.asarray([_real(v) for v in items])
        except (TypeError, ValueError):
            raise UsageError(f"gains.{name}: value {value!r} is not a number (or comma-separated numbers)") from None
        if arr.size == current.size:
            arr = arr.reshape(current.shape)
        elif arr.size == MUSCLES * current.size:  # one value (or vector) per muscle: a --per-muscle tune
            arr = arr.reshape((MUSCLES,) + current.shape)
        else:
            raise UsageError(
                f"gains.{name}: expected {current.size} value(s), shape {current.shape}, "
                f"or {MUSCLES * current.size} (one set per muscle)"
            )
        if not np.all(np.isfinite(arr)):
            raise UsageError(f"gains.{name}: value {value!r} is not finite")
        md = names[f"gains.{name}"].metadata
        lo, hi = md.get("lo", -math.inf), md.get("hi", math.inf)
        if np.any(arr < lo) or np.any(arr > hi):
            raise UsageError(
                f"gains.{name} = {value!r} is outside the allowed range [{lo:g}, {hi:g}] {md.get('unit', '')}".rstrip()
            )
        gains = dataclasses.replace(gains, **{name: jnp.asarray(arr, dtype=current.dtype)})
    for f in dataclasses.fields(gains):  # paired bounds stay ordered
        if f.name.endswith("_min") and hasattr(gains, f.name[:-4] + "_max"):
            lo_v, hi_v = np.asarray(getattr(gains, f.name)), np.asarray(getattr(gains, f.name[:-4] + "_max"))
            if np.any(lo_v >= hi_v):
                raise UsageError(f"gains.{f.name} must lie below gains.{f.name[:-4]}_max")
    return gains


def sim_config(base, overrides: dict):
    """``base`` (a :class:`pamjax.SimConfig`) with the ``sim.*`` overrides applied and checked."""
    from .params import check_path

    kwargs = {}
    for name, value in overrides.items():
        check_path(f"sim.{name}", {f"sim.{k}": v for k, v in SIM_FIELDS.items()}, what="sim setting")
        try:
            kwargs[name] = SIM_FIELDS[name](value)
        except (TypeError, ValueError):
            raise UsageError(f"sim.{name}: value {value!r} is not a valid {SIM_FIELDS[name].__name__}") from None
    try:
        return dataclasses.replace(base, **kwargs)
    except ValueError as e:
        raise UsageError(f"sim.{e}") from None


def rig(preset: str | None, overrides: dict):
    """The named rig (``nominal`` or ``realistic``) with the rig overrides applied."""
    from .params import preset_rig, with_overrides

    return with_overrides(preset_rig(preset or "nominal"), overrides)


@dataclasses.dataclass(frozen=True)
class ControllerModel:
    """What ``--model`` chose: ``model`` is ``"nominal"``, ``"matched"`` or a rig (from a FILE);
    ``label`` is how ``run.json`` and the reports name it (the two words, or the file's path)."""

    model: object
    label: str

    def record(self) -> dict:
        """The ``model`` entry of a report: the label, and for a file every rig value it set."""
        if isinstance(self.model, str):
            return {"model": self.label}
        from .params import nominal_rig, to_table

        nominal = to_table(nominal_rig())
        return {"model": self.label, "model_values": {k: v for k, v in to_table(self.model).items() if v != nominal[k]}}


def controller_model(text: str | None, mismatch: bool = True) -> ControllerModel:
    """``--model``: ``nominal``, ``matched`` or a rig config FILE (its rig paths applied to the
    nominal rig; ``[gains]`` and ``[sim]`` tables in it are ignored, so a ``rig.toml`` from
    ``pamjax fit rig`` or a ``--config`` file both work). Without the flag: ``nominal``, or
    ``matched`` where the uncertainty set says ``mismatch = false`` (``mismatch``)."""
    from .params import flatten_table, nominal_rig, with_overrides

    if text is None:
        word = "nominal" if mismatch else "matched"
        return ControllerModel(word, word)
    if text in ("nominal", "matched"):
        return ControllerModel(text, text)
    if not os.path.exists(text):
        raise UsageError(f"--model {text!r}: not nominal, matched or an existing rig config file")
    table = flatten_table(load_table(text, "--model"))
    paths = {k: v for k, v in table.items() if not k.startswith(("gains.", "sim."))}
    if not paths:
        raise UsageError(f"--model {text}: holds no rig parameter (only gains or sim settings)")
    try:
        rig = with_overrides(nominal_rig(), paths)
    except InputError as e:
        raise UsageError(f"--model {text}: {e}") from None
    return ControllerModel(rig, text)


def check_duration(duration: float, flag: str = "--duration") -> None:
    if not (duration > 0 and math.isfinite(duration)):
        raise UsageError(f"{flag} {duration}: must be a positive number of seconds")
    if duration > MAX_DURATION_S:
        raise UsageError(f"{flag} {duration:g}: must be at most {MAX_DURATION_S:g} s")


def check_memory(
    steps: int,
    rollouts_at_once: int,
    bytes_per_step: int = TRACE_BYTES_PER_STEP,
    what: str = "the traces",
    fix: str = "shorten --duration or lower --chunk",
) -> None:
    """Refuse a run whose arrays (``rollouts_at_once`` × ``steps`` × ``bytes_per_step``) would not
    fit in half of this machine's memory, before any work starts."""
    need = steps * rollouts_at_once * bytes_per_step
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    if need > total / 2:
        raise UsageError(
            f"{what} would need {need / 2**30:.1f} GiB ({rollouts_at_once} rollout(s) × {steps} period(s)), "
            f"more than half of this machine's {total / 2**30:.0f} GiB; {fix}"
        )


def at_least(flag: str, value, lo, what: str = "") -> None:
    if value is not None and value < lo:
        raise UsageError(f"{flag} {value}: must be at least {lo}{what}")


def positive(flag: str, value, what: str = "a positive number") -> None:
    if value is not None and not (value > 0 and math.isfinite(value)):
        raise UsageError(f"{flag} {value}: must be {what}")


def reference(spec: str):
    """``step`` | ``sine`` (the paper's) | a CSV of samples (t_s, theta_x_deg, theta_y_deg)."""
    from . import reference as ref

    if spec == "step":
        return ref.paper_step()
    if spec == "sine":
        return ref.paper_sine()
    if not Path(spec).is_file():
        raise UsageError(f"--reference: file not found: {spec} (or use 'step' / 'sine')")
    try:
        samples = ref.load_samples(spec)
    except ValueError as e:  # LogError is a ValueError too
        raise UsageError(f"--reference {e}") from None
    import numpy as np

    from .params import Geometry

    limit = math.degrees(Geometry().posture_limit)
    peak = float(np.rad2deg(np.max(np.abs(np.asarray(samples.theta)))))
    if peak > limit:
        raise UsageError(f"--reference {spec}: |θ| reaches {peak:g}°, beyond the posture limit of {limit:g}°")
    return samples


def default_open_loop_commands(steps: int, period: float):
    """An identification pattern: each muscle alternates inlet and exhaust at its own rate."""
    import numpy as np

    t = np.arange(steps) * period
    rates = np.array([0.5, 0.7, 0.9])  # Hz
    return 0.6 * np.sign(np.sin(2 * np.pi * rates[None, :] * t[:, None] + np.array([0.0, 1.0, 2.0])))


FEEDBACK_CONTROLLERS = tuple(FEEDBACK)  # every controller with gains (open-loop plays commands)
PER_MUSCLE_CONTROLLERS = ("poarc", "poarc-aw", "arc")  # their equations are three SISO loops, elementwise in the gains


def per_muscle_gains(gains, names, defaults, controller: str = "poarc"):
    """``gains`` with each gain in ``names`` given one value per muscle: where it has its default's
    shape (a scalar, or a vector (n,)), it becomes (3,) or (3, n) with the same value in every muscle,
    so the loop is unchanged; a gain already per muscle (from a per-muscle gains.json) is kept."""
    import jax.numpy as jnp

    if controller not in PER_MUSCLE_CONTROLLERS:
        allowed = ", ".join(PER_MUSCLE_CONTROLLERS)
        raise UsageError(f"--per-muscle: the {controller} controller has no per-muscle gains (allowed: {allowed})")
    out = {}
    for n in names:
        v, shape = jnp.asarray(getattr(gains, n)), jnp.shape(getattr(defaults, n))
        if v.shape == shape:
            out[n] = jnp.broadcast_to(v, (MUSCLES,) + shape)
    return dataclasses.replace(gains, **out)


def controller_and_gains(name: str, steps: int, period: float, commands_file: str | None = None, overrides=None):
    """The controller named ``name`` (poarc, poarc-aw, arc, smc, pid, open-loop) and its default gains with
    ``overrides`` applied; open-loop plays ``commands_file`` (u1..u3 per period) or a default pattern."""
    import jax.numpy as jnp
    import numpy as np

    from . import controllers as c

    if name == "open-loop":
        if commands_file:
            from .logs import read_csv_columns

            cols = read_csv_columns(commands_file, ["u1", "u2", "u3"])
            cmds = np.column_stack([cols["u1"], cols["u2"], cols["u3"]])
            if np.any(np.abs(cmds) > 1):
                raise UsageError(f"{commands_file}: commands u1..u3 must lie in [-1, 1]")
            if cmds.shape[0] < steps:
                raise UsageError(
                    f"--commands {commands_file}: {cmds.shape[0]} row(s), but the run has {steps} control "
                    f"periods (one row each; shorten --duration or add rows)"
                )
        else:
            cmds = default_open_loop_commands(steps, period)
        ctrl, gains = c.OpenLoop(), c.OpenLoopGains(jnp.asarray(cmds, float))
    else:
        ctrl, make = c.FEEDBACK[name]
        gains = make()
    return ctrl, apply_gain_overrides(gains, overrides or {})


def names(text: str, flag: str, noun: str, what: str) -> tuple:
    """A comma-separated list of distinct, non-empty names (``--free``, ``--tune``)."""
    out = tuple(n.strip() for n in text.split(","))
    if not text.strip() or any(not n for n in out):
        raise UsageError(f"{flag} {text!r}: expected comma-separated {what}")
    if len(set(out)) != len(out):
        raise UsageError(f"{flag} {text!r}: a {noun} is listed twice")
    return out


def free_names(text: str | None, default) -> tuple:
    return tuple(default) if text is None else names(text, "--free", "parameter", "parameter paths")


def value_range(text: str, flag: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{flag} {text!r}: expected LO,HI") from None
    if not lo < hi:
        raise UsageError(f"{flag} {text!r}: LO must be below HI")
    return lo, hi
