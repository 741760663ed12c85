"""The wakeline wire schema in Python: a dataclass per message with type hints, decoded with
``struct`` from the bincode 1.x legacy layout the Rust services write (``schema/SCHEMA.md``).

Every field's wire type is in its annotation (``U64``, ``F32``, ``list[SensorReading]``...), and
field order is wire order; the decoders are compiled from the annotations once, and
``tests/python/test_wire.py`` checks them against ``schema/schema.json`` (generated from the Rust
types) and the golden vectors. Errors match the Rust codec's: :class:`NotWakeline`,
:class:`WrongType`, :class:`UnsupportedVersion`, :class:`Malformed`, all :class:`DecodeError`.

    from wakeline import schema
    msg = schema.decode_sample(str(sample.encoding), sample.payload.to_bytes())
"""

from __future__ import annotations

import dataclasses
import enum
import struct
import sys
import typing
from dataclasses import dataclass, field
from typing import Annotated, Any, Callable, ClassVar, Union

ENCODING_PREFIX = "application/octet-stream"
#: Upper bound on one message, as in Rust: a corrupt length prefix cannot allocate gigabytes.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024

# Wire types of the fields.
U8 = Annotated[int, "u8"]
U16 = Annotated[int, "u16"]
U32 = Annotated[int, "u32"]
U64 = Annotated[int, "u64"]
I32 = Annotated[int, "i32"]
F32 = Annotated[float, "f32"]
_PRIM = {"u8": "B", "u16": "H", "u32": "I", "u64": "Q", "i32": "i", "f32": "f"}


# -- errors (the Rust codec's, word for word) -------------------------------------------------

class DecodeError(ValueError):
    """The payload is not a valid wakeline message of the expected type."""


class NotWakeline(DecodeError):
    def __init__(self, encoding: str):
        super().__init__(f"encoding {encoding!r} is not a wakeline encoding (expected "
                         f"{ENCODING_PREFIX};wakeline.<Type>.v<N>)")
        self.encoding = encoding


class WrongType(DecodeError):
    def __init__(self, expected: str, got: str):
        super().__init__(f"payload is a wakeline.{got}, expected a wakeline.{expected}")
        self.expected, self.got = expected, got


class UnsupportedVersion(DecodeError):
    def __init__(self, name: str, got: str, supported: int):
        super().__init__(f"wakeline.{name} version {got} is not supported (this build reads v{supported})")
        self.name, self.got, self.supported = name, got, supported


class Malformed(DecodeError):
    def __init__(self, name: str, length: int, reason: str):
        super().__init__(f"malformed wakeline.{name} payload ({length} bytes): {reason}")
        self.name, self.length, self.reason = name, length, reason


class _Bad(Exception):
    """Internal: why a payload is malformed (wrapped in Malformed with the type's name)."""


# -- the messages ------------------------------------------------------------------------------

class _Wire:
    """Base of every schema struct: ``to_json()`` gives the serde JSON rendering (what storage's
    trial files hold and the golden ``.json`` files show)."""

    def to_json(self) -> Any:
        return _to_json(self)


def _to_json(v: Any) -> Any:
    if isinstance(v, enum.Enum):
        return v.value
    if isinstance(v, _Variant):
        fs = dataclasses.fields(v)
        if not fs:
            return type(v).__name__
        return {type(v).__name__: {wire_name(f): _to_json(getattr(v, f.name)) for f in fs}}
    if dataclasses.is_dataclass(v):
        return {wire_name(f): _to_json(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, list):
        return [_to_json(x) for x in v]
    if isinstance(v, bytes):
        return list(v)
    return v


class _Variant(_Wire):
    """Base of an enum variant with or without fields (serde's externally tagged enums)."""


#: Bits of :attr:`SensorReading.fault` (0: a good reading; never use a faulty one's pressure).
FAULT_NO_ANSWER = 1
FAULT_RAW_RANGE = 2
FAULT_IMPLAUSIBLE = 4
FAULT_NO_BASELINE = 8
#: The largest debiased pressure a working sensor reports, Pa (as in Rust).
MAX_DEBIASED_PA = 90_000.0


@dataclass(frozen=True)
class SensorReading(_Wire):
    d1: U32
    d2: U32
    temp_centi_c: I32
    pressure_pa: I32
    debiased_pa: F32
    fault: U8

    def is_good(self) -> bool:
        """No fault flag and a finite debiased pressure a sensor can measure (as Rust's)."""
        d = self.debiased_pa
        return self.fault == 0 and d == d and abs(d) <= MAX_DEBIASED_PA


@dataclass(frozen=True)
class PressureSample(_Wire):
    NAME: ClassVar[str] = "PressureSample"
    VERSION: ClassVar[int] = 2
    seq: U64
    epoch: U32
    device_time_us: U64
    host_time_ns: U64
    sensors: list[SensorReading]
    baseline_ready: bool


@dataclass(frozen=True)
class RangeSample(_Wire):
    NAME: ClassVar[str] = "RangeSample"
    VERSION: ClassVar[int] = 1
    seq: U64
    epoch: U32
    device_time_us: U64
    host_time_ns: U64
    adc: U16
    range_mm: F32
    x_mm: F32


@dataclass(frozen=True)
class Testbed(_Variant):
    seed: U64


@dataclass(frozen=True)
class Guide(_Variant):
    pass


@dataclass(frozen=True)
class Operator(_Variant):
    pass


@dataclass(frozen=True)
class Recording(_Variant):
    file: str


#: Who produced a trial (tags in this order).
TrialSource = Union[Testbed, Guide, Operator, Recording]


@dataclass(frozen=True)
class TrialConfig(_Wire):
    y_mm: F32
    speed_mm_min: F32
    repetitions: U32
    x_limit_mm: F32
    source: TrialSource


class Direction(enum.Enum):
    """Direction of a pass (tags in this order)."""
    P = "P"
    N = "N"

    @property
    def index(self) -> int:
        return 0 if self is Direction.P else 1


@dataclass(frozen=True)
class Start(_Variant):
    pass


@dataclass(frozen=True)
class PropellerOn(_Variant):
    pass


@dataclass(frozen=True)
class PassStart(_Variant):
    index: U32
    direction: Direction


@dataclass(frozen=True)
class PassEnd(_Variant):
    index: U32


@dataclass(frozen=True)
class Stop(_Variant):
    completed: bool
    reason: str


#: What happened in a trial (tags in this order).
TrialEventKind = Union[Start, PropellerOn, PassStart, PassEnd, Stop]


@dataclass(frozen=True)
class TrialEvent(_Wire):
    NAME: ClassVar[str] = "TrialEvent"
    VERSION: ClassVar[int] = 1
    trial_id: str
    kind: TrialEventKind
    device_time_us: U64
    host_time_ns: U64
    config: TrialConfig


@dataclass(frozen=True)
class StateEstimate(_Wire):
    x_norm: F32
    x_mm: F32
    speed_probs: list[F32]
    direction_probs: list[F32]


@dataclass(frozen=True)
class PassEstimate(_Wire):
    index: U32
    since_start_s: F32
    span_s: F32
    speed_mm_min: F32
    speed_probs: list[F32]
    direction_probs: list[F32]
    x_mm: F32


@dataclass(frozen=True)
class Estimate(_Wire):
    NAME: ClassVar[str] = "Estimate"
    VERSION: ClassVar[int] = 5
    robot: str
    epoch: U32
    seq: U64
    host_time_ns: U64
    fused: StateEstimate
    single: StateEstimate
    #: ``pass`` on the wire and in JSON (a Python keyword).
    pass_: PassEstimate = field(metadata={"wire": "pass"})
    x_reliable: bool
    speed_classes_mm_min: list[F32]
    model_id: str
    latency_us: U32
    #: The estimator node that made it (in a pool, the robot's owner).
    node: str


@dataclass(frozen=True)
class Counter(_Wire):
    name: str
    value: U64


@dataclass(frozen=True)
class ServiceStatus(_Wire):
    NAME: ClassVar[str] = "ServiceStatus"
    VERSION: ClassVar[int] = 1
    service: str
    node: str
    uptime_ms: U64
    host_time_ns: U64
    state: str
    counters: list[Counter]

    def counter(self, name: str):
        return next((c.value for c in self.counters if c.name == name), None)


@dataclass(frozen=True)
class LabelSpec(_Wire):
    x_clip_mm: F32
    speed_classes_mm_min: list[F32]
    direction_classes: list[str]


@dataclass(frozen=True)
class ModelHeader(_Wire):
    name: str
    model_id: str
    created_unix_ms: U64
    sl: U32
    channels: U32
    norm_mean: list[F32]
    norm_std: list[F32]
    labels: LabelSpec
    config_json: str


@dataclass(frozen=True)
class ModelRecord(_Wire):
    NAME: ClassVar[str] = "ModelRecord"
    VERSION: ClassVar[int] = 2
    header: ModelHeader
    weights: bytes
    signer_key: bytes
    signature: bytes


@dataclass(frozen=True)
class Velocity(_Variant):
    mm_s: F32


@dataclass(frozen=True)
class Position(_Variant):
    mm: F32


#: What a lateral command asks of a follower's actuator (tags in this order).
LateralTarget = Union[Velocity, Position]


@dataclass(frozen=True)
class LateralCommand(_Wire):
    NAME: ClassVar[str] = "LateralCommand"
    VERSION: ClassVar[int] = 1
    robot: str
    source: str
    seq: U64
    host_time_ns: U64
    based_on_ns: U64
    horizon_ms: U32
    target: LateralTarget


@dataclass(frozen=True)
class FormationLink(_Wire):
    follower: str
    leader: str
    y_mm: F32


@dataclass(frozen=True)
class FormationSpec(_Wire):
    NAME: ClassVar[str] = "FormationSpec"
    VERSION: ClassVar[int] = 1
    name: str
    links: list[FormationLink]


class FollowMode(enum.Enum):
    """How a link follows (tags in this order)."""
    STALE = "stale"
    LINK = "link"
    COLUMN = "column"


@dataclass(frozen=True)
class LinkState(_Wire):
    follower: str
    leader: str
    offset_mm: F32
    offset_sigma_mm: F32
    leader_velocity_mm_s: F32
    estimate_age_ms: U32
    estimates: U64
    gaps: U64
    edge_alive: bool
    estimator_alive: bool
    stale: bool
    command_mm_s: F32
    mode: FollowMode
    lag_ms: F32
    lag_learned: bool
    clock_offset_ms: F32


@dataclass(frozen=True)
class RobotPlace(_Wire):
    robot: str
    offset_from_head_mm: F32
    sigma_mm: F32


@dataclass(frozen=True)
class FormationState(_Wire):
    NAME: ClassVar[str] = "FormationState"
    VERSION: ClassVar[int] = 2
    name: str
    host_time_ns: U64
    closed_loop: bool
    links: list[LinkState]
    robots: list[RobotPlace]


#: Every message of the keyspace by name.
MESSAGES: dict[str, type] = {m.NAME: m for m in (PressureSample, RangeSample, TrialEvent, Estimate,
                                                  ServiceStatus, ModelRecord, LateralCommand,
                                                  FormationSpec, FormationState)}
#: Every named type (messages, their parts and enums), as schema/schema.json names them.
TYPES: dict[str, Any] = {
    "PressureSample": PressureSample, "SensorReading": SensorReading, "RangeSample": RangeSample,
    "TrialEvent": TrialEvent, "TrialEventKind": TrialEventKind, "TrialConfig": TrialConfig,
    "TrialSource": TrialSource, "Direction": Direction, "Estimate": Estimate,
    "StateEstimate": StateEstimate, "PassEstimate": PassEstimate, "ServiceStatus": ServiceStatus,
    "Counter": Counter, "ModelRecord": ModelRecord, "ModelHeader": ModelHeader, "LabelSpec": LabelSpec,
    "LateralCommand": LateralCommand, "LateralTarget": LateralTarget, "FormationSpec": FormationSpec,
    "FormationLink": FormationLink, "FormationState": FormationState, "LinkState": LinkState,
    "FollowMode": FollowMode, "RobotPlace": RobotPlace,
}
#: Message name -> the version this package reads.
VERSIONS: dict[str, int] = {n: m.VERSION for n, m in MESSAGES.items()}


def wire_name(f: dataclasses.Field) -> str:
    """The field's name on the wire and in JSON (``pass_`` is ``pass``)."""
    return f.metadata.get("wire", f.name)


def argmax(v: list) -> int:
    """The index of the largest value (the first one on a tie; 0 for an empty list), as Rust's."""
    return max(range(len(v)), key=v.__getitem__) if v else 0


def encoding_string(message: type) -> str:
    """``application/octet-stream;wakeline.<Type>.v<N>`` of a message class."""
    return f"{ENCODING_PREFIX};wakeline.{message.NAME}.v{message.VERSION}"


# -- the layout, described from the annotations ------------------------------------------------

def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls, globalns=vars(sys.modules[__name__]), include_extras=True)


def wire_type(t: Any) -> str:
    """A type annotation as SCHEMA.md writes it: ``u64``, ``vec<f32>``, ``SensorReading``."""
    if typing.get_origin(t) is Annotated:
        return typing.get_args(t)[1]
    if t is bool:
        return "bool"
    if t is str:
        return "string"
    if t is bytes:
        return "vec<u8>"
    if typing.get_origin(t) is list:
        return f"vec<{wire_type(typing.get_args(t)[0])}>"
    for name, v in TYPES.items():
        if v is t or v == t:
            return name
    raise TypeError(f"{t!r} is not a wire type")


def layout(name: str) -> dict:
    """One type in schema/schema.json's shape: ``{"struct": [[field, type]...]}`` or
    ``{"enum": [[tag, variant, [[field, type]...]]...]}``."""
    t = TYPES[name]
    if isinstance(t, type) and issubclass(t, enum.Enum):
        return {"enum": [[i, m.value, []] for i, m in enumerate(t)]}
    if typing.get_origin(t) is Union:
        return {"enum": [[i, v.__name__, _struct_fields(v)] for i, v in enumerate(typing.get_args(t))]}
    return {"struct": _struct_fields(t)}


def _struct_fields(cls) -> list:
    hints = _hints(cls)
    return [[wire_name(f), wire_type(hints[f.name])] for f in dataclasses.fields(cls)]


# -- decoders compiled from the layout --------------------------------------------------------

class _Reader:
    __slots__ = ("buf", "pos")

    def __init__(self, buf: bytes):
        self.buf = buf
        self.pos = 0

    def need(self, n: int) -> int:
        p = self.pos
        if p + n > len(self.buf):
            raise _Bad(f"truncated: need {n} bytes at offset {p}, have {len(self.buf) - p}")
        self.pos = p + n
        return p

    def length(self) -> int:
        p = self.need(8)
        n = int.from_bytes(self.buf[p:p + 8], "little")
        if n > MAX_MESSAGE_BYTES or n > len(self.buf) - self.pos:
            raise _Bad(f"length {n} at offset {p} exceeds the payload")
        return n


Decoder = Callable[[_Reader], Any]


def _prim(code: str) -> Decoder:
    s = struct.Struct("<" + code)
    size, unpack = s.size, s.unpack_from

    def dec(r: _Reader):
        return unpack(r.buf, r.need(size))[0]
    return dec


def _bool(r: _Reader) -> bool:
    p = r.need(1)
    b = r.buf[p]
    if b > 1:
        raise _Bad(f"invalid bool {b} at offset {p}")
    return b == 1


def _string(r: _Reader) -> str:
    n = r.length()
    p = r.need(n)
    try:
        return bytes(r.buf[p:p + n]).decode("utf-8")
    except UnicodeDecodeError as e:
        raise _Bad(f"invalid UTF-8 string at offset {p}: {e.reason}") from None


def _bytes(r: _Reader) -> bytes:
    n = r.length()
    p = r.need(n)
    return bytes(r.buf[p:p + n])


def _tag(r: _Reader, n: int, what: str) -> int:
    p = r.need(4)
    t = int.from_bytes(r.buf[p:p + 4], "little")
    if t >= n:
        raise _Bad(f"unknown enum tag {t} of {what} at offset {p} (known: 0..{n - 1})")
    return t


_CACHE: dict[Any, Decoder] = {}


def _decoder(t: Any) -> Decoder:
    d = _CACHE.get(t)
    if d is None:
        d = _CACHE[t] = _compile(t)
    return d


def _compile(t: Any) -> Decoder:
    w = wire_type(t) if not (isinstance(t, type) and dataclasses.is_dataclass(t)) else None
    if w in _PRIM:
        return _prim(_PRIM[w])
    if t is bool:
        return _bool
    if t is str:
        return _string
    if t is bytes:
        return _bytes
    if typing.get_origin(t) is list:
        item_t = typing.get_args(t)[0]
        iw = wire_type(item_t)
        if iw in _PRIM:  # a vector of numbers: one unpack
            code = _PRIM[iw]
            size = struct.calcsize("<" + code)

            def vec_prim(r: _Reader):
                n = r.length()
                p = r.need(n * size)
                return list(struct.unpack_from(f"<{n}{code}", r.buf, p))
            return vec_prim
        item = _decoder(item_t)

        def vec(r: _Reader):
            n = r.length()
            return [item(r) for _ in range(n)]
        return vec
    if isinstance(t, type) and issubclass(t, enum.Enum):
        members = list(t)
        name = t.__name__

        def unit_enum(r: _Reader):
            return members[_tag(r, len(members), name)]
        return unit_enum
    if typing.get_origin(t) is Union:
        variants = [_decoder(v) for v in typing.get_args(t)]
        name = wire_type(t)

        def data_enum(r: _Reader):
            return variants[_tag(r, len(variants), name)](r)
        return data_enum
    if isinstance(t, type) and dataclasses.is_dataclass(t):
        return _compile_struct(t)
    raise TypeError(f"{t!r} is not a wire type")


def _compile_struct(cls) -> Decoder:
    """Runs of fixed-width fields are read with one ``struct`` unpack."""
    hints = _hints(cls)
    steps: list[tuple[str, Any]] = []  # ("fixed", Struct, count) | ("one", decoder)
    run = ""
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        w = wire_type(t) if typing.get_origin(t) is Annotated else None
        if w in _PRIM:
            run += _PRIM[w]
            continue
        if run:
            steps.append(("fixed", struct.Struct("<" + run)))
            run = ""
        steps.append(("one", _decoder(t)))
    if run:
        steps.append(("fixed", struct.Struct("<" + run)))

    def dec(r: _Reader):
        vals: list = []
        for kind, s in steps:
            if kind == "fixed":
                vals.extend(s.unpack_from(r.buf, r.need(s.size)))
            else:
                vals.append(s(r))
        return cls(*vals)
    return dec


# -- entry points ------------------------------------------------------------------------------

def parse_encoding(encoding: str) -> tuple[str, str]:
    """``application/octet-stream;wakeline.<Type>.v<N>`` -> (Type, N as text); NotWakeline."""
    prefix = ENCODING_PREFIX + ";wakeline."
    if not encoding.startswith(prefix):
        raise NotWakeline(encoding)
    name, sep, version = encoding[len(prefix):].rpartition(".v")
    if not sep or not name or not version:
        raise NotWakeline(encoding)
    return name, version


def decode(message: type | str, payload: bytes) -> Any:
    """Decodes one payload of a message class (or its name) at the version this package reads;
    raises Malformed (truncated, trailing bytes, a bad bool, bad UTF-8, an unknown enum tag, a
    length beyond the payload)."""
    cls = MESSAGES.get(message) if isinstance(message, str) else message
    if cls is None:
        raise WrongType(expected="<a known message>", got=str(message))
    r = _Reader(bytes(payload))
    try:
        out = _decoder(cls)(r)
        if r.pos != len(r.buf):
            raise _Bad(f"{len(r.buf) - r.pos} trailing bytes")
    except _Bad as e:
        raise Malformed(cls.NAME, len(r.buf), str(e)) from None
    return out


def decode_with_encoding(message: type, encoding: str, payload: bytes) -> Any:
    """Checks that ``encoding`` names exactly ``message`` at the version this package reads,
    then decodes (Rust's ``decode_with_encoding``)."""
    name, version = parse_encoding(encoding)
    if name != message.NAME:
        raise WrongType(message.NAME, name)
    if version != str(message.VERSION):
        raise UnsupportedVersion(message.NAME, version, message.VERSION)
    return decode(message, payload)


def decode_sample(encoding: str, payload: bytes) -> Any:
    """Decodes a zenoh sample of any wakeline message given its encoding string."""
    name, version = parse_encoding(encoding)
    cls = MESSAGES.get(name)
    if cls is None:
        raise WrongType("<a known message>", name)
    if version != str(cls.VERSION):
        raise UnsupportedVersion(name, version, cls.VERSION)
    return decode(cls, payload)


# -- from the JSON rendering (storage's trial files) -------------------------------------------

def from_json(t: Any, v: Any) -> Any:
    """Builds a schema value from its serde JSON rendering (what storage's trial files hold);
    raises DecodeError on a shape that does not fit the type."""
    try:
        return _from_json(t, v)
    except (TypeError, KeyError, ValueError, AttributeError) as e:
        if isinstance(e, DecodeError):
            raise
        raise DecodeError(f"JSON does not fit {getattr(t, '__name__', t)}: {e}") from None


def _from_json(t: Any, v: Any) -> Any:
    if typing.get_origin(t) is Annotated:
        base = typing.get_args(t)[0]
        if base is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise TypeError(f"{v!r} is not a number")
            return float(v)
        if isinstance(v, bool) or not isinstance(v, int):
            raise TypeError(f"{v!r} is not an integer")
        return v
    if t is bool or t is str:
        if not isinstance(v, t):
            raise TypeError(f"{v!r} is not a {t.__name__}")
        return v
    if t is bytes:
        return bytes(v)
    if typing.get_origin(t) is list:
        if not isinstance(v, list):
            raise TypeError(f"{v!r} is not a list")
        item = typing.get_args(t)[0]
        return [_from_json(item, x) for x in v]
    if isinstance(t, type) and issubclass(t, enum.Enum):
        return t(v)
    if typing.get_origin(t) is Union:
        by_name = {c.__name__: c for c in typing.get_args(t)}
        if isinstance(v, str):
            return by_name[v]()
        (name, body), = v.items()
        return _from_json(by_name[name], body)
    if isinstance(t, type) and dataclasses.is_dataclass(t):
        hints = _hints(t)
        return t(**{f.name: _from_json(hints[f.name], v[wire_name(f)]) for f in dataclasses.fields(t)})
    raise TypeError(f"{t!r} is not a wire type")
