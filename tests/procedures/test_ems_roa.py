"""The region-of-attraction search of ems-compare (procedures.ems_compare.roa_boundary) on synthetic capture
sets whose boundary is known: a real boundary to 0.1 mm, never the edge of the configured grid."""

from __future__ import annotations

import math

from hypothesis import example, given, settings
from hypothesis import strategies as st

from procedures.ems_compare import ROA_RESOLUTION_MM, roa_boundary

STOP_LO, STOP_HI = -27.03, 10.97


@settings(max_examples=30, deadline=None)
@example(lo=-2.0, hi=1.0, step=0.1, edge_lo=-1.0, edge_hi=1.0)     # (a walk's float sum just past the boundary)
@example(lo=-25.0, hi=1.0, step=0.1, edge_lo=-25.0, edge_hi=1.0)   # (a long walk in small steps)
@given(lo=st.floats(-30.0, -0.25), hi=st.floats(0.25, 12.0), step=st.floats(0.1, 20.0),
       edge_lo=st.floats(-27.0, -0.2), edge_hi=st.floats(0.2, 10.9))
def test_boundary_within_resolution_of_the_true_one_and_never_the_grid_edge(
        lo: float, hi: float, step: float, edge_lo: float, edge_hi: float) -> None:
    def captured(x: float) -> bool:
        return lo <= x <= hi

    for sign, true, edge, stop in ((-1.0, lo, edge_lo, STOP_LO), (1.0, hi, edge_hi, STOP_HI)):
        bound, at_stop, seen = roa_boundary(captured, sign, sign * 0.2, edge, stop, step)
        if sign * (true - stop) >= 0:          # captured all the way: the stop is the boundary
            assert at_stop and bound == stop
            continue
        assert not at_stop
        assert captured(bound)
        assert 0 <= sign * (true - bound) <= ROA_RESOLUTION_MM + 1e-9, (true, bound)
        assert not captured(bound + sign * (ROA_RESOLUTION_MM + 1e-6))
        # (a walk in ``step`` from the start to the boundary (on past the edge while captured), one step
        # beyond, then a bisection of that step to the resolution)
        walk = math.ceil(abs(bound - sign * 0.2) / step) + 2
        assert len(seen) <= walk + math.ceil(math.log2(max(step, ROA_RESOLUTION_MM) / ROA_RESOLUTION_MM)) + 2


def test_not_captured_at_the_start_is_nan() -> None:
    bound, at_stop, _ = roa_boundary(lambda x: False, 1.0, 0.2, 10.0, STOP_HI, 1.0)
    assert math.isnan(bound) and not at_stop
