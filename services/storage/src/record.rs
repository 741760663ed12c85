//! Routing received samples into files: one MCAP file per trial (Start to Stop of the robot's
//! trial events), and a session file per robot for whatever arrives outside a trial.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use wakeline_schema::keys::{parse_robot_key, RobotTopic};
use wakeline_schema::{decode_with_encoding, TrialEvent, TrialEventKind, TrialSource};

use crate::convert;
use crate::file::{FileError, TrialFile};
use crate::index::{self, TrialEntry, META_CONTINUES, META_END, META_TRIAL, META_UNATTRIBUTED};
use crate::recover::Interrupted;

/// A robot that sends within this long of an interrupted trial's last message may still be in
/// that trial: its messages are recorded in a continuation file, which the robot's next trial
/// event confirms (an event of that trial) or refutes (an event of another: a trial began while
/// storage was down, and the file is kept as unattributed, never as the old trial's).
pub const RESUME_WINDOW_NS: u64 = 60_000_000_000;

/// What the recorder counts.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct RecordCounters {
    pub received: u64,
    pub recorded: u64,
    /// Payloads kept raw because they were not a wakeline type storage converts.
    pub raw: u64,
    /// Payloads that claimed a wakeline type but did not decode: refused as data, kept raw on
    /// the key's rejected channel.
    pub malformed: u64,
    /// Payloads of another type than their key's (a key has one type): refused as data, kept raw
    /// on the key's rejected channel.
    pub wrong_type: u64,
    /// Payloads that decode but cannot be true (a NaN reading, an impossible configuration, a
    /// control character in an id): refused as data, kept raw on the rejected channel.
    pub implausible: u64,
    /// Samples put on a wildcard key expression: dropped.
    pub wildcard: u64,
    /// Payloads over the size limit: dropped by the service's subscribers before they are
    /// queued (so never copied), counted here for the status.
    pub oversize: u64,
    pub write_errors: u64,
    pub files_finished: u64,
    /// Trials interrupted by a restart of storage and continued in a second part (confirmed by
    /// an event of the trial).
    pub trials_resumed: u64,
    /// Continuation files a trial event of another trial refuted (kept, not as a trial).
    pub parts_unattributed: u64,
    /// Session files closed by `--split-size` / `--split-duration` (a new one follows).
    pub session_splits: u64,
    /// Snapshots written on request (snapshot mode).
    pub snapshots_written: u64,
    /// Snapshot queries refused for coming within a second of the last snapshot.
    pub snapshots_refused: u64,
    /// Messages recorded up to the last flush that wrote every open file: what a SIGKILL cannot
    /// lose (the restart recovers it).
    pub flushed: u64,
}

/// What storage makes of one payload.
enum Conversion {
    Json(convert::Converted),
    Raw,
    Refused(String),
}

/// The largest message storage records by default (the service's subscribers drop larger
/// ones): a sample or an event is a few hundred bytes, a status a few kilobytes.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 1 << 20;

#[derive(Debug, Default)]
struct RobotFiles {
    trial: Option<(String, TrialFile)>,
    session: Option<TrialFile>,
    /// The open trial file is a continuation no event of the trial has confirmed yet: the
    /// metadata to write once one does.
    unconfirmed: Option<Vec<(String, BTreeMap<String, String>)>>,
}

/// When a session file (what a robot sends outside any trial) is closed and a new one begun, as
/// rosbag2's `--max-bag-size` / `--max-bag-duration`. A trial is always one file: its index entry,
/// its recovery and the trainer read it whole.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SessionSplit {
    /// Bytes of messages (before compression).
    pub max_bytes: Option<u64>,
    /// From the file's first message to its last, ns.
    pub max_ns: Option<u64>,
}

impl SessionSplit {
    fn due(&self, tf: &TrialFile) -> bool {
        let long = tf.first_ns.is_some_and(|f| {
            self.max_ns
                .is_some_and(|m| tf.last_ns.saturating_sub(f) >= m)
        });
        long || self.max_bytes.is_some_and(|m| tf.bytes >= m)
    }
}

#[derive(Debug)]
pub struct Recorder {
    root: PathBuf,
    pub split: SessionSplit,
    robots: HashMap<String, RobotFiles>,
    pub counters: RecordCounters,
    /// Entries of files finished since the last call to `take_finished`.
    finished: Vec<TrialEntry>,
    /// Trials the previous run of storage left unfinished, by robot.
    resumable: HashMap<String, Interrupted>,
}

fn trial_metadata(robot: &str, e: &TrialEvent) -> Vec<(String, BTreeMap<String, String>)> {
    let mut m = BTreeMap::new();
    m.insert("robot".into(), robot.to_owned());
    m.insert("trial_id".into(), e.trial_id.clone());
    m.insert(
        "config".into(),
        serde_json::to_string(&e.config).unwrap_or_default(),
    );
    let (source, seed) = match &e.config.source {
        TrialSource::Testbed { seed } => ("testbed", seed.to_string()),
        TrialSource::Guide => ("guide", String::new()),
        TrialSource::Operator => ("operator", String::new()),
        TrialSource::Recording { file } => {
            m.insert("recording".into(), file.clone());
            ("recording", String::new())
        }
    };
    m.insert("source".into(), source.into());
    if !seed.is_empty() {
        m.insert("seed".into(), seed);
    }
    m.insert("y_mm".into(), e.config.y_mm.to_string());
    m.insert("speed_mm_min".into(), e.config.speed_mm_min.to_string());
    m.insert("repetitions".into(), e.config.repetitions.to_string());
    m.insert(
        "software".into(),
        concat!("wakeline-storage ", env!("CARGO_PKG_VERSION")).into(),
    );
    vec![(META_TRIAL.into(), m)]
}

impl Recorder {
    pub fn new(root: &Path) -> Self {
        Self {
            root: root.to_owned(),
            split: SessionSplit::default(),
            robots: HashMap::new(),
            counters: RecordCounters::default(),
            finished: Vec::new(),
            resumable: HashMap::new(),
        }
    }

    /// Trials the previous run left unfinished (from recovery): a robot that goes on within
    /// [`RESUME_WINDOW_NS`] continues its trial in a second file linked to the first.
    pub fn resume(&mut self, interrupted: Vec<Interrupted>) {
        for i in interrupted {
            self.resumable.insert(i.robot.clone(), i);
        }
    }

    /// The first message from a robot whose trial was interrupted: continue that trial unless
    /// this message is an event of another trial or comes too late. An event of the trial
    /// confirms the continuation at once; a data message opens it unconfirmed (see
    /// [`RESUME_WINDOW_NS`]).
    fn maybe_resume(&mut self, robot: &str, event: Option<&TrialEvent>, recv_ns: u64) {
        let Some(int) = self.resumable.remove(robot) else {
            return;
        };
        if event.is_some_and(|e| e.trial_id != int.trial_id)
            || recv_ns.saturating_sub(int.last_log_ns) > RESUME_WINDOW_NS
        {
            return;
        }
        let first = int
            .file
            .strip_prefix(&self.root)
            .unwrap_or(&int.file)
            .display()
            .to_string();
        let mut link = BTreeMap::new();
        link.insert("file".to_owned(), first.clone());
        link.insert(
            "gap_ns".to_owned(),
            recv_ns.saturating_sub(int.last_log_ns).to_string(),
        );
        let meta = vec![
            (META_TRIAL.to_owned(), int.metadata.clone()),
            (META_CONTINUES.to_owned(), link),
        ];
        let confirmed = event.is_some();
        let name = format!("{}-part2", sanitize(&int.trial_id));
        let at_start: &[(String, BTreeMap<String, String>)] = if confirmed { &meta } else { &[] };
        match TrialFile::create(&self.root.join(robot), &name, at_start) {
            Ok(tf) => {
                if confirmed {
                    self.counters.trials_resumed += 1;
                }
                tracing::warn!(robot, trial = %int.trial_id, continues = %first, confirmed, "resuming a trial interrupted by a restart of storage");
                let files = self.robots.entry(robot.to_owned()).or_default();
                files.trial = Some((int.trial_id.clone(), tf));
                files.unconfirmed = (!confirmed).then_some(meta);
            }
            Err(e) => self.fail(&e),
        }
    }

    /// A trial event for a robot whose open file is an unconfirmed continuation: an event of
    /// that trial confirms it, one of another trial closes it as unattributed.
    fn settle(&mut self, robot: &str, ev: &TrialEvent) {
        let Some(files) = self.robots.get_mut(robot) else {
            return;
        };
        let Some(meta) = files.unconfirmed.take() else {
            return;
        };
        let Some((id, mut tf)) = files.trial.take() else {
            return;
        };
        if id == ev.trial_id {
            let mut result = Ok(());
            for (name, m) in meta {
                result = result.and(tf.metadata(&name, m));
            }
            if let Some(files) = self.robots.get_mut(robot) {
                files.trial = Some((id, tf));
            }
            match result {
                Ok(()) => self.counters.trials_resumed += 1,
                Err(e) => self.fail(&e),
            }
            return;
        }
        let mut m = BTreeMap::new();
        m.insert(
            "reason".to_owned(),
            format!(
                "begun as {id}'s continuation, but the robot's next event was of trial {}: a \
                 trial that began while storage was down",
                ev.trial_id
            ),
        );
        tracing::warn!(robot, continued = %id, trial = %ev.trial_id, "a continuation refuted by another trial's event: kept as unattributed");
        self.counters.parts_unattributed += 1;
        if let Err(e) = tf.metadata(META_UNATTRIBUTED, m) {
            self.fail(&e);
        }
        self.finish_file(tf);
    }

    pub fn take_finished(&mut self) -> Vec<TrialEntry> {
        std::mem::take(&mut self.finished)
    }

    /// Entries of files still being written (for the index).
    pub fn open_entries(&self) -> Vec<TrialEntry> {
        let mut out = Vec::new();
        for (robot, f) in &self.robots {
            let mut push = |name: &str, tf: &TrialFile, is_trial: bool| {
                out.push(TrialEntry {
                    robot: robot.clone(),
                    name: name.to_owned(),
                    is_trial,
                    config: None,
                    start_ns: tf.first_ns.unwrap_or(0),
                    end_ns: tf.last_ns,
                    messages: tf.messages,
                    channels: vec![],
                    file: tf
                        .part_path()
                        .strip_prefix(&self.root)
                        .unwrap_or(tf.part_path())
                        .display()
                        .to_string(),
                    bytes: std::fs::metadata(tf.part_path())
                        .map(|m| m.len())
                        .unwrap_or(0),
                    status: index::FileStatus::Recording,
                    error: None,
                    metadata: BTreeMap::new(),
                    continues: None,
                });
            };
            if let Some((id, tf)) = &f.trial {
                push(id, tf, true);
            }
            if let Some(tf) = &f.session {
                let name = tf
                    .part_path()
                    .file_name()
                    .map(|n| {
                        n.to_string_lossy()
                            .trim_end_matches(crate::file::PART_SUFFIX)
                            .to_owned()
                    })
                    .unwrap_or_default();
                push(&name, tf, false);
            }
        }
        out
    }

    fn finish_file(&mut self, tf: TrialFile) {
        match tf.finish() {
            Ok(path) => {
                self.counters.files_finished += 1;
                tracing::info!(file = %path.display(), "file finished");
                let e = index::read_entry(&self.root, &path);
                self.finished.push(e);
            }
            Err(e) => {
                self.counters.write_errors += 1;
                tracing::error!(error = %e, "could not finish file");
            }
        }
    }

    fn fail(&mut self, e: &FileError) {
        self.counters.write_errors += 1;
        if self.counters.write_errors % 1000 == 1 {
            tracing::error!(error = %e, errors = self.counters.write_errors, "write failed; that file stops, the others go on");
        }
    }

    /// Converts a payload as its key says: the key's type only, decoded, plausible. A type
    /// storage does not convert (a model, a command, a key outside the keyspace) is kept raw.
    fn convert(&mut self, key: &str, encoding: &str, payload: &[u8]) -> Conversion {
        if let Some(want) = wakeline_schema::topology::type_of_key(key) {
            let got = wakeline_schema::codec::parse_encoding(encoding).map(|(n, _)| n);
            if got != Some(want) {
                self.counters.wrong_type += 1;
                return Conversion::Refused(format!(
                    "a {} on a {want} key",
                    got.unwrap_or("non-wakeline payload")
                ));
            }
        }
        match convert::to_json(encoding, payload) {
            Ok(c) => match c.implausible {
                Some(why) => {
                    self.counters.implausible += 1;
                    Conversion::Refused(why)
                }
                None => Conversion::Json(c),
            },
            Err(convert::ConvertError::Unknown(_)) => {
                self.counters.raw += 1;
                Conversion::Raw
            }
            Err(e) => {
                self.counters.malformed += 1;
                Conversion::Refused(e.to_string())
            }
        }
    }

    /// Records one sample received at `recv_ns`.
    pub fn record(&mut self, key: &str, encoding: &str, payload: &[u8], recv_ns: u64) {
        self.counters.received += 1;
        if !wakeline_schema::topology::is_concrete(key) {
            // A put on a wildcard reaches every subscriber it intersects: it is no key's sample.
            self.counters.wildcard += 1;
            if self.counters.wildcard % 1000 == 1 {
                tracing::warn!(
                    key,
                    wildcard = self.counters.wildcard,
                    "a sample on a wildcard key expression dropped"
                );
            }
            return;
        }
        let (robot, topic) = match parse_robot_key(key) {
            Ok((r, t)) => (r.to_string(), Some(t)),
            Err(_) => ("_other".to_owned(), None),
        };
        // Convert to JSON; keep other types raw so that nothing is lost. A payload that is not its
        // key's type, does not decode, or cannot be true is refused as data: counted, and kept
        // raw on the key's rejected channel, never in a data channel.
        let (ty, data, publish_ns, rejected): (Option<&'static str>, Vec<u8>, u64, bool) =
            match self.convert(key, encoding, payload) {
                Conversion::Json(c) => (Some(c.ty), c.json, c.host_time_ns, false),
                Conversion::Raw => (None, payload.to_vec(), recv_ns, false),
                Conversion::Refused(why) => {
                    let refused = self.counters.malformed
                        + self.counters.wrong_type
                        + self.counters.implausible;
                    if refused % 1000 == 1 {
                        tracing::warn!(
                            key,
                            why,
                            refused,
                            "payload refused (kept on the rejected channel)"
                        );
                    }
                    (None, payload.to_vec(), recv_ns, true)
                }
            };
        let event = if topic == Some(RobotTopic::Trial) && ty.is_some() {
            decode_with_encoding::<TrialEvent>(encoding, payload).ok()
        } else {
            None
        };

        if !self.resumable.is_empty() {
            self.maybe_resume(&robot, event.as_ref(), recv_ns);
        }
        if let Some(ev) = &event {
            self.settle(&robot, ev);
            self.trial_event(&robot, ev);
        }
        let root = self.root.join(&robot);
        let files = self.robots.entry(robot.clone()).or_default();
        let target = if let Some((_, tf)) = files.trial.as_mut() {
            tf
        } else {
            if files.session.is_none() {
                let name = format!("session-{}", recv_ns / 1_000_000);
                match TrialFile::create(&root, &name, &[]) {
                    Ok(tf) => files.session = Some(tf),
                    Err(e) => {
                        self.fail(&e);
                        return;
                    }
                }
            }
            match files.session.as_mut() {
                Some(tf) => tf,
                None => return,
            }
        };
        let written = if rejected {
            target.write_rejected(key, encoding, &data, recv_ns)
        } else {
            target.write(key, ty, encoding, &data, recv_ns, publish_ns)
        };
        let split = self.split;
        match written {
            Ok(()) => {
                if !rejected {
                    self.counters.recorded += 1;
                }
                let files = self.robots.entry(robot.clone()).or_default();
                if files.trial.is_none() && files.session.as_ref().is_some_and(|tf| split.due(tf)) {
                    if let Some(tf) = files.session.take() {
                        self.counters.session_splits += 1;
                        self.finish_file(tf);
                    }
                }
            }
            Err(e) => {
                // Drop the failing file (the disk may be full); the next message tries afresh.
                let files = self.robots.entry(robot.clone()).or_default();
                if files.trial.is_some() {
                    files.trial = None;
                    files.unconfirmed = None;
                } else {
                    files.session = None;
                }
                self.fail(&e);
            }
        }
        if let Some(ev) = &event {
            if matches!(ev.kind, TrialEventKind::Stop { .. }) {
                self.close_trial(&robot, ev, "stopped");
            }
        }
    }

    fn trial_event(&mut self, robot: &str, ev: &TrialEvent) {
        let open_id = self
            .robots
            .get(robot)
            .and_then(|f| f.trial.as_ref().map(|t| t.0.clone()));
        if open_id.as_deref() == Some(ev.trial_id.as_str()) {
            return;
        }
        // A new trial: close the session file and any trial left open (no stop seen).
        if open_id.is_some() {
            self.close_trial(robot, ev, "interrupted: a new trial started");
        }
        if let Some(s) = self.robots.get_mut(robot).and_then(|f| f.session.take()) {
            self.finish_file(s);
        }
        let dir = self.root.join(robot);
        match TrialFile::create(&dir, &sanitize(&ev.trial_id), &trial_metadata(robot, ev)) {
            Ok(tf) => {
                tracing::info!(robot, trial = %ev.trial_id, "recording trial");
                self.robots.entry(robot.to_owned()).or_default().trial =
                    Some((ev.trial_id.clone(), tf));
            }
            Err(e) => self.fail(&e),
        }
    }

    fn close_trial(&mut self, robot: &str, ev: &TrialEvent, how: &str) {
        if let Some((_, mut tf)) = self.robots.get_mut(robot).and_then(|f| f.trial.take()) {
            let mut m = BTreeMap::new();
            m.insert("end".into(), how.to_owned());
            if let TrialEventKind::Stop { completed, reason } = &ev.kind {
                m.insert("completed".into(), completed.to_string());
                m.insert("reason".into(), reason.clone());
            }
            if let Err(e) = tf.metadata(META_END, m) {
                self.fail(&e);
            }
            self.finish_file(tf);
        }
    }

    /// Flushes every open file (called at least once a second).
    pub fn flush(&mut self) {
        let mut errors = Vec::new();
        for f in self.robots.values_mut() {
            if let Some((_, tf)) = f.trial.as_mut() {
                if let Err(e) = tf.flush() {
                    errors.push(e);
                }
            }
            if let Some(tf) = f.session.as_mut() {
                if let Err(e) = tf.flush() {
                    errors.push(e);
                }
            }
        }
        if errors.is_empty() {
            self.counters.flushed = self.counters.recorded;
        }
        for e in errors {
            self.fail(&e);
        }
    }

    /// Finishes every open file (clean shutdown).
    pub fn finish_all(&mut self) {
        let robots: Vec<String> = self.robots.keys().cloned().collect();
        for r in robots {
            if let Some(f) = self.robots.remove(&r) {
                if let Some((_, mut tf)) = f.trial {
                    let mut m = BTreeMap::new();
                    m.insert("end".into(), "storage shut down during the trial".into());
                    let _ = tf.metadata(META_END, m);
                    if f.unconfirmed.is_some() {
                        let mut u = BTreeMap::new();
                        u.insert(
                            "reason".into(),
                            "a continuation no event of the trial confirmed".into(),
                        );
                        let _ = tf.metadata(META_UNATTRIBUTED, u);
                        self.counters.parts_unattributed += 1;
                    }
                    self.finish_file(tf);
                }
                if let Some(tf) = f.session {
                    self.finish_file(tf);
                }
            }
        }
    }
}

/// Trial ids come from the network: keep file names to a safe alphabet.
pub fn sanitize(id: &str) -> String {
    let s: String = id
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .take(128)
        .collect();
    if s.is_empty() {
        "trial".into()
    } else {
        s
    }
}
