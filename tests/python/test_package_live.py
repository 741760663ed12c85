"""The package against running services: one simulated trial goes through an edge, an estimator and
a storage node while the monitor watches (in this process, and `wakeline-monitor` as its own
process); then the monitor's scoring is checked against an independent scoring of the recorded
trial file, and the notebook example runs against the storage node."""

import csv
import json
import math
import os
import signal
import subprocess
import sys
import types

import pytest

import wakeline
from wakeline import monitor

from conftest import BIN, ROOT, wait_until

ROBOT = "py3"


def _stop(proc, sig=signal.SIGTERM, timeout=30):
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    from conftest import free_port
    d = tmp_path_factory.mktemp("live")
    ep = f"tcp/127.0.0.1:{free_port()}"
    z = ["--mode", "peer", "--no-multicast-scouting"]
    env = dict(os.environ, RUST_LOG="warn")
    procs = []
    try:
        store = subprocess.Popen([str(BIN / "wakeline-storage"), "run", "--dir", str(d / "data"), "--node", "pytest",
                                  "--listen", ep, *z], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        procs.append(store)
        wl = wakeline.connect(ep)
        wl.wait_for_storage("pytest", deadline_s=60)
        est = subprocess.Popen([str(BIN / "wakeline-estimator"), "run", "--connect", ep, *z],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        procs.append(est)
        wait_until(lambda: "wakeline/estimator/alive/estimator" in wl.alive(), 60, "the estimator's liveliness")
        fleet = monitor.Fleet()
        wl.session.declare_subscriber("wakeline/**", fleet.on_sample)
        wl.session.liveliness().declare_subscriber("wakeline/**", fleet.on_alive, history=True)
        mon = subprocess.Popen([sys.executable, "-m", "wakeline.monitor", "--connect", ep, "--plain", "--interval", "0.5",
                                "--csv", str(d / "est.csv"), "--summary-json", str(d / "summary.json")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(mon)
        assert mon.stdout.readline().startswith("wakeline-monitor"), _stop(mon)
        edge = subprocess.run([str(BIN / "wakeline-edge"), "--robot", ROBOT, "--simulate", "--rate", "10",
                               "--repetitions", "1", "--speed", "600", "--seed", "11", "--connect", ep, *z],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=300, env=env)
        assert edge.returncode == 0, edge.stderr
        wait_until(lambda: [t for t in wl.trials(robot=ROBOT) if t.is_trial and t.status == "complete"], 60,
                   "storage to finish the trial")
        # Every estimate is out once the estimator's count stops at the edge's sample count less
        # the windows it could not make; wait until the in-process monitor has seen them all.
        def settled():
            st = next((s for k, s in fleet.services.items() if k.endswith("/status/estimator")), None)
            r = fleet.robots.get(ROBOT)
            return st is not None and r is not None and st.counter("estimates") == r.estimates > 0
        wait_until(settled, 60, "the estimator's last estimate to reach the monitor")
        mon_out, mon_err = _stop(mon, signal.SIGINT, timeout=120)
        yield types.SimpleNamespace(endpoint=ep, dir=d, wl=wl, fleet=fleet, mon_out=mon_out, mon_err=mon_err,
                                    mon_rc=mon.returncode)
        wl.close()
    finally:
        for p in reversed(procs):
            _stop(p)


def _score_file(trial):
    """An independent scoring of the trial file: each estimate against the laser at its own
    (epoch, seq), during passes, |x| <= 120 mm."""
    laser = {(e, s): (x, t) for e, s, x, t in zip(trial.range["epoch"], trial.range["seq"], trial.range["x_mm"],
                                                     trial.range["t_s"])}
    passes, cur = [], None
    for t, ev in trial.events:
        if isinstance(ev.kind, wakeline.schema.PassStart):
            cur = (t, ev.kind.direction)
        elif isinstance(ev.kind, (wakeline.schema.PassEnd, wakeline.schema.Stop)) and cur:
            passes.append((cur[0], t, cur[1]))
            cur = None
    est = trial.estimates
    out = {}
    for i in range(len(est["seq"])):
        k = (est["epoch"][i], est["seq"][i])
        if k not in laser:
            continue
        x, t = laser[k]
        if abs(x) <= 120 and any(a <= t < b for a, b, _ in passes):
            out[k] = est["fused_x_mm"][i] - x
    return out


def test_the_monitor_scores_as_an_independent_reading_of_the_trial_file(recorded):
    info, = [t for t in recorded.wl.trials(robot=ROBOT) if t.is_trial]
    trial = wakeline.read_trial(recorded.wl.fetch(ROBOT, info.name), numpy=False)
    errs = _score_file(trial)
    assert len(errs) > 1000, len(errs)
    r = recorded.fleet.robots[ROBOT]
    # The monitor scored the same windows, give or take those whose sample arrived before its
    # link to the edge was up, or whose pass state it saw a sample later. (An estimate that came
    # before its laser sample waits for it: under load, 161 of 3 988 did, and were lost before.)
    assert abs(r.score.n - len(errs)) <= 0.02 * len(errs), (r.score.n, len(errs), r.unpaired,
                                                            len(r.awaiting), r.estimates)
    rmse_file = math.sqrt(sum(e * e for e in errs.values()) / len(errs))
    rmse_mon = math.sqrt(r.score.se_x / r.score.n)
    assert abs(rmse_mon - rmse_file) <= 0.05 * rmse_file, (rmse_mon, rmse_file)
    # The shipped model tracks x inside the range (9.7 mm measured on this trial); a model that
    # outputs a constant scores about 120/sqrt(3) = 69 mm on x spread evenly over +-120 mm.
    print(f"\nmonitor: {r.score.n} windows, rmse {rmse_mon:.2f} mm; file: {len(errs)} windows, rmse {rmse_file:.2f} mm")
    assert rmse_file < 30.0, rmse_file
    assert r.gaps == 0 and recorded.fleet.malformed == 0


def test_the_monitor_table_csv_and_summary(recorded):
    assert recorded.mon_rc == 0, recorded.mon_err[-2000:]
    out = recorded.mon_out
    assert f"\n{ROBOT} " in out, out[-3000:]
    assert "estimator@estimator [up]" in out and "storage@pytest [up]" in out, out[-3000:]
    summary = json.loads((recorded.dir / "summary.json").read_text())
    s = summary["robots"][ROBOT]
    assert s["estimates"] > 1000 and s["scored"] > 1000 and s["rmse_mm"] < 30.0, s
    with open(recorded.dir / "est.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == monitor.CSV_HEADER
    assert len(rows) == s["estimates"]
    paired = [r for r in rows if r["laser_x_mm"]]
    assert len(paired) >= 0.95 * len(rows)
    assert all(r["robot"] == ROBOT for r in rows)
    seqs = [int(r["seq"]) for r in rows]
    assert seqs == sorted(seqs), "estimates in order"


def test_the_monitor_refuses_bad_arguments():
    for bad in (["--interval", "0"], ["--duration", "nan"], ["--plot", "Bad/Robot"], ["--mode", "router"]):
        run = subprocess.run([sys.executable, "-m", "wakeline.monitor", *bad], capture_output=True, text=True, timeout=60)
        assert run.returncode == 2 and "error" in run.stderr, (bad, run.stderr)


def test_the_notebook_example_runs_against_the_storage_node(recorded, tmp_path):
    run = subprocess.run([sys.executable, str(ROOT / "examples" / "notebook.py"), "--connect", recorded.endpoint,
                          "--robot", ROBOT, "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    out = run.stdout
    assert f"pytest/{ROBOT}/" in out and "complete" in out, out
    assert "over the trial:" in out and "end of pass 0" in out and "end of pass 1" in out, out
    print(out)
    rmse = float(out.split("fused x̂ RMSE ")[-1].split(" mm")[0])
    assert rmse < 30.0, out


# The Rust enums as the ROS 2 messages carry them: `variant` is the index in declaration order.
_VARIANTS = {
    "TrialEventKind": ["Start", "PropellerOn", "PassStart", "PassEnd", "Stop"],
    "TrialSource": ["Testbed", "Guide", "Operator", "Recording"],
    "Direction": ["P", "N"],
}


# JSON names the ROS 2 definitions spell otherwise (docs/ros2.md): `pass` is a Python keyword.
_ROS_NAME = {"pass": "pass_estimate"}


def _same(ros, js, path):
    """`ros` (a rosbags message) holds what `js` (storage's JSON of the message) holds: every
    field, f32 compared as f32, and each enum as its variant index plus that variant's fields."""
    import dataclasses

    import numpy as np
    name = type(ros).__name__.split("__")[-1]
    if name in _VARIANTS:
        tag, inner = (js, {}) if isinstance(js, str) else next(iter(js.items()))
        assert _VARIANTS[name][ros.variant] == tag, (path, ros.variant, tag)
        for k, v in inner.items():
            _same(getattr(ros, k), v, f"{path}.{k}")
        return
    if isinstance(js, dict):
        fields = [f.name for f in dataclasses.fields(ros) if not f.name.startswith("__")]
        assert sorted(_ROS_NAME.get(k, k) for k in js) == sorted(fields), (path, fields, list(js))
        for k, v in js.items():
            _same(getattr(ros, _ROS_NAME.get(k, k)), v, f"{path}.{k}")
    elif isinstance(js, list):
        assert len(ros) == len(js), path
        for i, (a, b) in enumerate(zip(ros, js)):
            _same(a, b, f"{path}[{i}]")
    elif isinstance(js, float) or (isinstance(ros, (float, np.floating)) and isinstance(js, int)):
        assert np.float32(ros) == np.float32(js), (path, ros, js)
    else:
        assert ros == js and type(ros) is type(js), (path, ros, js)


def test_the_trial_as_a_ros2_bag_reads_back_with_rosbags(recorded, tmp_path):
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    info, = [t for t in recorded.wl.trials(robot=ROBOT) if t.is_trial]
    trial_file = tmp_path / "trial.mcap"
    trial_file.write_bytes(recorded.wl.fetch(ROBOT, info.name))
    out = tmp_path / "bag"
    r = subprocess.run([str(BIN / "wakeline-storage"), "export", str(trial_file), "--format", "rosbag2", "--out",
                        str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (out / "metadata.yaml").is_file() and (out / "bag_0.mcap").is_file(), list(out.iterdir())
    # A second export into the same directory is refused, not merged.
    again = subprocess.run([str(BIN / "wakeline-storage"), "export", str(trial_file), "--format", "rosbag2",
                            "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert again.returncode != 0 and "not empty" in again.stderr, again.stderr

    want = {}
    with open(trial_file, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                topic = "/" + channel.topic
                want.setdefault(topic, []).append((message.log_time, schema.name, json.loads(message.data)))
    assert {t.split("/")[-1] for t in want} >= {"pressure", "range", "trial", "estimate"}, list(want)
    assert any("/status/" in t for t in want), list(want)

    got = {}
    with AnyReader([out]) as reader:
        for conn in reader.connections:
            assert conn.msgtype.startswith("wakeline_msgs/msg/"), conn.msgtype
        for conn, t, raw in reader.messages():
            got.setdefault(conn.topic, []).append((t, conn.msgtype, reader.deserialize(raw, conn.msgtype)))
    assert sorted(got) == sorted(want)
    n = 0
    for topic, msgs in want.items():
        assert len(got[topic]) == len(msgs), topic
        for (t, schema, js), (t2, ty, ros) in zip(msgs, got[topic]):
            assert t2 == t and ty == "wakeline_msgs/msg/" + schema.removeprefix("wakeline."), (topic, t, ty)
            _same(ros, js, topic)
            n += 1
    assert n > 3000, n
