//! Every physical constant of the simulated tank, with its source. All are overridable: the
//! testbed reads a JSON file of the same shape (`wakeline-testbed params` prints the defaults).
//!
//! Defaults reproduce the paper's tank (seed paper, §III) with numbers from the literature and
//! from real MS5837 data of the same lab (`shared/data/leg-kick/`).

use serde::{Deserialize, Serialize};

/// The leader's propeller.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PropellerParams {
    /// Diameter, m. A small ROV thruster (76 mm class, e.g. the common T200 size).
    pub diameter_m: f64,
    /// Blade count (3: small thrusters).
    pub blades: u32,
    /// Rotation rate, rev/s.
    pub rev_per_s: f64,
    /// Thrust coefficient K_T at bollard pull (≈ 0.3 for small thrusters).
    pub thrust_coeff: f64,
    /// First-order spin-up time constant of the motor, s.
    pub spinup_tau_s: f64,
}

impl Default for PropellerParams {
    fn default() -> Self {
        Self {
            diameter_m: 0.076,
            blades: 3,
            rev_per_s: 20.0,
            thrust_coeff: 0.3,
            spinup_tau_s: 0.4,
        }
    }
}

impl PropellerParams {
    /// Efflux velocity, actuator-disk theory (Hamill 1987; Lam et al. 2011): u_w = 1.59·n·D·√K_T.
    pub fn efflux_velocity(&self) -> f64 {
        1.59 * self.rev_per_s * self.diameter_m * self.thrust_coeff.sqrt()
    }
    /// Slipstream (efflux) diameter after contraction, D0 = D/√2 (Berger et al. 1981).
    pub fn efflux_diameter(&self) -> f64 {
        self.diameter_m / std::f64::consts::SQRT_2
    }
}

/// The propeller jet and its unsteadiness.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JetParams {
    /// Spreading rate S of the half-velocity radius, b½ = D0/2 + S·y (0.08–0.15 for swirling
    /// propeller jets in the zone of flow establishment; Lam et al. 2011, Hamill 1987).
    pub spread_rate: f64,
    /// Turbulence intensity u'/U in the jet core (≈ 0.1; Lam et al. 2012).
    pub ti_core: f64,
    /// Turbulence intensity in the shear layers (≈ 0.25).
    pub ti_shear: f64,
    /// Integral length scale as a fraction of b½ (0.3–0.5). It sets the time scale of the AR(1)
    /// turbulence, T = L/U_c, and so the task's difficulty.
    pub integral_scale_frac: f64,
    /// Fraction of the turbulent variance shared by neighbouring sensors (they sit ≈ L apart).
    pub sensor_correlation: f64,
    /// RMS of the slow meandering of the jet axis, fraction of b½.
    pub meander_frac: f64,
    /// Time scale of the meandering, s.
    pub meander_tau_s: f64,
    /// Blade-passing velocity pulsation amplitude at 3–4 D, fraction of the local mean velocity
    /// (tip-vortex periodicity has largely decayed there; Felli et al. 2011).
    pub blade_pulsation_frac: f64,
}

impl Default for JetParams {
    fn default() -> Self {
        Self {
            spread_rate: 0.15,
            ti_core: 0.10,
            ti_shear: 0.25,
            integral_scale_frac: 0.4,
            sensor_correlation: 0.5,
            meander_frac: 0.08,
            meander_tau_s: 3.0,
            blade_pulsation_frac: 0.05,
        }
    }
}

/// The ALL cylinder.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CylinderParams {
    /// Radius, m (seed paper Fig. 2: 40 mm).
    pub radius_m: f64,
    /// Sensor angles from the front (facing the propeller), degrees, in ALL order.
    pub sensor_angles_deg: Vec<f64>,
    /// Strouhal number of the cylinder's vortex shedding (≈ 0.2, subcritical).
    pub strouhal: f64,
    /// RMS fluctuating pressure coefficient of the shedding on the side sensors (0.1–0.3 in the
    /// subcritical regime at ±45°; Norberg 2003).
    pub shedding_cp_rms: f64,
    /// Relative bandwidth of the shedding (phase diffusion), 1/s per Hz of shedding frequency.
    pub shedding_bandwidth: f64,
}

impl Default for CylinderParams {
    fn default() -> Self {
        Self {
            radius_m: 0.040,
            sensor_angles_deg: vec![-45.0, 0.0, 45.0],
            strouhal: 0.2,
            shedding_cp_rms: 0.15,
            shedding_bandwidth: 0.1,
        }
    }
}

/// The tank's still water.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TankParams {
    /// Water density, kg/m³ (fresh water, 18 °C).
    pub rho: f64,
    pub gravity: f64,
    /// Atmospheric pressure, Pa.
    pub atmosphere_pa: f64,
    /// Depth of the sensors, m (the real recordings sit near 1050 mbar: ≈ 0.35 m).
    pub depth_m: f64,
    /// Water temperature, °C (below 20 °C the MS5837 second-order terms engage).
    pub water_temp_c: f64,
    /// Slow temperature wander RMS, °C.
    pub temp_wander_c: f64,
    /// Tank sloshing (seiche) frequency, Hz (≈ 0.5 Hz for a 3 m × 2 m × 1.5 m tank).
    pub slosh_hz: f64,
    /// Sloshing pressure amplitude, Pa (ρ·g·η with η ≈ 0.1–0.3 mm of surface motion).
    pub slosh_amp_pa: f64,
    /// Per-sensor slow drift RMS, Pa (real still-water data: 5–40 Pa over a recording).
    pub drift_rms_pa: f64,
    /// Drift time scale, s.
    pub drift_tau_s: f64,
}

impl Default for TankParams {
    fn default() -> Self {
        Self {
            rho: 998.6,
            gravity: 9.81,
            atmosphere_pa: 101_325.0,
            depth_m: 0.35,
            water_temp_c: 18.0,
            temp_wander_c: 0.05,
            slosh_hz: 0.5,
            slosh_amp_pa: 1.5,
            drift_rms_pa: 10.0,
            drift_tau_s: 120.0,
        }
    }
}

/// The MS5837-02BA sensors and their acquisition.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorParams {
    /// White noise per conversion, Pa RMS. The real recordings show ≈ 3–4 Pa from first
    /// differences (the datasheet gives 2.1 Pa at OSR 4096 for the bare chip).
    pub noise_pa: f64,
    /// RMS of the per-sensor absolute offset, Pa (datasheet accuracy is ±4 mbar over range).
    pub offset_rms_pa: f64,
    /// Oversampling ratio; sets the conversion (integration) time.
    pub osr: u16,
    /// Frame period, s (50 Hz; three sensors pipelined reach ≈ 53 Hz at OSR 4096).
    pub frame_period_s: f64,
    /// Delay between the conversions of consecutive sensors (one I²C command via the mux), s.
    pub stagger_s: f64,
    /// Arduino clock error, ppm (ceramic resonator: up to ±0.5 %; crystal: ±50 ppm).
    pub clock_ppm: f64,
    /// `micros()` value at boot (non-zero to exercise wrap-around).
    pub micros_at_boot: u32,
    /// Frame counter at boot.
    pub counter_at_boot: u16,
}

impl Default for SensorParams {
    fn default() -> Self {
        Self {
            noise_pa: 3.0,
            offset_rms_pa: 150.0,
            osr: 4096,
            frame_period_s: 0.020,
            stagger_s: 0.000_25,
            clock_ppm: 120.0,
            micros_at_boot: 0,
            counter_at_boot: 0,
        }
    }
}

/// The HG-C1400 laser that measures the carriage.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LaserParams {
    /// Noise, mm RMS (repeatability 0.3/0.8 mm; real data ≈ 0.76 mm).
    pub noise_mm: f64,
    /// Range reading when the propeller is on the ALL axis (x = 0), mm.
    pub centre_mm: f64,
}

impl Default for LaserParams {
    fn default() -> Self {
        Self {
            noise_mm: 0.75,
            centre_mm: 400.0,
        }
    }
}

/// The sliding guide.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GuideParams {
    /// Travel limit, mm: passes run from −x_limit to +x_limit and back (seed paper: 175 mm).
    pub x_limit_mm: f64,
    /// Acceleration of the carriage, mm/s² (stepper guide with ramp; finite, so the ends of a pass
    /// are not constant-velocity).
    pub accel_mm_s2: f64,
    /// Dwell at each end, s.
    pub dwell_s: f64,
}

impl Default for GuideParams {
    fn default() -> Self {
        Self {
            x_limit_mm: 175.0,
            accel_mm_s2: 20.0,
            dwell_s: 2.0,
        }
    }
}

/// The trial protocol.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrialParams {
    /// Distance from the propeller disk to the cylinder axis, mm (paper: 250 or 300).
    pub y_mm: f64,
    /// Carriage speed, mm/min (paper: 400–800, see errata).
    pub speed_mm_min: f64,
    /// Round trips (paper: 10).
    pub repetitions: u32,
    /// Still water before the propeller starts (the debiasing period), s.
    pub still_water_s: f64,
    /// From propeller on to the first pass (spin-up and jet establishment), s.
    pub spinup_s: f64,
    /// After the last pass, before the stop, s.
    pub tail_s: f64,
}

impl Default for TrialParams {
    fn default() -> Self {
        Self {
            y_mm: 250.0,
            speed_mm_min: 600.0,
            repetitions: 10,
            still_water_s: 10.0,
            spinup_s: 5.0,
            tail_s: 1.0,
        }
    }
}

/// The emulated Arduino firmware.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FirmwareParams {
    /// Relay the trial controller's markers in the serial stream (the simulated testbed's own
    /// trial controller). The real firmware in `deploy/firmware/` relays none: turn this off to
    /// emulate it, and publish trial events with `wakeline trial` instead.
    pub relay_trial_markers: bool,
}

impl Default for FirmwareParams {
    fn default() -> Self {
        Self {
            relay_trial_markers: true,
        }
    }
}

/// All parameters of one simulated trial.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TestbedParams {
    pub propeller: PropellerParams,
    pub jet: JetParams,
    pub cylinder: CylinderParams,
    pub tank: TankParams,
    pub sensors: SensorParams,
    pub laser: LaserParams,
    pub guide: GuideParams,
    pub trial: TrialParams,
    pub firmware: FirmwareParams,
}

/// A parameter set that cannot be simulated.
#[derive(Debug, thiserror::Error)]
#[error("invalid testbed parameter {name}: {why}")]
pub struct ParamError {
    pub name: &'static str,
    pub why: String,
}

impl TestbedParams {
    /// Checks ranges so that the simulation never divides by zero or runs forever.
    pub fn validate(&self) -> Result<(), ParamError> {
        let err = |name, why: &str| {
            Err(ParamError {
                name,
                why: why.to_owned(),
            })
        };
        let positive: [(&'static str, f64); 12] = [
            ("propeller.diameter_m", self.propeller.diameter_m),
            ("propeller.rev_per_s", self.propeller.rev_per_s),
            ("propeller.thrust_coeff", self.propeller.thrust_coeff),
            ("jet.spread_rate", self.jet.spread_rate),
            ("jet.integral_scale_frac", self.jet.integral_scale_frac),
            ("jet.meander_tau_s", self.jet.meander_tau_s),
            ("cylinder.radius_m", self.cylinder.radius_m),
            ("tank.rho", self.tank.rho),
            ("tank.drift_tau_s", self.tank.drift_tau_s),
            ("sensors.frame_period_s", self.sensors.frame_period_s),
            ("guide.accel_mm_s2", self.guide.accel_mm_s2),
            ("trial.speed_mm_min", self.trial.speed_mm_min),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return err(name, &format!("must be a positive number, got {v}"));
            }
        }
        let nonneg: [(&'static str, f64); 10] = [
            ("jet.ti_core", self.jet.ti_core),
            ("jet.ti_shear", self.jet.ti_shear),
            ("jet.meander_frac", self.jet.meander_frac),
            ("jet.blade_pulsation_frac", self.jet.blade_pulsation_frac),
            ("sensors.noise_pa", self.sensors.noise_pa),
            ("laser.noise_mm", self.laser.noise_mm),
            ("guide.dwell_s", self.guide.dwell_s),
            ("trial.still_water_s", self.trial.still_water_s),
            ("trial.spinup_s", self.trial.spinup_s),
            ("tank.drift_rms_pa", self.tank.drift_rms_pa),
        ];
        for (name, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return err(name, &format!("must be a non-negative number, got {v}"));
            }
        }
        if !(0.0..=1.0).contains(&self.jet.sensor_correlation) {
            return err("jet.sensor_correlation", "must lie in [0, 1]");
        }
        let n = self.cylinder.sensor_angles_deg.len();
        if n == 0 || n > wakeline_schema::serial::MAX_SENSORS {
            return err("cylinder.sensor_angles_deg", "needs 1 to 8 sensors");
        }
        if self
            .cylinder
            .sensor_angles_deg
            .iter()
            .any(|a| !a.is_finite() || a.abs() >= 90.0)
        {
            return err(
                "cylinder.sensor_angles_deg",
                "sensors must face the propeller (|angle| < 90°)",
            );
        }
        let Some(tc) = wakeline_sensors::ms5837::conversion_time_s(self.sensors.osr) else {
            return err(
                "sensors.osr",
                "must be one of 256, 512, 1024, 2048, 4096, 8192",
            );
        };
        let cycle = 2.0 * tc + n as f64 * self.sensors.stagger_s;
        if self.sensors.frame_period_s < cycle {
            return err(
                "sensors.frame_period_s",
                &format!(
                    "is shorter than one D1+D2 conversion cycle at this OSR ({:.2} ms)",
                    cycle * 1e3
                ),
            );
        }
        if self.trial.y_mm <= self.cylinder.radius_m * 1e3 + 10.0 || self.trial.y_mm > 2000.0 {
            return err(
                "trial.y_mm",
                "must place the cylinder 10 mm to 2 m downstream",
            );
        }
        if !(self.guide.x_limit_mm > 0.0 && self.guide.x_limit_mm <= 200.0) {
            return err(
                "guide.x_limit_mm",
                "must lie in (0, 200] (the laser spans ±200 mm)",
            );
        }
        if self.trial.repetitions == 0 || self.trial.repetitions > 1000 {
            return err("trial.repetitions", "must lie in 1..=1000");
        }
        Ok(())
    }
}
