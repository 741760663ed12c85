//! The Arduino ↔ edge serial protocol.
//!
//! Each frame is `COBS(body ‖ crc16_le(body)) ‖ 0x00`, where `body = type ‖ payload` and the CRC is
//! CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF). The firmware stays simple: it streams raw MS5837
//! D1/D2 words with its `micros()` time, a wrapping frame counter and the raw 10-bit laser ADC
//! value, sends the PROM at boot and on request, and forwards the guide controller's trial markers.
//! All arithmetic (compensation, unwrapping, clock mapping) is the edge's job.
//!
//! Integers are little-endian; D1/D2 travel as 3-byte little-endian words (the MS5837 ADC is 24-bit).

/// Longest encoded frame the protocol produces (body ≤ 64 bytes), with margin. A decoder that
/// has buffered more than this without a delimiter is looking at garbage.
pub const MAX_FRAME_BYTES: usize = 256;

pub const TYPE_SAMPLE: u8 = 0x01;
pub const TYPE_PROM: u8 = 0x02;
pub const TYPE_HELLO: u8 = 0x03;
pub const TYPE_TRIAL: u8 = 0x04;
pub const CMD_REQUEST_PROM: u8 = 0x10;

/// Maximum sensors per frame.
pub const MAX_SENSORS: usize = 8;

/// One acquisition cycle as the firmware reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawSample {
    /// Wrapping frame counter (u16).
    pub counter: u16,
    /// `micros()` at the start of the cycle (wraps every ≈ 71.6 min).
    pub micros: u32,
    /// Raw (D1, D2) per sensor, 24-bit each.
    pub d: Vec<(u32, u32)>,
    /// Raw 10-bit laser ADC.
    pub laser_adc: u16,
    /// Bit i set: sensor i failed to answer this cycle (its words are stale).
    pub flags: u8,
}

/// The 7 PROM words C0..C6 of one MS5837 (C0 holds the CRC-4 in bits 15..12).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromFrame {
    pub sensor: u8,
    pub words: [u16; 7],
}

/// Sent once at boot: announces a (re)start of the device stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Hello {
    pub firmware_version: u16,
    pub sensors: u8,
    /// MS5837 oversampling ratio (256…8192).
    pub osr: u16,
    /// Nominal frame period, µs.
    pub period_us: u32,
}

/// A trial marker from the guide controller (or the simulated testbed), relayed by the firmware.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TrialMarker {
    /// 0 start, 1 propeller on, 2 pass start, 3 pass end, 4 stop (completed), 5 stop (aborted).
    pub kind: u8,
    pub pass_index: u16,
    /// 0 = P (+x), 1 = N (−x).
    pub direction: u8,
    pub micros: u32,
    pub y_mm: u16,
    pub speed_mm_min: u16,
    pub repetitions: u16,
    pub x_limit_mm: u16,
    /// 0 testbed (seed valid), 1 guide, 2 operator.
    pub source: u8,
    pub seed: u64,
}

pub const MARKER_START: u8 = 0;
pub const MARKER_PROPELLER_ON: u8 = 1;
pub const MARKER_PASS_START: u8 = 2;
pub const MARKER_PASS_END: u8 = 3;
pub const MARKER_STOP_COMPLETED: u8 = 4;
pub const MARKER_STOP_ABORTED: u8 = 5;

/// Frames from the device.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeviceFrame {
    Sample(RawSample),
    Prom(PromFrame),
    Hello(Hello),
    Trial(TrialMarker),
}

/// Why one delimited chunk is not a frame.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("COBS decoding failed")]
    Cobs,
    #[error("frame too short ({0} bytes)")]
    TooShort(usize),
    #[error("CRC mismatch (frame says {expected:#06x}, body gives {actual:#06x})")]
    Crc { expected: u16, actual: u16 },
    #[error("unknown frame type {0:#04x}")]
    UnknownType(u8),
    #[error("frame type {kind:#04x} with bad length {len}")]
    BadLength { kind: u8, len: usize },
    #[error("{0} bytes without a delimiter")]
    Overflow(usize),
}

/// CRC-16/CCITT-FALSE.
pub fn crc16(data: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in data {
        crc ^= u16::from(b) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// COBS-encodes `data` into `out` (no delimiter appended).
pub fn cobs_encode(data: &[u8], out: &mut Vec<u8>) {
    let mut code_idx = out.len();
    out.push(0);
    let mut code: u8 = 1;
    for &b in data {
        if b == 0 {
            out[code_idx] = code;
            code_idx = out.len();
            out.push(0);
            code = 1;
        } else {
            out.push(b);
            code += 1;
            if code == 0xFF {
                out[code_idx] = code;
                code_idx = out.len();
                out.push(0);
                code = 1;
            }
        }
    }
    out[code_idx] = code;
}

/// COBS-decodes one chunk (without its delimiter) into `out`.
pub fn cobs_decode(data: &[u8], out: &mut Vec<u8>) -> Result<(), FrameError> {
    out.clear();
    let mut i = 0;
    while i < data.len() {
        let code = data[i] as usize;
        if code == 0 {
            return Err(FrameError::Cobs);
        }
        let end = i + code;
        if end > data.len() {
            return Err(FrameError::Cobs);
        }
        for &b in &data[i + 1..end] {
            if b == 0 {
                return Err(FrameError::Cobs);
            }
            out.push(b);
        }
        i = end;
        if code != 0xFF && i < data.len() {
            out.push(0);
        }
    }
    Ok(())
}

fn put_u24(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes()[..3]);
}

impl DeviceFrame {
    /// Appends the body (type ‖ payload) to `out`.
    pub fn write_body(&self, out: &mut Vec<u8>) {
        match self {
            DeviceFrame::Sample(s) => {
                out.push(TYPE_SAMPLE);
                out.extend_from_slice(&s.counter.to_le_bytes());
                out.extend_from_slice(&s.micros.to_le_bytes());
                out.push(s.d.len() as u8);
                for &(d1, d2) in &s.d {
                    put_u24(out, d1);
                    put_u24(out, d2);
                }
                out.extend_from_slice(&s.laser_adc.to_le_bytes());
                out.push(s.flags);
            }
            DeviceFrame::Prom(p) => {
                out.push(TYPE_PROM);
                out.push(p.sensor);
                for w in p.words {
                    out.extend_from_slice(&w.to_le_bytes());
                }
            }
            DeviceFrame::Hello(h) => {
                out.push(TYPE_HELLO);
                out.extend_from_slice(&h.firmware_version.to_le_bytes());
                out.push(h.sensors);
                out.extend_from_slice(&h.osr.to_le_bytes());
                out.extend_from_slice(&h.period_us.to_le_bytes());
            }
            DeviceFrame::Trial(t) => {
                out.push(TYPE_TRIAL);
                out.push(t.kind);
                out.extend_from_slice(&t.pass_index.to_le_bytes());
                out.push(t.direction);
                out.extend_from_slice(&t.micros.to_le_bytes());
                out.extend_from_slice(&t.y_mm.to_le_bytes());
                out.extend_from_slice(&t.speed_mm_min.to_le_bytes());
                out.extend_from_slice(&t.repetitions.to_le_bytes());
                out.extend_from_slice(&t.x_limit_mm.to_le_bytes());
                out.push(t.source);
                out.extend_from_slice(&t.seed.to_le_bytes());
            }
        }
    }

    /// Appends the complete wire frame (COBS, CRC, delimiter) to `out`.
    pub fn encode_into(&self, scratch: &mut Vec<u8>, out: &mut Vec<u8>) {
        scratch.clear();
        self.write_body(scratch);
        let crc = crc16(scratch);
        scratch.extend_from_slice(&crc.to_le_bytes());
        cobs_encode(scratch, out);
        out.push(0);
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(48);
        self.encode_into(&mut Vec::with_capacity(48), &mut out);
        out
    }

    /// Parses a decoded body (after COBS, CRC already stripped and checked).
    pub fn parse_body(body: &[u8]) -> Result<Self, FrameError> {
        let (&kind, p) = body.split_first().ok_or(FrameError::TooShort(0))?;
        let bad = || FrameError::BadLength {
            kind,
            len: body.len(),
        };
        let u16_at = |i: usize| u16::from_le_bytes([p[i], p[i + 1]]);
        let u24_at = |i: usize| u32::from_le_bytes([p[i], p[i + 1], p[i + 2], 0]);
        let u32_at = |i: usize| u32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]]);
        match kind {
            TYPE_SAMPLE => {
                if p.len() < 7 {
                    return Err(bad());
                }
                let n = p[6] as usize;
                if n > MAX_SENSORS || p.len() != 7 + 6 * n + 3 {
                    return Err(bad());
                }
                let d = (0..n)
                    .map(|i| (u24_at(7 + 6 * i), u24_at(10 + 6 * i)))
                    .collect();
                let tail = 7 + 6 * n;
                Ok(DeviceFrame::Sample(RawSample {
                    counter: u16_at(0),
                    micros: u32_at(2),
                    d,
                    laser_adc: u16_at(tail),
                    flags: p[tail + 2],
                }))
            }
            TYPE_PROM => {
                if p.len() != 15 {
                    return Err(bad());
                }
                let mut words = [0u16; 7];
                for (i, w) in words.iter_mut().enumerate() {
                    *w = u16_at(1 + 2 * i);
                }
                Ok(DeviceFrame::Prom(PromFrame {
                    sensor: p[0],
                    words,
                }))
            }
            TYPE_HELLO => {
                if p.len() != 9 {
                    return Err(bad());
                }
                Ok(DeviceFrame::Hello(Hello {
                    firmware_version: u16_at(0),
                    sensors: p[2],
                    osr: u16_at(3),
                    period_us: u32_at(5),
                }))
            }
            TYPE_TRIAL => {
                if p.len() != 25 {
                    return Err(bad());
                }
                let mut seed = [0u8; 8];
                seed.copy_from_slice(&p[17..25]);
                Ok(DeviceFrame::Trial(TrialMarker {
                    kind: p[0],
                    pass_index: u16_at(1),
                    direction: p[3],
                    micros: u32_at(4),
                    y_mm: u16_at(8),
                    speed_mm_min: u16_at(10),
                    repetitions: u16_at(12),
                    x_limit_mm: u16_at(14),
                    source: p[16],
                    seed: u64::from_le_bytes(seed),
                }))
            }
            other => Err(FrameError::UnknownType(other)),
        }
    }

    /// Decodes one delimited chunk (without the 0x00): COBS, CRC, body.
    pub fn decode_chunk(chunk: &[u8], scratch: &mut Vec<u8>) -> Result<Self, FrameError> {
        cobs_decode(chunk, scratch)?;
        if scratch.len() < 3 {
            return Err(FrameError::TooShort(scratch.len()));
        }
        let (body, crc) = scratch.split_at(scratch.len() - 2);
        let expected = u16::from_le_bytes([crc[0], crc[1]]);
        let actual = crc16(body);
        if expected != actual {
            return Err(FrameError::Crc { expected, actual });
        }
        Self::parse_body(body)
    }
}

/// Encodes a host → device command frame.
pub fn encode_command(cmd: u8) -> Vec<u8> {
    let mut body = vec![cmd];
    let crc = crc16(&body);
    body.extend_from_slice(&crc.to_le_bytes());
    let mut out = Vec::with_capacity(6);
    cobs_encode(&body, &mut out);
    out.push(0);
    out
}

/// Decodes a host → device command chunk (without delimiter).
pub fn decode_command(chunk: &[u8]) -> Option<u8> {
    let mut body = Vec::with_capacity(4);
    cobs_decode(chunk, &mut body).ok()?;
    if body.len() != 3 || crc16(&body[..1]) != u16::from_le_bytes([body[1], body[2]]) {
        return None;
    }
    Some(body[0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn crc16_check_value() {
        // The catalogue check value of CRC-16/CCITT-FALSE.
        assert_eq!(crc16(b"123456789"), 0x29B1);
    }

    #[test]
    fn cobs_known_vectors() {
        let cases: &[(&[u8], &[u8])] = &[
            (&[0x00], &[0x01, 0x01]),
            (&[0x00, 0x00], &[0x01, 0x01, 0x01]),
            (&[0x11, 0x22, 0x00, 0x33], &[0x03, 0x11, 0x22, 0x02, 0x33]),
            (&[0x11, 0x00, 0x00, 0x00], &[0x02, 0x11, 0x01, 0x01, 0x01]),
        ];
        for (raw, enc) in cases {
            let mut out = Vec::new();
            cobs_encode(raw, &mut out);
            assert_eq!(&out, enc);
            let mut dec = Vec::new();
            cobs_decode(enc, &mut dec).expect("valid");
            assert_eq!(&dec, raw);
        }
    }

    fn sample() -> DeviceFrame {
        DeviceFrame::Sample(RawSample {
            counter: 65535,
            micros: u32::MAX - 5,
            d: vec![(0xFF_FFFF, 0), (6465444, 8077636), (1, 2)],
            laser_adc: 1023,
            flags: 0b010,
        })
    }

    #[test]
    fn frames_round_trip() {
        let frames = [
            sample(),
            DeviceFrame::Prom(PromFrame {
                sensor: 2,
                words: [0, 46372, 43981, 29059, 27842, 31553, 28165],
            }),
            DeviceFrame::Hello(Hello {
                firmware_version: 3,
                sensors: 3,
                osr: 4096,
                period_us: 20_000,
            }),
            DeviceFrame::Trial(TrialMarker {
                kind: MARKER_PASS_START,
                pass_index: 7,
                direction: 1,
                micros: 123,
                y_mm: 250,
                speed_mm_min: 600,
                repetitions: 10,
                x_limit_mm: 175,
                source: 0,
                seed: u64::MAX,
            }),
        ];
        let mut scratch = Vec::new();
        for f in frames {
            let wire = f.encode();
            assert_eq!(wire.last(), Some(&0));
            assert!(!wire[..wire.len() - 1].contains(&0));
            assert!(wire.len() <= MAX_FRAME_BYTES);
            let back =
                DeviceFrame::decode_chunk(&wire[..wire.len() - 1], &mut scratch).expect("decodes");
            assert_eq!(back, f);
        }
    }

    #[test]
    fn single_bit_errors_are_caught() {
        let wire = sample().encode();
        let mut scratch = Vec::new();
        let body = &wire[..wire.len() - 1];
        for i in 0..body.len() {
            for bit in 0..8 {
                let mut w = body.to_vec();
                w[i] ^= 1 << bit;
                if let Ok(f) = DeviceFrame::decode_chunk(&w, &mut scratch) {
                    panic!("bit flip at byte {i} bit {bit} accepted as {f:?}");
                }
            }
        }
    }

    #[test]
    fn commands_round_trip() {
        let c = encode_command(CMD_REQUEST_PROM);
        assert_eq!(decode_command(&c[..c.len() - 1]), Some(CMD_REQUEST_PROM));
        assert_eq!(decode_command(&[1, 2, 3]), None);
    }

    proptest! {
        #[test]
        fn cobs_round_trips(data in proptest::collection::vec(any::<u8>(), 0..600)) {
            let mut enc = Vec::new();
            cobs_encode(&data, &mut enc);
            prop_assert!(!enc.contains(&0));
            let mut dec = Vec::new();
            cobs_decode(&enc, &mut dec).expect("own encoding decodes");
            prop_assert_eq!(dec, data);
        }

        #[test]
        fn arbitrary_chunks_never_panic(data in proptest::collection::vec(any::<u8>(), 0..300)) {
            let mut scratch = Vec::new();
            let _ = DeviceFrame::decode_chunk(&data, &mut scratch);
            let _ = decode_command(&data);
        }
    }
}
