"""One tuning job from settings to report: what ``pamjax tune`` runs, as a library call.

:class:`TuneOptions` holds every setting of a job and checks each on construction (the message
names the flag and the allowed range); :func:`prepare` builds the problem (the controller, the
uncertainty set around the base rig, :class:`pamjax.tuning.tune.TuneSetup`, the settings a resumed run
must match); :func:`run` optimises (gradient or CMA-ES), validates the start and the result on
held-out rigs on the exact path, scores both on the paper's two trajectories and returns a
:class:`TuneReport`, which :meth:`TuneReport.write` turns into the files of ``--out``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import jax
import numpy as np

from pamjax import inputs
from pamjax import uncertainty as unc
from pamjax.errors import UsageError
from pamjax.outdir import make_dirs, write_json
from pamjax.plant import SimConfig
from pamjax.simulate import n_periods

from . import cmaes as CM
from . import tune as T
from .result import TAIL_FACTOR, History

DEFAULT_STEPS = 50  # when neither a step count nor a time budget is given
DEFAULT_SMOOTHING = 0.0  # σ of the gradient's log-gain perturbation
# integration steps per control period on the smooth gradient path (unless sim.substeps is set):
# measured at the defaults (8 rigs × 10 s), its gradient equals the 8-step one to 4 digits
# (cosine 1.00000, cost 8e-5 apart) and takes 3.9 s instead of 5.2 s; 2 steps moved the
# cost by 7 % (BENCHMARKS.md). The exact path, validation included, keeps sim.substeps (8).
GRADIENT_SUBSTEPS = 4
DEFAULT_LINE_SEARCH = "off"
DEFAULT_MARGIN = 0.0  # δ of the gradient's gain margin (log-gain units; 0: off)
DEFAULT_RETREAT = 0.0  # the gradient's cliff retreat: selection cost above this × the best (0: off)
# Adam's step (log-gain units) and the cap on a step's gradient norm, × the median of the earlier
# steps' norms (0: off), chosen together on 256 held-out rigs (docs/results.md, "Adam's moments
# and one rig"): 0.05 with no cap stopped short of a valley CMA-ES reached (seed 12); 0.1 with no
# cap let one rig's gradient, 7-60x the others', take over Adam's moments (seed 4: 0.00480 against
# 0.00444); 0.1 capped at the median, raced on seeds 3-8 and 11-15, ended lower than 0.05 uncapped
# on 8 seeds of 11 at six gains (3.2 % on average) and on 6 of 6 at fifteen per-muscle numbers
DEFAULT_LR = 0.1
DEFAULT_CLIP_MEDIAN = 1.0
# Adam's step for a gain's numbers, × --lr (--lr-factor NAME=F,...; "off": every gain's step is
# --lr), and the skip of a step whose gradient norm exceeds --outlier-skip × the median of the
# earlier norms (0: never; a non-finite one always is). Raced together at six gains (docs/results.md,
# "A longer step for Γ3"): gamma3=3 with no skip ended lower than these defaults on 11 seeds of 14
# (median 0.00385 against 0.00396) but past a rare-rig stability cliff on 4 (seed 18: 0.0093
# against 0.0040, one held-out rig of 256 at 350× the others' cost), so not the default
DEFAULT_LR_FACTOR = "off"
LR_FACTOR_RANGE = (0.1, 10.0)
DEFAULT_OUTLIER_SKIP = 100.0
DEFAULT_RIG_CLIP = 0.0  # the per-rig gradient cap (tune.per_rig_value_and_grad): off
DEFAULT_HARD_RIGS = 0  # rigs of the gradient's hard-rig memory (tune.tune): none
HARD_RIGS_MAX = 256
DEFAULT_SELECT_PATH = "smooth"  # the path the gradient's selection batch runs: smooth or exact
# the gradient's truncation window in seconds when --window is not given (0: the whole rollout; off
# when --duration is not longer). Raced at the defaults (six gains, 60 s, seeds 3 / 4 / 5, and 15
# per-muscle numbers, 90 s; docs/results.md, "Truncated windows"): 2.5 s ended below the whole
# rollout's gradient on every run; 1 s above its start on every six-gain seed (too short to see
# what the adaptation rates do); 5 s no better than the whole rollout (one seed over a cliff).
DEFAULT_WINDOW = 2.5
# what a window start cuts (SimConfig.window_cut): "all" (the plant's and the controller's state)
# or "plant" (the plant's only: the adaptive estimates and observers carry the gains' derivative
# across windows)
DEFAULT_WINDOW_CUT = "all"
# held-out rigs of the before / after score. With 16, one rig at 50× the others' cost decided a
# race; scored again on 256, three of ten race verdicts turned (docs/results.md, "The judge").
# Over 256 the mean's standard error is 2-3 % of it where no rig is near a stability cliff
DEFAULT_VALIDATE = 256
# Adam's step length over the run: cosine (to zero over --steps, or over --budget-s by the clock)
# or constant. Raced at fifteen per-muscle numbers, 90 s, seeds 3-7 on 256 held-out rigs
# (docs/results.md, "A step that shrinks"): at a constant step two seeds walked past a stability
# cliff of rare rigs late in the budget (0.00414, 0.00637); decayed, every seed ended at
# 0.00345-0.00357, none with a tail (and six gains, 60 s: 0.00429-0.00446, constant up to 0.00492)
DEFAULT_SCHEDULE = "cosine"
DEFAULT_ESTIMATOR = "first"  # the gradient step's estimate: first (exact gradients) or mixed
MIXED_SMOOTHING = 0.1  # σ of the mixed estimator's antithetic pairs when --smoothing is not given
# --mode auto: forward mode (jacfwd, one tangent per tuned number) up to this many numbers,
# reverse beyond. At the defaults (8 rigs × 10 s) a forward step costs about 0.85 s + 0.4 s per
# number and a reverse step a flat 1.2-2 s (BENCHMARKS.md, "Forward against reverse mode" and
# "Windows side by side"), so they cross near 3 numbers. Raced at the six gains' 7 numbers
# (docs/results.md, "Windows side by side"): reverse mode's 26-41 steps in 60 s ended below
# forward mode's 23-29 with the cosine step on 5 seeds of 6 (the sixth the same), at the price
# of a longer compile (49-71 s against 20-30 s, outside the budget).
FORWARD_MODE_MAX_NUMBERS = 3
HELDOUT_STREAM = 999_983  # fold_in tag of the held-out validation rigs: a key the tuner never uses


def heldout_key(seed: int):
    """The key ``pamjax tune --seed seed`` draws its held-out validation rigs with (studies that
    score iterates afterwards use it to see the same rigs)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), HELDOUT_STREAM)


# the cases (controller, per muscle) whose race CMA-ES wins, so ``--method auto`` runs CMA-ES for them
AUTO_CMAES_CASES = (("poarc-aw", False), ("poarc", True))


def auto_method(controller: str, per_muscle: bool, gradient_asked: bool) -> str:
    """What ``--method auto`` runs: the method that won the race for this case, or the gradient
    where the command line asked for a gradient option.

    Measured at equal wall time on the 2-core VM (docs/results.md): under the paper's ``poarc``
    at six shared gains (60 s) level, the gradient lower on 6 seeds of 11 on 256 held-out rigs
    ("Adam's moments and one rig") and on 5 of the 11 fresh seeds 16-18, 21-28 on 2048 ("A memory
    of hard rigs"): the gradient. At fifteen per-muscle numbers (90 s) the gradient was lower on 6
    of the 8 seeds its step was chosen on, but CMA-ES lower on every fresh seed, 29-34 ("Fifteen
    numbers on fresh seeds"): CMA-ES. Under ``poarc-aw`` at six shared gains CMA-ES lower on 6 of
    8 seeds on 2048 fresh rigs against the gradient's best recipe and on 2 of 2 against its
    defaults ("Conditional integration of β̂3"): CMA-ES; per-muscle under ``poarc-aw`` level (3
    seeds: the gradient lower on 1 of 3 on 2048 rigs, on 2 of 3 on 256, without tail rigs): the
    gradient.
    """
    if (controller, per_muscle) in AUTO_CMAES_CASES and not gradient_asked:
        return "cmaes"
    return "gradient"


@dataclasses.dataclass(frozen=True)
class TuneOptions:
    """Every setting of a tuning job (the ``pamjax tune`` flags of the same names)."""

    method: str = "auto"  # gradient | cmaes | auto (the race's winner for the case: auto_method)
    tune: str = "k,kc,k2,k3,gamma2,gamma3"  # gains, comma-separated
    controller: str = "poarc"
    steps: int | None = None  # gradient steps or CMA-ES generations (default 50, or unlimited with budget_s)
    budget_s: float | None = None  # seconds of optimisation, compilation not counted
    popsize: int = 8
    sigma0: float = 0.3
    cmaes_path: str = "exact"
    batch: int = 8
    uncertainty: str = "default"
    reference: str = "sine"
    duration: float = 10.0
    lr: float | None = None  # gradient only (default DEFAULT_LR)
    schedule: str | None = None  # gradient only: constant or cosine (default DEFAULT_SCHEDULE)
    box: float = 10.0
    mode: str | None = None  # gradient only: auto (default), reverse or forward
    line_search: str | None = None  # gradient only: step multipliers scored each step ("off": none; default DEFAULT_LINE_SEARCH)
    smoothing: float | None = None  # gradient only: σ of the per-rollout log-gain perturbation (default DEFAULT_SMOOTHING)
    margin: float | None = None  # gradient only: δ of the gain margin in log-gain units (default DEFAULT_MARGIN)
    retreat: float | None = None  # gradient only: the cliff retreat's factor (default DEFAULT_RETREAT; 0: off)
    clip_median: float | None = None  # gradient only: the norm cap's factor (default DEFAULT_CLIP_MEDIAN; 0: off)
    rig_clip: float | None = None  # gradient only: the per-rig gradient cap's factor (default DEFAULT_RIG_CLIP; 0: off)
    hard_rigs: int | None = None  # gradient only: rigs of the hard-rig memory each step also runs (default DEFAULT_HARD_RIGS)
    hard_rank: str | None = None  # gradient only: what the memory ranks rigs by, cost or slope (default "cost")
    outlier_skip: float | None = None  # gradient only: the skip's factor (default DEFAULT_OUTLIER_SKIP; 0: never)
    lr_factor: str | None = None  # gradient only: "NAME=F,...", Adam's step for those gains × F (default DEFAULT_LR_FACTOR)
    select_path: str | None = None  # gradient only: smooth or exact (default DEFAULT_SELECT_PATH)
    select_batch: int | None = None  # gradient only: rigs of the selection batch (default: --batch)
    estimator: str | None = None  # gradient only: first or mixed (default DEFAULT_ESTIMATOR)
    window: float | None = None  # gradient only: seconds (default DEFAULT_WINDOW; 0: the whole rollout)
    window_cut: str | None = None  # gradient only: all or plant (default DEFAULT_WINDOW_CUT)
    aggregate: str = "mean"
    alpha: float = 0.2
    w_tv: float = 1e-4
    validate: int | None = None  # held-out rigs (default DEFAULT_VALIDATE)
    checkpoint_every: int = 5
    select_every: int | None = None  # default 5 (gradient), 0 (CMA-ES)
    check_grad: bool = False
    no_paper_check: bool = False
    per_muscle: bool = False  # every tuned gain gets one value per muscle (three SISO loops)
    seed: int = 0

    @classmethod
    def from_namespace(cls, ns) -> TuneOptions:
        """From any object with attributes of these names (an argparse namespace)."""
        return cls(**{f.name: getattr(ns, f.name) for f in dataclasses.fields(cls) if hasattr(ns, f.name)})

    def __post_init__(self):
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen: defaults filled once)
        if self.method not in ("auto", "gradient", "cmaes"):
            raise UsageError(f"--method {self.method!r}: allowed: auto, gradient, cmaes")
        gradient_only = {
            "--lr": self.lr,
            "--schedule": self.schedule,
            "--mode": self.mode,
            "--smoothing": self.smoothing,
            "--margin": self.margin,
            "--line-search": self.line_search,
            "--retreat": self.retreat,
            "--clip-median": self.clip_median,
            "--rig-clip": self.rig_clip,
            "--hard-rigs": self.hard_rigs,
            "--hard-rank": self.hard_rank,
            "--lr-factor": self.lr_factor,
            "--outlier-skip": self.outlier_skip,
            "--select-path": self.select_path,
            "--select-batch": self.select_batch,
            "--estimator": self.estimator,
            "--window-cut": self.window_cut,
        }
        # every gradient option on the command line, --check-grad, --select-every and --window first
        # (the first is the one a CMA-ES run names when it refuses them)
        flags = (("--check-grad", self.check_grad), ("--select-every", self.select_every is not None))
        given = [f for f, on in (*flags, ("--window", self.window is not None)) if on]
        given += [flag for flag, v in gradient_only.items() if v is not None]
        if self.smoothing is None and self.estimator == "mixed":
            put("smoothing", MIXED_SMOOTHING)
        for name, default in (
            ("lr", DEFAULT_LR),
            ("schedule", DEFAULT_SCHEDULE),
            ("mode", "auto"),
            ("smoothing", DEFAULT_SMOOTHING),
            ("margin", DEFAULT_MARGIN),
            ("line_search", DEFAULT_LINE_SEARCH),
            ("retreat", DEFAULT_RETREAT),
            ("clip_median", DEFAULT_CLIP_MEDIAN),
            ("rig_clip", DEFAULT_RIG_CLIP),
            ("hard_rigs", DEFAULT_HARD_RIGS),
            ("outlier_skip", DEFAULT_OUTLIER_SKIP),
            ("select_path", DEFAULT_SELECT_PATH),
            ("estimator", DEFAULT_ESTIMATOR),
            ("window_cut", DEFAULT_WINDOW_CUT),
            ("validate", DEFAULT_VALIDATE),
        ):
            if getattr(self, name) is None:
                put(name, default)
        if self.method == "auto":
            # a gradient option on the command line asks for the gradient
            put("method", auto_method(self.controller, self.per_muscle, bool(given)))
        inputs.positive("--budget-s", self.budget_s, "a positive number of seconds")
        if self.steps is None and self.budget_s is None:
            put("steps", DEFAULT_STEPS)
        if self.select_every is None:
            put("select_every", 0 if self.method == "cmaes" else 5)
        if self.select_batch is None:
            put("select_batch", self.batch)
        for flag, v, lo in (
            ("--steps", self.steps, 1),
            ("--batch", self.batch, 1),
            ("--validate", self.validate, 1),
            ("--select-batch", self.select_batch, 1),
        ):
            inputs.at_least(flag, v, lo)
        inputs.at_least("--popsize", self.popsize, 2)
        inputs.positive("--sigma0", self.sigma0, "a positive step in log-gain units")
        if self.method == "cmaes":
            if given:
                raise UsageError(f"{given[0]}: a gradient option; --method cmaes does not use gradients")
            try:
                import cma  # noqa: F401
            except ImportError:
                raise UsageError("--method cmaes needs the cma package: pip install cma (or pip install -e '.[cmaes]')") from None
        if self.schedule not in ("constant", "cosine"):
            raise UsageError(f"--schedule {self.schedule!r}: allowed: constant, cosine")
        inputs.positive("--lr", self.lr)
        self.line_search_multipliers  # noqa: B018  (checked here, before any work)
        self.lr_factors  # noqa: B018
        if not (math.isfinite(self.smoothing) and 0 <= self.smoothing <= 1):
            raise UsageError(f"--smoothing {self.smoothing}: must lie in [0, 1] (log-gain units; 0: off)")
        if not (math.isfinite(self.margin) and 0 <= self.margin <= 1):
            raise UsageError(f"--margin {self.margin}: must lie in [0, 1] (log-gain units; 0: off)")
        if not (self.retreat == 0 or (math.isfinite(self.retreat) and 1 < self.retreat <= 100)):
            raise UsageError(f"--retreat {self.retreat}: must be 0 (off) or a factor in (1, 100]")
        if not (self.clip_median == 0 or (math.isfinite(self.clip_median) and 0.1 <= self.clip_median <= 100)):
            raise UsageError(f"--clip-median {self.clip_median}: must be 0 (off) or a factor in [0.1, 100]")
        if not (self.rig_clip == 0 or (math.isfinite(self.rig_clip) and 1 <= self.rig_clip <= 100)):
            raise UsageError(f"--rig-clip {self.rig_clip}: must be 0 (off) or a factor in [1, 100]")
        if not (isinstance(self.hard_rigs, int) and 0 <= self.hard_rigs <= HARD_RIGS_MAX):
            raise UsageError(f"--hard-rigs {self.hard_rigs}: must be a whole number of rigs in [0, {HARD_RIGS_MAX}] (0: off)")
        refusal = T.per_rig_refusal(self.rig_clip, self.hard_rigs, self.margin, self.smoothing, self.estimator, self.aggregate)
        if refusal:
            raise UsageError(refusal)
        if self.hard_rank is not None and not self.hard_rigs:
            raise UsageError("--hard-rank ranks the rigs of the --hard-rigs memory: give --hard-rigs M > 0 as well")
        if self.hard_rank is None:
            put("hard_rank", "cost")
        if self.hard_rank not in ("cost", "slope"):
            raise UsageError(f"--hard-rank {self.hard_rank!r}: allowed: cost, slope")
        if not (self.outlier_skip == 0 or (math.isfinite(self.outlier_skip) and 1 <= self.outlier_skip <= 1e6)):
            raise UsageError(f"--outlier-skip {self.outlier_skip}: must be 0 (never) or a factor in [1, 1e6]")
        if self.estimator not in ("first", "mixed"):
            raise UsageError(f"--estimator {self.estimator!r}: allowed: first, mixed")
        if self.window_cut not in ("all", "plant"):
            raise UsageError(f"--window-cut {self.window_cut!r}: allowed: all, plant")
        if self.estimator == "mixed":
            if not self.smoothing > 0:
                raise UsageError("--estimator mixed: its antithetic pairs sit at ±σ, so --smoothing must be > 0 (default 0.1)")
            if self.margin:
                raise UsageError("--estimator mixed: not with --margin (both double the rollouts per rig; use one)")
            if self.aggregate != "mean":
                raise UsageError(f"--estimator mixed: needs --aggregate mean, not {self.aggregate!r}")
            inputs.at_least("--batch", self.batch, 2, " (the mixed estimator's variances need two rigs)")
        if self.select_path not in ("smooth", "exact"):
            raise UsageError(f"--select-path {self.select_path!r}: allowed: smooth, exact")
        if self.mode not in ("auto", "reverse", "forward"):
            raise UsageError(f"--mode {self.mode!r}: allowed: auto, reverse, forward")
        inputs.at_least("--checkpoint-every", self.checkpoint_every, 1, " step")
        if self.select_every < 0:
            raise UsageError(f"--select-every {self.select_every}: must be 0 (off) or a number of steps")
        if self.method == "gradient" and self.retreat and not self.select_every:
            raise UsageError("--retreat watches the selection costs: it needs --select-every > 0")
        if not (self.box > 1 and math.isfinite(self.box)):
            raise UsageError(f"--box {self.box}: must be a finite factor above 1 (gains stay within [g0/box, g0·box])")
        if not (self.w_tv >= 0 and math.isfinite(self.w_tv)):
            raise UsageError(f"--w-tv {self.w_tv}: a weight must be a finite number ≥ 0")
        inputs.check_duration(self.duration)
        if self.window is None and self.method == "gradient":
            put("window", DEFAULT_WINDOW if self.duration > DEFAULT_WINDOW else 0.0)
        if self.window is not None and not (self.window == 0 or 0 < self.window <= self.duration):
            raise UsageError(
                f"--window {self.window}: must be 0 (the whole rollout) or lie in (0, --duration = {self.duration:g}] s"
            )

    @property
    def line_search_multipliers(self) -> tuple[float, ...]:
        """``--line-search`` as numbers (empty: off)."""
        text = (self.line_search or "off").strip()
        if text == "off":
            return ()
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            values = ()
        if not values or not all(math.isfinite(v) and 0 < v <= 100 for v in values) or len(values) > 32:
            raise UsageError(
                f"--line-search {self.line_search}: expected 'off' or up to 32 comma-separated multipliers in (0, 100]"
            )
        return values

    @property
    def lr_factors(self) -> dict[str, float]:
        """``--lr-factor`` as {gain: factor} (empty: off); every name must be a tuned gain."""
        text = (DEFAULT_LR_FACTOR if self.lr_factor is None else self.lr_factor).strip()
        if text == "off":
            return {}
        lo, hi = LR_FACTOR_RANGE
        expected = f"expected 'off' or comma-separated NAME=F with F in [{lo:g}, {hi:g}]"
        out = {}
        for item in text.split(","):
            name, eq, value = (v.strip() for v in item.partition("="))
            try:
                f = float(value)
            except ValueError:
                f = math.nan
            if not (eq and name and lo <= f <= hi):
                raise UsageError(f"--lr-factor {self.lr_factor}: {expected}")
            if name in out:
                raise UsageError(f"--lr-factor {self.lr_factor}: {name} is listed twice")
            out[name] = f
        unknown = [n for n in out if n not in self.names]
        if unknown:
            raise UsageError(f"--lr-factor {self.lr_factor}: {', '.join(unknown)} not tuned (--tune: {', '.join(self.names)})")
        return out

    @property
    def checkpoint_name(self) -> str:
        return "checkpoint-cmaes.npz" if self.method == "cmaes" else "checkpoint.npz"  # not each other's

    @property
    def names(self) -> tuple:
        return inputs.names(self.tune, "--tune", "gain", "gain names")


def _check_memory(o: TuneOptions, steps: int, mode: str, numbers: int, config) -> None:
    """Refuse, before compiling, a tune whose rollouts at once (the gradient's tape in reverse
    mode or its tangents in forward mode, a CMA-ES generation, the validation batch) would not
    fit in half of this machine's memory. ``config``: the gradient's :class:`SimConfig`, its
    ``unmodelled`` set for the uncertainty set (its integration steps, ``remat`` and ``chunk`` set
    what reverse mode stores)."""
    inputs.check_memory(
        steps,
        max(
            min(o.validate, T.VALIDATE_CHUNK),
            o.batch * (o.popsize if o.method == "cmaes" else 1),
            o.select_batch if o.select_every else 0,
        ),
        fix="lower --batch, --validate, --select-batch or --duration",
    )
    if o.method != "gradient":
        return
    rigs = (o.batch + o.hard_rigs) * T.rollouts_per_rig(o.margin, o.estimator)
    if mode == "reverse":
        tape = inputs.tape_bytes_per_step(config, steps, rigs)
        inputs.check_memory(steps, rigs, tape, "the gradient's tape", "lower --batch or --duration")
    else:  # forward mode keeps no tape, but every trace row carries one tangent per tuned number
        inputs.check_memory(
            steps,
            rigs * (numbers + 1),
            what="the gradient's forward-mode traces",
            fix="lower --batch or --duration, or --mode reverse",
        )


@dataclasses.dataclass(frozen=True)
class TuneProblem:
    """What :func:`prepare` built: the setup, the starting gains, the exact-path config, and the
    ``settings`` a checkpoint records (a resumed run must match them all)."""

    options: TuneOptions
    setup: T.TuneSetup
    gains: object
    names: tuple
    exact: SimConfig
    settings: dict
    model: inputs.ControllerModel = inputs.ControllerModel("nominal", "nominal")

    def header(self) -> str:
        o = self.options
        length = " and ".join(([f"{o.steps} steps"] if o.steps else []) + ([f"{o.budget_s:g} s"] if o.budget_s else []))
        how = (
            f"CMA-ES, population {o.popsize}, {o.cmaes_path} path" if o.method == "cmaes" else f"gradient, {self.setup.mode} mode"
        )
        if o.per_muscle:
            how += f", per muscle: {T.flat_gains(self.gains, self.names).size} numbers"
        if self.setup.estimator == "mixed":
            how += f", mixed estimator: antithetic pairs at ±{self.setup.smoothing:g}"
        if self.setup.hard_rigs:
            how += f", + {self.setup.hard_rigs} hard rigs a step"
        return (
            f"tuning {', '.join(self.names)} of {o.controller}: {length} × {o.batch} rigs × {o.duration:g} s ({how}), "
            f"model {self.model.label}"
        )


def gradient_mode(mode: str, numbers: int) -> str:
    """``--mode`` resolved: ``auto`` is forward mode for up to :data:`FORWARD_MODE_MAX_NUMBERS`
    tuned numbers and reverse mode beyond; ``reverse`` and ``forward`` stay as given."""
    if mode != "auto":
        return mode
    return "forward" if numbers <= FORWARD_MODE_MAX_NUMBERS else "reverse"


def prepare(options: TuneOptions, base, overrides: inputs.Overrides, model: str | None = None) -> TuneProblem:
    """The tuning problem around ``base`` (a rig) with ``overrides`` (gains and sim settings used here).

    ``model``: the ``--model`` text (:func:`pamjax.inputs.controller_model`: nominal, matched or a
    rig config file; default nominal, matched where the set says ``mismatch = false``)."""
    o = options
    uset = unc.load_set(o.uncertainty).free_on(base)[0]
    cm = inputs.controller_model(model, uset.mismatch)
    objective = T.Objective(aggregate=o.aggregate, alpha=o.alpha, w_tv=o.w_tv)
    exact = inputs.sim_config(SimConfig(valve_mode="pwm"), overrides.sim)
    ctrl, gains = inputs.controller_and_gains(
        o.controller, n_periods(o.duration, exact), exact.control_period, None, overrides.gains
    )
    names = o.names
    if o.per_muscle:
        defaults = inputs.controller_and_gains(o.controller, n_periods(o.duration, exact), exact.control_period)[1]
        gains = inputs.per_muscle_gains(gains, names, defaults, o.controller)
    T.check_tunable(gains, names)
    numbers = T.flat_gains(gains, names).size
    mode = gradient_mode(o.mode, numbers)
    steps = n_periods(o.duration, exact)
    window = n_periods(o.window, exact) if o.window else 0
    grad_config = dataclasses.replace(
        exact,
        valve_mode="average",
        smooth=True,
        gradient_window=window,
        window_cut=o.window_cut if window else "all",
        substeps=exact.substeps if "substeps" in overrides.sim else GRADIENT_SUBSTEPS,
    )
    _check_memory(o, steps, mode, numbers, unc.config_for_set(grad_config, uset, base))
    setup = T.TuneSetup(
        ctrl,
        gains,
        names,
        uset,
        inputs.reference(o.reference),
        o.duration,
        batch=o.batch,
        objective=objective,
        mode=mode,
        smoothing=o.smoothing if o.method == "gradient" else 0.0,
        rig_clip=o.rig_clip if o.method == "gradient" else 0.0,
        hard_rigs=o.hard_rigs if o.method == "gradient" else 0,
        hard_rank=o.hard_rank,
        margin=o.margin if o.method == "gradient" else 0.0,
        estimator=o.estimator if o.method == "gradient" else "first",
        base_rig=base,
        model=cm.model,
        grad_config=grad_config,
    )
    cosine = o.method == "gradient" and o.schedule == "cosine"
    settings = {
        "method": o.method,
        **({"popsize": o.popsize, "sigma0": o.sigma0, "cmaes_path": o.cmaes_path} if o.method == "cmaes" else {}),
        "seed": o.seed,
        "controller": o.controller,
        "tune": list(names),
        "batch": o.batch,
        "duration": o.duration,
        "lr": o.lr,
        "schedule": o.schedule,
        "box": o.box,
        "mode": mode,
        **(
            {
                "smoothing": o.smoothing,
                "margin": o.margin,
                "estimator": o.estimator,
                "line_search": list(o.line_search_multipliers),
                **_step_settings(o),
            }
            if o.method == "gradient"
            else {}
        ),
        "window": o.window,
        **({"window_cut": o.window_cut} if o.method == "gradient" else {}),
        "aggregate": o.aggregate,
        "alpha": o.alpha,
        "w_tv": o.w_tv,
        "select_every": o.select_every,
        "per_muscle": o.per_muscle,
        "uncertainty": repr(uset),
        "reference": o.reference,
        "overrides": repr(sorted(overrides.all.items())),
        "model": repr(cm.record()),
        # the cosine schedule decays over the steps, or over the budget's seconds without them
        **({"steps": o.steps} if cosine and o.steps is not None else {}),
        **({"budget_s": o.budget_s} if cosine and o.steps is None else {}),
    }
    return TuneProblem(o, setup, gains, names, exact, settings, cm)


def _step_settings(o: TuneOptions) -> dict:
    """The gradient step's settings that both the checkpoint's settings and ``report.json`` record."""
    return {
        "retreat": o.retreat,
        "clip_median": o.clip_median,
        "rig_clip": o.rig_clip,
        "hard_rigs": o.hard_rigs,
        **({"hard_rank": o.hard_rank} if o.hard_rigs else {}),
        "lr_factor": o.lr_factors,
        "outlier_skip": o.outlier_skip,
        "select_path": o.select_path,
        "select_batch": o.select_batch,
    }


def prepare_checkpoint(problem: TuneProblem, checkpoint: Path, resume: bool) -> None:
    """With ``resume``: the checkpoint must exist and match every setting. Without: an old one is removed."""
    if resume:
        saved = (CM.checkpoint_settings if problem.options.method == "cmaes" else T.checkpoint_settings)(checkpoint)
        now = problem.settings
        differ = sorted(k for k in set(saved) | set(now) if saved.get(k) != json.loads(json.dumps(now.get(k))))
        if differ:
            shown = "; ".join(f"{k}: {saved.get(k)!r} there, {now.get(k)!r} now" for k in differ[:2])
            raise UsageError(f"--resume: {checkpoint} was made with other settings ({', '.join(differ)}): {shown}")
    elif checkpoint.exists():  # a fresh run: the old checkpoint (pamjax's own) would be resumed by nobody
        checkpoint.unlink()
    make_dirs(checkpoint.parent)


@dataclasses.dataclass(frozen=True)
class TuneReport:
    """A finished tuning job: the tuned ``gains`` (the full gains pytree), ``report`` (what
    ``report.json`` holds: before/after held-out numbers, their breakdown, rollouts, times, the
    paper trajectories), the optimiser's :class:`pamjax.tuning.result.History`, the held-out costs ``before_costs``/``after_costs`` and the gradient check rows."""

    gains: object
    report: dict
    history: History
    flat_names: tuple
    before_costs: np.ndarray
    after_costs: np.ndarray
    grad_check: list | None = None

    @property
    def improvement(self) -> float | None:
        return self.report["improvement"]

    def write(self, folder: Path, run: dict | None = None) -> list[str]:
        """``gains.json``, ``report.json`` (with ``run``), ``history.csv``, ``tuning.png`` (and ``grad_check.json``)."""
        from pamjax.plotting import plot_tuning

        write_json(folder / "gains.json", T.gains_to_json(self.gains))
        write_json(folder / "report.json", {**self.report, **({"run": run} if run is not None else {})})
        if self.grad_check is not None:
            write_json(folder / "grad_check.json", self.grad_check)
        with open(folder / "history.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["step", "cost", "grad_norm", *self.flat_names, "selection_cost"])
            h = self.history
            for i in range(len(h)):
                gains = (repr(float(np.exp(v))) for v in h.log_gains[i])
                w.writerow(
                    [int(h.step[i]), repr(float(h.cost[i])), repr(float(h.grad_norm[i])), *gains, repr(float(h.selection[i]))]
                )
        plot_tuning(folder, self.history, self.before_costs, self.after_costs, self.flat_names)
        return ["gains.json", "history.csv", "report.json", "tuning.png"]

    def line(self) -> str:
        b, a = self.report["before"], self.report["after"]
        change = self.improvement or 0.0
        shown = math.isfinite(a["metrics"]["cost_se"])  # not for one rig: no spread to estimate
        se = lambda v: f" ± {v['metrics']['cost_se']:.2g}" if shown else ""  # noqa: E731
        text = (
            f"held-out exact-path mean cost {b['cost']:.5g}{se(b)} → {a['cost']:.5g}{se(a)} "
            f"({100 * abs(change):.1f} % {'lower' if change >= 0 else 'higher'}{'; ± one standard error' if shown else ''})"
        )
        m = a["metrics"]
        if shown and "n_tail" in m:
            n = self.report.get("validation", {}).get("n")
            text += (
                f"\ntail rigs (over {TAIL_FACTOR:g}× the median): {b['metrics']['n_tail']} → {m['n_tail']}"
                f"{f' of {n}' if n else ''}; the set's tail rate after ≤ {100 * m['tail_rate_upper']:.2g} % (95 %)"
            )
        worst = (a.get("worst_rigs") or [None])[0]
        if worst is not None and worst["x_median"] > TAIL_FACTOR:
            where = ", ".join(f"{path} {z:+.1f} sd" for path, z in worst["off_centre"])
            text += (
                f"\ntail: held-out rig {worst['rig']} costs {worst['x_median']:.0f}× the median ({where}); "
                "the tuned gains may not hold that corner of the set (report.json: after.worst_rigs)"
            )
            if self.report.get("controller") == "poarc":
                # the paper's β̂3 law is where the measured tails come from (docs/controllers.md)
                text += "; if it is β̂3 winding up at a valve's stop, --controller poarc-aw holds it"
        return text


def gradient_options(problem: TuneProblem) -> dict:
    """The gradient tuner's own keyword arguments of :func:`pamjax.tuning.tune.tune`, from the
    problem's options (what ``pamjax tune --method gradient`` passes; studies that run the tuner
    on a changed setup pass the same)."""
    o = problem.options
    return dict(
        lr=o.lr,
        schedule=o.schedule,
        select_every=o.select_every,
        select_batch=o.select_batch,
        line_search=o.line_search_multipliers,
        retreat=o.retreat,
        clip_median=o.clip_median,
        lr_factors=o.lr_factors,
        outlier_factor=o.outlier_skip,
        select_config=problem.exact if o.select_path == "exact" else None,
    )


def run(
    problem: TuneProblem,
    *,
    checkpoint: Path | None = None,
    resume: bool = False,
    progress: bool | None = None,
    write_checkpoint: bool = True,
    log=print,
) -> TuneReport:
    """Optimise, then validate the start and the result on ``options.validate`` held-out rigs
    (exact path, a key the optimiser never uses) and, unless ``no_paper_check``, on the paper's
    step and sinusoid (30 s, nominal rig)."""
    o, setup, gains, names = problem.options, problem.setup, problem.gains, problem.names
    key = jax.random.PRNGKey(o.seed)
    rows = None
    if o.check_grad:
        # adaptation rates barely move the cost: a larger step lifts their difference above rounding
        steps = [1e-2 if n.startswith("gamma") else 3e-4 for n in names for _ in range(np.asarray(getattr(gains, n)).size)]
        rows = T.check_gradient(setup, np.log(T.flat_gains(gains, names)), key, rel=steps)
        for r in rows:
            log(
                f"coordinate {r['index']}: autodiff {r['autodiff']:+.6e}  finite difference {r['finite_difference']:+.6e}"
                f"  rel. error {r['rel_error']:.2e}"
            )
    common = dict(
        key=key,
        steps=o.steps,
        budget_s=o.budget_s,
        box=o.box,
        checkpoint=checkpoint,
        checkpoint_every=o.checkpoint_every,
        resume=resume,
        settings=problem.settings,
        progress=progress,
        write_checkpoint=write_checkpoint,
    )
    if o.method == "cmaes":
        res = CM.tune_cmaes(setup, popsize=o.popsize, sigma0=o.sigma0, exact=o.cmaes_path == "exact", seed=o.seed, **common)
    else:
        res = T.tune(setup, **gradient_options(problem), **common)
    exact = problem.exact
    val_key = heldout_key(o.seed)
    before = T.validate(setup, gains, key=val_key, n=o.validate, config=exact)
    after = T.validate(setup, res.gains, key=val_key, n=o.validate, config=exact)
    from pamjax.reference import paper_sine, paper_step

    paper = {}
    for rname, ref in () if o.no_paper_check else (("step", paper_step()), ("sine", paper_sine())):
        s2 = dataclasses.replace(setup, reference=ref, duration=30.0)
        paper[rname] = {
            "before": T.validate(s2, gains, key=val_key, n=1, config=exact, nominal=True).summary(),
            "after": T.validate(s2, res.gains, key=val_key, n=1, config=exact, nominal=True).summary(),
        }
    w_tv = setup.objective.w_tv
    n_rollouts = res.n_rollouts
    if n_rollouts is None:  # minibatch rollouts + selection rollouts (scored iterates, the final one and the start)
        scored = res.history.scored() + 2 + bool(o.retreat)  # a retreat also scores the start before step 1
        rows = o.batch + setup.hard_rigs  # a step's fresh rigs and the hard-rig memory's
        n_rollouts = len(res.history) * rows * T.rollouts_per_rig(setup.margin, setup.estimator)
        n_rollouts += scored * o.select_batch * bool(o.select_every)
        if o.line_search_multipliers:  # each step's candidates, staying put among them
            n_rollouts += len(res.line_search_choices) * (len(o.line_search_multipliers) + 1) * rows
    worst = T.worst_rigs(after.costs, after.draws, [p.path for p in setup.uset.params])
    report = {
        "before": {"cost": before.cost_mean, "metrics": before.summary()},
        "after": {"cost": after.cost_mean, "metrics": after.summary(), "worst_rigs": worst},
        "improvement": 1 - after.cost_mean / before.cost_mean if before.cost_mean > 0 else None,
        # why the objective moved: its tracking part and its chattering part (default objective)
        "breakdown": {when: v.breakdown(w_tv) for when, v in (("before", before), ("after", after))},
        "n_rollouts": n_rollouts,
        "method": o.method,
        "controller": setup.controller.name,
        "optimisation_s": res.optimisation_s,  # a resumed run's earlier seconds included, compilation excluded
        "compile_s": res.compile_s,
        "steps_done": res.steps_done,
        "step_times_s": [float(t) for t in res.times],  # optimisation seconds at the end of each step
        "validation": {"n": o.validate, "mode": "exact (pwm valves, non-smoothed)", "key": f"fold_in(seed, {HELDOUT_STREAM})"},
        "paper_trajectories": paper,
        "selected_step": res.selected_step,
        "selected": res.selected,
        "tuned": list(names),
        "mode": setup.mode,
        "margin": setup.margin,
        **({"estimator": setup.estimator, "mixed_alpha": [float(a) for a in res.mixed_alpha]} if o.method == "gradient" else {}),
        **({"lr": o.lr, **_step_settings(o)} if o.method == "gradient" else {}),
        "gradient_window_s": o.window or None,
        **({"gradient_window_cut": o.window_cut} if o.method == "gradient" and o.window else {}),
        "aggregate": o.aggregate,
        "box_factor": o.box,
    }
    return TuneReport(res.gains, report, res.history, T.flat_names(gains, names), before.costs, after.costs, rows)
