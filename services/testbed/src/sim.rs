//! The simulated tank, one acquisition cycle at a time.
//!
//! Each sensor sees the jet velocity at its own place on the cylinder, emitted where the propeller
//! was one transport delay earlier, with turbulence, meandering, blade-passing pulsation
//! integrated over the MS5837 conversion time, the cylinder's own vortex shedding, tank sloshing
//! and drift; the chip model turns the resulting absolute pressure into raw D1/D2 words.

use wakeline_schema::serial::RawSample;
use wakeline_schema::Direction;
use wakeline_sensors::{laser, ms5837};

use crate::column::ColumnView;
use crate::guide::{Marker, Phase, Timeline};
use crate::jet::{cp_subcritical, Jet};
use crate::params::{ParamError, TestbedParams};
use crate::rng::{Ou, Rng};

/// Turbulence sub-samples per conversion window (the chip integrates over the window).
const SUBSAMPLES: usize = 4;

/// What the simulator knows that the sensors do not: the truth behind one frame.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Truth {
    /// Trial time of the frame (start of the acquisition cycle), s.
    pub t_s: f64,
    /// Carriage (propeller) lateral position, mm.
    pub x_mm: f64,
    pub v_mm_s: f64,
    pub phase: Phase,
    pub pass: Option<u32>,
    pub direction: Option<Direction>,
    /// Absolute pressure each sensor converted (noise included, before quantisation), Pa.
    pub pressure_pa: Vec<f64>,
    /// Mean dynamic pressure of the jet at each sensor (no turbulence, no noise), Pa.
    pub mean_dynamic_pa: Vec<f64>,
    /// Temperature the sensors saw, °C.
    pub temp_c: f64,
    /// Laser range before the ADC (noise included), mm.
    pub range_mm: f64,
}

/// One acquisition cycle: what the firmware reads, and the truth behind it.
#[derive(Debug, Clone)]
pub struct Cycle {
    /// Device-side readings (counter and micros are filled in by the firmware).
    pub d: Vec<(u32, u32)>,
    pub laser_adc: u16,
    pub truth: Truth,
}

struct SensorGeom {
    x: f64,
    y: f64,
    cp: f64,
    delay: f64,
    side: f64,
}

/// The simulated tank for one trial.
pub struct Simulator {
    p: TestbedParams,
    seed: u64,
    jet: Jet,
    timeline: Timeline,
    geom: Vec<SensorGeom>,
    proms: Vec<ms5837::Prom>,
    offsets: Vec<f64>,
    temp_offsets: Vec<f64>,
    bp_phase: Vec<f64>,
    conv_s: f64,
    // Processes.
    rng: Rng,
    own: Vec<Ou>,
    common: Ou,
    meander: Ou,
    drift: Vec<Ou>,
    temp: Ou,
    shed_phase: f64,
    slosh_phase0: f64,
    // Time.
    frame: u64,
    t_last: f64,
    /// In a formation: where the leader and this robot are (the guide's carriage otherwise).
    column: Option<ColumnView>,
}

impl std::fmt::Debug for Simulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Simulator")
            .field("seed", &self.seed)
            .field("frame", &self.frame)
            .finish_non_exhaustive()
    }
}

impl Simulator {
    pub fn new(p: TestbedParams, seed: u64) -> Result<Self, ParamError> {
        p.validate()?;
        let jet = Jet::new(&p.propeller, &p.jet);
        let timeline = Timeline::new(&p);
        let r = p.cylinder.radius_m;
        let y = p.trial.y_mm * 1e-3;
        let geom: Vec<SensorGeom> = p
            .cylinder
            .sensor_angles_deg
            .iter()
            .map(|deg| {
                let th = deg.to_radians();
                let ys = y - r * th.cos();
                SensorGeom {
                    x: r * th.sin(),
                    y: ys,
                    cp: cp_subcritical(th),
                    delay: jet.transport_delay(ys),
                    side: deg.signum(),
                }
            })
            .collect();
        let n = geom.len();
        let mut setup = Rng::fork(seed, 1);
        let proms = (0..n)
            .map(|_| {
                // Coefficients scattered around the datasheet's example, as real parts are.
                let base = [46372.0, 43981.0, 29059.0, 27842.0, 31553.0, 28165.0];
                let mut c = [0u16; 6];
                for (ci, b) in c.iter_mut().zip(base) {
                    *ci = (b * (1.0 + 0.02 * setup.normal()))
                        .round()
                        .clamp(1.0, 65535.0) as u16;
                }
                ms5837::Prom::with_crc(c, (setup.next_u64() & 0x0FFF) as u16)
            })
            .collect();
        let offsets = (0..n)
            .map(|_| p.sensors.offset_rms_pa * setup.normal())
            .collect();
        let temp_offsets = (0..n).map(|_| 0.1 * setup.normal()).collect();
        let bp_phase = (0..n)
            .map(|_| std::f64::consts::TAU * setup.uniform())
            .collect();
        let slosh_phase0 = std::f64::consts::TAU * setup.uniform();
        let conv_s = ms5837::conversion_time_s(p.sensors.osr).unwrap_or(0.00861);
        let mut rng = Rng::fork(seed, 2);
        let y_cyl = y;
        let t_l = p.jet.integral_scale_frac * jet.half_width(y_cyl) / jet.centreline(y_cyl);
        let own = (0..n).map(|_| Ou::new(&mut rng, t_l)).collect();
        let common = Ou::new(&mut rng, t_l);
        let meander = Ou::new(&mut rng, p.jet.meander_tau_s);
        let drift = (0..n)
            .map(|_| Ou::new(&mut rng, p.tank.drift_tau_s))
            .collect();
        let temp = Ou::new(&mut rng, 300.0);
        Ok(Self {
            p,
            seed,
            jet,
            timeline,
            geom,
            proms,
            offsets,
            temp_offsets,
            bp_phase,
            conv_s,
            rng,
            own,
            common,
            meander,
            drift,
            temp,
            shed_phase: 0.0,
            slosh_phase0,
            frame: 0,
            t_last: 0.0,
            column: None,
        })
    }

    /// The ALL of one follower in a column: the wake is its leader's, emitted where the leader
    /// was one transport delay earlier and seen from where this robot is now; the laser reads
    /// the true relative offset (for scoring only). The timeline gives still water and the
    /// propeller's spin-up; the run lasts until `view.end_s`, and no pass markers are sent.
    pub fn in_column(p: TestbedParams, seed: u64, view: ColumnView) -> Result<Self, ParamError> {
        let mut s = Self::new(p, seed)?;
        s.column = Some(view);
        Ok(s)
    }

    /// The wake's axis relative to the cylinder, mm: the wake emitted at `t_emit`, seen at `t_now`.
    fn axis_mm(&self, t_emit: f64, t_now: f64) -> f64 {
        match &self.column {
            None => self.timeline.carriage(t_emit).x_mm,
            Some(c) => c.offset_mm(t_emit, t_now),
        }
    }

    /// End of the run, s.
    fn end_s(&self) -> f64 {
        self.column
            .as_ref()
            .map_or(self.timeline.end_s, |c| c.end_s)
    }

    pub fn params(&self) -> &TestbedParams {
        &self.p
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    pub fn timeline(&self) -> &Timeline {
        &self.timeline
    }
    pub fn jet(&self) -> &Jet {
        &self.jet
    }
    /// The PROM words each emulated chip holds.
    pub fn proms(&self) -> &[ms5837::Prom] {
        &self.proms
    }
    /// Trial markers in time order.
    pub fn markers(&self) -> Vec<(f64, Marker)> {
        match &self.column {
            None => self.timeline.markers(),
            Some(c) => vec![
                (0.0, Marker::Start),
                (self.timeline.propeller_on_s, Marker::PropellerOn),
                (c.end_s, Marker::Stop),
            ],
        }
    }
    /// Number of frames in the whole trial.
    pub fn frame_count(&self) -> u64 {
        (self.end_s() / self.p.sensors.frame_period_s).floor() as u64 + 1
    }
    /// Trial time of the next frame.
    pub fn next_time(&self) -> f64 {
        self.frame as f64 * self.p.sensors.frame_period_s
    }
    pub fn finished(&self) -> bool {
        self.frame >= self.frame_count()
    }

    /// Propeller rate relative to nominal at time t (first-order spin-up).
    fn rate(&self, t: f64) -> f64 {
        let on = self.timeline.propeller_on_s;
        if t <= on {
            0.0
        } else {
            1.0 - (-(t - on) / self.p.propeller.spinup_tau_s).exp()
        }
    }

    /// Mean jet velocity at sensor geometry (x, y) at time t, given the meander offset (m).
    fn mean_velocity(&self, x: f64, y: f64, delay: f64, t: f64, meander_m: f64) -> f64 {
        let te = t - delay;
        let rate = self.rate(te);
        if rate <= 0.0 {
            return 0.0;
        }
        let axis = self.axis_mm(te, t) * 1e-3 + meander_m;
        rate * self.jet.velocity(y, x - axis)
    }

    /// Simulates the next acquisition cycle, or `None` after the trial's end.
    pub fn step(&mut self) -> Option<Cycle> {
        if self.finished() {
            return None;
        }
        let period = self.p.sensors.frame_period_s;
        let t = self.frame as f64 * period;
        let dt = t - self.t_last;
        self.t_last = t;
        let rho = self.p.tank.rho;
        let jp = &self.p.jet;

        // Slow processes, advanced once per frame.
        let y_cyl = self.p.trial.y_mm * 1e-3;
        let b_cyl = self.jet.half_width(y_cyl);
        let meander_m = jp.meander_frac * b_cyl * self.meander.step(&mut self.rng, dt);
        let temp_c = self.p.tank.water_temp_c
            + self.p.tank.temp_wander_c * self.temp.step(&mut self.rng, dt);
        let slosh = self.p.tank.slosh_amp_pa
            * (std::f64::consts::TAU * self.p.tank.slosh_hz * t + self.slosh_phase0).sin();

        // Vortex shedding of the cylinder, driven by the approach velocity on its axis.
        let y_front = y_cyl - self.p.cylinder.radius_m;
        let u_cyl = self.mean_velocity(
            0.0,
            y_front,
            self.jet.transport_delay(y_front),
            t,
            meander_m,
        );
        let f_shed = self.p.cylinder.strouhal * u_cyl / (2.0 * self.p.cylinder.radius_m);
        let diffusion = std::f64::consts::TAU * self.p.cylinder.shedding_bandwidth * f_shed;
        self.shed_phase +=
            std::f64::consts::TAU * f_shed * dt + (2.0 * diffusion * dt).sqrt() * self.rng.normal();
        let q_cyl = 0.5 * rho * u_cyl * u_cyl;
        let shed_amp = std::f64::consts::SQRT_2 * self.p.cylinder.shedding_cp_rms * q_cyl;

        // Blade-passing pulsation, averaged over the conversion window (a sinc attenuation).
        let omega_bp = std::f64::consts::TAU
            * f64::from(self.p.propeller.blades)
            * self.p.propeller.rev_per_s
            * self.rate(t);
        let half = 0.5 * omega_bp * self.conv_s;
        let sinc = if half > 1e-9 { half.sin() / half } else { 1.0 };

        // Turbulence time scale follows the local jet (stationary at full speed).
        let t_l = jp.integral_scale_frac * b_cyl / self.jet.centreline(y_cyl);
        for o in self.own.iter_mut() {
            o.set_tau(t_l);
        }
        self.common.set_tau(t_l);
        let sub_dt = self.conv_s / SUBSAMPLES as f64;
        let gap = period - self.conv_s + sub_dt;
        let mut common = [0.0; SUBSAMPLES];
        for (s, c) in common.iter_mut().enumerate() {
            *c = self
                .common
                .step(&mut self.rng, if s == 0 { gap } else { sub_dt });
        }
        let (wc, wo) = (
            jp.sensor_correlation.sqrt(),
            (1.0 - jp.sensor_correlation).sqrt(),
        );

        let n = self.geom.len();
        let mut pressure = Vec::with_capacity(n);
        let mut mean_dyn = Vec::with_capacity(n);
        let mut d = Vec::with_capacity(n);
        let static_pa = self.p.tank.atmosphere_pa + rho * self.p.tank.gravity * self.p.tank.depth_m;
        for i in 0..n {
            let g = &self.geom[i];
            let t0 = t + i as f64 * self.p.sensors.stagger_s;
            let t_mid = t0 + 0.5 * self.conv_s;
            let b = self.jet.half_width(g.y);
            let bp = jp.blade_pulsation_frac * sinc * (omega_bp * t_mid + self.bp_phase[i]).cos();
            let mut q_sum = 0.0;
            for (s, c) in common.iter().enumerate() {
                let ts = t0 + (s as f64 + 0.5) * sub_dt;
                let u = self.mean_velocity(g.x, g.y, g.delay, ts, meander_m);
                let axis_r = (g.x - (self.axis_mm(ts - g.delay, ts) * 1e-3 + meander_m)) / b;
                let ti = jp.ti_core + (jp.ti_shear - jp.ti_core) * (1.0 - (-axis_r * axis_r).exp());
                let own = self.own[i].step(&mut self.rng, if s == 0 { gap } else { sub_dt });
                let turb = ti * (wc * c + wo * own);
                let total = (u * (1.0 + turb + bp)).max(0.0);
                q_sum += 0.5 * rho * total * total;
            }
            let u_mid = self.mean_velocity(g.x, g.y, g.delay, t_mid, meander_m);
            let q_mean = 0.5 * rho * u_mid * u_mid * g.cp;
            let dynamic = g.cp * q_sum / SUBSAMPLES as f64;
            let shed = if g.side != 0.0 {
                g.side * shed_amp * self.shed_phase.sin()
            } else {
                0.3 * shed_amp * (2.0 * self.shed_phase).cos()
            };
            let drift = self.p.tank.drift_rms_pa * self.drift[i].step(&mut self.rng, dt);
            let noise = self.p.sensors.noise_pa * self.rng.normal();
            let p_abs = static_pa + self.offsets[i] + drift + slosh + dynamic + shed + noise;
            d.push(self.proms[i].raw_for(temp_c + self.temp_offsets[i], p_abs));
            pressure.push(p_abs);
            mean_dyn.push(q_mean);
        }

        // Laser, read at the end of the cycle.
        let t_laser = t + 2.0 * self.conv_s;
        let range_mm = self.p.laser.centre_mm
            + self.axis_mm(t_laser, t_laser)
            + self.p.laser.noise_mm * self.rng.normal();
        let laser_adc = laser::mm_to_adc(range_mm);

        let mut now = self.timeline.carriage(t);
        if let Some(c) = &self.column {
            // Relative motion has no passes: labels come from the guide's protocol only.
            now.x_mm = c.offset_mm(t, t);
            now.v_mm_s = c.relative_velocity_mm_s(t);
            now.pass = None;
            now.direction = None;
            if t >= self.timeline.propeller_on_s {
                now.phase = Phase::Cruising;
            }
        }
        self.frame += 1;
        Some(Cycle {
            d,
            laser_adc,
            truth: Truth {
                t_s: t,
                x_mm: now.x_mm,
                v_mm_s: now.v_mm_s,
                phase: now.phase,
                pass: now.pass,
                direction: now.direction,
                pressure_pa: pressure,
                mean_dynamic_pa: mean_dyn,
                temp_c,
                range_mm,
            },
        })
    }

    /// A raw sample frame from a cycle, with the firmware's counter and clock.
    pub fn raw_sample(cycle: &Cycle, counter: u16, micros: u32) -> RawSample {
        RawSample {
            counter,
            micros,
            d: cycle.d.clone(),
            laser_adc: cycle.laser_adc,
            flags: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn short() -> TestbedParams {
        let mut p = TestbedParams::default();
        p.trial.repetitions = 1;
        p.trial.still_water_s = 2.0;
        p.trial.spinup_s = 2.0;
        p
    }

    #[test]
    fn same_seed_same_output() {
        let run = |seed| {
            let mut s = Simulator::new(short(), seed).expect("valid");
            (0..2000)
                .filter_map(|_| s.step())
                .map(|c| c.d)
                .collect::<Vec<_>>()
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }

    #[test]
    fn compensated_pressure_is_the_simulated_pressure() {
        let mut s = Simulator::new(short(), 1).expect("valid");
        let proms = s.proms().to_vec();
        for _ in 0..3000 {
            let Some(c) = s.step() else { break };
            for (i, &(d1, d2)) in c.d.iter().enumerate() {
                let (_, p) = proms[i].compensate(d1, d2);
                assert!(
                    (f64::from(p) - c.truth.pressure_pa[i]).abs() <= 1.0,
                    "sensor {i}"
                );
            }
        }
    }

    #[test]
    fn wake_is_strongest_with_the_propeller_on_axis() {
        let mut s = Simulator::new(short(), 2).expect("valid");
        let mut on_axis = Vec::new();
        let mut far = Vec::new();
        let mut still = Vec::new();
        while let Some(c) = s.step() {
            let q = c.truth.mean_dynamic_pa[1];
            match c.truth.phase {
                Phase::Parked if c.truth.t_s < 2.0 => still.push(q),
                Phase::Cruising if c.truth.x_mm.abs() < 10.0 => on_axis.push(q),
                Phase::Cruising if c.truth.x_mm.abs() > 150.0 => far.push(q),
                _ => {}
            }
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        assert!(still.iter().all(|&q| q == 0.0));
        assert!(
            mean(&on_axis) > 150.0,
            "stagnation q on axis {}",
            mean(&on_axis)
        );
        assert!(mean(&far) < 0.05 * mean(&on_axis));
    }
}
