//! Fuzzing the two decoders that read bytes from outside: the wire codec (every message type)
//! and the serial protocol (COBS chunks and frame bodies). Bounded in the test suite; the long
//! profile is the same tests with more cases:
//!
//!     WAKELINE_FUZZ_CASES=200000 cargo test --release -p wakeline-schema --test fuzz
//!
//! Properties: nothing panics; whatever decodes re-encodes to exactly the bytes it came from (the
//! decoders accept one spelling of each value, so nothing is silently reinterpreted); and a serial
//! chunk that decodes has a valid CRC.

use proptest::prelude::*;
use serde::Serialize;
use wakeline_schema::serial::{self, DeviceFrame};
use wakeline_schema::*;

fn cases() -> u32 {
    std::env::var("WAKELINE_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3000)
}

/// Decodes as `M`; if it decodes, the bytes must be the canonical encoding of the value.
fn canonical<M: Message + Serialize>(bytes: &[u8]) -> Result<(), String> {
    if let Ok(m) = decode::<M>(bytes) {
        if encode(&m) != bytes {
            return Err(format!("{} decoded from a non-canonical encoding", M::NAME));
        }
    }
    Ok(())
}

fn all_canonical(bytes: &[u8]) -> Result<(), String> {
    canonical::<PressureSample>(bytes)?;
    canonical::<RangeSample>(bytes)?;
    canonical::<TrialEvent>(bytes)?;
    canonical::<Estimate>(bytes)?;
    canonical::<ServiceStatus>(bytes)?;
    canonical::<ModelRecord>(bytes)
}

/// A valid encoding of each type, to mutate (the hard case: plausible prefixes and lengths).
fn seeds() -> Vec<Vec<u8>> {
    let reading = SensorReading {
        d1: 6_465_444,
        d2: 8_077_636,
        temp_centi_c: 2000,
        pressure_pa: 110_002,
        debiased_pa: -3.5,
        fault: fault::IMPLAUSIBLE,
    };
    let state = StateEstimate {
        x_norm: 0.25,
        x_mm: 30.0,
        speed_probs: vec![0.2; 5],
        direction_probs: vec![0.5, 0.5],
    };
    vec![
        encode(&PressureSample {
            seq: 9,
            epoch: 1,
            device_time_us: 20_000,
            host_time_ns: 1,
            sensors: vec![reading.clone(), reading.clone(), reading],
            baseline_ready: true,
        }),
        encode(&RangeSample {
            seq: 9,
            epoch: 1,
            device_time_us: 20_000,
            host_time_ns: 1,
            adc: 512,
            range_mm: 400.0,
            x_mm: 0.0,
        }),
        encode(&TrialEvent {
            trial_id: "r1-1".into(),
            kind: TrialEventKind::PassStart {
                index: 3,
                direction: Direction::N,
            },
            device_time_us: 5,
            host_time_ns: 6,
            config: TrialConfig {
                y_mm: 250.0,
                speed_mm_min: 600.0,
                repetitions: 2,
                x_limit_mm: 175.0,
                source: TrialSource::Testbed { seed: 7 },
            },
        }),
        encode(&Estimate {
            robot: "r1".into(),
            epoch: 0,
            seq: 1,
            host_time_ns: 2,
            fused: state.clone(),
            single: state,
            pass: PassEstimate::unknown(5, 2),
            x_reliable: false,
            speed_classes_mm_min: vec![400.0, 500.0, 600.0, 700.0, 800.0],
            model_id: "m-1".into(),
            latency_us: 300,
            node: "est-1".into(),
        }),
        encode(&ServiceStatus {
            service: "edge".into(),
            node: "r1".into(),
            uptime_ms: 1,
            host_time_ns: 2,
            state: "running".into(),
            counters: vec![Counter {
                name: "frames".into(),
                value: 3,
            }],
        }),
    ]
}

/// A valid serial chunk of each frame kind.
fn serial_seeds() -> Vec<Vec<u8>> {
    vec![
        DeviceFrame::Sample(serial::RawSample {
            counter: 65_535,
            micros: 7,
            d: vec![(1, 2), (3, 4), (0xFF_FFFF, 0)],
            laser_adc: 1023,
            flags: 0b100,
        })
        .encode(),
        DeviceFrame::Prom(serial::PromFrame {
            sensor: 2,
            words: [1, 2, 3, 4, 5, 6, 7],
        })
        .encode(),
        DeviceFrame::Hello(serial::Hello {
            firmware_version: 3,
            sensors: 3,
            osr: 4096,
            period_us: 20_000,
        })
        .encode(),
    ]
}

/// A chunk as the frame decoder hands it over: the bytes before the 0x00 delimiter.
fn chunk_of(encoded: &[u8]) -> &[u8] {
    encoded.strip_suffix(&[0]).unwrap_or(encoded)
}

/// Decoding a chunk: never a panic; a decoded frame re-encodes to the same chunk and its CRC
/// was right.
fn serial_ok(chunk: &[u8]) -> Result<(), String> {
    let mut scratch = Vec::new();
    if let Ok(f) = DeviceFrame::decode_chunk(chunk, &mut scratch) {
        let again = f.encode();
        if chunk_of(&again) != chunk {
            return Err(format!("{f:?} decoded from a chunk it does not encode to"));
        }
        let mut body = Vec::new();
        serial::cobs_decode(chunk, &mut body).map_err(|e| format!("decoded but not COBS: {e}"))?;
        let (data, crc) = body.split_at(body.len() - 2);
        if serial::crc16(data).to_le_bytes() != crc {
            return Err("decoded with a bad CRC".into());
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), ..ProptestConfig::default() })]

    #[test]
    fn wire_arbitrary_bytes(data in proptest::collection::vec(any::<u8>(), 0..600)) {
        prop_assert!(all_canonical(&data).is_ok(), "{:?}", all_canonical(&data));
    }

    #[test]
    fn wire_mutated(idx in 0usize..5, edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..4), cut in any::<prop::sample::Index>(), tail in proptest::collection::vec(any::<u8>(), 0..4)) {
        let mut bytes = seeds()[idx].clone();
        for (pos, b) in edits {
            let p = pos.index(bytes.len());
            bytes[p] = b;
        }
        let c = cut.index(bytes.len() + 1);
        let mut bytes = bytes[..c].to_vec();
        bytes.extend(tail);
        prop_assert!(all_canonical(&bytes).is_ok(), "{:?}", all_canonical(&bytes));
    }

    #[test]
    fn serial_arbitrary_chunks(data in proptest::collection::vec(1u8.., 0..300)) {
        prop_assert!(serial_ok(&data).is_ok(), "{:?}", serial_ok(&data));
    }

    #[test]
    fn serial_mutated(idx in 0usize..3, pos in any::<prop::sample::Index>(), byte in 1u8.., cut in any::<prop::sample::Index>()) {
        let enc = serial_seeds()[idx].clone();
        let mut chunk = chunk_of(&enc).to_vec();
        let p = pos.index(chunk.len());
        chunk[p] = byte;
        let c = cut.index(chunk.len() + 1);
        prop_assert!(serial_ok(&chunk[..c]).is_ok(), "{:?}", serial_ok(&chunk[..c]));
    }

    /// A body with a valid CRC but arbitrary content (what a buggy or hostile board sends) parses
    /// or is refused, never panics.
    #[test]
    fn serial_valid_crc_arbitrary_body(body in proptest::collection::vec(any::<u8>(), 0..120)) {
        let _ = DeviceFrame::parse_body(&body);
    }
}

#[test]
fn the_seeds_decode() {
    for s in seeds() {
        assert!(all_canonical(&s).is_ok());
    }
    for s in serial_seeds() {
        let mut scratch = Vec::new();
        assert!(DeviceFrame::decode_chunk(chunk_of(&s), &mut scratch).is_ok());
    }
}
