"""The planner is the functional core: no network, no drawing, no clock (architecture.md)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

PLANNER = Path(__file__).resolve().parents[2] / "planner"

_CHECK = """
import sys
import stlfleet.planner, stlfleet.planner.agent, stlfleet.planner.commands
import stlfleet.planner.scenario, stlfleet.planner.allocation, stlfleet.planner.evaluation
import stlfleet.planner.guidance, stlfleet.planner.prediction, stlfleet.planner.safety
import stlfleet.planner.validation
bad = sorted(m for m in sys.modules if m.split(".")[0] in ("zenoh", "msgpack", "rerun"))
print(",".join(bad))
"""


def test_importing_the_planner_loads_no_transport_or_viewer():
    out = subprocess.run(
        [sys.executable, "-c", _CHECK],
        capture_output=True,
        text=True,
        cwd=PLANNER.parent,
        timeout=60,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"planner imports loaded: {out.stdout.strip()}"


_CLOCK = re.compile(r"^\s*import time\b|^\s*from time import|datetime|perf_counter|time\.time")


def planner_files() -> list[Path]:
    return sorted(PLANNER.rglob("*.py"))


def test_planner_files_exist():
    names = {p.name for p in planner_files()}
    assert {"agent.py", "nmpc.py", "stl.py", "cbf.py", "scenario.py"} <= names


@pytest.mark.parametrize("path", planner_files(), ids=lambda p: p.name)
def test_planner_never_reads_a_clock(path):
    hits = [
        f"{path.name}:{n}: {line.strip()}"
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1)
        if _CLOCK.search(line)
    ]
    assert hits == []


def test_clock_pattern_catches_the_usual_forms():
    for line in (
        "import time",
        "    import time",
        "from time import perf_counter",
        "from datetime import datetime",
        "t = time.time()",
        "t0 = time.perf_counter()",
    ):
        assert _CLOCK.search(line), line
    for line in ("t_end = self.t0 + dt", "mission time t", "times = np.arange(3)"):
        assert not _CLOCK.search(line), line
