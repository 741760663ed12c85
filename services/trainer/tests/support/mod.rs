//! Synthetic CSV recordings in the leg-kick layout (three pressure columns in mbar, the laser
//! position in mm, the class value), for the trainer's tests of recordings.

use std::path::{Path, PathBuf};

/// `name`.csv in `dir`: 120 idle rows, then `trips` round trips at 0.5 mm per row with dwells,
/// every row of class value `class` (1–6); a kick of a class's own frequency, `gain` times as
/// strong, whose share on each sensor follows the position.
pub fn recording(dir: &Path, name: &str, class: u8, gain: f64, trips: usize) -> PathBuf {
    let mut csv = String::from(",0,1,2,3,4\n");
    let mut row = 0usize;
    let mut put = |csv: &mut String, pos: f64, label: u8| {
        let t = row as f64 * 0.02;
        let w = gain * (t * (3.0 + f64::from(class))).sin() * f64::from(u8::from(label > 0));
        let s = (pos - 400.0) / 150.0;
        csv.push_str(&format!(
            "{row},{:.2},{:.2},{:.2},{pos},{label}\n",
            1000.0 + 0.05 * w * (1.0 - s),
            1000.5 + 0.05 * w,
            1001.0 + 0.05 * w * (1.0 + s)
        ));
        row += 1;
    };
    for _ in 0..120 {
        put(&mut csv, 250.0, 0);
    }
    for _ in 0..trips {
        for k in 0..600 {
            put(&mut csv, 250.0 + 0.5 * f64::from(k), class);
        }
        for _ in 0..40 {
            put(&mut csv, 550.0, class);
        }
        for k in 0..600 {
            put(&mut csv, 550.0 - 0.5 * f64::from(k), class);
        }
        for _ in 0..40 {
            put(&mut csv, 250.0, class);
        }
    }
    let path = dir.join(format!("{name}.csv"));
    std::fs::write(&path, csv).expect("write a recording");
    path
}
