"""Row 10 of the trust issue: what a Python consumer makes of hostile messages. The monitor
takes a message only as its key's type and never prints a string from the network raw; the
trial reader leaves a bad message out instead of failing the whole file."""

import dataclasses
import io
import json

from mcap.writer import Writer

from wakeline import monitor, read_trial, schema

from test_monitor import _estimate, _pass_start, _range


def test_an_estimate_on_an_edge_status_key_is_refused_not_counted():
    fleet = monitor.Fleet()
    fleet.take("wakeline/m1/status/edge", _estimate(1, 10.0), 0.0)
    fleet.take("wakeline/m1/*", _range(1, 10.0), 0.0)
    assert "m1" not in fleet.robots or fleet.robots["m1"].estimates == 0
    assert sum(fleet.refused.values()) == 2, fleet.refused
    assert fleet.robots.get("m1") is None or fleet.robots["m1"].edge_status is None
    fleet.render("monitor")


def test_escape_sequences_and_odd_lengths_never_reach_the_terminal_or_raise():
    fleet = monitor.Fleet()
    ev = dataclasses.replace(_pass_start(), trial_id="t\x1b[2J\x1b[31mred")
    fleet.take("wakeline/m1/trial", ev, 0.0)
    e = _estimate(1, 10.0)
    odd = dataclasses.replace(e.fused, direction_probs=[0.1] * 7, speed_probs=[0.1] * 9)
    e = dataclasses.replace(e, fused=odd, pass_=dataclasses.replace(e.pass_, speed_probs=[0.1] * 9))
    fleet.take("wakeline/m1/estimate", e, 0.0)
    st = schema.ServiceStatus(service="storage", node="lab\x1b]0;owned\x07", uptime_ms=0, host_time_ns=0,
                              state="running\x1b[1A", counters=[])
    fleet.take("wakeline/storage/lab/status", st, 0.0)
    out = fleet.render("monitor")
    assert "\x1b" not in out and "\x07" not in out
    assert "\\x1b" in out


def _mcap(pressures: list[dict]) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    sid = w.register_schema(name="wakeline.PressureSample", encoding="jsonschema", data=b"{}")
    cid = w.register_channel(topic="wakeline/m1/all/pressure", message_encoding="json", schema_id=sid,
                             metadata={"zenoh_encoding": "application/octet-stream;wakeline.PressureSample.v2"})
    rid = w.register_schema(name="wakeline.Estimate", encoding="jsonschema", data=b"{}")
    # Another type than its key's, on the range key.
    bad = w.register_channel(topic="wakeline/m1/all/range", message_encoding="json", schema_id=rid,
                             metadata={"zenoh_encoding": "application/octet-stream;wakeline.Estimate.v5"})
    for i, p in enumerate(pressures):
        w.add_message(channel_id=cid, log_time=i + 1, publish_time=i + 1, data=json.dumps(p).encode())
    w.add_message(channel_id=bad, log_time=99, publish_time=99, data=b'{"robot": "m1"}')
    w.finish()
    return buf.getvalue()


def _sample(seq: int, debiased) -> dict:
    reading = {"d1": 1, "d2": 1, "temp_centi_c": 2000, "pressure_pa": 101000, "debiased_pa": debiased,
               "fault": 0}
    return {"seq": seq, "epoch": 0, "device_time_us": seq * 20000, "host_time_ns": seq * 20000000,
            "sensors": [reading, dict(reading)], "baseline_ready": True}


def test_one_bad_message_leaves_the_rest_of_a_trial_file_readable():
    rows = [_sample(0, 1.0), _sample(1, None), {"seq": "x"}, _sample(3, 2.0)]
    t = read_trial(_mcap(rows), numpy=False)
    assert list(t.pressure["seq"]) == [0, 3]
    assert t.skipped_messages == {"cannot be true": 1, "does not parse": 1,
                                  "another type than its key's": 1}, t.skipped_messages
