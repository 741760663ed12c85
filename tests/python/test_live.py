"""A Python client (eclipse-zenoh) receives and decodes what the edge publishes."""

import os
import pathlib
import subprocess
import threading
import time

import zenoh

import wakeline_schema as ws

BIN = pathlib.Path(os.environ.get("WAKELINE_BIN_DIR", pathlib.Path(__file__).resolve().parents[2] / "target" / "debug"))


def test_python_receives_and_decodes_edge_output():
    port = 21000 + os.getpid() % 2000
    endpoint = f"tcp/127.0.0.1:{port}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    got = {"PressureSample": [], "RangeSample": [], "TrialEvent": [], "ServiceStatus": []}
    errors = []
    lock = threading.Lock()

    def on_sample(sample):
        try:
            name, msg = ws.decode_sample(str(sample.encoding), sample.payload.to_bytes())
            with lock:
                got[name].append(msg)
        except Exception as e:  # noqa: BLE001 - recorded and asserted below
            errors.append(repr(e))

    with zenoh.open(conf) as session:
        session.declare_subscriber("wakeline/py1/**", on_sample)
        edge = subprocess.Popen(
            [str(BIN / "wakeline-edge"), "--robot", "py1", "--simulate", "--rate", "20", "--repetitions", "1",
             "--speed", "800", "--mode", "peer", "--connect", endpoint, "--no-multicast-scouting"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            out = edge.communicate(timeout=120)[1]
        except subprocess.TimeoutExpired:
            edge.kill()
            raise
        assert edge.returncode == 0, out
        time.sleep(0.5)

    assert not errors, errors[:5]
    p = got["PressureSample"]
    assert len(p) > 1000, f"{len(p)} pressure samples"
    # The edge may publish a few samples before the link is fully up; after that nothing is lost.
    seqs = [m["seq"] for m in p]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "contiguous and in order"
    assert all(len(m["sensors"]) == 3 for m in p)
    assert all(90_000 < s["pressure_pa"] < 120_000 for m in p for s in m["sensors"])
    assert max(m["sensors"][1]["debiased_pa"] for m in p) > 100.0, "the wake is in the data"
    assert len(got["RangeSample"]) == len(p)
    kinds = [next(iter(e["kind"])) if isinstance(e["kind"], dict) else e["kind"] for e in got["TrialEvent"]]
    assert kinds[0] == "Start" and kinds[-1] == "Stop", kinds
    assert got["ServiceStatus"], "status published"
    last = got["ServiceStatus"][-1]
    counters = {c["name"]: c["value"] for c in last["counters"]}
    assert counters["samples"] >= len(p) and counters["crc_errors"] == 0
