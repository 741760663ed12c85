//! The estimation engine without I/O: a window per robot, restarted after a sequence gap or a
//! new epoch, inference batched across every robot with a full window, and the fuser per robot.
//! The service feeds it what zenoh delivers and publishes what it returns.

use std::collections::BTreeMap;
use std::time::Instant;
use wakeline_common::{SeqGuard, SeqStep};

use burn::tensor::Device;
use wakeline_schema::{codec, keys, DecodeError, Estimate, PressureSample, RobotId};

use wakeline_estimate::{single_state, FusionConfig, Rebaser, Track};
use wakeline_model::modelfile::{LoadedModel, ModelFileError};
use wakeline_model::norm::window_into;

use crate::pool::{Interest, Shares};

/// One delivery from zenoh.
#[derive(Debug, Clone)]
pub struct Delivery {
    pub key: String,
    pub encoding: String,
    pub payload: Vec<u8>,
    pub received: Instant,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EngineCounters {
    pub received: u64,
    /// Undecodable payloads (bad bytes).
    pub malformed: u64,
    /// Payloads of another type or version, or on a key that names no robot.
    pub unknown: u64,
    /// Samples whose sensor count differs from the model's.
    pub wrong_channels: u64,
    /// Samples before the edge's baseline was ready (not debiased yet).
    pub not_debiased: u64,
    /// Samples with a faulty, non-finite or impossible reading: never windowed (the robot's
    /// window restarts after one).
    pub invalid_samples: u64,
    /// Predictions with a non-finite output: neither fused nor published.
    pub invalid_predictions: u64,
    pub duplicates: u64,
    /// Robots dropped from the table, least recently heard first, to keep it at
    /// [`Engine::max_robots`] (a flood of made-up robot ids cannot grow it without bound).
    pub robots_evicted: u64,
    /// Samples whose sequence number jumped by more than [`MAX_SEQ_JUMP`] and that the next
    /// sample did not confirm: refused (one forged number never wedges a robot's stream).
    pub seq_outliers: u64,
    /// Sequence gaps or epoch changes (each restarts a robot's window and fuser).
    pub gaps: u64,
    pub estimates: u64,
    pub batches: u64,
    pub turnarounds: u64,
    /// Passes the per-pass stage counted, over every robot.
    pub passes: u64,
    /// Models swapped in while running, and models refused.
    pub models_loaded: u64,
    pub models_refused: u64,
    /// In a pool: samples of robots another member owns (dropped before decoding), and robots
    /// whose windows were dropped because they went to another member.
    pub others: u64,
    pub robots_handed_over: u64,
    /// Where the worker's time went, µs: decoding and windowing, inference, fusion and the
    /// per-pass stage.
    pub prepare_us: u64,
    pub infer_us: u64,
    pub fuse_us: u64,
}

/// Robots tracked at once by default: several times what one estimator keeps up with.
pub const DEFAULT_MAX_ROBOTS: usize = 16_384;

/// The largest jump of a robot's sequence number taken at once (a minute at 50 Hz); a larger
/// one waits for the next sample to confirm it.
pub const MAX_SEQ_JUMP: u64 = 3_000;

/// How long after a pool's change the shares before it still judge the samples taken before
/// it, ns.
pub const PREVIOUS_SHARES_NS: u64 = 10_000_000_000;

/// Samples kept per robot beyond the window, so a model with a longer window can be swapped in
/// without waiting.
pub const HISTORY: usize = 256;

#[derive(Debug)]
struct RobotState {
    id: RobotId,
    /// The last `max(sl, HISTORY)` samples, interleaved `n × channels`; the window is the last sl.
    window: Vec<f32>,
    seq: SeqGuard,
    /// The model's input stage over this robot's sensors (kept across gaps: it describes the
    /// sensors, not the stream).
    input: Rebaser,
    /// The chain after the network (fuser, per-pass stage): the one the trainer scores.
    track: Track,
    /// This robot's phase among the samples (`--every`): it is estimated at the full windows
    /// whose sequence number plus `phase` is a multiple of `every`.
    phase: u64,
    /// When it was last heard ([`Engine::process`] calls).
    heard: u64,
    /// Whether this engine estimated it at its last full window (in a pool it may only keep
    /// the window warm).
    owned: bool,
}

/// A robot's phase for `--every`: its id's FNV-1a hash. Robots that start together (every robot
/// of a trial) are estimated at different samples, so each batch holds about 1/every of them
/// rather than all of them every `every`-th sample and none in between.
pub fn phase_of(robot: &str) -> u64 {
    robot.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Whether a robot of this `phase` (see [`phase_of`]) is estimated at sample `seq` when every
/// `every`-th full window is.
pub fn on_phase(phase: u64, seq: u64, every: usize) -> bool {
    let every = every.max(1) as u64;
    (seq % every + phase % every) % every == 0
}

/// A robot's window ready for inference.
struct Ready {
    robot: String,
    epoch: u32,
    seq: u64,
    /// The board's clock, s: the fuser's time base (independent of transport delay and of a
    /// simulation running faster than real time).
    device_s: f64,
    received: Instant,
    input_offset: usize,
    /// Whether the input stage saw a wake on the cylinder at the window's last sample.
    wake: bool,
}

#[derive(Debug)]
pub struct Engine {
    model: LoadedModel,
    device: Device,
    fusion: FusionConfig,
    robots: BTreeMap<String, RobotState>,
    /// The most robots tracked at once; a new one beyond evicts the least recently heard.
    pub max_robots: usize,
    /// Calls of [`Engine::process`] so far (the clock of `heard`).
    calls: u64,
    pub counters: EngineCounters,
    inputs: Vec<f32>,
    /// One sample's debiased pressures (scratch).
    raw: Vec<f32>,
    /// Estimate each robot at every `every`-th sample.
    every: usize,
    /// Robots first taken a sample from since [`Engine::take_new_robots`] was last called, with
    /// the key of that sample.
    new_robots: Vec<(RobotId, String)>,
    /// The node named in every estimate.
    node: String,
    /// In a pool: which robots are this member's (None: every robot is), since when (ns since
    /// the Unix epoch), and the shares before. A sample belongs to whoever owned its robot when
    /// it was taken (its `host_time_ns`): every member judges a sample alike however far behind
    /// its queue is, so a member that lags after a change neither estimates what the old owner
    /// did nor leaves out what it did not.
    shares: Option<Shares>,
    shares_since_ns: u64,
    previous_shares: Option<Shares>,
    /// The newest `host_time_ns` of a sample taken so far (the clock the shares go by).
    newest_host_ns: u64,
}

impl Engine {
    pub fn new(model: LoadedModel, fusion: FusionConfig, device: Device) -> Self {
        Self {
            model,
            device,
            fusion,
            robots: BTreeMap::new(),
            max_robots: DEFAULT_MAX_ROBOTS,
            calls: 0,
            counters: EngineCounters::default(),
            inputs: Vec::new(),
            raw: Vec::new(),
            every: 1,
            new_robots: Vec::new(),
            node: String::new(),
            shares: None,
            shares_since_ns: 0,
            previous_shares: None,
            newest_host_ns: 0,
        }
    }

    /// Names the node in every estimate it makes.
    pub fn with_node(mut self, node: &str) -> Self {
        self.node = node.to_owned();
        self
    }

    /// Takes part in a pool as `shares` sees it: estimates the robots it owns, keeps windows
    /// warm for those it would inherit and drops the rest (their windows too).
    pub fn set_shares(&mut self, shares: Shares) {
        self.set_shares_at(shares, wakeline_common::unix_ns());
    }

    /// [`Engine::set_shares`] as of `at_ns` (ns since the Unix epoch): samples taken before it
    /// go by the shares before.
    pub fn set_shares_at(&mut self, shares: Shares, at_ns: u64) {
        self.previous_shares = self.shares.replace(shares);
        self.shares_since_ns = at_ns;
    }

    pub fn shares(&self) -> Option<&Shares> {
        self.shares.as_ref()
    }

    /// Robots whose window is full, and robots tracked (a pool member declares itself once its
    /// windows are full).
    pub fn windows_full(&self) -> (usize, usize) {
        let need = self.model.cfg().sl * self.model.cfg().channels;
        let full = self
            .robots
            .values()
            .filter(|st| st.window.len() >= need)
            .count();
        (full, self.robots.len())
    }

    /// Robots estimated at their last full window (in a pool: owned, not only warm).
    pub fn owned_robots(&self) -> usize {
        self.robots.values().filter(|st| st.owned).count()
    }

    /// Estimates each robot at every `every`-th sample only (1: at every sample). The fuser
    /// weighs each estimate by the samples it stands for (`every / sl` of an independent look
    /// instead of `1 / sl`) and counts a turnaround over the same time span, so its memory in
    /// seconds is unchanged; the per-pass stage is timed by the board's clock already.
    pub fn with_every(mut self, every: usize) -> Self {
        self.every = every.max(1);
        let looks = Track::looks(self.model.cfg().sl, self.every);
        for st in self.robots.values_mut() {
            st.track
                .set_looks(self.fusion.clone(), &self.model.header.labels, looks);
        }
        self
    }

    /// A robot's chain for this model, estimated at every `every`-th window.
    fn new_track(fusion: &FusionConfig, every: usize, model: &LoadedModel) -> Track {
        Track::new(
            fusion.clone(),
            model.meta.pass.clone(),
            &model.header.labels,
            Track::looks(model.cfg().sl, every),
        )
    }

    /// The robots whose first valid sample (it decoded, with the model's channels) came since
    /// the last call, each with that sample's key, in arrival order. Robots are never dropped,
    /// so each one comes out once.
    pub fn take_new_robots(&mut self) -> Vec<(RobotId, String)> {
        std::mem::take(&mut self.new_robots)
    }

    pub fn model(&self) -> &LoadedModel {
        &self.model
    }

    pub fn robots(&self) -> usize {
        self.robots.len()
    }

    /// Replaces the model between two batches: no sample is dropped (each robot's buffered
    /// samples are kept; a longer window fills from them and the next samples). Refused, with
    /// the reason, if the new model takes another number of pressure channels. A new label
    /// specification restarts the fusers (the classes changed).
    pub fn swap(&mut self, model: LoadedModel) -> Result<(), ModelFileError> {
        model.check_input(self.model.cfg().channels)?;
        if model.header.labels != self.model.header.labels
            || model.meta.pass != self.model.meta.pass
        {
            let track = Self::new_track(&self.fusion, self.every, &model);
            for st in self.robots.values_mut() {
                st.track = track.clone();
            }
        }
        if model.meta.input != self.model.meta.input {
            // The sensors' baseline carries over; the buffered samples were prepared by the old
            // stage, so the first windows after the swap mix the two (no sample is dropped).
            for st in self.robots.values_mut() {
                st.input = st.input.with_stage(model.meta.input.clone());
            }
        }
        tracing::info!(from = %self.model.id(), to = %model.id(), sl = model.cfg().sl, "model swapped");
        self.model = model;
        self.counters.models_loaded += 1;
        Ok(())
    }

    /// Drops the robot heard least recently.
    fn evict_one(&mut self) {
        let oldest = self
            .robots
            .iter()
            .min_by_key(|(_, st)| st.heard)
            .map(|(k, _)| k.clone());
        if let Some(k) = oldest {
            self.robots.remove(&k);
            self.counters.robots_evicted += 1;
        }
    }

    /// Decodes and windows a batch of deliveries, runs one inference over every ready window
    /// and returns the estimates (robot, estimate) in arrival order.
    pub fn process(&mut self, batch: &[Delivery]) -> Vec<(RobotId, Estimate)> {
        let t_start = Instant::now();
        self.calls += 1;
        let (c, sl) = (self.model.cfg().channels, self.model.cfg().sl);
        let every = self.every;
        // The shares before the last change matter for samples taken before it: after
        // `PREVIOUS_SHARES_NS` none is left to judge (a later sample restarts a robot's window).
        if self.previous_shares.is_some()
            && self.newest_host_ns > self.shares_since_ns.saturating_add(PREVIOUS_SHARES_NS)
        {
            self.previous_shares = None;
        }
        let mut ready = Vec::new();
        self.inputs.clear();
        for d in batch {
            self.counters.received += 1;
            let robot = match keys::parse_robot_key(&d.key) {
                Ok((r, _)) => r,
                Err(_) => {
                    self.counters.unknown += 1;
                    continue;
                }
            };
            let now = self
                .shares
                .as_ref()
                .map_or(Interest::Own, |s| s.interest(robot.as_str()));
            let before = self
                .previous_shares
                .as_ref()
                .map_or(now, |s| s.interest(robot.as_str()));
            if now == Interest::Other && before == Interest::Other {
                // Not this member's, before or after the last change: not even decoded.
                self.counters.others += 1;
                if self.robots.remove(robot.as_str()).is_some() {
                    self.counters.robots_handed_over += 1;
                }
                continue;
            }
            let s = match codec::decode_with_encoding::<PressureSample>(&d.encoding, &d.payload) {
                Ok(s) => s,
                Err(DecodeError::Malformed { .. }) => {
                    self.counters.malformed += 1;
                    continue;
                }
                Err(e) => {
                    self.counters.unknown += 1;
                    tracing::debug!(key = %d.key, error = %e, "not a pressure sample");
                    continue;
                }
            };
            if s.sensors.len() != c {
                self.counters.wrong_channels += 1;
                continue;
            }
            self.newest_host_ns = self.newest_host_ns.max(s.host_time_ns);
            // A robot the last change moved: the sample goes by when it was taken.
            let interest = if now != before && s.host_time_ns < self.shares_since_ns {
                before
            } else {
                now
            };
            if interest == Interest::Other {
                self.counters.others += 1;
                if self.robots.remove(robot.as_str()).is_some() {
                    self.counters.robots_handed_over += 1;
                }
                continue;
            }
            if !self.robots.contains_key(robot.as_str()) && self.robots.len() >= self.max_robots {
                self.evict_one();
            }
            let (fusion, model) = (&self.fusion, &self.model);
            let new_robots = &mut self.new_robots;
            let heard = self.calls;
            let st = self
                .robots
                .entry(robot.as_str().to_owned())
                .or_insert_with(|| {
                    new_robots.push((robot.clone(), d.key.clone()));
                    RobotState {
                        id: robot.clone(),
                        window: Vec::with_capacity(sl.max(HISTORY) * c + c),
                        seq: SeqGuard::new(MAX_SEQ_JUMP),
                        input: model.meta.input.start(c),
                        track: Self::new_track(fusion, every, model),
                        phase: phase_of(robot.as_str()),
                        heard,
                        owned: false,
                    }
                });
            st.heard = heard;
            match st.seq.check(s.epoch, s.seq) {
                SeqStep::Next => {}
                SeqStep::Duplicate => {
                    self.counters.duplicates += 1;
                    continue;
                }
                SeqStep::Outlier => {
                    self.counters.seq_outliers += 1;
                    continue;
                }
                SeqStep::Gap => {
                    // Never mix discontinuous data: start the window afresh.
                    self.counters.gaps += 1;
                    st.window.clear();
                    st.track.reset();
                }
            }
            if !s.baseline_ready {
                self.counters.not_debiased += 1;
                st.window.clear();
                continue;
            }
            if !s.sensors.iter().all(|r| r.is_good()) {
                // Never let a bad value into a window: the window starts afresh after it.
                self.counters.invalid_samples += 1;
                st.window.clear();
                continue;
            }
            let at = st.window.len();
            st.window.resize(at + c, 0.0);
            self.raw.clear();
            self.raw.extend(s.sensors.iter().map(|r| r.debiased_pa));
            st.input.push(&self.raw, &mut st.window[at..]);
            let keep = sl.max(HISTORY) * c;
            if st.window.len() > keep {
                let excess = st.window.len() - keep;
                st.window.drain(..excess);
            }
            if st.window.len() >= sl * c {
                if interest != Interest::Own {
                    // Warm only: the window is ready for a takeover; the fuser starts afresh
                    // then (what another member fused is not carried over).
                    if st.owned {
                        st.owned = false;
                        st.track.reset();
                    }
                    continue;
                }
                st.owned = true;
                if !on_phase(st.phase, s.seq, every) {
                    continue;
                }
                let off = self.inputs.len();
                self.inputs.resize(off + sl * c, 0.0);
                let w = &st.window[st.window.len() - sl * c..];
                window_into(w, c, &self.model.norm, &mut self.inputs[off..]);
                ready.push(Ready {
                    robot: robot.as_str().to_owned(),
                    epoch: s.epoch,
                    seq: s.seq,
                    device_s: s.device_time_us as f64 * 1e-6,
                    received: d.received,
                    input_offset: off,
                    wake: st.input.wake(),
                });
            }
        }
        let t_infer = Instant::now();
        self.counters.prepare_us += (t_infer - t_start).as_micros() as u64;
        if ready.is_empty() {
            return Vec::new();
        }
        self.counters.batches += 1;
        let preds = self.model.predict(&self.inputs, &self.device);
        let t_fuse = Instant::now();
        self.counters.infer_us += (t_fuse - t_infer).as_micros() as u64;
        let clip = self.model.header.labels.x_clip_mm;
        let mut out = Vec::with_capacity(ready.len());
        for (r, p) in ready.iter().zip(&preds) {
            debug_assert_eq!(r.input_offset / (sl * c), out.len());
            let Some(st) = self.robots.get_mut(&r.robot) else {
                continue;
            };
            if !p.is_finite() {
                self.counters.invalid_predictions += 1;
                continue;
            }
            let step = st.track.update(r.device_s, p, r.wake);
            self.counters.turnarounds += step.turnarounds;
            self.counters.passes += u64::from(step.passes);
            self.counters.estimates += 1;
            out.push((
                st.id.clone(),
                Estimate {
                    robot: r.robot.clone(),
                    epoch: r.epoch,
                    seq: r.seq,
                    host_time_ns: wakeline_common::unix_ns(),
                    fused: step.fused,
                    single: single_state(p, clip),
                    pass: step.pass,
                    x_reliable: step.x_reliable,
                    speed_classes_mm_min: self.model.header.labels.speed_classes_mm_min.clone(),
                    model_id: self.model.header.model_id.clone(),
                    latency_us: r.received.elapsed().as_micros().min(u128::from(u32::MAX)) as u32,
                    node: self.node.clone(),
                },
            ));
        }
        self.counters.fuse_us += t_fuse.elapsed().as_micros() as u64;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wakeline_model::labels::paper_labels;
    use wakeline_model::model::{ModelConfig, WakeNet};
    use wakeline_model::modelfile::{load, pack, ModelMeta};
    use wakeline_model::norm::Norm;
    use wakeline_schema::{encode, encoding_string, SensorReading};

    fn engine(sl: usize) -> Engine {
        let dev = Device::flex();
        let meta = ModelMeta::untrained(ModelConfig::reference(3, sl, 5, 2), Default::default());
        let net = WakeNet::new(&meta.model, &dev);
        let norm = Norm {
            mean: vec![0.0; 3],
            std: vec![10.0; 3],
            window: Default::default(),
        };
        let rec = pack(&net, "test", &paper_labels(), &norm, &meta).expect("packs");
        Engine::new(
            load(rec, &dev).expect("loads"),
            FusionConfig::default(),
            dev,
        )
    }

    fn sample(robot: &str, seq: u64, epoch: u32) -> Delivery {
        let s = PressureSample {
            seq,
            epoch,
            device_time_us: seq * 20_000,
            host_time_ns: 1_000_000_000 + seq * 20_000_000,
            sensors: (0..3)
                .map(|k| SensorReading {
                    d1: 0,
                    d2: 0,
                    temp_centi_c: 2000,
                    pressure_pa: 101_000,
                    debiased_pa: (seq as f32 * 0.1 + k as f32).sin() * 20.0,
                    fault: 0,
                })
                .collect(),
            baseline_ready: true,
        };
        Delivery {
            key: format!("wakeline/{robot}/all/pressure"),
            encoding: encoding_string::<PressureSample>(),
            payload: encode(&s),
            received: Instant::now(),
        }
    }

    #[test]
    fn each_new_robot_is_named_once_with_the_key_of_its_first_valid_sample() {
        let mut e = engine(32);
        let mut bad = sample("gamma", 0, 0);
        bad.payload.truncate(3);
        e.process(&[
            sample("alpha", 0, 0),
            bad,
            sample("beta", 0, 0),
            sample("alpha", 1, 0),
        ]);
        let named: Vec<(String, String)> = e
            .take_new_robots()
            .into_iter()
            .map(|(r, k)| (r.as_str().to_owned(), k))
            .collect();
        assert_eq!(
            named,
            [
                ("alpha".into(), "wakeline/alpha/all/pressure".into()),
                ("beta".into(), "wakeline/beta/all/pressure".into())
            ]
        );
        e.process(&[sample("alpha", 2, 0), sample("beta", 1, 0)]);
        assert!(e.take_new_robots().is_empty(), "named once");
        e.process(&[sample("gamma", 1, 0)]);
        assert_eq!(
            e.take_new_robots().len(),
            1,
            "a robot counts from its first valid sample"
        );
    }

    #[test]
    fn windows_per_robot_batched_and_restarted_after_a_gap() {
        let mut e = engine(32);
        let mut batch = Vec::new();
        for seq in 0..40 {
            batch.push(sample("alpha", seq, 0));
            batch.push(sample("beta", 100 + seq, 3));
        }
        let out = e.process(&batch);
        // Each robot's window fills at its 32nd sample: 9 estimates each, in one batch.
        assert_eq!(out.len(), 18);
        assert_eq!(e.counters.batches, 1);
        assert_eq!(out.iter().filter(|(r, _)| r.as_str() == "alpha").count(), 9);
        assert_eq!(out[0].1.seq, 31);
        assert!(out.iter().all(|(_, est)| est.model_id.starts_with("test-")));
        // A gap (41..49 missing) restarts alpha's window: no estimate until 32 new samples.
        let gap: Vec<Delivery> = (50..81).map(|s| sample("alpha", s, 0)).collect();
        assert!(e.process(&gap).is_empty());
        assert_eq!(e.counters.gaps, 1);
        let out = e.process(&[sample("alpha", 81, 0)]);
        assert_eq!(out.len(), 1);
        // A new epoch is a gap too, even with the next sequence number.
        assert!(e.process(&[sample("alpha", 82, 1)]).is_empty());
        assert_eq!(e.counters.gaps, 2);
    }

    #[test]
    fn every_n_estimates_each_robot_at_every_nth_full_window() {
        let mut e = engine(32).with_every(5);
        // Full at sample 31, then every 5th sample at the robot's own phase.
        let seqs = |e: &mut Engine, robot: &str, from: u64, to: u64| -> Vec<u64> {
            let out = e.process(&(from..to).map(|s| sample(robot, s, 0)).collect::<Vec<_>>());
            out.iter().map(|o| o.1.seq).collect()
        };
        let on_phase = |robot: &str, s: u64| (s + phase_of(robot) % 5) % 5 == 0;
        let want: Vec<u64> = (31..52).filter(|&s| on_phase("alpha", s)).collect();
        assert_eq!(seqs(&mut e, "alpha", 0, 52), want);
        assert!(want[0] < 36 && want.len() >= 4, "{want:?}");
        // Each robot has its own phase: over ten robots, at least three of the five.
        let mut phases = std::collections::BTreeSet::new();
        for r in 0..10 {
            let got = seqs(&mut e, &format!("r{r}"), 0, 36);
            assert_eq!(got.len(), 1, "one full window of five: {got:?}");
            phases.insert(got[0] % 5);
        }
        assert!(phases.len() >= 3, "{phases:?}");
        // A gap restarts the window; the phase stays the robot's.
        let got = seqs(&mut e, "alpha", 60, 97);
        assert_eq!(
            got,
            (91..97)
                .filter(|&s| on_phase("alpha", s))
                .collect::<Vec<_>>()
        );
        assert_eq!(e.counters.gaps, 1);
    }

    #[test]
    fn a_swap_keeps_every_sample_and_refuses_other_channels() {
        let mut e = engine(32);
        let out = e.process(&(0..40).map(|s| sample("alpha", s, 0)).collect::<Vec<_>>());
        assert_eq!(out.len(), 9);
        let old = out[0].1.model_id.clone();
        // A longer window: the 40 buffered samples are kept, so it is full after 24 more.
        let dev = Device::flex();
        let longer = {
            let other = engine(64);
            let rec = wakeline_model::modelfile::pack(
                &other.model.net,
                "longer",
                &paper_labels(),
                &other.model.norm,
                &other.model.meta,
            )
            .expect("packs");
            load(rec, &dev).expect("loads")
        };
        e.swap(longer).expect("compatible");
        let out = e.process(&(40..70).map(|s| sample("alpha", s, 0)).collect::<Vec<_>>());
        assert_eq!(
            out.first().map(|o| o.1.seq),
            Some(63),
            "full at sample 63: nothing was lost"
        );
        assert_eq!(out.len(), 7);
        assert!(out
            .iter()
            .all(|o| o.1.model_id != old && o.1.model_id.starts_with("longer-")));
        // Four channels: refused with the reason, the running model stays.
        let mut four = engine(32).model;
        four.header.channels = 4;
        let err = e.swap(four).expect_err("4 channels");
        assert!(
            err.to_string()
                .contains("it takes 4 pressure channels, the data has 3"),
            "{err}"
        );
        assert_eq!(e.counters.models_loaded, 1);
        assert!(e.model().id().starts_with("longer-"));
    }

    #[test]
    fn malformed_and_unknown_payloads_are_counted_and_dropped() {
        let mut e = engine(32);
        let mut bad = sample("alpha", 0, 0);
        bad.payload.truncate(7);
        let mut other = sample("alpha", 1, 0);
        other.encoding = "application/octet-stream;wakeline.RangeSample.v1".into();
        let mut nokey = sample("alpha", 2, 0);
        nokey.key = "elsewhere/x".into();
        let mut garbage = sample("alpha", 3, 0);
        garbage.payload = vec![0xff; 3000];
        assert!(e.process(&[bad, other, nokey, garbage]).is_empty());
        assert_eq!(e.counters.received, 4);
        assert_eq!(e.counters.malformed, 2);
        assert_eq!(e.counters.unknown, 2);
        assert_eq!(e.robots(), 0);
    }

    /// `sample` with one reading replaced.
    #[test]
    fn the_robot_table_is_bounded_and_evicts_the_least_recently_heard() {
        let mut e = engine(32);
        e.max_robots = 3;
        for (k, r) in ["a", "b", "c"].iter().enumerate() {
            e.process(&[sample(r, k as u64, 0)]);
        }
        e.process(&[sample("a", 10, 0)]);
        // d evicts b (c was heard after b; a again last).
        e.process(&[sample("d", 0, 0)]);
        assert_eq!(e.robots(), 3);
        assert_eq!(e.counters.robots_evicted, 1);
        for r in 0..100 {
            e.process(&[sample(&format!("flood{r}"), 0, 0)]);
        }
        assert_eq!(e.robots(), 3);
        assert_eq!(e.counters.robots_evicted, 101);
    }

    fn bad_sample(robot: &str, seq: u64, debiased: f32, fault: u8) -> Delivery {
        let mut d = sample(robot, seq, 0);
        let mut s: PressureSample = wakeline_schema::decode(&d.payload).expect("decodes");
        s.sensors[1].debiased_pa = debiased;
        s.sensors[1].fault = fault;
        d.payload = encode(&s);
        d
    }

    fn finite(e: &Estimate) -> bool {
        let st = [&e.fused, &e.single];
        st.iter().all(|s| {
            s.x_norm.is_finite()
                && s.x_mm.is_finite()
                && s.speed_probs
                    .iter()
                    .chain(&s.direction_probs)
                    .all(|p| p.is_finite())
        })
    }

    #[test]
    fn a_bad_value_never_enters_a_window_nor_the_fuser() {
        let bad = [
            (f32::NAN, 0),
            (f32::INFINITY, 0),
            (f32::NEG_INFINITY, 0),
            (1e30, 0),
            (-1e30, 0),
            (12.0, wakeline_schema::fault::RAW_RANGE),
        ];
        for (k, &(value, fault)) in bad.iter().enumerate() {
            let mut e = engine(32);
            let mut batch: Vec<Delivery> = (0..40).map(|s| sample("alpha", s, 0)).collect();
            batch.push(bad_sample("alpha", 40, value, fault));
            batch.extend((41..200).map(|s| sample("alpha", s, 0)));
            let out = e.process(&batch);
            assert_eq!(e.counters.invalid_samples, 1, "case {k}");
            // 9 estimates before the bad sample; the window restarts after it and is full again
            // at sample 72: 128 more, every one finite.
            assert_eq!(out.len(), 9 + 128, "case {k}");
            assert!(
                out.iter().all(|(_, est)| finite(est)),
                "case {k}: {value} {fault}"
            );
            assert!(out.iter().all(|(_, est)| est.seq != 40));
            assert_eq!(out[9].1.seq, 72, "case {k}");
        }
    }

    #[test]
    fn a_pool_member_estimates_its_robots_warms_its_heirs_and_takes_over_without_a_refill() {
        let sl = 16;
        let mut e = engine(sl).with_node("e1");
        let mut shares = Shares::new("e1", 1000);
        shares.join("e2", 1000);
        shares.join("e3", 1000);
        // Robots by what e1 does with them once live.
        let mut live = shares.clone();
        live.go_live();
        let by = |i: Interest| {
            (0..200)
                .map(|k| format!("r{k}"))
                .find(|r| live.interest(r) == i)
                .expect("a robot")
        };
        let (own, warm, other) = (by(Interest::Own), by(Interest::Warm), by(Interest::Other));
        // (Each change applies to every sample from here on: `set_shares_at(…, 0)`.)
        // Warming up: not live yet, nothing published, every window but the others' filled.
        e.set_shares_at(shares, 0);
        let feed = |e: &mut Engine, seq: u64| {
            e.process(&[
                sample(&own, seq, 0),
                sample(&warm, seq, 0),
                sample(&other, seq, 0),
            ])
        };
        for seq in 0..sl as u64 {
            assert!(feed(&mut e, seq).is_empty(), "nothing before the token");
        }
        assert_eq!(e.robots(), 2, "the other member's robot is not windowed");
        assert_eq!(e.counters.others, sl as u64);
        // Live: its own robot at once (its window is already full), the warm one never.
        e.set_shares_at(live.clone(), 0);
        let out = feed(&mut e, sl as u64);
        let names: Vec<&str> = out.iter().map(|(r, _)| r.as_str()).collect();
        assert_eq!(names, [own.as_str()]);
        assert_eq!(out[0].1.node, "e1");
        // The owner of the warm robot leaves: e1 estimates it at its next sample.
        let owner = live.owner(&warm).expect("owner").to_owned();
        let mut after = live.clone();
        after.leave(&owner);
        e.set_shares_at(after.clone(), 0);
        let out = feed(&mut e, sl as u64 + 1);
        let names: Vec<&str> = out.iter().map(|(r, _)| r.as_str()).collect();
        assert!(names.contains(&warm.as_str()), "{names:?}");
        // A newcomer that wins e1's robot takes it; e1 stops estimating it but, now second,
        // keeps its window warm. A second newcomer above e1 too: e1 drops the window.
        let outranks = |base: &Shares, from: usize| {
            (from..from + 2000)
                .map(|k| format!("n{k}"))
                .find(|n| {
                    let mut s = base.clone();
                    s.join(n, 1000);
                    s.owner(&own) == Some(n.as_str())
                })
                .expect("a newcomer winning the robot")
        };
        let mut joined = after.clone();
        joined.join(&outranks(&after, 0), 1000);
        assert_eq!(joined.interest(&own), Interest::Warm);
        e.set_shares_at(joined.clone(), 0);
        let out = feed(&mut e, sl as u64 + 2);
        assert!(out.iter().all(|(r, _)| r.as_str() != own), "handed over");
        assert!(e.robots.contains_key(&own), "kept warm");
        let mut third = joined.clone();
        third.join(&outranks(&joined, 5000), 1000);
        assert_eq!(third.interest(&own), Interest::Other);
        e.set_shares_at(third, 0);
        let before = e.counters.robots_handed_over;
        feed(&mut e, sl as u64 + 3);
        assert!(!e.robots.contains_key(&own), "dropped");
        assert!(e.counters.robots_handed_over > before);
    }

    #[test]
    fn a_sample_belongs_to_whoever_owned_its_robot_when_it_was_taken() {
        let sl = 8;
        let mut e = engine(sl).with_node("e1");
        let warming = Shares::new("e1", 1000);
        let mut live = warming.clone();
        live.go_live();
        e.set_shares(warming);
        for seq in 0..sl as u64 {
            assert!(e.process(&[sample("r1", seq, 0)]).is_empty());
        }
        // The token is declared between the samples taken at seq sl and sl + 1 (their host times
        // are 20 ms apart): the first is still the warm-up's, however late it is processed.
        let host_ns = |seq: u64| 1_000_000_000 + seq * 20_000_000;
        e.set_shares_at(live, host_ns(sl as u64) + 10_000_000);
        assert!(
            e.process(&[sample("r1", sl as u64, 0)]).is_empty(),
            "taken before the change"
        );
        let out = e.process(&[sample("r1", sl as u64 + 1, 0)]);
        assert_eq!(out.len(), 1, "taken after it");
    }
}
