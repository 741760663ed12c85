//! What the network says of one window, decoded: the input of the chain after it.

/// One window's decoded prediction.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    pub x_norm: f32,
    pub speed_probs: Vec<f32>,
    pub direction_probs: Vec<f32>,
    /// The probability that the leader is inside the effective range, from a model with the
    /// in-range head (`ModelConfig::in_range_head`); `None` from a model without one.
    pub in_range: Option<f32>,
}

impl Prediction {
    /// Whether every output is a finite number (and the in-range probability one).
    pub fn is_finite(&self) -> bool {
        self.x_norm.is_finite()
            && self.speed_probs.iter().all(|p| p.is_finite())
            && self.direction_probs.iter().all(|p| p.is_finite())
            && self.in_range.is_none_or(|p| (0.0..=1.0).contains(&p))
    }
}
