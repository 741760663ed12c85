"""Trials recorded by ``wakeline-storage`` (MCAP: a channel per key, JSON messages with a JSON
Schema) as columns: per channel, numpy arrays (or plain lists without numpy) or pandas
DataFrames, with times in seconds.

    trial = wakeline.read_trial("wakeline-data/follower/follower-....mcap")
    trial.pressure["p1"], trial.range["x_mm"], trial.estimates["fused_x_mm"]
    df = trial.frame("pressure")                       # pandas, if installed
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from typing import Any

from mcap.reader import make_reader

from . import keys, schema

# Columns of each channel. ``t_s`` is the board's clock in seconds since the trial's first sample
# (an estimate's is its sample's); ``publish_t_s`` is when the estimator published it, on the host
# clock, seconds since the file's first message.
PRESSURE_COLUMNS = ("t_s", "device_time_s", "seq", "epoch", "baseline_ready")
RANGE_COLUMNS = ("t_s", "device_time_s", "seq", "epoch", "adc", "range_mm", "x_mm")
ESTIMATE_COLUMNS = ("t_s", "publish_t_s", "seq", "epoch", "fused_x_mm", "single_x_mm", "fused_speed_mm_min",
                    "single_speed_mm_min", "fused_p_dir_p", "single_p_dir_p", "pass_index",
                    "pass_speed_mm_min", "pass_class_mm_min", "pass_p_dir_p", "x_reliable", "latency_us")


class TrialFileError(ValueError):
    """The file is not a wakeline trial (no summary, unreadable, or messages that do not fit)."""


@dataclass
class Trial:
    """One trial: its channels as columns, its events and statuses as schema dataclasses."""
    robot: str
    #: Host time of the file's first message, ns since the Unix epoch.
    t0_ns: int
    metadata: dict[str, dict[str, str]]
    pressure: dict[str, Any]
    range: dict[str, Any]
    estimates: dict[str, Any]
    #: ``(t_s, TrialEvent)`` in file order (``t_s`` on the board's clock, as the samples').
    events: list[tuple[float, schema.TrialEvent]] = field(default_factory=list)
    #: ``(host s, key, ServiceStatus)`` in file order.
    status: list[tuple[float, str, schema.ServiceStatus]] = field(default_factory=list)
    #: Messages on channels this reader does not convert (raw or rejected payloads), by topic.
    other: dict[str, int] = field(default_factory=dict)
    #: Estimates recorded as v2 (no robot or epoch), read with the topic's robot and the epoch of
    #: the pressure sample before them.
    upgraded_estimates: int = 0
    #: JSON channels of a message version this package does not read (topic -> zenoh encoding);
    #: their messages are counted in :attr:`other`.
    skipped_channels: dict[str, str] = field(default_factory=dict)
    #: Messages left out, by reason: another type than their key's, a message that does not
    #: parse as its type, or one that cannot be true (an unflagged non-finite pressure). One bad
    #: message never fails the file.
    skipped_messages: dict[str, int] = field(default_factory=dict)

    @property
    def config(self) -> schema.TrialConfig | None:
        return self.events[0][1].config if self.events else None

    def frame(self, channel: str):
        """A channel (``pressure``, ``range``, ``estimates``) as a pandas DataFrame."""
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("Trial.frame needs pandas: pip install 'wakeline[pandas]'") from None
        return pd.DataFrame({k: v for k, v in getattr(self, channel).items()})


def _speed_class(probs: list[float], classes: list[float]) -> float:
    """The speed class (mm/min) the probabilities pick; NaN without classes."""
    return classes[schema.argmax(probs)] if classes else float("nan")


def _columns(rows: list[dict], names: list[str], numpy: bool) -> dict[str, Any]:
    cols = {n: [r[n] for r in rows] for n in names}
    if numpy:
        import numpy as np
        cols = {n: np.asarray(v) for n, v in cols.items()}
    return cols


def read_trial(source: str | os.PathLike | bytes, *, numpy: bool | None = None) -> Trial:
    """Reads a trial file (a path, or the bytes :meth:`Client.fetch` returned). Columns are numpy
    arrays when numpy is installed (``numpy=False``: plain lists)."""
    if numpy is None:
        try:
            import numpy  # noqa: F401
            numpy = True
        except ImportError:
            numpy = False
    if isinstance(source, (bytes, bytearray, memoryview)):
        f: Any = io.BytesIO(bytes(source))
        name = "<bytes>"
    else:
        name = os.fspath(source)
        f = open(name, "rb")
    try:
        return _read(f, name, numpy)
    except TrialFileError:
        raise
    except Exception as e:  # the mcap reader raises its own types on a damaged file
        raise TrialFileError(f"{name}: {e}") from None
    finally:
        f.close()


def _readable(encoding: str) -> bool:
    """A channel this package reads: its type at the version it reads (or Estimate v2, upgraded);
    a file from before channels named their encoding is read as current."""
    if not encoding:
        return True
    try:
        name, version = schema.parse_encoding(encoding)
    except schema.DecodeError:
        return False
    cls = schema.MESSAGES.get(name)
    if cls is None:
        return False
    return version == str(cls.VERSION) or (name == "Estimate" and version == "2")


def _take(topic, enc, v, msg, robot, t0, p_rows, r_rows, e_rows, events, status, other):
    """One JSON message into its rows; raises on a message that does not fit its type (nothing
    is appended then). Returns the robot and the file's first host time."""
    robot = robot or topic.split("/")[1]
    if t0 is None:
        t0 = v.get("host_time_ns", msg.log_time)
    host_s = (v.get("host_time_ns", msg.log_time) - t0) * 1e-9
    if topic.endswith("/all/pressure"):
        row = {"host_s": host_s, "device_us": v["device_time_us"], "device_time_s": v["device_time_us"] * 1e-6,
               "seq": v["seq"], "epoch": v["epoch"], "baseline_ready": v["baseline_ready"]}
        for i, s in enumerate(v["sensors"]):
            row[f"p{i}"] = s["debiased_pa"] if s["fault"] == 0 else float("nan")
            row[f"raw{i}"] = s["pressure_pa"]
            row[f"temp{i}"] = s["temp_centi_c"] * 0.01
            row[f"fault{i}"] = s["fault"]
        p_rows.append(row)
    elif topic.endswith("/all/range"):
        r_rows.append({"device_us": v["device_time_us"], "device_time_s": v["device_time_us"] * 1e-6,
                       "seq": v["seq"], "epoch": v["epoch"], "adc": v["adc"], "range_mm": v["range_mm"],
                       "x_mm": v["x_mm"]})
    elif topic.endswith("/estimate"):
        if enc.endswith(".Estimate.v2"):
            # Recorded before v3 named the robot and epoch: the topic's robot, and the epoch
            # of the last pressure sample before it in the file.
            v.setdefault("robot", topic.split("/")[1])
            v.setdefault("epoch", p_rows[-1]["epoch"] if p_rows else 0)
        e = schema.from_json(schema.Estimate, v)
        classes = e.speed_classes_mm_min
        e_rows.append({
            "publish_t_s": host_s, "seq": e.seq, "epoch": e.epoch, "fused_x_mm": e.fused.x_mm,
            "single_x_mm": e.single.x_mm,
            "fused_speed_mm_min": _speed_class(e.fused.speed_probs, classes),
            "single_speed_mm_min": _speed_class(e.single.speed_probs, classes),
            "fused_p_dir_p": e.fused.direction_probs[0], "single_p_dir_p": e.single.direction_probs[0],
            "pass_index": e.pass_.index, "pass_speed_mm_min": e.pass_.speed_mm_min,
            "pass_class_mm_min": _speed_class(e.pass_.speed_probs, classes),
            "pass_p_dir_p": e.pass_.direction_probs[0], "x_reliable": e.x_reliable,
            "latency_us": e.latency_us})
    elif topic.endswith("/trial"):
        events.append((v["device_time_us"], p_rows[-1]["epoch"] if p_rows else None, host_s,
                       schema.from_json(schema.TrialEvent, v)))
    elif "/status/" in topic:
        status.append((host_s, topic, schema.from_json(schema.ServiceStatus, v)))
    else:
        other[topic] = other.get(topic, 0) + 1
    return robot, t0


def _read(f, name: str, numpy: bool) -> Trial:
    reader = make_reader(f)
    summary = reader.get_summary()
    if summary is None:
        raise TrialFileError(f"{name}: no summary (an unfinished file? `wakeline-storage` recovers it)")
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    p_rows, r_rows, e_rows = [], [], []
    events: list = []  # (device µs, epoch in force, host s, TrialEvent)
    status: list = []
    other: dict[str, int] = {}
    robot = ""
    upgraded = 0
    skipped: dict[str, str] = {}
    bad: dict[str, int] = {}
    n_sensors = 0
    t0 = None
    for mschema, channel, msg in reader.iter_messages(log_time_order=True):
        topic = channel.topic
        enc = channel.metadata.get("zenoh_encoding", "")
        if channel.message_encoding != "json" or not _readable(enc):
            other[topic] = other.get(topic, 0) + 1
            if channel.message_encoding == "json":
                skipped[topic] = enc
            continue
        ty = mschema.name.removeprefix("wakeline.") if mschema is not None else ""
        want = keys.type_of_key(topic)
        if want is not None and ty and ty != want:
            bad["another type than its key's"] = bad.get("another type than its key's", 0) + 1
            continue
        try:
            v = json.loads(msg.data)
            if not isinstance(v, dict):
                raise ValueError("not an object")
            if topic.endswith("/all/pressure") and any(
                    s.get("fault") == 0 and not isinstance(s.get("debiased_pa"), (int, float))
                    for s in v["sensors"]):
                bad["cannot be true"] = bad.get("cannot be true", 0) + 1
                continue
        except (ValueError, KeyError, TypeError, AttributeError):
            bad["does not parse"] = bad.get("does not parse", 0) + 1
            continue
        try:
            robot, t0 = _take(topic, enc, v, msg, robot, t0, p_rows, r_rows, e_rows, events, status, other)
        except (ValueError, KeyError, TypeError, AttributeError, IndexError, schema.DecodeError):
            bad["does not parse"] = bad.get("does not parse", 0) + 1
            continue
        n_sensors = max(n_sensors, len(v["sensors"])) if topic.endswith("/all/pressure") else n_sensors
        upgraded += int(topic.endswith("/estimate") and enc.endswith(".Estimate.v2"))


    # Times: the board's clock since the trial's first sample. A new epoch (a board reset) restarts
    # that clock; it is joined on where the previous epoch ended plus the host clock's gap.
    base: dict[int, float] = {}
    prev = None
    for row in p_rows:
        ep = row["epoch"]
        if ep not in base:
            if prev is None:
                base[ep] = -row["device_us"] * 1e-6
            else:
                gap = max(0.0, row["host_s"] - prev["host_s"])
                base[ep] = prev["device_us"] * 1e-6 + base[prev["epoch"]] + gap - row["device_us"] * 1e-6
        prev = row
    first_ep = p_rows[0]["epoch"] if p_rows else None
    if not base and events:
        first_ep, base[None] = None, -events[0][0] * 1e-6

    def t_of(ep, device_us):
        b = base.get(ep, base.get(first_ep))
        return float("nan") if b is None else device_us * 1e-6 + b

    for row in p_rows:
        row["t_s"] = t_of(row["epoch"], row["device_us"])
    for row in r_rows:
        row["t_s"] = t_of(row["epoch"], row["device_us"])
    at = {(r["epoch"], r["seq"]): r["t_s"] for r in p_rows}
    for row in e_rows:  # an estimate's time is its sample's
        row["t_s"] = at.get((row["epoch"], row["seq"]), float("nan"))
    timed_events = [(t_of(ep if ep is not None else first_ep, d), ev) for d, ep, _, ev in events]

    sensors = [f"{c}{i}" for i in range(n_sensors) for c in ("p", "raw", "temp", "fault")]
    p_names = list(PRESSURE_COLUMNS) + sorted(sensors, key=lambda s: (s.rstrip("0123456789"), s))
    for row in p_rows:  # a sample with fewer sensors than the rest: missing values are NaN
        for n in sensors:
            row.setdefault(n, float("nan"))
    return Trial(robot=robot, t0_ns=t0 or 0, metadata=metadata,
                 pressure=_columns(p_rows, p_names, numpy),
                 range=_columns(r_rows, list(RANGE_COLUMNS), numpy),
                 estimates=_columns(e_rows, list(ESTIMATE_COLUMNS), numpy),
                 events=timed_events, status=status, other=other, upgraded_estimates=upgraded,
                 skipped_channels=skipped, skipped_messages=bad)
