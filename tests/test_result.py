"""The optimisers' shared result: the history's named columns and its checkpoint array."""

import math

import numpy as np
import pytest

from pamjax.tuning.result import TAIL_FACTOR, History, Validation, tail_rate_upper


def test_history_columns_round_trip_through_the_checkpoint_array():
    rows = [History.row(0, 0.5, 2.0, [0.1, 0.2, 0.3]), History.row(1, 0.4, math.nan, np.array([0.15, 0.25, 0.35]), 0.45)]
    h = History.from_rows(rows, 3)
    assert len(h) == 2 and list(h.step) == [0, 1] and h.step.dtype.kind == "i"
    np.testing.assert_array_equal(h.cost, [0.5, 0.4])
    np.testing.assert_array_equal(h.log_gains, [[0.1, 0.2, 0.3], [0.15, 0.25, 0.35]])
    assert math.isnan(h.grad_norm[1]) and math.isnan(h.selection[0]) and h.selection[1] == 0.45 and h.scored() == 1
    again = History.from_array(h.to_array(), 3)
    for name in ("step", "cost", "grad_norm", "log_gains", "selection"):
        np.testing.assert_array_equal(getattr(again, name), getattr(h, name))
    assert History.from_rows([], 3).to_array().shape == (0, 7)
    with pytest.raises(ValueError, match="a history of 4 gains has 8 columns"):
        History.from_array(h.to_array(), 4)  # a checkpoint of other gains


def test_a_validation_skips_diverged_rollouts_and_reports_without_the_costs():
    """Held-out statistics by hand: a diverged rollout (NaN cost) is counted, not averaged in."""
    import json

    costs = np.array([1.0, 3.0, np.nan, 2.0])
    metrics = {
        "L2_deg": np.array([[0.1, 0.2], [0.3, 0.4], [np.nan, np.nan], [0.2, 0.3]]),
        "u_tv_per_s": np.array([10.0, 20.0, np.nan, 30.0]),
        "diverged": np.array([False, False, True, False]),
    }
    v = Validation.of(costs, metrics)
    assert v.cost_mean == pytest.approx(2.0) and v.n_diverged == 1
    assert v.cost_p95 == pytest.approx(np.percentile([1.0, 3.0, 2.0], 95))
    assert v.L2_deg_mean == pytest.approx([0.2, 0.3]) and v.u_tv_per_s_mean == pytest.approx(20.0)
    assert v.tracking_mean == pytest.approx(np.mean([0.1**2 + 0.2**2, 0.3**2 + 0.4**2, 0.2**2 + 0.3**2]))
    summary = v.summary()
    # the per-rollout arrays (costs, and the rigs' draws where validate gives them) stay out
    assert set(summary) == {f for f in Validation.__dataclass_fields__} - {"costs", "draws"} and v.draws is None
    json.dumps(summary)  # what report.json holds


def test_the_tail_is_counted_against_the_median_and_its_rate_bounded_by_clopper_pearson():
    """A rollout above TAIL_FACTOR × the median is a tail rig; the body's mean leaves it out; the
    rate's upper bound is the binomial one by hand: with k tails of n, the rate p whose chance of
    k or fewer is 5 %."""
    from scipy import stats

    costs = np.array([1.0, 1.2, 0.9, 1.1, 1.0, 12.0, 1.0, np.nan])  # median 1.0: 12 is a tail, 9.9 would not be
    metrics = {"L2_deg": np.zeros((8, 2)), "u_tv_per_s": np.zeros(8), "diverged": np.isnan(costs)}
    v = Validation.of(costs, metrics)
    assert v.cost_median == 1.0 and v.n_tail == 1 and v.n_diverged == 1
    assert v.cost_mean_body == pytest.approx(np.mean([1.0, 1.2, 0.9, 1.1, 1.0, 1.0]))
    assert v.tail_rate_upper == pytest.approx(tail_rate_upper(1, 7))
    assert Validation.of(np.where(costs == 12.0, TAIL_FACTOR, costs), metrics).n_tail == 0  # at the factor: not a tail
    for k, n in ((0, 256), (1, 256), (6, 2048)):
        p = tail_rate_upper(k, n)
        assert stats.binom.cdf(k, n, p) == pytest.approx(0.05, rel=1e-6)
    assert tail_rate_upper(0, 256) == pytest.approx(1 - 0.05 ** (1 / 256))  # k = 0: closed form
    assert tail_rate_upper(3, 3) == 1.0 and math.isnan(tail_rate_upper(0, 0))
