"""Motion-capture faults on purpose, for trials and tests: ``stlfleet gateway --fault SPEC``.

A spec ``BODY:KIND:START:END`` (mocap body name, mission seconds) makes the samples of that body
in [START, END) go wrong before the gateway's checks see them, as real feeds do:

=============  ==================================================================================
``dropout``    no sample arrives (a lost body, a lost packet)
``nan``        the position is NaN (how Qualisys reports an untracked body that is still sent)
``jump``       the position is off by ``OFFSET`` metres along x (default 0.5; ``BODY:jump:S:E:OFF``)
``frozen``     the feed repeats the body's last sample before START (position and rotation),
               with new times: a frozen tracker
=============  ==================================================================================

:class:`FaultInjector` is pure (a sample in, a sample or None out); :class:`FaultySource` wraps
any :class:`~mocap_gateway.sources.Source` with it.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from stlfleet.mocap_gateway.sources import MocapSample, Source, SourceItem

__all__ = ["FAULT_KINDS", "FaultInjector", "FaultySource", "InjectedFault", "parse_fault"]

FAULT_KINDS = ("dropout", "nan", "jump", "frozen")
_MM = {"m": 1.0, "mm": 1e3}  # metres → the sample's units


@dataclass(frozen=True)
class InjectedFault:
    """One fault of one mocap body over mission times [start, end) (s)."""

    body: str
    kind: str
    start: float
    end: float
    offset: float = 0.5  # m, for ``jump``

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {', '.join(FAULT_KINDS)}: {self.kind!r}")
        if not (math.isfinite(self.start) and math.isfinite(self.end) and self.start < self.end):
            raise ValueError(f"fault window needs START < END, got [{self.start}, {self.end})")
        if not math.isfinite(self.offset):
            raise ValueError(f"fault offset must be finite, got {self.offset}")

    def active(self, t: float) -> bool:
        return self.start <= t < self.end


def parse_fault(spec: str) -> InjectedFault:
    """``BODY:KIND:START:END[:OFFSET]`` as a fault; ValueError naming the bad part."""
    parts = spec.split(":")
    if len(parts) not in (4, 5) or not parts[0]:
        raise ValueError(f"--fault needs BODY:KIND:START:END[:OFFSET], got {spec!r}")
    try:
        numbers = [float(v) for v in parts[2:]]
    except ValueError:
        raise ValueError(f"--fault {spec!r}: START, END and OFFSET must be numbers") from None
    return InjectedFault(parts[0], parts[1], *numbers)


class FaultInjector:
    """Applies :class:`InjectedFault` s to samples (one gateway loop; not thread-safe)."""

    def __init__(self, faults: Iterable[InjectedFault]) -> None:
        self.faults = tuple(faults)
        self._last_good: dict[str, MocapSample] = {}
        self.injected = 0

    def apply(self, sample: MocapSample) -> MocapSample | None:
        """The sample as the faulty feed delivers it (None: it does not arrive)."""
        fault = next((f for f in self.faults if f.body == sample.body and f.active(sample.t)), None)
        if fault is None:
            self._last_good[sample.body] = sample
            return sample
        self.injected += 1
        if fault.kind == "dropout":
            return None
        if fault.kind == "nan":
            return dataclasses.replace(sample, position=(math.nan, math.nan, math.nan))
        if fault.kind == "jump":
            x, y, z = sample.position
            dx = fault.offset * _MM.get(sample.units, 1.0)
            return dataclasses.replace(sample, position=(x + dx, y, z))
        old = self._last_good.get(sample.body, sample)  # frozen
        return dataclasses.replace(
            sample, position=old.position, quaternion=old.quaternion, rotation=old.rotation
        )


class FaultySource(Source):
    """``inner`` with the faults of ``injector`` applied to its samples."""

    def __init__(self, inner: Source, injector: FaultInjector) -> None:
        self.inner, self.injector = inner, injector
        self.name = f"{inner.name}+faults"

    def samples(self, stop: threading.Event) -> Iterator[SourceItem | None]:
        items = self.inner.samples(stop)
        try:
            for item in items:
                if isinstance(item, MocapSample):
                    item = self.injector.apply(item)
                yield item
        finally:
            items.close()
