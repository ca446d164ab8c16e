"""The layout a recording opens with: the hand frame on the left, the plots that matter on the right."""

from __future__ import annotations

from handplan.viz import entities as E

#: which plot groups each kind of recording shows, top to bottom (the rest go into tabs below)
_PLOTS = {
    "track": (("loads", "actuator loads"), ("errors", "errors (mm)"), ("position", "object position (mm)"),
              ("failure", "failure probability"), ("timing", "compute time (ms)"), ("actuators", "actuators")),
    "plan": (("position", "object position (mm)"), ("loads", "actuator loads"), ("failure", "failure probability"),
             ("actuators", "actions")),
    "collect": (("loads", "actuator loads"), ("position", "object position (mm)"), ("actuators", "actions")),
    "paths": (("loads", "actuator loads"), ("position", "object position (mm)"), ("actuators", "actions")),
    "evaluate": (("errors", "prediction errors (mm)"), ("position", "object position (mm)"),
                 ("loads", "actuator loads")),
}
KINDS = tuple(_PLOTS)
#: the hand frame's default visible region (mm): the palm, both fingers and the objects they hold
HAND_BOUNDS = ((-60.0, 120.0), (0.0, 160.0))


def default_blueprint(kind: str):
    """The rerun blueprint of a recording of `kind` (one of KINDS)."""
    import rerun.blueprint as rrb

    plots = _PLOTS[kind]
    series = [rrb.TimeSeriesView(origin=f"/{origin}", name=name) for origin, name in plots]
    # two plots stay in sight, the others share a tab row
    right = series[:2] + ([rrb.Tabs(*series[2:])] if len(series) > 2 else [])
    hand = rrb.Spatial2DView(
        origin=f"/{E.SPACE}", name="hand frame (mm; rerun draws y downward: palm on top)",
        visual_bounds=rrb.VisualBounds2D(x_range=HAND_BOUNDS[0], y_range=HAND_BOUNDS[1]),
    )
    return rrb.Blueprint(
        rrb.Horizontal(hand, rrb.Vertical(*right), column_shares=[3, 2]),
        rrb.TimePanel(timeline=E.STEP),
        collapse_panels=False,
    )
