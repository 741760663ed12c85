"""``wakeline-monitor``: a live table of every robot on a wakeline network.

Per robot: pressure rate, sequence gaps, the trial and pass, the laser's x, the latest fused x̂,
speed and direction with their probabilities, the per-pass speed, the age of the last estimate,
liveliness of its edge; the running error of x̂ against the laser and the per-pass speed and
direction accuracy, each estimate paired with the range sample of the same ``(epoch, seq)``
(never by arrival). Below, every other service (estimators, storage) with its liveliness and
status counters.

    wakeline-monitor                                  # the demo (peer, tcp/127.0.0.1:17447)
    wakeline-monitor --connect tcp/router:7447 --mode client
    wakeline-monitor --plot follower                  # live matplotlib window for one robot
    wakeline-monitor --csv estimates.csv --duration 60
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import math
import shutil
import signal
import sys
import textwrap
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from . import __version__, client, keys, schema

TRUTH_HISTORY = 8192
#: Estimates held per robot until the laser sample they were made at arrives: an estimate can
#: overtake its own laser sample (they come from different publishers), most often under load.
AWAIT_TRUTH = 1024
#: Seconds a CSV row may wait for its laser sample (an estimate that came first) before it is
#: written without it.
CSV_WAIT_S = 2.0
#: Estimates are scored where the laser's |x| is within the labels' range.
SCORE_RANGE_MM = 120.0


@dataclass
class Score:
    n: int = 0
    se_x: float = 0.0
    speed_ok: int = 0
    dir_ok: int = 0
    #: The same estimates' single-window and fused parts (what ``eval`` scores per window).
    single_se_x: float = 0.0
    single_speed_ok: int = 0
    single_dir_ok: int = 0
    fused_speed_ok: int = 0
    fused_dir_ok: int = 0

    def text(self) -> str:
        if not self.n:
            return "-"
        return (f"rmse {math.sqrt(self.se_x / self.n):5.1f} mm  v {100 * self.speed_ok / self.n:3.0f}%"
                f"  d {100 * self.dir_ok / self.n:3.0f}%")


@dataclass
class Robot:
    name: str
    samples: int = 0
    arrivals: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2000))
    gaps: int = 0
    last: tuple[int, int] | None = None
    pressures: list[float] = field(default_factory=list)
    baseline_ready: bool = False
    x_mm: float | None = None
    trial: str = ""
    phase: str = ""
    speed_mm_min: float | None = None
    direction: schema.Direction | None = None
    truth: collections.OrderedDict = field(default_factory=collections.OrderedDict)
    estimate: schema.Estimate | None = None
    estimate_at: float | None = None
    estimates: int = 0
    #: Estimates whose laser sample never came while they were held (see AWAIT_TRUTH).
    unpaired: int = 0
    #: Estimates that came before their laser sample, by (epoch, seq), scored when it comes.
    awaiting: collections.OrderedDict = field(default_factory=collections.OrderedDict)
    score: Score = field(default_factory=Score)
    edge_status: schema.ServiceStatus | None = None
    history: collections.deque | None = None  # (t, p..., laser x, x̂) for --plot

    def rate(self, now: float, span: float = 2.0) -> float:
        while self.arrivals and now - self.arrivals[0] > span:
            self.arrivals.popleft()
        return len(self.arrivals) / span


def _counters(st: schema.ServiceStatus) -> str:
    """The counters that are not zero (a zero counter says nothing went wrong)."""
    return " ".join(f"{c.name} {c.value}" for c in st.counters if c.value) or "all counters 0"


def _printable(text: str) -> str:
    """``text`` with every control character (terminal escape sequences) shown escaped."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _wrap(text: str, indent: int) -> list[str]:
    width = max(60, shutil.get_terminal_size((160, 40)).columns)
    return textwrap.wrap(text, width=width, initial_indent=" " * indent, subsequent_indent=" " * (indent + 2))


class Fleet:
    """What the monitor knows, updated from zenoh callbacks (thread-safe)."""

    def __init__(self, csv_writer=None, history_for: str | None = None):
        self.lock = threading.Lock()
        self.robots: dict[str, Robot] = {}
        self.services: dict[str, schema.ServiceStatus] = {}
        self.alive: set[str] = set()
        self.messages = 0
        self.malformed = 0
        #: Messages refused for their key: another type than the key's, or a wildcard key.
        self.refused: dict[str, int] = {}
        self.last_error = ""
        self.started = time.monotonic()
        self.csv = csv_writer
        #: CSV rows in arrival order, each [row, robot, (epoch, seq), waiting for its laser
        #: sample, monotonic time]; written from the front as soon as the front's laser x is
        #: known, or known lost, or CSV_WAIT_S passed (rows stay in estimate order).
        self._csv_rows: collections.deque = collections.deque()
        self.history_for = history_for

    def robot(self, name: str) -> Robot:
        r = self.robots.get(name)
        if r is None:
            r = self.robots[name] = Robot(name)
            if name == self.history_for:
                r.history = collections.deque(maxlen=3000)
        return r

    # -- ingest --------------------------------------------------------------------------------

    def on_sample(self, sample) -> None:
        self.ingest(str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes())

    def ingest(self, key: str, encoding: str, payload: bytes) -> None:
        now = time.monotonic()
        try:
            msg = schema.decode_sample(encoding, payload)
        except schema.DecodeError as e:
            with self.lock:
                self.malformed += 1
                self.last_error = f"{key}: {e}"
            return
        self.take(key, msg, now)

    def take(self, key: str, msg: Any, now: float) -> None:
        """Updates the view with one decoded message heard on `key` (refused unless it is the
        key's own type: the payload's type never decides what a message is)."""
        with self.lock:
            self.messages += 1
            want = keys.type_of_key(key)
            if want is None or type(msg).NAME != want:
                why = ("a wildcard key" if ("*" in key or "$" in key)
                       else f"a {type(msg).NAME} on a {want or 'untyped'} key")
                self.refused[why] = self.refused.get(why, 0) + 1
                self.last_error = f"{key}: {why}"
                return
            if isinstance(msg, schema.ServiceStatus) and (key.startswith("wakeline/storage/")
                                                          or msg.service != "edge"):
                self.services[key] = msg
                return
            try:
                name, topic, _ = keys.parse_robot_key(key)
            except keys.KeyError_ as e:
                self.malformed += 1
                self.last_error = str(e)
                return
            r = self.robot(name)
            if isinstance(msg, schema.PressureSample):
                if r.last is not None and (msg.epoch, msg.seq) != (r.last[0], r.last[1] + 1):
                    r.gaps += 1
                r.last = (msg.epoch, msg.seq)
                r.samples += 1
                r.arrivals.append(now)
                r.pressures = [s.debiased_pa if s.is_good() else float("nan") for s in msg.sensors]
                r.baseline_ready = msg.baseline_ready
                if r.history is not None:
                    r.history.append((now, *r.pressures[:3], r.x_mm, r.estimate.fused.x_mm if r.estimate else None))
            elif isinstance(msg, schema.RangeSample):
                r.x_mm = msg.x_mm
                truth = (msg.x_mm, r.speed_mm_min, r.direction)
                r.truth[(msg.epoch, msg.seq)] = truth
                while len(r.truth) > TRUTH_HISTORY:
                    r.truth.popitem(last=False)
                early = r.awaiting.pop((msg.epoch, msg.seq), None)
                if early is not None:
                    self._score(r, early, truth)
                self._csv_truth(r.name, (msg.epoch, msg.seq), msg.x_mm, now)
            elif isinstance(msg, schema.TrialEvent):
                self._event(r, msg)
            elif isinstance(msg, schema.Estimate):
                if msg.robot != name:  # an estimate for another robot than its key names
                    self.malformed += 1
                    self.last_error = f"{key}: estimate names robot {msg.robot!r}"
                    return
                self._estimate(r, msg, now)
            elif isinstance(msg, schema.ServiceStatus):
                r.edge_status = msg

    def _event(self, r: Robot, e: schema.TrialEvent) -> None:
        r.trial = e.trial_id
        r.speed_mm_min = e.config.speed_mm_min
        k = e.kind
        r.direction = k.direction if isinstance(k, schema.PassStart) else None
        if isinstance(k, schema.Start):
            r.phase = "still water"
        elif isinstance(k, schema.PropellerOn):
            r.phase = "propeller on"
        elif isinstance(k, schema.PassStart):
            r.phase = f"pass {k.index} {k.direction.value}"
        elif isinstance(k, schema.PassEnd):
            r.phase = f"dwell after pass {k.index}"
        elif isinstance(k, schema.Stop):
            r.phase = "done" if k.completed else f"aborted: {k.reason}"

    def _estimate(self, r: Robot, e: schema.Estimate, now: float) -> None:
        r.estimates += 1
        r.estimate, r.estimate_at = e, now
        truth = r.truth.get((e.epoch, e.seq))
        if truth is None and r.truth and (e.epoch, e.seq) < next(reversed(r.truth)):
            # Older than the newest laser sample: samples come in order, so its own was lost.
            r.unpaired += 1
        elif truth is None:
            r.awaiting[(e.epoch, e.seq)] = e
            while len(r.awaiting) > AWAIT_TRUTH:
                lost, _ = r.awaiting.popitem(last=False)
                r.unpaired += 1
                self._csv_truth(r.name, lost, None, now)
        else:
            self._score(r, e, truth)
        if self.csv is not None:
            classes = e.speed_classes_mm_min or [float("nan")]
            row = [
                f"{time.time():.3f}", r.name, e.epoch, e.seq, e.model_id,
                f"{e.fused.x_mm:.2f}", f"{classes[schema.argmax(e.fused.speed_probs)]:.0f}",
                f"{e.fused.direction_probs[0]:.4f}", e.pass_.index,
                f"{classes[schema.argmax(e.pass_.speed_probs)]:.0f}", f"{max(e.pass_.speed_probs, default=0):.4f}",
                f"{e.pass_.direction_probs[0]:.4f}", int(e.x_reliable),
                "" if truth is None else f"{truth[0]:.2f}", e.latency_us]
            waiting = truth is None and (e.epoch, e.seq) in r.awaiting
            self._csv_rows.append([row, r.name, (e.epoch, e.seq), waiting, now])
            self._csv_write(now)

    def _csv_truth(self, robot: str, key: tuple, x_mm: float | None, now: float) -> None:
        """A laser sample of `robot` at `key` came (x_mm), or was given up (None): the rows
        waiting for it take its x; rows of that robot waiting for an earlier one lost theirs
        (samples come in order)."""
        if self.csv is None or not self._csv_rows:
            return
        for entry in self._csv_rows:
            if entry[3] and entry[1] == robot and entry[2] <= key:
                if entry[2] == key and x_mm is not None:
                    entry[0][13] = f"{x_mm:.2f}"
                entry[3] = False
        self._csv_write(now)

    def _csv_write(self, now: float, everything: bool = False) -> None:
        """Writes the rows from the front that wait for nothing (or waited CSV_WAIT_S)."""
        q = self._csv_rows
        while q and (everything or not q[0][3] or now - q[0][4] > CSV_WAIT_S):
            self.csv.writerow(q.popleft()[0])

    def close_csv(self) -> None:
        """Writes every row still held and stops logging (call under the lock)."""
        if self.csv is not None:
            self._csv_write(time.monotonic(), everything=True)
        self.csv = None

    @staticmethod
    def _score(r: Robot, e: schema.Estimate, truth: tuple) -> None:
        """Scores an estimate against the laser at its own sample, during passes, |x| within range."""
        x, v, d = truth
        if v is not None and d is not None and abs(x) <= SCORE_RANGE_MM:
            s = r.score
            s.n += 1
            s.se_x += (e.fused.x_mm - x) ** 2
            classes = e.speed_classes_mm_min
            # A pass without a track yet has no speed (its probabilities are uniform).
            s.speed_ok += (bool(classes) and e.pass_.span_s > 0
                           and abs(classes[schema.argmax(e.pass_.speed_probs)] - v) < 1.0)
            s.dir_ok += schema.argmax(e.pass_.direction_probs) == d.index

            def speed_right(probs) -> bool:
                return bool(classes) and abs(classes[schema.argmax(probs)] - v) < 1.0

            s.single_se_x += (e.single.x_mm - x) ** 2
            s.single_speed_ok += speed_right(e.single.speed_probs)
            s.single_dir_ok += schema.argmax(e.single.direction_probs) == d.index
            s.fused_speed_ok += speed_right(e.fused.speed_probs)
            s.fused_dir_ok += schema.argmax(e.fused.direction_probs) == d.index

    def on_alive(self, sample) -> None:
        key = str(sample.key_expr)
        with self.lock:
            if sample.kind == _DELETE:
                self.alive.discard(key)
            else:
                self.alive.add(key)

    # -- output --------------------------------------------------------------------------------

    def render(self, header: str) -> str:
        now = time.monotonic()
        with self.lock:
            up = now - self.started
            refused = sum(self.refused.values())
            lines = [f"{header}   up {up:5.0f} s   messages {self.messages}   malformed {self.malformed}"
                     f"   refused {refused}"]
            if self.last_error:
                lines.append(f"  last refused: {self.last_error[:110]}")
            lines.append("")
            lines.append(f"{'robot':<12} {'edge':<5} {'rate/s':>6} {'gaps':>4}  {'trial / phase':<30} "
                         f"{'laser x':>7} {'x̂':>7}  {'v̂ (p)':<11} {'d̂ (p)':<9} {'pass v̂ (span)':<15} "
                         f"{'age':>5}  score vs laser (pass v, d)")
            for name in sorted(self.robots):
                r = self.robots[name]
                edge = "up" if keys.alive(name, "edge") in self.alive else "-"
                e = r.estimate
                if e is not None:
                    cl = e.speed_classes_mm_min or [float("nan")]
                    i, j = schema.argmax(e.fused.speed_probs), schema.argmax(e.fused.direction_probs)
                    pi = schema.argmax(e.pass_.speed_probs)
                    # Probabilities and classes of other lengths than each other's (a model
                    # with other labels, a damaged estimate) show as "?", never raise.
                    cls = lambda k: f"{cl[k]:.0f}" if k < len(cl) else "?"  # noqa: E731
                    xh = f"{e.fused.x_mm:+7.1f}" + ("" if e.x_reliable else "?")
                    v = (f"{cls(i)} ({e.fused.speed_probs[i]:.2f})" if e.fused.speed_probs else "-")
                    d = (f"{'PN'[j] if j < 2 else '?'} ({e.fused.direction_probs[j]:.2f})"
                         if e.fused.direction_probs else "-")
                    pv = (f"{cls(pi)} ({e.pass_.span_s:4.1f} s)" if e.pass_.span_s > 0 else "-")
                    age = f"{now - r.estimate_at:5.1f}"
                else:
                    xh, v, d, pv, age = "-", "-", "-", "-", "-"
                trial = f"{r.trial[-14:]} {r.phase}".strip() or "-"
                lx = f"{r.x_mm:+7.1f}" if r.x_mm is not None else "-"
                lines.append(f"{name:<12} {edge:<5} {r.rate(now):6.1f} {r.gaps:4d}  {trial[:30]:<30} "
                             f"{lx:>7} {xh:>7}  {v:<11} {d:<9} {pv:<15} {age:>5}  {r.score.text()}")
                if r.edge_status is not None:
                    lines.extend(_wrap(f"edge {r.edge_status.state}: {_counters(r.edge_status)}", 13))
            if not self.robots:
                lines.append("(no robot yet)")
            lines.append("")
            for key in sorted(self.services):
                st = self.services[key]
                alive_key = key.replace("/status", "/alive", 1) if key.startswith("wakeline/storage/") \
                    else key.replace("/status/", "/alive/", 1)
                live = "up" if alive_key in self.alive else "-"
                lines.extend(_wrap(f"{st.service}@{st.node} [{live}] {st.state}: {_counters(st)}", 0))
        # Strings from the network (trial ids, states, reasons) never reach the terminal raw.
        return "\n".join(_printable(line) for line in lines)

    def summary(self) -> dict[str, Any]:
        with self.lock:
            return {
                "seconds": time.monotonic() - self.started, "messages": self.messages,
                "malformed": self.malformed, "refused": dict(self.refused),
                "robots": {n: {"samples": r.samples, "gaps": r.gaps, "estimates": r.estimates,
                               "unpaired": r.unpaired + len(r.awaiting), "scored": r.score.n,
                               "rmse_mm": math.sqrt(r.score.se_x / r.score.n) if r.score.n else None,
                               "pass_speed_acc": r.score.speed_ok / r.score.n if r.score.n else None,
                               "pass_dir_acc": r.score.dir_ok / r.score.n if r.score.n else None,
                               **_parts(r.score)}
                           for n, r in self.robots.items()},
            }


def _parts(s: Score) -> dict[str, Any]:
    """The single-window and fused scores of the same estimates (none before the first)."""
    if not s.n:
        return {k: None for k in ("single_rmse_mm", "single_speed_acc", "single_dir_acc",
                                  "fused_speed_acc", "fused_dir_acc")}
    return {"single_rmse_mm": math.sqrt(s.single_se_x / s.n),
            "single_speed_acc": s.single_speed_ok / s.n, "single_dir_acc": s.single_dir_ok / s.n,
            "fused_speed_acc": s.fused_speed_ok / s.n, "fused_dir_acc": s.fused_dir_ok / s.n}


try:
    import zenoh
    _DELETE = zenoh.SampleKind.DELETE
except Exception:  # pragma: no cover - zenoh is a dependency
    _DELETE = None

CSV_HEADER = ["unix_s", "robot", "epoch", "seq", "model_id", "fused_x_mm", "fused_speed_mm_min",
              "fused_p_dir_p", "pass_index", "pass_speed_mm_min", "pass_speed_p", "pass_p_dir_p",
              "x_reliable", "laser_x_mm", "latency_us"]


def _plot(fleet: Fleet, robot: str, stop: threading.Event) -> None:
    try:
        import matplotlib.pyplot as plt
        from matplotlib.animation import FuncAnimation
    except ImportError:
        sys.exit("--plot needs matplotlib: pip install 'wakeline[plot]'")
    fig, (ax_p, ax_x) = plt.subplots(2, 1, sharex=True, figsize=(9, 6))
    fig.canvas.manager.set_window_title(f"wakeline-monitor: {robot}")
    lines_p = [ax_p.plot([], [], label=lab)[0] for lab in ("−45°", "0°", "+45°")]
    ax_p.set_ylabel("debiased pressure, Pa")
    ax_p.legend(loc="upper left")
    line_x, = ax_x.plot([], [], label="laser x", color="k")
    line_e, = ax_x.plot([], [], label="fused x̂", color="tab:red")
    ax_x.set_ylabel("x, mm")
    ax_x.set_xlabel("s")
    ax_x.legend(loc="upper left")

    def update(_):
        with fleet.lock:
            r = fleet.robots.get(robot)
            h = list(r.history) if r is not None and r.history else []
        if not h:
            return [*lines_p, line_x, line_e]
        t0 = h[-1][0]
        t = [row[0] - t0 for row in h]
        for k, ln in enumerate(lines_p):
            ln.set_data(t, [row[1 + k] if len(row) > 1 + k else math.nan for row in h])
        line_x.set_data(t, [row[4] if row[4] is not None else math.nan for row in h])
        line_e.set_data(t, [row[5] if row[5] is not None else math.nan for row in h])
        for ax in (ax_p, ax_x):
            ax.relim()
            ax.autoscale_view()
        return [*lines_p, line_x, line_e]

    _anim = FuncAnimation(fig, update, interval=250, cache_frame_data=False)  # noqa: F841
    plt.show()
    stop.set()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="wakeline-monitor", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 2)[-1])
    ap.add_argument("--connect", action="append", help=f"endpoint (repeatable; default {client.DEMO_ENDPOINT})")
    ap.add_argument("--listen", action="append", help="endpoint to listen on (repeatable)")
    ap.add_argument("--mode", default="peer", choices=["peer", "client"], help="zenoh mode (default peer)")
    ap.add_argument("--multicast-scouting", action="store_true", help="discover peers by multicast")
    ap.add_argument("--config", help="a zenoh JSON5 config file (a lab router's client config)")
    ap.add_argument("--key", default="wakeline/**", help="what to watch (default wakeline/**)")
    ap.add_argument("--interval", type=float, default=1.0, help="refresh period, s")
    ap.add_argument("--duration", type=float, help="exit after this many seconds")
    ap.add_argument("--plot", metavar="ROBOT", help="a live matplotlib window of one robot")
    ap.add_argument("--csv", metavar="FILE", help="log every estimate (with the laser's x at its sample; a row waits up to 2 s for it)")
    ap.add_argument("--summary-json", metavar="FILE", help="on exit, write counts and scores as JSON")
    ap.add_argument("--plain", action="store_true", help="append tables instead of refreshing in place")
    ap.add_argument("--version", action="version", version=f"wakeline {__version__}")
    a = ap.parse_args(argv)
    if a.interval <= 0 or not math.isfinite(a.interval):
        ap.error("--interval must be a positive number of seconds")
    if a.duration is not None and (a.duration <= 0 or not math.isfinite(a.duration)):
        ap.error("--duration must be a positive number of seconds")
    if a.plot:
        try:
            keys.validate_robot(a.plot)
        except keys.KeyError_ as e:
            ap.error(str(e))
    endpoints = a.connect if a.connect else ([client.DEMO_ENDPOINT] if not a.listen else None)
    csv_file = open(a.csv, "w", newline="") if a.csv else None
    writer = csv.writer(csv_file) if csv_file else None
    if writer:
        writer.writerow(CSV_HEADER)
    fleet = Fleet(writer, history_for=a.plot)
    try:
        wl = client.connect(endpoints, mode=a.mode, listen=a.listen, multicast=a.multicast_scouting,
                            config_file=a.config)
    except Exception as e:  # zenoh.ZError: a bad endpoint or config
        print(f"wakeline-monitor: cannot open the zenoh session: {e}", file=sys.stderr)
        return 1
    header = f"wakeline-monitor {a.mode} {' '.join(endpoints or a.listen or [])}"
    stop = threading.Event()
    # SIGINT (Ctrl-C) and SIGTERM end the loop; the counts are written before the session closes.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    subs = [wl.session.declare_subscriber(a.key, fleet.on_sample),
            wl.session.liveliness().declare_subscriber("wakeline/**", fleet.on_alive, history=True)]
    tty = sys.stdout.isatty() and not a.plain
    end = time.monotonic() + a.duration if a.duration else None

    def loop():
        while not stop.is_set():
            if end is not None and time.monotonic() >= end:
                stop.set()
                break
            text = fleet.render(header)
            try:
                sys.stdout.write(("\x1b[H\x1b[2J" + text + "\n") if tty else (text + "\n\n"))
                sys.stdout.flush()
            except BrokenPipeError:  # the reader went away (e.g. `| head`)
                stop.set()
                break
            if csv_file:
                csv_file.flush()
            stop.wait(a.interval)

    if a.plot:
        threading.Thread(target=loop, daemon=True).start()
        _plot(fleet, a.plot, stop)
    else:
        loop()
    stop.set()
    for sub in subs:
        sub.undeclare()
    with fleet.lock:  # no callback is writing the CSV now, nor will one
        fleet.close_csv()
        if csv_file:
            csv_file.close()
    if a.summary_json:
        with open(a.summary_json, "w") as f:
            json.dump(fleet.summary(), f, indent=1)
    wl.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
