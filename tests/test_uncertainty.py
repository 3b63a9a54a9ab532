"""Uncertainty sets, samplers and the batched, sharded sweep."""

import json
import os
import re
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pamjax as pj
from pamjax import statistics, worst_case
from pamjax import sweep as sweep_mod
from pamjax import uncertainty as unc
from pamjax.distributions import standard_draws
from pamjax.errors import CheckpointError
from pamjax.params import ParameterError

PID = pj.PID()
STEP = pj.SmoothStep(jnp.zeros(2), jnp.deg2rad(jnp.array([1.5, -2.0])), 0.05, 0.3)


def _set(*params, mismatch=True):
    return unc.parse_set({"mismatch": mismatch, "param": list(params)})


@pytest.mark.parametrize(
    "entry, pattern",
    [
        ({"path": "body.mas", "dist": "uniform", "lo": 1, "hi": 2}, "did you mean body.mass"),
        ({"path": "body.mass", "dist": "uniform", "lo": 9, "hi": 7}, "inverted bounds"),
        ({"path": "body.mass", "dist": "normal", "sigma": -1.0}, "sigma = -1.0 must be positive"),
        ({"path": "body.mass", "dist": "gamma", "k": 1}, "allowed: uniform"),
        ({"path": "body.mass", "dist": "uniform", "lo": 1}, "needs hi"),
        ({"path": "body.mass", "dist": "uniform_rel", "rel": 1.5}, "must lie in (0, 1)"),
        ({"path": "body.mass", "dist": "choice", "values": []}, "non-empty list"),
        ({"path": "body.mass", "dist": "normal", "sigma": 1.0, "lo": 3}, "unknown key(s) lo"),
        ({"path": "body.mass", "dist": "uniform", "lo": "a", "hi": 2}, "lo = 'a' must be a finite number"),
    ],
)
def test_bad_sets_are_clear_errors(entry, pattern):
    with pytest.raises(ParameterError) as e:
        _set(entry)
    assert pattern in str(e.value), str(e.value)


def test_default_set_is_valid_and_explained():
    uset = unc.load_set("default")
    assert len(uset.params) >= 20 and uset.mismatch
    assert all(p.why for p in uset.params)
    covered = {p.path.split(".")[0] for p in uset.params}
    assert {"body", "muscle", "valve", "gas", "geometry", "sensors"} <= covered


def test_samples_follow_their_distributions(key):
    uset = _set(
        {"path": "body.mass", "dist": "uniform", "lo": 6.0, "hi": 10.0},
        {"path": "body.com_z", "dist": "uniform_rel", "rel": 0.5},
        {"path": "muscle.c1", "dist": "normal", "sigma": 300.0},
        {"path": "muscle.friction_viscous", "dist": "lognormal", "sigma": 0.4},
        {"path": "valve.t_on", "dist": "choice", "values": [0.5e-3, 1e-3, 2e-3]},
        {"path": "muscle.k", "dist": "normal_rel", "sigma_rel": 0.01},
    )
    n = 10_000
    rigs, values = unc.sample(uset, key, n)
    m, cz, c1, fv, ton, k = values.T
    se = lambda sd: 4 * sd / np.sqrt(n)  # 4 standard errors
    assert m.min() >= 6.0 and m.max() <= 10.0 and abs(m.mean() - 8.0) < se(4 / np.sqrt(12))
    assert cz.min() >= 0.015 and cz.max() <= 0.045 and abs(cz.mean() - 0.03) < se(0.03 / np.sqrt(12))
    assert abs(c1.mean() + 5729.0) < se(300.0) and abs(c1.std() - 300.0) < 0.03 * 300
    assert abs(np.median(np.log(fv)) - np.log(300.0)) < 0.02 and abs(np.log(fv).std() - 0.4) < 0.02
    assert set(np.unique(ton)) == {0.5e-3, 1e-3, 2e-3} and all(
        abs((ton == v).mean() - 1 / 3) < 0.02 for v in (0.5e-3, 1e-3, 2e-3)
    )
    assert abs(k.mean() - 1.035) < se(0.01035)
    np.testing.assert_array_equal(np.asarray(rigs.body.mass), m)  # the rigs carry the draws
    assert np.asarray(rigs.gas.supply).shape == (n,)
    # adding a parameter does not change the draws of the others
    _, v2 = unc.sample(_set(*[{"path": p.path, "dist": p.dist, **dict(p.args)} for p in uset.params[:2]]), key, n)
    np.testing.assert_array_equal(v2, values[:, :2])


def test_each_draw_is_made_from_its_own_key_and_sampling_compiles_once_per_size(key):
    """Draw i of entry j is made from ``fold_in(fold_in(key, j), i)`` alone: it equals the
    distribution's formula on plain ``jax.random`` calls with that key, and does not depend on how
    many are drawn. The compiled pieces of the sampler are reused by another key and another
    base rig of the same batch size."""
    uset = unc.load_set("default")
    heavy = pj.with_overrides(pj.nominal_rig(), {"body.mass": 9.0})
    unc.sample(uset, key, 8)
    sizes = (standard_draws._cache_size(), unc._broadcast._cache_size())
    k_run = jax.random.fold_in(key, 1)
    rigs, values = unc.sample(uset, k_run, 8, heavy)
    assert (standard_draws._cache_size(), unc._broadcast._cache_size()) == sizes
    specs = pj.params.field_specs(heavy)
    for j, spec in enumerate(uset.params):
        nom, arg, meta = float(pj.params.get_path(heavy, spec.path)), spec.arg, specs[spec.path].metadata
        for i in range(3):
            k = jax.random.fold_in(jax.random.fold_in(k_run, j), i)
            u, z = float(jax.random.uniform(k, ())), float(jax.random.normal(k, ()))
            formula = {
                "uniform": lambda: arg("lo") + (arg("hi") - arg("lo")) * u,
                "uniform_rel": lambda: nom * (1 + arg("rel") * (2 * u - 1)),
                "normal": lambda: arg("mean", nom) + arg("sigma") * z,
                "normal_rel": lambda: nom * (1 + arg("sigma_rel") * z),
                "lognormal": lambda: arg("median", nom) * np.exp(arg("sigma") * z),
                "choice": lambda: arg("values")[int(jax.random.randint(k, (), 0, len(arg("values"))))],
            }[spec.dist]
            expected = min(max(formula(), meta["lo"]), meta["hi"])
            assert values[i, j] == pytest.approx(expected, rel=1e-14, abs=1e-300), (spec.path, i)
        np.testing.assert_array_equal(np.asarray(pj.params.get_path(rigs, spec.path)), values[:, j])
    for n in (1, 3, 65):
        np.testing.assert_array_equal(unc.sample(uset, k_run, n, heavy)[1], unc.sample(uset, k_run, 100, heavy)[1][:n])


def _small_sweep(key, n=6, chunk=4, uset=None, base=None, duration=0.3, checkpoint_dir=None):
    uset = uset or _set(
        {"path": "body.mass", "dist": "uniform_rel", "rel": 0.3}, {"path": "valve.conductance", "dist": "uniform_rel", "rel": 0.2}
    )
    return sweep_mod.sweep(
        PID,
        pj.default_pid_gains(),
        uset,
        STEP,
        n=n,
        key=key,
        duration=duration,
        chunk=chunk,
        base=base,
        progress=False,
        checkpoint_dir=checkpoint_dir,
    )


def test_sweep_deterministic_and_independent_of_chunk_size(key):
    a = _small_sweep(key, chunk=4)
    b = _small_sweep(key, chunk=4)
    c = _small_sweep(key, chunk=6)
    for name in ("L2_deg", "eM_deg", "u_tv_per_s", "cost_deg2"):
        np.testing.assert_array_equal(a.metrics[name], b.metrics[name])
        np.testing.assert_allclose(a.metrics[name], c.metrics[name], rtol=1e-12)
    np.testing.assert_array_equal(a.values, c.values)
    assert np.ptp(a.metrics["cost_deg2"]) > 0


def test_unstable_rigs_are_counted_and_the_rest_unchanged(key):
    base = pj.with_overrides(pj.nominal_rig(), {"body.com_z": 0.3})
    stable = _set(
        {"path": "body.mass", "dist": "choice", "values": [7.0, 9.0]},
        {"path": "valve.conductance", "dist": "uniform_rel", "rel": 0.2},
    )
    mixed = _set(
        {"path": "body.mass", "dist": "choice", "values": [7.0, 600.0]},  # 600 kg at 0.3 m topples
        {"path": "valve.conductance", "dist": "uniform_rel", "rel": 0.2},
    )
    n = 8
    res = _small_sweep(key, n=n, chunk=4, uset=mixed, base=base, duration=1.0)
    heavy = res.values[:, 0] == 600.0
    assert 0 < heavy.sum() < n
    np.testing.assert_array_equal(np.asarray(res.metrics["diverged"], bool), heavy)
    ok = ~heavy
    cols = statistics.metric_columns(res.metrics)
    stats = statistics.statistics(cols, ok)
    assert all(np.isfinite(stats[c]["max"]) for c in ("L2_deg_x", "cost_deg2", "u_tv_per_s"))
    ref = _small_sweep(key, n=n, chunk=4, uset=stable, base=base, duration=1.0)  # same draws, 9 kg for 600 kg
    np.testing.assert_allclose(res.metrics["cost_deg2"][ok], ref.metrics["cost_deg2"][ok], rtol=1e-12)


def test_four_host_devices_give_the_same_numbers(key, tmp_path):
    script = textwrap.dedent(
        """
        import json, sys
        import jax
        jax.config.update("jax_enable_x64", True)
        sys.path.insert(0, "tests")
        import test_uncertainty as t
        assert len(jax.devices()) == 4, jax.devices()
        from pamjax import sweep as sweep_mod
        assert len(sweep_mod.shard_batch(jax.numpy.arange(8.0)).sharding.device_set) == 4
        assert len(sweep_mod.shard_batch(jax.numpy.arange(6.0)).sharding.device_set) == 1  # 6 does not divide by 4
        r = t._small_sweep(jax.random.PRNGKey(1234), n=6, chunk=4)
        print(json.dumps({k: r.metrics[k].tolist() for k in ("cost_deg2", "L2_deg")}))
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    root = os.path.dirname(os.path.dirname(__file__))
    out = subprocess.run([sys.executable, "-c", script], env=env, cwd=root, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    four = json.loads(out.stdout.strip().splitlines()[-1])
    one = _small_sweep(key, n=6, chunk=4)
    np.testing.assert_allclose(four["cost_deg2"], one.metrics["cost_deg2"], rtol=1e-12)
    np.testing.assert_allclose(four["L2_deg"], one.metrics["L2_deg"], rtol=1e-12)


def test_specs_and_rank_correlation():
    assert statistics.parse_spec("L2_deg<=0.3") == ("L2_deg", "<=", 0.3)
    with pytest.raises(ParameterError, match="unknown metric"):
        statistics.parse_spec("L3_deg<=1")
    m = {
        "diverged": np.array([False, False, True]),
        "L2_deg": np.array([[0.1, 0.2], [0.1, 0.4], [0.0, 0.0]]),
        **{k: np.zeros(3) for k in ("cost_deg2", "u_tv_per_s", "u_reversals_per_s", "valve_switches_per_s", "pressure_rmse_kpa")},
        "eM_deg": np.zeros((3, 2)),
        "eF_deg": np.zeros((3, 2)),
    }
    np.testing.assert_array_equal(statistics.meets(m, [statistics.parse_spec("L2_deg<=0.3")]), [True, False, False])
    x = np.arange(10.0)
    assert statistics.rank_correlation(x, x**3)[0] == pytest.approx(1.0)
    assert statistics.rank_correlation(x, -np.exp(x))[0] == pytest.approx(-1.0)
    # ties take average ranks: Pearson's r of the rank vectors, written out by hand
    rho, _ = statistics.rank_correlation(np.array([1.0, 2, 2, 4, 5]), np.array([2.0, 1, 4, 3, 5]))
    assert rho == pytest.approx(np.corrcoef([1, 2.5, 2.5, 4, 5], [2, 1, 4, 3, 5])[0, 1], rel=1e-12)
    rng = np.random.default_rng(0)
    a = rng.standard_normal(400)
    assert statistics.rank_correlation(a, rng.standard_normal(400))[1] > 0.01  # independent: no evidence
    assert statistics.rank_correlation(a, a + 0.5 * rng.standard_normal(400))[1] < 1e-20  # strongly related
    assert all(np.isnan(statistics.rank_correlation(np.ones(5), a[:5])))


@pytest.mark.slow
def test_worst_case_is_at_least_as_bad_as_a_random_sweep(key):
    uset = _set(
        {"path": "body.mass", "dist": "uniform_rel", "rel": 0.3},
        {"path": "valve.conductance", "dist": "uniform_rel", "rel": 0.3},
        {"path": "valve.t_on", "dist": "uniform", "lo": 0.5e-3, "hi": 2e-3},
    )
    cfg = pj.SimConfig(valve_mode="average")
    # a step inside the 1 s horizon (the paper's step starts at 1 s: before it the PID holds the
    # symmetric equilibrium exactly and every cost is rounding noise, ~1e-24 deg²)
    ref = pj.SmoothStep(jnp.zeros(2), jnp.deg2rad(jnp.array([1.5, -2.0])), 0.05, 0.3)
    res = sweep_mod.sweep(
        PID, pj.default_pid_gains(), uset, ref, n=256, key=key, duration=1.0, config=cfg, chunk=128, progress=False
    )
    wc = worst_case.worst_case(PID, pj.default_pid_gains(), uset, ref, 1.0, cfg, key=key, starts=3, steps=10, progress=False)
    # the sweep's noise differs per sample, the search uses one key: compare on the noise-free cost scale
    assert wc["cost"] >= 0.98 * np.max(res.metrics["cost_deg2"]), (wc["cost"], np.max(res.metrics["cost_deg2"]))
    lo, hi = unc.box(uset)
    assert np.all(wc["values"] >= lo) and np.all(wc["values"] <= hi)


def test_interrupted_sweep_resumes_to_the_same_numbers(key, tmp_path):
    full = _small_sweep(key, n=6, chunk=3)
    ckpt = tmp_path / "partial"
    ckpt.mkdir()
    first = _small_sweep(key, n=6, chunk=3, checkpoint_dir=ckpt)
    assert first.computed == 6 and len(list(ckpt.glob("chunk-*.npz"))) == 2
    (ckpt / "chunk-00000003.npz").unlink()  # as if killed during the second chunk
    resumed = _small_sweep(key, n=6, chunk=3, checkpoint_dir=ckpt)
    assert resumed.computed == 3
    for name in ("cost_deg2", "L2_deg", "diverged"):
        np.testing.assert_array_equal(resumed.metrics[name], full.metrics[name])


def test_a_sweep_run_in_pieces_of_the_horizon_gives_the_same_numbers(key):
    """The progress bar's pieces (start, advance × k, measure) change nothing: same metrics as one call."""
    whole = _small_sweep(key, n=5, chunk=4, duration=0.3)
    kw = dict(n=5, key=key, duration=0.3, chunk=4, progress=False)
    uset = _set(
        {"path": "body.mass", "dist": "uniform_rel", "rel": 0.3}, {"path": "valve.conductance", "dist": "uniform_rel", "rel": 0.2}
    )
    pieces = sweep_mod.sweep(PID, pj.default_pid_gains(), uset, STEP, segments=4, **kw)
    for k in ("cost_deg2", "L2_deg", "eM_deg", "u_tv_per_s", "diverged", "diverged_time_s"):
        np.testing.assert_allclose(
            np.asarray(pieces.metrics[k], float), np.asarray(whole.metrics[k], float), rtol=1e-12, err_msg=k
        )


def test_a_sweep_where_every_rollout_diverged_is_a_result_with_its_figures(tmp_path):
    """Every sample diverged: the statistics say there is nothing to summarise (None), and the
    three figures are still written (the histogram figure says why it is empty)."""
    from pamjax import plotting

    cols = {"L2_deg_x": np.full(4, np.nan), "cost_deg2": np.full(4, np.nan)}
    values = np.random.default_rng(0).normal(size=(4, 2))
    rank = {"body.mass": float("nan"), "valve.t_on": float("nan")}
    plotting.plot_sweep(cols, values, list(rank), np.ones(4, bool), tmp_path, rank)
    for name in ("histograms.png", "metric_vs_params.png", "sensitivity_ranking.png"):
        assert (tmp_path / name).stat().st_size > 1000, name
    assert statistics.statistics(cols, np.zeros(4, bool))["cost_deg2"] == dict.fromkeys(("mean", "p50", "p95", "p99", "max"))


def test_saved_chunks_of_another_shape_are_refused_before_any_work(tmp_path):
    """--resume opens every chunk first: one cut short, one that is not a chunk of this sweep, or
    one with other arrays is named, with what is wrong, before anything is recomputed."""
    good = {"cost_deg2": np.zeros(4), "diverged": np.zeros(4, bool)}
    np.savez(tmp_path / "chunk-00000000.npz", **good)
    np.savez(tmp_path / "chunk-00000004.npz", **good)
    assert sweep_mod.check_chunks(tmp_path, n=8, chunk=4) == 2
    cases = {
        "chunk-00000004.npz": ({"cost_deg2": np.zeros(3), "diverged": np.zeros(3, bool)}, "does not hold 4 rows"),
        "chunk-00000002.npz": (good, "not a chunk of this sweep (--n 8, --chunk 4)"),
        "chunk-00000008.npz": (good, "not a chunk of this sweep"),
    }
    for name, (arrays, text) in cases.items():
        np.savez(tmp_path / name, **arrays)
        with pytest.raises(CheckpointError, match=re.escape(text)):
            sweep_mod.check_chunks(tmp_path, n=8, chunk=4)
        (tmp_path / name).unlink()
        np.savez(tmp_path / "chunk-00000004.npz", **good)
    np.savez(tmp_path / "chunk-00000004.npz", cost_deg2=np.zeros(4), L2=np.zeros(4))
    with pytest.raises(CheckpointError, match="other arrays"):
        sweep_mod.check_chunks(tmp_path, n=8, chunk=4)
