"""Task records: one task of an agent's sets as it travels and as ``tasks.json`` stores it.

A :class:`TaskRecord` is the wire body of :class:`~protocol.messages.TaskList` (the codec carries
it as a nested map, validated field by field) and one entry of ``tasks.json``
(:meth:`TaskRecord.to_json` / :meth:`TaskRecord.from_json`, with the keys the file has always
had: ``kind``, ``predicate`` {``type``, ``center``, ``radius``, ``body`` when it tracks one},
``window``, ``hard``, ``origin``, ``label``, ``uid``, ``robustness``, ``satisfied``).

JSON numbers of the run artefacts: NaN is written as null and ±inf as the strings ``"inf"`` /
``"-inf"`` (:func:`json_value`); :func:`json_number` reads them back. Pure: stdlib only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from stlfleet.protocol.events import RecordError

__all__ = [
    "PredicateRecord",
    "RecordError",
    "TaskRecord",
    "json_bool",
    "json_field",
    "json_int",
    "json_key_id",
    "json_number",
    "json_object",
    "json_str",
    "json_value",
]


# -- JSON values of the artefacts -----------------------------------------------------------------


def json_value(v: Any) -> Any:
    """``v`` ready for ``json.dumps``: NaN → null, ±inf → "inf"/"-inf", tuples → lists, dict keys
    as text, numpy scalars as Python numbers (anything with ``item()``)."""
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, dict):
        return {str(k): json_value(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_value(x) for x in v]
    if not isinstance(v, int | float | str | bool) and v is not None and hasattr(v, "item"):
        return json_value(v.item())
    return v


def json_number(v: Any, where: str, field: str) -> float:
    """A number of the artefacts: int/float, or "inf"/"-inf"/"nan" and null (NaN) as
    :func:`json_value` writes non-finite values; :class:`RecordError` naming ``field``."""
    if isinstance(v, bool):
        raise RecordError(where, f"{field}: expected a number, got {v!r}")
    if isinstance(v, int | float):
        return float(v)
    if v is None:
        return math.nan
    if isinstance(v, str) and v in ("inf", "-inf", "nan"):
        return float(v)
    raise RecordError(where, f"{field}: expected a number, got {v!r}")


def json_int(v: Any, where: str, field: str) -> int:
    """An integer (an id, a count); a whole float is taken too."""
    if isinstance(v, int) and not isinstance(v, bool):
        return v
    if isinstance(v, float) and v.is_integer():
        return int(v)
    raise RecordError(where, f"{field}: expected an integer, got {v!r}")


def json_key_id(v: str, where: str, field: str) -> int:
    """An agent id that is an object key (``"2"`` in ``agents``)."""
    try:
        return int(v)
    except ValueError:
        raise RecordError(where, f"{field}: agent id {v!r} is not an integer") from None


def json_str(v: Any, where: str, field: str) -> str:
    if not isinstance(v, str):
        raise RecordError(where, f"{field}: expected a string, got {v!r}")
    return v


def json_bool(v: Any, where: str, field: str) -> bool:
    if not isinstance(v, bool):
        raise RecordError(where, f"{field}: expected true or false, got {v!r}")
    return v


def json_object(v: Any, where: str, field: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise RecordError(where, f"{field}: expected an object, got {type(v).__name__}")
    return v


def json_field(obj: Mapping[str, Any], key: str, where: str, field: str) -> Any:
    """``obj[key]``; :class:`RecordError` "``field``: missing field 'key'" when absent."""
    if key not in json_object(obj, where, field):
        raise RecordError(where, f"{field}: missing field {key!r}")
    return obj[key]


def _pair(v: Any, where: str, field: str, shape: str) -> tuple[float, float]:
    if not (isinstance(v, list | tuple) and len(v) == 2):
        raise RecordError(where, f"{field}: expected {shape}, got {v!r}")
    return (json_number(v[0], where, field), json_number(v[1], where, field))


# -- the records ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PredicateRecord:
    """μ of a task (Table I): ``type`` "reach" (be within ``radius`` of ``center``) or "avoid"
    (keep out of it); ``body`` names a tracked body whose position is the centre (None: static)."""

    type: str
    center: tuple[float, float]
    radius: float
    body: str | None = None

    def __post_init__(self) -> None:
        if self.type not in ("reach", "avoid"):
            raise ValueError(f"predicate type must be 'reach' or 'avoid', not {self.type!r}")

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "type": self.type,
            "center": [self.center[0], self.center[1]],
            "radius": self.radius,
        }
        if self.body is not None:
            out["body"] = self.body
        return out

    @classmethod
    def from_json(cls, obj: Any, where: str, field: str = "predicate") -> PredicateRecord:
        ptype = json_field(obj, "type", where, field)
        if ptype not in ("reach", "avoid"):
            raise RecordError(where, f"{field}.type: expected reach/avoid, got {ptype!r}")
        body = obj.get("body")
        return cls(
            type=ptype,
            center=_pair(
                json_field(obj, "center", where, field), where, f"{field}.center", "[x, y]"
            ),
            radius=json_number(json_field(obj, "radius", where, field), where, f"{field}.radius"),
            body=None if body is None else json_str(body, where, f"{field}.body"),
        )


@dataclass(frozen=True)
class TaskRecord:
    """One task G_[a,b] μ or F_[a,b] μ (eq. 4) of an agent: ``kind`` "F" or "G", the predicate,
    the ``window`` [a, b] in mission time, hard (Φ_H) or soft (Φ_S), ``origin`` ("scenario" or the
    human command's text), ``label``, ``uid`` (the key of its CBF value in telemetry), and, in
    ``tasks.json`` after a run, its robustness ρ and whether it was met (None: not scored)."""

    kind: str
    predicate: PredicateRecord
    window: tuple[float, float]
    hard: bool
    origin: str = ""
    label: str = ""
    uid: str = ""
    robustness: float | None = None
    satisfied: bool | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("F", "G"):
            raise ValueError(f"task kind must be 'F' or 'G', not {self.kind!r}")

    def to_json(self) -> dict[str, Any]:
        """The ``tasks.json`` object (before :func:`json_value` maps non-finite numbers)."""
        return {
            "kind": self.kind,
            "predicate": self.predicate.to_json(),
            "window": [self.window[0], self.window[1]],
            "hard": self.hard,
            "origin": self.origin,
            "label": self.label,
            "uid": self.uid,
            "robustness": self.robustness,
            "satisfied": self.satisfied,
        }

    @classmethod
    def from_json(cls, obj: Any, where: str, field: str = "task") -> TaskRecord:
        """The record of one ``tasks.json`` object; :class:`RecordError` naming ``where`` and the
        field (``field`` is the object's own path, e.g. ``agents.2[0]``). ``origin``, ``label``
        and ``uid`` may be absent or null (older files), ``robustness`` null or non-finite."""
        kind = json_field(obj, "kind", where, field)
        if kind not in ("F", "G"):
            raise RecordError(where, f"{field}.kind: expected 'F' or 'G', got {kind!r}")
        satisfied = obj.get("satisfied")
        if satisfied is not None:
            json_bool(satisfied, where, f"{field}.satisfied")
        rho = obj.get("robustness")
        return cls(
            kind=kind,
            predicate=PredicateRecord.from_json(
                json_field(obj, "predicate", where, field), where, f"{field}.predicate"
            ),
            window=_pair(
                json_field(obj, "window", where, field), where, f"{field}.window", "[a, b]"
            ),
            hard=json_bool(json_field(obj, "hard", where, field), where, f"{field}.hard"),
            origin=_text(obj.get("origin"), where, f"{field}.origin"),
            label=_text(obj.get("label"), where, f"{field}.label"),
            uid=_text(obj.get("uid"), where, f"{field}.uid"),
            robustness=None if rho is None else json_number(rho, where, f"{field}.robustness"),
            satisfied=satisfied,
        )


def _text(v: Any, where: str, field: str) -> str:
    return "" if v is None else json_str(v, where, field)
