"""stlfleet: distributed multi-robot control under Signal Temporal Logic with a human in the loop.

The method lives in :mod:`stlfleet.planner`; the processes that wrap it (agents, simulator,
mocap gateway, console, viewer, launcher, report) live in the sibling subpackages. The command
line is :mod:`stlfleet.cli` (``stlfleet …`` or ``python -m stlfleet …``).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("stlfleet")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
