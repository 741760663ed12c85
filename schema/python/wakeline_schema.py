"""Dependency-free decoder of the wakeline wire format (bincode 1.x legacy layout).

Little-endian fixed-width integers and floats, u64 lengths for strings, vectors and byte arrays,
u32 tags for enums, u8 tags for options. Each message decodes to a dict shaped like the Rust
type's serde JSON rendering (enums externally tagged: "P", {"PassStart": {...}}), so the golden
vectors in ``schema/golden/`` compare directly.

    from wakeline_schema import decode_sample
    msg = decode_sample(str(sample.encoding), sample.payload.to_bytes())
"""

from __future__ import annotations

import struct

ENCODING_PREFIX = "application/octet-stream"
MAX_LEN = 64 * 1024 * 1024


class DecodeError(ValueError):
    """The payload is not a valid wakeline message of the expected type."""


class _Reader:
    __slots__ = ("buf", "pos")

    def __init__(self, buf: bytes):
        self.buf = memoryview(buf)
        self.pos = 0

    def _take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.buf):
            raise DecodeError(f"truncated: need {n} bytes at offset {self.pos}, have {len(self.buf) - self.pos}")
        out = self.buf[self.pos:self.pos + n]
        self.pos += n
        return out

    def _unpack(self, fmt: str, n: int):
        return struct.unpack(fmt, self._take(n))[0]

    def u8(self): return self._unpack("<B", 1)
    def u16(self): return self._unpack("<H", 2)
    def u32(self): return self._unpack("<I", 4)
    def u64(self): return self._unpack("<Q", 8)
    def i32(self): return self._unpack("<i", 4)
    def f32(self): return self._unpack("<f", 4)

    def boolean(self):
        b = self.u8()
        if b > 1:
            raise DecodeError(f"invalid bool {b} at offset {self.pos - 1}")
        return bool(b)

    def length(self):
        n = self.u64()
        if n > MAX_LEN or n > len(self.buf) - self.pos:
            raise DecodeError(f"length {n} at offset {self.pos - 8} exceeds the payload")
        return n

    def string(self):
        raw = bytes(self._take(self.length()))
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise DecodeError(f"invalid UTF-8 string: {e}") from None

    def bytes_(self):
        return list(self._take(self.length()))

    def vec(self, item):
        return [item() for _ in range(self.length())]

    def tag(self, names):
        t = self.u32()
        if t >= len(names):
            raise DecodeError(f"unknown enum tag {t} (known: {names})")
        return names[t]

    def done(self):
        if self.pos != len(self.buf):
            raise DecodeError(f"{len(self.buf) - self.pos} trailing bytes")


#: Bits of a sensor reading's ``fault`` (0: a good reading; never use a faulty one's pressure).
FAULT_NO_ANSWER = 1
FAULT_RAW_RANGE = 2
FAULT_IMPLAUSIBLE = 4
FAULT_NO_BASELINE = 8


def _sensor(r):
    return {"d1": r.u32(), "d2": r.u32(), "temp_centi_c": r.i32(), "pressure_pa": r.i32(), "debiased_pa": r.f32(),
            "fault": r.u8()}


def _pressure_sample(r):
    return {
        "seq": r.u64(), "epoch": r.u32(), "device_time_us": r.u64(), "host_time_ns": r.u64(),
        "sensors": r.vec(lambda: _sensor(r)), "baseline_ready": r.boolean(),
    }


def _range_sample(r):
    return {
        "seq": r.u64(), "epoch": r.u32(), "device_time_us": r.u64(), "host_time_ns": r.u64(),
        "adc": r.u16(), "range_mm": r.f32(), "x_mm": r.f32(),
    }


def _source(r):
    name = r.tag(["Testbed", "Guide", "Operator"])
    if name == "Testbed":
        return {"Testbed": {"seed": r.u64()}}
    return name


def _config(r):
    return {"y_mm": r.f32(), "speed_mm_min": r.f32(), "repetitions": r.u32(), "x_limit_mm": r.f32(), "source": _source(r)}


def _event_kind(r):
    name = r.tag(["Start", "PropellerOn", "PassStart", "PassEnd", "Stop"])
    if name == "PassStart":
        return {"PassStart": {"index": r.u32(), "direction": r.tag(["P", "N"])}}
    if name == "PassEnd":
        return {"PassEnd": {"index": r.u32()}}
    if name == "Stop":
        return {"Stop": {"completed": r.boolean(), "reason": r.string()}}
    return name


def _trial_event(r):
    return {
        "trial_id": r.string(), "kind": _event_kind(r), "device_time_us": r.u64(),
        "host_time_ns": r.u64(), "config": _config(r),
    }


def _state(r):
    return {"x_norm": r.f32(), "x_mm": r.f32(), "speed_probs": r.vec(r.f32), "direction_probs": r.vec(r.f32)}


def _pass(r):
    return {
        "index": r.u32(), "since_start_s": r.f32(), "span_s": r.f32(), "speed_mm_min": r.f32(),
        "speed_probs": r.vec(r.f32), "direction_probs": r.vec(r.f32),
    }


def _estimate(r):
    return {
        "seq": r.u64(), "host_time_ns": r.u64(), "fused": _state(r), "single": _state(r),
        "pass": _pass(r), "x_reliable": r.boolean(),
        "speed_classes_mm_min": r.vec(r.f32), "model_id": r.string(), "latency_us": r.u32(),
    }


def _service_status(r):
    return {
        "service": r.string(), "node": r.string(), "uptime_ms": r.u64(), "host_time_ns": r.u64(),
        "state": r.string(), "counters": r.vec(lambda: {"name": r.string(), "value": r.u64()}),
    }


def _model_record(r):
    header = {
        "name": r.string(), "model_id": r.string(), "created_unix_ms": r.u64(), "sl": r.u32(),
        "channels": r.u32(), "norm_mean": r.vec(r.f32), "norm_std": r.vec(r.f32),
        "labels": {"x_clip_mm": r.f32(), "speed_classes_mm_min": r.vec(r.f32), "direction_classes": r.vec(r.string)},
        "config_json": r.string(),
    }
    return {"header": header, "weights": r.bytes_()}


#: Schema name -> (supported version, decoder).
DECODERS = {
    "PressureSample": (2, _pressure_sample),  # v2: SensorReading.fault
    "RangeSample": (1, _range_sample),
    "TrialEvent": (1, _trial_event),
    "Estimate": (2, _estimate),
    "ServiceStatus": (1, _service_status),
    "ModelRecord": (1, _model_record),
}


def parse_encoding(encoding: str):
    """``application/octet-stream;wakeline.<Type>.v<N>`` -> (Type, N)."""
    prefix = ENCODING_PREFIX + ";wakeline."
    if not encoding.startswith(prefix):
        raise DecodeError(f"encoding {encoding!r} is not a wakeline encoding")
    name, sep, version = encoding[len(prefix):].rpartition(".v")
    if not sep or not name or not version.isdigit():
        raise DecodeError(f"encoding {encoding!r} is not a wakeline encoding")
    return name, int(version)


def decode(name: str, payload: bytes, version=None) -> dict:
    """Decodes a payload of schema ``name`` at ``version`` (default: the version this module
    reads); raises DecodeError."""
    entry = DECODERS.get(name)
    if entry is None:
        raise DecodeError(f"unknown wakeline type {name!r}")
    supported, fn = entry
    if version is None:
        version = supported
    if version != supported:
        raise DecodeError(f"wakeline.{name} version {version} is not supported (this module reads v{supported})")
    r = _Reader(payload)
    out = fn(r)
    r.done()
    return out


def decode_sample(encoding: str, payload: bytes):
    """Decodes a zenoh sample given its encoding string; returns (type name, dict)."""
    name, version = parse_encoding(encoding)
    return name, decode(name, payload, version)
