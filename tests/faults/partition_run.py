"""Run a real-time fleet from inside the hub namespace and cut one veth link mid-run.

``python -m tests.faults.partition_run SCENARIO OUT --link IFACE --down STEP --up STEP
--steps N --hub-ip IP --place agentI=NS:IP ...`` runs ``stlfleet run --realtime`` through
:func:`launcher.run.run_fleet`, sets ``IFACE`` (the hub end of an agent's veth pair) down when the
fleet clock reaches step ``--down`` and up again at ``--up``, and writes ``OUT/cut.json`` with the
steps and wall times (s since the epoch) it did so.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

from stlfleet.launcher.run import Placement, run_fleet
from stlfleet.planner.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--link", required=True)
    ap.add_argument("--down", type=int, required=True)
    ap.add_argument("--up", type=int, required=True)
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--hub-ip", required=True)
    ap.add_argument("--place", action="append", default=[])
    a = ap.parse_args()
    placements = dict(Placement.parse(spec) for spec in a.place)
    cut: dict[str, float] = {}

    def progress(step: int, _n: int) -> None:
        for state, at in (("down", a.down), ("up", a.up)):
            if step >= at and state not in cut:
                subprocess.run(["ip", "link", "set", a.link, state], check=True)
                cut[state], cut[f"{state}_step"] = time.time(), step

    sc = load_scenario(a.scenario)
    run_fleet(
        a.scenario,
        sc,
        a.out,
        realtime=True,
        steps=a.steps,
        progress=progress,
        hub_ip=a.hub_ip,
        placements=placements,
        record=False,
    )
    (a.out / "cut.json").write_text(json.dumps(cut))


if __name__ == "__main__":
    main()
