"""A trial recorded by the storage service reads back with Python's `mcap` package: every sample
the edge published, in order, with the same values, on json channels with JSON Schemas."""

import json
import os
import pathlib
import signal
import subprocess
import tempfile
import threading
import time

import zenoh
from mcap.reader import make_reader

import wakeline_schema as ws

BIN = pathlib.Path(os.environ.get("WAKELINE_BIN_DIR", pathlib.Path(__file__).resolve().parents[2] / "target" / "debug"))


def test_storage_file_reads_back_with_python_mcap():
    port = 23500 + os.getpid() % 1500
    endpoint = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as d:
        store = subprocess.Popen(
            [str(BIN / "wakeline-storage"), "run", "--dir", d, "--mode", "peer", "--listen", endpoint,
             "--no-multicast-scouting"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        direct = []
        lock = threading.Lock()

        def on_sample(sample):
            name, msg = ws.decode_sample(str(sample.encoding), sample.payload.to_bytes())
            with lock:
                direct.append(msg)

        time.sleep(0.5)
        with zenoh.open(conf) as session:
            session.declare_subscriber("wakeline/py2/all/pressure", on_sample)
            time.sleep(0.5)
            edge = subprocess.run(
                [str(BIN / "wakeline-edge"), "--robot", "py2", "--simulate", "--rate", "40", "--repetitions", "1",
                 "--speed", "800", "--seed", "5", "--mode", "peer", "--connect", endpoint, "--no-multicast-scouting"],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=120)
            assert edge.returncode == 0, edge.stderr
            time.sleep(1.0)
        store.send_signal(signal.SIGTERM)
        out, err = store.communicate(timeout=20)
        assert store.returncode == 0, err
        files = sorted(pathlib.Path(d, "py2").glob("py2-*.mcap"))
        assert len(files) == 1, list(pathlib.Path(d).rglob("*"))
        with open(files[0], "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            chans = {c.topic: c for c in summary.channels.values()}
            assert chans["wakeline/py2/all/pressure"].message_encoding == "json"
            schema = summary.schemas[chans["wakeline/py2/all/pressure"].schema_id]
            assert (schema.name, schema.encoding) == ("wakeline.PressureSample", "jsonschema")
            assert "properties" in json.loads(schema.data)
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            assert meta["wakeline.trial"]["seed"] == "5" and meta["wakeline.trial"]["source"] == "testbed"
            stored = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["wakeline/py2/all/pressure"], log_time_order=False)]
        assert len(stored) > 3000
        # Python saw what the edge published from the moment its link was up; storage holds all of it.
        first = stored.index(next(s for s in stored if s["seq"] == direct[0]["seq"]))
        tail = stored[first:first + len(direct)]
        assert len(tail) == len(direct)
        for a, b in zip(tail, direct):
            assert a["seq"] == b["seq"] and a["epoch"] == b["epoch"]
            assert [s["d1"] for s in a["sensors"]] == [s["d1"] for s in b["sensors"]]
            assert [s["pressure_pa"] for s in a["sensors"]] == [s["pressure_pa"] for s in b["sensors"]]
            assert all(abs(x["debiased_pa"] - y["debiased_pa"]) < 1e-3 for x, y in zip(a["sensors"], b["sensors"]))
        seqs = [s["seq"] for s in stored]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "every sample, in order"
