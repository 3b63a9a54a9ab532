"""Bad input, every subcommand: exit 2, one line naming the input, no traceback, nothing touched.

Each case stands for a class of inputs (issue: "Nothing lost, nothing crashes"). All of them are
refused before anything compiles, so the table stays fast.
"""

import numpy as np
import pytest

from pamjax.cli import main
from pamjax.outdir import MANIFEST, RUN_STATE_RECORD

LATIN1 = "# Gerät\nt_s,u1,u2,u3\n0,0,0,0\n".encode("latin-1")


def _make_inputs(root):
    d = root / "in"
    d.mkdir()
    (d / "latin1.toml").write_bytes(b"[body]\nmass = 8.0 # \xe9\n")
    (d / "latin1.csv").write_bytes(LATIN1)
    (d / "adir").mkdir()
    (d / "bad.toml").write_text("[muscle\n")
    (d / "bool.toml").write_text("[body]\nmass = true\n")
    (d / "frac.toml").write_text("[sim]\nsubsteps = 10.7\n")
    (d / "quoted.toml").write_text('[sim]\nsubsteps = "8"\n')
    (d / "dangling").symlink_to(d / "missing" / "x")
    (d / "huge_force.csv").write_text("contraction,pressure_kpa,force_n\n0.1,300,1e300\n0.2,300,100\n0.15,400,200\n")
    for name, dt in (("ts20ms.csv", 0.02), ("ts05ms.csv", 0.0005)):
        (d / name).write_text(
            "t_s,l1_m,l2_m,l3_m,p1_kpa,p2_kpa,p3_kpa,u1,u2,u3\n"
            + "".join(f"{i * dt:.6f},0.05,0.05,0.05,300,300,300,0,0,0\n" for i in range(50))
        )
    (d / "quoted-gain.toml").write_text('[gains]\nk = "2"\n')
    (d / "wrongtype.toml").write_text("param = [1, 2]\n")
    (d / "one_row.csv").write_text("u1,u2,u3\n0.5,0.5,0.5\n")
    (d / "far_ref.csv").write_text("t_s,theta_x_deg,theta_y_deg\n0,0,0\n1,1e6,0\n")
    (d / "model.toml").write_text("[muscle]\nalpha0 = 7.0\n")
    (d / "gains_only.toml").write_text("[gains]\nk = 3.0\n")
    (d / "big_u.csv").write_text("u1,u2,u3\n" + "2,0,0\n" * 200)
    (d / "dup.csv").write_text("contraction,pressure_kpa,force_n,force_n\n0.1,300,100,100\n")
    (d / "noforce.csv").write_text("contraction,pressure_kpa\n0.1,300\n")
    (d / "corrupt.npz").write_bytes(b"PK\x03\x04 this is not a zip archive")
    np.savez(d / "table.npz", contraction=np.zeros(4), pressure_kpa=np.zeros(4), force_n=np.zeros((4, 3)))
    (d / "file").write_text("x")
    (d / "ts.csv").write_text(
        "t_s,l1_m,l2_m,l3_m,p1_kpa,p2_kpa,p3_kpa,u1,u2,u3\n"
        + "".join(f"{i * 0.005},0.05,0.05,0.05,300,300,300,0,0,0\n" for i in range(50))
    )
    head = "t_s,u1,u2,u3,theta_x_deg,theta_y_deg\n"
    rows = lambda n, dt=0.005: "".join(f"{i * dt:.6f},0.1,0,-0.1,0.01,0.02\n" for i in range(n))
    (d / "rig.csv").write_text(head + rows(400))
    (d / "rig_noposture.csv").write_text("t_s,u1,u2,u3\n0,0,0,0\n0.005,0,0,0\n")
    (d / "rig_nocommands.csv").write_text("t_s,theta_x_deg,theta_y_deg\n0,0,0\n0.005,0,0\n")
    (d / "rig_nan.csv").write_text(head + rows(10) + "0.05,nan,0,0,0,0\n")
    (d / "rig_text.csv").write_text(head + rows(10) + "0.05,open,0,0,0,0\n")
    (d / "rig_nonuniform.csv").write_text(head + rows(10) + "0.0502,0,0,0,0,0\n0.0552,0,0,0,0,0\n")
    (d / "rig_decreasing.csv").write_text(head + rows(10) + "0.01,0,0,0,0,0\n")
    (d / "rig_short.csv").write_text(head + rows(100))
    (d / "rig_partial_p.csv").write_text("t_s,p1_kpa,u1,u2,u3,theta_x_deg,theta_y_deg\n0,300,0,0,0,0,0\n0.005,300,0,0,0,0,0\n")
    # an existing pamjax output folder, and one holding a user's file
    own = root / "own"
    own.mkdir()
    (own / "trace.csv").write_text("t_s\n")
    (own / MANIFEST).write_text('["trace.csv"]\n')
    foreign = root / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("mine")
    # interrupted runs with unreadable state (recorded as pamjax's run state, as pamjax records it)
    sw = root / "sweep_corrupt" / ".partial"
    sw.mkdir(parents=True)
    (sw.parent / RUN_STATE_RECORD).write_text('[".partial"]\n')
    (sw / "signature.json").write_text("{}")
    (sw / "chunk-00000000.npz").write_bytes(b"truncated")
    tc = root / "tune_corrupt"
    tc.mkdir()
    (tc / "checkpoint.npz").write_bytes(b"PK\x03\x04 truncated")
    (tc / RUN_STATE_RECORD).write_text('["checkpoint.npz"]\n')
    tm = root / "tune_missing"  # a checkpoint without one of the optimiser's arrays
    tm.mkdir()
    np.savez(
        tm / "checkpoint.npz",
        step=1,
        x=np.zeros(7),
        key=np.zeros(2),
        history=np.zeros((1, 11)),
        opt_0=np.zeros(1),
        opt_2=np.zeros(1),
    )
    (tm / RUN_STATE_RECORD).write_text('["checkpoint.npz"]\n')
    cp = root / "cmaes_pickle"  # a pickle where the CMA-ES checkpoint belongs: never unpickled
    cp.mkdir()
    import pickle

    (cp / "checkpoint-cmaes.npz").write_bytes(pickle.dumps({"es": object(), "gen": 1}))
    (cp / RUN_STATE_RECORD).write_text('["checkpoint-cmaes.npz"]\n')
    ts = root / "tune_seed"
    ts.mkdir()
    (ts / RUN_STATE_RECORD).write_text('["checkpoint.npz"]\n')
    np.savez(
        ts / "checkpoint.npz",
        step=2,
        x=np.zeros(6),
        key=np.zeros(2, np.uint32),
        history=np.zeros((2, 10)),
        opt_0=np.zeros(1),
        settings=np.asarray('{"seed": 99}'),
    )
    return d


S, W, T, F = (
    ["simulate", "--duration", "0.1"],
    ["sweep", "--n", "2", "--duration", "0.1"],
    ["tune", "--method", "gradient", "--steps", "1", "--duration", "0.1"],
    ["fit", "force"],
)

# (id, argv with {in}/{root} placeholders, text the error line must contain)
CASES = [
    # --config and --set, the classes of every subcommand
    ("config-latin1", S + ["--config", "{in}/latin1.toml"], "latin1.toml: not a UTF-8"),
    ("config-dir", S + ["--config", "{in}/adir"], "adir: is a directory"),
    ("config-missing", S + ["--config", "{in}/nope.toml"], "file not found: {in}/nope.toml"),
    ("config-syntax", S + ["--config", "{in}/bad.toml"], "invalid TOML"),
    ("config-bool", S + ["--config", "{in}/bool.toml"], "body.mass: value True is a boolean"),
    ("config-fraction", S + ["--config", "{in}/frac.toml"], "sim.substeps: value 10.7 is not a valid integer"),
    ("second-config-bad", S + ["--config", "{in}/frac.toml", "--config", "{in}/bool.toml"], "body.mass"),
    ("set-sim-period", S + ["--set", "sim.control_period=0.5"], "control_period = 0.5 s is outside"),
    ("set-sim-integrator", S + ["--set", "sim.integrator=euler"], "integrator = 'euler'"),
    ("set-sim-delay-fraction", S + ["--set", "sim.measurement_delay=1.5"], "sim.measurement_delay"),
    ("set-gain-negative", S + ["--set", "gains.k=-100"], "gains.k = '-100' is outside the allowed range"),
    ("set-gain-vector-negative", S + ["--set", "gains.gamma2=-20,-2e6"], "gains.gamma2 = '-20,-2e6' is outside"),
    ("set-gain-size", S + ["--set", "gains.gamma2=1"], "gains.gamma2: expected 2 value(s)"),
    ("set-gain-bounds-order", S + ["--set", "gains.beta2_min=5000,0"], "gains.beta2_min must lie below gains.beta2_max"),
    ("set-gain-text", S + ["--set", "gains.k=fast"], "gains.k: value 'fast' is not a number"),
    ("set-unknown-gain", S + ["--set", "gains.kk=1"], "unknown gain 'gains.kk'"),
    ("set-not-number", S + ["--set", "muscle.alpha0=abc"], "muscle.alpha0: value 'abc' is not a number"),
    ("set-out-of-range", S + ["--set", "muscle.alpha0=7"], "muscle.alpha0 = 7.0 is outside"),
    ("set-no-equals", S + ["--set", "muscle.alpha0"], "expects path=value"),
    ("set-unknown-path", S + ["--set", "muscle.alpa0=0.4"], "did you mean muscle.alpha0"),
    ("set-nan", S + ["--set", "body.mass=nan"], "body.mass = nan is outside"),
    # simulate's own inputs
    ("duration-below-a-period", S[:1] + ["--duration", "1e-9"], "--duration 1e-09: shorter than one control period"),
    ("reference-too-far", S + ["--reference", "{in}/far_ref.csv"], "beyond the posture limit of 15°"),
    ("model-unknown", S + ["--model", "optimistic"], "--model 'optimistic': not nominal, matched"),
    ("model-gains-only", S + ["--model", "{in}/gains_only.toml"], "holds no rig parameter"),
    ("commands-latin1", S + ["--controller", "open-loop", "--commands", "{in}/latin1.csv"], "latin1.csv: not a UTF-8"),
    ("commands-with-feedback", S + ["--commands", "{in}/one_row.csv"], "only the open-loop controller plays commands"),
    ("commands-one-row", S + ["--controller", "open-loop", "--commands", "{in}/one_row.csv"], "1 row(s), but the run has 20"),
    ("commands-range", S + ["--controller", "open-loop", "--commands", "{in}/big_u.csv"], "must lie in [-1, 1]"),
    ("commands-dir", S + ["--controller", "open-loop", "--commands", "{in}/adir"], "adir: is a directory"),
    ("reference-latin1", S + ["--reference", "{in}/latin1.csv"], "latin1.csv: not a UTF-8"),
    ("reference-dir", S + ["--reference", "{in}/adir"], "--reference"),
    ("reference-missing", S + ["--reference", "{in}/nope.csv"], "file not found: {in}/nope.csv"),
    ("sweep-reference-missing", W + ["--reference", "{in}/nope.csv"], "file not found: {in}/nope.csv"),
    ("seed-too-big", S + ["--seed", str(2**64)], "--seed 18446744073709551616: outside the allowed range"),
    ("seed-negative", S + ["--seed", "-1"], "--seed -1: outside"),
    ("seed-text", S + ["--seed", "abc"], "--seed 'abc'"),
    ("duration-huge", S + ["--duration", "1e7"], "--duration 1e+07: must be at most 3600 s"),
    ("duration-nan", S + ["--duration", "nan"], "--duration nan: must be a positive"),
    ("duration-negative", S + ["--duration", "-1"], "--duration -1.0: must be a positive"),
    ("controller", S + ["--controller", "lqr"], "invalid choice"),
    ("valve-mode", S + ["--valve-mode", "digital"], "invalid choice"),
    ("out-below-file", S + ["--out", "{in}/file/run"], "is a file, not a folder"),
    ("out-force-foreign", S + ["--out", "{root}/foreign", "--force"], "pamjax did not write (thesis.tex)"),
    ("out-not-empty", S + ["--out", "{root}/own"], "directory is not empty"),
    ("out-force-cwd", S + ["--out", ".", "--force"], "it is the working directory"),
    ("out-force-parent", S + ["--out", "..", "--force"], "it contains the working directory"),
    ("unknown-flag", S + ["--colour", "red"], "unrecognized arguments"),
    # reproduce
    ("reproduce-set", ["reproduce", "--set", "muscle.alpha0=7"], "muscle.alpha0 = 7.0 is outside"),
    ("reproduce-config", ["reproduce", "--config", "{in}/latin1.toml"], "not a UTF-8"),
    ("reproduce-out-cwd", ["reproduce", "--out", ".", "--force"], "it is the working directory"),
    # sweep
    ("sweep-uncertainty-type", W + ["--uncertainty", "{in}/wrongtype.toml"], "param #1: expected a [[param]] table"),
    ("sweep-uncertainty-latin1", W + ["--uncertainty", "{in}/latin1.toml"], "not a UTF-8"),
    ("sweep-uncertainty-dir", W + ["--uncertainty", "{in}/adir"], "is a directory"),
    ("sweep-uncertainty-missing", W + ["--uncertainty", "{in}/nope.toml"], "file not found"),
    ("sweep-spec-nan", W + ["--spec", "L2_deg<=nan"], "bound must be a finite number"),
    ("sweep-spec-metric", W + ["--spec", "L2<=1"], "unknown metric 'L2'"),
    ("sweep-spec-form", W + ["--spec", "L2_deg"], "expected METRIC<=VALUE"),
    ("sweep-n", W + ["--n", "0"], "--n 0: must be at least 1"),
    ("sweep-chunk", W + ["--chunk", "0"], "--chunk 0: must be at least 1"),
    ("sweep-duration", W + ["--duration", "1e7"], "must be at most 3600 s"),
    ("sweep-worst-starts", W + ["--worst-starts", "0"], "--worst-starts 0"),
    ("sweep-resume-nothing", W + ["--resume"], "no interrupted sweep"),
    ("sweep-resume-corrupt", W + ["--resume", "--out", "{root}/sweep_corrupt"], "chunk-00000000.npz is unreadable"),
    ("sweep-gain", W + ["--set", "gains.k3=-1"], "gains.k3"),
    # tune
    ("tune-steps", T + ["--steps", "0"], "--steps 0: must be at least 1"),
    ("tune-checkpoint-every", T + ["--checkpoint-every", "0"], "--checkpoint-every 0"),
    ("tune-box-zero", T + ["--box", "0"], "--box 0.0: must be a finite factor above 1"),
    ("tune-box-one", T + ["--box", "1"], "--box 1.0"),
    ("tune-w-tv", T + ["--w-tv", "-1"], "--w-tv -1.0: a weight must be"),
    ("tune-alpha", T + ["--alpha", "0"], "alpha = 0.0 must lie in (0, 1]"),
    ("tune-lr", T + ["--lr", "0"], "--lr 0.0: must be a positive"),
    ("tune-duplicate", T + ["--tune", "k,k"], "--tune 'k,k': a gain is listed twice"),
    ("tune-empty", T + ["--tune", ""], "--tune '': expected comma-separated gain names"),
    ("tune-unknown", T + ["--tune", "kk"], "unknown gain 'kk'"),
    ("tune-window", T + ["--window", "5"], "--window 5.0: must be 0 (the whole rollout) or lie in (0,"),
    ("tune-select-every", T + ["--select-every", "-1"], "--select-every -1"),
    ("tune-resume-nothing", T + ["--resume"], "no checkpoint"),
    ("tune-resume-corrupt", T + ["--resume", "--out", "{root}/tune_corrupt"], "checkpoint.npz is unreadable"),
    ("tune-resume-missing-array", T + ["--resume", "--out", "{root}/tune_missing"], "checkpoint.npz is unreadable (KeyError)"),
    (
        "tune-cmaes-resume-pickle",
        T + ["--method", "cmaes", "--resume", "--out", "{root}/cmaes_pickle"],
        "checkpoint-cmaes.npz is unreadable",
    ),
    ("tune-resume-other-settings", T + ["--resume", "--out", "{root}/tune_seed"], "was made with other settings"),
    ("tune-force-bad-steps", T + ["--steps", "0", "--force", "--out", "{root}/own"], "--steps 0"),
    ("tune-gain", T + ["--set", "gains.k=-100"], "gains.k = '-100'"),
    ("tune-budget", T + ["--budget-s", "0"], "--budget-s 0.0: must be a positive"),
    ("tune-budget-nan", T + ["--budget-s", "nan"], "--budget-s nan"),
    ("tune-popsize", T + ["--method", "cmaes", "--popsize", "1"], "--popsize 1: must be at least 2"),
    ("tune-sigma0", T + ["--method", "cmaes", "--sigma0", "-1"], "--sigma0 -1.0"),
    ("tune-cmaes-grad", T + ["--method", "cmaes", "--check-grad"], "--check-grad: a gradient option"),
    ("tune-cmaes-lr", T + ["--method", "cmaes", "--lr", "0.1"], "--lr: a gradient option"),
    ("tune-cmaes-mode", T + ["--method", "cmaes", "--mode", "forward"], "--mode: a gradient option"),
    ("tune-cmaes-schedule", T + ["--method", "cmaes", "--schedule", "cosine"], "--schedule: a gradient option"),
    ("tune-cmaes-smoothing", T + ["--method", "cmaes", "--smoothing", "0.1"], "--smoothing: a gradient option"),
    ("tune-line-search", T + ["--line-search", "1,-2"], "--line-search 1,-2: expected 'off' or up to 32"),
    ("tune-cmaes-line-search", T + ["--method", "cmaes", "--line-search", "1,2"], "--line-search: a gradient option"),
    ("tune-smoothing-range", T + ["--smoothing", "2"], "--smoothing 2.0: must lie in [0, 1]"),
    ("tune-smoothing-nan", T + ["--smoothing", "nan"], "--smoothing nan: must lie in [0, 1]"),
    ("tune-margin-range", T + ["--margin", "-0.1"], "--margin -0.1: must lie in [0, 1]"),
    ("tune-cmaes-margin", T + ["--method", "cmaes", "--margin", "0.1"], "--margin: a gradient option"),
    ("tune-mode", T + ["--mode", "sideways"], "invalid choice"),
    ("tune-estimator", T + ["--estimator", "second"], "invalid choice"),
    ("tune-cmaes-estimator", T + ["--method", "cmaes", "--estimator", "mixed"], "--estimator: a gradient option"),
    ("tune-mixed-unsmoothed", T + ["--estimator", "mixed", "--smoothing", "0"], "--estimator mixed: its antithetic pairs"),
    ("tune-mixed-margin", T + ["--estimator", "mixed", "--margin", "0.1"], "--estimator mixed: not with --margin"),
    ("tune-mixed-cvar", T + ["--estimator", "mixed", "--aggregate", "cvar"], "--estimator mixed: needs --aggregate mean"),
    ("tune-mixed-one-rig", T + ["--estimator", "mixed", "--batch", "1"], "--batch 1: must be at least 2"),
    ("tune-retreat-range", T + ["--retreat", "0.9"], "--retreat 0.9: must be 0 (off) or a factor in (1, 100]"),
    ("tune-retreat-nan", T + ["--retreat", "nan"], "--retreat nan: must be 0 (off)"),
    ("tune-retreat-unwatched", T + ["--retreat", "1.2", "--select-every", "0"], "--retreat watches the selection costs"),
    ("tune-cmaes-retreat", T + ["--method", "cmaes", "--retreat", "1.2"], "--retreat: a gradient option"),
    ("tune-clip-median-range", T + ["--clip-median", "0.05"], "--clip-median 0.05: must be 0 (off) or a factor in [0.1, 100]"),
    ("tune-clip-median-nan", T + ["--clip-median", "nan"], "--clip-median nan: must be 0 (off)"),
    ("tune-cmaes-clip-median", T + ["--method", "cmaes", "--clip-median", "1"], "--clip-median: a gradient option"),
    (
        "tune-lr-factor-range",
        T + ["--lr-factor", "gamma3=20"],
        "--lr-factor gamma3=20: expected 'off' or comma-separated NAME=F with F in [0.1, 10]",
    ),
    ("tune-lr-factor-form", T + ["--lr-factor", "gamma3"], "--lr-factor gamma3: expected 'off' or comma-separated NAME=F"),
    (
        "tune-lr-factor-untuned",
        T + ["--tune", "k,kc", "--lr-factor", "gamma3=3"],
        "--lr-factor gamma3=3: gamma3 not tuned (--tune: k, kc)",
    ),
    ("tune-lr-factor-twice", T + ["--lr-factor", "k=2,k=3"], "--lr-factor k=2,k=3: k is listed twice"),
    ("tune-cmaes-lr-factor", T + ["--method", "cmaes", "--lr-factor", "k=2"], "--lr-factor: a gradient option"),
    ("tune-outlier-skip-range", T + ["--outlier-skip", "0.5"], "--outlier-skip 0.5: must be 0 (never) or a factor in [1, 1e6]"),
    ("tune-outlier-skip-inf", T + ["--outlier-skip", "inf"], "--outlier-skip inf: must be 0 (never)"),
    ("tune-cmaes-outlier-skip", T + ["--method", "cmaes", "--outlier-skip", "100"], "--outlier-skip: a gradient option"),
    ("tune-select-path", T + ["--select-path", "rough"], "invalid choice"),
    ("tune-select-batch", T + ["--select-batch", "0"], "--select-batch 0"),
    ("tune-cmaes-select-batch", T + ["--method", "cmaes", "--select-batch", "16"], "--select-batch: a gradient option"),
    ("tune-per-muscle-smc", T + ["--controller", "smc", "--per-muscle", "--tune", "k"], "--per-muscle: the smc controller"),
    ("tune-model-bad", T + ["--model", "{in}/model.toml"], "model.toml: muscle.alpha0 = 7.0 is outside"),
    ("tune-method", T + ["--method", "bfgs"], "invalid choice"),
    ("tune-cluster-partial", T + ["--coordinator", "127.0.0.1:9"], "missing from the flags"),
    ("sweep-cluster-port", W + ["--coordinator", "h:x", "--num-processes", "2", "--process-id", "0"], "must be HOST:PORT"),
    ("sweep-cluster-rank", W + ["--coordinator", "h:1", "--num-processes", "2", "--process-id", "5"], "must be in 0 … 1"),
    ("sweep-dist-timeout", W + ["--dist-timeout", "0"], "--dist-timeout 0"),
    # fit
    ("fit-force-latin1", F + ["{in}/latin1.csv"], "latin1.csv: not a UTF-8"),
    ("fit-force-duplicate-column", F + ["{in}/dup.csv"], "duplicated column(s) force_n"),
    ("fit-force-corrupt-npz", F + ["{in}/corrupt.npz"], "corrupt.npz: cannot read NPZ"),
    ("fit-force-2d-npz", F + ["{in}/table.npz"], "array force_n has shape (4, 3); each array of a log is one column"),
    ("fit-force-dir", F + ["{in}/adir"], "adir: is a directory"),
    ("fit-force-missing-log", F + ["{in}/nope.csv"], "nope.csv: file not found"),
    ("fit-force-missing-column", F + ["{in}/noforce.csv"], "missing column force_n"),
    ("fit-force-config", F + ["{in}/dup.csv", "--config", "{in}/bad.toml"], "invalid TOML"),
    ("fit-force-gains", F + ["{in}/dup.csv", "--set", "gains.k=1"], "gains.k: controller gains and simulation settings"),
    ("fit-force-folds", F + ["{in}/noforce.csv", "--folds", "1"], "--folds 1"),
    (
        "fit-volume-sim",
        ["fit", "volume", "{in}/ts.csv", "--set", "sim.control_period=0.5"],
        "sim.control_period: controller gains",
    ),
    ("fit-volume-20ms", ["fit", "volume", "{in}/ts20ms.csv"], "time step 0.02 s is not a control period"),
    ("fit-volume-05ms", ["fit", "volume", "{in}/ts05ms.csv"], "time step 0.0005 s is not a control period"),
    ("fit-force-huge", ["fit", "force", "{in}/huge_force.csv"], "force_n = 1e+300 N is outside the physical range"),
    ("fit-volume-free-empty", ["fit", "volume", "{in}/ts.csv", "--free", ""], "--free '': expected comma-separated"),
    ("fit-volume-free-unknown", ["fit", "volume", "{in}/ts.csv", "--free", "body.mass"], "cannot fit 'body.mass'"),
    ("fit-kind", ["fit", "stiffness", "{in}/ts.csv"], "invalid choice"),
    ("fit-rig-no-posture", ["fit", "rig", "{in}/rig_noposture.csv"], "missing column(s) theta_x_deg, theta_y_deg"),
    ("fit-rig-no-commands", ["fit", "rig", "{in}/rig_nocommands.csv"], "missing column(s) u1, u2, u3"),
    ("fit-rig-nan", ["fit", "rig", "{in}/rig_nan.csv"], "line 12: column u1: NaN or infinite value"),
    ("fit-rig-text", ["fit", "rig", "{in}/rig_text.csv"], "line 12: column u1: non-numeric value 'open'"),
    ("fit-rig-nonuniform", ["fit", "rig", "{in}/rig_nonuniform.csv"], "non-uniform time step"),
    ("fit-rig-decreasing", ["fit", "rig", "{in}/rig_decreasing.csv"], "non-increasing time t_s"),
    ("fit-rig-shorter-than-window", ["fit", "rig", "{in}/rig_short.csv"], "--window 1: longer than the log"),
    ("fit-rig-partial-pressures", ["fit", "rig", "{in}/rig_partial_p.csv"], "pressure columns for some muscles only"),
    ("fit-rig-free-unknown", ["fit", "rig", "{in}/rig.csv", "--free", "muscle.alpa0"], "did you mean muscle.alpha0"),
    ("fit-rig-free-group", ["fit", "rig", "{in}/rig.csv", "--free", "muscle"], "unknown parameter 'muscle'"),
    ("fit-rig-free-empty", ["fit", "rig", "{in}/rig.csv", "--free", ""], "--free ''"),
    ("fit-rig-window-short", ["fit", "rig", "{in}/rig.csv", "--window", "0.01"], "shorter than 5 control periods"),
    ("fit-rig-window-long", ["fit", "rig", "{in}/rig.csv", "--window", "3"], "--window 3: longer than the log"),
    ("fit-rig-window-nan", ["fit", "rig", "{in}/rig.csv", "--window", "nan"], "--window nan"),
    ("fit-rig-validate-missing", ["fit", "rig", "{in}/rig.csv", "--validate", "{in}/nope.csv"], "nope.csv: file not found"),
    ("fit-rig-gains", ["fit", "rig", "{in}/rig.csv", "--set", "gains.k=1"], "do not enter a fit"),
    ("fit-force-window", F + ["{in}/dup.csv", "--window", "2"], "fit force: --window is an option of fit rig"),
    ("fit-force-free", F + ["{in}/dup.csv", "--free", "body.mass"], "--free is an option of fit volume and fit rig"),
    ("fit-rig-segment", ["fit", "rig", "{in}/rig.csv", "--segment", "3"], "fit rig: --segment is an option of fit volume"),
    ("fit-volume-per-muscle", ["fit", "volume", "{in}/ts.csv", "--per-muscle"], "--per-muscle is an option of fit rig"),
    ("fit-rig-force-model", ["fit", "rig", "{in}/rig.csv", "--force-model", "spline"], "invalid choice"),
    # params and bench
    ("params-set", ["params", "--set", "muscle.alpha0=7"], "muscle.alpha0 = 7.0 is outside"),
    (
        "tune-memory",
        ["tune", "--method", "gradient", "--steps", "1", "--batch", "5000000", "--duration", "3600"],
        "the traces would need",
    ),
    (
        "tune-tape-memory",
        ["tune", "--steps", "1", "--batch", "10000", "--validate", "2", "--duration", "5", "--mode", "reverse"],
        "the gradient's tape would need",
    ),
    (  # forward mode keeps a tangent per tuned number instead
        "tune-tangent-memory",
        ["tune", "--steps", "1", "--batch", "20000", "--validate", "2", "--duration", "2", "--mode", "forward"],
        "the gradient's forward-mode traces would need",
    ),
    ("sweep-memory", ["sweep", "--n", "1000000000", "--duration", "0.1"], "the samples' parameters and metrics would need"),
    ("out-dangling-symlink", S + ["--out", "{in}/dangling"], "a symbolic link to {in}/missing/x, which does not exist"),
    ("out-virtual-fs", S + ["--out", "/proc/pamjax-out"], "cannot create its lock file"),
    ("params-negative-gain", ["params", "--set", "gains.k=-3"], "gains.k = '-3' is outside the allowed range"),
    ("params-substeps-zero", ["params", "--set", "sim.substeps=0"], "sim.substeps = 0 is outside the allowed range"),
    ("params-quoted-number", ["params", "--config", "{in}/quoted.toml"], "sim.substeps = '8' is a string"),
    ("params-quoted-gain", ["params", "--config", "{in}/quoted-gain.toml"], "gains.k = '2' is a string"),
    ("params-config-dir", ["params", "--config", "{in}/adir"], "is a directory"),
    ("bench-no-out", ["bench"], "--out DIR is required"),
    ("bench-out-file", ["bench", "--out", "{in}/file"], "exists and is not a directory"),
    ("no-command", ["frobnicate"], "invalid choice"),
]


def _snapshot(root):
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else "dir") for p in sorted(root.rglob("*"))}


@pytest.mark.parametrize("argv, pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input(tmp_path, monkeypatch, capsys, argv, pattern):
    d = _make_inputs(tmp_path)
    work = tmp_path / "work"  # the working directory holds a user's file too
    work.mkdir()
    (work / "notes.txt").write_text("mine")
    monkeypatch.chdir(work)
    sub = {"{in}": str(d), "{root}": str(tmp_path)}
    fill = lambda s: s.replace("{in}", sub["{in}"]).replace("{root}", sub["{root}"])
    argv = [fill(a) for a in argv]
    if "--out" not in argv and argv[0] not in ("bench", "params", "frobnicate"):
        argv += ["--out", str(tmp_path / "out")]
    before = _snapshot(tmp_path)
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("pamjax: error:"), err
    assert "Traceback" not in err[0]
    assert fill(pattern) in err[0], err[0]
    assert _snapshot(tmp_path) == before  # nothing written, moved or deleted anywhere around --out


def test_the_table_covers_every_subcommand_with_at_least_60_inputs():
    assert len(CASES) >= 60
    assert {c[1][0] for c in CASES} >= {"simulate", "reproduce", "sweep", "tune", "fit", "params", "bench"}


def test_a_byte_order_mark_is_not_data(tmp_path):
    """What spreadsheet programs write for "CSV UTF-8": every reader takes it, and a bad line is still
    reported at its own number."""
    from pamjax.logs import LogError, read_force_log
    from pamjax.reference import load_samples

    bom = "\ufeff"
    force = tmp_path / "force.csv"
    force.write_text(bom + "contraction,pressure_kpa,force_n\n0.1,300,100\n0.2,300,50\n", encoding="utf-8")
    eps, p, f = read_force_log(str(force))[:3]
    assert list(eps) == [0.1, 0.2] and list(p) == [3e5, 3e5] and list(f) == [100.0, 50.0]
    ref = tmp_path / "ref.csv"
    ref.write_text(bom + "t_s,theta_x_deg,theta_y_deg\r\n0,0,0\r\n1,1,-1\r\n", encoding="utf-8")
    assert float(load_samples(str(ref)).t[-1]) == 1.0
    bad = tmp_path / "bad.csv"
    bad.write_text(bom + "contraction,pressure_kpa,force_n\n0.1,300,100\n0.2,x,50\n", encoding="utf-8")
    with pytest.raises(LogError, match="line 3: column pressure_kpa: non-numeric value 'x'"):
        read_force_log(str(bad))
    toml = tmp_path / "cfg.toml"
    toml.write_text(bom + "[body]\nmass = 9.0\n", encoding="utf-8")
    assert main(["params", "--config", str(toml)]) == 0
