//! The house's random generator: a small, fully specified PRNG (xoshiro256++ seeded by SplitMix64)
//! and normal deviates, so that the same seed gives the same stream on every platform and every
//! dependency version. The simulator, the trainer and the tests draw from it; nothing else does.

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Rng {
    s: [u64; 4],
    spare: Option<f64>,
}

fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        let mut st = seed;
        let s = [
            splitmix64(&mut st),
            splitmix64(&mut st),
            splitmix64(&mut st),
            splitmix64(&mut st),
        ];
        Self { s, spare: None }
    }

    /// An independent stream derived from this seed and a label (one per physical process).
    pub fn fork(seed: u64, stream: u64) -> Self {
        Self::new(seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03))
    }

    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal (Marsaglia polar method).
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        loop {
            let u = 2.0 * self.uniform() - 1.0;
            let v = 2.0 * self.uniform() - 1.0;
            let s = u * u + v * v;
            if s > 0.0 && s < 1.0 {
                let m = (-2.0 * s.ln() / s).sqrt();
                self.spare = Some(v * m);
                return u * m;
            }
        }
    }
}

/// A stationary Ornstein–Uhlenbeck (continuous AR(1)) process of unit variance, advanced exactly.
#[derive(Debug, Clone)]
pub struct Ou {
    pub value: f64,
    tau: f64,
}

impl Ou {
    pub fn new(rng: &mut Rng, tau: f64) -> Self {
        Self {
            value: rng.normal(),
            tau,
        }
    }

    pub fn set_tau(&mut self, tau: f64) {
        self.tau = tau.max(1e-6);
    }

    /// Advances by `dt` seconds.
    pub fn step(&mut self, rng: &mut Rng, dt: f64) -> f64 {
        let a = (-dt / self.tau).exp();
        self.value = a * self.value + (1.0 - a * a).sqrt() * rng.normal();
        self.value
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream() {
        let (mut a, mut b) = (Rng::new(7), Rng::new(7));
        for _ in 0..100 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
        assert_ne!(Rng::new(7).next_u64(), Rng::new(8).next_u64());
    }

    #[test]
    fn normal_has_unit_moments() {
        let mut r = Rng::new(1);
        let n = 200_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let z = r.normal();
            s += z;
            s2 += z * z;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
    }

    #[test]
    fn ou_autocorrelation_matches_tau() {
        let mut r = Rng::new(3);
        let mut p = Ou::new(&mut r, 0.5);
        let dt = 0.1;
        let mut prev = p.value;
        let (mut sxy, mut sxx) = (0.0, 0.0);
        for _ in 0..200_000 {
            let x = p.step(&mut r, dt);
            sxy += x * prev;
            sxx += prev * prev;
            prev = x;
        }
        let rho = sxy / sxx;
        let want = (-dt / 0.5f64).exp();
        assert!(
            (rho - want).abs() < 0.01,
            "lag-1 autocorrelation {rho} vs {want}"
        );
    }
}
