"""The default Rerun blueprint of the stlfleet viewer, and the colours it shares with the logger.

The first view a viewer shows (``stlfleet view``, a replayed run) is laid out as::

    +------------------------------+----------------+----------------+
    |                              | soft: original | soft: human    |
    |  fleet: world/**             | (Fig. 4a)      | (Fig. 4b)      |
    |  (framed on the arena)       +----------------+----------------+
    |                              | hard: human    | hard: obstacle |
    |                              | (Fig. 4c)      | (Fig. 4d)      |
    +------------------------------+----------------+----------------+
    |  commands & events (log/**)  | hard: agents   | solver | slacks|
    |                              | (Fig. 4e)      | δ | M  (tabs)  |
    +------------------------------+----------------+----------------+

Query expressions only allow a ``/**`` suffix, so the time-series views list every scenario
agent explicitly (``/cbf/<id>/soft_original/**`` …).
"""

from __future__ import annotations

import rerun.blueprint as rrb

from stlfleet.planner.scenario import Scenario

__all__ = [
    "AGENT_COLOURS",
    "CBF_GROUPS",
    "HARD_GROUPS",
    "HUMAN_COLOUR",
    "SOFT_GROUPS",
    "agent_colour",
    "fleet_blueprint",
]

Rgba = tuple[int, int, int, int]

SOFT_GROUPS: tuple[str, ...] = ("soft_original", "soft_human")
"""CBF groups of soft tasks: from the scenario file, from human commands."""

HARD_GROUPS: tuple[str, ...] = ("hard_obstacle", "hard_human", "hard_agent")
"""CBF groups of hard tasks: static obstacles, the tracked human, other agents."""

CBF_GROUPS: tuple[str, ...] = SOFT_GROUPS + HARD_GROUPS

AGENT_COLOURS: tuple[Rgba, ...] = (
    (231, 76, 60, 255),  # agent 1: red
    (46, 204, 113, 255),  # agent 2: green
    (52, 152, 219, 255),  # agent 3: blue
    (155, 89, 182, 255),  # agent 4: purple
    (241, 196, 15, 255),  # agent 5: yellow
    (26, 188, 156, 255),  # agent 6: teal
    (236, 112, 160, 255),  # agent 7: pink
    (149, 165, 166, 255),  # agent 8: grey
)
HUMAN_COLOUR: Rgba = (255, 140, 0, 255)
POLE_COLOUR: Rgba = (170, 170, 170, 255)
CLEARANCE_COLOUR: Rgba = (200, 80, 80, 140)
SHELF_COLOUR: Rgba = (205, 150, 90, 255)
SHELF_LABEL_COLOUR: Rgba = (240, 215, 180, 255)
LABEL_COLOUR: Rgba = (245, 245, 245, 255)
GOAL_COLOUR: Rgba = (205, 150, 90, 150)
ARENA_COLOUR: Rgba = (220, 220, 220, 255)
MARGIN_COLOUR: Rgba = (120, 120, 120, 120)


def agent_colour(agent_id: int, alpha: int = 255) -> Rgba:
    """The colour of agent ``agent_id`` everywhere in the viewer (map, plots), with ``alpha``."""
    r, g, b, _ = AGENT_COLOURS[(agent_id - 1) % len(AGENT_COLOURS)]
    return (r, g, b, alpha)


def _cbf_contents(scenario: Scenario, groups: tuple[str, ...]) -> list[str]:
    return [f"+ /cbf/{a.id}/{g}/**" for a in scenario.agents for g in groups]


def _stats_contents(scenario: Scenario, names: tuple[str, ...]) -> list[str]:
    return [f"+ /stats/{a.id}/{n}" for a in scenario.agents for n in names]


def _whole_mission() -> rrb.TimeAxis:
    """An x axis showing the whole recorded mission (not a window that follows the cursor)."""
    inf = rrb.TimeRangeBoundary.infinite()
    return rrb.TimeAxis(view_range=rrb.TimeRange(start=inf, end=inf))


def _stats_view(scenario: Scenario, name: str, fields: tuple[str, ...]) -> rrb.TimeSeriesView:
    """One time-series view of per-agent ``stats/<id>/<field>`` series over the whole mission."""
    return rrb.TimeSeriesView(
        name=name,
        origin="/",
        contents=_stats_contents(scenario, fields),
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop),
        axis_x=_whole_mission(),
    )


def fleet_blueprint(scenario: Scenario, *, margin: float = 0.25) -> rrb.Blueprint:
    """The default blueprint for a recording of ``scenario``'s fleet.

    A 2D view of ``world/**`` framed on the arena (plus ``margin`` metres), the commands/events
    text log under it, and on the right the Fig. 4 time series: soft CBFs, hard CBFs, and tabs
    with solver time, NMPC slacks and the priority δ / M-value. The time panel opens on the
    ``mission`` timeline.
    """
    w, h = scenario.arena.width, scenario.arena.height
    world = rrb.Spatial2DView(
        name="fleet",
        origin="/",
        contents="+ /world/**",
        visual_bounds=rrb.VisualBounds2D(
            x_range=[-margin, w + margin], y_range=[-margin, h + margin]
        ),  # the world is mirrored into [0, w] × [0, h] of the view (see FleetLogger.log_scene)
        background=(20, 22, 26, 255),
    )
    titles = {
        "soft_original": "soft CBFs · original tasks (Fig. 4a)",
        "soft_human": "soft CBFs · human commands (Fig. 4b)",
        "hard_human": "hard CBFs · avoid the human (Fig. 4c)",
        "hard_obstacle": "hard CBFs · obstacles (Fig. 4d)",
        "hard_agent": "hard CBFs · agents, ‖p_i − p_j‖ − d_safe (Fig. 4e)",
    }
    cbf_views = [
        rrb.TimeSeriesView(
            name=titles[g],
            origin="/",
            contents=_cbf_contents(scenario, (g,)),
            plot_legend=rrb.PlotLegend(visible=False),
            axis_x=_whole_mission(),
        )
        for g in ("soft_original", "soft_human", "hard_human", "hard_obstacle", "hard_agent")
    ]
    solver, slacks, priority, mvalue = (
        _stats_view(scenario, name, fields)
        for name, fields in (
            ("NMPC solve time (ms)", ("solve_ms",)),
            ("slacks ε_H · ε_S · hard violations", ("eps_h", "eps_s", "hard_violation")),
            ("priority δ", ("priority",)),
            ("M-value (eq. 22)", ("m",)),
        )
    )
    log = rrb.TextLogView(name="commands & events", origin="/log", contents="+ /log/**")
    layout = rrb.Horizontal(
        rrb.Vertical(world, log, row_shares=[3, 1]),
        rrb.Grid(
            *cbf_views,
            rrb.Tabs(solver, slacks, priority, mvalue, active_tab=0),
            grid_columns=3,
        ),
        column_shares=[2, 3],
    )
    return rrb.Blueprint(
        layout,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="mission"),
        auto_layout=False,
        auto_views=False,
    )
