//! Frames → messages: MS5837 compensation, counter and clock unwrapping, debiasing, trial
//! bookkeeping. Pure logic (no I/O), so every fault path is unit-testable.

use wakeline_schema::serial::{self, DeviceFrame, RawSample, TrialMarker};
use wakeline_schema::{
    Direction, PressureSample, RangeSample, RobotId, SensorReading, TrialConfig, TrialEvent,
    TrialEventKind, TrialSource,
};
use wakeline_sensors::{laser, ms5837::Prom};

use crate::clock::{ClockMap, Unwrapper};
use crate::debias::Baseline;
use crate::frame::{FrameCounters, FrameDecoder};

/// Where the acquisition's output goes (zenoh in the service, a Vec in tests).
pub trait Sink {
    fn pressure(&mut self, s: &PressureSample);
    fn range(&mut self, s: &RangeSample);
    fn trial(&mut self, e: &TrialEvent);
    /// Bytes to send to the device.
    fn command(&mut self, bytes: &[u8]);
}

/// What the acquisition counts, beyond the frame decoder's own counters.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct AcqCounters {
    pub samples: u64,
    /// Frames missing according to the device counter.
    pub lost_frames: u64,
    /// Number of counter jumps (each may lose several frames).
    pub gaps: u64,
    pub duplicates: u64,
    /// Board resets seen (hello after data, or the counter running backwards).
    pub resets: u64,
    /// Link re-opened after a loss (set by the service).
    pub reconnects: u64,
    /// Silences longer than the stall timeout (set by the service).
    pub stalls: u64,
    pub prom_errors: u64,
    /// Samples dropped because the PROM was not known yet.
    pub uncalibrated: u64,
    /// Samples where the firmware flagged a sensor that did not answer.
    pub sensor_faults: u64,
    pub trial_events: u64,
    /// Discontinuities: the epoch number published with every sample.
    pub epoch: u32,
}

#[derive(Debug, Clone)]
pub struct AcqConfig {
    pub robot: RobotId,
    /// Laser range at x = 0, mm.
    pub laser_centre_mm: f64,
    /// Baseline length when no trial markers arrive, samples.
    pub fallback_baseline_samples: u64,
}

#[derive(Debug)]
pub struct Acquisition {
    cfg: AcqConfig,
    decoder: FrameDecoder,
    pending: Vec<DeviceFrame>,
    proms: Vec<Option<Prom>>,
    counter: Unwrapper<16>,
    micros: Unwrapper<32>,
    last_micros_raw: u32,
    /// Unwrapped device time of the last sample, µs.
    last_device_us: u64,
    clock: ClockMap,
    baseline: Baseline,
    seq: Option<u64>,
    fresh_epoch: bool,
    seen_data: bool,
    /// A hello announced the sensor count (otherwise it is learnt from the stream).
    seen_hello: bool,
    trial: Option<(String, TrialConfig)>,
    trials_started: u64,
    /// Start-up time, ms since the Unix epoch: part of every trial id, so ids of two runs of the
    /// edge differ even within one second.
    boot_unix_ms: u64,
    pub counters: AcqCounters,
    debiased: Vec<f32>,
}

impl Acquisition {
    pub fn new(cfg: AcqConfig) -> Self {
        let fallback = cfg.fallback_baseline_samples;
        Self {
            cfg,
            decoder: FrameDecoder::new(),
            pending: Vec::with_capacity(8),
            proms: vec![None; 3],
            counter: Unwrapper::default(),
            micros: Unwrapper::default(),
            last_micros_raw: 0,
            last_device_us: 0,
            clock: ClockMap::new(),
            baseline: Baseline::new(3, fallback),
            seq: None,
            fresh_epoch: true,
            seen_data: false,
            seen_hello: false,
            trial: None,
            trials_started: 0,
            boot_unix_ms: wakeline_common::unix_ns() / 1_000_000,
            counters: AcqCounters::default(),
            debiased: Vec::new(),
        }
    }

    pub fn frame_counters(&self) -> FrameCounters {
        self.decoder.counters
    }

    pub fn calibrated(&self) -> bool {
        self.proms.iter().all(Option::is_some)
    }

    pub fn clock_skew_ppm(&self) -> f64 {
        self.clock.skew_ppm()
    }

    /// The link was re-opened: partial bytes are void and the stream is discontinuous. The PROM is
    /// kept (same board) but re-requested.
    pub fn link_restarted(&mut self, sink: &mut impl Sink) {
        self.decoder.clear();
        self.new_epoch();
        sink.command(&serial::encode_command(serial::CMD_REQUEST_PROM));
    }

    /// A trial event published by the trial controller (the guide's PC, an operator) rather than
    /// relayed by the board: it drives the still-water baseline the same way.
    pub fn external_trial_event(&mut self, e: &TrialEvent) {
        match e.kind {
            TrialEventKind::Start => {
                tracing::info!(trial = %e.trial_id, "trial started by the controller: collecting still water");
                self.baseline.start_trial();
            }
            TrialEventKind::PropellerOn => {
                tracing::info!(trial = %e.trial_id, "propeller on: baseline frozen");
                self.baseline.propeller_on();
            }
            _ => {}
        }
        self.counters.trial_events += 1;
    }

    /// Asks the device for its PROM (after a stall, or at start-up).
    pub fn request_prom(&self, sink: &mut impl Sink) {
        sink.command(&serial::encode_command(serial::CMD_REQUEST_PROM));
    }

    /// The counter or `micros()` ran backwards without a hello: the board restarted and its hello
    /// was lost. Count it, start a new epoch, and take this sample's counter as the first of it.
    fn missed_reset(&mut self, s: &RawSample) {
        self.counters.resets += 1;
        self.new_epoch();
        let _ = self.counter.push(u64::from(s.counter));
    }

    fn new_epoch(&mut self) {
        if self.seen_data {
            self.counters.epoch += 1;
        }
        self.counter.reset();
        self.micros.reset();
        self.clock.reset();
        self.fresh_epoch = true;
    }

    /// Feeds bytes that arrived at `host_ns`.
    pub fn push(&mut self, bytes: &[u8], host_ns: u64, sink: &mut impl Sink) {
        let mut pending = std::mem::take(&mut self.pending);
        // Corrupt chunks are already counted by the decoder; only frames go on.
        self.decoder.push(bytes, |r| pending.extend(r.ok()));
        for frame in pending.drain(..) {
            self.handle(frame, host_ns, sink);
        }
        self.pending = pending;
    }

    fn handle(&mut self, frame: DeviceFrame, host_ns: u64, sink: &mut impl Sink) {
        match frame {
            DeviceFrame::Hello(h) => {
                if self.seen_data {
                    self.counters.resets += 1;
                    tracing::warn!(resets = self.counters.resets, "board reset");
                }
                self.new_epoch();
                self.seen_hello = true;
                self.proms = vec![None; usize::from(h.sensors).clamp(1, serial::MAX_SENSORS)];
                tracing::info!(
                    firmware = h.firmware_version,
                    sensors = h.sensors,
                    osr = h.osr,
                    period_us = h.period_us,
                    "board hello"
                );
            }
            DeviceFrame::Prom(p) => {
                // Joined without a hello: learn the sensor count from the PROMs themselves.
                let idx = usize::from(p.sensor);
                if idx >= self.proms.len() && idx < serial::MAX_SENSORS && !self.seen_hello {
                    self.proms.resize(idx + 1, None);
                }
                self.prom(p, sink);
            }
            DeviceFrame::Sample(s) => self.sample(s, host_ns, sink),
            DeviceFrame::Trial(m) => self.marker(m, host_ns, sink),
        }
    }

    fn prom(&mut self, p: serial::PromFrame, sink: &mut impl Sink) {
        match (
            Prom::new(p.words),
            self.proms.get_mut(usize::from(p.sensor)),
        ) {
            (Ok(prom), Some(slot)) => *slot = Some(prom),
            (Ok(_), None) => self.counters.prom_errors += 1,
            (Err(e), _) => {
                self.counters.prom_errors += 1;
                tracing::warn!(sensor = p.sensor, error = %e, "bad PROM; requesting it again");
                self.request_prom(sink);
            }
        }
    }

    fn sample(&mut self, s: RawSample, host_ns: u64, sink: &mut impl Sink) {
        if s.d.len() != self.proms.len()
            && !self.seen_hello
            && (1..=serial::MAX_SENSORS).contains(&s.d.len())
        {
            // Joined without a hello: the samples say how many sensors there are.
            self.proms.resize(s.d.len(), None);
        }
        if s.d.len() != self.proms.len() || !self.calibrated() {
            self.counters.uncalibrated += 1;
            if self.counters.uncalibrated % 50 == 1 {
                self.request_prom(sink);
            }
            return;
        }
        let step = match self.counter.push(u64::from(s.counter)) {
            Some((_, step)) => step,
            None => {
                self.missed_reset(&s);
                0
            }
        };
        if !self.fresh_epoch && step == 0 {
            self.counters.duplicates += 1;
            return;
        }
        let device_us = match self.micros.push(u64::from(s.micros)) {
            Some((v, _)) => v,
            None => {
                self.missed_reset(&s);
                self.micros.push(u64::from(s.micros)).map_or(0, |x| x.0)
            }
        };
        self.last_micros_raw = s.micros;
        self.last_device_us = device_us;
        if step > 1 && !self.fresh_epoch {
            self.counters.gaps += 1;
            self.counters.lost_frames += step - 1;
        }
        let seq = match self.seq {
            None => 0,
            Some(prev) if self.fresh_epoch => prev + 1,
            Some(prev) => prev + step,
        };
        self.seq = Some(seq);
        self.fresh_epoch = false;
        self.seen_data = true;
        if s.flags != 0 {
            self.counters.sensor_faults += 1;
        }
        let host_time_ns = self.clock.observe(device_us, host_ns);

        let mut pressures = [0i32; serial::MAX_SENSORS];
        let mut readings = Vec::with_capacity(s.d.len());
        for (i, (&(d1, d2), prom)) in s.d.iter().zip(&self.proms).enumerate() {
            let (temp, p) = prom
                .as_ref()
                .map(|p| p.compensate(d1, d2))
                .unwrap_or((0, 0));
            pressures[i] = p;
            readings.push(SensorReading {
                d1,
                d2,
                temp_centi_c: temp,
                pressure_pa: p,
                debiased_pa: 0.0,
            });
        }
        let n = readings.len();
        self.debiased.resize(n, 0.0);
        self.baseline.apply(&pressures[..n], &mut self.debiased);
        for (r, &d) in readings.iter_mut().zip(&self.debiased) {
            r.debiased_pa = d;
        }
        self.counters.samples += 1;
        let epoch = self.counters.epoch;
        sink.pressure(&PressureSample {
            seq,
            epoch,
            device_time_us: device_us,
            host_time_ns,
            sensors: readings,
            baseline_ready: self.baseline.is_ready(),
        });
        let range_mm = laser::adc_to_mm(s.laser_adc);
        sink.range(&RangeSample {
            seq,
            epoch,
            device_time_us: device_us,
            host_time_ns,
            adc: s.laser_adc,
            range_mm: range_mm as f32,
            x_mm: (range_mm - self.cfg.laser_centre_mm) as f32,
        });
    }

    fn marker(&mut self, m: TrialMarker, host_ns: u64, sink: &mut impl Sink) {
        let config = TrialConfig {
            y_mm: f32::from(m.y_mm),
            speed_mm_min: f32::from(m.speed_mm_min),
            repetitions: u32::from(m.repetitions),
            x_limit_mm: f32::from(m.x_limit_mm),
            source: match m.source {
                0 => TrialSource::Testbed { seed: m.seed },
                1 => TrialSource::Guide,
                _ => TrialSource::Operator,
            },
        };
        let kind = match m.kind {
            serial::MARKER_START => TrialEventKind::Start,
            serial::MARKER_PROPELLER_ON => TrialEventKind::PropellerOn,
            serial::MARKER_PASS_START => TrialEventKind::PassStart {
                index: u32::from(m.pass_index),
                direction: if m.direction == 0 {
                    Direction::P
                } else {
                    Direction::N
                },
            },
            serial::MARKER_PASS_END => TrialEventKind::PassEnd {
                index: u32::from(m.pass_index),
            },
            serial::MARKER_STOP_COMPLETED => TrialEventKind::Stop {
                completed: true,
                reason: "completed".into(),
            },
            serial::MARKER_STOP_ABORTED => TrialEventKind::Stop {
                completed: false,
                reason: "aborted by the guide".into(),
            },
            other => {
                tracing::warn!(kind = other, "unknown trial marker ignored");
                return;
            }
        };
        match kind {
            TrialEventKind::Start => {
                self.trials_started += 1;
                let id = format!(
                    "{}-{}-{:04}",
                    self.cfg.robot, self.boot_unix_ms, self.trials_started
                );
                self.trial = Some((id, config.clone()));
                self.baseline.start_trial();
            }
            TrialEventKind::PropellerOn => self.baseline.propeller_on(),
            _ => {}
        }
        if self.trial.is_none() {
            // Joined mid-trial: give it an id anyway so its events group together.
            self.trials_started += 1;
            let id = format!(
                "{}-{}-{:04}-joined",
                self.cfg.robot, self.boot_unix_ms, self.trials_started
            );
            self.trial = Some((id, config.clone()));
        }
        let trial_id = self.trial.as_ref().map(|t| t.0.clone()).unwrap_or_default();
        // The marker's micros is near the last sample's: unwrap it relative to that.
        let delta = i64::from(m.micros.wrapping_sub(self.last_micros_raw) as i32);
        let device_time_us = (self.last_device_us as i64 + delta).max(0) as u64;
        let host_time_ns = if self.seen_data {
            self.clock.map(device_time_us)
        } else {
            host_ns
        };
        self.counters.trial_events += 1;
        let stop = matches!(kind, TrialEventKind::Stop { .. });
        sink.trial(&TrialEvent {
            trial_id,
            kind,
            device_time_us,
            host_time_ns,
            config,
        });
        if stop {
            self.trial = None;
        }
    }
}

/// A sink that keeps everything (tests, tools).
#[derive(Debug, Default)]
pub struct VecSink {
    pub pressure: Vec<PressureSample>,
    pub range: Vec<RangeSample>,
    pub trial: Vec<TrialEvent>,
    pub commands: Vec<Vec<u8>>,
}

impl Sink for VecSink {
    fn pressure(&mut self, s: &PressureSample) {
        self.pressure.push(s.clone());
    }
    fn range(&mut self, s: &RangeSample) {
        self.range.push(s.clone());
    }
    fn trial(&mut self, e: &TrialEvent) {
        self.trial.push(e.clone());
    }
    fn command(&mut self, bytes: &[u8]) {
        self.commands.push(bytes.to_vec());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wakeline_testbed::{emulator, FaultPlan, TestbedParams};

    fn params() -> TestbedParams {
        let mut p = TestbedParams::default();
        p.trial.repetitions = 1;
        p.trial.still_water_s = 2.0;
        p.trial.spinup_s = 1.0;
        p.sensors.counter_at_boot = 65_000; // wraps during the trial
        p.sensors.micros_at_boot = u32::MAX - 3_000_000; // wraps 3 s in
        p
    }

    fn acq() -> Acquisition {
        Acquisition::new(AcqConfig {
            robot: RobotId::new("t1").expect("valid"),
            laser_centre_mm: 400.0,
            fallback_baseline_samples: 250,
        })
    }

    /// Runs a whole emulated trial through the acquisition, returning what was sent and received.
    fn run(faults: &str) -> (Vec<wakeline_testbed::SentSample>, VecSink, Acquisition) {
        let mut emu =
            emulator(params(), 3, FaultPlan::parse(faults).expect("plan")).expect("valid");
        let mut a = acq();
        let mut sink = VecSink::default();
        let mut sent = Vec::new();
        let mut t_ns = 1_000_000_000_000u64;
        while let Some(c) = emu.next_chunk() {
            t_ns += 20_000_000;
            a.push(&c.bytes, t_ns, &mut sink);
            for cmd in sink.commands.drain(..) {
                emu.receive(&cmd);
            }
            sent.extend(c.sample);
        }
        (sent, sink, a)
    }

    #[test]
    fn clean_trial_is_delivered_exactly() {
        let (sent, sink, a) = run("");
        assert_eq!(sink.pressure.len(), sent.len());
        for (s, got) in sent.iter().zip(&sink.pressure) {
            for (i, r) in got.sensors.iter().enumerate() {
                assert!((f64::from(r.pressure_pa) - s.truth.pressure_pa[i]).abs() <= 1.0);
            }
        }
        // seq is contiguous through the counter and micros wrap-arounds.
        assert!(sink.pressure.windows(2).all(|w| w[1].seq == w[0].seq + 1));
        assert!(sink
            .pressure
            .windows(2)
            .all(|w| w[1].device_time_us > w[0].device_time_us));
        assert!(sink
            .pressure
            .windows(2)
            .all(|w| w[1].host_time_ns >= w[0].host_time_ns));
        assert_eq!(a.counters.epoch, 0);
        assert_eq!(a.counters.lost_frames, 0);
        assert_eq!(a.frame_counters().corrupt(), 0);
        // Trial events: start, propeller on, two passes, stop.
        let kinds: Vec<_> = sink
            .trial
            .iter()
            .map(|e| std::mem::discriminant(&e.kind))
            .collect();
        assert_eq!(kinds.len(), 2 + 4 + 1);
        assert!(sink
            .trial
            .iter()
            .all(|e| e.trial_id == sink.trial[0].trial_id));
        // Debiased: still water averages to ~0 and the baseline is ready once the propeller starts.
        let still: Vec<f32> = sink
            .pressure
            .iter()
            .take(90)
            .map(|p| p.sensors[1].debiased_pa)
            .collect();
        assert!(still.iter().map(|v| v.abs()).sum::<f32>() / still.len() as f32 <= 5.0);
        assert!(
            !sink.pressure[10].baseline_ready
                && sink.pressure.last().is_some_and(|p| p.baseline_ready)
        );
        // Range within one ADC step plus laser noise of the truth.
        for (s, r) in sent.iter().zip(&sink.range) {
            assert!((f64::from(r.x_mm) - s.truth.x_mm).abs() < 5.0);
        }
    }

    #[test]
    fn faults_are_survived_and_counted() {
        let (sent, sink, a) = run("100:corrupt,200:truncate,300:noise,400:reset,500:corrupt");
        let fc = a.frame_counters();
        // 100 corrupt, 200+201 truncated (one chunk), 500 corrupt: at least 3 corrupt chunks and
        // exactly the noise burst's chunk(s) on top.
        assert!(fc.corrupt() >= 4, "{fc:?}");
        assert_eq!(a.counters.resets, 1);
        assert_eq!(a.counters.epoch, 1);
        let intact = sent.iter().filter(|s| s.intact).count();
        assert_eq!(
            sink.pressure.len(),
            intact,
            "every intact frame delivered, nothing else"
        );
        assert_eq!(sent.len() - intact, 4);
        // Losses before the reset show up as counter gaps; the reset itself is a new epoch.
        assert_eq!(a.counters.lost_frames, 4);
        assert!(sink.pressure.windows(2).all(|w| w[1].seq > w[0].seq));
        let e1 = sink
            .pressure
            .iter()
            .position(|p| p.epoch == 1)
            .expect("epoch 1");
        assert!(
            sink.pressure[e1].device_time_us < sink.pressure[e1 - 1].device_time_us,
            "micros restarted"
        );
    }

    #[test]
    fn joining_mid_stream_requests_the_prom() {
        joins_mid_stream(params());
        let mut four = params();
        four.cylinder.sensor_angles_deg = vec![-60.0, -20.0, 20.0, 60.0];
        joins_mid_stream(four);
    }

    fn joins_mid_stream(p: TestbedParams) {
        let n = p.cylinder.sensor_angles_deg.len();
        let mut emu = emulator(p, 4, FaultPlan::default()).expect("valid");
        // Skip the hello and PROM frames: the edge starts after the board booted.
        let mut skipped = 0;
        while skipped < 1 + n {
            emu.next_chunk();
            skipped += 1;
        }
        let mut a = acq();
        let mut sink = VecSink::default();
        for _ in 0..200 {
            let c = emu.next_chunk().expect("more");
            a.push(&c.bytes, 0, &mut sink);
            for cmd in sink.commands.drain(..) {
                emu.receive(&cmd);
            }
        }
        assert!(a.calibrated());
        assert!(a.counters.uncalibrated >= 1 && a.counters.uncalibrated < 5);
        assert!(sink.pressure.len() > 190);
        assert!(sink.pressure.iter().all(|p| p.sensors.len() == n));
    }
}
