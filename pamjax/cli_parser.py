"""The grammar of the ``pamjax`` command: every subcommand, flag, default and help text.

Kept apart from the handlers (:mod:`pamjax.cli`) so that reading what a command *does* does not
mean scrolling past what it *accepts*. Each subcommand records its handler's name in
``handler``; a parse error raises :class:`pamjax.errors.UsageError` (one line, exit code 2)
instead of argparse's usage dump.
"""

from __future__ import annotations

import argparse

from .errors import InputError, UsageError
from .inputs import FEEDBACK_CONTROLLERS, seed_arg

DESCRIPTION = "The pamjax command: simulate, reproduce the paper, sweep, tune, fit, list parameters, benchmark."


class _Refused(Exception):
    """Carries an InputError out of an argparse type function (argparse rewrites ValueErrors)."""

    def __init__(self, error: InputError):
        self.error = error


def _seed(text: str) -> int:
    try:
        return seed_arg(text)
    except InputError as e:
        raise _Refused(e) from None


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's own code, without the usage dump)
        raise UsageError(message)

    def parse_args(self, args=None, namespace=None):
        try:
            return super().parse_args(args, namespace)
        except _Refused as r:  # the type function's own message, naming the flag and its range
            raise r.error from None


def _common(p):
    p.add_argument("--out", help="output directory (created; must be empty unless --force)")
    p.add_argument("--force", action="store_true", help="replace the contents of a non-empty --out")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the sensor noise and samplers, 0 … 2^63−1 (default 0)")
    p.add_argument(
        "--config",
        action="append",
        help="TOML (or gains.json) file of overrides: rig paths, [gains], [sim]; repeatable, later files win",
    )
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override one parameter (repeatable)")
    _rig_flag(p)


def _rig_flag(p):
    from .params import RIG_PRESETS

    p.add_argument(
        "--rig",
        choices=RIG_PRESETS,
        default="nominal",
        help="the rig the overrides apply to: nominal (the controller's model structure) or realistic "
        "(with a line, valve dynamics, hysteresis, stiction, sensor errors and supply ripple: docs/model.md §9)",
    )


def _model_flag(p):
    p.add_argument(
        "--model",
        metavar="nominal|matched|FILE",
        help="the controller's model of the rig: nominal (default; matched where the uncertainty set says "
        "mismatch = false), matched (each plant is its own model; the unmodelled effects stay unknown), or a rig "
        "config FILE (TOML/JSON, e.g. fit rig's rig.toml, applied to the nominal rig); recorded in run.json",
    )


def _cluster_flags(p):
    g = p.add_argument_group("several processes (docs/distributed.md)")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address (or JAX_COORDINATOR_ADDRESS)")
    g.add_argument("--num-processes", type=int, metavar="P", help="processes in all (or PAMJAX_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, metavar="I", help="this process, 0 … P−1 (or PAMJAX_PROCESS_ID)")
    g.add_argument(
        "--dist-timeout",
        type=int,
        default=120,
        metavar="S",
        help="seconds to wait for the other processes, and to declare a silent one dead (default 120)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pamjax", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)
    s = sub.add_parser("simulate", help="one closed-loop run: trace.csv, metrics.json, trace.png")
    _common(s)
    _model_flag(s)
    s.add_argument("--controller", choices=[*FEEDBACK_CONTROLLERS, "open-loop"], default="poarc")
    s.add_argument("--reference", default="sine", help="step | sine | FILE.csv (t_s, theta_x_deg, theta_y_deg)")
    s.add_argument("--duration", type=float, default=30.0, help="seconds (default 30)")
    s.add_argument("--valve-mode", choices=["pwm", "average"], default="pwm")
    s.add_argument("--commands", help="open-loop only: CSV with columns u1, u2, u3, one row per control period")
    s.set_defaults(handler="simulate")
    r = sub.add_parser("reproduce", help="the paper's experiments on the nominal rig (main job)")
    _common(r)
    _model_flag(r)
    r.add_argument("--quick", action="store_true", help="short runs, same files (under a minute)")
    r.add_argument("--quiet", action="store_true", help="no progress bar (also off when stderr is not a terminal)")
    r.set_defaults(handler="reproduce")
    w = sub.add_parser("sweep", help="Monte Carlo over an uncertainty set: samples.csv, summary.json, plots")
    _common(w)
    _model_flag(w)
    w.add_argument("--n", type=int, default=256, help="number of sampled rigs (default 256)")
    w.add_argument("--quiet", action="store_true", help="no progress bar (also off when stderr is not a terminal)")
    _cluster_flags(w)
    w.add_argument("--uncertainty", default="default", help="uncertainty TOML file, or 'default'")
    w.add_argument("--controller", choices=list(FEEDBACK_CONTROLLERS), default="poarc")
    w.add_argument("--reference", default="sine", help="step | sine | FILE.csv")
    w.add_argument("--duration", type=float, default=30.0)
    w.add_argument("--valve-mode", choices=["pwm", "average"], default="pwm")
    w.add_argument("--chunk", type=int, default=64, help="rollouts per batch (memory bound)")
    w.add_argument("--spec", action="append", help="a requirement for the yield, e.g. L2_deg<=0.3 (repeatable)")
    w.add_argument("--sensitivity", action="store_true", help="gradient of the cost at the nominal point")
    w.add_argument("--worst-case", action="store_true", help="projected gradient ascent inside the box")
    w.add_argument("--worst-starts", type=int, default=4)
    w.add_argument("--worst-steps", type=int, default=15)
    w.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out (same settings)")
    w.set_defaults(handler="sweep")
    t = sub.add_parser("tune", help="gradient tuning of controller gains over an uncertainty set")
    _common(t)
    _model_flag(t)
    t.add_argument("--quiet", action="store_true", help="no progress bar (also off when stderr is not a terminal)")
    _cluster_flags(t)
    t.add_argument(
        "--tune",
        default="k,kc,k2,k3,gamma2,gamma3",
        help="gains to tune, comma-separated. gamma2[0] (the rate of d̂x0) barely moves the cost: its regressor "
        "φ2[0] = n_a ζθ1 + 1 is nearly zero by construction (≈ −g_b x2/k); measured, 1 %% of it moves a 1 s cost by "
        "~1e-13 relative, so leave it out to save budget",
    )
    t.add_argument("--controller", choices=list(FEEDBACK_CONTROLLERS), default="poarc")
    t.add_argument(
        "--method",
        choices=["auto", "gradient", "cmaes"],
        default="auto",
        help="gradient (adam on smooth-path gradients), cmaes (CMA-ES on the exact path, no gradients) or auto "
        "(default): the race's winner at equal wall time, the gradient for six shared gains (level with CMA-ES) "
        "and CMA-ES for per-muscle gains (lower on fresh seeds), except CMA-ES for six shared gains and the "
        "gradient for per-muscle gains under poarc-aw; a gradient option on the command line makes it the "
        "gradient (README, 'Gradient or CMA-ES?')",
    )
    t.add_argument(
        "--steps", type=int, default=None, help="gradient steps or CMA-ES generations (default 50, or unlimited with --budget-s)"
    )
    t.add_argument(
        "--budget-s",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds of optimisation (compilation not counted), then validate as usual",
    )
    t.add_argument("--popsize", type=int, default=8, help="CMA-ES population per generation (default 8)")
    t.add_argument("--sigma0", type=float, default=0.3, help="CMA-ES initial step in log-gain units (default 0.3)")
    t.add_argument(
        "--cmaes-path",
        choices=["exact", "smooth"],
        default="exact",
        help="CMA-ES evaluates on the exact pwm path (default) or the smooth one",
    )
    t.add_argument("--batch", type=int, default=8, help="rigs per step (fresh minibatch each step)")
    t.add_argument("--uncertainty", default="default")
    t.add_argument("--reference", default="sine")
    t.add_argument("--duration", type=float, default=10.0, help="rollout length in s (default 10)")
    t.add_argument("--lr", type=float, help="gradient: Adam step in log-gain units (default 0.1)")
    t.add_argument(
        "--schedule",
        choices=["constant", "cosine"],
        help="gradient: Adam's step length, cosine (default: decays to zero over --steps, or over --budget-s by the clock) or constant",
    )
    t.add_argument("--box", type=float, default=10.0, help="gains stay within [g0/box, g0·box]")
    t.add_argument(
        "--mode",
        choices=["auto", "reverse", "forward"],
        help="gradient: forward (jacfwd, one tangent per tuned number), reverse (checkpointed) or auto (default: "
        "forward up to 3 tuned numbers, reverse beyond, its windows side by side)",
    )
    t.add_argument(
        "--line-search",
        metavar="C1,C2,...",
        help="gradient: each step also scores x + c·Δ for these multipliers c of the update Δ (and c = 0) "
        "on its own rigs, in one batched forward rollout, and takes the best ('off': plain steps)",
    )
    t.add_argument(
        "--smoothing",
        type=float,
        help="gradient: each rollout runs at the log-gains plus σ·N(0, I), so the gradient is that of the cost "
        "smoothed at scale σ (default 0)",
    )
    t.add_argument(
        "--margin",
        type=float,
        help="gradient: minimise the mean of the cost at the gains and at every gain e^δ higher, a gain margin "
        "the gradient can see (δ in log-gain units, default 0: off; twice the rollouts per step)",
    )
    t.add_argument(
        "--estimator",
        choices=("first", "mixed"),
        help="gradient: the step's gradient estimate: first (exact gradients, default) or mixed (every rig runs an "
        "antithetic pair at ±σ of --smoothing, default 0.1; their cost differences and exact gradients are blended "
        "by their variances; twice the rollouts per step)",
    )
    t.add_argument(
        "--clip-median",
        type=float,
        help="gradient: scale a step's gradient whose norm exceeds this factor × the median of the earlier steps' "
        "norms down to it, so one rig near a cliff does not take over Adam's moments (default 1; 0: off)",
    )
    t.add_argument(
        "--rig-clip",
        type=float,
        help="gradient: scale each rig's own gradient longer than this factor × the batch's median per-rig norm down "
        "to it before the mean, so a rig at a cliff or in a limit cycle cannot set the step's direction (default 0: off)",
    )
    t.add_argument(
        "--hard-rigs",
        type=int,
        help="gradient: every step also runs this many rigs of a memory that keeps the costliest rigs met so far "
        "(re-scored each step at the current gains), so a rare rig near a stability cliff stays in the objective "
        "(default 0: off)",
    )
    t.add_argument(
        "--hard-rank",
        choices=("cost", "slope"),
        help="gradient: what the --hard-rigs memory ranks rigs by: cost (their cost at the step's gains, default) or "
        "slope (the norm of their own gradient: a rig near a cliff, still cheap, has a steep cost)",
    )
    t.add_argument(
        "--outlier-skip",
        type=float,
        help="gradient: skip a step whose gradient norm exceeds this factor × the median of the earlier steps' norms "
        "(default 100; 0: never; a non-finite gradient always is)",
    )
    t.add_argument(
        "--lr-factor",
        metavar="NAME=F,...",
        help="gradient: Adam's step for the named (tuned) gains' numbers is F × --lr, F in [0.1, 10] "
        "(default off: every gain's step is --lr; e.g. gamma3=3, README 'Gradient or CMA-ES?')",
    )
    t.add_argument(
        "--retreat",
        type=float,
        help="gradient: when a scored iterate's selection cost exceeds this factor × the best so far (a stability "
        "cliff crossed), go back to the best iterate, restart Adam there and halve its step (default 0: off)",
    )
    t.add_argument(
        "--select-batch",
        type=int,
        help="gradient: rigs of the fixed selection batch (default: --batch)",
    )
    t.add_argument(
        "--select-path",
        choices=("smooth", "exact"),
        help="gradient: the path the selection batch runs: smooth (the gradient's, default) or exact (pwm valves, "
        "the validation's)",
    )
    t.add_argument(
        "--window",
        type=float,
        help="gradient: truncated gradient windows of this many seconds (default 2.5 when --duration is longer; 0: the "
        "whole rollout): the cost is unchanged, derivatives are cut at each window start",
    )
    t.add_argument(
        "--window-cut",
        choices=("all", "plant"),
        help="gradient: what a window start cuts: all (the plant's and the controller's state) or plant (the "
        "plant's only, so the adaptive estimates and observers carry the gains' derivative across windows)",
    )
    t.add_argument("--aggregate", choices=["mean", "cvar", "softmax"], default="mean")
    t.add_argument("--alpha", type=float, default=0.2, help="CVaR fraction")
    t.add_argument("--w-tv", type=float, default=1e-4, help="weight of the command total variation (chattering)")
    t.add_argument(
        "--validate",
        type=int,
        help="held-out rigs for before/after (exact path; default 256: the score's standard error is printed)",
    )
    t.add_argument("--checkpoint-every", type=int, default=5)
    t.add_argument(
        "--select-every",
        type=int,
        default=None,
        help="score on a fixed selection batch every N steps and keep the best iterate (0: keep the last; default 5, "
        "CMA-ES: off)",
    )
    t.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz (CMA-ES: DIR/checkpoint-cmaes.npz)")
    t.add_argument("--check-grad", action="store_true", help="compare the gradient with finite differences first")
    t.add_argument(
        "--no-paper-check", action="store_true", help="skip the before/after check on the paper's two 30 s trajectories"
    )
    t.add_argument(
        "--per-muscle",
        action="store_true",
        help="one value of every tuned gain per muscle (the POARC is three SISO loops): k,kc,k2,k3,gamma3 are 15 "
        "numbers, gamma2 6; gains.json then holds lists that every command's --config loads",
    )
    t.set_defaults(handler="tune")
    f = sub.add_parser("fit", help="fit the muscle force curve (or volume curve) to a rig log")
    f.add_argument(
        "kind",
        choices=["force", "volume", "rig"],
        help="force: static bench log; volume: pressure "
        "transients; rig: the rig's own running log (posture, commands, optional pressures)",
    )
    f.add_argument("log", help="rig log: CSV (units in column names, # comments) or NPZ")
    _common(f)
    f.add_argument("--model", choices=["tondu", "poly"], help="force: force model (default tondu, the paper's Eq. (2))")
    f.add_argument("--nominal-diameter", type=float, help="muscle inner diameter D0 in m (default 0.04)")
    f.add_argument("--nominal-length", type=float, help="rest length L0 in m, for logs with length_m")
    f.add_argument("--columns", help="column names of a headerless CSV, comma-separated, e.g. contraction,pressure_kpa,force_n")
    f.add_argument("--huber", type=float, help="Huber loss threshold in N (robust fit)")
    f.add_argument("--contraction-range", help="LO,HI: fit only points with LO ≤ ε ≤ HI (e.g. 0,0.25, the model's range)")
    f.add_argument(
        "--free",
        help="volume: parameters to fit, comma-separated (default "
        "muscle.volume_scale,muscle.volume_curvature,muscle.dead_volume; also valve.conductance, gas.lambda_a)",
    )
    f.add_argument("--segment", type=int, help="volume: control periods per shooting window (default 20)")
    f.add_argument("--valve-mode", choices=["pwm", "average"], help="volume, rig: valve model of the fit (default pwm)")
    f.add_argument("--folds", type=int, help="force: k of the k-fold held-out RMS (default 5)")
    f.add_argument("--validate", metavar="LOG2", help="rig: a second log to score the fit on (default: every 5th window of LOG)")
    f.add_argument("--window", type=float, help="rig: shooting window in s (default 1; at least 5 control periods)")
    f.add_argument("--loss", choices=["linear", "soft_l1", "huber"], help="rig: least-squares loss (default linear)")
    f.add_argument(
        "--force-model",
        choices=["tondu", "tondu4"],
        help="rig: the muscle force curve to fit: tondu (the paper's Eq. (2), default) or tondu4 (the same with ε³, ε⁴ "
        "terms in A(l) and F_r(l): muscle.area_c3, area_c4, c3, c4 freed; still affine in p, so the controllers can use it)",
    )
    f.add_argument(
        "--per-muscle",
        action="store_true",
        help="rig: one static-force gain per muscle (muscle.force_gain_1..3 freed): real muscles differ by a few percent",
    )
    f.add_argument("--quiet", action="store_true", help="no progress on stderr (also off when stderr is not a terminal)")
    f.add_argument(
        "--allow-unconverged",
        action="store_true",
        help="exit 0 even when the fit did not converge or a "
        "parameter ended on a bound (default: exit code 3, outputs still written)",
    )
    f.set_defaults(handler="fit")
    q = sub.add_parser("params", help="list every rig parameter: path, nominal value, unit, range, origin")
    q.add_argument("--format", choices=["md", "toml"], default="md", help="md: a table; toml: a --config file to edit")
    q.add_argument("--uncertainty", action="store_true", help="print the default uncertainty set (TOML) instead")
    q.add_argument("--config", action="append", help="TOML file of overrides to apply before listing (repeatable)")
    q.add_argument("--set", action="append", metavar="PATH=VALUE", help="override one parameter (repeatable)")
    _rig_flag(q)
    q.set_defaults(handler="params")
    b = sub.add_parser("bench", help="throughput, compile time and gradient cost against NumPy and SciPy peers")
    b.add_argument("--out", help="output directory (created; must be empty unless --force)")
    b.add_argument("--force", action="store_true", help="replace the contents of a non-empty --out")
    b.add_argument(
        "--quick",
        action="store_true",
        help="small batches and horizons: the same protocol as a smoke test (about 4 min, mostly compilation)",
    )
    b.add_argument("--quiet", action="store_true", help="no progress bar (also off when stderr is not a terminal)")
    b.set_defaults(handler="bench")
    return parser
