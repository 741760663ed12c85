//! Recordings made elsewhere become trials: `wakeline-storage import` reads CSV recordings
//! described by a label specification (`wakeline-recordings`) and writes each as a trial file in
//! storage's own format, through the same `Recorder` that records live traffic, so `replay`
//! plays it to a live estimator, a monitor scores it and the trainer's `--trial` reads it.
//!
//! One recording is one trial of one robot: a `Start` event at its first row (with the trial's
//! configuration), `PropellerOn` at the first row that is not idle, a pass per run of rows that
//! move in one direction with a class (`PassStart` at its first row, `PassEnd` after its last),
//! `Stop` after the last row. Every row is a pressure sample (the recording's pressures, debiased
//! by its leading idle rows, the baseline known before the first sample) and a range sample of
//! the same sequence number (the position; the laser's ADC count is not in the file: 0). Times
//! are the nominal clock (one row every 20 ms) from `start_ns`. The trial's speed is the class
//! index: a label specification's classes are the model's first head, as `csv` trains it.

use std::path::{Path, PathBuf};

use wakeline_recordings::{ImportError, LabelFile, Recording, NOMINAL_ROW_NS};
use wakeline_schema::codec::{encode, encoding_string};
use wakeline_schema::keys::RobotId;
use wakeline_schema::plausible::{Plausible, MAX_X_MM};
use wakeline_schema::{
    Direction, PressureSample, RangeSample, SensorReading, TrialConfig, TrialEvent, TrialEventKind,
    TrialSource,
};

use crate::index::TrialEntry;
use crate::record::Recorder;

#[derive(Debug, thiserror::Error)]
pub enum ImportFailure {
    #[error(transparent)]
    Recording(#[from] ImportError),
    #[error("{file}: {why}")]
    Unfit { file: String, why: String },
    #[error("{file}: storage refused what the import made of it ({why})")]
    Refused { file: String, why: String },
}

/// What every imported trial shares.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    pub robot: RobotId,
    /// The distance from the source to the array, mm, if known (the configuration needs one).
    pub y_mm: f32,
    /// Host time of the first file's first row, ns since the Unix epoch; later files follow
    /// one second after the one before ends.
    pub start_ns: u64,
}

/// What one file became.
#[derive(Debug, Clone)]
pub struct Imported {
    pub file: PathBuf,
    pub trial_id: String,
    pub rows: usize,
    pub passes: u32,
    pub class: String,
}

/// Imports `files` into storage directory `dir` (created if absent); the trial files' index
/// entries and what each file became.
pub fn import(
    dir: &Path,
    files: &[PathBuf],
    lf: &LabelFile,
    opts: &ImportOptions,
) -> Result<(Vec<TrialEntry>, Vec<Imported>), ImportFailure> {
    if files.is_empty() {
        return Err(ImportError::Empty.into());
    }
    // Every file is read and checked before anything is written.
    let recs = files
        .iter()
        .map(|f| Recording::read(f, lf))
        .collect::<Result<Vec<_>, _>>()?;
    let mut rec_out = Recorder::new(dir);
    let mut done = Vec::new();
    let mut t0 = opts.start_ns;
    for (path, rec) in files.iter().zip(&recs) {
        let (imported, end_ns) = import_one(&mut rec_out, path, rec, lf, opts, t0)?;
        done.push(imported);
        t0 = end_ns + 1_000_000_000;
    }
    rec_out.finish_all();
    let c = &rec_out.counters;
    let refused = c.malformed + c.wrong_type + c.implausible + c.write_errors;
    if refused > 0 {
        return Err(ImportFailure::Refused {
            file: dir.display().to_string(),
            why: format!("{c:?}"),
        });
    }
    Ok((rec_out.take_finished(), done))
}

fn import_one(
    out: &mut Recorder,
    path: &Path,
    rec: &Recording,
    lf: &LabelFile,
    opts: &ImportOptions,
    t0: u64,
) -> Result<(Imported, u64), ImportFailure> {
    let file = path.display().to_string();
    let unfit = |why: String| ImportFailure::Unfit {
        file: file.clone(),
        why,
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let stem = path
        .file_stem()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut classes: Vec<usize> = rec.class.iter().flatten().copied().collect();
    classes.sort_unstable();
    classes.dedup();
    let class = match classes.as_slice() {
        [c] => *c,
        [] => return Err(unfit("only idle rows".into())),
        more => {
            return Err(unfit(format!(
                "holds classes {:?}; a trial has one configuration (split the file)",
                more.iter().map(|&c| &lf.classes[c].1).collect::<Vec<_>>()
            )))
        }
    };
    let motion = rec.motion(lf);
    let sweeps = motion
        .iter()
        .flatten()
        .map(|m| m.sweep)
        .max()
        .map_or(0, |s| s + 1);
    let x_limit = rec
        .x_mm
        .iter()
        .fold(0f64, |m, x| m.max(x.abs()))
        .min(f64::from(MAX_X_MM)) as f32;
    let config = TrialConfig {
        y_mm: opts.y_mm,
        speed_mm_min: class as f32,
        repetitions: sweeps.div_ceil(2),
        x_limit_mm: x_limit,
        source: TrialSource::Recording { file: name },
    };
    let trial_id = format!("import-{stem}");
    let debiased = rec.debiased();
    let c = rec.channels;
    let (pk, rk, tk) = (
        opts.robot.pressure(),
        opts.robot.range(),
        opts.robot.trial(),
    );
    let at = |i: usize| {
        (
            t0 + i as u64 * NOMINAL_ROW_NS,
            i as u64 * NOMINAL_ROW_NS / 1000,
        )
    };
    let mut put = |key: &str, enc: &str, bytes: Vec<u8>, host_ns: u64| {
        out.record(key, enc, &bytes, host_ns);
    };
    let (ev_enc, p_enc, r_enc) = (
        encoding_string::<TrialEvent>(),
        encoding_string::<PressureSample>(),
        encoding_string::<RangeSample>(),
    );
    let event = |kind: TrialEventKind, i: usize| {
        let (host_time_ns, device_time_us) = at(i);
        TrialEvent {
            trial_id: trial_id.clone(),
            kind,
            device_time_us,
            host_time_ns,
            config: config.clone(),
        }
    };
    let start = event(TrialEventKind::Start, 0);
    if let Some(why) = start.implausible() {
        return Err(unfit(format!("its trial event would be refused: {why}")));
    }
    put(&tk, &ev_enc, encode(&start), start.host_time_ns);
    let mut passes = 0u32;
    // The pass in progress: (its index, its sweep).
    let mut open: Option<(u32, u32)> = None;
    let mut propeller = false;
    for i in 0..rec.len() {
        let (host_ns, dev_us) = at(i);
        if !propeller && rec.class[i].is_some() {
            propeller = true;
            let e = event(TrialEventKind::PropellerOn, i);
            put(&tk, &ev_enc, encode(&e), host_ns);
        }
        let here = motion[i].filter(|_| rec.class[i].is_some());
        if let Some((index, sweep)) = open {
            if here.is_none_or(|m| m.sweep != sweep) {
                let e = event(TrialEventKind::PassEnd { index }, i);
                put(&tk, &ev_enc, encode(&e), host_ns);
                open = None;
            }
        }
        if let (None, Some(m)) = (open, here) {
            let direction = if m.dir == 0 {
                Direction::P
            } else {
                Direction::N
            };
            let e = event(
                TrialEventKind::PassStart {
                    index: passes,
                    direction,
                },
                i,
            );
            put(&tk, &ev_enc, encode(&e), host_ns);
            open = Some((passes, m.sweep));
            passes += 1;
        }
        let sensors = (0..c)
            .map(|k| {
                let pa = rec.p_pa[i * c + k];
                SensorReading {
                    d1: 0,
                    d2: 0,
                    temp_centi_c: 0,
                    pressure_pa: pa.round().clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32,
                    debiased_pa: debiased[i * c + k],
                    fault: 0,
                }
            })
            .collect();
        let ps = PressureSample {
            seq: i as u64,
            epoch: 0,
            device_time_us: dev_us,
            host_time_ns: host_ns,
            sensors,
            baseline_ready: true,
        };
        if let Some(why) = ps.implausible() {
            return Err(unfit(format!("row {}: {why}", i + 2)));
        }
        put(&pk, &p_enc, encode(&ps), host_ns);
        let x = rec.x_mm[i] as f32;
        let rs = RangeSample {
            seq: i as u64,
            epoch: 0,
            device_time_us: dev_us,
            host_time_ns: host_ns,
            adc: 0,
            range_mm: (rec.x_mm[i] + lf.position_centre_mm) as f32,
            x_mm: x,
        };
        if let Some(why) = rs.implausible() {
            return Err(unfit(format!("row {}: {why}", i + 2)));
        }
        put(&rk, &r_enc, encode(&rs), host_ns);
    }
    let end = rec.len();
    if let Some((index, _)) = open {
        let e = event(TrialEventKind::PassEnd { index }, end);
        put(&tk, &ev_enc, encode(&e), at(end).0);
    }
    let stop = event(
        TrialEventKind::Stop {
            completed: true,
            reason: String::new(),
        },
        end,
    );
    put(&tk, &ev_enc, encode(&stop), stop.host_time_ns);
    if passes == 0 {
        return Err(unfit("no row moves with a class: nothing to label".into()));
    }
    Ok((
        Imported {
            file: path.to_owned(),
            trial_id,
            rows: rec.len(),
            passes,
            class: lf.classes[class].1.clone(),
        },
        at(end).0,
    ))
}

/// One line of what a file became.
pub fn describe(i: &Imported) -> String {
    format!(
        "{} → trial {} ({} rows, {} passes, class {})",
        i.file.display(),
        i.trial_id,
        i.rows,
        i.passes,
        i.class
    )
}
