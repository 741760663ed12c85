//! External recordings: CSV files with pressure columns, a position column and a class column,
//! described by a label specification file (JSON), so a lab can train on its own flow sources
//! and put its recordings through the live system. Every cell is hostile input: a value that is
//! not a finite number, a class the specification does not name or a missing column is an error
//! naming the file, the line and the column, never a value.
//!
//! What a row means is decided here once, for the trainer's datasets and for storage's import:
//! its still-water baseline (the recording's leading idle rows), whether it moves (the slope of
//! the position over ±`FIT_HALF` rows against the specification's minimum speed), its sweep (a
//! run of one direction of motion) and its label (moving, not idle, inside the clip range).

use std::collections::HashMap;
use std::path::Path;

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
pub const FIT_HALF: usize = 25;

/// Rows before the first labelled one below which the first `FALLBACK_IDLE_ROWS` rows are the
/// still water instead.
const MIN_IDLE_ROWS: usize = 10;
const FALLBACK_IDLE_ROWS: usize = 250;

/// The nominal clock of a recording without a time column: 50 Hz (what the live edge samples
/// at), one row every 20 ms.
pub const NOMINAL_ROW_NS: u64 = 20_000_000;

/// One CSV recording, read and checked.
#[derive(Debug, Clone)]
pub struct Recording {
    pub origin: String,
    pub channels: usize,
    /// Pressures as recorded, Pa, `rows × channels`.
    pub p_pa: Vec<f64>,
    /// Position minus the specification's centre, mm.
    pub x_mm: Vec<f64>,
    /// The class index of each row (none: the idle class).
    pub class: Vec<Option<usize>>,
}

/// What one row is: its sweep and direction while it moves (0 = P, towards +x; 1 = N), and
/// whether it is labelled (moving, not idle, |x| inside the clip range).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowMotion {
    pub sweep: u32,
    pub dir: u8,
    pub labelled: bool,
}

impl Recording {
    pub fn read(path: &Path, lf: &LabelFile) -> Result<Self, ImportError> {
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
            // A cell must hold a finite number: `nan`, `inf` or an empty cell is an error
            // naming the file, the line and the column, never a value in the dataset.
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
        Ok(Self {
            origin: file,
            channels: pcols.len(),
            p_pa: p,
            x_mm: x,
            class: cls,
        })
    }

    pub fn len(&self) -> usize {
        self.x_mm.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x_mm.is_empty()
    }

    /// The still-water baseline of each channel, Pa: the mean over the leading idle rows (the
    /// recording's still water), or over the first 250 rows when fewer than 10 lead.
    pub fn baseline(&self) -> Vec<f64> {
        let (n, c) = (self.len(), self.channels);
        let idle = self
            .class
            .iter()
            .position(Option::is_some)
            .unwrap_or(n)
            .max(1)
            .min(n.max(1));
        let idle = if idle < MIN_IDLE_ROWS {
            FALLBACK_IDLE_ROWS.min(n)
        } else {
            idle
        };
        let mut mean = vec![0.0; c];
        for r in 0..idle.min(n) {
            for (k, m) in mean.iter_mut().enumerate() {
                *m += self.p_pa[r * c + k] / idle as f64;
            }
        }
        mean
    }

    /// The pressures less the baseline, Pa, `rows × channels` (what the edge publishes as
    /// debiased).
    pub fn debiased(&self) -> Vec<f32> {
        let mean = self.baseline();
        let c = self.channels;
        self.p_pa
            .iter()
            .enumerate()
            .map(|(i, v)| (v - mean[i % c]) as f32)
            .collect()
    }

    /// Each row's motion: none where the position's slope over ±`FIT_HALF` rows is below the
    /// specification's minimum speed (or the fit does not fit), and none in a run of motion
    /// shorter than `FIT_HALF` rows (the slope flickering about the threshold as the carriage
    /// turns). Sweeps count the changes of direction.
    pub fn motion(&self, lf: &LabelFile) -> Vec<Option<RowMotion>> {
        let (n, x) = (self.len(), &self.x_mm);
        let mut dir: Vec<Option<u8>> = vec![None; n];
        for (i, d) in dir
            .iter_mut()
            .enumerate()
            .take(n.saturating_sub(FIT_HALF))
            .skip(FIT_HALF)
        {
            let slope = (x[i + FIT_HALF] - x[i - FIT_HALF]) / (2 * FIT_HALF) as f64;
            if slope.abs() >= lf.min_speed_mm_per_sample {
                *d = Some(u8::from(slope < 0.0));
            }
        }
        let mut i = 0;
        while i < n {
            let Some(d) = dir[i] else {
                i += 1;
                continue;
            };
            let end = (i..n).find(|&j| dir[j] != Some(d)).unwrap_or(n);
            if end - i < FIT_HALF {
                dir[i..end].iter_mut().for_each(|v| *v = None);
            }
            i = end;
        }
        let (mut sweep, mut last_dir): (u32, Option<u8>) = (0, None);
        let mut out = vec![None; n];
        for (i, (o, d)) in out.iter_mut().zip(&dir).enumerate() {
            let Some(d) = *d else { continue };
            if last_dir.is_some_and(|l| l != d) {
                sweep += 1;
            }
            last_dir = Some(d);
            *o = Some(RowMotion {
                sweep,
                dir: d,
                labelled: self.class[i].is_some() && x[i].abs() <= f64::from(lf.x_clip_mm),
            });
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scratch directory of this name and the leg-kick label specification.
    fn setup(name: &str) -> (std::path::PathBuf, LabelFile) {
        let dir = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let lf = serde_json::from_str(include_str!("../../examples/leg-kick-labels.json"))
            .expect("spec");
        (dir, lf)
    }

    #[test]
    fn bad_cells_are_refused_with_file_line_and_column() {
        let (dir, lf) = setup("wakeline-rec");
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
            (
                "0,1e308,1,1,2,0",
                r#"bad.csv:3: column "0": out of range after scaling"#,
            ),
        ] {
            std::fs::write(&bad, format!(",0,1,2,3,4\n0,1000,1,1,2,0\n{row}\n")).expect("write");
            let e = Recording::read(&bad, &lf).expect_err(row).to_string();
            assert!(e.contains(expect), "{row}: {e}");
        }
        std::fs::write(&bad, ",0,1,2,3\n0,1,1,1,2\n").expect("write");
        let e = Recording::read(&bad, &lf)
            .expect_err("no class column")
            .to_string();
        assert!(e.contains(r#"no column "4""#), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_turn_that_flickers_about_the_minimum_speed_is_no_motion() {
        let (dir, lf) = setup("wakeline-flicker");
        let bad = dir.join("turn.csv");
        let mut csv = String::from(",0,1,2,3,4\n");
        let mut pos = 250.0;
        // (The slope over ±25 rows crosses 0.1 mm per row in two runs of 21 rows.)
        let mut steps: Vec<f64> = vec![0.5; 300];
        for _ in 0..3 {
            steps.extend([0.14; 30]);
            steps.extend([0.04; 30]);
        }
        steps.extend(vec![-0.5; 300]);
        for (i, s) in std::iter::once(0.0).chain(steps).enumerate() {
            pos += s;
            csv.push_str(&format!("{i},1000,1000,1000,{pos},1\n"));
        }
        std::fs::write(&bad, csv).expect("write");
        let r = Recording::read(&bad, &lf).expect("reads");
        let m = r.motion(&lf);
        let sweeps: std::collections::BTreeSet<(u32, u8)> =
            m.iter().flatten().map(|m| (m.sweep, m.dir)).collect();
        assert_eq!(sweeps.into_iter().collect::<Vec<_>>(), [(0, 0), (1, 1)]);
        let runs = m
            .windows(2)
            .filter(|w| w[0].is_none() && w[1].is_some())
            .count()
            + usize::from(m[0].is_some());
        assert_eq!(runs, 2, "one run of motion per sweep");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
