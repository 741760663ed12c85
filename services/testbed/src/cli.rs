//! The trial flags every binary that runs the simulated testbed takes (the testbed itself, the
//! edge's `--simulate`), and how they become parameters.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use crate::{emulator, Emulator, FaultPlan, TestbedParams};

#[derive(Args, Debug, Clone, Default)]
pub struct TrialArgs {
    /// Seed: same seed, same bytes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Distance propeller → cylinder axis, mm (paper: 250 or 300).
    #[arg(long)]
    pub y: Option<f64>,
    /// Carriage speed, mm/min (paper: 400–800).
    #[arg(long)]
    pub speed: Option<f64>,
    /// Round trips (paper: 10).
    #[arg(long)]
    pub repetitions: Option<u32>,
    /// Still water before the propeller starts, s.
    #[arg(long)]
    pub still_water: Option<f64>,
    /// JSON file overriding any parameter (see `wakeline-testbed params`).
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Relay no trial markers, like the real firmware (trial events then come from `wakeline trial`).
    #[arg(long)]
    pub no_markers: bool,
    /// Faults to inject, `INDEX:KIND,...` with KIND corrupt|truncate|noise|reset (sample index).
    #[arg(long, default_value = "")]
    pub faults: String,
}

/// A JSON parameter file (`--params`, `--actuator`), with the file named in any error.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

impl TrialArgs {
    /// Defaults with this seed and these overrides (for programs that build trials themselves).
    pub fn with(seed: u64, y: Option<f64>, repetitions: Option<u32>) -> Self {
        Self {
            seed,
            y,
            repetitions,
            ..Self::default()
        }
    }

    /// The parameter file (or the defaults) with the flags applied, validated.
    pub fn params(&self) -> Result<TestbedParams> {
        let mut p: TestbedParams = match &self.params {
            Some(path) => read_json(path)?,
            None => TestbedParams::default(),
        };
        if let Some(y) = self.y {
            p.trial.y_mm = y;
        }
        if let Some(v) = self.speed {
            p.trial.speed_mm_min = v;
        }
        if let Some(r) = self.repetitions {
            p.trial.repetitions = r;
        }
        if let Some(s) = self.still_water {
            p.trial.still_water_s = s;
        }
        if self.no_markers {
            p.firmware.relay_trial_markers = false;
        }
        p.validate()?;
        Ok(p)
    }

    pub fn faults(&self) -> Result<FaultPlan> {
        FaultPlan::parse(&self.faults).map_err(anyhow::Error::msg)
    }

    pub fn emulator(&self) -> Result<Emulator> {
        Ok(emulator(self.params()?, self.seed, self.faults()?)?)
    }
}
