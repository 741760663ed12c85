"""`wakeline view` as a Foxglove client sees it: the `foxglove.websocket.v1` handshake, serverInfo,
channels advertised with JSON Schemas as keys come alive, subscribe / unsubscribe, binary
messageData frames, and every message valid against its channel's advertised schema. Also the
page on the same port, and a client that does not speak the protocol."""

import json
import signal
import struct
import subprocess
import time
import urllib.request

import jsonschema
from websockets.sync.client import connect

from conftest import BIN, free_port, wait_until

PROTO = "foxglove.websocket.v1"


def _recv_until(ws, cond, deadline_s, what):
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        try:
            m = ws.recv(timeout=max(0.05, end - time.monotonic()))
        except TimeoutError:
            break
        if cond(m):
            return m
    raise AssertionError(f"timed out waiting for {what}")


def test_view_serves_live_keys_over_the_foxglove_protocol(endpoint):
    port = free_port()
    view = subprocess.Popen([str(BIN / "wakeline"), "view", "--port", str(port), "--listen", endpoint, "--mode", "peer",
                             "--no-multicast-scouting"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    edge = None
    try:
        assert "Foxglove WebSocket" in view.stdout.readline()
        # The page is served on the same port.
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10).read().decode()
        assert PROTO in page and "<canvas" in page
        with connect(f"ws://127.0.0.1:{port}/", subprotocols=[PROTO], open_timeout=10) as ws:
            assert ws.subprotocol == PROTO
            info = json.loads(ws.recv(timeout=10))
            assert info["op"] == "serverInfo" and info["name"] == "wakeline view", info
            first = json.loads(ws.recv(timeout=10))
            assert first == {"op": "advertise", "channels": []}, first
            edge = subprocess.Popen(
                [str(BIN / "wakeline-edge"), "--robot", "pyv", "--simulate", "--rate", "5", "--repetitions", "1",
                 "--speed", "800", "--mode", "peer", "--connect", endpoint, "--no-multicast-scouting"],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            channels = {}

            def advertised(m):
                if isinstance(m, str):
                    op = json.loads(m)
                    if op["op"] == "advertise":
                        for c in op["channels"]:
                            channels[c["id"]] = c
                return {"wakeline/pyv/all/pressure", "wakeline/pyv/all/range"} <= {c["topic"] for c in channels.values()}
            _recv_until(ws, advertised, 60, "the pressure and range channels")
            for c in channels.values():
                assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema", c
                json.loads(c["schema"])
            by_topic = {c["topic"]: c for c in channels.values()}
            p, r = by_topic["wakeline/pyv/all/pressure"], by_topic["wakeline/pyv/all/range"]
            assert p["schemaName"] == "wakeline.PressureSample" and r["schemaName"] == "wakeline.RangeSample"
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 10, "channelId": p["id"]},
                                                                      {"id": 11, "channelId": r["id"]}]}))
            validators = {10: jsonschema.Draft202012Validator(json.loads(p["schema"])),
                          11: jsonschema.Draft202012Validator(json.loads(r["schema"]))}
            got = {10: [], 11: []}

            def data(m):
                if isinstance(m, bytes):
                    op, sub, t = struct.unpack_from("<BIQ", m)
                    assert op == 1 and sub in got, (op, sub)
                    msg = json.loads(m[13:])
                    validators[sub].validate(msg)
                    assert t == msg["host_time_ns"], "the frame's time is the message's host time"
                    got[sub].append(msg)
                return min(len(v) for v in got.values()) >= 100
            _recv_until(ws, data, 60, "100 samples on each subscription")
            assert all(len(m["sensors"]) == 3 for m in got[10])
            seqs = [m["seq"] for m in got[11]]
            assert seqs == sorted(seqs), "in order"
            # Unsubscribed: no more frames for 10, still frames for 11.
            ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [10]}))
            # What was in flight before the server read the unsubscribe: half a second of it.
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                try:
                    ws.recv(timeout=0.05)
                except TimeoutError:
                    pass
            after = []

            def only_range(m):
                if isinstance(m, bytes):
                    after.append(struct.unpack_from("<BI", m)[1])
                return len(after) >= 20
            _recv_until(ws, only_range, 30, "range frames after the unsubscribe")
            assert set(after) == {11}, set(after)
            # A channel that does not exist is answered with a status, not silence.
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 12, "channelId": 9999}]}))
            status = _recv_until(ws, lambda m: isinstance(m, str) and json.loads(m)["op"] == "status", 10, "a status")
            assert "9999" in json.loads(status)["message"]
        # A client that does not offer the subprotocol is told so.
        with connect(f"ws://127.0.0.1:{port}/", open_timeout=10) as ws:
            assert PROTO in json.loads(ws.recv(timeout=10))["message"]
    finally:
        if edge is not None:
            edge.kill()
            edge.wait()
        view.send_signal(signal.SIGINT)
        out, err = view.communicate(timeout=30)
    assert view.returncode == 0, err
    assert ", 0 refused," in out, out


def test_the_page_plots_live_estimates_in_headless_chromium(endpoint, tmp_path):
    """The page `wakeline view` serves, in headless Chromium (tools/view-screenshot drives it over
    the DevTools protocol), plots x̂ against the laser while a trial runs: points arrive, both
    lines are drawn, and the picture moves between two screenshots 2 s apart."""
    import os
    import shutil
    import sys

    import pytest

    from conftest import ROOT
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("Chromium is not installed (apt-get install chromium; .ci/run installs it)")
    z = ["--mode", "peer", "--no-multicast-scouting"]
    env = dict(os.environ, RUST_LOG="warn")
    port = free_port()
    procs = []
    try:
        est = subprocess.Popen([str(BIN / "wakeline-estimator"), "run", "--listen", endpoint, *z],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        procs.append(est)
        view = subprocess.Popen([str(BIN / "wakeline"), "view", "--port", str(port), "--connect", endpoint, *z],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        procs.append(view)
        assert "Foxglove WebSocket" in view.stdout.readline()
        edge = subprocess.Popen([str(BIN / "wakeline-edge"), "--robot", "pyc", "--simulate", "--rate", "4",
                                 "--repetitions", "1", "--speed", "800", "--connect", endpoint, *z],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        procs.append(edge)
        out = tmp_path / "view.png"
        shot = subprocess.run([sys.executable, str(ROOT / "tools" / "view-screenshot"), f"http://127.0.0.1:{port}/",
                               str(out), "--wait", "8", "--chromium", chromium],
                              capture_output=True, text=True, timeout=180)
        assert shot.returncode == 0, shot.stderr
        r = json.loads(shot.stdout)
        a, b = r["first"]["robots"].get("pyc"), r["second"]["robots"].get("pyc")
        assert a and b, r
        assert b["points"] > a["points"] > 50, r
        assert b["blue_px"] > 200 and b["red_px"] > 200, r
        assert b["pass"].startswith("pass "), r
        assert r["changed"], "the plot did not move in 2 s"
        assert out.stat().st_size > 10_000
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def test_topic_list_echo_hz_and_info_on_a_live_edge(endpoint):
    """`wakeline topic` against a simulated edge: the keys with their types and rates, decoded
    samples (and a sample of the wrong type refused, not decoded), rates, and what a key is."""
    import zenoh

    z = ["--mode", "peer", "--no-multicast-scouting", "--connect", endpoint]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    edge = None
    with zenoh.open(conf) as session:
        try:
            edge = subprocess.Popen(
                [str(BIN / "wakeline-edge"), "--robot", "pyt", "--simulate", "--rate", "2", "--repetitions", "1",
                 "--speed", "800", *z], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            topic = lambda *a: subprocess.run([str(BIN / "wakeline"), "topic", *a, *z], capture_output=True,  # noqa: E731
                                              text=True, timeout=120)
            listed = topic("list", "wakeline/pyt/**", "--for", "3")
            assert listed.returncode == 0, listed.stderr
            rows = {line.split()[0]: line.split() for line in listed.stdout.splitlines()[1:]}
            assert rows["wakeline/pyt/all/pressure"][1] == "PressureSample", listed.stdout
            assert float(rows["wakeline/pyt/all/pressure"][2]) > 0 and int(rows["wakeline/pyt/all/pressure"][3]) > 10
            assert rows["wakeline/pyt/alive/edge"][1] == "liveliness", listed.stdout

            # A RangeSample's encoding on the pressure key: echo refuses it and decodes the rest.
            def forge():
                time.sleep(1.5)
                session.put("wakeline/pyt/all/pressure", b"\x00" * 8,
                            encoding="application/octet-stream;wakeline.RangeSample.v1")
            import threading
            threading.Thread(target=forge, daemon=True).start()
            echoed = topic("echo", "wakeline/pyt/all/pressure", "--json", "--duration", "3")
            assert echoed.returncode == 0, echoed.stderr
            lines = [json.loads(x) for x in echoed.stdout.splitlines()]
            good = [x for x in lines if "message" in x]
            bad = [x for x in lines if "refused" in x]
            assert len(good) > 10 and all(x["type"] == "PressureSample" and len(x["message"]["sensors"]) == 3
                                          for x in good)
            assert len(bad) == 1 and "RangeSample" in bad[0]["refused"], bad

            hz = topic("hz", "wakeline/pyt/all/pressure", "--every", "1", "--duration", "2")
            assert hz.returncode == 0, hz.stderr
            assert "average rate" in hz.stdout and "window" in hz.stdout, hz.stdout

            info = topic("info", "wakeline/pyt/all/pressure", "--for", "2")
            assert info.returncode == 0, info.stderr
            assert "type:     PressureSample v2" in info.stdout and "published by  edge" in info.stdout, info.stdout
            assert "alive:    wakeline/pyt/alive/edge" in info.stdout, info.stdout
            # A pattern is not one key; a key outside the keyspace is named as such.
            assert topic("info", "wakeline/*/all/pressure").returncode != 0
            outside = topic("info", "elsewhere/x")
            assert outside.returncode != 0 and "not a key of the wakeline keyspace" in outside.stderr, outside.stderr
        finally:
            if edge is not None:
                edge.kill()
                edge.wait()
