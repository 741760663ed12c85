//! Reader of the real ALL recordings in `shared/data/leg-kick/` (three MS5837 columns in mbar,
//! laser position in mm, a label column), for comparing the simulator's still water with reality.

use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}:{line}: {why}")]
    Parse {
        path: String,
        line: usize,
        why: String,
    },
}

/// One recording: pressures in Pa per sensor, laser mm, label per row.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    pub pressure_pa: Vec<Vec<f64>>,
    pub laser_mm: Vec<f64>,
    pub label: Vec<u32>,
}

impl Recording {
    /// The leading still-water rows (label 0 before the first non-zero label).
    pub fn leading_idle(&self) -> usize {
        self.label
            .iter()
            .position(|&l| l != 0)
            .unwrap_or(self.label.len())
    }
}

/// Reads `,0,1,2,3,4` CSV: index, three pressures (mbar), laser (mm), label.
pub fn read_leg_kick(path: &Path) -> Result<Recording, CsvError> {
    let p = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| CsvError::Io {
        path: p.clone(),
        source,
    })?;
    let mut rec = Recording {
        pressure_pa: vec![Vec::new(); 3],
        ..Default::default()
    };
    for (i, line) in text.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 6 {
            return Err(CsvError::Parse {
                path: p,
                line: i + 1,
                why: format!("expected 6 fields, got {}", f.len()),
            });
        }
        let num = |k: usize| -> Result<f64, CsvError> {
            f[k].trim().parse::<f64>().map_err(|_| CsvError::Parse {
                path: p.clone(),
                line: i + 1,
                why: format!("field {k} {:?} is not a number", f[k]),
            })
        };
        for s in 0..3 {
            rec.pressure_pa[s].push(num(1 + s)? * 100.0);
        }
        rec.laser_mm.push(num(4)?);
        rec.label.push(num(5)? as u32);
    }
    Ok(rec)
}
