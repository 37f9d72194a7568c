"""The run recorder: a read-only Zenoh peer that turns what the fleet publishes into the same
artefacts ``stlfleet simulate`` writes (``runlog.write``), so the two modes can be compared.
The streams are written line by line and the summary every :data:`CHECKPOINT_EVERY` mission
seconds, so a run killed halfway leaves artefacts that are a valid prefix."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, ClassVar

from stlfleet.planner.scenario import Scenario
from stlfleet.protocol.codec import DropCounter
from stlfleet.protocol.events import AGENT_EVENTS, AckSeen, CommandSent, RunEvent, StopSent
from stlfleet.protocol.keys import Keys
from stlfleet.protocol.messages import (
    Ack,
    Clock,
    FleetStop,
    HumanCommand,
    Pose,
    TaskList,
    Telemetry,
)
from stlfleet.protocol.records import TaskRecord
from stlfleet.protocol.routing import accept
from stlfleet.protocol.transport import Inbox, ZenohBus
from stlfleet.runlog.tasks import tasks_of
from stlfleet.runlog.write import RunRecorder

log = logging.getLogger("stlfleet.recorder")

_AGENT_EVENTS = frozenset(AGENT_EVENTS)

CHECKPOINT_EVERY = 5.0
"""Mission seconds between the summaries of the run so far (``RunRecorder.checkpoint``): a
launcher killed outright still leaves a ``summary.json`` and ``tasks.json`` of a prefix."""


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
        self.inbox: Inbox[tuple[str, bytes, float]] = Inbox(maxsize=200_000)
        self.drops = DropCounter()
        self.tasks: dict[int, tuple[TaskRecord, ...]] = {}
        self.clock: Clock | None = None
        """The last clock recorded, in order with the rest of the fleet's messages."""
        self._live: tuple[str, bytes] | None = None
        self._live_decoded: tuple[str, bytes] | None = None
        self._live_clock: Clock | None = None
        self.lag = 0.0
        """The most mission time (s) the recording fell behind the fleet clock."""
        self.last_pose_t: dict[str, float] = {}
        self.next_checkpoint = CHECKPOINT_EVERY
        for expr in (
            keys.poses(),
            keys.telemetries(),
            keys.events(),
            keys.acks(),
            keys.all_tasks(),
            keys.human_command(),
            keys.stop(),
            *((keys.plans(), keys.bids()) if rrd is not None else ()),
        ):
            bus.subscribe(expr, self._queue)
        bus.subscribe(keys.clock(), self._clock_arrived)
        self.rerun: Any = None
        if rrd is not None:
            from stlfleet.viewer import (
                SCALAR_BATCH,
                FleetLogger,
                attach_sinks,
                make_recording,
                save_batcher_config,
                view_rate,
            )

            rec = make_recording(keys.fleet, batcher_config=save_batcher_config())
            attach_sinks(rec, scenario, spawn=False, serve=False, save=str(rrd), grpc_port=0)
            rate = view_rate(len(scenario.agents), scenario.dt)
            self.rerun = FleetLogger(scenario, rec, max_rate=rate, scalar_batch=SCALAR_BATCH)

    def _queue(self, key: str, payload: bytes) -> None:
        """Zenoh thread: queue a sample with its arrival time (events are stamped with it)."""
        self.inbox.put((key, payload, time.time()))

    def _clock_arrived(self, key: str, payload: bytes) -> None:
        """Zenoh thread: keep the newest clock for :meth:`live_clock`, and queue it in order."""
        self._live = (key, payload)
        self._queue(key, payload)

    def live_clock(self) -> Clock | None:
        """The newest fleet clock received, even while the recording is behind: what the
        supervisor starts processes and shows progress by."""
        raw = self._live
        if raw is not None and raw is not self._live_decoded:
            self._live_decoded = raw
            # a bad clock is counted and logged once, by pump()
            msg = accept(self.keys, *raw, DropCounter(), expected=Clock)
            if msg is not None:
                self._live_clock = msg
        return self._live_clock

    def pump(self) -> None:
        for key, payload, wall in self.inbox.drain():
            msg = accept(self.keys, key, payload, self.drops, log=log)
            if msg is None:
                continue
            if self.rerun is not None:
                self.rerun.log(msg)
            if type(msg) in _AGENT_EVENTS:
                self._on_event(msg, wall)
                continue
            handler = self._RECORD.get(type(msg))
            if handler is not None:
                handler(self, msg)
        c, live = self.clock, self.live_clock()
        if c is not None and live is not None and c.step >= 0 and live.step >= 0:
            self.lag = max(self.lag, live.t - c.t)
        if c is not None and c.step >= 0 and c.t >= self.next_checkpoint:
            self.next_checkpoint = c.t + CHECKPOINT_EVERY
            self.rec.checkpoint(self.scenario, self._final_tasks())

    def _on_pose(self, msg: Pose) -> None:
        if msg.t > self.last_pose_t.get(msg.body, -1.0):  # one sample per body and time
            self.last_pose_t[msg.body] = msg.t
            self.rec.sample(msg.t, msg.body, msg.x, msg.y, msg.theta)

    def _on_telemetry(self, msg: Telemetry) -> None:
        self.rec.telemetry(msg)

    def _on_event(self, msg: RunEvent, wall: float) -> None:
        # stamped with when the launcher received it, for fault timing
        self.rec.event(replace(msg, wall=wall))

    def _on_ack(self, msg: Ack) -> None:
        self.rec.event(AckSeen.of(msg, self.clock.t if self.clock else 0.0))

    def _on_tasks(self, msg: TaskList) -> None:
        self.tasks[msg.agent] = msg.tasks

    def _on_command(self, msg: HumanCommand) -> None:
        self.rec.event(CommandSent.of(msg))

    def _on_stop(self, msg: FleetStop) -> None:
        self.rec.event(replace(StopSent.of(msg), wall=time.time()))

    def _on_clock(self, msg: Clock) -> None:
        self.clock = msg

    _RECORD: ClassVar[dict[type, Callable[[FleetRecorder, Any], None]]] = {
        Pose: _on_pose,
        Telemetry: _on_telemetry,
        Ack: _on_ack,
        TaskList: _on_tasks,
        HumanCommand: _on_command,
        FleetStop: _on_stop,
        Clock: _on_clock,
    }
    """What each recorded message type does (plans and bids only go to the Rerun recording)."""

    def finish(self) -> dict[str, Any]:
        self.pump()
        if self.lag > 1.0:
            log.info("the recording fell behind the fleet by up to %.1f s (mission)", self.lag)
        if self.rerun is not None:
            self.rerun.flush()
            self.rerun.rec.flush()
            self.rerun.rec.disconnect()
        return self.rec.finish(self.scenario, self._final_tasks())

    def _final_tasks(self) -> dict[int, list[Any]]:
        return {agent: list(tasks_of(records)) for agent, records in self.tasks.items()}
