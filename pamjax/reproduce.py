"""`pamjax reproduce`: the paper's experiments (Figs. 2–8) in simulation, on the nominal rig.

1. Smooth step (Figs. 2, 3): POARC; posture vs reference, estimated disturbances and pressures.
2. Sinusoid θx 2°, θy 5°, 15 s (Figs. 4–6): POARC vs ARC with pressure sensors.
3. POARC vs SMC on the same sinusoid (Fig. 7): length errors and valve activity.
4. Dither (Fig. 8): +1° on both measured angles for 0.2 s at t = 12 s; recovery time.

All runs use ``pwm`` valves, the full MIMO plant with sensor noise, and controllers built on the
*nominal* copy of the rig (the plant may be overridden with ``--set``). Every run has the same
horizon so each controller compiles once.

On a rig with unmodelled effects (``--rig realistic``, docs/model.md §9) the step and the sinusoid
also run on the same rig without them and with each effect alone, and the report sets the paper's
numbers beside them: how much of the gap between the nominal simulation and the real rig each
effect accounts for, one effect at a time.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np  # noqa: E402

from pamjax import controllers as c  # noqa: E402
from pamjax import metrics as metrics_mod  # noqa: E402
from pamjax import progress as progress_mod  # noqa: E402
from pamjax.params import active_effects, nominal_rig, without_effects  # noqa: E402
from pamjax.plant import SimConfig  # noqa: E402
from pamjax.reference import paper_sine, paper_step  # noqa: E402
from pamjax.simulate import controller_model, simulate  # noqa: E402

PAPER = {
    "step": {"poarc": {"eF_deg": [0.03852, 0.03317], "eM_deg": [0.93118, 0.73650]}},
    "sine": {"poarc": {"L2_deg": [0.07146, 0.15243], "eM_deg": [0.20250, 0.44423]}},
    "notes": {
        "arc": "ARC with pressure sensors: slightly smaller e_M than POARC",
        "smc": "SMC without pressure sensors: severe chattering, valves switching all the time",
        "dither": "large error while the dither lasts, then back without fluctuation",
    },
}

DITHER_DEG = 1.0
DITHER_LEN_S = 0.2


def recovery(trace, start: float, length: float) -> dict:
    """Recovery after the dither: time from its end until max_axis |e| stays below 2× the pre-dither e_M."""
    t = np.asarray(trace.t)
    e = np.rad2deg(np.abs(np.asarray(trace.theta) - np.asarray(trace.theta_ref))).max(axis=1)
    pre = (t >= max(0.5 * start, start - 5.0)) & (t < start)
    e_pre = float(e[pre].max())
    end = start + length
    after = t >= end
    above = np.nonzero(after & (e >= 2 * e_pre))[0]
    if above.size == 0:
        rec = 0.0
    elif above[-1] == t.size - 1:
        rec = None  # still above at the end of the run: not recovered
    else:
        rec = float(t[above[-1] + 1] - end)
    during = (t >= start) & (t < end + 0.5)
    tail = t >= t[-1] - 2.0
    return {
        "recovery_s": rec,
        "pre_dither_eM_deg": e_pre,
        "dither_eM_deg": float(e[during].max()),
        "final_eM_deg": float(e[tail].max()),
    }


def _run(ctrl, gains, rig, ref, duration, config, seed, model="nominal"):
    model = controller_model(model, rig)
    tr = simulate(ctrl, gains, rig, ref, duration=duration, model=model, config=config, key=jax.random.PRNGKey(seed))
    tr.t.block_until_ready()
    return tr


def _scored(tr, rig, config: SimConfig) -> dict:
    """The trace's metrics in both frames: of the true posture, and as its sensors report it."""
    m = metrics_mod.metrics(tr, rig, config.control_period)
    m.update(metrics_mod.measured_frame(tr, config.control_period, config.measurement_delay))
    return metrics_mod.to_json(m)


SINE_AMPLITUDE_DEG = (2.0, 5.0)  # paper_sine(): θx, θy
SINE_PERIOD_S = 15.0
FAST_PERIOD_S = 0.01  # the 100 Hz PWM variant: the paper does not give its period


def _lag(l2) -> dict:
    return metrics_mod.sinusoid_lag(l2, SINE_AMPLITUDE_DEG, SINE_PERIOD_S)


def frames_table(attr: dict) -> str:
    """Both frames side by side, per column of the attribution: the sinusoid's L2 of the true and of
    the measured posture, the lag each axis's measured L2 amounts to, the lag of its growth with
    the amplitude (:func:`pamjax.metrics.sinusoid_lag`), and the step's measured e_M."""
    cols = list(attr)
    rows = ["| quantity | " + " | ".join(c.replace("_", " ") for c in cols) + " | paper |", "|" + "---|" * (len(cols) + 2)]
    paper_lag = _lag(PAPER["sine"]["poarc"]["L2_deg"])

    def row(label, get, paper, fmt):
        rows.append(f"| {label} | " + " | ".join(fmt(get(attr[c])) for c in cols) + f" | {fmt(paper)} |")

    deg = lambda v: f"{v:.4f}°"  # noqa: E731
    sec = lambda v: f"{v:.3f} s"  # noqa: E731
    for j, ax in enumerate("xy"):
        row(f"sine L2 {ax}, true posture", lambda a, j=j: a["sine"]["L2_deg"][j], math.nan, lambda v: "–" if v != v else deg(v))
    for j, ax in enumerate("xy"):
        row(f"sine L2 {ax}, measured", lambda a, j=j: a["sine"]["L2_meas_deg"][j], PAPER["sine"]["poarc"]["L2_deg"][j], deg)
    for j, ax in enumerate("xy"):
        row(f"lag {ax} (measured L2)", lambda a, j=j: _lag(a["sine"]["L2_meas_deg"])["lag_s"][j], paper_lag["lag_s"][j], sec)
    row("lag of the amplitude slope", lambda a: _lag(a["sine"]["L2_meas_deg"])["slope_lag_s"], paper_lag["slope_lag_s"], sec)
    for j, ax in enumerate("xy"):
        row(f"step e_M {ax}, measured", lambda a, j=j: a["step"]["eM_meas_deg"][j], PAPER["step"]["poarc"]["eM_deg"][j], deg)
    return "\n".join(rows)


def _figures(out: Path, traces: dict, dither_window) -> None:
    step, sine_p, sine_a, sine_s, dith = (traces[k] for k in ("step", "sine_poarc", "sine_arc", "sine_smc", "dither"))
    deg = np.rad2deg

    def save(fig, name):
        for a in fig.axes:
            a.grid(alpha=0.3)
            if a.get_legend_handles_labels()[0]:
                a.legend(fontsize=7, loc="upper right", ncol=3)
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)

    t = np.asarray(step.t)
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for j, n in enumerate("xy"):
        ax[0].plot(t, deg(step.theta[:, j]), label=f"θ{n}")
        ax[0].plot(t, deg(step.theta_ref[:, j]), "--", label=f"θ{n} desired")
        ax[1].plot(t, deg(step.theta[:, j] - step.theta_ref[:, j]), label=f"e{n}")
    ax[0].set_ylabel("posture (deg)"), ax[1].set_ylabel("error (deg)"), ax[1].set_xlabel("t (s)")
    ax[0].set_title("Fig. 2 — smooth step response of POARC (simulated)")
    save(fig, "fig2_step.png")

    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    d = step.diagnostics
    for i in range(3):
        ax[0].plot(t, np.asarray(d.d_hat_x[:, i]), label=f"d̂x{i + 1}")
        (line,) = ax[1].plot(t, np.asarray(step.p[:, i]) / 1e3, label=f"p{i + 1} true")
        ax[1].plot(t, np.asarray(d.p_hat[:, i]) / 1e3, ":", color=line.get_color(), label=f"p̂{i + 1}")
        ax[2].plot(t, np.asarray(step.u[:, i]), lw=0.6, label=f"u{i + 1}")
    ax[0].set_ylabel("d̂x0 (m/s²)"), ax[1].set_ylabel("pressure (kPa)"), ax[2].set_ylabel("u"), ax[2].set_xlabel("t (s)")
    ax[0].set_title("Fig. 3 — estimates of lumped disturbance and pressures, smooth step")
    save(fig, "fig3_step_estimates.png")

    t = np.asarray(sine_p.t)
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for j, n in enumerate("xy"):
        ax[0].plot(t, deg(sine_p.theta[:, j]), label=f"θ{n} POARC")
        ax[0].plot(t, deg(sine_p.theta_ref[:, j]), "k--", lw=0.8, label=f"θ{n} desired")
        ax[1 + j].plot(t, deg(sine_p.theta[:, j] - sine_p.theta_ref[:, j]), label="POARC")
        ax[1 + j].plot(t, deg(sine_a.theta[:, j] - sine_a.theta_ref[:, j]), label="ARC (pressure sensors)")
        ax[1 + j].set_ylabel(f"e{n} (deg)")
    ax[0].set_ylabel("posture (deg)"), ax[2].set_xlabel("t (s)")
    ax[0].set_title("Fig. 4 — sinusoidal tracking, POARC vs ARC")
    save(fig, "fig4_sine.png")

    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i in range(3):
        ax[i].plot(t, np.asarray(sine_p.p[:, i]) / 1e3, label=f"p{i + 1} measured (true)")
        ax[i].plot(t, np.asarray(sine_p.diagnostics.p_hat[:, i]) / 1e3, label=f"p̂{i + 1} estimated")
        ax[i].set_ylabel("kPa")
    ax[2].set_xlabel("t (s)")
    ax[0].set_title("Fig. 5 — estimated and true pressures, POARC, sinusoid")
    save(fig, "fig5_sine_pressures.png")

    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i in range(3):
        ax[i].plot(t, np.asarray(sine_p.u[:, i]), lw=0.6, label=f"u{i + 1}")
        ax[i].set_ylabel("duty u")
    ax[2].set_xlabel("t (s)")
    ax[0].set_title("Fig. 6 — control inputs of POARC, sinusoid")
    save(fig, "fig6_sine_inputs.png")

    fig, ax = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
    for col, (tr, name) in enumerate(((sine_p, "POARC"), (sine_s, "SMC"))):
        for i in range(3):
            ax[0, col].plot(t, 1e3 * np.asarray(tr.l[:, i] - tr.l_ref[:, i]), lw=0.7, label=f"l{i + 1} − l{i + 1}d")
            ax[1, col].plot(t, np.asarray(tr.u[:, i]), lw=0.5, label=f"u{i + 1}")
        ax[0, col].set_title(f"{name}: contractive-length errors (mm)")
        ax[1, col].set_title(f"{name}: valve commands")
        ax[1, col].set_xlabel("t (s)")
    save(fig, "fig7_smc.png")

    t = np.asarray(dith.t)
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for j, n in enumerate("xy"):
        ax[0].plot(t, deg(dith.theta[:, j] - dith.theta_ref[:, j]), label=f"e{n} (true posture)")
        ax[1].plot(t, deg(dith.theta_meas[:, j] - dith.theta_ref[:, j]), lw=0.7, label=f"measured θ{n} − desired")
    for a in ax:
        a.axvspan(*dither_window, color="r", alpha=0.15, label="dither")
    ax[0].set_ylabel("error (deg)"), ax[1].set_ylabel("measured error (deg)"), ax[1].set_xlabel("t (s)")
    ax[0].set_title("Fig. 8 — robustness of POARC to a sudden dither of the posture sensors")
    save(fig, "fig8_dither.png")


def _row(name, sim, paper, unit="°"):
    ratio = sim / paper if paper else math.nan
    why = f"{1 / ratio:.1f}× smaller than the paper" if ratio <= 1.0 else f"{ratio:.1f}× larger than the paper"
    return f"| {name} | {sim:.4f}{unit} | {paper:.4f}{unit} | {why} |"


QUANTITIES = (
    ("step e_F", "step", "eF_deg"),
    ("step e_M", "step", "eM_deg"),
    ("sine L2[e]", "sine", "L2_deg"),
    ("sine e_M", "sine", "eM_deg"),
)


def attribution_table(attr: dict) -> str:
    """Nominal, each effect alone, all effects and the paper, per quantity; each effect's share of the
    gap paper − nominal in brackets (100 % = that effect alone would close it; negative = it widens it)."""
    names = [n for n in attr if n not in ("nominal", "all", "all_100Hz")]
    head = "| quantity | nominal | " + " | ".join(f"{n} alone" for n in names) + " | all effects | paper |"
    rows = [head, "|" + "---|" * (len(names) + 4)]
    for label, exp, key in QUANTITIES:
        for j, ax in enumerate("xy"):
            nom = attr["nominal"][exp][key][j]
            paper = PAPER[exp]["poarc"][key][j]
            gap = paper - nom
            cells = []
            for n in names + ["all"]:
                v = attr[n][exp][key][j]
                cells.append(f"{v:.4f}° ({100 * (v - nom) / gap:+.0f} %)" if gap else f"{v:.4f}°")
            rows.append(f"| {label} {ax} | {nom:.4f}° | " + " | ".join(cells) + f" | {paper:.4f}° |")
    return "\n".join(rows)


def report(metrics: dict) -> str:
    e = metrics["experiments"]
    sp, ss, sa, sm = e["step"]["poarc"], e["sine"]["poarc"], e["sine"]["arc"], e["sine"]["smc"]
    rows = ["| quantity | simulated | paper | difference |", "|---|---|---|---|"]
    for j, ax in enumerate("xy"):
        rows.append(_row(f"step e_F {ax}", sp["eF_deg"][j], PAPER["step"]["poarc"]["eF_deg"][j]))
    for j, ax in enumerate("xy"):
        rows.append(_row(f"step e_M {ax}", sp["eM_deg"][j], PAPER["step"]["poarc"]["eM_deg"][j]))
    for j, ax in enumerate("xy"):
        rows.append(_row(f"sine L2[e] {ax}", ss["L2_deg"][j], PAPER["sine"]["poarc"]["L2_deg"][j]))
    for j, ax in enumerate("xy"):
        rows.append(_row(f"sine e_M {ax}", ss["eM_deg"][j], PAPER["sine"]["poarc"]["eM_deg"][j]))
    arc_ok = all(a <= p for a, p in zip(sa["eM_deg"], ss["eM_deg"]))
    rows.append(
        f"| ARC vs POARC e_M | ARC {sa['eM_deg'][0]:.4f}°, {sa['eM_deg'][1]:.4f}° | slightly smaller than POARC | "
        + (
            "Agrees: measured pressures remove the observer's error."
            if arc_ok
            else "Disagrees: here the ARC's e_M is not smaller on every axis (pressure-sensor noise enters its inner loop)."
        )
        + " |"
    )
    ratio = sm["u_tv_per_s"] / max(ss["u_tv_per_s"], 1e-12)
    rows.append(
        f"| SMC chattering (Σ|Δu|/s) | SMC {sm['u_tv_per_s']:.1f}, POARC {ss['u_tv_per_s']:.1f} ({ratio:.1f}×) | severe chattering | "
        + (
            "Agrees: the SMC's command switches far more than the POARC's."
            if ratio >= 3
            else "Only partly: the SMC chatters less than 3× the POARC here."
        )
        + " |"
    )
    d = e["dither"]["poarc"]
    rec = d["recovery_s"]
    rows.append(
        f"| dither recovery | {'not recovered' if rec is None else f'{rec:.3f} s'} (peak {d['dither_eM_deg']:.3f}°, final {d['final_eM_deg']:.4f}°) | back quickly, no fluctuation | "
        + (
            "Agrees: the error returns below twice its pre-dither level within 2 s."
            if rec is not None and rec <= 2
            else "Disagrees: recovery takes longer than 2 s here."
        )
        + " |"
    )
    return "\n".join(rows)


def attribution_figure(path: Path, attr: dict) -> None:
    """One panel per quantity: nominal, each effect alone, all effects (bars) and the paper (line)."""
    names = [n for n in attr if n not in ("nominal", "all", "all_100Hz")]
    cols = ["nominal", *names, "all"]
    fig, axes = plt.subplots(2, 4, figsize=(15, 6.5))
    for col, (label, exp, key) in enumerate(QUANTITIES):
        for j, ax_name in enumerate("xy"):
            a = axes[j, col]
            vals = [attr[c][exp][key][j] for c in cols]
            colors = ["0.6"] + ["C0"] * len(names) + ["C3"]
            a.bar(range(len(cols)), vals, color=colors)
            a.axhline(PAPER[exp]["poarc"][key][j], color="k", ls="--", lw=1, label="paper")
            a.set_xticks(range(len(cols)), [c.replace("_", "\n") for c in cols], fontsize=6, rotation=90)
            a.set_title(f"{label} {ax_name} (deg)", fontsize=9)
            a.grid(alpha=0.3, axis="y")
            if col == 0 and j == 0:
                a.legend(fontsize=7)
    fig.suptitle("POARC errors: nominal rig (grey), each unmodelled effect alone (blue), all (red), paper (dashed)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(
    out: Path,
    *,
    rig=None,
    quick: bool = False,
    seed: int = 0,
    gain_overrides=lambda g: g,
    sim_config=lambda c: c,
    log=print,
    progress: bool = False,
    run: dict | None = None,
    model="nominal",
) -> str:
    """Run the four experiments, write metrics.json, report.md and the figures into ``out``.

    ``progress``: a bar over the runs (with rate and ETA) instead of the line per run; ``run``:
    how the command was made (:meth:`pamjax.provenance.Invocation.provenance`), kept in metrics.json;
    ``model``: the controllers' model (:func:`pamjax.simulate.controller_model`, default nominal)."""
    rig = nominal_rig() if rig is None else rig
    duration = 6.0 if quick else 30.0
    dither_start = 3.0 if quick else 12.0
    config = sim_config(SimConfig(valve_mode="pwm"))
    dither_rig = dataclasses.replace(
        rig,
        sensors=dataclasses.replace(
            rig.sensors, dither_amplitude=math.radians(DITHER_DEG), dither_start=dither_start, dither_duration=DITHER_LEN_S
        ),
    )
    poarc_gains = gain_overrides(c.default_poarc_gains())
    jobs = [
        ("step", "smooth step · POARC", c.POARC(), poarc_gains, rig, paper_step()),
        ("sine_poarc", "sinusoid · POARC", c.POARC(), poarc_gains, rig, paper_sine()),
        ("sine_arc", "sinusoid · ARC (pressure sensors)", c.ARC(), c.default_arc_gains(), rig, paper_sine()),
        ("sine_smc", "sinusoid · SMC", c.SMC(), c.default_smc_gains(), rig, paper_sine()),
        ("dither", "dither · POARC", c.POARC(), poarc_gains, dither_rig, paper_sine()),
    ]
    traces, results = {}, {}
    t_all = time.perf_counter()
    effects = active_effects(rig)
    fast = dataclasses.replace(config, control_period=FAST_PERIOD_S) if config.control_period != FAST_PERIOD_S else None
    extra = len(effects) + 1 + (fast is not None) if effects else 0
    bar = progress_mod.bar(len(jobs) + extra, "reproduce", "runs", enabled=progress)

    def stage(text, run):  # one line per stage: printed as it goes, or above the bar when there is one
        t0 = time.perf_counter()
        if not progress:
            log(text + " ...", end="", flush=True)
        bar.set_description(text.split("] ", 1)[-1])
        value, tail = run()
        line = f" {time.perf_counter() - t0:5.1f} s{tail}"
        if progress:
            bar.write(text + line)
        else:
            log(line)
        bar.update(1)
        return value

    for n, (key, label, ctrl, gains, plant_rig, ref) in enumerate(jobs, start=1):

        def job(ctrl=ctrl, gains=gains, plant_rig=plant_rig, ref=ref):
            tr = _run(ctrl, gains, plant_rig, ref, duration, config, seed, model)
            m = _scored(tr, plant_rig, config)
            return (tr, m), f"  (L2[e] {m['L2_deg'][0]:.4f}°, {m['L2_deg'][1]:.4f}°)"

        traces[key], results[key] = stage(f"[{n}/{len(jobs)}] {label}, {duration:g} s", job)
    results["dither"].update(recovery(traces["dither"], dither_start, DITHER_LEN_S))
    attribution = None
    if effects:
        attribution = {"all": {"step": results["step"], "sine": results["sine_poarc"]}}
        variants = [("nominal", without_effects(rig), config)]
        variants += [(n, without_effects(rig, keep=(n,)), config) for n in effects]
        if fast is not None:
            variants.append(("all_100Hz", rig, fast))
        for n, (name, variant, cfg) in enumerate(variants, start=1):

            def pair(variant=variant, cfg=cfg):
                return {
                    exp: _scored(_run(c.POARC(), poarc_gains, variant, ref, duration, cfg, seed, model), variant, cfg)
                    for exp, ref in (("step", paper_step()), ("sine", paper_sine()))
                }, ""

            attribution[name] = stage(f"[attribution {n}/{len(variants)}] step and sinusoid · POARC, {name}", pair)
        order = ["nominal", *effects, "all"] + (["all_100Hz"] if fast is not None else [])
        attribution = {k: attribution[k] for k in order}
    bar.close()
    metrics = {
        "experiments": {
            "step": {"poarc": results["step"]},
            "sine": {"poarc": results["sine_poarc"], "arc": results["sine_arc"], "smc": results["sine_smc"]},
            "dither": {"poarc": results["dither"]},
        },
        "paper": PAPER,
        "effects": effects,
        "attribution": attribution,
        "lag": {k: _lag(v["sine"]["L2_meas_deg"]) for k, v in attribution.items()}
        | {"paper": _lag(PAPER["sine"]["poarc"]["L2_deg"])}
        if attribution
        else None,
        "settings": {
            "duration_s": duration,
            "quick": quick,
            "seed": seed,
            "valve_mode": config.valve_mode,
            "control_period_s": config.control_period,
            "dither_start_s": dither_start,
            "dither_deg": DITHER_DEG,
            "dither_length_s": DITHER_LEN_S,
            "wall_s": round(time.perf_counter() - t_all, 2),
        },
        **({"run": run} if run is not None else {}),
    }
    with open(out / "metrics.json", "w") as fh:
        json.dump(metrics, fh, indent=2, allow_nan=False)
    _figures(out, traces, (dither_start, dither_start + DITHER_LEN_S))
    table = report(metrics)
    which = f"rig with unmodelled effects ({', '.join(effects)})" if effects else "nominal rig"
    with open(out / "report.md", "w") as fh:
        fh.write("# pamjax reproduce — simulated vs paper (Zhu, Tao, Cao 2007)\n\n")
        fh.write(
            f"{'Quick run' if quick else 'Full run'}: {duration:g} s per experiment, `pwm` valves, seed {seed}, "
            f"{which}; controllers use the nominal model.\n\n"
        )
        fh.write(table + "\n")
        if attribution:
            fh.write(
                "\n## Nominal, realistic and paper, effect by effect (POARC)\n\n"
                "Each column is one run with that effect alone (every other effect off); in brackets the share of "
                "the gap between the nominal simulation and the paper it accounts for (+100 % would close it; "
                "negative: it moves away from the paper). Errors are of the true posture; the paper's come from its "
                "own posture sensors, which cannot see their own offset (`sensor_error`).\n\n"
            )
            fh.write(attribution_table(attribution) + "\n\n![attribution](attribution.png)\n")
            fh.write(
                "\n## Both frames: the true posture and what the sensors report\n\n"
                "The paper's errors are what its own posture sensors read, so a calibration offset is invisible in "
                "them; the measured rows are that frame (each sample against the reference at the time it was taken). "
                "A tracking lag τ leaves an L2 of A ω τ/√2 on a sinusoid of amplitude A: the lag rows turn each axis's "
                "measured L2 into that τ, and the amplitude-slope row the growth of the L2 from the 2° axis to the 5° "
                f"axis. `all 100Hz` is every effect with a {FAST_PERIOD_S * 1e3:g} ms control and PWM period.\n\n"
            )
            fh.write(frames_table(attribution) + "\n")
            attribution_figure(out / "attribution.png", attribution)
    if attribution:
        table += "\n\n" + attribution_table(attribution) + "\n\n" + frames_table(attribution)
    return table
