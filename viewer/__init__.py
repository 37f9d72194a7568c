"""stlfleet's Rerun viewer: a read-only Zenoh peer that streams the fleet (robots, the human,
plans, safe tunnels, the CBFs of Fig. 4, solver statistics, commands and allocations) to Rerun,
and a replay of a finished run's artefacts into an ``.rrd`` file."""

from stlfleet.viewer.blueprint import fleet_blueprint
from stlfleet.viewer.from_artefacts import rrd_from_artefacts
from stlfleet.viewer.live import (
    SCALAR_BATCH,
    FleetLogger,
    attach_sinks,
    classify_task,
    classify_uid,
    make_recording,
    save_batcher_config,
    view_main,
    view_rate,
)

__all__ = [
    "SCALAR_BATCH",
    "FleetLogger",
    "attach_sinks",
    "classify_task",
    "classify_uid",
    "fleet_blueprint",
    "make_recording",
    "rrd_from_artefacts",
    "save_batcher_config",
    "view_main",
    "view_rate",
]
