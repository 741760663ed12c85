//! Golden byte vectors: one encoded example of every message, checked in under `schema/golden/`
//! beside its JSON rendering. The Python test suite decodes the same bytes with
//! the Python package (`clients/python`, `tests/python/test_wire.py`) and compares with the JSON, so the two implementations of the
//! layout cannot drift. Regenerate deliberately with `WAKELINE_BLESS=1 cargo test -p wakeline-schema`.

use std::path::PathBuf;

use serde::Serialize;
use wakeline_schema::*;

/// The package's directory, as cargo names it when it runs the test (a test binary reused from
/// a build in another clone, through a shared target directory, would otherwise read the other
/// clone's files), or as it was at build time.
fn manifest_dir() -> std::ffi::OsString {
    std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}

fn dir() -> PathBuf {
    std::path::PathBuf::from(manifest_dir()).join("golden")
}

fn config() -> TrialConfig {
    TrialConfig {
        y_mm: 250.0,
        speed_mm_min: 600.0,
        repetitions: 10,
        x_limit_mm: 175.0,
        source: TrialSource::Testbed {
            seed: 0xDEAD_BEEF_0000_0042,
        },
    }
}

fn state(x: f32) -> StateEstimate {
    StateEstimate {
        x_norm: x,
        x_mm: x * 120.0,
        speed_probs: vec![0.05, 0.1, 0.6, 0.2, 0.05],
        direction_probs: vec![0.875, 0.125],
    }
}

/// (file stem, encoded bytes, JSON rendering).
fn examples() -> Vec<(String, Vec<u8>, serde_json::Value)> {
    fn ex<M: Message + Serialize>(stem: &str, m: M) -> (String, Vec<u8>, serde_json::Value) {
        let json = serde_json::json!({
            "encoding": encoding_string::<M>(),
            "value": serde_json::to_value(&m).expect("json"),
        });
        (stem.to_owned(), encode(&m), json)
    }
    vec![
        ex(
            "PressureSample",
            PressureSample {
                seq: 123_456_789_012,
                epoch: 2,
                device_time_us: 4_294_967_296 + 17,
                host_time_ns: 1_765_000_000_123_456_789,
                sensors: vec![
                    SensorReading {
                        d1: 6465444,
                        d2: 8077636,
                        temp_centi_c: 2000,
                        pressure_pa: 110002,
                        debiased_pa: -3.5,
                        fault: 0,
                    },
                    SensorReading {
                        d1: 1,
                        d2: 16_777_215,
                        temp_centi_c: -4000,
                        pressure_pa: 30000,
                        debiased_pa: 0.0,
                        fault: fault::RAW_RANGE | fault::IMPLAUSIBLE,
                    },
                    SensorReading {
                        d1: 7_000_000,
                        d2: 8_000_000,
                        temp_centi_c: 1812,
                        pressure_pa: 105123,
                        debiased_pa: 187.25,
                        fault: 0,
                    },
                ],
                baseline_ready: true,
            },
        ),
        ex(
            "RangeSample",
            RangeSample {
                seq: 9,
                epoch: 0,
                device_time_us: 180_000,
                host_time_ns: 1_765_000_000_000_000_000,
                adc: 512,
                range_mm: 400.0,
                x_mm: 0.0,
            },
        ),
        ex(
            "TrialEvent-start",
            TrialEvent {
                trial_id: "f1-000001".into(),
                kind: TrialEventKind::Start,
                device_time_us: 1,
                host_time_ns: 2,
                config: config(),
            },
        ),
        ex(
            "TrialEvent-pass",
            TrialEvent {
                trial_id: "f1-000001".into(),
                kind: TrialEventKind::PassStart {
                    index: 3,
                    direction: Direction::N,
                },
                device_time_us: 3,
                host_time_ns: 4,
                config: TrialConfig {
                    source: TrialSource::Guide,
                    ..config()
                },
            },
        ),
        ex(
            "TrialEvent-propeller-on",
            TrialEvent {
                trial_id: "f1-000001".into(),
                kind: TrialEventKind::PropellerOn,
                device_time_us: 7,
                host_time_ns: 8,
                config: config(),
            },
        ),
        ex(
            "TrialEvent-pass-p",
            TrialEvent {
                trial_id: "f1-000001".into(),
                kind: TrialEventKind::PassStart {
                    index: 0,
                    direction: Direction::P,
                },
                device_time_us: 9,
                host_time_ns: 10,
                config: config(),
            },
        ),
        ex(
            "TrialEvent-pass-end",
            TrialEvent {
                trial_id: "f1-000001".into(),
                kind: TrialEventKind::PassEnd { index: 0 },
                device_time_us: 11,
                host_time_ns: 12,
                config: config(),
            },
        ),
        ex(
            "TrialEvent-stop",
            TrialEvent {
                trial_id: "f1-000001".into(),
                kind: TrialEventKind::Stop {
                    completed: false,
                    reason: "operator abort: ü".into(),
                },
                device_time_us: 5,
                host_time_ns: 6,
                config: TrialConfig {
                    source: TrialSource::Operator,
                    ..config()
                },
            },
        ),
        ex(
            "Estimate",
            Estimate {
                robot: "follower-1".into(),
                epoch: 2,
                seq: 77,
                host_time_ns: 1_765_000_000_500_000_000,
                fused: state(0.5),
                single: state(-0.25),
                pass: PassEstimate {
                    index: 3,
                    since_start_s: 12.5,
                    span_s: 9.75,
                    speed_mm_min: 612.5,
                    speed_probs: vec![0.03125, 0.125, 0.75, 0.0625, 0.03125],
                    direction_probs: vec![0.875, 0.125],
                    x_mm: -57.5,
                },
                x_reliable: true,
                speed_classes_mm_min: vec![400.0, 500.0, 600.0, 700.0, 800.0],
                model_id: "ref-64@3f2a".into(),
                latency_us: 812,
                node: "gpu-1".into(),
            },
        ),
        ex(
            "ServiceStatus",
            ServiceStatus {
                service: "edge".into(),
                node: "pi-1".into(),
                uptime_ms: 61_000,
                host_time_ns: 7,
                state: "streaming".into(),
                counters: vec![
                    Counter {
                        name: "frames".into(),
                        value: 3050,
                    },
                    Counter {
                        name: "crc_errors".into(),
                        value: 2,
                    },
                ],
            },
        ),
        ex(
            "ModelRecord",
            ModelRecord {
                header: ModelHeader {
                    name: "ref".into(),
                    model_id: "ref@0001".into(),
                    created_unix_ms: 1_765_000_000_000,
                    sl: 64,
                    channels: 3,
                    norm_mean: vec![1.0, 2.0, 3.0],
                    norm_std: vec![0.5, 0.25, 0.125],
                    labels: LabelSpec {
                        x_clip_mm: 120.0,
                        speed_classes_mm_min: vec![400.0, 500.0, 600.0, 700.0, 800.0],
                        direction_classes: vec!["P".into(), "N".into()],
                    },
                    config_json: "{\"sl\":64}".into(),
                },
                weights: vec![0, 1, 2, 254, 255],
                signer_key: vec![7; 32],
                signature: vec![9; 64],
            },
        ),
        ex(
            "LateralCommand",
            LateralCommand {
                robot: "f1".into(),
                source: "column".into(),
                seq: 42,
                host_time_ns: 1_765_000_000_123_456_789,
                based_on_ns: 1_765_000_000_100_000_000,
                horizon_ms: 300,
                target: LateralTarget::Velocity { mm_s: -6.5 },
            },
        ),
        ex(
            "LateralCommand-position",
            LateralCommand {
                robot: "f1".into(),
                source: "operator".into(),
                seq: 1,
                host_time_ns: 5,
                based_on_ns: 0,
                horizon_ms: 5000,
                target: LateralTarget::Position { mm: 12.25 },
            },
        ),
        ex(
            "FormationSpec",
            FormationSpec {
                name: "column".into(),
                links: vec![
                    FormationLink {
                        follower: "f1".into(),
                        leader: "lead".into(),
                        y_mm: 250.0,
                    },
                    FormationLink {
                        follower: "f2".into(),
                        leader: "f1".into(),
                        y_mm: 300.0,
                    },
                ],
            },
        ),
        ex(
            "FormationState",
            FormationState {
                name: "column".into(),
                host_time_ns: 9,
                closed_loop: true,
                links: vec![LinkState {
                    follower: "f1".into(),
                    leader: "lead".into(),
                    offset_mm: 3.5,
                    offset_sigma_mm: 4.0,
                    leader_velocity_mm_s: -13.25,
                    estimate_age_ms: 21,
                    estimates: 1000,
                    gaps: 1,
                    edge_alive: true,
                    estimator_alive: true,
                    stale: false,
                    command_mm_s: -12.5,
                    mode: FollowMode::Column,
                    lag_ms: 312.5,
                    lag_learned: true,
                    clock_offset_ms: 1.25,
                }],
                robots: vec![
                    RobotPlace {
                        robot: "lead".into(),
                        offset_from_head_mm: 0.0,
                        sigma_mm: 0.0,
                    },
                    RobotPlace {
                        robot: "f1".into(),
                        offset_from_head_mm: -3.5,
                        sigma_mm: 4.0,
                    },
                ],
            },
        ),
    ]
}

#[test]
fn golden_vectors_match_checked_in_files() {
    let bless = std::env::var_os("WAKELINE_BLESS").is_some();
    let dir = dir();
    for (stem, bytes, json) in examples() {
        let bin = dir.join(format!("{stem}.bin"));
        let js = dir.join(format!("{stem}.json"));
        let pretty = serde_json::to_string_pretty(&json).expect("json") + "\n";
        if bless {
            std::fs::create_dir_all(&dir).expect("mkdir golden");
            std::fs::write(&bin, &bytes).expect("write golden bin");
            std::fs::write(&js, &pretty).expect("write golden json");
            continue;
        }
        let on_disk = std::fs::read(&bin).unwrap_or_else(|e| {
            panic!(
                "{}: {e} (run with WAKELINE_BLESS=1 to create)",
                bin.display()
            )
        });
        assert_eq!(
            on_disk, bytes,
            "{stem}: the wire layout changed; that needs a new message version"
        );
        let on_disk_json =
            std::fs::read_to_string(&js).unwrap_or_else(|e| panic!("{}: {e}", js.display()));
        assert_eq!(on_disk_json, pretty, "{stem}: JSON rendering changed");
    }
}

#[test]
fn examples_round_trip_and_check_encoding() {
    let b = encode(&RangeSample {
        seq: 1,
        epoch: 0,
        device_time_us: 2,
        host_time_ns: 3,
        adc: 4,
        range_mm: 5.0,
        x_mm: 6.0,
    });
    let enc = encoding_string::<RangeSample>();
    assert_eq!(enc, "application/octet-stream;wakeline.RangeSample.v1");
    let back: RangeSample = decode_with_encoding(&enc, &b).expect("decodes");
    assert_eq!(back.adc, 4);
    assert!(matches!(
        decode_with_encoding::<PressureSample>(&enc, &b),
        Err(DecodeError::WrongType {
            expected: "PressureSample",
            ..
        })
    ));
    assert!(matches!(
        decode_with_encoding::<RangeSample>("application/octet-stream;wakeline.RangeSample.v9", &b),
        Err(DecodeError::UnsupportedVersion { .. })
    ));
    assert!(matches!(
        decode_with_encoding::<RangeSample>("text/plain", &b),
        Err(DecodeError::NotWakeline(_))
    ));
    // Truncated and trailing bytes are rejected, not misread.
    assert!(decode::<RangeSample>(&b[..b.len() - 1]).is_err());
    let mut long = b.clone();
    long.push(0);
    assert!(decode::<RangeSample>(&long).is_err());
}

#[test]
fn huge_length_prefix_is_rejected_without_allocating() {
    // A ServiceStatus whose `service` string claims 2^62 bytes.
    let mut b = Vec::new();
    b.extend_from_slice(&(1u64 << 62).to_le_bytes());
    b.extend_from_slice(b"edge");
    let err = decode::<ServiceStatus>(&b).expect_err("must fail");
    assert!(matches!(
        err,
        DecodeError::Malformed {
            name: "ServiceStatus",
            ..
        }
    ));
}

mod fuzz {
    use super::*;
    use proptest::prelude::*;

    fn all_decoders(data: &[u8]) {
        let _ = decode::<PressureSample>(data);
        let _ = decode::<RangeSample>(data);
        let _ = decode::<TrialEvent>(data);
        let _ = decode::<Estimate>(data);
        let _ = decode::<ServiceStatus>(data);
        let _ = decode::<ModelRecord>(data);
        let _ = decode::<LateralCommand>(data);
        let _ = decode::<FormationSpec>(data);
        let _ = decode::<FormationState>(data);
    }

    /// The corruptions the Python suite makes too: a bool of 2, a string that is not UTF-8, an
    /// enum tag past the last variant. Each is an error, never a value.
    #[test]
    fn a_bad_bool_bad_utf8_or_unknown_tag_is_an_error() {
        let ex = examples();
        let bytes = |stem: &str| {
            ex.iter()
                .find(|e| e.0 == stem)
                .map(|e| e.1.clone())
                .expect("example")
        };
        let mut pressure = bytes("PressureSample");
        let last = pressure.len() - 1;
        pressure[last] = 2;
        assert!(decode::<PressureSample>(&pressure).is_err());
        let start = bytes("TrialEvent-start");
        let mut bad_utf8 = start.clone();
        bad_utf8[8] = 0xFF;
        assert!(decode::<TrialEvent>(&bad_utf8).is_err());
        let n = u64::from_le_bytes(start[..8].try_into().expect("8 bytes")) as usize;
        let mut bad_tag = start.clone();
        bad_tag[8 + n..8 + n + 4].copy_from_slice(&99u32.to_le_bytes());
        assert!(decode::<TrialEvent>(&bad_tag).is_err());
        assert!(decode::<TrialEvent>(&start).is_ok());
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

        /// Arbitrary bytes never panic any message decoder.
        #[test]
        fn arbitrary_bytes(data in proptest::collection::vec(any::<u8>(), 0..512)) {
            all_decoders(&data);
        }

        /// Mutated valid messages (the hard case: plausible prefixes) never panic either.
        #[test]
        fn mutated_golden(idx in 0usize..20, pos in any::<prop::sample::Index>(), byte in any::<u8>(), cut in any::<prop::sample::Index>()) {
            let ex = examples();
            let (_, mut bytes, _) = ex[idx % ex.len()].clone();
            let p = pos.index(bytes.len());
            bytes[p] = byte;
            let c = cut.index(bytes.len() + 1);
            all_decoders(&bytes[..c]);
        }
    }
}
