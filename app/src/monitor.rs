//! A live view of the keyspace: per robot, the latest pressures and position, sample rate, loss
//! and error counters, the trial's progress, and the estimator's output beside the truth the
//! trial knows (x from the laser, v from the trial configuration, d from the current pass) with
//! running accuracies over the passes.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::Result;
use wakeline_schema::keys::{parse_robot_key, RobotTopic};
use wakeline_schema::{
    argmax, decode_with_encoding, Direction, Estimate, PressureSample, RangeSample, ServiceStatus,
    TrialEvent, TrialEventKind,
};

/// Running scores of the estimates received during passes.
#[derive(Debug, Default, Clone, Copy)]
struct Score {
    n: u64,
    speed_ok: u64,
    dir_ok: u64,
    se_x: f64,
}

impl Score {
    fn add(&mut self, x_err_norm: f64, speed_ok: bool, dir_ok: bool) {
        self.n += 1;
        self.speed_ok += u64::from(speed_ok);
        self.dir_ok += u64::from(dir_ok);
        self.se_x += x_err_norm * x_err_norm;
    }
    fn text(&self) -> String {
        if self.n == 0 {
            return "-".into();
        }
        let n = self.n as f64;
        format!(
            "v {:3.0}% d {:3.0}% rmse {:.3}",
            100.0 * self.speed_ok as f64 / n,
            100.0 * self.dir_ok as f64 / n,
            (self.se_x / n).sqrt()
        )
    }
}

/// Range samples kept per robot to pair each estimate with the truth at its own sample.
const TRUTH_HISTORY: usize = 8192;

/// Estimates held per robot until the range sample they were made at arrives: an estimate can
/// overtake its own sample's range (they come from different publishers), most often under load.
const AWAIT_TRUTH: usize = 1024;

/// The truth at one sample: the laser's x and the trial's speed and pass direction in force when
/// that sample arrived.
#[derive(Debug, Clone, Copy)]
struct Truth {
    x_mm: f32,
    speed_mm_min: Option<f32>,
    direction: Option<Direction>,
}

#[derive(Debug, Default)]
struct RobotView {
    samples: u64,
    seq_jumps: u64,
    last_seq: Option<u64>,
    pressure: Vec<f32>,
    baseline_ready: bool,
    x_mm: f32,
    trial: String,
    pass: String,
    events: u64,
    status: Option<ServiceStatus>,
    rate_mark: Option<(Instant, u64)>,
    rate_hz: f64,
    /// The trial's Stop has come (and no Start since).
    stopped: bool,
    /// Truth from the trial: speed (mm/min) and the direction of the pass in progress.
    speed_mm_min: Option<f32>,
    direction: Option<Direction>,
    estimate: Option<Estimate>,
    estimates: u64,
    /// Estimates whose sample's range had already left the history, or never came while they
    /// were held.
    unpaired: u64,
    /// Estimates that came before their sample's range, by epoch and sequence number: each is
    /// judged when its range comes (ranges come in order, so estimates are still judged in the
    /// order of their samples).
    awaiting: BTreeMap<(u32, u64), Estimate>,
    fused: Score,
    single: Score,
    /// The per-pass estimate (speed and direction over the pass, x̂ of the single window).
    per_pass: Score,
    /// At the end of each pass: the per-pass estimate's speed and direction right, of passes.
    pass_end: (u64, u64, u64),
    /// The estimator's pass index at the last estimate made inside the range in this pass, and
    /// the latest estimate under that index: what the end of the pass is judged on (a return
    /// the estimator begins in the turnaround, before the trial's event, is the next pass's).
    pass_in_range: Option<(u32, Estimate)>,
    /// Lines to print once (the end of a pass).
    pending: Vec<String>,
    /// Truth by epoch and sequence number (what names a sample).
    truth: BTreeMap<(u32, u64), Truth>,
}

impl RobotView {
    fn range(&mut self, x: &RangeSample) {
        self.x_mm = x.x_mm;
        self.truth.insert(
            (x.epoch, x.seq),
            Truth {
                x_mm: x.x_mm,
                speed_mm_min: self.speed_mm_min,
                direction: self.direction,
            },
        );
        while self.truth.len() > TRUTH_HISTORY {
            self.truth.pop_first();
        }
        if let Some(e) = self.awaiting.remove(&(x.epoch, x.seq)) {
            let truth = self.truth.get(&(x.epoch, x.seq)).copied();
            self.judge(&e, truth);
        }
    }

    /// Scores an estimate against the truth of the sample it was made at (paired by sequence
    /// number, never by arrival: an estimate arrives after later samples), during passes inside
    /// the effective range (|x| ≤ 120 mm, where the estimator's labels live).
    fn estimate(&mut self, e: Estimate) {
        self.estimates += 1;
        let key = (e.epoch, e.seq);
        match self.truth.get(&key).copied() {
            Some(truth) => self.judge(&e, Some(truth)),
            // Older than the newest range: ranges come in order, so its own was lost.
            None if self.truth.last_key_value().is_some_and(|(k, _)| key < *k) => {
                self.unpaired += 1;
                self.judge(&e, None);
            }
            None => {
                self.awaiting.insert(key, e.clone());
                while self.awaiting.len() > AWAIT_TRUTH {
                    self.awaiting.pop_first();
                    self.unpaired += 1;
                }
            }
        }
        self.estimate = Some(e);
    }

    /// Scores `e` against `truth` (inside the range, during a pass) and keeps what the end of
    /// the pass is judged on.
    fn judge(&mut self, e: &Estimate, truth: Option<Truth>) {
        if let Some(Truth {
            x_mm,
            speed_mm_min: Some(v),
            direction: Some(d),
        }) = truth.filter(|t| t.x_mm.abs() <= 120.0)
        {
            let truth_speed = e
                .speed_classes_mm_min
                .iter()
                .position(|c| (c - v).abs() < 1.0);
            let x = f64::from(x_mm) / 120.0;
            for (score, st) in [(&mut self.fused, &e.fused), (&mut self.single, &e.single)] {
                score.add(
                    f64::from(st.x_norm) - x,
                    truth_speed == Some(argmax(&st.speed_probs)),
                    argmax(&st.direction_probs) == d.index(),
                );
            }
            // A pass without a track yet has no speed.
            self.per_pass.add(
                f64::from(e.pass.x_mm) / 120.0 - x,
                truth_speed.is_some() && truth_speed == e.pass.speed_class(),
                argmax(&e.pass.direction_probs) == d.index(),
            );
            self.pass_in_range = Some((e.pass.index, e.clone()));
        } else if let Some((k, last)) = &mut self.pass_in_range {
            // Beyond the range: the pass the leader was last in the range for keeps the latest
            // estimate under its index.
            if e.pass.index == *k {
                *last = e.clone();
            }
        }
    }

    /// A pass ended (the trial's event): what the per-pass estimate says for it, against the
    /// truth of the pass that ended: the latest estimate under the index the estimator gave the
    /// pass while the leader was in the range (else the latest estimate).
    fn pass_ended(&mut self, index: u32) {
        let judged = self.pass_in_range.take().map(|(_, e)| e);
        let (Some(e), Some(v), Some(d)) = (
            judged.as_ref().or(self.estimate.as_ref()),
            self.speed_mm_min,
            self.direction,
        ) else {
            return;
        };
        let p = &e.pass;
        let (vi, di) = (argmax(&p.speed_probs), argmax(&p.direction_probs));
        // No track yet, no speed.
        let said = p
            .speed_class()
            .and_then(|k| e.speed_classes_mm_min.get(k).copied());
        let (v_ok, d_ok) = (said.is_some_and(|s| (s - v).abs() < 1.0), di == d.index());
        self.pass_end.0 += u64::from(v_ok);
        self.pass_end.1 += u64::from(d_ok);
        self.pass_end.2 += 1;
        let said_text = said.map_or("-".into(), |s| format!("{s:.0}"));
        self.pending.push(format!(
            "end of pass {index} {d:?} at {v:.0} mm/min: per-pass v̂ {said_text} ({:.2}; {:.0} mm/min from {:.0} s of track) {} | d̂ {} ({:.2}) {} | fused v̂ {:.0} | passes right so far: v {}/{} d {}/{}",
            p.speed_probs.get(vi).copied().unwrap_or(0.0),
            p.speed_mm_min,
            p.span_s,
            if v_ok { "right" } else { "WRONG" },
            if di == 0 { "P" } else { "N" },
            p.direction_probs.get(di).copied().unwrap_or(0.0),
            if d_ok { "right" } else { "WRONG" },
            e.speed_classes_mm_min
                .get(argmax(&e.fused.speed_probs))
                .copied()
                .unwrap_or(f32::NAN),
            self.pass_end.0,
            self.pass_end.2,
            self.pass_end.1,
            self.pass_end.2,
        ));
    }
}

#[derive(Debug, Default)]
struct View {
    robots: BTreeMap<String, RobotView>,
    /// Services that are not robots (the estimator's node), by key.
    services: BTreeMap<String, ServiceStatus>,
    malformed: u64,
}

/// A payload as its key's type `M`, if it decodes as that and can be true (no NaN, no control
/// character in a string this view prints).
fn typed<M: wakeline_schema::Message + wakeline_schema::Plausible>(
    enc: &str,
    bytes: &[u8],
) -> Result<M, ()> {
    let m: M = decode_with_encoding(enc, bytes).map_err(|_| ())?;
    match m.implausible() {
        Some(_) => Err(()),
        None => Ok(m),
    }
}

impl View {
    /// One payload heard on `key`: decoded as the key's type, refused (counted malformed) or
    /// taken into its robot's view.
    fn take(&mut self, key: &str, enc: &str, bytes: &[u8]) {
        let Ok((robot, topic)) = parse_robot_key(key) else {
            return;
        };
        let mut bad = false;
        let r = self.robots.entry(robot.to_string()).or_default();
        match topic {
            RobotTopic::Pressure => match typed::<PressureSample>(enc, bytes) {
                Ok(p) => {
                    if r.last_seq.is_some_and(|l| p.seq != l + 1) {
                        r.seq_jumps += 1;
                    }
                    r.last_seq = Some(p.seq);
                    r.samples += 1;
                    r.pressure = p.sensors.iter().map(|x| x.debiased_pa).collect();
                    r.baseline_ready = p.baseline_ready;
                }
                Err(_) => bad = true,
            },
            RobotTopic::Range => match typed::<RangeSample>(enc, bytes) {
                Ok(x) => r.range(&x),
                Err(_) => bad = true,
            },
            RobotTopic::Trial => match typed::<TrialEvent>(enc, bytes) {
                Ok(e) => {
                    r.events += 1;
                    if let TrialEventKind::PassEnd { index } = e.kind {
                        r.pass_ended(index);
                    }
                    r.trial = e.trial_id.clone();
                    r.stopped = matches!(e.kind, TrialEventKind::Stop { .. });
                    r.speed_mm_min = Some(e.config.speed_mm_min);
                    r.direction = match e.kind {
                        TrialEventKind::PassStart { direction, .. } => Some(direction),
                        _ => None,
                    };
                    r.pass = match e.kind {
                        TrialEventKind::Start => "still water".into(),
                        TrialEventKind::PropellerOn => "propeller on".into(),
                        TrialEventKind::PassStart { index, direction } => {
                            format!("pass {index} {direction:?}")
                        }
                        TrialEventKind::PassEnd { index } => {
                            format!("dwell after pass {index}")
                        }
                        TrialEventKind::Stop { completed, .. } => {
                            if completed {
                                "done".into()
                            } else {
                                "aborted".into()
                            }
                        }
                    };
                }
                Err(_) => bad = true,
            },
            RobotTopic::Estimate => match typed::<Estimate>(enc, bytes) {
                // An estimate for another robot than its key names is refused.
                Ok(e) if e.robot == robot.as_str() => r.estimate(e),
                Ok(_) | Err(_) => bad = true,
            },
            RobotTopic::Status(_) => match typed::<ServiceStatus>(enc, bytes) {
                Ok(st) if st.service == "estimator" => {
                    self.services.insert(key.to_owned(), st);
                    self.robots
                        .retain(|_, r| r.samples > 0 || r.estimates > 0 || r.events > 0);
                }
                Ok(st) => r.status = Some(st),
                Err(_) => bad = true,
            },
            _ => {}
        }
        if bad {
            self.malformed += 1;
        }
    }
}

pub struct Monitor {
    view: Arc<Mutex<View>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Monitor {
    pub async fn start(session: &zenoh::Session, key: &str) -> Result<Self> {
        let view = Arc::new(Mutex::new(View::default()));
        let v = view.clone();
        let sub = session
            .declare_subscriber(key.to_owned())
            .callback(move |s| {
                let enc = s.encoding().to_string();
                let bytes = s.payload().to_bytes();
                if let Ok(mut view) = v.lock() {
                    view.take(s.key_expr().as_str(), &enc, &bytes);
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
        Ok(Self { view, _sub: sub })
    }

    pub fn print_line(&self) {
        let Ok(mut view) = self.view.lock() else {
            return;
        };
        if view.robots.is_empty() {
            println!("waiting for data ...");
        }
        for (name, r) in view.robots.iter_mut() {
            for line in r.pending.drain(..) {
                println!("{name:>10} | {line}");
            }
            let now = Instant::now();
            if let Some((t, n)) = r.rate_mark {
                let dt = now.duration_since(t).as_secs_f64();
                if dt > 0.2 {
                    r.rate_hz = (r.samples - n) as f64 / dt;
                    r.rate_mark = Some((now, r.samples));
                }
            } else {
                r.rate_mark = Some((now, r.samples));
            }
            let p: Vec<String> = r.pressure.iter().map(|v| format!("{v:7.1}")).collect();
            let c = |k: &str| r.status.as_ref().and_then(|s| s.counter(k)).unwrap_or(0);
            println!(
                "{name:>10} | x {:7.1} mm | p [{}] Pa{} | {:6.1} Hz | {:>7} samples | lost {} crc {} resets {} | {}",
                r.x_mm,
                p.join(" "),
                if r.baseline_ready { "" } else { " (baseline)" },
                r.rate_hz,
                r.samples,
                c("lost_frames"),
                c("crc_errors"),
                c("resets"),
                r.pass
            );
            if let Some(e) = &r.estimate {
                let t = r.truth.get(&(e.epoch, e.seq)).copied();
                let f = &e.fused;
                let class = |i: usize| e.speed_classes_mm_min.get(i).copied().unwrap_or(f32::NAN);
                let (vi, di) = (argmax(&f.speed_probs), argmax(&f.direction_probs));
                let pv = argmax(&e.pass.speed_probs);
                println!(
                    "{:>10} | x̂ {:7.1} mm{} (single {:7.1}) vs x {:7.1} | v̂ {:4.0} ({:.2}) vs v {} | d̂ {} ({:.2}) vs d {} | pass {}: x̂ {:7.1} v̂ {:>4} ({:.2}) after {:4.1} s | fused {} | single {} | per pass {} | {} µs",
                    "estimate",
                    f.x_mm,
                    if e.x_reliable { "" } else { " (unreliable)" },
                    e.single.x_mm,
                    t.map_or(f32::NAN, |t| t.x_mm.clamp(-120.0, 120.0)),
                    class(vi),
                    f.speed_probs.get(vi).copied().unwrap_or(0.0),
                    t.and_then(|t| t.speed_mm_min).map_or("-".into(), |v| format!("{v:.0}")),
                    if di == 0 { "P" } else { "N" },
                    f.direction_probs.get(di).copied().unwrap_or(0.0),
                    t.and_then(|t| t.direction).map_or("-".into(), |d| format!("{d:?}")),
                    e.pass.index,
                    e.pass.x_mm,
                    // No track yet, no speed.
                    e.pass
                        .speed_class()
                        .map_or("-".into(), |k| format!("{:.0}", class(k))),
                    e.pass.speed_probs.get(pv).copied().unwrap_or(0.0),
                    e.pass.since_start_s,
                    r.fused.text(),
                    r.single.text(),
                    r.per_pass.text(),
                    e.latency_us
                );
            }
        }
    }

    /// Whether `robot`'s trial has stopped (its Stop event came, and no Start after it).
    pub fn trial_stopped(&self, robot: &str) -> bool {
        self.view
            .lock()
            .is_ok_and(|v| v.robots.get(robot).is_some_and(|r| r.stopped))
    }

    pub fn print_summary(&self) {
        let Ok(view) = self.view.lock() else { return };
        println!();
        for (name, r) in &view.robots {
            let c = |k: &str| r.status.as_ref().and_then(|s| s.counter(k)).unwrap_or(0);
            println!(
                "{name}: received {} pressure samples, {} trial events (trial {}); sequence jumps seen here {}; edge counted frames {}, lost {}, corrupt {}, resets {}, reconnects {}",
                r.samples,
                r.events,
                if r.trial.is_empty() { "-" } else { &r.trial },
                r.seq_jumps,
                c("frames"),
                c("lost_frames"),
                c("crc_errors") + c("cobs_errors") + c("length_errors"),
                c("resets"),
                c("reconnects")
            );
        }
        for (name, r) in &view.robots {
            if r.estimates > 0 {
                println!(
                    "{name}: {} estimates ({} without their sample's range); scored against their own sample during passes within ±120 mm ({} of them): fused {} | single window {} | per pass {}",
                    r.estimates,
                    r.unpaired + r.awaiting.len() as u64,
                    r.fused.n,
                    r.fused.text(),
                    r.single.text(),
                    r.per_pass.text()
                );
                if r.pass_end.2 > 0 {
                    println!(
                        "{name}: at the end of each pass, the per-pass estimate had the speed right in {} of {} passes and the direction in {}",
                        r.pass_end.0, r.pass_end.2, r.pass_end.1
                    );
                }
            }
        }
        for st in view.services.values() {
            let c = |k: &str| st.counter(k).unwrap_or(0);
            println!(
                "estimator {}: {}; received {}, estimates {}, batches {}, gaps {}, malformed {}, unknown {}",
                st.node,
                st.state,
                c("received"),
                c("estimates"),
                c("batches"),
                c("gaps"),
                c("malformed"),
                c("unknown")
            );
        }
        if view.malformed > 0 {
            println!("malformed payloads dropped: {}", view.malformed);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wakeline_schema::StateEstimate;

    #[test]
    fn escape_sequences_and_a_payload_of_another_type_are_refused() {
        use wakeline_schema::{encode, encoding_string, TrialConfig, TrialSource};
        let mut view = View::default();
        let ev = TrialEvent {
            trial_id: "t\u{1b}[2J".into(),
            kind: TrialEventKind::Start,
            device_time_us: 0,
            host_time_ns: 0,
            config: TrialConfig {
                y_mm: 250.0,
                speed_mm_min: 600.0,
                repetitions: 1,
                x_limit_mm: 180.0,
                source: TrialSource::Testbed { seed: 1 },
            },
        };
        view.take(
            "wakeline/r1/trial",
            &encoding_string::<TrialEvent>(),
            &encode(&ev),
        );
        // A range sample on the edge's status key.
        view.take(
            "wakeline/r1/status/edge",
            &encoding_string::<RangeSample>(),
            &encode(&range(1, 10.0)),
        );
        assert_eq!(view.malformed, 2);
        assert!(view
            .robots
            .get("r1")
            .is_none_or(|r| r.trial.is_empty() && r.status.is_none()));
    }

    fn range(seq: u64, x_mm: f32) -> RangeSample {
        RangeSample {
            seq,
            epoch: 0,
            device_time_us: seq * 20_000,
            host_time_ns: 0,
            adc: 0,
            range_mm: 400.0 + x_mm,
            x_mm,
        }
    }

    fn estimate(seq: u64, x_norm: f32) -> Estimate {
        let st = StateEstimate {
            x_norm,
            x_mm: x_norm * 120.0,
            speed_probs: vec![0.0, 0.0, 1.0, 0.0, 0.0],
            direction_probs: vec![1.0, 0.0],
        };
        Estimate {
            robot: "r1".into(),
            epoch: 0,
            seq,
            host_time_ns: 0,
            fused: st.clone(),
            single: st,
            pass: wakeline_schema::PassEstimate::unknown(5, 2),
            x_reliable: true,
            speed_classes_mm_min: vec![400.0, 500.0, 600.0, 700.0, 800.0],
            model_id: "m".into(),
            latency_us: 0,
            node: "estimator".into(),
        }
    }

    #[test]
    fn an_estimate_is_scored_against_its_own_sample_not_the_latest() {
        let mut r = RobotView {
            speed_mm_min: Some(600.0),
            direction: Some(Direction::P),
            ..RobotView::default()
        };
        // The carriage moves 1 mm per sample; the estimates arrive 40 samples late and are
        // exact for their own sample.
        for seq in 0..200u64 {
            r.range(&range(seq, seq as f32 - 100.0));
            if seq >= 40 {
                let s = seq - 40;
                r.estimate(estimate(s, (s as f32 - 100.0) / 120.0));
            }
        }
        assert_eq!(r.estimates, 160);
        assert_eq!(r.unpaired, 0);
        assert!(r.fused.n > 100, "{}", r.fused.n);
        assert!(
            r.fused.se_x < 1e-9,
            "paired by seq: no error ({})",
            r.fused.se_x
        );
        assert_eq!((r.fused.speed_ok, r.fused.dir_ok), (r.fused.n, r.fused.n));
        // An estimate that comes before its sample's range waits for it, and is scored then.
        let n = r.fused.n;
        r.estimate(estimate(10_000, (10_000.0 - 100.0) / 120.0));
        assert_eq!((r.unpaired, r.awaiting.len(), r.fused.n), (0, 1, n));
        r.range(&range(10_000, 10_000.0 - 100.0));
        assert_eq!((r.unpaired, r.awaiting.len()), (0, 0));
        assert_eq!(r.fused.n, n, "beyond ±120 mm: paired, not scored");
        r.estimate(estimate(10_001, 0.05));
        r.range(&range(10_001, 6.0));
        assert_eq!(r.fused.n, n + 1);
        assert!(r.fused.se_x < 1e-9, "scored against its own sample");
        // One whose range was lost (older than the newest range) is counted at once.
        r.estimate(estimate(5_000, 0.0));
        assert_eq!((r.unpaired, r.awaiting.len()), (1, 0));
        // The truth of a sample is the pass in force when it arrived.
        r.direction = Some(Direction::N);
        r.range(&range(200, 0.0));
        r.estimate(estimate(200, 0.0));
        assert_eq!(
            r.fused.dir_ok + 1,
            r.fused.n,
            "direction N: the estimate said P"
        );
    }

    /// The pairing rule's shared cases (`tests/golden/monitor_pairing.json`, which the Python
    /// monitor's tests read too), fed as payloads on their keys.
    #[test]
    fn the_monitor_follows_the_shared_pairing_cases() {
        use serde_json::Value;
        use wakeline_schema::{encode, encoding_string, TrialConfig, TrialSource};
        // The package's directory as cargo names it when it runs the test (a binary reused from
        // another clone's build would read that clone's file), else as it was at build time.
        let dir = std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(
            || env!("CARGO_MANIFEST_DIR").into(),
            std::path::PathBuf::from,
        );
        let path = dir.join("../tests/golden/monitor_pairing.json");
        let text = std::fs::read_to_string(&path).expect("the golden cases");
        let golden: Value = serde_json::from_str(&text).expect("JSON");
        assert_eq!(golden["await_truth"].as_u64(), Some(AWAIT_TRUTH as u64));
        let robot = golden["robot"].as_str().expect("robot");
        let classes: Vec<f32> = golden["speed_classes_mm_min"]
            .as_array()
            .expect("classes")
            .iter()
            .filter_map(|v| v.as_f64().map(|v| v as f32))
            .collect();
        let num = |v: &Value| v.as_f64().expect("a number");
        let estimate = |epoch: u32, seq: u64, x_mm: f64| {
            let st = StateEstimate {
                x_norm: (x_mm / 120.0) as f32,
                x_mm: x_mm as f32,
                speed_probs: vec![0.9, 0.1],
                direction_probs: vec![0.8, 0.2],
            };
            let mut pass = wakeline_schema::PassEstimate::unknown(2, 2);
            pass.speed_probs = vec![0.9, 0.1];
            pass.direction_probs = vec![0.8, 0.2];
            pass.span_s = 1.0;
            pass.x_mm = x_mm as f32;
            Estimate {
                robot: robot.into(),
                epoch,
                seq,
                host_time_ns: 0,
                fused: st.clone(),
                single: st,
                pass,
                x_reliable: true,
                speed_classes_mm_min: classes.clone(),
                model_id: "m".into(),
                latency_us: 0,
                node: "estimator".into(),
            }
        };
        let event = |kind: TrialEventKind, speed: f32| TrialEvent {
            trial_id: "t".into(),
            kind,
            device_time_us: 0,
            host_time_ns: 0,
            config: TrialConfig {
                y_mm: 250.0,
                speed_mm_min: speed,
                repetitions: 1,
                x_limit_mm: 180.0,
                source: TrialSource::Testbed { seed: 1 },
            },
        };
        let cases = golden["cases"].as_array().expect("cases");
        for case in cases {
            let name = case["name"].as_str().expect("name");
            let mut view = View::default();
            let mut speed = 0.0f32;
            for step in case["steps"].as_array().expect("steps") {
                let s = step.as_array().expect("a step");
                let epoch = |i: usize| s[i].as_u64().expect("epoch") as u32;
                let seq = |i: usize| s[i].as_u64().expect("seq");
                match s[0].as_str().expect("a step's kind") {
                    "pass" => {
                        speed = num(&s[1]) as f32;
                        let direction = match s[2].as_str() {
                            Some("P") => Direction::P,
                            _ => Direction::N,
                        };
                        let e = event(
                            TrialEventKind::PassStart {
                                index: 0,
                                direction,
                            },
                            speed,
                        );
                        view.take(
                            &format!("wakeline/{robot}/trial"),
                            &encoding_string::<TrialEvent>(),
                            &encode(&e),
                        );
                    }
                    "dwell" => {
                        let e = event(TrialEventKind::PassEnd { index: 0 }, speed);
                        view.take(
                            &format!("wakeline/{robot}/trial"),
                            &encoding_string::<TrialEvent>(),
                            &encode(&e),
                        );
                    }
                    "range" => {
                        let mut r = range(seq(2), num(&s[3]) as f32);
                        r.epoch = epoch(1);
                        view.take(
                            &format!("wakeline/{robot}/all/range"),
                            &encoding_string::<RangeSample>(),
                            &encode(&r),
                        );
                    }
                    "estimate" | "estimates" => {
                        let (first, count, x) = if s[0] == "estimate" {
                            (seq(2), 1, num(&s[3]))
                        } else {
                            (seq(2), seq(3), num(&s[4]))
                        };
                        for q in first..first + count {
                            view.take(
                                &format!("wakeline/{robot}/estimate"),
                                &encoding_string::<Estimate>(),
                                &encode(&estimate(epoch(1), q, x)),
                            );
                        }
                    }
                    other => panic!("{name}: unknown step {other}"),
                }
            }
            let r = &view.robots[robot];
            let want = &case["expect"];
            let count = |k: &str| want[k].as_u64().expect("a count");
            assert_eq!(r.per_pass.n, count("scored"), "{name}: scored");
            assert_eq!(r.fused.n, count("scored"), "{name}: scored (fused)");
            let se_mm2 = r.fused.se_x * 120.0 * 120.0;
            assert!(
                (se_mm2 - num(&want["se_x_mm2"])).abs() < 1e-3,
                "{name}: se_x {se_mm2}"
            );
            assert_eq!(r.per_pass.speed_ok, count("speed_ok"), "{name}: speed");
            assert_eq!(r.per_pass.dir_ok, count("dir_ok"), "{name}: direction");
            assert_eq!(r.unpaired, count("unpaired"), "{name}: unpaired");
            let awaiting: Vec<(u32, u64)> = r.awaiting.keys().copied().collect();
            let expected: Vec<(u32, u64)> = match want["awaiting_span"].as_array() {
                Some(span) => {
                    let e = span[0].as_u64().expect("epoch") as u32;
                    let (a, b) = (
                        span[1].as_u64().expect("first"),
                        span[2].as_u64().expect("last"),
                    );
                    (a..=b).map(|q| (e, q)).collect()
                }
                None => want["awaiting"]
                    .as_array()
                    .expect("awaiting")
                    .iter()
                    .map(|p| {
                        (
                            p[0].as_u64().expect("epoch") as u32,
                            p[1].as_u64().expect("seq"),
                        )
                    })
                    .collect(),
            };
            assert_eq!(awaiting, expected, "{name}: awaiting");
            assert_eq!(view.malformed, 0, "{name}");
        }
        assert!(cases.len() >= 7);
    }

    #[test]
    fn the_end_of_a_pass_scores_the_per_pass_estimate_against_that_pass() {
        let mut r = RobotView {
            speed_mm_min: Some(600.0),
            direction: Some(Direction::N),
            ..RobotView::default()
        };
        let mut e = estimate(5, 0.0);
        e.pass.speed_probs = vec![0.05, 0.1, 0.7, 0.1, 0.05];
        e.pass.direction_probs = vec![0.1, 0.9];
        e.pass.span_s = 12.0;
        r.estimate(e.clone());
        r.pass_ended(3);
        assert_eq!(r.pass_end, (1, 1, 1));
        assert!(
            r.pending[0].contains("pass 3 N") && !r.pending[0].contains("WRONG"),
            "{}",
            r.pending[0]
        );
        // The next pass runs at 700 mm/min towards P: the same estimate is wrong on both.
        r.speed_mm_min = Some(700.0);
        r.direction = Some(Direction::P);
        r.pass_ended(4);
        assert_eq!(r.pass_end, (1, 1, 2));
        assert_eq!(r.pending[1].matches("WRONG").count(), 2, "{}", r.pending[1]);
        // A pass without a track has no speed, whatever its (uniform) probabilities' argmax.
        r.speed_mm_min = Some(400.0);
        r.direction = Some(Direction::N);
        let mut e = estimate(6, 0.0);
        e.pass.direction_probs = vec![0.1, 0.9];
        r.estimate(e);
        r.pass_ended(5);
        assert_eq!(r.pass_end, (1, 2, 3));
        assert_eq!(r.pending[2].matches("WRONG").count(), 1, "{}", r.pending[2]);
        assert!(r.pending[2].contains("per-pass v̂ - ("), "{}", r.pending[2]);
        // A return the estimator began in the turnaround (a new index, no track yet) before
        // the trial's event: the pass is judged on the last estimate under the index it had in
        // the range.
        r.speed_mm_min = Some(600.0);
        r.range(&range(7, 100.0));
        let mut e = estimate(7, 0.0);
        e.pass.index = 4;
        e.pass.speed_probs = vec![0.05, 0.1, 0.7, 0.1, 0.05];
        e.pass.direction_probs = vec![0.1, 0.9];
        e.pass.span_s = 12.0;
        r.estimate(e);
        r.range(&range(8, 150.0));
        let mut next = estimate(8, 0.0);
        next.pass.index = 5;
        next.pass.direction_probs = vec![0.9, 0.1];
        r.estimate(next);
        r.pass_ended(6);
        assert_eq!(r.pass_end, (2, 3, 4));
        assert!(!r.pending[3].contains("WRONG"), "{}", r.pending[3]);
        // No estimate yet: nothing to score.
        let mut fresh = RobotView::default();
        fresh.pass_ended(0);
        assert_eq!(fresh.pass_end.2, 0);
    }
}
