"""The ``pamjax`` command: thin handlers over the library (the composition root).

Every subcommand takes ``--out DIR`` (refuses a non-empty DIR unless ``--force``), ``--seed N``,
``--config FILE.toml`` and repeatable ``--set path=value`` (:mod:`pamjax.inputs`). A handler
turns the flags into library arguments, calls one library function that returns a typed result
(:class:`pamjax.studies.SimulationResult`, :class:`pamjax.studies.SweepResult`,
:class:`pamjax.tuning.session.TuneReport`, :class:`pamjax.tuning.jobs.FitReport`) and writes it. Outputs are
built in a hidden sibling folder and moved into place only when complete, with a ``run.json``
(:mod:`pamjax.provenance`). Bad input anywhere raises :class:`pamjax.errors.InputError`, caught
once in :func:`main`: one line on stderr naming the field, exit code 2, nothing written.
The flags themselves are declared in :mod:`pamjax.cli_parser`.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from . import inputs as I
from . import outdir
from .cli_parser import build_parser
from .errors import InputError, UsageError
from .provenance import Invocation, staged

EXIT_USAGE = 2


def _jax():
    import jax

    jax.config.update("jax_enable_x64", True)
    return jax


def _progress(args) -> bool:
    from .progress import wanted

    return wanted(getattr(args, "quiet", False))


def _say(*lines) -> None:
    for line in lines:
        print(line, file=sys.stderr, flush=True)


def _out(args, resume_marker: str | None = None, missing=None, lock: bool = True) -> Path:
    """The checked ``--out`` folder, locked for this process (``lock``); with ``--resume``,
    ``resume_marker`` inside it must exist."""
    if not args.out:
        raise UsageError("--out DIR is required")
    out = Path(args.out)
    if resume_marker is not None and args.resume:
        if not (out / resume_marker).exists():
            raise UsageError(missing(out, out / resume_marker))
        return outdir.check_out(args.out, True, lock)
    return outdir.check_out(args.out, args.force, lock)


def _write(out: Path, inv: Invocation, result, *lines, keep=(), **kw) -> None:
    """``result.write`` into the staged ``out`` (with run.json), then its summary lines and the files."""
    with staged(out, inv, keep=keep) as tmp:
        names = result.write(tmp, inv.provenance(), **kw)
    print(*lines, f"wrote {out}/{', '.join(names)}", sep="\n")


def cmd_params(args, inv: Invocation):
    from .params import parameter_markdown, parameter_toml

    if args.uncertainty:
        from .uncertainty import default_set_text

        return print(default_set_text(), end="")
    rig = I.rig(args.rig, inv.overrides.rig)
    # the gains and sim settings are checked too, though the table shows the rig: a config that
    # `params` accepts must be one every other command accepts
    from .plant import SimConfig

    I.sim_config(SimConfig(), inv.overrides.sim)
    if inv.overrides.gains:  # whose gains they are is not said here: those of some controller, each in its range
        errors = []
        for name in I.FEEDBACK_CONTROLLERS:
            try:
                I.controller_and_gains(name, 1, SimConfig().control_period, None, inv.overrides.gains)
                break
            except InputError as e:
                errors.append(e)
        else:
            raise errors[0]
    print((parameter_markdown if args.format == "md" else parameter_toml)(rig), end="")


def cmd_simulate(args, inv: Invocation):
    out = _out(args)
    jax = _jax()
    from .plant import SimConfig
    from .simulate import n_periods
    from .studies import simulation

    over = inv.overrides
    rig = I.rig(args.rig, over.rig)
    config = I.sim_config(SimConfig(valve_mode=args.valve_mode), over.sim)
    I.check_duration(args.duration)
    if args.commands and args.controller != "open-loop":
        raise UsageError(
            f"--commands {args.commands}: only the open-loop controller plays commands (--controller {args.controller} computes its own)"
        )
    reference = I.reference(args.reference)
    steps = n_periods(args.duration, config)
    I.check_memory(steps, 1)
    ctrl, gains = I.controller_and_gains(args.controller, steps, config.control_period, args.commands, over.gains)
    cm = I.controller_model(args.model)
    inv = dataclasses.replace(inv, model=cm.record())
    print(f"simulating {args.controller}, {args.duration:g} s, {config.valve_mode} valves, model {cm.label} ...")
    title = f"{args.controller}, {config.valve_mode} valves, model {cm.label}"
    key = jax.random.PRNGKey(args.seed)
    result = simulation(ctrl, gains, rig, reference, duration=args.duration, config=config, key=key, title=title, model=cm.model)
    _write(out, inv, result, result.line(), comment=f"pamjax simulate --controller {args.controller} --seed {args.seed}")


def cmd_reproduce(args, inv: Invocation):
    out = outdir.check_out(str(args.out or Path("results") / time.strftime("reproduce-%Y%m%d-%H%M%S")), args.force)  # locks it
    _jax()
    from pamjax import reproduce

    over = inv.overrides
    cm = I.controller_model(args.model)
    inv = dataclasses.replace(inv, model=cm.record())
    with staged(out, inv) as tmp:
        table = reproduce.run(
            tmp,
            rig=I.rig(args.rig, over.rig),
            quick=args.quick,
            seed=args.seed,
            gain_overrides=lambda g: I.apply_gain_overrides(g, over.gains),
            sim_config=lambda c: I.sim_config(c, over.sim),
            progress=_progress(args),
            run=inv.provenance(),
            model=cm.model,
        )
    print(table)
    print(f"wrote {out}/ (metrics.json, report.md, fig2..fig8 PNGs)")


def cmd_sweep(args, inv: Invocation):
    from . import distributed as D

    cluster = args.cluster
    missing = lambda out, _: f"--resume: no interrupted sweep in {out} ({out / '.partial'}/signature.json missing)"  # noqa: E731
    out = D.start_together(cluster, lambda: _out(args, ".partial/signature.json", missing)) or Path(args.out or ".")
    jax = _jax()
    from . import statistics
    from . import sweep as sweep_mod
    from . import uncertainty as unc
    from .plant import SimConfig
    from .simulate import n_periods
    from .studies import sweep_study

    for name in ("n", "chunk", "worst_starts", "worst_steps"):
        I.at_least("--" + name.replace("_", "-"), getattr(args, name), 1)
    I.check_duration(args.duration)
    uset, specs = unc.load_set(args.uncertainty), [statistics.parse_spec(s) for s in args.spec or []]
    over = inv.overrides
    base = I.rig(args.rig, over.rig)
    uset = uset.free_on(base)[0]
    cm = I.controller_model(args.model, uset.mismatch)
    inv = dataclasses.replace(inv, model=cm.record())
    config = I.sim_config(SimConfig(valve_mode=args.valve_mode), over.sim)
    steps = n_periods(args.duration, config)
    ctrl, gains = I.controller_and_gains(args.controller, steps, config.control_period, None, over.gains)
    reference = I.reference(args.reference)  # read before the checkpoint folder exists
    I.check_memory(steps, min(args.chunk, args.n))
    I.check_memory(1, args.n, I.SAMPLE_BYTES, "the samples' parameters and metrics", "lower --n")
    keys = ("n", "chunk", "seed", "duration", "controller", "reference")
    signature = sweep_mod.checkpoint_signature(
        **{k: getattr(args, k) for k in keys},
        valve_mode=config.valve_mode,
        uncertainty=repr(uset),
        overrides=repr(sorted(over.all.items())),
        model=repr(cm.record()),
        devices=len(jax.devices()),
    )
    partial = out / ".partial"
    D.start_together(cluster, lambda: sweep_mod.prepare_checkpoint(partial, signature, args.resume, out))
    _say(
        f"sweep: {args.n} rigs × {args.duration:g} s, {args.controller}, {config.valve_mode} valves, "
        f"{len(uset.params)} uncertain parameters, {len(jax.devices())} device(s)"
    )
    writer = D.writes(cluster)
    result = sweep_study(
        ctrl, gains, uset, reference, n=args.n, key=jax.random.PRNGKey(args.seed), duration=args.duration,
        config=config, chunk=args.chunk, base=base, specs=specs, sensitivity=args.sensitivity, worst_case=args.worst_case,
        worst_starts=args.worst_starts, worst_steps=args.worst_steps, checkpoint_dir=partial if writer else None,
        progress=_progress(args) and writer, writer=writer, model=cm.model,
    )  # fmt: skip
    if not D.not_the_writer(cluster, args.out):
        _write(out, inv, result, result.line())  # replaces the old outputs and drops the checkpoint


# the options of each fit kind (every other one is refused: it would be silently ignored)
FIT_OPTIONS = {
    "force": ("model", "nominal_diameter", "nominal_length", "huber", "contraction_range", "folds"),
    "volume": ("free", "segment", "valve_mode"),
    "rig": ("free", "validate", "window", "loss", "valve_mode", "force_model", "per_muscle"),
}
FIT_DEFAULTS = {"model": "tondu", "folds": 5, "segment": 20, "valve_mode": "pwm", "loss": "linear", "force_model": "tondu"}


def _only_options_of(args) -> None:
    """Refuse an option of another fit kind, then fill this kind's defaults into ``args``."""
    mine = FIT_OPTIONS[args.kind]
    for name in sorted({n for names in FIT_OPTIONS.values() for n in names}):
        value = getattr(args, name)
        if name not in mine and value not in (None, False):
            owners = " and ".join(f"fit {k}" for k, n in FIT_OPTIONS.items() if name in n)
            raise UsageError(f"fit {args.kind}: --{name.replace('_', '-')} is an option of {owners}")
    for name, default in FIT_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, default)


def cmd_fit(args, inv: Invocation):
    out = _out(args)
    _jax()
    from pamjax.tuning import jobs

    over = inv.overrides
    over.only_rig(f"fit {args.kind}")
    _only_options_of(args)
    base = I.rig(args.rig, over.rig)
    common = dict(columns=args.columns, progress=_progress(args))
    if args.kind == "force":
        report = jobs.force_fit(
            args.log, base, model=args.model, diameter=args.nominal_diameter, nominal_length=args.nominal_length,
            length_from_rig="muscle.rest_length" in over.rig, huber=args.huber, folds=args.folds,
            contraction_range=args.contraction_range, seed=args.seed, **common,
        )  # fmt: skip
    elif args.kind == "volume":
        report = jobs.volume_fit(
            args.log, base, rig_overrides=over.rig, free=args.free, segment=args.segment, valve_mode=args.valve_mode, **common
        )
    else:
        report = jobs.rig_fit(
            args.log, base, free=args.free, window=args.window, validate=args.validate, valve_mode=args.valve_mode,
            loss=args.loss, seed=args.seed, force_model=args.force_model, per_muscle=args.per_muscle, **common,
        )  # fmt: skip
    _write(out, inv, report, *report.lines)
    adequacy = report.result.get("adequacy")
    if adequacy is not None and not adequacy["adequate"]:
        _say(f"warning: {adequacy['verdict']}")
    code, warning = report.verdict(args.allow_unconverged)
    if warning:
        _say(warning)
    return code


def cmd_tune(args, inv: Invocation):
    from pamjax.tuning import session

    from . import distributed as D

    cluster = args.cluster
    options = session.TuneOptions.from_namespace(args)
    name = options.checkpoint_name
    missing = lambda _, marker: f"--resume: no checkpoint at {marker}"  # noqa: E731
    out = D.start_together(cluster, lambda: _out(args, name, missing))
    if not D.writes(cluster) and args.resume:  # every process resumes from the same state: it must see the file
        out = _out(args, name, lambda _, m: f"--resume: no checkpoint at {m} on this host (the folder must be shared)", False)
    out = out or Path(args.out or ".")
    _jax()
    problem = session.prepare(options, I.rig(args.rig, inv.overrides.rig), inv.overrides, args.model)
    inv = dataclasses.replace(inv, model=problem.model.record())
    D.start_together(cluster, lambda: session.prepare_checkpoint(problem, out / name, args.resume))
    _say(problem.header())
    writer = D.writes(cluster)
    report = session.run(
        problem, checkpoint=out / name, resume=args.resume, progress=_progress(args) and writer, write_checkpoint=writer
    )
    if not D.not_the_writer(cluster, args.out):
        _write(out, inv, report, report.line(), keep=(name,))  # the checkpoint stays: --resume can extend the run


def cmd_bench(args, inv: Invocation):
    out = _out(args)
    _jax()
    from pamjax import bench

    with staged(out, inv) as tmp:
        result = bench.run(tmp, quick=args.quick, log=_say, progress=_progress(args))
    print(bench.format_table(result))
    print(f"wrote {out}/bench.json, bench.md")


HANDLERS = {
    "params": cmd_params,
    "simulate": cmd_simulate,
    "reproduce": cmd_reproduce,
    "sweep": cmd_sweep,
    "fit": cmd_fit,
    "tune": cmd_tune,
    "bench": cmd_bench,
}


def _kept(args, e: KeyboardInterrupt) -> str:
    """What an interrupted run left to resume from, in words."""
    from .interrupts import Interrupted

    if isinstance(e, Interrupted) and e.kept:
        return f"kept {e.kept}"
    out = getattr(args, "out", None)
    names = sorted(n for n in outdir.run_state(Path(out)) if (Path(out) / n).exists()) if out and Path(out).is_dir() else []
    if names:
        return f"{out} keeps {', '.join(names)} (--resume continues it)"
    return "nothing was written"


def main(argv=None) -> int:
    """Run one ``pamjax`` command; returns its exit code (2: bad input, 1: the processes of a
    multi-process run could not start together, 130: interrupted, 3: a fit not to be trusted)."""
    from .distributed import JoinError

    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = None
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return EXIT_USAGE
        inv = Invocation.from_args(args, argv)
        from .distributed import from_flags_and_env, join, use_all_cores

        use_all_cores()
        from . import compile_cache

        if args.command == "bench":
            compile_cache.disable()  # the bench measures compilation
        else:
            compile_cache.enable()
        import matplotlib

        matplotlib.use("Agg")  # the command writes files; the library leaves the backend to its caller
        args.cluster = None
        if hasattr(args, "coordinator"):
            args.cluster = from_flags_and_env(args.coordinator, args.num_processes, args.process_id, args.dist_timeout)
            join(args.cluster)
        from .interrupts import watched

        with watched() as ctrl_c:
            code = HANDLERS[args.handler](args, inv) or 0
        if ctrl_c.requested():  # a Ctrl-C that a finalizer swallowed: the run finished regardless
            where = f" in {args.out}" if getattr(args, "out", None) else ""
            print(f"pamjax: interrupted as the run finished; its outputs{where} are complete", file=sys.stderr)
            return 130
        return code
    except InputError as e:
        print(f"pamjax: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as e:
        print(f"pamjax: interrupted; {_kept(args, e)}", file=sys.stderr)
        return 130
    except JoinError as e:
        print(f"pamjax: error: {e}", file=sys.stderr)
        return 1
    finally:
        outdir.release()  # the --out folder is free for the next run


if __name__ == "__main__":
    sys.exit(main())
