//! External recordings as datasets: CSV files with pressure columns, a position column and a
//! class column, described by a label specification file (JSON), so a lab can train on its own
//! flow sources. The regression target is the position (centred, clipped range as for the
//! paper), the first categorical head learns the class column (names from the file), the second
//! the direction of motion (P / N from the position's slope). Each sweep (a run in one
//! direction) is a unit of the split: held-out sweeps are never seen in training.

use std::collections::HashMap;
use std::path::Path;

use crate::data::dataset::{Dataset, InputStage, Label, Series};
use serde::{Deserialize, Serialize};
use wakeline_schema::LabelSpec;

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("{0}: {1}")]
    Io(String, std::io::Error),
    #[error("label specification {0}: {1}")]
    Spec(String, String),
    #[error("{file}:{line}: {why}")]
    Row {
        file: String,
        line: usize,
        why: String,
    },
    #[error("{0}: no labelled rows (no motion inside the clip range, or only idle rows)")]
    NoLabels(String),
    #[error("no CSV files given")]
    Empty,
}

/// The label specification file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LabelFile {
    #[serde(default)]
    pub description: String,
    /// Header names of the pressure columns.
    pub pressure_columns: Vec<String>,
    /// Factor to Pa (100 for mbar).
    pub pressure_scale: f64,
    pub position_column: String,
    pub position_centre_mm: f64,
    pub x_clip_mm: f32,
    pub class_column: String,
    /// (value in the class column, class name), in head order.
    pub classes: Vec<(String, String)>,
    /// The class value of still water (used for debiasing, never labelled).
    pub idle_class: String,
    /// Below this |slope| of the position (mm per row) a row is not moving.
    pub min_speed_mm_per_sample: f64,
}

impl LabelFile {
    pub fn read(path: &Path) -> Result<Self, ImportError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ImportError::Io(name.clone(), e))?;
        let f: Self = serde_json::from_str(&text)
            .map_err(|e| ImportError::Spec(name.clone(), e.to_string()))?;
        if f.pressure_columns.is_empty()
            || f.classes.len() < 2
            || !(f.x_clip_mm.is_finite() && f.x_clip_mm > 0.0)
            || !(f.pressure_scale.is_finite() && f.pressure_scale > 0.0)
            || !f.position_centre_mm.is_finite()
            || !(f.min_speed_mm_per_sample.is_finite() && f.min_speed_mm_per_sample >= 0.0)
        {
            return Err(ImportError::Spec(
                name,
                "needs pressure columns, at least 2 classes, a positive x clip and pressure scale, \
                 a finite position centre and a non-negative minimum speed"
                    .into(),
            ));
        }
        Ok(f)
    }

    /// The label specification the model records (class indices as the first head's classes).
    pub fn spec(&self) -> LabelSpec {
        LabelSpec {
            x_clip_mm: self.x_clip_mm,
            speed_classes_mm_min: (0..self.classes.len()).map(|i| i as f32).collect(),
            direction_classes: vec!["P".into(), "N".into()],
        }
    }

    pub fn class_names(&self) -> Vec<String> {
        self.classes.iter().map(|c| c.1.clone()).collect()
    }
}

/// Half-width of the slope fit that detects motion, rows.
const FIT_HALF: usize = 25;

/// One CSV file as a labelled series.
pub fn read_series(path: &Path, lf: &LabelFile) -> Result<Series, ImportError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| ImportError::Io(file.clone(), e))?;
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap_or_default()
        .split(',')
        .map(|h| h.trim().to_owned())
        .collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| h == name)
            .ok_or_else(|| ImportError::Row {
                file: file.clone(),
                line: 1,
                why: format!("no column {name:?} in the header {header:?}"),
            })
    };
    let pcols: Vec<usize> = lf
        .pressure_columns
        .iter()
        .map(|c| col(c))
        .collect::<Result<_, _>>()?;
    let (xcol, ccol) = (col(&lf.position_column)?, col(&lf.class_column)?);
    let class_of: HashMap<&str, usize> = lf
        .classes
        .iter()
        .enumerate()
        .map(|(i, c)| (c.0.as_str(), i))
        .collect();
    let c = pcols.len();
    let (mut p, mut x, mut cls) = (Vec::new(), Vec::new(), Vec::new());
    for (i, line) in lines.enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        let row = |why: String| ImportError::Row {
            file: file.clone(),
            line: i + 2,
            why,
        };
        let name = |k: usize| header.get(k).map_or("?", String::as_str).to_owned();
        // A cell must hold a finite number: `nan`, `inf` or an empty cell is an error naming
        // the file, the line and the column, never a value in the dataset.
        let num = |k: usize| -> Result<f64, ImportError> {
            let v = f
                .get(k)
                .filter(|v| !v.is_empty())
                .ok_or_else(|| row(format!("column {:?} is missing", name(k))))?;
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    row(format!(
                        "column {:?}: {v:?} is not a finite number",
                        name(k)
                    ))
                })
        };
        for &k in &pcols {
            let v = num(k)? * lf.pressure_scale;
            if !v.is_finite() {
                return Err(row(format!(
                    "column {:?}: out of range after scaling",
                    name(k)
                )));
            }
            p.push(v);
        }
        x.push(num(xcol)? - lf.position_centre_mm);
        let v = f
            .get(ccol)
            .copied()
            .filter(|v| !v.is_empty())
            .ok_or_else(|| row(format!("column {:?} (the class) is missing", name(ccol))))?;
        // Class values may be written as integers or floats ("1" or "1.0").
        let key = v.strip_suffix(".0").unwrap_or(v);
        cls.push(if key == lf.idle_class {
            None
        } else {
            Some(*class_of.get(key).ok_or_else(|| {
                row(format!(
                    "column {:?}: {v:?} is neither a class ({:?}) nor the idle class {:?}",
                    name(ccol),
                    lf.classes.iter().map(|c| c.0.as_str()).collect::<Vec<_>>(),
                    lf.idle_class
                ))
            })?)
        });
    }
    let n = x.len();
    // Debias with the leading idle rows (the recording's still water), else the first 250.
    let idle = cls
        .iter()
        .position(Option::is_some)
        .unwrap_or(n)
        .max(1)
        .min(n.max(1));
    let idle = if idle < 10 { 250.min(n) } else { idle };
    let mut mean = vec![0.0; c];
    for r in 0..idle {
        for k in 0..c {
            mean[k] += p[r * c + k] / idle as f64;
        }
    }
    let mut s = Series {
        origin: file.clone(),
        channels: c,
        p: p.iter()
            .enumerate()
            .map(|(i, v)| (v - mean[i % c]) as f32)
            .collect(),
        x_mm: x.iter().map(|&v| v as f32).collect(),
        seq: (0..n as u64).collect(),
        epoch: vec![0; n],
        // No time column: a nominal 50 Hz clock (only the fuser would use it).
        host_ns: (0..n as u64).map(|i| i * 20_000_000).collect(),
        device_s: (0..n).map(|i| i as f64 * 0.02).collect(),
        run_start: vec![0; n],
        labels: vec![None; n],
        wake: vec![true; n],
        speed_mm_min: 0.0,
        y_mm: 0.0,
    };
    // Sweeps: runs of one sign of the position's slope; each is a unit of the split.
    let (mut sweep, mut last_dir): (u32, Option<u8>) = (0, None);
    for i in FIT_HALF..n.saturating_sub(FIT_HALF) {
        let slope = (x[i + FIT_HALF] - x[i - FIT_HALF]) / (2 * FIT_HALF) as f64;
        if slope.abs() < lf.min_speed_mm_per_sample {
            continue;
        }
        let dir = u8::from(slope < 0.0);
        if last_dir.is_some_and(|d| d != dir) {
            sweep += 1;
        }
        last_dir = Some(dir);
        let (Some(class), true) = (cls[i], x[i].abs() <= f64::from(lf.x_clip_mm)) else {
            continue;
        };
        s.labels[i] = Some(Label {
            x_norm: (x[i] as f32) / lf.x_clip_mm,
            speed: class as u8,
            dir,
            // Twice the sweep: the round-trip split then holds out whole sweeps.
            pass: 2 * sweep,
        });
    }
    if s.labels.iter().all(Option::is_none) {
        return Err(ImportError::NoLabels(file));
    }
    Ok(s)
}

/// A dataset of CSV recordings.
pub fn dataset(
    files: &[std::path::PathBuf],
    lf: &LabelFile,
    sl: usize,
) -> Result<Dataset, ImportError> {
    let first = files.first().ok_or(ImportError::Empty)?;
    let mut series = vec![read_series(first, lf)?];
    for f in &files[1..] {
        series.push(read_series(f, lf)?);
    }
    Ok(Dataset {
        channels: series[0].channels,
        series,
        spec: lf.spec(),
        sl,
        // The leg-kick recordings have no wake-free stretches to re-baseline on.
        input: InputStage::Debiased,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_csv_with_two_sweeps_is_labelled_by_sweep_and_class() {
        let dir = std::env::temp_dir().join(format!("wakeline-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let mut csv = String::from(",0,1,2,3,4\n");
        for i in 0..100 {
            csv.push_str(&format!("{i},1000.0,1000.5,1001.0,250.0,0\n"));
        }
        // Out and back, 0.5 mm per row, label 2 (class B).
        for k in 0..1200 {
            let pos = if k < 600 {
                250.0 + 0.5 * k as f64
            } else {
                550.0 - 0.5 * (k - 600) as f64
            };
            csv.push_str(&format!("{},1000.1,1000.6,1001.1,{pos},2\n", 100 + k));
        }
        let path = dir.join("B010.csv");
        std::fs::write(&path, csv).expect("write");
        let lf: LabelFile =
            serde_json::from_str(include_str!("../../../../examples/leg-kick-labels.json"))
                .expect("spec");
        let s = read_series(&path, &lf).expect("series");
        let labels: Vec<Label> = s.labels.iter().flatten().copied().collect();
        assert!(labels.iter().all(|l| l.speed == 1 && l.x_norm.abs() <= 1.0));
        assert!(
            labels.iter().any(|l| l.pass == 0 && l.dir == 0)
                && labels.iter().any(|l| l.pass == 2 && l.dir == 1)
        );
        // Debiased by the idle rows: 10 Pa above the still water.
        assert!((s.p[200 * 3] - 10.0).abs() < 1e-3, "{}", s.p[200 * 3]);
        let bad = dir.join("bad.csv");
        for (row, expect) in [
            (
                "0,1000,x,1,2,0",
                r#"bad.csv:3: column "1": "x" is not a finite number"#,
            ),
            (
                "0,1000,nan,1,2,0",
                r#"bad.csv:3: column "1": "nan" is not a finite number"#,
            ),
            (
                "0,1000,1,inf,2,0",
                r#"bad.csv:3: column "2": "inf" is not a finite number"#,
            ),
            ("0,1000,1,1,,0", r#"bad.csv:3: column "3" is missing"#),
            (
                "0,1000,1,1,2",
                r#"bad.csv:3: column "4" (the class) is missing"#,
            ),
            (
                "0,1000,1,1,2,9",
                r#"bad.csv:3: column "4": "9" is neither a class"#,
            ),
        ] {
            std::fs::write(&bad, format!(",0,1,2,3,4\n0,1000,1,1,2,0\n{row}\n")).expect("write");
            let e = read_series(&bad, &lf).expect_err(row).to_string();
            assert!(e.contains(expect), "{row}: {e}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
