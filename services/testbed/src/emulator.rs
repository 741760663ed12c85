//! The Arduino emulator's byte stream: firmware frames encoded for the wire, with optional fault
//! injection (corrupt bytes, truncated frames, line noise, board resets) at chosen sample frames.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use wakeline_schema::serial::DeviceFrame;

use crate::firmware::{Emitted, Firmware};
use crate::rng::Rng;
use crate::sim::Truth;

/// A fault to inject at a sample frame (counted from 0 over the whole stream).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fault {
    /// Flip random bits in this frame's bytes (the CRC must catch it).
    Corrupt,
    /// Cut the frame off half-way, delimiter included (it runs into the next frame).
    Truncate,
    /// Insert a burst of random line noise before this frame.
    Noise,
    /// Reset the board before this frame.
    Reset,
}

/// Faults by sample index.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct FaultPlan(pub BTreeMap<u64, Fault>);

impl FaultPlan {
    /// Parses `INDEX:KIND,INDEX:KIND` (kinds: corrupt, truncate, noise, reset).
    pub fn parse(s: &str) -> Result<Self, String> {
        let mut plan = BTreeMap::new();
        for item in s.split(',').filter(|x| !x.trim().is_empty()) {
            let (i, k) = item
                .split_once(':')
                .ok_or_else(|| format!("fault {item:?}: expected INDEX:KIND"))?;
            let i: u64 = i
                .trim()
                .parse()
                .map_err(|_| format!("fault {item:?}: bad frame index"))?;
            let k = match k.trim() {
                "corrupt" => Fault::Corrupt,
                "truncate" => Fault::Truncate,
                "noise" => Fault::Noise,
                "reset" => Fault::Reset,
                other => return Err(format!("fault {item:?}: unknown kind {other:?}")),
            };
            plan.insert(i, k);
        }
        Ok(Self(plan))
    }
}

/// One sample as the emulator sent it.
#[derive(Debug, Clone)]
pub struct SentSample {
    pub index: u64,
    pub counter: u16,
    pub micros: u32,
    pub truth: Truth,
    /// False if a fault destroyed this frame on the wire.
    pub intact: bool,
}

/// Bytes for the wire, due at simulator time `t_s`.
#[derive(Debug, Clone)]
pub struct Chunk {
    pub t_s: f64,
    pub bytes: Vec<u8>,
    pub sample: Option<SentSample>,
    pub frame: DeviceFrame,
}

#[derive(Debug)]
pub struct Emulator {
    fw: Firmware,
    faults: FaultPlan,
    rng: Rng,
    scratch: Vec<u8>,
    samples: u64,
    /// A truncated frame has no delimiter, so the frame after it is swallowed into the same
    /// garbage chunk: that frame is lost too.
    swallow_next: bool,
}

impl Emulator {
    pub fn new(fw: Firmware, faults: FaultPlan) -> Self {
        let seed = fw.simulator().seed();
        Self {
            fw,
            faults,
            rng: Rng::fork(seed, 99),
            scratch: Vec::with_capacity(64),
            samples: 0,
            swallow_next: false,
        }
    }

    pub fn firmware(&self) -> &Firmware {
        &self.fw
    }

    /// Host → board bytes (commands).
    pub fn receive(&mut self, bytes: &[u8]) {
        self.fw.receive(bytes);
    }

    /// Resets the board now (as a fault at the transport level would).
    pub fn reset(&mut self) {
        self.fw.reset();
    }

    /// The next chunk of wire bytes, or `None` at the end of the trial.
    pub fn next_chunk(&mut self) -> Option<Chunk> {
        // A reset fault takes effect before the sample it is attached to is produced.
        if self.faults.0.get(&self.samples) == Some(&Fault::Reset) {
            self.faults.0.remove(&self.samples);
            self.fw.reset();
        }
        let Emitted { t_s, frame, truth } = self.fw.next_frame()?;
        let mut bytes = Vec::new();
        let mut sample = None;
        let swallowed = std::mem::take(&mut self.swallow_next);
        let mut wire = Vec::with_capacity(48);
        frame.encode_into(&mut self.scratch, &mut wire);
        if let (DeviceFrame::Sample(raw), Some(truth)) = (&frame, truth) {
            let index = self.samples;
            self.samples += 1;
            let mut intact = !swallowed;
            match self.faults.0.get(&index) {
                Some(Fault::Corrupt) => {
                    let body = wire.len() - 1;
                    for _ in 0..3 {
                        let at = (self.rng.next_u64() % body as u64) as usize;
                        wire[at] ^= 1 << (self.rng.next_u64() % 8);
                    }
                    // A flip can create a 0x00 that splits the frame; either way it is lost.
                    intact = false;
                }
                Some(Fault::Truncate) => {
                    wire.truncate(wire.len() / 2);
                    self.swallow_next = true;
                    intact = false;
                }
                Some(Fault::Noise) => {
                    let n = 5 + (self.rng.next_u64() % 40) as usize;
                    let noise: Vec<u8> = (0..n).map(|_| self.rng.next_u64() as u8).collect();
                    bytes.extend_from_slice(&noise);
                    // Terminate the noise so that this frame itself survives.
                    bytes.push(0);
                }
                _ => {}
            }
            sample = Some(SentSample {
                index,
                counter: raw.counter,
                micros: raw.micros,
                truth,
                intact,
            });
        }
        bytes.extend_from_slice(&wire);
        Some(Chunk {
            t_s,
            bytes,
            sample,
            frame,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::TestbedParams;
    use crate::sim::Simulator;

    fn emulator(faults: &str) -> Emulator {
        let mut p = TestbedParams::default();
        p.trial.repetitions = 1;
        p.trial.still_water_s = 1.0;
        p.trial.spinup_s = 1.0;
        let sim = Simulator::new(p, 11).expect("valid");
        Emulator::new(Firmware::new(sim), FaultPlan::parse(faults).expect("plan"))
    }

    #[test]
    fn stream_starts_with_hello_and_proms_and_is_reproducible() {
        let collect = |mut e: Emulator| {
            let mut all = Vec::new();
            while let Some(c) = e.next_chunk() {
                all.extend_from_slice(&c.bytes);
            }
            all
        };
        let mut e = emulator("");
        let first: Vec<DeviceFrame> = (0..4)
            .filter_map(|_| e.next_chunk())
            .map(|c| c.frame)
            .collect();
        assert!(matches!(first[0], DeviceFrame::Hello(_)));
        assert!(first[1..].iter().all(|f| matches!(f, DeviceFrame::Prom(_))));
        assert_eq!(
            collect(emulator("")),
            collect(emulator("")),
            "same seed, same bytes"
        );
    }

    #[test]
    fn fault_plan_parses() {
        let p = FaultPlan::parse("10:corrupt, 20:reset,30:truncate,40:noise").expect("valid");
        assert_eq!(p.0.len(), 4);
        assert!(FaultPlan::parse("x:reset").is_err());
        assert!(FaultPlan::parse("1:explode").is_err());
    }
}
