//! The mean propeller jet: width, centreline velocity, lateral profile and transport delay.
//!
//! Width b½(y) = D0/2 + S·y. The centreline velocity follows from conservation of axial momentum
//! for a Gaussian profile U = U_c·exp(−ln2·η²), η = r/b½: U_c·b½ = √(ln2/2)·u_w·D0, which is the
//! far-field law U_c = B·u_w·D0/(y − y_v) with B = √(ln2/2)/S and virtual origin y_v = −D0/(2S),
//! capped at the efflux velocity u_w close to the propeller.

use crate::params::{JetParams, PropellerParams};

const LN2: f64 = std::f64::consts::LN_2;

#[derive(Debug, Clone)]
pub struct Jet {
    /// Efflux velocity u_w, m/s.
    pub u_w: f64,
    /// Efflux diameter D0, m.
    pub d0: f64,
    /// Spreading rate S.
    pub s: f64,
    /// Momentum constant √(ln2/2)·u_w·D0, m²/s.
    c_mom: f64,
    /// Distance beyond which the momentum law applies (U_c < u_w), m.
    y_cap: f64,
}

impl Jet {
    pub fn new(prop: &PropellerParams, jet: &JetParams) -> Self {
        let u_w = prop.efflux_velocity();
        let d0 = prop.efflux_diameter();
        let s = jet.spread_rate;
        let c_mom = (LN2 / 2.0).sqrt() * u_w * d0;
        let y_cap = ((c_mom / u_w - d0 / 2.0) / s).max(0.0);
        Self {
            u_w,
            d0,
            s,
            c_mom,
            y_cap,
        }
    }

    /// Half-velocity radius at distance y (m).
    pub fn half_width(&self, y: f64) -> f64 {
        self.d0 / 2.0 + self.s * y.max(0.0)
    }

    /// Centreline velocity at distance y (m), full propeller speed.
    pub fn centreline(&self, y: f64) -> f64 {
        (self.c_mom / self.half_width(y)).min(self.u_w)
    }

    /// Mean axial velocity at distance y and lateral offset r from the jet axis.
    pub fn velocity(&self, y: f64, r: f64) -> f64 {
        let eta = r / self.half_width(y);
        self.centreline(y) * (-LN2 * eta * eta).exp()
    }

    /// τ = ∫₀^y dy'/U_c(y'): the time a fluid parcel takes from the propeller to distance y.
    pub fn transport_delay(&self, y: f64) -> f64 {
        let y = y.max(0.0);
        if y <= self.y_cap {
            return y / self.u_w;
        }
        let near = self.y_cap / self.u_w;
        let far = (self.d0 / 2.0 * (y - self.y_cap)
            + self.s / 2.0 * (y * y - self.y_cap * self.y_cap))
            / self.c_mom;
        near + far
    }
}

/// Subcritical mean pressure coefficient on a circular cylinder, θ from the front stagnation
/// point. A smooth fit to subcritical measurements (Re 10⁴–10⁵; Achenbach 1968, Zdravkovich 1997,
/// ch. 6), not potential flow: Cp(0) = 1, zero near 33°, minimum −1.2 at 70°, separation near 80°
/// and a flat base pressure of −1.1 behind it.
pub fn cp_subcritical(theta_rad: f64) -> f64 {
    let deg = theta_rad.to_degrees().abs();
    if deg <= 70.0 {
        let s = (deg / 70.0 * std::f64::consts::FRAC_PI_2).sin();
        1.0 - 2.2 * s * s
    } else if deg <= 80.0 {
        -1.2 + 0.1 * (deg - 70.0) / 10.0
    } else {
        -1.1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jet() -> Jet {
        Jet::new(&PropellerParams::default(), &JetParams::default())
    }

    #[test]
    fn efflux_and_width_match_design() {
        let j = jet();
        assert!((j.u_w - 1.3237).abs() < 1e-3, "u_w {}", j.u_w);
        assert!((j.half_width(0.25) - (0.076 / 2f64.sqrt() / 2.0 + 0.0375)).abs() < 1e-12);
    }

    #[test]
    fn momentum_flux_is_conserved_downstream() {
        // ∫ U² 2πr dr = π·U_c²·b½²/ln2 is constant beyond the cap.
        let j = jet();
        let m = |y: f64| j.centreline(y).powi(2) * j.half_width(y).powi(2);
        let m0 = m(0.1);
        for y in [0.15, 0.25, 0.3, 0.6] {
            assert!((m(y) / m0 - 1.0).abs() < 1e-12);
        }
        // and equals the efflux momentum π·u_w²·D0²/4 (times ln2 normalisation).
        let efflux = j.u_w.powi(2) * j.d0.powi(2) / 4.0;
        assert!((m0 / (2.0 * LN2) - efflux).abs() / efflux < 1e-12);
    }

    #[test]
    fn transport_delay_is_about_a_third_of_a_second() {
        let j = jet();
        let t = j.transport_delay(0.25);
        assert!((0.2..0.4).contains(&t), "τ(250 mm) = {t}");
        // Numerical check of the closed form.
        let n = 100_000;
        let dy = 0.25 / n as f64;
        let num: f64 = (0..n)
            .map(|i| dy / j.centreline((i as f64 + 0.5) * dy))
            .sum();
        assert!((num - t).abs() < 1e-6, "{num} vs {t}");
    }

    #[test]
    fn cp_fit_shape() {
        assert_eq!(cp_subcritical(0.0), 1.0);
        let zero = (1.0f64 / 2.2).sqrt().asin() / std::f64::consts::FRAC_PI_2 * 70.0;
        assert!((30.0..36.0).contains(&zero));
        assert!((cp_subcritical(70f64.to_radians()) + 1.2).abs() < 1e-12);
        assert!(cp_subcritical(45f64.to_radians()) < 0.0);
        assert_eq!(cp_subcritical(120f64.to_radians()), -1.1);
    }
}
