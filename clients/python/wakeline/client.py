"""Joining a wakeline network from Python: a zenoh session with the endpoints and modes the
services use, subscriptions that yield ``(robot, message)``, the storage queries, liveliness.

    import wakeline
    with wakeline.connect() as wl:                      # the demo: peer, tcp/127.0.0.1:17447
        for robot, msg in wl.subscribe(wakeline.keys.ALL_ESTIMATES, timeout=10):
            print(robot, msg.fused.x_mm)

The demo's edge listens on ``tcp/127.0.0.1:17447`` and every other service connects to it as a
peer; in a lab the services are clients of a router (``connect(endpoint, mode="client")``, or a
client config made by ``deploy/tls/make-lab``, ``clients/<identity>.json5``, with ``config_file=``).
"""

from __future__ import annotations

import json
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Iterator, Sequence

import zenoh

from . import keys, schema

#: Where ``wakeline demo`` (``./run-demo``) listens: its edge, in peer mode.
DEMO_ENDPOINT = "tcp/127.0.0.1:17447"


def config(connect: str | Sequence[str] | None = DEMO_ENDPOINT, *, mode: str = "peer",
           listen: str | Sequence[str] | None = None, multicast: bool = False,
           config_file: str | None = None) -> zenoh.Config:
    """The zenoh configuration the services' ``--mode --connect --listen --no-multicast-scouting
    --config`` flags build."""
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"mode {mode!r}: use peer, client or router")
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    for what, eps in (("connect", connect), ("listen", listen)):
        if eps:
            eps = [eps] if isinstance(eps, str) else list(eps)
            conf.insert_json5(f"{what}/endpoints", json.dumps(eps))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    return conf


def connect(endpoint: str | Sequence[str] | None = DEMO_ENDPOINT, *, mode: str = "peer",
            listen: str | Sequence[str] | None = None, multicast: bool = False,
            config_file: str | None = None) -> "Client":
    """Opens a zenoh session on the wakeline network (default: the demo's)."""
    return Client(zenoh.open(config(endpoint, mode=mode, listen=listen, multicast=multicast,
                                    config_file=config_file)))


@dataclass
class TrialInfo:
    """One entry of a storage node's trial index."""
    node: str
    robot: str
    name: str
    is_trial: bool
    status: str
    start_ns: int
    end_ns: int
    messages: int
    file: str
    config: dict | None
    channels: list[dict] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)
    error: str | None = None

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) * 1e-9


class StorageError(RuntimeError):
    """A storage query failed (no node answered, or the node replied with an error)."""


class Subscription:
    """An iterator of ``(robot, message)`` for every wakeline message on a key expression.

    Samples that do not decode (another type or version, a malformed payload) or whose key is not a
    robot key are never yielded: they are counted in :attr:`malformed` (the last error kept in
    :attr:`last_error`). Up to ``capacity`` messages wait; beyond, the oldest are dropped and
    counted in :attr:`dropped`. ``raw=True`` yields ``(key, encoding, bytes)`` instead."""

    def __init__(self, session: zenoh.Session, key_expr: str, capacity: int, timeout: float | None,
                 raw: bool = False):
        self._q: queue.Queue = queue.Queue(maxsize=capacity)
        self.timeout = timeout
        self.received = 0
        self.malformed = 0
        self.dropped = 0
        self.last_error: str | None = None
        self._lock = threading.Lock()
        self._raw = raw
        self._sub = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if self._raw:
            item: Any = (key, str(sample.encoding), sample.payload.to_bytes())
        else:
            try:
                r, _, _ = keys.parse_robot_key(key)
                item = (r, schema.decode_sample(str(sample.encoding), sample.payload.to_bytes()))
            except (schema.DecodeError, keys.KeyError_) as e:
                with self._lock:
                    self.malformed += 1
                    self.last_error = f"{key}: {e}"
                return
        with self._lock:
            self.received += 1
        while True:
            try:
                self._q.put_nowait(item)
                return
            except queue.Full:
                try:
                    self._q.get_nowait()
                    with self._lock:
                        self.dropped += 1
                except queue.Empty:
                    pass

    def get(self, timeout: float | None = None):
        """The next message; ``queue.Empty`` after ``timeout`` seconds (None: wait forever)."""
        return self._q.get(timeout=timeout)

    def __iter__(self) -> Iterator:
        """Yields messages until none has arrived for ``timeout`` seconds (None: forever)."""
        while True:
            try:
                yield self._q.get(timeout=self.timeout)
            except queue.Empty:
                return

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Client:
    """A zenoh session on the wakeline network."""

    def __init__(self, session: zenoh.Session):
        self.session = session

    def subscribe(self, key_expr: str = keys.EVERYTHING, *, timeout: float | None = None,
                  capacity: int = 100_000, raw: bool = False) -> Subscription:
        return Subscription(self.session, key_expr, capacity, timeout, raw)

    def alive(self, key_expr: str = "wakeline/*/alive/*", timeout: float = 2.0) -> list[str]:
        """The liveliness tokens present now (``wakeline/<robot>/alive/<service>`` ...)."""
        return sorted(str(r.ok.key_expr) for r in self.session.liveliness().get(key_expr, timeout=timeout)
                      if r.ok is not None)

    def trials(self, node: str = "*", robot: str | None = None, timeout: float = 10.0) -> list[TrialInfo]:
        """Every trial the storage node(s) hold (``node="*"``: every node answers); StorageError
        when no node answers within ``timeout`` seconds (an empty list means a node holds none)."""
        out, errors, answered = [], [], 0
        for reply in self.session.get(keys.storage_index(node, robot), timeout=timeout):
            answered += 1
            if reply.ok is None:
                errors.append(reply.err.payload.to_bytes().decode("utf-8", "replace"))
                continue
            key = str(reply.ok.key_expr)  # wakeline/storage/<node>/trials/index
            from_node = key.split("/")[2] if key.count("/") >= 4 else "?"
            try:
                entries = json.loads(reply.ok.payload.to_bytes())
            except ValueError as e:
                raise StorageError(f"{key}: the index is not JSON: {e}") from None
            for e in entries:
                out.append(TrialInfo(
                    node=from_node, robot=e["robot"], name=e["name"], is_trial=e["is_trial"],
                    status=e["status"], start_ns=e["start_ns"], end_ns=e["end_ns"],
                    messages=e["messages"], file=e["file"], config=e.get("config"),
                    channels=e.get("channels", []), metadata=e.get("metadata", {}), error=e.get("error")))
        if not answered:
            raise StorageError(f"no storage node {node!r} answered within {timeout} s")
        if not out and errors:
            raise StorageError("; ".join(errors))
        return sorted(out, key=lambda t: (t.node, t.robot, t.start_ns))

    def wait_for_storage(self, node: str = "*", deadline_s: float = 30.0) -> None:
        """Waits until a storage node answers its index query (start-up), or StorageError."""
        end = time.monotonic() + deadline_s
        while True:
            try:
                self.trials(node, timeout=2.0)
                return
            except StorageError:
                if time.monotonic() > end:
                    raise StorageError(f"no storage node {node!r} answered within {deadline_s} s") from None
            time.sleep(0.2)

    def fetch(self, robot: str, trial: str, node: str = "*", timeout: float = 60.0) -> bytes:
        """The MCAP bytes of one trial (read them with :func:`wakeline.read_trial`)."""
        errors = []
        for reply in self.session.get(keys.storage_trial(robot, trial, node), timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            errors.append(reply.err.payload.to_bytes().decode("utf-8", "replace"))
        raise StorageError("; ".join(errors) or f"no storage node has {robot}/{trial}")

    def close(self) -> None:
        self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
