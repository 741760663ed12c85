//! The Arduino firmware, emulated: boots with a hello and the PROMs, then streams one sample frame
//! per acquisition cycle with its wrapping counter and `micros()`, relays trial markers, answers
//! PROM requests, and can be reset like the real board.

use std::collections::VecDeque;

use wakeline_schema::serial::{self, DeviceFrame, Hello, PromFrame, TrialMarker};
use wakeline_schema::Direction;

use crate::guide::Marker;
use crate::sim::{Simulator, Truth};

pub const FIRMWARE_VERSION: u16 = 1;

/// One frame the firmware emits, with the simulator time it is due and, for samples, the truth.
#[derive(Debug, Clone)]
pub struct Emitted {
    pub t_s: f64,
    pub frame: DeviceFrame,
    pub truth: Option<Truth>,
}

/// The board's `micros()`: the simulator's clock through the board's crystal error, from its last
/// boot, with the 4 µs resolution of a 16 MHz AVR, wrapping at 2³².
#[derive(Debug, Clone)]
struct DeviceClock {
    boot_t_s: f64,
    micros_at_boot: u32,
    rate: f64,
}

impl DeviceClock {
    fn micros(&self, t_s: f64) -> u32 {
        let us = ((t_s - self.boot_t_s) * self.rate * 1e6).max(0.0) as u64;
        let us = us - us % 4;
        (u64::from(self.micros_at_boot).wrapping_add(us) & 0xFFFF_FFFF) as u32
    }
}

#[derive(Debug)]
pub struct Firmware {
    sim: Simulator,
    markers: VecDeque<(f64, Marker)>,
    queue: VecDeque<Emitted>,
    counter: u16,
    clock: DeviceClock,
    /// Host command bytes not yet delimited.
    cmd_buf: Vec<u8>,
    boots: u32,
}

impl Firmware {
    pub fn new(sim: Simulator) -> Self {
        let sp = &sim.params().sensors;
        let clock = DeviceClock {
            boot_t_s: 0.0,
            micros_at_boot: sp.micros_at_boot,
            rate: 1.0 + sp.clock_ppm * 1e-6,
        };
        let counter = sp.counter_at_boot;
        let markers = if sim.params().firmware.relay_trial_markers {
            sim.markers().into_iter().collect()
        } else {
            VecDeque::new()
        };
        let mut fw = Self {
            sim,
            markers,
            queue: VecDeque::new(),
            counter,
            clock,
            cmd_buf: Vec::new(),
            boots: 0,
        };
        fw.boot(0.0);
        fw
    }

    pub fn simulator(&self) -> &Simulator {
        &self.sim
    }

    /// Number of boots so far (1 after construction).
    pub fn boots(&self) -> u32 {
        self.boots
    }

    fn boot(&mut self, t: f64) {
        self.boots += 1;
        let sp = &self.sim.params().sensors;
        self.queue.push_back(Emitted {
            t_s: t,
            frame: DeviceFrame::Hello(Hello {
                firmware_version: FIRMWARE_VERSION,
                sensors: self.sim.proms().len() as u8,
                osr: sp.osr,
                period_us: (sp.frame_period_s * 1e6).round() as u32,
            }),
            truth: None,
        });
        self.queue_proms(t);
    }

    fn queue_proms(&mut self, t: f64) {
        for (i, p) in self.sim.proms().iter().enumerate() {
            self.queue.push_back(Emitted {
                t_s: t,
                frame: DeviceFrame::Prom(PromFrame {
                    sensor: i as u8,
                    words: p.words,
                }),
                truth: None,
            });
        }
    }

    /// Reboots the board now: the counter restarts at 0 and `micros()` at 0, and it says hello again.
    pub fn reset(&mut self) {
        let t = self.sim.next_time();
        self.counter = 0;
        self.clock.boot_t_s = t;
        self.clock.micros_at_boot = 0;
        self.queue.clear();
        self.boot(t);
    }

    /// Feeds bytes the host wrote to the board.
    pub fn receive(&mut self, bytes: &[u8]) {
        for &b in bytes {
            if b != 0 {
                if self.cmd_buf.len() < 16 {
                    self.cmd_buf.push(b);
                }
                continue;
            }
            if serial::decode_command(&self.cmd_buf) == Some(serial::CMD_REQUEST_PROM) {
                let t = self.sim.next_time();
                self.queue_proms(t);
            }
            self.cmd_buf.clear();
        }
    }

    fn marker_frame(&self, t: f64, m: Marker) -> TrialMarker {
        let p = self.sim.params();
        let (kind, pass_index, direction) = match m {
            Marker::Start => (serial::MARKER_START, 0, 0),
            Marker::PropellerOn => (serial::MARKER_PROPELLER_ON, 0, 0),
            Marker::PassStart { index, direction } => (
                serial::MARKER_PASS_START,
                index as u16,
                u8::from(direction == Direction::N),
            ),
            Marker::PassEnd { index } => (serial::MARKER_PASS_END, index as u16, 0),
            Marker::Stop => (serial::MARKER_STOP_COMPLETED, 0, 0),
        };
        TrialMarker {
            kind,
            pass_index,
            direction,
            micros: self.clock.micros(t),
            y_mm: p.trial.y_mm.round() as u16,
            speed_mm_min: p.trial.speed_mm_min.round() as u16,
            repetitions: p.trial.repetitions as u16,
            x_limit_mm: p.guide.x_limit_mm.round() as u16,
            source: 0,
            seed: self.sim.seed(),
        }
    }

    /// The next frame, or `None` when the trial is over.
    pub fn next_frame(&mut self) -> Option<Emitted> {
        if let Some(e) = self.queue.pop_front() {
            return Some(e);
        }
        let t = self.sim.next_time();
        if let Some(&(tm, m)) = self.markers.front() {
            if tm <= t || self.sim.finished() {
                self.markers.pop_front();
                let tm = tm.min(t);
                return Some(Emitted {
                    t_s: tm,
                    frame: DeviceFrame::Trial(self.marker_frame(tm, m)),
                    truth: None,
                });
            }
        }
        let cycle = self.sim.step()?;
        let micros = self.clock.micros(cycle.truth.t_s);
        let raw = Simulator::raw_sample(&cycle, self.counter, micros);
        self.counter = self.counter.wrapping_add(1);
        Some(Emitted {
            t_s: cycle.truth.t_s,
            frame: DeviceFrame::Sample(raw),
            truth: Some(cycle.truth),
        })
    }
}
