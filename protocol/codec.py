"""The msgpack codec of stlfleet messages: bytes ⇄ validated frozen dataclasses.

Wire format: a msgpack map ``{"v": SCHEMA_VERSION, "type": <class name>, "body": {field: value}}``.
Tuples travel as arrays, dicts as maps, a nested frozen dataclass (``protocol.records``) as the map
of its fields. Decoding checks every field against the dataclass
annotations (``protocol.messages``) and raises a :class:`DecodeError` subclass naming the field;
no other exception ever leaves :func:`decode`, whatever the bytes. Pure: stdlib and msgpack only.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import threading
import types
import typing
from collections.abc import Callable, Collection, Mapping
from typing import Any, TypeVar, overload

import msgpack

from stlfleet.protocol.messages import MESSAGE_TYPES, SCHEMA_VERSION

__all__ = [
    "MAX_MESSAGE_BYTES",
    "DecodeError",
    "DropCounter",
    "EncodeError",
    "Malformed",
    "MissingField",
    "NonFinite",
    "Oversize",
    "UnknownField",
    "UnknownType",
    "UnknownVersion",
    "WrongType",
    "decode",
    "encode",
]

MAX_MESSAGE_BYTES = 256 * 1024
"""Largest payload (bytes) :func:`decode` unpacks and :func:`encode` produces."""

# msgpack container limits; far above any stlfleet message (a plan has N_p + 1 ≈ 31 points).
_MAX_ARRAY_LEN = 65_536
_MAX_MAP_LEN = 4_096
_MAX_REPR = 60

_M = TypeVar("_M")


# --------------------------------------------------------------------------------------------
# errors


class EncodeError(ValueError):
    """A message that cannot be put on the wire (not a message type, invalid field, too big)."""


class DecodeError(ValueError):
    """A payload that is not a valid stlfleet message. ``kind`` names the reason for counting;
    ``type_name`` and ``field`` locate the problem when known."""

    kind = "decode"

    def __init__(
        self, message: str, *, type_name: str | None = None, field: str | None = None
    ) -> None:
        super().__init__(message)
        self.type_name = type_name
        self.field = field


class Malformed(DecodeError):  # noqa: N818 (names of the stlfleet protocol)
    """Not msgpack, trailing bytes, or not an envelope ``{v, type, body}``."""

    kind = "malformed"


class Oversize(DecodeError):  # noqa: N818 (names of the stlfleet protocol)
    """Payload longer than :data:`MAX_MESSAGE_BYTES`."""

    kind = "oversize"


class UnknownVersion(DecodeError):  # noqa: N818 (names of the stlfleet protocol)
    """Envelope ``v`` is not this build's ``SCHEMA_VERSION``."""

    kind = "unknown_version"


class UnknownType(DecodeError):  # noqa: N818 (names of the stlfleet protocol)
    """Envelope ``type`` is not a known message type, or not one the caller expects."""

    kind = "unknown_type"


class MissingField(DecodeError):  # noqa: N818 (names of the stlfleet protocol)
    """A field without a default is absent from the body."""

    kind = "missing_field"


class UnknownField(DecodeError):  # noqa: N818 (names of the stlfleet protocol)
    """The body has a field the message type does not declare."""

    kind = "unknown_field"


class WrongType(DecodeError):  # noqa: N818 (names of the stlfleet protocol)
    """A field value does not match its annotation (including a wrong fixed tuple length)."""

    kind = "wrong_type"


class NonFinite(DecodeError):  # noqa: N818 (names of the stlfleet protocol)
    """NaN or ±inf in a float, at any depth."""

    kind = "non_finite"


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= _MAX_REPR else text[: _MAX_REPR - 3] + "..."


def _tname(value: Any) -> str:
    return type(value).__name__


class _FieldError(Exception):
    """Internal: a value failed a check; containers add their index to ``path`` on the way up."""

    def __init__(self, error_cls: type[DecodeError], message: str) -> None:
        super().__init__(message)
        self.error_cls = error_cls
        self.message = message
        self.path: list[str] = []


# --------------------------------------------------------------------------------------------
# validators built from annotations: each takes a decoded value, returns the value to store


_Check = Callable[[Any], Any]


def _check_float(value: Any) -> float:
    if type(value) is float and math.isfinite(value):  # the common case, first
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise _FieldError(NonFinite, f"non-finite float {value!r}")
        return float(value)
    if isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    raise _FieldError(WrongType, f"expected float, got {_tname(value)} {_short(value)}")


def _check_int(value: Any) -> int:
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    raise _FieldError(WrongType, f"expected int, got {_tname(value)} {_short(value)}")


def _check_str(value: Any) -> str:
    if isinstance(value, str):
        return value
    raise _FieldError(WrongType, f"expected str, got {_tname(value)} {_short(value)}")


def _check_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    raise _FieldError(WrongType, f"expected bool, got {_tname(value)} {_short(value)}")


_FLOAT_ONLY = frozenset({float})
_STR_ONLY = frozenset({str})


def _finite_floats(values: Collection[Any]) -> bool:
    """True if every value is a float and all are finite, in one pass over their types (the sum
    of finite floats is finite unless it overflows; then the caller checks them one by one)."""
    return set(map(type, values)) <= _FLOAT_ONLY and math.isfinite(sum(values))


_SCALARS: dict[Any, _Check] = {
    float: _check_float,
    int: _check_int,
    str: _check_str,
    bool: _check_bool,
}


def _var_tuple(elem: _Check, elem_name: str) -> _Check:
    floats = elem is _check_float

    def check(value: Any) -> tuple[Any, ...]:
        # an array of finite floats (a plan's xs and ys): one pass, not a call per item; else
        # the items are checked one by one as for any other array
        if floats and isinstance(value, list | tuple) and _finite_floats(value):
            return tuple(value)
        if not isinstance(value, list | tuple):
            raise _FieldError(
                WrongType, f"expected array of {elem_name}, got {_tname(value)} {_short(value)}"
            )
        out = []
        for i, item in enumerate(value):
            try:
                out.append(elem(item))
            except _FieldError as exc:
                exc.path.append(f"[{i}]")
                raise
        return tuple(out)

    return check


def _fixed_tuple(elems: tuple[_Check, ...]) -> _Check:
    n = len(elems)

    def check(value: Any) -> tuple[Any, ...]:
        if not isinstance(value, list | tuple):
            raise _FieldError(
                WrongType, f"expected array of length {n}, got {_tname(value)} {_short(value)}"
            )
        if len(value) != n:
            raise _FieldError(WrongType, f"expected array of length {n}, got length {len(value)}")
        out = []
        for i, (elem, item) in enumerate(zip(elems, value, strict=True)):
            try:
                out.append(elem(item))
            except _FieldError as exc:
                exc.path.append(f"[{i}]")
                raise
        return tuple(out)

    return check


def _mapping(key: _Check, val: _Check) -> _Check:
    str_to_float = key is _check_str and val is _check_float

    def check(value: Any) -> dict[Any, Any]:
        # a map of names to finite floats (an M-value's terms, a telemetry's CBF values): one
        # pass over keys and values, as for a float array above
        if (
            str_to_float
            and type(value) is dict
            and set(map(type, value)) <= _STR_ONLY
            and _finite_floats(value.values())
        ):
            return dict(value)
        if not isinstance(value, Mapping):
            raise _FieldError(WrongType, f"expected map, got {_tname(value)} {_short(value)}")
        out = {}
        for k, v in value.items():
            try:
                ck = key(k)
            except _FieldError as exc:
                exc.message = f"map key: {exc.message}"
                raise
            try:
                out[ck] = val(v)
            except _FieldError as exc:
                exc.path.append(f"[{_short(k)}]")
                raise
        return out

    return check


def _optional(inner: _Check) -> _Check:
    def check(value: Any) -> Any:
        return None if value is None else inner(value)

    return check


def _nested(cls: type) -> _Check:
    """A frozen dataclass inside a message (a :class:`~protocol.records.TaskRecord`): a map of
    its fields on the wire, validated like a message body; errors name the nested field."""

    spec = _spec(cls)

    def check(value: Any) -> Any:
        if isinstance(value, cls):  # encoding: validate the instance's fields
            value = {f.name: getattr(value, f.name) for f in dataclasses.fields(cls)}
        if not isinstance(value, Mapping):
            raise _FieldError(
                WrongType, f"expected map of {cls.__name__}, got {_tname(value)} {_short(value)}"
            )
        for name in value:
            if name not in spec.checks:
                raise _FieldError(UnknownField, f"unknown field {_short(name)}")
        for name in sorted(spec.required - value.keys()):
            err = _FieldError(MissingField, "missing required field")
            err.path.append(f".{name}")
            raise err
        kwargs = {}
        for name, inner in spec.checks.items():
            if name in value:
                try:
                    kwargs[name] = inner(value[name])
                except _FieldError as exc:
                    exc.path.append(f".{name}")
                    raise
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:  # its __post_init__ refused the values
            raise _FieldError(WrongType, f"invalid {cls.__name__}: {exc}") from None

    return check


def _packable(value: Any) -> Any:
    """msgpack ``default`` hook: a nested dataclass goes on the wire as the map of its fields."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    raise TypeError(f"cannot pack {_tname(value)}")


def _build(annotation: Any) -> _Check:
    """A validator for one field annotation; TypeError for an annotation the codec cannot carry."""
    if annotation in _SCALARS:
        return _SCALARS[annotation]
    if dataclasses.is_dataclass(annotation) and isinstance(annotation, type):
        if not annotation.__dataclass_params__.frozen:  # type: ignore[attr-defined]
            raise TypeError(f"codec carries frozen dataclasses only, not {annotation!r}")
        return _nested(annotation)
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return _var_tuple(_build(args[0]), getattr(args[0], "__name__", str(args[0])))
        if args and Ellipsis not in args:
            return _fixed_tuple(tuple(_build(a) for a in args))
    if origin is dict and len(args) == 2:
        return _mapping(_build(args[0]), _build(args[1]))
    if origin in (types.UnionType, typing.Union):
        non_none = [a for a in args if a is not type(None)]
        if len(non_none) == 1 and len(args) == 2:
            return _optional(_build(non_none[0]))
    raise TypeError(f"codec cannot carry annotation {annotation!r}")


@dataclasses.dataclass(frozen=True)
class _Spec:
    cls: type
    checks: dict[str, _Check]
    required: frozenset[str]
    defaults: dict[str, Any]  # field → default value
    factories: dict[str, Callable[[], Any]]  # field → default factory
    direct: bool  # instances may be made by :meth:`make` without calling ``__init__``

    def make(self, kwargs: dict[str, Any]) -> Any:
        """``cls(**kwargs)`` for validated ``kwargs``. For a frozen dataclass whose generated
        ``__init__`` only stores its fields (no ``__post_init__``, every field an init field,
        no ``__slots__``), the instance is made directly with the same attributes: that
        ``__init__`` stores each field through ``object.__setattr__``, about a fifth of a small
        message's decoding."""
        if not self.direct:
            return self.cls(**kwargs)
        obj = object.__new__(self.cls)
        attrs = obj.__dict__
        if len(kwargs) < len(self.checks):
            attrs.update(self.defaults)
            for name, factory in self.factories.items():
                if name not in kwargs:
                    attrs[name] = factory()
        attrs.update(kwargs)
        return obj


@functools.cache
def _spec(cls: type) -> _Spec:
    hints = typing.get_type_hints(cls)
    checks: dict[str, _Check] = {}
    required = set()
    defaults: dict[str, Any] = {}
    factories: dict[str, Callable[[], Any]] = {}
    fields = dataclasses.fields(cls)
    for f in fields:
        checks[f.name] = _build(hints[f.name])
        if f.default is not dataclasses.MISSING:
            defaults[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            factories[f.name] = f.default_factory
        else:
            required.add(f.name)
    direct = (
        not hasattr(cls, "__post_init__")
        and not hasattr(cls, "__slots__")
        and all(f.init for f in fields)
        and cls.__dataclass_params__.init  # type: ignore[attr-defined]
    )
    return _Spec(cls, checks, frozenset(required), defaults, factories, direct)


# Build every validator at import: a message type the codec cannot carry fails here, not on the
# first message received.
_SPECS: dict[str, _Spec] = {name: _spec(cls) for name, cls in MESSAGE_TYPES.items()}
_TYPE_NAMES: dict[type, str] = {cls: name for name, cls in MESSAGE_TYPES.items()}


def _invalid_to_error(exc: _FieldError, type_name: str, field: str) -> DecodeError:
    where = f"{type_name}.{field}{''.join(reversed(exc.path))}"
    return exc.error_cls(f"{where}: {exc.message}", type_name=type_name, field=field)


def _validate_body(spec: _Spec, type_name: str, body: Mapping[Any, Any]) -> dict[str, Any]:
    keys = body.keys()
    if not (keys <= spec.checks.keys() and spec.required <= keys):  # which field, then
        for name in body:
            if name not in spec.checks:
                raise UnknownField(
                    f"{type_name}: unknown field {_short(name)}",
                    type_name=type_name,
                    field=name if isinstance(name, str) else None,
                )
        for name in spec.required:
            if name not in body:
                raise MissingField(
                    f"{type_name}.{name}: missing required field", type_name=type_name, field=name
                )
    kwargs: dict[str, Any] = {}
    try:
        for name, check in spec.checks.items():
            if name in body:
                kwargs[name] = check(body[name])
    except _FieldError as exc:
        raise _invalid_to_error(exc, type_name, name) from None
    return kwargs


# --------------------------------------------------------------------------------------------
# encode / decode


def encode(msg: Any) -> bytes:
    """Pack one stlfleet message into its versioned msgpack envelope.

    The message is validated with the same rules as :func:`decode`, so a NaN or a wrongly typed
    field never leaves the process: EncodeError instead.
    """
    type_name = _TYPE_NAMES.get(type(msg))
    if type_name is None:
        raise EncodeError(f"not an stlfleet message type: {type(msg).__name__}")
    spec = _SPECS[type_name]
    body = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}
    try:
        body = _validate_body(spec, type_name, body)
        data = msgpack.packb(
            {"v": SCHEMA_VERSION, "type": type_name, "body": body}, default=_packable
        )
    except DecodeError as exc:
        raise EncodeError(str(exc)) from exc
    except (OverflowError, ValueError, TypeError) as exc:  # int beyond 64 bits, lone surrogate
        raise EncodeError(f"{type_name}: cannot pack: {exc}") from exc
    if len(data) > MAX_MESSAGE_BYTES:
        raise EncodeError(f"{type_name}: {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    return data


_ENVELOPE_KEYS = frozenset({"v", "type", "body"})


def _pairs_to_dict(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        raise ValueError("duplicate map key")
    return out


@functools.lru_cache(maxsize=256)
def _expected_names(expected: type | tuple[type, ...] | None) -> frozenset[str] | None:
    if expected is None:
        return None
    classes = expected if isinstance(expected, tuple) else (expected,)
    names = []
    for cls in classes:
        name = _TYPE_NAMES.get(cls)
        if name is None:
            raise TypeError(f"expected= must name stlfleet message types, got {cls!r}")
        names.append(name)
    return frozenset(names)


@overload
def decode(data: bytes, expected: type[_M]) -> _M: ...
@overload
def decode(data: bytes, expected: tuple[type, ...] | None = None) -> Any: ...


def decode(data: bytes, expected: type | tuple[type, ...] | None = None) -> Any:
    """Unpack and validate one message; ``expected`` restricts the accepted types.

    Raises a :class:`DecodeError` subclass for any invalid input (TypeError only for a bad
    ``expected`` argument, a programming error).
    """
    allowed = _expected_names(expected)
    if not isinstance(data, bytes | bytearray | memoryview):
        raise Malformed(f"payload must be bytes, got {_tname(data)}")
    size = memoryview(data).nbytes
    if size > MAX_MESSAGE_BYTES:
        raise Oversize(f"payload of {size} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        envelope = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            object_pairs_hook=_pairs_to_dict,
            max_str_len=MAX_MESSAGE_BYTES,
            max_bin_len=MAX_MESSAGE_BYTES,
            max_array_len=_MAX_ARRAY_LEN,
            max_map_len=_MAX_MAP_LEN,
            max_ext_len=0,
        )
    except msgpack.ExtraData:
        raise Malformed("trailing bytes after the message") from None
    except Exception as exc:  # msgpack raises many kinds; every one means "not our bytes"
        raise Malformed(f"not msgpack: {type(exc).__name__}: {_short(str(exc))}") from None

    if not isinstance(envelope, dict):
        raise Malformed(f"envelope must be a map, got {_tname(envelope)}")
    if envelope.keys() != _ENVELOPE_KEYS:
        keys = sorted(_short(k) for k in envelope)
        raise Malformed(f"envelope keys must be v, type, body; got {', '.join(keys) or 'none'}")
    version = envelope["v"]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise UnknownVersion(
            f"schema version {_short(version)} (this build speaks {SCHEMA_VERSION})"
        )
    type_name = envelope["type"]
    if not isinstance(type_name, str) or type_name not in _SPECS:
        raise UnknownType(f"unknown message type {_short(type_name)}")
    if allowed is not None and type_name not in allowed:
        raise UnknownType(
            f"message type {type_name} not expected here (expected {', '.join(sorted(allowed))})",
            type_name=type_name,
        )
    body = envelope["body"]
    if not isinstance(body, dict):
        raise Malformed(f"{type_name}: body must be a map, got {_tname(body)}", type_name=type_name)
    spec = _SPECS[type_name]
    kwargs = _validate_body(spec, type_name, body)
    try:
        return spec.make(kwargs)
    except Exception as exc:  # a future __post_init__ check; keep the "only DecodeError" promise
        raise Malformed(f"{type_name}: {exc}", type_name=type_name) from None


# --------------------------------------------------------------------------------------------
# drop accounting


class DropCounter:
    """Counts dropped payloads per (reason kind, key) so a process logs each cause once.

    At most ``max_entries`` distinct pairs are kept; later new keys are pooled under
    ``(kind, "<other>")`` so a flood of distinct keys cannot grow memory. Thread-safe.
    """

    OTHER = "<other>"

    def __init__(self, max_entries: int = 4096) -> None:
        self._counts: dict[tuple[str, str], int] = {}
        self._details: dict[tuple[str, str], str] = {}
        self._max = max_entries
        self._total = 0
        self._lock = threading.Lock()

    def drop(self, reason_kind: str, key: str, detail: str = "") -> bool:
        """Count one drop; True the first time this (kind, key) is seen (log ``detail`` then)."""
        with self._lock:
            self._total += 1
            entry = (reason_kind, key)
            if entry not in self._counts and len(self._counts) >= self._max:
                entry = (reason_kind, self.OTHER)
            n = self._counts.get(entry, 0)
            self._counts[entry] = n + 1
            if n == 0:
                self._details[entry] = detail
            return n == 0

    def counts(self) -> dict[tuple[str, str], int]:
        """A copy of the drop counts per (kind, key)."""
        with self._lock:
            return dict(self._counts)

    def details(self) -> dict[tuple[str, str], str]:
        """The detail given with the first drop of each (kind, key)."""
        with self._lock:
            return dict(self._details)

    @property
    def total(self) -> int:
        """Number of drops counted so far."""
        with self._lock:
            return self._total

    def decode(
        self,
        payload: bytes,
        key: str,
        expected: type | tuple[type, ...] | None = None,
        log: logging.Logger | None = None,
    ) -> Any | None:
        """:func:`decode` ``payload`` that arrived on ``key``; on a :class:`DecodeError` count
        the drop under the error's kind, log it the first time, and return None."""
        try:
            return decode(payload, expected)
        except DecodeError as exc:
            if self.drop(exc.kind, key, str(exc)) and log is not None:
                log.warning(
                    "dropped message on %s: %s; further drops like it are counted", key, exc
                )
            return None
