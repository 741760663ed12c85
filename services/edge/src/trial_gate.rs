//! Trial control from the network: which remote trial events the edge obeys. A `Start` makes it
//! re-collect its still-water baseline, so a forged one stops estimation for the rest of a
//! trial. With a trust set, a remote event must carry (as its zenoh attachment) an ed25519
//! signature by a trusted controller key over its key expression and payload, must be recent
//! (within `max_skew` of this host's clock) and newer than the last one obeyed (a captured event
//! replayed later is refused). The edge's own board markers never pass through here.

use std::path::PathBuf;
use std::time::Duration;

use wakeline_schema::{decode_with_encoding, TrialEvent};
use wakeline_trust::{trial_message, TrustSet, TRIAL_DOMAIN};

/// Decides on remote trial events.
#[derive(Debug, Clone)]
pub struct TrialGate {
    trust: Option<TrustSet>,
    max_skew: Duration,
    last_signed_ns: u64,
    /// Where the newest obeyed event's time is kept across restarts (None: in memory only).
    state: Option<PathBuf>,
}

/// What the gate keeps across restarts.
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
struct GateState {
    last_signed_ns: u64,
}

impl TrialGate {
    /// Without a trust set every event that decodes is obeyed (a closed network, the demo).
    pub fn new(trust: Option<TrustSet>, max_skew: Duration) -> Self {
        Self {
            trust,
            max_skew,
            last_signed_ns: 0,
            state: None,
        }
    }

    /// Keeps the newest obeyed event's time in `path`, and starts from what it holds: a signed
    /// event captured and replayed after a restart is refused as it was before.
    pub fn with_state(mut self, path: PathBuf) -> Result<Self, String> {
        let st: Option<GateState> =
            wakeline_common::state::read(&path).map_err(|e| e.to_string())?;
        self.last_signed_ns = st.map_or(0, |s| s.last_signed_ns);
        self.state = Some(path);
        Ok(self)
    }

    /// The event, or why it is refused.
    pub fn admit(
        &mut self,
        key_expr: &str,
        encoding: &str,
        payload: &[u8],
        attachment: Option<&[u8]>,
        now_ns: u64,
    ) -> Result<TrialEvent, String> {
        let e = decode_with_encoding::<TrialEvent>(encoding, payload)
            .map_err(|e| format!("malformed: {e}"))?;
        let Some(trust) = &self.trust else {
            return Ok(e);
        };
        let signer = trust
            .verify_attachment(TRIAL_DOMAIN, &trial_message(key_expr, payload), attachment)
            .map_err(|r| r.to_string())?;
        let skew = now_ns.abs_diff(e.host_time_ns);
        if skew > self.max_skew.as_nanos() as u64 {
            return Err(format!(
                "signed by {signer} but {:.1} s from this host's clock (more than {} s): stale or replayed",
                skew as f64 / 1e9,
                self.max_skew.as_secs()
            ));
        }
        if e.host_time_ns <= self.last_signed_ns {
            return Err(format!(
                "signed by {signer} but not newer than the last event obeyed: replayed"
            ));
        }
        if let Some(p) = &self.state {
            // Kept before it is obeyed: an event whose guard cannot be kept is not obeyed.
            wakeline_common::state::write(
                p,
                &GateState {
                    last_signed_ns: e.host_time_ns,
                },
            )
            .map_err(|e| format!("signed by {signer} but the replay guard cannot be kept: {e}"))?;
        }
        self.last_signed_ns = e.host_time_ns;
        Ok(e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wakeline_schema::{encode, encoding_string, TrialConfig, TrialEventKind, TrialSource};
    use wakeline_trust::Signer;

    const KEY: &str = "wakeline/r1/trial";
    const NOW: u64 = 1_800_000_000_000_000_000;

    fn start(at_ns: u64) -> Vec<u8> {
        encode(&TrialEvent {
            trial_id: "t1".into(),
            kind: TrialEventKind::Start,
            device_time_us: 0,
            host_time_ns: at_ns,
            config: TrialConfig {
                y_mm: 250.0,
                speed_mm_min: 600.0,
                repetitions: 1,
                x_limit_mm: 175.0,
                source: TrialSource::Operator,
            },
        })
    }

    #[test]
    fn only_fresh_events_signed_by_a_trusted_key_for_this_key_pass() {
        let enc = encoding_string::<TrialEvent>();
        let controller = Signer::generate("controller").expect("key");
        let intruder = Signer::generate("intruder").expect("key");
        let mut gate = TrialGate::new(Some(TrustSet::of(&[&controller])), Duration::from_secs(30));
        let p = start(NOW);
        let sig = controller.attachment(TRIAL_DOMAIN, &trial_message(KEY, &p));
        let refuse = |g: &mut TrialGate, key: &str, p: &[u8], a: Option<&[u8]>, now| {
            g.admit(key, &enc, p, a, now).expect_err("refused")
        };
        assert_eq!(refuse(&mut gate, KEY, &p, None, NOW), "unsigned");
        let bad = intruder.attachment(TRIAL_DOMAIN, &trial_message(KEY, &p));
        assert!(refuse(&mut gate, KEY, &p, Some(&bad), NOW).contains("not trusted"));
        // The controller's signature on another robot's key, or over other bytes.
        assert!(
            refuse(&mut gate, "wakeline/r2/trial", &p, Some(&sig), NOW).contains("bad signature")
        );
        let later = start(NOW + 1);
        assert!(refuse(&mut gate, KEY, &later, Some(&sig), NOW).contains("bad signature"));
        // Stale: signed an hour ago.
        let old = start(NOW - 3_600_000_000_000);
        let old_sig = controller.attachment(TRIAL_DOMAIN, &trial_message(KEY, &old));
        assert!(refuse(&mut gate, KEY, &old, Some(&old_sig), NOW).contains("stale"));
        assert!(gate.admit(KEY, &enc, &p, Some(&sig), NOW).is_ok());
        // The same signed event again: replayed.
        assert!(refuse(&mut gate, KEY, &p, Some(&sig), NOW + 5).contains("replayed"));
        assert!(refuse(&mut gate, KEY, b"junk", None, NOW).starts_with("malformed"));
        // Without a trust set, what decodes passes.
        let mut open = TrialGate::new(None, Duration::from_secs(30));
        let dir = std::env::temp_dir().join(format!("wakeline-gate-{}", std::process::id()));
        let path = dir.join("trial-gate.json");
        let _ = std::fs::remove_dir_all(&dir);
        let trust = TrustSet::of(&[&controller]);
        let mut a = TrialGate::new(Some(trust.clone()), Duration::from_secs(30))
            .with_state(path.clone())
            .expect("state");
        assert!(a.admit(KEY, &enc, &p, Some(&sig), NOW).is_ok());
        // A restart reads the guard back.
        let mut b = TrialGate::new(Some(trust), Duration::from_secs(30))
            .with_state(path)
            .expect("state");
        assert!(refuse(&mut b, KEY, &p, Some(&sig), NOW + 5).contains("replayed"));
        let _ = std::fs::remove_dir_all(&dir);
        assert!(open.admit(KEY, &enc, &p, None, NOW).is_ok());
    }
}
