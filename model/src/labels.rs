//! Labels: what the network is trained to output for one window, and the paper's label
//! specification.

pub use wakeline_estimate::paper_labels;

/// Labels of one sample (the last of a window).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Label {
    pub x_norm: f32,
    pub speed: u8,
    pub dir: u8,
    pub pass: u32,
    /// The leader is inside the effective range. A window beyond it (false) trains only the
    /// in-range head: its x, speed and direction are left out of the other heads' losses.
    pub in_range: bool,
    /// The leader's speed class and direction are known (a pass of a sweep). False for a window
    /// of a closed-loop column, whose relative motion has no passes: x̂ and the in-range head
    /// learn from it, the speed and direction heads do not (their labels are placeholders).
    pub motion: bool,
}

impl Label {
    /// The speed and direction heads learn from this window.
    pub fn trains_motion(&self) -> bool {
        self.in_range && self.motion
    }

    pub fn round_trip(&self) -> u32 {
        self.pass / 2
    }
}
