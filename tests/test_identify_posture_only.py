"""fit rig without pressure columns (a file of its own so the slow suite runs it beside the other
round trip, on the other worker)."""

import pytest
from test_identify import check_round_trip


@pytest.mark.slow
def test_round_trip_recovers_the_rig_from_posture_alone():
    check_round_trip(with_pressures=False, ratio=1 / 3)
