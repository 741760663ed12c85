//! External recordings as datasets: CSV files with pressure columns, a position column and a
//! class column, described by a label specification file (JSON, read by `wakeline-recordings`),
//! so a lab can train on its own flow sources. The regression target is the position (centred,
//! clipped range as for the paper), the first categorical head learns the class column (names
//! from the file), the second the direction of motion (P / N from the position's slope). Each
//! sweep (a run in one direction) is a unit of the sweep split: held-out sweeps are never seen in
//! training. `group_of` names the group of a recording for splits that hold out whole groups.

use std::path::Path;

use crate::data::dataset::{Dataset, InputStage, Label, Series};
pub use wakeline_recordings::{ImportError, LabelFile, Recording, NOMINAL_ROW_NS};

#[derive(Debug, thiserror::Error)]
#[error("{file}: its name does not match the group pattern {pattern:?}")]
pub struct GroupError {
    pub file: String,
    pub pattern: String,
}

/// The group a recording belongs to: the first capture group of `pattern` in its file name
/// (the whole match where the pattern has no group). For the leg-kick names `^[A-F](\d{3})`
/// gives the level.
pub fn group_of(path: &Path, pattern: &regex::Regex) -> Result<String, GroupError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let caps = pattern.captures(&name).ok_or_else(|| GroupError {
        file: path.display().to_string(),
        pattern: pattern.as_str().to_owned(),
    })?;
    Ok(caps
        .get(1)
        .or_else(|| caps.get(0))
        .map_or(String::new(), |m| m.as_str().to_owned()))
}

/// One CSV file as a labelled series: debiased by its leading idle rows, labelled where it
/// moves inside the clip range with a class (`wakeline_recordings::Recording::motion`).
pub fn read_series(path: &Path, lf: &LabelFile) -> Result<Series, ImportError> {
    let rec = Recording::read(path, lf)?;
    let n = rec.len();
    let mut s = Series {
        origin: rec.origin.clone(),
        channels: rec.channels,
        p: rec.debiased(),
        x_mm: rec.x_mm.iter().map(|&v| v as f32).collect(),
        seq: (0..n as u64).collect(),
        epoch: vec![0; n],
        // No time column: the nominal clock (only the fuser would use it).
        host_ns: (0..n as u64).map(|i| i * NOMINAL_ROW_NS).collect(),
        device_s: (0..n)
            .map(|i| i as f64 * NOMINAL_ROW_NS as f64 * 1e-9)
            .collect(),
        run_start: vec![0; n],
        labels: vec![None; n],
        beyond: vec![None; n],
        wake: vec![true; n],
        speed_mm_min: 0.0,
        y_mm: 0.0,
        column: false,
    };
    for (i, m) in rec.motion(lf).into_iter().enumerate() {
        let (Some(m), Some(class)) = (m, rec.class[i]) else {
            continue;
        };
        if !m.labelled {
            continue;
        }
        s.labels[i] = Some(Label {
            x_norm: (rec.x_mm[i] as f32) / lf.x_clip_mm,
            speed: class as u8,
            dir: m.dir,
            // Twice the sweep: the round-trip split then holds out whole sweeps.
            pass: 2 * m.sweep,
            in_range: true,
            motion: true,
        });
    }
    if s.labels.iter().all(Option::is_none) {
        return Err(ImportError::NoLabels(rec.origin));
    }
    Ok(s)
}

/// A dataset of CSV recordings.
pub fn dataset(
    files: &[std::path::PathBuf],
    lf: &LabelFile,
    sl: usize,
) -> Result<Dataset, ImportError> {
    if files.is_empty() {
        return Err(ImportError::Empty);
    }
    let series = files
        .iter()
        .map(|f| read_series(f, lf))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(of_series(series, lf, sl))
}

/// A dataset of recordings already read (`series` not empty).
pub fn of_series(series: Vec<Series>, lf: &LabelFile, sl: usize) -> Dataset {
    Dataset {
        channels: series
            .first()
            .map_or(lf.pressure_columns.len(), |s| s.channels),
        series,
        spec: lf.spec(),
        sl,
        // The leg-kick recordings have no wake-free stretches to re-baseline on.
        input: InputStage::Debiased,
    }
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
        let _ = std::fs::remove_dir_all(&dir);
    }
}
