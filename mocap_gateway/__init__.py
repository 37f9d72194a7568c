"""stlfleet mocap gateway: the only way poses reach agents.

Sources (``sim`` RawPose over Zenoh, ``qualisys`` QTM via qtm-rt, ``replay`` of a recorded
``trajectories.csv``) yield raw samples; :class:`PoseFilter` validates them (finite, tracked,
inside the arena, fresh, in order, no glitch jumps) and converts them to planar ``Pose``;
:class:`Gateway` counts every drop by reason and publishes on ``<fleet>/pose/<body>``.
:func:`gateway_main` is the process entry point the ``stlfleet`` command line wraps.

Submodules that need zenoh or qtm-rt are imported lazily, so the filter stays importable alone.
"""

from stlfleet.mocap_gateway.gateway import (
    REASONS,
    FeedOptions,
    Gateway,
    PoseFilter,
    Rejection,
    gateway_main,
    heading_from_quaternion,
    heading_from_rotation,
    parse_body_map,
    run_gateway,
)
from stlfleet.mocap_gateway.sources import MocapSample, Source, SourceDrop

__all__ = [
    "REASONS",
    "FeedOptions",
    "Gateway",
    "MocapSample",
    "PoseFilter",
    "Rejection",
    "Source",
    "SourceDrop",
    "gateway_main",
    "heading_from_quaternion",
    "heading_from_rotation",
    "parse_body_map",
    "run_gateway",
]
