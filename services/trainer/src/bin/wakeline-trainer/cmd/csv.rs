//! `csv`: a model trained on external CSV recordings described by a label file (for example the
//! leg-kick recordings with examples/leg-kick-labels.json), judged on held-out sweeps, on whole
//! recordings never used for training, or on whole groups of recordings (leave-one-group-out).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use wakeline_model::metrics::{mean_ci95, Metrics};
use wakeline_model::model::{ModelConfig, WakeNet};
use wakeline_model::modelfile;
use wakeline_rng::Rng;
use wakeline_trainer::data::csv::{self, LabelFile};
use wakeline_trainer::data::dataset::{shuffle, Augment, WindowNorm};
use wakeline_trainer::fit::train::{train_resumable, TrainConfig, TrainEngine, Trained};
use wakeline_trainer::score::recordings::{judge, recording_pass_config, Judged};
use wakeline_trainer::SplitKind;

use super::args::CheckpointArgs;
use super::common::{read_signer, seal, PASS_HOP};

/// What is held out for the test.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Split {
    /// Sweeps of every recording (20 %); the rest of each recording trains and validates.
    Sweep,
    /// Whole recordings (a fifth of them, drawn by --seed), never used for training,
    /// validation or normalisation.
    Recording,
    /// Whole groups of recordings (--group-by): one group drawn by --seed, --test-group, or
    /// each in turn with --folds group.
    Group,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Folds {
    /// Leave each group out in turn (with --split group).
    Group,
}

/// Train on external CSV recordings described by a label specification file (e.g. the leg-kick
/// recordings with examples/leg-kick-labels.json); judges held-out sweeps, recordings or groups.
#[derive(Args, Debug)]
pub struct Csv {
    /// Label specification (JSON: columns, scale, classes; see examples/).
    #[arg(long)]
    labels: PathBuf,
    /// CSV files to train on (and, with --split sweep, recording or group, to hold out from).
    #[arg(long = "csv", required = true, num_args = 1..)]
    files: Vec<PathBuf>,
    /// What the test holds out.
    #[arg(long, value_enum, default_value = "sweep")]
    split: Split,
    /// With --split group: a regular expression on the file name whose first capture group is
    /// the recording's group (leg-kick: '^[A-F](\d{3})', the level).
    #[arg(long)]
    group_by: Option<String>,
    /// With --split group: the group to hold out (default: one drawn by --seed).
    #[arg(long, conflicts_with = "folds")]
    test_group: Option<String>,
    /// Cross-validation: with --split group, leave each group out in turn and give the mean ±
    /// 95 % interval over folds.
    #[arg(long, value_enum)]
    folds: Option<Folds>,
    /// Judge on these recordings instead, training on every --csv file: they are never used
    /// for training, validation or normalisation.
    #[arg(long = "test-csv", num_args = 1..)]
    test_files: Vec<PathBuf>,
    /// Window length, rows (256: a sweep's direction and a kick's pattern need about a
    /// quarter of a sweep; docs/recordings.md).
    #[arg(long, default_value_t = 256)]
    sl: usize,
    /// The per-window step after the per-channel normalisation: none, centre (each channel's
    /// window mean removed) or scale (centred, then divided by the window's RMS). The model
    /// file records it; the estimator applies it.
    #[arg(long, default_value = "scale")]
    window_norm: WindowNorm,
    /// Training windows times a gain drawn log-uniformly in [1/G, G] (1: none).
    #[arg(long, default_value_t = 1.0)]
    augment_gain: f32,
    /// Training windows plus a per-channel offset drawn from N(0, PA²) (0: none).
    #[arg(long, default_value_t = 0.0)]
    augment_offset: f32,
    #[arg(long, default_value_t = 20)]
    epochs: usize,
    #[arg(long, default_value_t = 5)]
    patience: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Training windows end every STRIDE rows (16 trains in half the time, a little worse).
    #[arg(long, default_value_t = 8)]
    stride: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value = "leg-kick")]
    name: String,
    #[arg(long, conflicts_with = "folds")]
    out: Option<PathBuf>,
    /// Sign the model with this secret key.
    #[arg(long, requires = "out")]
    sign: Option<PathBuf>,
    #[command(flatten)]
    checkpoint: CheckpointArgs,
    /// fused (default) or burn (the engine before, for comparison).
    #[arg(long, default_value = "fused")]
    engine: TrainEngine,
}

/// One training and what it is judged on.
struct Fold {
    name: String,
    train: Vec<PathBuf>,
    /// Empty with --split sweep (the test is held-out sweeps of `train`).
    test: Vec<PathBuf>,
}

struct FoldResult {
    name: String,
    judged: Judged,
    best_epoch: usize,
    epochs: usize,
    train_s: f64,
}

impl Csv {
    pub fn run(self) -> Result<()> {
        self.checkpoint.check(self.engine)?;
        if self.folds.is_some() && self.checkpoint.checkpoint.is_some() {
            bail!("--checkpoint trains one model; --folds trains one per group");
        }
        let signer = read_signer(self.sign.as_deref())?;
        let lf = LabelFile::read(&self.labels)?;
        let (folds, described) = self.folds()?;
        let mut results = Vec::new();
        let mut last = None;
        for f in &folds {
            if folds.len() > 1 {
                println!(
                    "== fold {}: {} recordings train, {} judged",
                    f.name,
                    f.train.len(),
                    f.test.len()
                );
            }
            let (t, r, cfg, ds) = self.fold(&lf, f)?;
            results.push(r);
            last = Some((t, cfg, ds));
        }
        println!("split: {described}");
        if folds.len() > 1 {
            print_folds(&results, &lf);
        }
        if let (Some(p), Some((mut t, _cfg, ds))) = (&self.out, last) {
            t.pass = recording_pass_config(&t.pass);
            let names = lf.class_names();
            let what = format!(
                "{} CSV recordings ({}), classes {names:?}",
                folds[0].train.len(),
                lf.description
            );
            let mut rec = t.record(&self.name, &ds.spec, &what)?;
            seal(&mut rec, signer.as_ref())?;
            modelfile::write(p, &rec)?;
            println!("model {} → {}", rec.header.model_id, p.display());
        }
        Ok(())
    }

    /// The trainings this invocation makes, and the split in words.
    fn folds(&self) -> Result<(Vec<Fold>, String)> {
        let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
            (Ok(a), Ok(b)) => a == b,
            _ => a == b,
        };
        if !self.test_files.is_empty() {
            if self.split != Split::Sweep || self.folds.is_some() {
                bail!("--test-csv names the test recordings: leave out --split and --folds");
            }
            if let Some(f) = self
                .test_files
                .iter()
                .find(|t| self.files.iter().any(|f| same(f, t)))
            {
                bail!(
                    "{} is both a training (--csv) and a test (--test-csv) recording",
                    f.display()
                );
            }
            return Ok((
                vec![Fold {
                    name: "test-csv".into(),
                    train: self.files.clone(),
                    test: self.test_files.clone(),
                }],
                format!(
                    "--test-csv: {} recordings judged, none of them used for training, validation or normalisation",
                    self.test_files.len()
                ),
            ));
        }
        if self.folds.is_some() && self.split != Split::Group {
            bail!("--folds group needs --split group");
        }
        match self.split {
            Split::Sweep => {
                if self.group_by.is_some() || self.test_group.is_some() {
                    bail!("--group-by and --test-group need --split group");
                }
                Ok((
                    vec![Fold {
                        name: "sweeps".into(),
                        train: self.files.clone(),
                        test: Vec::new(),
                    }],
                    "held-out sweeps: a fifth of every recording's sweeps (drawn by the seed); \
                     the rest of each recording trains and validates, so every recording's drift \
                     and level are seen in training"
                        .into(),
                ))
            }
            Split::Recording => {
                if self.files.len() < 2 {
                    bail!("--split recording needs at least 2 recordings");
                }
                let mut order: Vec<usize> = (0..self.files.len()).collect();
                shuffle(&mut order, &mut Rng::fork(self.seed, 0xc5f));
                let n_test = ((self.files.len() as f64 * 0.2).round() as usize).max(1);
                let test: BTreeSet<usize> = order[..n_test].iter().copied().collect();
                let pick = |held: bool| -> Vec<PathBuf> {
                    (0..self.files.len())
                        .filter(|i| test.contains(i) == held)
                        .map(|i| self.files[i].clone())
                        .collect()
                };
                let fold = Fold {
                    name: "recordings".into(),
                    train: pick(false),
                    test: pick(true),
                };
                let d = format!(
                    "held-out recordings (drawn by seed {}): {}; none of them used for training, \
                     validation or normalisation",
                    self.seed,
                    names(&fold.test)
                );
                Ok((vec![fold], d))
            }
            Split::Group => {
                let pattern = self
                    .group_by
                    .as_deref()
                    .context("--split group needs --group-by REGEX")?;
                let re = regex::Regex::new(pattern).context("--group-by")?;
                let mut groups: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
                for f in &self.files {
                    groups
                        .entry(csv::group_of(f, &re)?)
                        .or_default()
                        .push(f.clone());
                }
                if groups.len() < 2 {
                    bail!(
                        "--group-by {pattern:?} puts every recording in one group ({:?})",
                        groups.keys().collect::<Vec<_>>()
                    );
                }
                let held: Vec<String> = if self.folds.is_some() {
                    groups.keys().cloned().collect()
                } else if let Some(g) = &self.test_group {
                    if !groups.contains_key(g) {
                        bail!(
                            "--test-group {g:?} is not a group (the groups: {:?})",
                            groups.keys().collect::<Vec<_>>()
                        );
                    }
                    vec![g.clone()]
                } else {
                    let keys: Vec<&String> = groups.keys().collect();
                    let k = (Rng::fork(self.seed, 0x6e0).next_u64() % keys.len() as u64) as usize;
                    vec![keys[k].clone()]
                };
                let folds: Vec<Fold> = held
                    .iter()
                    .map(|g| Fold {
                        name: g.clone(),
                        train: groups
                            .iter()
                            .filter(|(k, _)| *k != g)
                            .flat_map(|(_, v)| v.iter().cloned())
                            .collect(),
                        test: groups[g].clone(),
                    })
                    .collect();
                let d = format!(
                    "held-out groups by {pattern:?} (groups {:?}; {}): the recordings of a held-out \
                     group are never used for training, validation or normalisation",
                    groups
                        .iter()
                        .map(|(k, v)| format!("{k} ×{}", v.len()))
                        .collect::<Vec<_>>(),
                    if held.len() > 1 {
                        "each left out in turn".to_owned()
                    } else {
                        format!("{} held out", held[0])
                    }
                );
                Ok((folds, d))
            }
        }
    }

    /// Trains on a fold and judges it.
    fn fold(
        &self,
        lf: &LabelFile,
        f: &Fold,
    ) -> Result<(
        Trained<WakeNet>,
        FoldResult,
        ModelConfig,
        wakeline_trainer::Dataset,
    )> {
        let ds = csv::dataset(&f.train, lf, self.sl)?;
        let held_out_sweeps = f.test.is_empty();
        let cfg = ModelConfig::reference(ds.channels, self.sl, lf.classes.len(), 2);
        let tc = TrainConfig {
            lr: self.lr,
            max_epochs: self.epochs.max(1),
            patience: self.patience.max(1),
            stride: self.stride.max(1),
            eval_stride: 1,
            seed: self.seed,
            engine: self.engine,
            split: if held_out_sweeps {
                SplitKind::RoundTrip
            } else {
                SplitKind::TrainVal
            },
            window_norm: self.window_norm,
            augment: (self.augment_gain != 1.0 || self.augment_offset != 0.0).then_some(Augment {
                gain: self.augment_gain,
                offset_pa: self.augment_offset,
            }),
            ..TrainConfig::default()
        };
        let t =
            train_resumable::<WakeNet>(&ds, &cfg, &tc, self.checkpoint.get().as_ref(), &mut |l| {
                tracing::info!("{}", l.line())
            })?;
        let pass = recording_pass_config(&t.pass);
        let judged = if held_out_sweeps {
            judge(
                &t.model,
                &ds,
                &t.norm,
                &cfg,
                &t.split.test,
                true,
                &pass,
                PASS_HOP,
            )
        } else {
            let test = csv::dataset(&f.test, lf, self.sl)?;
            let ws = test.windows(1);
            judge(&t.model, &test, &t.norm, &cfg, &ws, false, &pass, PASS_HOP)
        };
        let sweeps = |ws: &[wakeline_trainer::data::dataset::WindowRef]| {
            ws.iter()
                .map(|w| (w.series, ds.label(*w).round_trip()))
                .collect::<BTreeSet<_>>()
                .len()
        };
        println!(
            "{} recordings trained ({} / {} sweeps for training / validation); judged {} recordings, {} sweeps; best epoch {} of {}, {:.0} s",
            f.train.len(),
            sweeps(&t.split.train),
            sweeps(&t.split.val),
            judged.recordings,
            judged.sweeps,
            t.best_epoch,
            t.history.len(),
            t.train_s
        );
        print_judged(&judged, lf);
        let r = FoldResult {
            name: f.name.clone(),
            judged,
            best_epoch: t.best_epoch,
            epochs: t.history.len(),
            train_s: t.train_s,
        };
        Ok((t, r, cfg, ds))
    }
}

fn names(files: &[PathBuf]) -> String {
    files
        .iter()
        .map(|f| {
            f.file_name().map_or(f.display().to_string(), |n| {
                n.to_string_lossy().into_owned()
            })
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn line(m: &Metrics, lf: &LabelFile) -> String {
    format!(
        "x̂ RMSE {:.4} (normalised; {:.1} mm), class ({}) accuracy {:.3}, direction accuracy {:.3}, n {}",
        m.rmse,
        m.rmse * f64::from(lf.x_clip_mm),
        lf.class_column,
        m.acc_speed,
        m.acc_dir,
        m.n
    )
}

/// A judgement as `csv` and `eval --csv` print it.
pub fn print_judged(j: &Judged, lf: &LabelFile) {
    println!("  single-window: {}", line(&j.single, lf));
    println!("  fused:         {}", line(&j.fused, lf));
    let names = lf.class_names();
    println!("  class confusion, single window (rows true, columns estimated; classes {names:?}):");
    for (i, row) in j.single.confusion_speed.iter().enumerate() {
        if row.iter().any(|&v| v > 0) {
            println!("    {:>3}: {:?}", names[i], row);
        }
    }
    println!(
        "  running estimates over the judged sweeps (a sweep is a pass; \"speed\" is the class; the per-pass speed is the x̂ slope's, meaningless here):\n{}",
        j.passes.markdown(&(0..names.len()).map(|i| i as f32).collect::<Vec<_>>())
    );
}

fn print_folds(rs: &[FoldResult], lf: &LabelFile) {
    println!(
        "\n| held out | class | direction | x̂ RMSE [mm] | fused class | fused direction | best epoch | train [s] |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let mm = f64::from(lf.x_clip_mm);
    for r in rs {
        let (s, f) = (&r.judged.single, &r.judged.fused);
        println!(
            "| {} | {:.3} | {:.3} | {:.1} | {:.3} | {:.3} | {} of {} | {:.0} |",
            r.name,
            s.acc_speed,
            s.acc_dir,
            s.rmse * mm,
            f.acc_speed,
            f.acc_dir,
            r.best_epoch,
            r.epochs,
            r.train_s
        );
    }
    let ci = |g: &dyn Fn(&FoldResult) -> f64| {
        let (m, h) = mean_ci95(&rs.iter().map(g).collect::<Vec<_>>());
        format!("{m:.3} ± {h:.3}")
    };
    println!(
        "| mean ± 95 % (t over {} folds) | {} | {} | {} | {} | {} | | |",
        rs.len(),
        ci(&|r| r.judged.single.acc_speed),
        ci(&|r| r.judged.single.acc_dir),
        ci(&|r| r.judged.single.rmse * mm),
        ci(&|r| r.judged.fused.acc_speed),
        ci(&|r| r.judged.fused.acc_dir),
    );
}
