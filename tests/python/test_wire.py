"""The `wakeline` package reads the golden byte vectors written by the Rust codec, its dataclasses
have the layout schema/schema.json (generated from the Rust types) records, and it refuses what the
Rust decoder refuses, with the same errors."""

import json
import math
import pathlib
import re
import sysconfig

import pytest

import wakeline
from wakeline import keys, schema

from conftest import ROOT

GOLDEN = ROOT / "schema" / "golden"
REGISTRY = json.loads((ROOT / "schema" / "schema.json").read_text())


def close(a, b, path="value"):
    if isinstance(b, float):
        assert isinstance(a, float), f"{path}: {a!r} vs {b!r}"
        assert math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9), f"{path}: {a} vs {b}"
    elif isinstance(b, dict):
        assert isinstance(a, dict) and set(a) == set(b), f"{path}: keys {sorted(a)} vs {sorted(b)}"
        for k in b:
            close(a[k], b[k], f"{path}.{k}")
    elif isinstance(b, list):
        assert isinstance(a, list) and len(a) == len(b), f"{path}: {a!r} vs {b!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            close(x, y, f"{path}[{i}]")
    else:
        assert a == b, f"{path}: {a!r} vs {b!r}"


def test_the_installed_package_is_used():
    path = pathlib.Path(wakeline.__file__).resolve()
    assert pathlib.Path(sysconfig.get_paths()["purelib"]).resolve() in path.parents, path


def test_the_package_version_follows_the_wire_revision():
    ws = re.search(r'\[workspace\.package\]\s*version = "(\d+)\.(\d+)\.\d+"', (ROOT / "Cargo.toml").read_text())
    assert wakeline.__version__ == f"{ws[1]}.{ws[2]}.{REGISTRY['revision']}"
    assert schema.VERSIONS == REGISTRY["messages"]


@pytest.mark.parametrize("name", sorted(REGISTRY["types"]))
def test_each_dataclass_has_the_rust_layout(name):
    assert schema.layout(name) == REGISTRY["types"][name]


def test_every_rust_type_has_a_dataclass():
    assert set(schema.TYPES) == set(REGISTRY["types"])
    assert schema.ENCODING_PREFIX == REGISTRY["encoding_prefix"]
    assert schema.MAX_MESSAGE_BYTES == REGISTRY["max_message_bytes"]


def golden_files():
    files = sorted(GOLDEN.glob("*.bin"))
    assert len(files) >= 11, f"golden vectors missing in {GOLDEN}"
    return files


@pytest.mark.parametrize("path", golden_files(), ids=lambda p: p.stem)
def test_golden_vector_decodes_to_its_json(path):
    expected = json.loads(path.with_suffix(".json").read_text())
    msg = schema.decode_sample(expected["encoding"], path.read_bytes())
    assert schema.encoding_string(type(msg)) == expected["encoding"]
    close(msg.to_json(), expected["value"])
    # The JSON rendering (what storage's files hold) builds the same dataclass back.
    assert schema.from_json(type(msg), expected["value"]) == msg


def test_every_event_kind_and_direction_is_covered():
    kinds = set()
    directions = set()
    for p in GOLDEN.glob("TrialEvent-*.bin"):
        e = schema.decode(schema.TrialEvent, p.read_bytes())
        kinds.add(type(e.kind).__name__)
        if isinstance(e.kind, schema.PassStart):
            directions.add(e.kind.direction)
    assert kinds == {"Start", "PropellerOn", "PassStart", "PassEnd", "Stop"}
    assert directions == {schema.Direction.P, schema.Direction.N}


def test_truncated_and_trailing_bytes_are_malformed():
    raw = (GOLDEN / "PressureSample.bin").read_bytes()
    for cut in range(len(raw)):
        with pytest.raises(schema.Malformed):
            schema.decode(schema.PressureSample, raw[:cut])
    with pytest.raises(schema.Malformed, match="1 trailing bytes"):
        schema.decode(schema.PressureSample, raw + b"\x00")


def test_encodings_are_checked_like_rust():
    raw = (GOLDEN / "RangeSample.bin").read_bytes()
    with pytest.raises(schema.UnsupportedVersion, match=r"wakeline.RangeSample version 2 is not supported \(this build reads v1\)"):
        schema.decode_sample("application/octet-stream;wakeline.RangeSample.v2", raw)
    with pytest.raises(schema.WrongType, match="payload is a wakeline.Nope"):
        schema.decode_sample("application/octet-stream;wakeline.Nope.v1", raw)
    with pytest.raises(schema.NotWakeline, match="is not a wakeline encoding"):
        schema.decode_sample("text/plain", raw)
    with pytest.raises(schema.WrongType, match="payload is a wakeline.RangeSample, expected a wakeline.PressureSample"):
        schema.decode_with_encoding(schema.PressureSample, schema.encoding_string(schema.RangeSample), raw)
    assert schema.decode_with_encoding(schema.RangeSample, schema.encoding_string(schema.RangeSample), raw).adc == 512


def test_huge_length_prefix_is_an_error_not_an_allocation():
    bad = (1 << 62).to_bytes(8, "little") + b"edge"
    with pytest.raises(schema.Malformed, match="exceeds the payload"):
        schema.decode(schema.ServiceStatus, bad)


def test_a_faulty_reading_is_flagged_and_v1_samples_are_refused():
    raw = (GOLDEN / "PressureSample.bin").read_bytes()
    msg = schema.decode(schema.PressureSample, raw)
    assert [s.fault for s in msg.sensors] == [0, schema.FAULT_RAW_RANGE | schema.FAULT_IMPLAUSIBLE, 0]
    assert [s.is_good() for s in msg.sensors] == [True, False, True]
    with pytest.raises(schema.UnsupportedVersion, match="version 1 is not supported"):
        schema.decode_sample("application/octet-stream;wakeline.PressureSample.v1", raw)


def _negatives():
    """The same three corruptions the Rust golden test makes: (type, bytes, what the error says)."""
    pressure = bytearray((GOLDEN / "PressureSample.bin").read_bytes())
    pressure[-1] = 2  # baseline_ready is a bool: 0 or 1
    start = bytearray((GOLDEN / "TrialEvent-start.bin").read_bytes())
    bad_utf8 = bytearray(start)
    bad_utf8[8] = 0xFF  # the first byte of trial_id, after its u64 length
    n = int.from_bytes(start[:8], "little")
    bad_tag = bytearray(start)
    bad_tag[8 + n:8 + n + 4] = (99).to_bytes(4, "little")  # the kind's u32 tag
    est = bytearray((GOLDEN / "Estimate.bin").read_bytes())
    est[8 + len(b"follower-1")] = 0xFF  # the estimate's robot name
    est[8:9] = b"\xc3"  # a truncated two-byte UTF-8 sequence
    return [(schema.PressureSample, pressure, "invalid bool 2"), (schema.TrialEvent, bad_utf8, "invalid UTF-8"),
            (schema.TrialEvent, bad_tag, "unknown enum tag 99"), (schema.Estimate, est, "invalid UTF-8")]


@pytest.mark.parametrize("msg,raw,what", _negatives(), ids=["bool", "utf8", "tag", "estimate-robot-utf8"])
def test_a_bad_bool_bad_utf8_or_unknown_tag_is_malformed(msg, raw, what):
    with pytest.raises(schema.Malformed, match=what):
        schema.decode(msg, bytes(raw))


def test_from_json_refuses_what_does_not_fit():
    good = json.loads((GOLDEN / "RangeSample.json").read_text())["value"]
    for bad in ({**good, "adc": "4"}, {k: v for k, v in good.items() if k != "x_mm"}, {**good, "seq": True}):
        with pytest.raises(schema.DecodeError):
            schema.from_json(schema.RangeSample, bad)


def test_keys_match_the_rust_builders():
    assert keys.pressure("f1") == "wakeline/f1/all/pressure"
    assert keys.estimate("f1") == "wakeline/f1/estimate"
    assert keys.status("f1", "edge") == "wakeline/f1/status/edge"
    assert keys.storage_index() == "wakeline/storage/*/trials/index"
    assert keys.storage_index("lab", "f1") == "wakeline/storage/lab/trials/index?robot=f1"
    assert keys.parse_robot_key("wakeline/f1/alive/edge") == ("f1", "alive", "edge")
    assert keys.parse_robot_key("wakeline/f1/all/range") == ("f1", "range", None)
    for bad in ["", "Follower", "a/b", "a*", "a b", "é", "x" * 65]:
        with pytest.raises(keys.KeyError_):
            keys.pressure(bad)
    for bad in ["wakeline/f1", "other/f1/estimate", "wakeline/F1/estimate", "wakeline/f1/status/Edge",
                "wakeline/models/estimate", "wakeline/formation/status/status"]:
        with pytest.raises(keys.KeyError_):
            keys.parse_robot_key(bad)
    for reserved in keys.RESERVED_ROBOT_IDS:
        with pytest.raises(keys.KeyError_):
            keys.estimate(reserved)
