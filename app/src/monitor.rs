//! A live view of the keyspace: per robot, the latest pressures and position, sample rate, loss
//! and error counters, and the trial's progress.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::Result;
use wakeline_schema::keys::{parse_robot_key, RobotTopic};
use wakeline_schema::{
    decode_with_encoding, PressureSample, RangeSample, ServiceStatus, TrialEvent, TrialEventKind,
};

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
}

#[derive(Debug, Default)]
struct View {
    robots: BTreeMap<String, RobotView>,
    malformed: u64,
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
                let Ok((robot, topic)) = parse_robot_key(s.key_expr().as_str()) else {
                    return;
                };
                let enc = s.encoding().to_string();
                let bytes = s.payload().to_bytes();
                let Ok(mut view) = v.lock() else { return };
                let mut bad = false;
                let r = view.robots.entry(robot.to_string()).or_default();
                match topic {
                    RobotTopic::Pressure => {
                        match decode_with_encoding::<PressureSample>(&enc, &bytes) {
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
                        }
                    }
                    RobotTopic::Range => match decode_with_encoding::<RangeSample>(&enc, &bytes) {
                        Ok(x) => r.x_mm = x.x_mm,
                        Err(_) => bad = true,
                    },
                    RobotTopic::Trial => match decode_with_encoding::<TrialEvent>(&enc, &bytes) {
                        Ok(e) => {
                            r.events += 1;
                            r.trial = e.trial_id.clone();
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
                    RobotTopic::Status(_) => {
                        match decode_with_encoding::<ServiceStatus>(&enc, &bytes) {
                            Ok(st) => r.status = Some(st),
                            Err(_) => bad = true,
                        }
                    }
                    _ => {}
                }
                if bad {
                    view.malformed += 1;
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
        }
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
        if view.malformed > 0 {
            println!("malformed payloads dropped: {}", view.malformed);
        }
    }
}
