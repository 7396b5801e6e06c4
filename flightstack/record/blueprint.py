"""The default Rerun viewer layout: the 3-D world next to the time series and the event log."""

from __future__ import annotations

import rerun.blueprint as rrb


def default_blueprint() -> rrb.Blueprint:
    """3-D view of ``world`` (left); solve-time, ADMM and safety metrics plus the event log (right)."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="world (ENU)"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="metrics/solve_time_s", name="solve time (s)"),
                rrb.TimeSeriesView(origin="metrics/admm", name="ADMM"),
                rrb.TimeSeriesView(origin="metrics/safety", name="safety"),
                rrb.TextLogView(origin="events", name="events"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )
