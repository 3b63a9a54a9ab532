"""The optimisers' shared result: the history's named columns and its checkpoint array."""

import math

import numpy as np
import pytest

from pamjax.tuning.result import History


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
