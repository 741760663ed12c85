"""The monitor's scoring, fed decoded messages in the orders zenoh can deliver them: an estimate
is scored against the laser at its own sample whether that sample came before it or after."""

import json
import pathlib

import pytest

from wakeline import monitor, schema

ROBOT = "m1"
CLASSES = [600.0, 800.0]


def _range(seq: int, x_mm: float) -> schema.RangeSample:
    return schema.RangeSample(seq=seq, epoch=0, device_time_us=seq * 20_000, host_time_ns=0, adc=0,
                              range_mm=0.0, x_mm=x_mm)


def _pass_start() -> schema.TrialEvent:
    config = schema.TrialConfig(y_mm=250.0, speed_mm_min=600.0, repetitions=1, x_limit_mm=180.0,
                                source=schema.Testbed(seed=1))
    return schema.TrialEvent(trial_id="t", kind=schema.PassStart(index=0, direction=schema.Direction.P),
                             device_time_us=0, host_time_ns=0, config=config)


def _estimate(seq: int, x_mm: float) -> schema.Estimate:
    state = schema.StateEstimate(x_norm=x_mm / 120.0, x_mm=x_mm, speed_probs=[0.9, 0.1],
                                 direction_probs=[0.8, 0.2])
    per_pass = schema.PassEstimate(index=0, since_start_s=1.0, span_s=1.0, speed_mm_min=600.0,
                                   speed_probs=[0.9, 0.1], direction_probs=[0.8, 0.2], x_mm=x_mm)
    return schema.Estimate(robot=ROBOT, epoch=0, seq=seq, host_time_ns=0, fused=state, single=state,
                           pass_=per_pass, x_reliable=True, speed_classes_mm_min=CLASSES, model_id="m",
                           latency_us=0, node="estimator")


def _fleet_with(order: list) -> monitor.Robot:
    fleet = monitor.Fleet()
    for key, msg in order:
        fleet.take(f"wakeline/{ROBOT}/{key}", msg, 0.0)
    return fleet.robots[ROBOT]


def test_an_estimate_before_its_laser_sample_is_scored_when_the_sample_comes():
    start = ("trial", _pass_start())
    # seq 1: laser first (10 mm off); seq 2: the estimate first (4 mm off); seq 3: no laser.
    r = _fleet_with([start, ("all/range", _range(1, 50.0)), ("estimate", _estimate(1, 60.0)),
                     ("estimate", _estimate(2, 34.0)), ("all/range", _range(2, 30.0)),
                     ("estimate", _estimate(3, 0.0))])
    assert r.score.n == 2, r.score
    assert abs(r.score.se_x - (10.0 ** 2 + 4.0 ** 2)) < 1e-3, r.score
    assert r.score.speed_ok == 2 and r.score.dir_ok == 2, r.score
    # The estimate of seq 3 still waits; an estimate is not scored twice when its sample comes late.
    assert list(r.awaiting) == [(0, 3)] and r.unpaired == 0
    assert not r.awaiting.get((0, 2))


def test_estimates_whose_laser_sample_never_comes_are_counted_unpaired():
    n = monitor.AWAIT_TRUTH + 5
    r = _fleet_with([("estimate", _estimate(s, 0.0)) for s in range(n)])
    assert len(r.awaiting) == monitor.AWAIT_TRUTH and r.unpaired == 5 and r.score.n == 0
    assert next(iter(r.awaiting)) == (0, 5), "the oldest are let go first"


def test_the_csv_row_of_an_estimate_before_its_laser_sample_waits_for_it_in_order():
    import csv
    import io
    out = io.StringIO()
    fleet = monitor.Fleet(csv_writer=csv.writer(out))
    feed = [("trial", _pass_start(), 0.0), ("all/range", _range(1, 50.0), 0.0),
            ("estimate", _estimate(1, 60.0), 0.0),    # its laser first
            ("estimate", _estimate(2, 34.0), 0.1),    # before its laser: waits
            ("estimate", _estimate(3, 0.0), 0.1),     # written after 2, whatever comes
            ("all/range", _range(2, 30.0), 0.2),      # 2 takes x 30; 3 still waits for its own
            ("estimate", _estimate(4, 1.0), 0.3),
            ("all/range", _range(5, 9.0), 0.4),       # 3's and 4's samples were lost
            ("estimate", _estimate(6, 2.0), 0.5),     # waits for 6, then 2.5 s pass
            ("estimate", _estimate(7, 3.0), 0.5 + monitor.CSV_WAIT_S + 0.1)]
    for key, msg, t in feed:
        fleet.take(f"wakeline/{ROBOT}/{key}", msg, t)
    rows = list(csv.reader(io.StringIO(out.getvalue())))
    assert [(r[3], r[13]) for r in rows] == [("1", "50.00"), ("2", "30.00"), ("3", ""), ("4", ""), ("6", "")]
    with fleet.lock:
        fleet.close_csv()  # 7 waited for nothing long: written at the close
    rows = list(csv.reader(io.StringIO(out.getvalue())))
    assert [r[3] for r in rows] == ["1", "2", "3", "4", "6", "7"]


# -- the pairing rule's shared cases (tests/golden/monitor_pairing.json; the Rust monitor's tests
#    read the same file) -------------------------------------------------------------------------

GOLDEN = json.loads((pathlib.Path(__file__).resolve().parents[1] / "golden" / "monitor_pairing.json").read_text())


def _golden_estimate(epoch: int, seq: int, x_mm: float) -> schema.Estimate:
    state = schema.StateEstimate(x_norm=x_mm / 120.0, x_mm=x_mm, speed_probs=[0.9, 0.1],
                                 direction_probs=[0.8, 0.2])
    per_pass = schema.PassEstimate(index=0, since_start_s=1.0, span_s=1.0, speed_mm_min=600.0,
                                   speed_probs=[0.9, 0.1], direction_probs=[0.8, 0.2], x_mm=x_mm)
    return schema.Estimate(robot=GOLDEN["robot"], epoch=epoch, seq=seq, host_time_ns=0, fused=state,
                           single=state, pass_=per_pass, x_reliable=True,
                           speed_classes_mm_min=GOLDEN["speed_classes_mm_min"], model_id="m", latency_us=0,
                           node="estimator")


def _golden_event(kind, speed: float) -> schema.TrialEvent:
    config = schema.TrialConfig(y_mm=250.0, speed_mm_min=speed, repetitions=1, x_limit_mm=180.0,
                                source=schema.Testbed(seed=1))
    return schema.TrialEvent(trial_id="t", kind=kind, device_time_us=0, host_time_ns=0, config=config)


@pytest.mark.parametrize("case", GOLDEN["cases"], ids=[c["name"] for c in GOLDEN["cases"]])
def test_the_monitor_follows_the_shared_pairing_cases(case):
    assert GOLDEN["await_truth"] == monitor.AWAIT_TRUTH
    robot = GOLDEN["robot"]
    fleet = monitor.Fleet()
    speed = 0.0

    def put(key: str, msg) -> None:
        fleet.take(f"wakeline/{robot}/{key}", msg, 0.0)

    for step in case["steps"]:
        kind = step[0]
        if kind == "pass":
            speed = float(step[1])
            put("trial", _golden_event(schema.PassStart(index=0, direction=schema.Direction(step[2])), speed))
        elif kind == "dwell":
            put("trial", _golden_event(schema.PassEnd(index=0), speed))
        elif kind == "range":
            seq = step[2]
            put("all/range", schema.RangeSample(seq=seq, epoch=step[1], device_time_us=seq * 20_000,
                                                host_time_ns=0, adc=0, range_mm=0.0, x_mm=step[3]))
        elif kind == "estimate":
            put("estimate", _golden_estimate(step[1], step[2], step[3]))
        elif kind == "estimates":
            for seq in range(step[2], step[2] + step[3]):
                put("estimate", _golden_estimate(step[1], seq, step[4]))
        else:
            raise AssertionError(f"unknown step {kind}")
    r = fleet.robots[robot]
    want = case["expect"]
    assert r.score.n == want["scored"]
    assert abs(r.score.se_x - want["se_x_mm2"]) < 1e-3, r.score
    assert (r.score.speed_ok, r.score.dir_ok) == (want["speed_ok"], want["dir_ok"])
    assert r.unpaired == want["unpaired"]
    if "awaiting_span" in want:
        e, a, b = want["awaiting_span"]
        expected = [(e, q) for q in range(a, b + 1)]
    else:
        expected = [tuple(p) for p in want["awaiting"]]
    assert sorted(r.awaiting) == expected
    assert fleet.malformed == 0


def test_single_window_and_fused_parts_are_scored_apart_from_the_pass():
    """What ``eval`` scores per window (single-window and fused) is in the summary beside the
    per-pass figures; an imported recording's trial (source Recording) is scored like any."""
    config = schema.TrialConfig(y_mm=1.0, speed_mm_min=800.0, repetitions=1, x_limit_mm=180.0,
                                source=schema.Recording(file="E020.csv"))
    start = schema.TrialEvent(trial_id="import-E020", device_time_us=0, host_time_ns=0,
                              kind=schema.PassStart(index=0, direction=schema.Direction.N),
                              config=config)
    e = _estimate(1, 60.0)
    single = schema.StateEstimate(x_norm=0.25, x_mm=30.0, speed_probs=[0.2, 0.8],
                                  direction_probs=[0.3, 0.7])
    e = schema.Estimate(**{**e.__dict__, "single": single})
    fleet = monitor.Fleet()
    for key, msg in [("trial", start), ("all/range", _range(1, 50.0)), ("estimate", e)]:
        fleet.take(f"wakeline/{ROBOT}/{key}", msg, 0.0)
    s = fleet.summary()["robots"][ROBOT]
    # Fused: 10 mm off, class 600 (wrong: the trial's is 800), direction P (wrong: N).
    assert s["scored"] == 1 and abs(s["rmse_mm"] - 10.0) < 1e-4, s
    assert (s["fused_speed_acc"], s["fused_dir_acc"]) == (0.0, 0.0), s
    # Single: 20 mm off, class 800 and direction N, both right.
    assert abs(s["single_rmse_mm"] - 20.0) < 1e-4, s
    assert (s["single_speed_acc"], s["single_dir_acc"]) == (1.0, 1.0), s
