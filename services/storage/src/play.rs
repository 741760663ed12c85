//! The player behind `wakeline-storage replay`: which stored messages go out, when, and under
//! which key, with rosbag2's controls (`--loop`, `--start`/`--end`, key filters, start paused,
//! pause and step). The schedule and the controls are plain data here; the binary does the I/O.
//!
//! Times are the messages' log times, counted from the first message of the file. A loop replays
//! the window again and again; each repeat after the first is published as a new sensor epoch
//! (`epoch` + the repeat's index), because it is one: the consumers' sequence guards take it as a
//! restart instead of refusing the repeated sequence numbers as duplicates.

use std::time::Duration;

use crate::read::StoredMessage;

/// What to play.
#[derive(Debug, Clone)]
pub struct PlayOptions {
    /// Simulated seconds per wall second; 0 publishes as fast as it can.
    pub rate: f64,
    /// Start of the window, s from the file's first message.
    pub start_s: f64,
    /// End of the window (inclusive), s from the file's first message.
    pub end_s: Option<f64>,
    /// Key expressions to play (none: every key).
    pub keys: Vec<String>,
    /// Publish under this robot id instead of the recorded one.
    pub robot: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum PlayError {
    #[error("--rate {0}: must be a non-negative number")]
    Rate(f64),
    #[error("--start {0}: must be a non-negative number of seconds")]
    Start(f64),
    #[error("--end {end} must be a number after --start {start}")]
    End { start: f64, end: f64 },
    #[error("--keys {0:?}: not a key expression ({1})")]
    Key(String, String),
    #[error("nothing to play: no message of the file is in the window and on the keys")]
    Empty,
}

/// One message of the schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Slot {
    /// Index into the file's messages.
    pub index: usize,
    /// When it is due, from the start of the window (before `rate`).
    pub at: Duration,
}

/// The messages of a file to play, in order, with their times in the window.
pub fn schedule(msgs: &[StoredMessage], o: &PlayOptions) -> Result<Vec<Slot>, PlayError> {
    if !(o.rate.is_finite() && o.rate >= 0.0) {
        return Err(PlayError::Rate(o.rate));
    }
    if !(o.start_s.is_finite() && o.start_s >= 0.0) {
        return Err(PlayError::Start(o.start_s));
    }
    if let Some(end) = o.end_s {
        if !(end.is_finite() && end > o.start_s) {
            return Err(PlayError::End {
                start: o.start_s,
                end,
            });
        }
    }
    let filters = o
        .keys
        .iter()
        .map(|k| {
            zenoh::key_expr::OwnedKeyExpr::try_from(k.clone())
                .map_err(|e| PlayError::Key(k.clone(), e.to_string()))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let Some(t0) = msgs.first().map(|m| m.log_time) else {
        return Err(PlayError::Empty);
    };
    let from = (o.start_s * 1e9) as u64;
    let to = o.end_s.map(|e| (e * 1e9) as u64);
    let mut out = Vec::new();
    let mut first = None;
    for (index, m) in msgs.iter().enumerate() {
        if m.is_rejected() {
            continue;
        }
        let t = m.log_time.saturating_sub(t0);
        if t < from || to.is_some_and(|to| t > to) {
            continue;
        }
        if !filters.is_empty() {
            let Ok(k) = zenoh::key_expr::OwnedKeyExpr::try_from(m.topic.clone()) else {
                continue;
            };
            if !filters.iter().any(|f| f.intersects(&k)) {
                continue;
            }
        }
        let start = *first.get_or_insert(t);
        out.push(Slot {
            index,
            at: Duration::from_nanos(t - start),
        });
    }
    if out.is_empty() {
        return Err(PlayError::Empty);
    }
    Ok(out)
}

/// The key a stored message goes out on (the robot segment replaced when asked).
pub fn key_for(topic: &str, robot: Option<&str>) -> String {
    match robot {
        Some(r) => {
            let mut parts: Vec<&str> = topic.split('/').collect();
            if parts.len() > 2 {
                parts[1] = r;
            }
            parts.join("/")
        }
        None => topic.to_owned(),
    }
}

/// The JSON of a message in repeat `repeat` of a loop: its `epoch` advanced by `repeat`.
pub fn in_repeat(json: &[u8], repeat: u32) -> Option<Vec<u8>> {
    if repeat == 0 {
        return None;
    }
    let mut v: serde_json::Value = serde_json::from_slice(json).ok()?;
    let e = v.get("epoch")?.as_u64()?;
    v["epoch"] = serde_json::Value::from((e as u32).wrapping_add(repeat));
    serde_json::to_vec(&v).ok()
}

/// A key from the terminal (or stdin) while playing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Control {
    /// Space: pause, or resume.
    Toggle,
    /// Right arrow (or `n`): while paused, publish the next message.
    Step,
    /// `q`: stop.
    Quit,
}

/// Turns terminal bytes into controls: space, `n` or the right arrow (ESC [ C), `q`.
#[derive(Debug, Default)]
pub struct KeyReader {
    esc: u8,
}

impl KeyReader {
    pub fn feed(&mut self, b: u8) -> Option<Control> {
        match (self.esc, b) {
            (0, 0x1b) => {
                self.esc = 1;
                None
            }
            (1, b'[') => {
                self.esc = 2;
                None
            }
            (2, b'C') => {
                self.esc = 0;
                Some(Control::Step)
            }
            (1 | 2, _) => {
                self.esc = 0;
                None
            }
            (_, b' ') => Some(Control::Toggle),
            (_, b'n') => Some(Control::Step),
            (_, b'q') => Some(Control::Quit),
            _ => None,
        }
    }
}

/// Where the player is: the next slot, paused or not, and the wall-clock offset that keeps the
/// schedule's times after a pause.
#[derive(Debug, Clone)]
pub struct Player {
    pub next: usize,
    pub repeat: u32,
    pub paused: bool,
    /// Steps granted while paused and not used yet.
    pub steps: u32,
    pub quit: bool,
}

impl Player {
    pub fn new(start_paused: bool) -> Self {
        Self {
            next: 0,
            repeat: 0,
            paused: start_paused,
            steps: 0,
            quit: false,
        }
    }

    pub fn control(&mut self, c: Control) {
        match c {
            Control::Toggle => {
                self.paused = !self.paused;
                self.steps = 0;
            }
            Control::Step if self.paused => self.steps += 1,
            Control::Step => {}
            Control::Quit => self.quit = true,
        }
    }

    /// Whether the next slot may go now (ignoring its time): playing, or a step granted.
    pub fn may_send(&self) -> bool {
        !self.quit && (!self.paused || self.steps > 0)
    }

    /// The slot went out; `len` slots in the schedule. Returns false when the play is over.
    pub fn sent(&mut self, len: usize, looping: bool) -> bool {
        if self.paused {
            self.steps = self.steps.saturating_sub(1);
        }
        self.next += 1;
        if self.next == len {
            if !looping {
                return false;
            }
            self.next = 0;
            self.repeat += 1;
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(topic: &str, t_ms: u64) -> StoredMessage {
        StoredMessage {
            topic: topic.into(),
            message_encoding: "json".into(),
            ty: Some("RangeSample".into()),
            zenoh_encoding: String::new(),
            log_time: 1_000_000_000 + t_ms * 1_000_000,
            publish_time: 0,
            data: br#"{"epoch":3,"seq":1}"#.to_vec(),
        }
    }

    fn opts() -> PlayOptions {
        PlayOptions {
            rate: 1.0,
            start_s: 0.0,
            end_s: None,
            keys: vec![],
            robot: None,
        }
    }

    #[test]
    fn the_window_and_the_keys_choose_the_messages() {
        let msgs: Vec<_> = (0..100)
            .map(|i| {
                let k = if i % 2 == 0 {
                    "wakeline/r1/all/range"
                } else {
                    "wakeline/r1/trial"
                };
                msg(k, i * 200)
            })
            .collect();
        // 10 s to 12 s: messages at 10.0, 10.2, …, 12.0 (inclusive), times from 10 s.
        let s = schedule(
            &msgs,
            &PlayOptions {
                start_s: 10.0,
                end_s: Some(12.0),
                ..opts()
            },
        )
        .expect("in the test");
        assert_eq!(s.len(), 11);
        assert_eq!(
            s[0],
            Slot {
                index: 50,
                at: Duration::ZERO
            }
        );
        assert_eq!(s[10].at, Duration::from_secs(2));
        let only = PlayOptions {
            keys: vec!["wakeline/*/all/**".into()],
            ..opts()
        };
        let s = schedule(&msgs, &only).expect("in the test");
        assert_eq!(s.len(), 50);
        assert!(s.iter().all(|x| msgs[x.index].topic.ends_with("range")));
        // Bad windows and keys are refused, and an empty result is an error, not a silent 0.
        assert!(schedule(
            &msgs,
            &PlayOptions {
                start_s: 5.0,
                end_s: Some(5.0),
                ..opts()
            }
        )
        .is_err());
        assert!(schedule(
            &msgs,
            &PlayOptions {
                start_s: f64::NAN,
                ..opts()
            }
        )
        .is_err());
        assert!(schedule(
            &msgs,
            &PlayOptions {
                rate: -1.0,
                ..opts()
            }
        )
        .is_err());
        assert!(schedule(
            &msgs,
            &PlayOptions {
                keys: vec!["a//b".into()],
                ..opts()
            }
        )
        .is_err());
        assert!(matches!(
            schedule(
                &msgs,
                &PlayOptions {
                    start_s: 100.0,
                    ..opts()
                }
            ),
            Err(PlayError::Empty)
        ));
    }

    #[test]
    fn pause_step_and_loop() {
        let mut keys = KeyReader::default();
        let got: Vec<_> = b" n\x1b[Cxq".iter().filter_map(|b| keys.feed(*b)).collect();
        assert_eq!(
            got,
            [Control::Toggle, Control::Step, Control::Step, Control::Quit]
        );
        let mut p = Player::new(true);
        assert!(!p.may_send());
        p.control(Control::Step);
        assert!(p.may_send());
        assert!(p.sent(3, true));
        assert!(!p.may_send(), "one step, one message");
        p.control(Control::Toggle);
        assert!(p.may_send());
        assert!(p.sent(3, true) && p.sent(3, true));
        assert_eq!((p.next, p.repeat), (0, 1), "the loop starts again");
        let mut once = Player::new(false);
        assert!(once.sent(2, false));
        assert!(!once.sent(2, false), "without --loop the play ends");
        p.control(Control::Quit);
        assert!(!p.may_send());
    }

    #[test]
    fn a_repeat_is_a_new_epoch() {
        assert_eq!(in_repeat(br#"{"epoch":3,"seq":1}"#, 0), None);
        let v: serde_json::Value =
            serde_json::from_slice(&in_repeat(br#"{"epoch":3,"seq":1}"#, 2).expect("in the test"))
                .expect("in the test");
        assert_eq!((v["epoch"].as_u64(), v["seq"].as_u64()), (Some(5), Some(1)));
        assert_eq!(
            in_repeat(br#"{"kind":"start"}"#, 1),
            None,
            "no epoch: unchanged"
        );
        assert_eq!(
            key_for("wakeline/r1/all/range", Some("f2")),
            "wakeline/f2/all/range"
        );
    }
}
