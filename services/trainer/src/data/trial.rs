//! Trials as the estimator sees them: the wire messages of one robot between a trial's Start and
//! Stop. A simulated trial goes through the same emulator bytes and the same edge acquisition as
//! a live one, and a recorded trial is read back from its MCAP file, so both reach the dataset
//! builder by one code path.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use wakeline_edge::acquire::{AcqConfig, Acquisition, VecSink};
use wakeline_schema::keys::{parse_robot_key, RobotTopic};
use wakeline_schema::{
    Plausible, PressureSample, RangeSample, RobotId, TrialConfig, TrialEvent, TrialEventKind,
};
use wakeline_testbed::{FaultPlan, TestbedParams};

#[derive(Debug, thiserror::Error)]
pub enum TrialError {
    #[error("testbed parameters: {0}")]
    Params(String),
    #[error("{0}: not a readable trial file: {1}")]
    Mcap(String, String),
    #[error("{0}: {1}")]
    Io(String, std::io::Error),
    #[error("{0}: no trial event (is this a session file rather than a trial?)")]
    NoStart(String),
    #[error("{0}: no pressure samples")]
    Empty(String),
}

impl TrialError {
    /// The reason alone, without the file it is about (for a table of trials).
    pub fn reason(&self) -> String {
        match self {
            TrialError::Params(r) => r.clone(),
            TrialError::Mcap(_, r) => format!("not a readable trial file: {r}"),
            TrialError::Io(_, e) => e.to_string(),
            TrialError::NoStart(_) => "no trial event".into(),
            TrialError::Empty(_) => "no pressure samples".into(),
        }
    }
}

/// One robot's messages over one trial.
#[derive(Debug, Clone)]
pub struct Trial {
    /// Where it came from (a file, or `sim:y=..,v=..,seed=..`).
    pub origin: String,
    pub trial_id: String,
    pub config: TrialConfig,
    pub pressure: Vec<PressureSample>,
    pub range: Vec<RangeSample>,
    pub events: Vec<TrialEvent>,
    /// Messages left out, by reason (another type than the key's, unparseable, impossible, of
    /// another robot or trial): none of them reaches a dataset.
    pub skipped: BTreeMap<String, u64>,
}

impl Trial {
    /// Builds a trial from its messages (any order). Its id and configuration are its Start
    /// event's; a trial whose Start was not recorded (storage was down when it began) takes them
    /// from its first event (every event carries the trial's configuration), and says so in
    /// [`Trial::skipped`]. With no event at all it is an error.
    pub fn from_messages(
        origin: String,
        mut pressure: Vec<PressureSample>,
        mut range: Vec<RangeSample>,
        mut events: Vec<TrialEvent>,
    ) -> Result<Self, TrialError> {
        events.sort_by_key(|e| e.host_time_ns);
        let mut skipped = BTreeMap::new();
        let start = match events.iter().find(|e| e.kind == TrialEventKind::Start) {
            Some(s) => s,
            None => {
                let first = events
                    .first()
                    .ok_or_else(|| TrialError::NoStart(origin.clone()))?;
                skipped.insert(
                    "Start not recorded: configuration from the first event".into(),
                    1,
                );
                first
            }
        };
        let (trial_id, config) = (start.trial_id.clone(), start.config.clone());
        // One trial: the events of another trial id (a lone event, a second Start) are left out.
        let before = events.len();
        events.retain(|e| e.trial_id == trial_id);
        if events.len() < before {
            skipped.insert(
                "an event of another trial".to_owned(),
                (before - events.len()) as u64,
            );
        }
        if pressure.is_empty() {
            return Err(TrialError::Empty(origin));
        }
        pressure.sort_by_key(|p| p.seq);
        range.sort_by_key(|r| r.seq);
        Ok(Self {
            origin,
            trial_id,
            config,
            pressure,
            range,
            events,
            skipped,
        })
    }

    /// A simulated trial: testbed physics → emulated Arduino bytes → the edge's acquisition
    /// (compensation, debiasing, trial markers), exactly what the edge would publish.
    pub fn simulate(params: &TestbedParams, seed: u64) -> Result<Self, TrialError> {
        // The in-process acquisition's per-board log lines are noise here.
        let _quiet = tracing::subscriber::set_default(tracing::subscriber::NoSubscriber::default());
        let mut emu = wakeline_testbed::emulator(params.clone(), seed, FaultPlan::default())
            .map_err(|e| TrialError::Params(e.to_string()))?;
        let mut acq = Acquisition::new(AcqConfig {
            robot: RobotId::new("sim").map_err(|e| TrialError::Params(e.to_string()))?,
            laser_centre_mm: params.laser.centre_mm,
            fallback_baseline_samples: 250,
        });
        let mut sink = VecSink::default();
        // Host time is simulated time (1 µs after the frame is due), so runs are reproducible.
        const T0_NS: u64 = 1_700_000_000_000_000_000;
        while let Some(chunk) = emu.next_chunk() {
            let host_ns = T0_NS + (chunk.t_s * 1e9) as u64 + 1_000;
            acq.push(&chunk.bytes, host_ns, &mut sink);
            for cmd in sink.commands.drain(..) {
                emu.receive(&cmd);
            }
        }
        let origin = format!(
            "sim:y={},v={},seed={seed}",
            params.trial.y_mm, params.trial.speed_mm_min
        );
        Self::from_messages(origin, sink.pressure, sink.range, sink.trial)
    }

    /// A trial recorded by the storage service (its MCAP bytes, from a file or a zenoh query).
    pub fn from_mcap(origin: &str, bytes: &[u8]) -> Result<Self, TrialError> {
        Self::from_mcap_parts(origin, &[bytes])
    }

    /// A trial recorded in several parts (storage restarted during it), in order.
    ///
    /// Each message is taken only from its key's channel and as its key's type (pressure from
    /// `wakeline/<robot>/all/pressure`, the laser from `…/all/range`, events from `…/trial`), of
    /// one robot, and only if it parses and can be true; everything else is counted in
    /// [`Trial::skipped`] by reason. Only a file that is not MCAP at all, or a trial with no
    /// event or no pressure left, is an error.
    pub fn from_mcap_parts(origin: &str, parts: &[&[u8]]) -> Result<Self, TrialError> {
        let (mut pressure, mut range, mut events) = (Vec::new(), Vec::new(), Vec::new());
        let mut skipped: BTreeMap<String, u64> = BTreeMap::new();
        let mut skip = |why: &str| *skipped.entry(why.to_owned()).or_default() += 1;
        let mut robot: Option<RobotId> = None;
        for bytes in parts {
            let msgs = wakeline_storage::read::messages(bytes)
                .map_err(|e| TrialError::Mcap(origin.to_owned(), e))?;
            for m in &msgs {
                if m.is_rejected() {
                    skip("refused by storage");
                    continue;
                }
                let Ok((r, topic)) = parse_robot_key(&m.topic) else {
                    continue;
                };
                // Estimates, statuses, commands: not training data.
                if !matches!(
                    topic,
                    RobotTopic::Pressure | RobotTopic::Range | RobotTopic::Trial
                ) {
                    continue;
                }
                if m.ty.as_deref() != wakeline_schema::topology::type_of_key(&m.topic) {
                    skip("another type than its key's");
                    continue;
                }
                match &robot {
                    None => robot = Some(r),
                    Some(first) if *first != r => {
                        skip("another robot's message");
                        continue;
                    }
                    Some(_) => {}
                }
                let taken = match topic {
                    RobotTopic::Pressure => typed_plausible(m, &mut pressure),
                    RobotTopic::Range => typed_plausible(m, &mut range),
                    _ => typed_plausible(m, &mut events),
                };
                if let Err(why) = taken {
                    skip(why);
                }
            }
        }
        let mut t = Self::from_messages(origin.to_owned(), pressure, range, events)?;
        for (why, n) in skipped {
            *t.skipped.entry(why).or_default() += n;
        }
        if !t.skipped.is_empty() {
            tracing::warn!(origin, skipped = ?t.skipped, "messages left out of a recorded trial");
        }
        Ok(t)
    }

    pub fn from_mcap_file(path: &Path) -> Result<Self, TrialError> {
        let name = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| TrialError::Io(name.clone(), e))?;
        Self::from_mcap(&name, &bytes)
    }

    /// The trial's messages as robot `robot`'s edge puts them on zenoh, in publish order (by host
    /// time): (host ns, key, zenoh encoding, payload). What storage would record of it.
    pub fn wire_messages(&self, robot: &RobotId) -> Vec<(u64, String, String, Vec<u8>)> {
        use wakeline_schema::{encode, encoding_string};
        let mut msgs: Vec<(u64, String, String, Vec<u8>)> = Vec::new();
        for e in &self.events {
            let enc = encoding_string::<TrialEvent>();
            msgs.push((e.host_time_ns, robot.trial(), enc, encode(e)));
        }
        for p in &self.pressure {
            let enc = encoding_string::<PressureSample>();
            msgs.push((p.host_time_ns, robot.pressure(), enc, encode(p)));
        }
        for r in &self.range {
            let enc = encoding_string::<RangeSample>();
            msgs.push((r.host_time_ns, robot.range(), enc, encode(r)));
        }
        msgs.sort_by_key(|m| m.0);
        msgs
    }

    /// Number of sensors (channels), from the first sample.
    pub fn channels(&self) -> usize {
        self.pressure.first().map_or(0, |p| p.sensors.len())
    }
}

/// Every trial file under `dir` (a storage directory, or a directory of them), in path order,
/// with the files that hold no trial (the storage's session files) left out and named.
pub fn trials_under(dir: &Path) -> Result<(Vec<Trial>, Vec<PathBuf>), TrialError> {
    fn walk(d: &Path, out: &mut Vec<PathBuf>) -> Result<(), TrialError> {
        let io = |e| TrialError::Io(d.display().to_string(), e);
        let mut entries: Vec<PathBuf> = std::fs::read_dir(d)
            .map_err(io)?
            .map(|e| e.map(|e| e.path()))
            .collect::<Result<_, _>>()
            .map_err(io)?;
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(&p, out)?;
            } else if p.extension().is_some_and(|e| e == "mcap") {
                out.push(p);
            }
        }
        Ok(())
    }
    let mut files = Vec::new();
    walk(dir, &mut files)?;
    let (mut trials, mut not_trials) = (Vec::new(), Vec::new());
    for f in files {
        match Trial::from_mcap_file(&f) {
            Ok(t) => trials.push(t),
            Err(TrialError::NoStart(_) | TrialError::Empty(_)) => not_trials.push(f),
            Err(e) => return Err(e),
        }
    }
    Ok((trials, not_trials))
}

/// Decodes a stored message as `M` and keeps it if it can be true.
fn typed_plausible<M: serde::de::DeserializeOwned + Plausible>(
    m: &wakeline_storage::read::StoredMessage,
    out: &mut Vec<M>,
) -> Result<(), &'static str> {
    let v: M = m.typed().ok_or("does not parse")?;
    if v.implausible().is_some() {
        return Err("cannot be true");
    }
    out.push(v);
    Ok(())
}

/// The testbed parameters of one configuration of the paper's grid.
pub fn grid_params(
    base: &TestbedParams,
    y_mm: f64,
    speed_mm_min: f64,
    repetitions: u32,
) -> TestbedParams {
    let mut p = base.clone();
    p.trial.y_mm = y_mm;
    p.trial.speed_mm_min = speed_mm_min;
    p.trial.repetitions = repetitions;
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_simulated_trial_has_the_edges_messages() {
        let mut p = TestbedParams::default();
        p.trial.repetitions = 1;
        p.trial.speed_mm_min = 800.0;
        let t = Trial::simulate(&p, 3).expect("simulates");
        assert_eq!(t.channels(), 3);
        assert_eq!(t.pressure.len(), t.range.len());
        assert_eq!(t.config.speed_mm_min, 800.0);
        let passes = t
            .events
            .iter()
            .filter(|e| matches!(e.kind, TrialEventKind::PassStart { .. }))
            .count();
        assert_eq!(passes, 2);
        assert!(t.pressure.windows(2).all(|w| w[1].seq == w[0].seq + 1));
        assert!(t.pressure.last().is_some_and(|s| s.baseline_ready));
    }

    #[test]
    fn bytes_that_are_not_mcap_are_an_error() {
        let e = Trial::from_mcap("x.mcap", b"not an mcap file").expect_err("rejects");
        assert!(e.to_string().contains("x.mcap"), "{e}");
    }
}
