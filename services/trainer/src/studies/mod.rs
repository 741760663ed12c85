//! Research probes, not the production pipeline: per-pass evidence that does not go through the
//! network (the side-sensor lag, the wake's rise, pressure templates), the framework that scores
//! such evidence, a bound on any speed estimate from the wake's axis, and the fingerprint probe
//! (does a window's speed come from the wake or from its trial?).
//! Their findings are in docs/figures.md; nothing a service runs depends on them.

pub mod bound;
pub mod evidence;
pub mod fingerprint;
pub mod lag;
pub mod rise;
pub mod templates;
