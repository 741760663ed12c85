//! Bytes → frames. The decoder owns its buffer and hands out whole frames: "not enough bytes
//! yet" is a normal state, a corrupt chunk is counted and skipped (the next 0x00 resynchronises),
//! and nothing here can panic on any input.

use wakeline_schema::serial::{DeviceFrame, FrameError, MAX_FRAME_BYTES};

/// Decoding outcomes, counted.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct FrameCounters {
    pub bytes: u64,
    pub frames: u64,
    pub cobs_errors: u64,
    pub crc_errors: u64,
    pub length_errors: u64,
    pub unknown_types: u64,
    pub overflows: u64,
}

impl FrameCounters {
    /// Chunks that were not frames, whatever the reason.
    pub fn corrupt(&self) -> u64 {
        self.cobs_errors
            + self.crc_errors
            + self.length_errors
            + self.unknown_types
            + self.overflows
    }
}

#[derive(Debug, Default)]
pub struct FrameDecoder {
    buf: Vec<u8>,
    scratch: Vec<u8>,
    /// Skipping an overlong run until the next delimiter.
    discarding: bool,
    pub counters: FrameCounters,
}

impl FrameDecoder {
    pub fn new() -> Self {
        Self {
            buf: Vec::with_capacity(MAX_FRAME_BYTES),
            scratch: Vec::with_capacity(MAX_FRAME_BYTES),
            ..Default::default()
        }
    }

    /// Drops any partial frame (after a reconnect the old bytes belong to nothing).
    pub fn clear(&mut self) {
        self.buf.clear();
        self.discarding = false;
    }

    fn count(&mut self, e: &FrameError) {
        let c = &mut self.counters;
        match e {
            FrameError::Cobs => c.cobs_errors += 1,
            FrameError::Crc { .. } => c.crc_errors += 1,
            FrameError::TooShort(_) | FrameError::BadLength { .. } => c.length_errors += 1,
            FrameError::UnknownType(_) => c.unknown_types += 1,
            FrameError::Overflow(_) => c.overflows += 1,
        }
    }

    /// Feeds bytes; calls `on` for every complete chunk (a frame or the reason it is not one).
    pub fn push(&mut self, bytes: &[u8], mut on: impl FnMut(Result<DeviceFrame, FrameError>)) {
        self.counters.bytes += bytes.len() as u64;
        let mut rest = bytes;
        while !rest.is_empty() {
            match rest.iter().position(|&b| b == 0) {
                None => {
                    if !self.discarding {
                        self.buf.extend_from_slice(rest);
                        if self.buf.len() > MAX_FRAME_BYTES {
                            let e = FrameError::Overflow(self.buf.len());
                            self.count(&e);
                            on(Err(e));
                            self.buf.clear();
                            self.discarding = true;
                        }
                    }
                    return;
                }
                Some(i) => {
                    let (head, tail) = rest.split_at(i);
                    rest = &tail[1..];
                    if self.discarding {
                        self.discarding = false;
                        self.buf.clear();
                        continue;
                    }
                    let result = if self.buf.is_empty() {
                        if head.is_empty() {
                            continue; // idle delimiters
                        }
                        if head.len() > MAX_FRAME_BYTES {
                            Err(FrameError::Overflow(head.len()))
                        } else {
                            DeviceFrame::decode_chunk(head, &mut self.scratch)
                        }
                    } else {
                        self.buf.extend_from_slice(head);
                        let chunk = std::mem::take(&mut self.buf);
                        let r = if chunk.len() > MAX_FRAME_BYTES {
                            Err(FrameError::Overflow(chunk.len()))
                        } else {
                            DeviceFrame::decode_chunk(&chunk, &mut self.scratch)
                        };
                        self.buf = chunk;
                        self.buf.clear();
                        r
                    };
                    match &result {
                        Ok(_) => self.counters.frames += 1,
                        Err(e) => self.count(e),
                    }
                    on(result);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use wakeline_schema::serial::{Hello, RawSample};

    fn sample(counter: u16) -> DeviceFrame {
        DeviceFrame::Sample(RawSample {
            counter,
            micros: 7,
            d: vec![(1, 2), (3, 4), (5, 6)],
            laser_adc: 512,
            flags: 0,
        })
    }

    fn decode_all(bytes: &[u8], split: usize) -> (Vec<DeviceFrame>, FrameCounters) {
        let mut d = FrameDecoder::new();
        let mut out = Vec::new();
        for c in bytes.chunks(split.max(1)) {
            d.push(c, |r| {
                if let Ok(f) = r {
                    out.push(f)
                }
            });
        }
        (out, d.counters)
    }

    #[test]
    fn frames_survive_any_split() {
        let mut wire = Vec::new();
        for i in 0..20 {
            wire.extend(sample(i).encode());
        }
        for split in [1, 2, 3, 7, 33, 1000] {
            let (f, c) = decode_all(&wire, split);
            assert_eq!(f.len(), 20, "split {split}");
            assert_eq!(c.corrupt(), 0);
        }
    }

    #[test]
    fn corruption_costs_only_the_hit_frame() {
        let mut wire = Vec::new();
        wire.extend_from_slice(&[0x55, 0x13, 0x99, 0x00]); // joined mid-frame: the tail of a frame
        wire.extend(sample(0).encode());
        let mut bad = sample(1).encode();
        bad[5] ^= 0x40;
        wire.extend(bad);
        let mut cut = sample(2).encode();
        cut.truncate(10);
        wire.extend(cut); // runs into frame 3: both lost
        wire.extend(sample(3).encode());
        wire.extend(vec![0xAB; 600]); // line noise longer than any frame
        wire.push(0);
        wire.extend(sample(4).encode());
        wire.extend(
            DeviceFrame::Hello(Hello {
                firmware_version: 1,
                sensors: 3,
                osr: 4096,
                period_us: 20000,
            })
            .encode(),
        );
        let (f, c) = decode_all(&wire, 5);
        assert_eq!(f.len(), 3, "{f:?}");
        assert!(matches!(f[0], DeviceFrame::Sample(ref s) if s.counter == 0));
        assert!(matches!(f[1], DeviceFrame::Sample(ref s) if s.counter == 4));
        assert!(matches!(f[2], DeviceFrame::Hello(_)));
        assert_eq!(c.overflows, 1);
        assert!(c.corrupt() >= 4, "{c:?}");
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]
        /// Arbitrary bytes, in arbitrary pieces, never panic and never stall the decoder: a valid
        /// frame after them is still decoded.
        #[test]
        fn arbitrary_bytes_then_a_frame(data in proptest::collection::vec(any::<u8>(), 0..2000), split in 1usize..64) {
            let mut wire = data.clone();
            wire.push(0);
            wire.extend(sample(9).encode());
            let (f, _) = decode_all(&wire, split);
            prop_assert!(matches!(f.last(), Some(DeviceFrame::Sample(s)) if s.counter == 9));
        }
    }
}
