//! What a message that decodes must also be before any consumer keeps it: finite, within what the
//! hardware can produce, and with identifiers of bounded length and no control characters. The
//! codec checks the layout; this checks the values. Storage refuses an implausible message as data
//! (it goes to the key's rejected channel), and the trainer's reader skips one.

use crate::messages::{
    Estimate, PressureSample, RangeSample, ServiceStatus, StateEstimate, TrialConfig, TrialEvent,
    TrialEventKind, TrialSource,
};

/// Most sensors one sample may carry (the ALL has three; a bench rig a few more).
pub const MAX_SENSORS: usize = 64;
/// Longest trial id, name or state word a message may carry.
pub const MAX_TEXT: usize = 128;
/// Largest lateral offset any instrument here can report, mm (the guide's travel is ±150 mm; the
/// laser's span is 200–600 mm).
pub const MAX_X_MM: f32 = 1_000.0;

/// A message's values checked beyond its layout.
pub trait Plausible {
    /// Why the message cannot be true, or `None` when it can.
    fn implausible(&self) -> Option<String>;
}

/// A short text a person or a file name may be made from: bounded, no control characters (no
/// terminal escape sequences).
pub fn plain_text(what: &str, s: &str) -> Option<String> {
    if s.chars().count() > MAX_TEXT {
        return Some(format!("{what} is {} characters long", s.chars().count()));
    }
    if s.chars().any(char::is_control) {
        return Some(format!("{what} holds a control character"));
    }
    None
}

fn finite(what: &str, v: f32) -> Option<String> {
    (!v.is_finite()).then(|| format!("{what} is {v}"))
}

impl Plausible for PressureSample {
    fn implausible(&self) -> Option<String> {
        if self.sensors.is_empty() || self.sensors.len() > MAX_SENSORS {
            return Some(format!("{} sensors", self.sensors.len()));
        }
        // A flagged reading is data (the edge says why it is bad); an unflagged one must be a
        // pressure a sensor can measure.
        self.sensors.iter().enumerate().find_map(|(i, r)| {
            (r.fault == 0 && !r.is_good())
                .then(|| format!("sensor {i}: unflagged debiased pressure {}", r.debiased_pa))
        })
    }
}

impl Plausible for RangeSample {
    fn implausible(&self) -> Option<String> {
        finite("range", self.range_mm)
            .or_else(|| finite("x", self.x_mm))
            .or_else(|| (self.x_mm.abs() > MAX_X_MM).then(|| format!("x {} mm", self.x_mm)))
    }
}

impl Plausible for TrialConfig {
    fn implausible(&self) -> Option<String> {
        if let TrialSource::Recording { file } = &self.source {
            if let Some(why) = plain_text("the recording's file name", file) {
                return Some(why);
            }
        }
        // A leader that holds still is a trial too: speed and travel may be 0.
        let within = |what: &str, v: f32, min_exclusive: bool, max: f32| {
            let low = if min_exclusive { v > 0.0 } else { v >= 0.0 };
            (!(v.is_finite() && low && v <= max)).then(|| format!("{what} {v}"))
        };
        within("y mm", self.y_mm, true, 10_000.0)
            .or_else(|| within("speed mm/min", self.speed_mm_min, false, 100_000.0))
            .or_else(|| within("x limit mm", self.x_limit_mm, false, MAX_X_MM))
    }
}

impl Plausible for TrialEvent {
    fn implausible(&self) -> Option<String> {
        if self.trial_id.is_empty() {
            return Some("an empty trial id".into());
        }
        if let TrialEventKind::Stop { reason, .. } = &self.kind {
            if let Some(why) = plain_text("the stop reason", reason) {
                return Some(why);
            }
        }
        plain_text("the trial id", &self.trial_id).or_else(|| self.config.implausible())
    }
}

fn state(what: &str, s: &StateEstimate) -> Option<String> {
    let all_finite = s.x_norm.is_finite()
        && s.x_mm.is_finite()
        && s.speed_probs
            .iter()
            .chain(&s.direction_probs)
            .all(|p| p.is_finite());
    (!all_finite).then(|| format!("the {what} estimate is not finite"))
}

impl Plausible for Estimate {
    fn implausible(&self) -> Option<String> {
        let p = &self.pass;
        let pass_finite = [p.since_start_s, p.span_s, p.speed_mm_min, p.x_mm]
            .iter()
            .chain(&p.speed_probs)
            .chain(&p.direction_probs)
            .all(|v| v.is_finite());
        plain_text("the robot", &self.robot)
            .or_else(|| plain_text("the model id", &self.model_id))
            .or_else(|| state("fused", &self.fused))
            .or_else(|| state("single", &self.single))
            .or_else(|| (!pass_finite).then(|| "the per-pass estimate is not finite".into()))
    }
}

impl Plausible for ServiceStatus {
    fn implausible(&self) -> Option<String> {
        plain_text("the service", &self.service)
            .or_else(|| plain_text("the node", &self.node))
            .or_else(|| plain_text("the state", &self.state))
            .or_else(|| {
                self.counters
                    .iter()
                    .find_map(|c| plain_text("a counter's name", &c.name))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::SensorReading;

    fn reading(debiased_pa: f32, fault: u8) -> SensorReading {
        SensorReading {
            d1: 1,
            d2: 1,
            temp_centi_c: 2000,
            pressure_pa: 101_000,
            debiased_pa,
            fault,
        }
    }

    #[test]
    fn an_unflagged_nan_is_impossible_and_a_flagged_one_is_data() {
        let mut p = PressureSample {
            seq: 1,
            epoch: 0,
            device_time_us: 0,
            host_time_ns: 0,
            sensors: vec![reading(1.0, 0), reading(f32::NAN, 0)],
            baseline_ready: true,
        };
        assert!(p.implausible().is_some_and(|w| w.contains("sensor 1")));
        p.sensors[1].fault = crate::fault::NO_ANSWER;
        assert_eq!(p.implausible(), None);
        p.sensors.clear();
        assert!(p.implausible().is_some());
    }

    #[test]
    fn trial_events_need_a_plain_id_and_a_possible_config() {
        let mut e = TrialEvent {
            trial_id: "t1".into(),
            kind: TrialEventKind::Start,
            device_time_us: 0,
            host_time_ns: 0,
            config: TrialConfig {
                y_mm: 250.0,
                speed_mm_min: 600.0,
                repetitions: 1,
                x_limit_mm: 150.0,
                source: TrialSource::Guide,
            },
        };
        assert_eq!(e.implausible(), None);
        e.trial_id = "t\u{1b}[2J".into();
        assert!(e.implausible().is_some());
        e.trial_id = "t1".into();
        e.config.speed_mm_min = f32::INFINITY;
        assert!(e.implausible().is_some());
    }
}
