//! The sliding guide and the trial protocol: still water, propeller spin-up, then round trips
//! from −x_limit to +x_limit and back at constant speed with finite acceleration and a dwell at
//! each end.

use wakeline_schema::Direction;

use crate::params::TestbedParams;

/// What the carriage is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Phase {
    /// Before the first pass (still water, then spin-up).
    Parked,
    Accelerating,
    /// Constant velocity: the only phase whose samples carry speed and direction labels.
    Cruising,
    Decelerating,
    Dwell,
    Finished,
}

/// Scheduled trial markers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Marker {
    Start,
    PropellerOn,
    PassStart { index: u32, direction: Direction },
    PassEnd { index: u32 },
    Stop,
}

/// The carriage's state at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Carriage {
    pub x_mm: f64,
    pub v_mm_s: f64,
    pub phase: Phase,
    /// Index of the current pass (also during the dwell after it).
    pub pass: Option<u32>,
    pub direction: Option<Direction>,
}

#[derive(Debug, Clone)]
pub struct Timeline {
    l: f64,
    v: f64,
    a: f64,
    t_acc: f64,
    d_acc: f64,
    t_pass: f64,
    dwell: f64,
    t_first: f64,
    passes: u32,
    pub propeller_on_s: f64,
    pub end_s: f64,
}

impl Timeline {
    pub fn new(p: &TestbedParams) -> Self {
        let l = p.guide.x_limit_mm;
        let v = p.trial.speed_mm_min / 60.0;
        let a = p.guide.accel_mm_s2;
        // Trapezoid; if the pass is too short to reach v, the triangular profile's peak is lower.
        let v = v.min((a * 2.0 * l).sqrt());
        let t_acc = v / a;
        let d_acc = v * v / (2.0 * a);
        let t_pass = 2.0 * t_acc + (2.0 * l - 2.0 * d_acc) / v;
        let propeller_on_s = p.trial.still_water_s;
        let t_first = propeller_on_s + p.trial.spinup_s;
        let passes = 2 * p.trial.repetitions;
        let end_s = t_first + f64::from(passes) * (t_pass + p.guide.dwell_s) + p.trial.tail_s;
        Self {
            l,
            v,
            a,
            t_acc,
            d_acc,
            t_pass,
            dwell: p.guide.dwell_s,
            t_first,
            passes,
            propeller_on_s,
            end_s,
        }
    }

    /// Duration of one pass, s.
    pub fn pass_duration(&self) -> f64 {
        self.t_pass
    }

    pub fn pass_count(&self) -> u32 {
        self.passes
    }

    /// All markers in time order.
    pub fn markers(&self) -> Vec<(f64, Marker)> {
        let mut m = vec![
            (0.0, Marker::Start),
            (self.propeller_on_s, Marker::PropellerOn),
        ];
        for k in 0..self.passes {
            let t0 = self.t_first + f64::from(k) * (self.t_pass + self.dwell);
            m.push((
                t0,
                Marker::PassStart {
                    index: k,
                    direction: direction_of(k),
                },
            ));
            m.push((t0 + self.t_pass, Marker::PassEnd { index: k }));
        }
        m.push((self.end_s, Marker::Stop));
        m
    }

    /// Carriage state at trial time t (s).
    pub fn carriage(&self, t: f64) -> Carriage {
        let parked = |phase| Carriage {
            x_mm: -self.l,
            v_mm_s: 0.0,
            phase,
            pass: None,
            direction: None,
        };
        if t < self.t_first {
            return parked(Phase::Parked);
        }
        let cycle = self.t_pass + self.dwell;
        let k = ((t - self.t_first) / cycle).floor();
        if k >= f64::from(self.passes) {
            let end = if self.passes % 2 == 0 {
                -self.l
            } else {
                self.l
            };
            return Carriage {
                x_mm: end,
                v_mm_s: 0.0,
                phase: Phase::Finished,
                pass: None,
                direction: None,
            };
        }
        let k = k as u32;
        let tau = t - self.t_first - f64::from(k) * cycle;
        let dir = direction_of(k);
        let sign = if dir == Direction::P { 1.0 } else { -1.0 };
        let start = -sign * self.l;
        let (s, v, phase) = if tau >= self.t_pass {
            (2.0 * self.l, 0.0, Phase::Dwell)
        } else if tau < self.t_acc {
            (0.5 * self.a * tau * tau, self.a * tau, Phase::Accelerating)
        } else if tau <= self.t_pass - self.t_acc {
            (
                self.d_acc + self.v * (tau - self.t_acc),
                self.v,
                Phase::Cruising,
            )
        } else {
            let r = self.t_pass - tau;
            (
                2.0 * self.l - 0.5 * self.a * r * r,
                self.a * r,
                Phase::Decelerating,
            )
        };
        Carriage {
            x_mm: start + sign * s,
            v_mm_s: sign * v,
            phase,
            pass: Some(k),
            direction: Some(dir),
        }
    }
}

/// Even passes run towards +x (P), odd ones back (N).
pub fn direction_of(pass: u32) -> Direction {
    if pass % 2 == 0 {
        Direction::P
    } else {
        Direction::N
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pass_covers_the_travel_continuously() {
        let p = TestbedParams::default();
        let tl = Timeline::new(&p);
        let mut prev = tl.carriage(0.0);
        assert_eq!(prev.x_mm, -175.0);
        let dt = 0.01;
        let mut t = 0.0;
        let mut max_step: f64 = 0.0;
        while t < tl.end_s {
            let c = tl.carriage(t);
            max_step = max_step.max((c.x_mm - prev.x_mm).abs());
            assert!(c.x_mm.abs() <= 175.0 + 1e-9);
            if c.phase == Phase::Cruising {
                assert!((c.v_mm_s.abs() - 10.0).abs() < 1e-9, "600 mm/min = 10 mm/s");
            }
            prev = c;
            t += dt;
        }
        // No jumps: 10 mm/s over 10 ms is 0.1 mm.
        assert!(max_step < 0.11, "max step {max_step}");
        let m = tl.markers();
        assert_eq!(m.len(), 2 + 2 * 20 + 1);
        assert!(m.windows(2).all(|w| w[0].0 <= w[1].0));
    }

    #[test]
    fn directions_alternate() {
        let tl = Timeline::new(&TestbedParams::default());
        let mid = |k: u32| {
            tl.markers().iter().find_map(|(t, m)| match m {
                Marker::PassStart { index, .. } if *index == k => {
                    Some(*t + tl.pass_duration() / 2.0)
                }
                _ => None,
            })
        };
        let c0 = tl.carriage(mid(0).expect("pass 0"));
        let c1 = tl.carriage(mid(1).expect("pass 1"));
        assert_eq!(
            (c0.direction, c1.direction),
            (Some(Direction::P), Some(Direction::N))
        );
        assert!(c0.v_mm_s > 0.0 && c1.v_mm_s < 0.0);
        assert!(
            c0.x_mm.abs() < 1.0 && c1.x_mm.abs() < 1.0,
            "mid-pass is near the axis"
        );
    }
}
