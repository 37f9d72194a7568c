"""The run recorder: a read-only Zenoh peer that turns what the fleet publishes into the same
artefacts ``stlfleet simulate`` writes (``sim.artefacts``), so the two modes can be compared."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import (
    Ack,
    Bid,
    Clock,
    Event,
    HumanCommand,
    Plan,
    Pose,
    TaskList,
    Telemetry,
)
from stlfleet.protocol.records import TaskRecord
from stlfleet.protocol.transport import Inbox, ZenohBus
from stlfleet.runlog.tasks import tasks_of
from stlfleet.runlog.write import RunRecorder

log = logging.getLogger("stlfleet.recorder")


class FleetRecorder:
    """Subscribes to poses, telemetry, events, acks, task lists, commands and the clock; with
    ``rrd`` it also logs everything (plans included) to a Rerun recording saved there, from the
    first step on, with the viewer's own logger and blueprint."""

    def __init__(
        self,
        scenario: Scenario,
        bus: ZenohBus,
        keys: Keys,
        recorder: RunRecorder,
        rrd: Path | None = None,
    ) -> None:
        self.scenario, self.bus, self.keys, self.rec = scenario, bus, keys, recorder
        self.inbox = Inbox(maxsize=200_000)
        self.drops = DropCounter()
        self.tasks: dict[int, tuple[TaskRecord, ...]] = {}
        self.clock: Clock | None = None
        self.last_pose_t: dict[str, float] = {}
        for expr in (
            keys.poses(),
            keys.telemetries(),
            keys.events(),
            keys.acks(),
            keys.all_tasks(),
            keys.human_command(),
            keys.clock(),
            *((keys.plans(), keys.bids()) if rrd is not None else ()),
        ):
            bus.subscribe(expr, self.inbox.handler)
        self.rerun: Any = None
        if rrd is not None:
            from stlfleet.viewer import (
                FleetLogger,
                attach_sinks,
                make_recording,
                save_batcher_config,
            )

            rec = make_recording(keys.fleet, batcher_config=save_batcher_config())
            attach_sinks(rec, scenario, spawn=False, serve=False, save=str(rrd), grpc_port=0)
            self.rerun = FleetLogger(scenario, rec)

    def pump(self) -> None:
        for key, payload in self.inbox.drain():
            msg = self.drops.decode(payload, key, log=log)
            if msg is None:
                continue
            if self.rerun is not None:
                self.rerun.log(msg)
            if not isinstance(msg, Plan | Bid):
                self._record(msg)

    def _record(self, msg: Any) -> None:
        if isinstance(msg, Pose):
            if msg.t > self.last_pose_t.get(msg.body, -1.0):  # one sample per body and time
                self.last_pose_t[msg.body] = msg.t
                self.rec.sample(msg.t, msg.body, msg.x, msg.y, msg.theta)
        elif isinstance(msg, Telemetry):
            self.rec.telemetry(msg)
        elif isinstance(msg, Event):
            try:
                detail = json.loads(msg.detail)
            except ValueError:
                detail = {"detail": msg.detail}
            self.rec.event(
                {
                    **(detail if isinstance(detail, dict) else {"detail": detail}),
                    "t": msg.t,
                    "kind": msg.kind,
                    "agent": msg.agent,
                    "wall": time.time(),  # when the recorder got it (±50 ms), for fault timing
                }
            )
        elif isinstance(msg, Ack):
            self.rec.event(
                {"t": self.clock.t if self.clock else 0.0, "kind": "ack", **msg.__dict__}
            )
        elif isinstance(msg, TaskList):
            self.tasks[msg.agent] = msg.tasks
        elif isinstance(msg, HumanCommand):
            self.rec.event(
                {
                    "t": msg.t,
                    "kind": "command_sent",
                    "command_id": msg.command_id,
                    "text": msg.text,
                    "human": list(msg.human) if msg.human else None,
                }
            )
        elif isinstance(msg, Clock):
            self.clock = msg

    def finish(self) -> dict[str, Any]:
        self.pump()
        if self.rerun is not None:
            self.rerun.rec.flush()
            self.rerun.rec.disconnect()
        final = {}
        for agent, records in self.tasks.items():
            final[agent] = list(tasks_of(records))
        return self.rec.finish(self.scenario, final)
