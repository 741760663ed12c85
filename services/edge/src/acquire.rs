//! Frames → messages: MS5837 compensation, counter and clock unwrapping, debiasing, trial
//! bookkeeping. Pure logic (no I/O), so every fault path is unit-testable.

use wakeline_schema::serial::{self, DeviceFrame, RawSample, TrialMarker};
use wakeline_schema::{
    fault, Direction, PressureSample, RangeSample, RobotId, SensorReading, TrialConfig, TrialEvent,
    TrialEventKind, TrialSource,
};
use wakeline_sensors::{laser, ms5837, ms5837::Prom};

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
    /// Readings published with a fault flag (no answer, raw value out of range, implausible
    /// pressure or temperature, no baseline).
    pub faulty_readings: u64,
    /// Hellos refused (a sensor count of 0 or beyond the protocol's maximum).
    pub bad_hellos: u64,
    /// The samples' sensor count contradicted the hello's and was adopted (new epoch, PROMs re-read).
    pub sensor_count_changes: u64,
    /// A sensor's PROM changed mid-stream, confirmed by a re-read (new epoch).
    pub prom_changes: u64,
    /// Frames whose counter jumped beyond the horizon and that the next frame did not confirm:
    /// dropped as outliers, not counted as lost frames.
    pub counter_outliers: u64,
    /// Counter jumps beyond the horizon that the next frame confirmed: a new epoch, not lost frames.
    pub resyncs: u64,
    pub trial_events: u64,
    /// Remote trial events not obeyed: malformed, or (with `--trust`) unsigned, signed by an
    /// unknown key, changed, stale or replayed.
    pub trial_events_refused: u64,
    /// Discontinuities: the epoch number published with every sample.
    pub epoch: u32,
}

/// A counter step larger than this many frames (10 s at 50 Hz) is not taken as loss: the frame is
/// held until the next one shows whether the stream really moved (a resync: new epoch) or the
/// frame was an outlier (dropped).
pub const COUNTER_HORIZON: u64 = 500;
/// Consecutive samples whose sensor count contradicts the hello's before the samples win.
const COUNT_MISMATCH_SAMPLES: u32 = 5;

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
    /// A frame whose counter jumped beyond the horizon (or ran backwards), waiting for the next
    /// one; `true` if it ran backwards.
    suspect: Option<(RawSample, bool)>,
    /// Consecutive samples whose sensor count differs from the PROM table's.
    count_mismatch: u32,
    /// A PROM that differed from the one in use, waiting for a re-read to confirm it.
    pending_proms: Vec<Option<Prom>>,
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
            suspect: None,
            count_mismatch: 0,
            pending_proms: Vec::new(),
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
        // A frame held for its counter belongs to the stream that just ended.
        self.suspect = None;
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
                let n = usize::from(h.sensors);
                if !(1..=serial::MAX_SENSORS).contains(&n) {
                    // A board cannot have no sensors or more than the protocol carries: this
                    // hello is garbage with a valid CRC, and the stream goes on as it was.
                    self.counters.bad_hellos += 1;
                    tracing::warn!(
                        sensors = h.sensors,
                        "hello with an impossible sensor count ignored"
                    );
                    return;
                }
                if self.seen_data {
                    self.counters.resets += 1;
                    tracing::warn!(resets = self.counters.resets, "board reset");
                }
                self.new_epoch();
                self.seen_hello = true;
                self.count_mismatch = 0;
                if self.proms.len() != n {
                    self.proms = vec![None; n];
                }
                // Re-read the calibration: the same sensors keep theirs meanwhile, and a changed
                // PROM starts a new epoch when it arrives.
                self.request_prom(sink);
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
            (Ok(prom), Some(slot)) => {
                let i = usize::from(p.sensor);
                if slot.as_ref().is_some_and(|old| *old != prom) {
                    // A different calibration mid-stream: another sensor, or a corrupted frame
                    // whose CRCs happen to hold. Adopt it only when a re-read says the same.
                    if self.pending_proms.get(i).copied().flatten() == Some(prom) {
                        self.counters.prom_changes += 1;
                        tracing::warn!(
                            sensor = p.sensor,
                            "PROM changed mid-stream (confirmed): new epoch"
                        );
                        *slot = Some(prom);
                        self.pending_proms[i] = None;
                        self.new_epoch();
                    } else {
                        if self.pending_proms.len() <= i {
                            self.pending_proms.resize(i + 1, None);
                        }
                        self.pending_proms[i] = Some(prom);
                        self.request_prom(sink);
                    }
                } else {
                    *slot = Some(prom);
                    if let Some(pending) = self.pending_proms.get_mut(i) {
                        *pending = None;
                    }
                }
            }
            (Ok(_), None) => self.counters.prom_errors += 1,
            (Err(e), _) => {
                self.counters.prom_errors += 1;
                tracing::warn!(sensor = p.sensor, error = %e, "bad PROM; requesting it again");
                self.request_prom(sink);
            }
        }
    }

    fn sample(&mut self, s: RawSample, host_ns: u64, sink: &mut impl Sink) {
        if s.d.len() != self.proms.len() && (1..=serial::MAX_SENSORS).contains(&s.d.len()) {
            if !self.seen_hello {
                // Joined without a hello: the samples say how many sensors there are.
                self.proms.resize(s.d.len(), None);
            } else {
                // The hello said otherwise; a few consecutive samples outvote it (a hello can
                // be wrong, the data stream is what the board does).
                self.count_mismatch += 1;
                if self.count_mismatch >= COUNT_MISMATCH_SAMPLES {
                    self.counters.sensor_count_changes += 1;
                    tracing::warn!(
                        hello = self.proms.len(),
                        samples = s.d.len(),
                        "the samples contradict the hello's sensor count: adopting theirs"
                    );
                    self.proms.resize(s.d.len(), None);
                    self.count_mismatch = 0;
                    self.new_epoch();
                    self.request_prom(sink);
                }
            }
        } else {
            self.count_mismatch = 0;
        }
        if s.d.len() != self.proms.len() || !self.calibrated() {
            self.counters.uncalibrated += 1;
            if self.counters.uncalibrated % 50 == 1 {
                self.request_prom(sink);
            }
            return;
        }
        if !self.fresh_epoch && !self.counter_plausible(&s) {
            return;
        }
        if let Some((held, backwards)) = self.suspect.take() {
            // Confirmed: the counter really moved on. Start a new epoch at the held frame.
            if backwards {
                // The board restarted and its hello was lost.
                self.counters.resets += 1;
            } else {
                self.counters.resyncs += 1;
            }
            tracing::warn!(
                counter = held.counter,
                backwards,
                "frame counter jumped: new epoch"
            );
            self.new_epoch();
            self.accept(held, host_ns, sink);
        }
        self.accept(s, host_ns, sink);
    }

    /// Whether `s`'s counter step from the last frame is believable. A step beyond the horizon,
    /// or backwards, holds the frame (dropping the one held before it as an outlier); a frame in
    /// sequence with the held one confirms the jump (the caller starts a new epoch); a frame in
    /// sequence with the last accepted one proves the held frame an outlier.
    fn counter_plausible(&mut self, s: &RawSample) -> bool {
        let step = self.counter.step(u64::from(s.counter));
        if let Some((h, _)) = &self.suspect {
            if s.counter == h.counter.wrapping_add(1) {
                return true;
            }
        }
        if step.is_none_or(|st| st > COUNTER_HORIZON) {
            if self.suspect.replace((s.clone(), step.is_none())).is_some() {
                self.counters.counter_outliers += 1;
            }
            return false;
        }
        if self.suspect.take().is_some() {
            self.counters.counter_outliers += 1;
            tracing::warn!("a frame with a wild counter was dropped as an outlier");
        }
        true
    }

    fn accept(&mut self, s: RawSample, host_ns: u64, sink: &mut impl Sink) {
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
        let mut good = [false; serial::MAX_SENSORS];
        let mut readings = Vec::with_capacity(s.d.len());
        for (i, (&(d1, d2), prom)) in s.d.iter().zip(&self.proms).enumerate() {
            let (temp, p) = prom
                .as_ref()
                .map(|p| p.compensate(d1, d2))
                .unwrap_or((0, 0));
            let mut f = 0;
            if s.flags & (1 << i) != 0 {
                f |= fault::NO_ANSWER;
            }
            if d1 == 0 || d2 == 0 || d1 >= ms5837::ADC_MAX || d2 >= ms5837::ADC_MAX {
                f |= fault::RAW_RANGE;
            }
            if !ms5837::OPERATING_PA.contains(&p) || !ms5837::OPERATING_CENTI_C.contains(&temp) {
                f |= fault::IMPLAUSIBLE;
            }
            pressures[i] = p;
            good[i] = f == 0;
            readings.push(SensorReading {
                d1,
                d2,
                temp_centi_c: temp,
                pressure_pa: p,
                debiased_pa: 0.0,
                fault: f,
            });
        }
        let n = readings.len();
        self.debiased.resize(n, 0.0);
        self.baseline
            .apply(&pressures[..n], &good[..n], &mut self.debiased);
        let ready = self.baseline.is_ready();
        for (i, (r, &d)) in readings.iter_mut().zip(&self.debiased).enumerate() {
            r.debiased_pa = d;
            if ready && r.fault == 0 && !self.baseline.has(i) {
                r.fault |= fault::NO_BASELINE;
            }
            if r.fault != 0 {
                self.counters.faulty_readings += 1;
            }
        }
        self.counters.samples += 1;
        let epoch = self.counters.epoch;
        sink.pressure(&PressureSample {
            seq,
            epoch,
            device_time_us: device_us,
            host_time_ns,
            sensors: readings,
            baseline_ready: ready,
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

    /// A board by hand: hello, PROMs and samples as the firmware frames them.
    struct Board {
        prom: Prom,
        counter: u16,
        micros: u32,
    }

    impl Board {
        fn new() -> Self {
            Self {
                prom: Prom::with_crc([34_982, 36_352, 20_328, 22_354, 26_646, 26_146], 0),
                counter: 100,
                micros: 1_000_000,
            }
        }

        fn hello(&self, sensors: u8) -> Vec<u8> {
            DeviceFrame::Hello(serial::Hello {
                firmware_version: 3,
                sensors,
                osr: 4096,
                period_us: 20_000,
            })
            .encode()
        }

        fn proms(&self, n: u8) -> Vec<u8> {
            (0..n)
                .flat_map(|sensor| {
                    DeviceFrame::Prom(serial::PromFrame {
                        sensor,
                        words: *self.prom.words(),
                    })
                    .encode()
                })
                .collect()
        }

        /// The next sample at the counter `counter` (the board's own if None), with these raw
        /// words for every sensor (true 101 325 Pa at 20 °C if None).
        fn sample(&mut self, counter: Option<u16>, d: Option<[(u32, u32); 3]>) -> Vec<u8> {
            self.counter = counter.unwrap_or(self.counter.wrapping_add(1));
            self.micros = self.micros.wrapping_add(20_000);
            let good = self.prom.raw_for(20.0, 101_325.0);
            DeviceFrame::Sample(RawSample {
                counter: self.counter,
                micros: self.micros,
                d: d.map_or_else(|| vec![good; 3], |d| d.to_vec()),
                laser_adc: 512,
                flags: 0,
            })
            .encode()
        }
    }

    fn feed(a: &mut Acquisition, sink: &mut VecSink, bytes: &[u8]) {
        a.push(bytes, 1_000_000_000, sink);
    }

    #[test]
    fn a_dead_sensor_is_flagged_never_a_pressure_and_never_in_the_baseline() {
        let mut b = Board::new();
        let (mut a, mut sink) = (acq(), VecSink::default());
        feed(&mut a, &mut sink, &b.hello(3));
        feed(&mut a, &mut sink, &b.proms(3));
        let good = b.prom.raw_for(20.0, 101_325.0);
        for k in 0..300u32 {
            // Sensor 2 reads 0 (dead) now and then during the baseline; sensor 0 all ones once.
            let d = match k {
                7 | 40 => Some([good, good, (0, good.1)]),
                120 => Some([(ms5837::ADC_MAX, good.1), good, good]),
                _ => None,
            };
            let bytes = b.sample(None, d);
            feed(&mut a, &mut sink, &bytes);
        }
        assert_eq!(sink.pressure.len(), 300);
        let flagged: Vec<(usize, usize, u8)> = sink
            .pressure
            .iter()
            .enumerate()
            .flat_map(|(k, p)| {
                p.sensors
                    .iter()
                    .enumerate()
                    .filter(|(_, r)| r.fault != 0)
                    .map(move |(i, r)| (k, i, r.fault))
            })
            .collect();
        let both = fault::RAW_RANGE | fault::IMPLAUSIBLE;
        assert_eq!(flagged, vec![(7, 2, both), (40, 2, both), (120, 0, both)]);
        assert_eq!(a.counters.faulty_readings, 3);
        for (k, i, _) in flagged {
            assert_eq!(sink.pressure[k].sensors[i].debiased_pa, 0.0);
        }
        // The baseline (fallback: the first 250 samples) saw only good readings: every good
        // reading debiases to 0 Pa.
        let last = sink.pressure.last().expect("samples");
        assert!(last.baseline_ready);
        assert!(
            last.sensors
                .iter()
                .all(|r| r.fault == 0 && r.debiased_pa.abs() < 0.5),
            "{last:?}"
        );
    }

    #[test]
    fn a_hello_with_an_impossible_sensor_count_is_ignored() {
        let mut b = Board::new();
        let (mut a, mut sink) = (acq(), VecSink::default());
        feed(&mut a, &mut sink, &b.hello(3));
        feed(&mut a, &mut sink, &b.proms(3));
        for k in 0..100 {
            if k == 30 {
                feed(&mut a, &mut sink, &b.hello(255));
                feed(&mut a, &mut sink, &b.hello(0));
            }
            let bytes = b.sample(None, None);
            feed(&mut a, &mut sink, &bytes);
        }
        assert_eq!(sink.pressure.len(), 100);
        assert_eq!(a.counters.bad_hellos, 2);
        assert_eq!(
            (a.counters.uncalibrated, a.counters.epoch, a.counters.resets),
            (0, 0, 0)
        );
    }

    #[test]
    fn a_hello_contradicted_by_the_samples_gives_way_to_them() {
        let mut b = Board::new();
        let (mut a, mut sink) = (acq(), VecSink::default());
        feed(&mut a, &mut sink, &b.hello(3));
        feed(&mut a, &mut sink, &b.proms(3));
        for _ in 0..20 {
            let bytes = b.sample(None, None);
            feed(&mut a, &mut sink, &bytes);
        }
        // A valid-CRC hello claiming 5 sensors, then the board goes on with its 3.
        feed(&mut a, &mut sink, &b.hello(5));
        let mut requested = 0;
        for _ in 0..200 {
            let bytes = b.sample(None, None);
            feed(&mut a, &mut sink, &bytes);
            // The board answers PROM requests.
            let asked = std::mem::take(&mut sink.commands).len();
            for _ in 0..asked {
                requested += 1;
                feed(&mut a, &mut sink, &b.proms(3));
            }
        }
        assert!(requested >= 1);
        assert_eq!(a.counters.sensor_count_changes, 1);
        assert!(
            a.counters.uncalibrated <= COUNT_MISMATCH_SAMPLES as u64,
            "{:?}",
            a.counters
        );
        assert!(
            sink.pressure.len() >= 220 - COUNT_MISMATCH_SAMPLES as usize - 1,
            "{}",
            sink.pressure.len()
        );
        assert!(sink.pressure.iter().all(|p| p.sensors.len() == 3));
    }

    #[test]
    fn a_wild_counter_is_an_outlier_and_a_confirmed_jump_a_new_epoch() {
        let mut b = Board::new();
        let (mut a, mut sink) = (acq(), VecSink::default());
        feed(&mut a, &mut sink, &b.hello(3));
        feed(&mut a, &mut sink, &b.proms(3));
        for k in 0..100u16 {
            let c = 100 + k;
            // One frame's counter is wild (valid CRC): 30 000 ahead.
            let counter = if k == 50 { c.wrapping_add(30_000) } else { c };
            let bytes = b.sample(Some(counter), None);
            feed(&mut a, &mut sink, &bytes);
        }
        assert_eq!(a.counters.counter_outliers, 1);
        assert_eq!(
            (a.counters.lost_frames, a.counters.resets, a.counters.epoch),
            (1, 0, 0)
        );
        assert_eq!(sink.pressure.len(), 99);
        // Now the stream really jumps by 30 000 and goes on from there: one new epoch, no loss.
        let base = b.counter.wrapping_add(30_000);
        for k in 0..50u16 {
            let bytes = b.sample(Some(base.wrapping_add(k)), None);
            feed(&mut a, &mut sink, &bytes);
        }
        assert_eq!(a.counters.resyncs, 1);
        assert_eq!((a.counters.lost_frames, a.counters.epoch), (1, 1));
        assert_eq!(sink.pressure.len(), 149);
        assert!(sink.pressure.windows(2).all(|w| w[1].seq > w[0].seq));
    }

    #[test]
    fn a_changed_prom_is_adopted_only_when_a_re_read_confirms_it() {
        let mut b = Board::new();
        let (mut a, mut sink) = (acq(), VecSink::default());
        feed(&mut a, &mut sink, &b.hello(3));
        feed(&mut a, &mut sink, &b.proms(3));
        sink.commands.clear();
        let other = Prom::with_crc([30_000, 36_352, 20_328, 22_354, 26_646, 26_146], 0);
        let forged = DeviceFrame::Prom(serial::PromFrame {
            sensor: 1,
            words: *other.words(),
        })
        .encode();
        // One forged PROM (valid CRCs): a re-read is requested and the board's answer wins.
        feed(&mut a, &mut sink, &forged);
        assert_eq!(sink.commands.len(), 1);
        sink.commands.clear();
        feed(&mut a, &mut sink, &b.proms(3));
        for _ in 0..20 {
            let bytes = b.sample(None, None);
            feed(&mut a, &mut sink, &bytes);
        }
        assert_eq!((a.counters.prom_changes, a.counters.epoch), (0, 0));
        assert!(sink
            .pressure
            .iter()
            .all(|p| p.sensors.iter().all(|r| r.fault == 0)));
        // A real change: the re-read says the same, so it is adopted in a new epoch.
        feed(&mut a, &mut sink, &forged);
        feed(&mut a, &mut sink, &forged);
        assert_eq!((a.counters.prom_changes, a.counters.epoch), (1, 1));
    }

    use proptest::prelude::*;

    /// One device frame with a valid CRC and arbitrary content.
    fn any_frame() -> impl Strategy<Value = DeviceFrame> {
        prop_oneof![
            4 => (any::<u16>(), any::<u32>(), proptest::collection::vec((0u32..=0xFF_FFFF, 0u32..=0xFF_FFFF), 0..=8), any::<u16>(), any::<u8>())
                .prop_map(|(counter, micros, d, laser_adc, flags)| DeviceFrame::Sample(RawSample { counter, micros, d, laser_adc: laser_adc & 0x3FF, flags })),
            1 => (any::<u8>(), any::<u16>(), any::<u32>()).prop_map(|(sensors, osr, period_us)| DeviceFrame::Hello(serial::Hello { firmware_version: 3, sensors, osr, period_us })),
            1 => (0u8..10, any::<[u16; 7]>()).prop_map(|(sensor, words)| DeviceFrame::Prom(serial::PromFrame { sensor, words })),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

        /// A good board, then frames with valid CRCs and arbitrary content interleaved with its
        /// stream: no panic; every published reading is either flagged or a pressure the sensor
        /// can measure with a finite debiased value; sequence numbers only increase.
        #[test]
        fn hostile_frames_never_publish_an_impossible_reading(
            noise in proptest::collection::vec((0usize..400, any_frame()), 0..40)
        ) {
            let mut b = Board::new();
            let (mut a, mut sink) = (acq(), VecSink::default());
            feed(&mut a, &mut sink, &b.hello(3));
            feed(&mut a, &mut sink, &b.proms(3));
            for k in 0..400usize {
                for (_, f) in noise.iter().filter(|(at, _)| *at == k) {
                    feed(&mut a, &mut sink, &f.encode());
                }
                let bytes = b.sample(None, None);
                feed(&mut a, &mut sink, &bytes);
                let asked = std::mem::take(&mut sink.commands).len();
                for _ in 0..asked {
                    feed(&mut a, &mut sink, &b.proms(3));
                }
            }
            for p in &sink.pressure {
                for r in &p.sensors {
                    prop_assert!(r.debiased_pa.is_finite());
                    if r.fault == 0 {
                        prop_assert!(ms5837::OPERATING_PA.contains(&r.pressure_pa), "{r:?}");
                        prop_assert!(ms5837::OPERATING_CENTI_C.contains(&r.temp_centi_c), "{r:?}");
                    } else {
                        prop_assert_eq!(r.debiased_pa, 0.0);
                    }
                }
            }
            prop_assert!(sink.pressure.windows(2).all(|w| w[1].seq > w[0].seq));
            // The good board's stream survives: most of its 400 samples are published.
            let from_board = sink.pressure.iter().filter(|p| p.sensors.len() == 3 && p.sensors.iter().all(|r| r.fault == 0)).count();
            prop_assert!(from_board + 5 * noise.len() + 10 >= 400, "{} of 400 with {} noise frames: {:?}", from_board, noise.len(), a.counters);
        }
    }
}
