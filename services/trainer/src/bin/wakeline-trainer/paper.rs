//! The commands that moved from the estimator: training on simulated or recorded trials, scoring a
//! model on fresh trials, and the paper's Table I; their shared data and training flags.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use wakeline_model::fusion::FusionConfig;
use wakeline_model::metrics::mean_std;
use wakeline_model::model::ModelConfig;
use wakeline_model::modelfile::{self, LoadedModel};
use wakeline_testbed::TestbedParams;
use wakeline_trainer::dataset::{Dataset, SplitKind};
use wakeline_trainer::eval::evaluate_fused;
use wakeline_trainer::experiment::{paper_case, score_fresh, train_and_score, Grid, RunResult};
use wakeline_trainer::train::{cpu, human_s, TrainConfig};
use wakeline_trainer::{passes, Trial};

/// Windows every this many samples when replaying trials for the per-pass stage (the stage works
/// on time, the fuser's weights follow the hop).
pub const PASS_HOP: usize = 2;

#[derive(Args, Debug, Clone)]
pub struct DataArgs {
    /// Lateral distances y to simulate, mm.
    #[arg(long, value_delimiter = ',', default_value = "250,300")]
    y: Vec<f64>,
    /// Speeds to simulate, mm/min.
    #[arg(long, value_delimiter = ',', default_value = "400,500,600,700,800")]
    speeds: Vec<f64>,
    /// Round trips per trial.
    #[arg(long, default_value_t = 10)]
    repetitions: u32,
    /// Independent trials (seeds) per configuration.
    #[arg(long, default_value_t = 1)]
    trials_per_config: u32,
    /// Seed of the simulated trials.
    #[arg(long, default_value_t = 7)]
    data_seed: u64,
    /// Recorded trial files (MCAP from wakeline-storage) instead of simulating.
    #[arg(long = "trial", conflicts_with_all = ["y", "speeds"])]
    trials: Vec<PathBuf>,
    /// Window length, samples.
    #[arg(long, default_value_t = 64)]
    sl: usize,
}

impl DataArgs {
    pub fn load(&self) -> Result<(Vec<Trial>, String)> {
        if !self.trials.is_empty() {
            let mut out = Vec::new();
            for p in &self.trials {
                out.push(Trial::from_mcap_file(p)?);
            }
            let what = format!("{} recorded trials", out.len());
            return Ok((out, what));
        }
        let grid = Grid {
            ys: self.y.clone(),
            speeds: self.speeds.clone(),
            repetitions: self.repetitions,
            per_config: self.trials_per_config,
            seed: self.data_seed,
        };
        let t0 = std::time::Instant::now();
        let trials = grid.simulate(&TestbedParams::default())?;
        tracing::info!(
            trials = trials.len(),
            secs = t0.elapsed().as_secs_f64(),
            "simulated"
        );
        Ok((trials, grid.describe()))
    }
}

#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    #[arg(long, default_value_t = 200)]
    epochs: usize,
    #[arg(long, default_value_t = 10)]
    patience: usize,
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Task weights λ1,λ2,λ3.
    #[arg(long, value_delimiter = ',', default_value = "1,1,1")]
    lambda: Vec<f64>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// round-trip (honest), trial (whole trials held out; needs --trials-per-config ≥ 3) or
    /// random (the paper's).
    #[arg(long, default_value = "round-trip")]
    split: SplitKind,
    /// Training windows every N samples.
    #[arg(long, default_value_t = 4)]
    stride: usize,
    /// Validation and test windows every N samples.
    #[arg(long, default_value_t = 2)]
    eval_stride: usize,
    /// At most this many training windows per epoch (random each epoch).
    #[arg(long)]
    max_windows: Option<usize>,
    /// fused (the hand-written engine, default) or burn (burn's autodiff: the engine before,
    /// kept for comparison).
    #[arg(long, default_value = "fused")]
    engine: wakeline_trainer::train::TrainEngine,
}

impl TrainArgs {
    pub fn config(&self) -> Result<TrainConfig> {
        let lambda: [f64; 3] =
            self.lambda.clone().try_into().map_err(|v: Vec<f64>| {
                anyhow::anyhow!("--lambda takes 3 weights, got {}", v.len())
            })?;
        if lambda.iter().any(|l| !(l.is_finite() && *l >= 0.0)) {
            bail!("--lambda weights must be finite and non-negative");
        }
        if self.batch < 2 || self.epochs == 0 || self.stride == 0 || self.eval_stride == 0 {
            bail!("--batch must be ≥ 2 and --epochs, --stride, --eval-stride ≥ 1");
        }
        positive("--lr", self.lr)?;
        Ok(TrainConfig {
            lr: self.lr,
            batch: self.batch,
            max_epochs: self.epochs,
            patience: self.patience.max(1),
            lambda,
            seed: self.seed,
            split: self.split,
            stride: self.stride,
            eval_stride: self.eval_stride,
            max_windows_per_epoch: self.max_windows,
            engine: self.engine,
            ..TrainConfig::default()
        })
    }
}

/// Train a model on simulated trials of the paper grid, recorded trial files, a storage node's
/// trials or trials collected live; save it, and publish it when the trials came over zenoh.
#[derive(Args, Debug)]
pub struct TrainCmd {
    /// Storage node to pull every finished trial from (wakeline/storage/<node>/trials/**).
    #[arg(long, conflicts_with_all = ["live", "trials"])]
    storage: Option<String>,
    /// Collect trials live from this robot's keys instead (Start to Stop).
    #[arg(long, conflicts_with = "trials")]
    live: Option<String>,
    /// With --live: how many trials to collect.
    #[arg(long = "trials", default_value_t = 1)]
    live_trials: usize,
    /// With --live: give up after this many seconds.
    #[arg(long, default_value_t = 3600.0)]
    timeout: f64,
    /// With --storage: only this robot's trials.
    #[arg(long)]
    robot: Option<String>,
    #[command(flatten)]
    data: DataArgs,
    #[command(flatten)]
    train: TrainArgs,
    /// Model name (in the file and on wakeline/models/<name>).
    #[arg(long, default_value = "paper-grid")]
    name: String,
    /// Where to write the model file (default: model.wlm for simulated or recorded trials; not
    /// written for trials from zenoh unless given).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Sign the model with this secret key (`wakeline-trainer keygen`) before it is written
    /// or published: estimators started with `--trust` load only signed models.
    #[arg(long)]
    sign: Option<PathBuf>,
    #[command(flatten)]
    checkpoint: CheckpointArgs,
    #[command(flatten)]
    zenoh: wakeline_common::ZenohArgs,
}

/// A training's checkpoint: `--checkpoint FILE` writes one at the end of every epoch,
/// `--resume` continues from it (an interrupted training goes on where it stopped and ends
/// with the same model as one that never stopped).
#[derive(clap::Args, Debug, Clone)]
pub struct CheckpointArgs {
    /// Write the training's state here at the end of every epoch (refused if the file exists,
    /// unless --resume).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Continue from --checkpoint if it exists (it must be of the same data and settings).
    #[arg(long, requires = "checkpoint")]
    resume: bool,
}

impl CheckpointArgs {
    /// Refused with burn's engine, before any work.
    pub fn check(&self, engine: wakeline_trainer::train::TrainEngine) -> Result<()> {
        if self.checkpoint.is_some() && engine == wakeline_trainer::train::TrainEngine::Burn {
            bail!("--checkpoint needs the fused engine (burn's optimiser state is not saved)");
        }
        Ok(())
    }
}

impl CheckpointArgs {
    pub fn get(&self) -> Option<wakeline_trainer::train::Checkpointing> {
        self.checkpoint
            .clone()
            .map(|path| wakeline_trainer::train::Checkpointing {
                path,
                resume: self.resume,
                stop_after: None,
            })
    }
}

/// The key of `--sign`, read before any work so a wrong path fails at once.
pub fn read_signer(path: Option<&Path>) -> Result<Option<wakeline_trust::Signer>> {
    path.map(|p| wakeline_trust::Signer::read(p).context("--sign"))
        .transpose()
}

/// Signs a record when there is a key.
pub fn seal(
    rec: &mut wakeline_schema::ModelRecord,
    signer: Option<&wakeline_trust::Signer>,
) -> Result<()> {
    if let Some(k) = signer {
        modelfile::sign(rec, k)?;
        println!(
            "signed {} with key {} ({})",
            rec.header.model_id,
            k.name(),
            wakeline_trust::fingerprint(&k.public_key())
        );
    }
    Ok(())
}

impl TrainCmd {
    pub async fn run(self) -> Result<()> {
        let tc = self.train.config()?;
        self.checkpoint.check(tc.engine)?;
        // The name goes into the file and the key: refused now, not after a training.
        wakeline_schema::keys::model(&self.name).context("--name")?;
        let signer = read_signer(self.sign.as_deref())?;
        if self.storage.is_none() && self.live.is_none() {
            let (trials, what) = self.data.load()?;
            let (mut rec, r) = self.fit(&trials, &tc, &what)?;
            seal(&mut rec, signer.as_ref())?;
            let out = self
                .out
                .clone()
                .unwrap_or_else(|| PathBuf::from("model.wlm"));
            modelfile::write(&out, &rec).with_context(|| format!("writing {}", out.display()))?;
            println!(
                "model {} → {} ({} bytes of weights)",
                rec.header.model_id,
                out.display(),
                rec.weights.len()
            );
            print_run(&r);
            return Ok(());
        }
        // Names before the network: a bad one is named, not hidden behind a connection error.
        if let Some(node) = &self.storage {
            wakeline_schema::keys::storage_trials(node).context("--storage")?;
        }
        if let Some(r) = &self.robot {
            wakeline_schema::RobotId::new(r).context("--robot")?;
        }
        let live = self
            .live
            .as_deref()
            .map(wakeline_schema::RobotId::new)
            .transpose()
            .context("--live")?;
        let session = self.zenoh.open_connected().await?;
        let (trials, source) = match (&self.storage, live) {
            (Some(node), _) => (
                wakeline_trainer::remote::fetch_trials(&session, node, self.robot.as_deref())
                    .await?,
                format!("storage node {node}"),
            ),
            (None, Some(id)) => {
                let d = std::time::Duration::from_secs_f64(self.timeout.max(1.0));
                (
                    wakeline_trainer::remote::collect_trials(
                        &session,
                        &id,
                        self.live_trials.max(1),
                        d,
                    )
                    .await?,
                    format!("robot {id} live"),
                )
            }
            (None, None) => unreachable!("handled above"),
        };
        let what = format!("{} trials from {source}", trials.len());
        let (mut rec, r) = self.fit(&trials, &tc, &what)?;
        seal(&mut rec, signer.as_ref())?;
        if let Some(p) = &self.out {
            modelfile::write(p, &rec).with_context(|| format!("writing {}", p.display()))?;
        }
        println!(
            "{what}: model {} (best epoch {}), test {}",
            rec.header.model_id,
            r.best_epoch,
            r.test.single.line()
        );
        wakeline_trainer::remote::publish_model(&session, &rec).await?;
        println!("published on wakeline/models/{}", self.name);
        wakeline_common::close(session).await
    }

    fn fit(
        &self,
        trials: &[Trial],
        tc: &TrainConfig,
        what: &str,
    ) -> Result<(wakeline_schema::ModelRecord, RunResult)> {
        let ds = Dataset::new(trials, wakeline_model::paper_labels(), self.data.sl)?;
        let model_cfg = ModelConfig::reference(
            ds.channels,
            self.data.sl,
            ds.spec.speed_classes_mm_min.len(),
            ds.spec.direction_classes.len(),
        );
        let (mut trained, r) = train_and_score(
            &self.name,
            &ds,
            &model_cfg,
            tc,
            &FusionConfig::default(),
            self.checkpoint.get().as_ref(),
            &mut |l| tracing::info!("{}", l.line()),
        )?;
        if tc.split == SplitKind::Trial {
            // The per-pass stage is calibrated on the validation trials (whole trials the
            // network never trained on).
            let val: std::collections::BTreeSet<usize> = trained
                .split
                .val
                .iter()
                .map(|w| w.series as usize)
                .collect();
            let val: Vec<usize> = val.into_iter().collect();
            let reps = passes::replay(
                &trained.model,
                &ds,
                &trained.norm,
                &trained.model_cfg,
                &val,
                PASS_HOP,
            );
            trained.pass = passes::calibrate(&reps, &ds, &trained.pass, PASS_HOP);
            tracing::info!(
                trials = val.len(),
                slope_factor = trained.pass.slope_factor,
                rel_sigma = trained.pass.rel_sigma,
                "per-pass stage calibrated on the validation trials"
            );
        } else {
            tracing::info!("per-pass stage left uncalibrated (needs --split trial)");
        }
        Ok((trained.record(&self.name, &ds.spec, what)?, r))
    }
}

/// Score a model on freshly simulated trials (every labelled window), single and fused.
#[derive(Args, Debug)]
pub struct EvalCmd {
    /// Model file (default: the shipped model).
    #[arg(long)]
    model: Option<PathBuf>,
    #[command(flatten)]
    data: DataArgs,
    /// Fusion parameters as JSON (fields of FusionConfig; missing fields keep their defaults).
    #[arg(long)]
    fusion: Option<String>,
}

impl EvalCmd {
    pub fn run(self) -> Result<()> {
        let fcfg: FusionConfig = match &self.fusion {
            Some(j) => serde_json::from_str(j).context("--fusion")?,
            None => FusionConfig::default(),
        };
        let dev = cpu();
        let m = load_model(self.model.as_deref(), &dev)?;
        let (trials, what) = self.data.load()?;
        let ds = Dataset::for_model(&trials, &m)?;
        let windows = ds.windows(1);
        let e = evaluate_fused(
            &m.net,
            &ds,
            &m.norm,
            m.cfg(),
            SplitKind::Random,
            &windows,
            &fcfg,
        );
        println!("model {} on {what}", m.id());
        println!("  single-window: {}", e.single.line());
        println!(
            "  fused:         {}  ({} turnarounds detected)",
            e.fused.line(),
            e.restarts
        );
        Ok(())
    }
}

/// The model and the fresh trials a per-pass score replays (`passes`, `lag`).
#[derive(Args, Debug)]
pub struct FreshArgs {
    /// Model file (default: the shipped model).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long, value_delimiter = ',', default_value = "250,300")]
    y: Vec<f64>,
    /// Fresh trials per configuration (y, speed).
    #[arg(long, default_value_t = 20)]
    per_config: u32,
    /// Round trips per fresh trial.
    #[arg(long, default_value_t = 2)]
    repetitions: u32,
    #[arg(long, default_value_t = wakeline_trainer::experiment::FRESH_SEED)]
    seed: u64,
    /// Windows every N samples.
    #[arg(long, default_value_t = PASS_HOP)]
    hop: usize,
}

impl FreshArgs {
    /// Trials of the cases `ys` with these round trips and hop, replayed: `per_config` per
    /// configuration of seed `seed` (the fresh ones, or calibration and tuning trials).
    fn replay(
        &self,
        m: &LoadedModel,
        ys: &[f64],
        per_config: u32,
        seed: u64,
    ) -> Result<(Grid, Dataset, Vec<passes::Replay>)> {
        replay_grid(m, ys, per_config, self.repetitions, seed, self.hop)
    }
}

/// A flag that must be a positive, finite number.
fn positive(flag: &str, v: f64) -> Result<()> {
    if !(v.is_finite() && v > 0.0) {
        bail!("{flag} must be positive");
    }
    Ok(())
}

/// Seed flags that must name different trials (calibration, tuning and test sets never share
/// one).
fn distinct_seeds(seeds: &[(&str, u64)]) -> Result<()> {
    for (i, a) in seeds.iter().enumerate() {
        if let Some(b) = seeds[i + 1..].iter().find(|b| b.1 == a.1) {
            bail!("{} and {} must differ", a.0, b.0);
        }
    }
    Ok(())
}

/// The calibration trials of a per-pass evidence (`lag`: its K; `templates`: the templates).
#[derive(Args, Debug)]
pub struct CalibArgs {
    /// Calibration trials per configuration (seed `--calib-seed`).
    #[arg(long, default_value_t = 4)]
    calib_per_config: u32,
    #[arg(long, default_value_t = 8)]
    calib_seed: u64,
}

/// Score a model's running estimates per pass on fresh trials: speed and direction after 5, 10
/// and 20 s in range and at the end of each pass (single window, fused, per pass), the x̂ table
/// per 20 mm bin, and the accuracy-against-time curve.
#[derive(Args, Debug)]
pub struct PassesCmd {
    #[command(flatten)]
    fresh: FreshArgs,
    /// Per-pass parameters as JSON (fields of PassConfig over the model's own).
    #[arg(long)]
    pass: Option<String>,
    /// Also write the report (Markdown), the curves (CSV: case, seconds, accuracy, passes) and
    /// every figure (JSON) beside it.
    #[arg(long)]
    out: Option<PathBuf>,
}

impl PassesCmd {
    pub fn run(self) -> Result<()> {
        let dev = cpu();
        let m = load_model(self.fresh.model.as_deref(), &dev)?;
        let mut pcfg = m.meta.pass.clone();
        if let Some(j) = &self.pass {
            let mut v = serde_json::to_value(&pcfg)?;
            let over: serde_json::Value = serde_json::from_str(j).context("--pass")?;
            if let (Some(a), Some(b)) = (v.as_object_mut(), over.as_object()) {
                for (k, x) in b {
                    a.insert(k.clone(), x.clone());
                }
            }
            pcfg = serde_json::from_value(v).context("--pass")?;
        }
        pcfg.check().map_err(anyhow::Error::msg).context("--pass")?;
        let mut md = format!(
            "model {} ({}), input: {}; per-pass stage {}\n\n",
            m.id(),
            m.meta.data,
            m.meta.input.describe(),
            serde_json::to_string(&pcfg)?
        );
        let mut csv = String::from("y_mm,seconds,accuracy,passes\n");
        let mut reports = Vec::new();
        for &y in &self.fresh.y {
            let t0 = std::time::Instant::now();
            let (grid, ds, reps) =
                self.fresh
                    .replay(&m, &[y], self.fresh.per_config, self.fresh.seed)?;
            let rep = passes::score(&reps, &ds, &FusionConfig::default(), &pcfg, self.fresh.hop);
            tracing::info!(secs = t0.elapsed().as_secs_f64(), "replayed");
            md += &format!("## y = {y:.0} mm ({})\n\n", grid.describe());
            md += &rep.markdown(&m.header.labels.speed_classes_mm_min);
            md += "\n";
            for (s, a, n) in &rep.curve {
                csv += &format!("{y:.0},{s},{a:.4},{n}\n");
            }
            reports.push(serde_json::json!({ "y_mm": y, "report": rep }));
        }
        print!("{md}");
        if let Some(out) = &self.out {
            let body = serde_json::json!({ "model": m.id(), "cases": reports });
            write_report(out, &md, &body, &[("csv", &csv)])?;
        }
        Ok(())
    }
}

/// The side-sensor lag: K calibrated on calibration trials, then scored on fresh trials, alone
/// and multiplied into the per-pass stage's speed probabilities.
#[derive(Args, Debug)]
pub struct LagCmd {
    #[command(flatten)]
    fresh: FreshArgs,
    #[command(flatten)]
    calib: CalibArgs,
    /// Moving average of the side channels, s.
    #[arg(long, default_value_t = 1.0)]
    smooth_s: f64,
    /// Also write the report (Markdown) and its figures (JSON beside it).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl LagCmd {
    pub fn run(self) -> Result<()> {
        use wakeline_trainer::lag;
        distinct_seeds(&[
            ("--calib-seed", self.calib.calib_seed),
            ("--seed", self.fresh.seed),
        ])?;
        positive("--smooth-s", self.smooth_s)?;
        let dev = cpu();
        let m = load_model(self.fresh.model.as_deref(), &dev)?;
        let pcfg = m.meta.pass.clone();
        let cfg = lag::LagConfig {
            smooth_s: self.smooth_s,
            ..lag::LagConfig::default()
        };
        let (cgrid, cds, creps) = self.fresh.replay(
            &m,
            &self.fresh.y,
            self.calib.calib_per_config,
            self.calib.calib_seed,
        )?;
        let k = lag::calibrate(&creps, &cds, &pcfg, &cfg);
        let head = format!(
            "model {}; lag {}; calibrated on {}\n\n",
            m.id(),
            serde_json::to_string(&cfg)?,
            cgrid.describe()
        );
        evidence_cases(
            &m,
            &self.fresh,
            head,
            &lag::header(k),
            |ds, reps| lag::score(reps, ds, &pcfg, &cfg, k),
            self.out.as_deref(),
            serde_json::json!({ "k_mm": k.0, "rel_sigma": k.1 }),
        )
    }
}

/// Scores one per-pass evidence on the fresh trials of each case (`score`), prints the report
/// (`head`, then a table per case after `table_head`) and writes it to `out` with its figures as
/// JSON beside it (the model's id, `extra` and the cases).
fn evidence_cases(
    m: &LoadedModel,
    fresh: &FreshArgs,
    head: String,
    table_head: &str,
    score: impl Fn(&Dataset, &[passes::Replay]) -> wakeline_trainer::evidence::EvidenceReport,
    out: Option<&Path>,
    extra: serde_json::Value,
) -> Result<()> {
    let t0 = std::time::Instant::now();
    let mut md = head;
    let mut reports = Vec::new();
    for &y in &fresh.y {
        let (grid, ds, reps) = fresh.replay(m, &[y], fresh.per_config, fresh.seed)?;
        let rep = score(&ds, &reps);
        md += &format!(
            "## y = {y:.0} mm ({})\n\n{}\n",
            grid.describe(),
            rep.markdown(table_head)
        );
        reports.push(serde_json::json!({ "y_mm": y, "report": rep }));
        tracing::info!(y, secs = t0.elapsed().as_secs_f64(), "scored");
    }
    print!("{md}");
    if let Some(out) = out {
        let mut body = serde_json::json!({ "model": m.id(), "cases": reports });
        if let (Some(b), Some(e)) = (body.as_object_mut(), extra.as_object()) {
            b.extend(e.clone());
        }
        write_report(out, &md, &body, &[])?;
    }
    Ok(())
}

/// Writes a report: the Markdown to `out`, then each `(extension, text)` of `beside` and the
/// figures (`body`) as JSON beside it.
fn write_report(
    out: &Path,
    md: &str,
    body: &serde_json::Value,
    beside: &[(&str, &str)],
) -> Result<()> {
    let json = serde_json::to_string_pretty(body)?;
    let files = std::iter::once((out.to_path_buf(), md))
        .chain(
            beside
                .iter()
                .map(|(ext, text)| (out.with_extension(ext), *text)),
        )
        .chain(std::iter::once((out.with_extension("json"), json.as_str())));
    for (path, text) in files {
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The pressure templates: built from calibration trials, their scale calibrated on tuning
/// trials, then scored on fresh trials, alone and multiplied into the per-pass stage's speed
/// probabilities.
#[derive(Args, Debug)]
pub struct TemplatesCmd {
    #[command(flatten)]
    fresh: FreshArgs,
    // The templates are built from the calibration trials.
    #[command(flatten)]
    calib: CalibArgs,
    /// Trials per configuration their scale is calibrated on (seed `--tune-seed`).
    #[arg(long, default_value_t = 4)]
    tune_per_config: u32,
    #[arg(long, default_value_t = 9)]
    tune_seed: u64,
    /// Block means matched, s.
    #[arg(long, default_value_t = 0.2)]
    block_s: f64,
    /// A block's residual variance is noise-pa² + (rel-spread · template)² (1 and 0: the
    /// plain sum of squares).
    #[arg(long, default_value_t = 1.0)]
    noise_pa: f64,
    #[arg(long, default_value_t = 0.0)]
    rel_spread: f64,
    /// Fit an offset per channel for each hypothesis (the drift left).
    #[arg(long)]
    offsets: bool,
    /// Also write the report (Markdown) and its figures (JSON beside it).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl TemplatesCmd {
    pub fn run(self) -> Result<()> {
        use wakeline_trainer::templates;
        distinct_seeds(&[
            ("--calib-seed", self.calib.calib_seed),
            ("--tune-seed", self.tune_seed),
            ("--seed", self.fresh.seed),
        ])?;
        positive("--block-s", self.block_s)?;
        let dev = cpu();
        let m = load_model(self.fresh.model.as_deref(), &dev)?;
        let pcfg = m.meta.pass.clone();
        let cfg = templates::TemplateConfig {
            block_s: self.block_s,
            t0_step_s: self.block_s,
            ..templates::TemplateConfig::default()
        };
        let t0 = std::time::Instant::now();
        let (cgrid, cds, _) = self.fresh.replay(
            &m,
            &self.fresh.y,
            self.calib.calib_per_config,
            self.calib.calib_seed,
        )?;
        let mut tm = templates::build(&cds, &cfg).map_err(anyhow::Error::msg)?;
        tm.noise_pa = self.noise_pa;
        tm.rel_spread = self.rel_spread;
        tm.offsets = self.offsets;
        tm.check()
            .map_err(anyhow::Error::msg)
            .context("--noise-pa, --rel-spread")?;
        let (tgrid, tds, treps) =
            self.fresh
                .replay(&m, &self.fresh.y, self.tune_per_config, self.tune_seed)?;
        let (scale, power, n) = templates::calibrate_scale(&treps, &tds, &pcfg, &tm);
        tm.scale = scale;
        tm.span_power = power;
        tracing::info!(
            scale,
            power,
            checkpoints = n,
            secs = t0.elapsed().as_secs_f64(),
            "calibrated"
        );
        let header = format!(
            "templates of {} mm bins from {}; matched as {} s block means, residual variance \
             {}² + ({} · template)² Pa², offsets fitted: {}; scale {scale:.3e} per Pa² \
             / blocks^{power} (least cross-entropy over {n} checkpoints of {})",
            cfg.bin_mm,
            cgrid.describe(),
            cfg.block_s,
            self.noise_pa,
            self.rel_spread,
            self.offsets,
            tgrid.describe()
        );
        evidence_cases(
            &m,
            &self.fresh,
            format!("model {}; {header}\n\n", m.id()),
            "evidence of the pass's samples so far",
            |ds, reps| templates::score(reps, ds, &pcfg, &tm),
            self.out.as_deref(),
            serde_json::json!({ "scale": scale, "templates": tm }),
        )
    }
}

/// Calibrate a model's per-pass stage on simulated calibration trials (seeds kept apart from
/// training and from the fresh test trials) and write the model with it.
#[derive(Args, Debug)]
pub struct CalibrateCmd {
    /// Model file (default: the shipped model).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_delimiter = ',', default_value = "250,300")]
    y: Vec<f64>,
    #[arg(long, default_value_t = 4)]
    per_config: u32,
    #[arg(long, default_value_t = 2)]
    repetitions: u32,
    /// Seed of the calibration trials (trials seed·1000+k; never the training or test seeds).
    #[arg(long, default_value_t = 8)]
    seed: u64,
    /// Start from the default per-pass parameters rather than the model's own.
    #[arg(long)]
    reset: bool,
    /// Sign the calibrated model with this secret key.
    #[arg(long)]
    sign: Option<PathBuf>,
}

impl CalibrateCmd {
    pub fn run(self) -> Result<()> {
        if self.seed == wakeline_trainer::experiment::FRESH_SEED {
            bail!("--seed {}: that is the fresh test trials' seed", self.seed);
        }
        let signer = read_signer(self.sign.as_deref())?;
        let dev = cpu();
        let m = load_model(self.model.as_deref(), &dev)?;
        let (grid, ds, reps) = replay_grid(
            &m,
            &self.y,
            self.per_config,
            self.repetitions,
            self.seed,
            PASS_HOP,
        )?;
        let mut meta = m.meta.clone();
        let base = if self.reset {
            wakeline_model::pass::PassConfig::default()
        } else {
            m.meta.pass.clone()
        };
        meta.pass = passes::calibrate(&reps, &ds, &base, PASS_HOP);
        // A recalibrated model names only its latest calibration.
        const CALIBRATED: &str = "; per-pass stage calibrated on ";
        let trained = m.meta.data.split(CALIBRATED).next().unwrap_or_default();
        meta.data = format!("{trained}{CALIBRATED}{}", grid.describe());
        let mut rec = modelfile::pack(&m.net, &m.header.name, &m.header.labels, &m.norm, &meta)?;
        seal(&mut rec, signer.as_ref())?;
        modelfile::write(&self.out, &rec)
            .with_context(|| format!("writing {}", self.out.display()))?;
        println!(
            "model {} → {}: slope factor {:.4}, relative spread {:.4} (from {} trials)",
            rec.header.model_id,
            self.out.display(),
            meta.pass.slope_factor,
            meta.pass.rel_sigma,
            ds.series.len()
        );
        Ok(())
    }
}

/// Simulates the model's speed classes at `ys` (`per_config` trials of `repetitions` round trips,
/// trials seed·1000+k), prepares them through the model's input stage and replays them.
fn replay_grid(
    m: &LoadedModel,
    ys: &[f64],
    per_config: u32,
    repetitions: u32,
    seed: u64,
    hop: usize,
) -> Result<(Grid, Dataset, Vec<passes::Replay>)> {
    let grid = Grid {
        ys: ys.to_vec(),
        speeds: m
            .header
            .labels
            .speed_classes_mm_min
            .iter()
            .map(|&v| f64::from(v))
            .collect(),
        repetitions,
        per_config,
        seed,
    };
    let trials = grid.simulate(&TestbedParams::default())?;
    let ds = Dataset::for_model(&trials, m)?;
    let all: Vec<usize> = (0..ds.series.len()).collect();
    let reps = passes::replay(&m.net, &ds, &m.norm, m.cfg(), &all, hop);
    Ok((grid, ds, reps))
}

/// The fingerprint probe: a nearest-neighbour speed classifier on quarter-window means, scored
/// on held-out round trips of its training trials and on fresh trials, for each input stage.
#[derive(Args, Debug)]
pub struct FingerprintCmd {
    #[arg(long, value_delimiter = ',', default_value = "250,300")]
    y: Vec<f64>,
    /// Training trials per configuration (the paper had one).
    #[arg(long, default_value_t = 4)]
    per_config: u32,
    /// Round trips of each training trial.
    #[arg(long, default_value_t = 5)]
    repetitions: u32,
    #[arg(long, default_value_t = 7)]
    data_seed: u64,
    /// Fresh trials per configuration (y, speed), of `--fresh-repetitions` round trips each.
    #[arg(long, default_value_t = 20)]
    fresh_per_config: u32,
    #[arg(long, default_value_t = 2)]
    fresh_repetitions: u32,
    #[arg(long, default_value_t = wakeline_trainer::experiment::FRESH_SEED)]
    fresh_seed: u64,
    /// Windows every N samples.
    #[arg(long, default_value_t = 8)]
    stride: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

impl FingerprintCmd {
    pub fn run(self) -> Result<()> {
        let labels = wakeline_model::paper_labels();
        let speeds: Vec<f64> = labels
            .speed_classes_mm_min
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        let params = TestbedParams::default();
        let grid = |ys: Vec<f64>, per_config, repetitions, seed| Grid {
            ys,
            speeds: speeds.clone(),
            repetitions,
            per_config,
            seed,
        };
        println!(
            "fingerprint probe: {}-NN speed class on quarter-window means, stride {}",
            wakeline_trainer::fingerprint::K,
            self.stride
        );
        println!("| y [mm] | input | held-out round trips, same trials | fresh trials |");
        println!("|---|---|---|---|");
        for &y in &self.y {
            let train = grid(vec![y], self.per_config, self.repetitions, self.data_seed)
                .simulate(&params)?;
            let fresh = grid(
                vec![y],
                self.fresh_per_config,
                self.fresh_repetitions,
                self.fresh_seed,
            )
            .simulate(&params)?;
            for stage in [
                wakeline_model::rebase::InputStage::Debiased,
                wakeline_model::rebase::InputStage::recommended(),
            ] {
                let a = Dataset::with_input(&train, labels.clone(), 64, stage.clone())?;
                let b = Dataset::with_input(&fresh, labels.clone(), 64, stage.clone())?;
                let r = wakeline_trainer::fingerprint::probe(&a, &b, self.stride, self.seed)?;
                println!(
                    "| {y:.0} | {} | {:.3} ± {:.3} ({} trials) | {:.3} ± {:.3} ({} trials) |",
                    match stage {
                        wakeline_model::rebase::InputStage::Debiased => "debiased",
                        _ => "rebased",
                    },
                    r.same_trials.0,
                    r.same_trials.1,
                    train.len(),
                    r.fresh_trials.0,
                    r.fresh_trials.1,
                    r.fresh_trial_count
                );
            }
        }
        Ok(())
    }
}

/// The paper's Table I on simulated data: both cases, both splits, several seeds.
#[derive(Args, Debug)]
pub struct Table1Cmd {
    #[command(flatten)]
    train: TrainArgs,
    /// Training seeds (the dataset is simulated once per case with --data-seed).
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    seeds: Vec<u64>,
    #[arg(long, value_delimiter = ',', default_value = "250,300")]
    cases: Vec<f64>,
    #[arg(long, default_value_t = 10)]
    repetitions: u32,
    #[arg(long, default_value_t = 7)]
    data_seed: u64,
    /// Seed of the fresh trials every model is also scored on (2 round trips per speed).
    #[arg(long, default_value_t = wakeline_trainer::experiment::FRESH_SEED)]
    fresh_seed: u64,
    /// Directory for per-run results (finished runs are reused: resumable).
    #[arg(long, default_value = "results/table1")]
    out: PathBuf,
}

impl Table1Cmd {
    pub fn run(self) -> Result<()> {
        table1(
            &self.train,
            &self.seeds,
            &self.cases,
            self.repetitions,
            self.data_seed,
            self.fresh_seed,
            &self.out,
        )
    }
}

pub fn load_model(path: Option<&Path>, device: &burn::tensor::Device) -> Result<LoadedModel> {
    let which = || {
        path.map_or("the shipped model".into(), |p| {
            format!("model {}", p.display())
        })
    };
    let rec = modelfile::record_at(path).with_context(which)?;
    let m = modelfile::load(rec, device).with_context(which)?;
    tracing::info!(model = %m.id(), sl = m.cfg().sl, data = %m.meta.data, "model loaded");
    Ok(m)
}

fn print_run(r: &RunResult) {
    println!(
        "{} split {:?} seed {}: {} epochs (best {}), {} training windows, {} in {}",
        r.label,
        r.split,
        r.seed,
        r.epochs,
        r.best_epoch,
        r.train_windows,
        r.test_windows,
        human_s(r.train_s)
    );
    println!("  validation:         {}", r.val.line());
    println!("  test single-window: {}", r.test.single.line());
    println!("  test fused:         {}", r.test.fused.line());
    if let Some(f) = &r.fresh {
        println!("  fresh trials single: {}", f.single.line());
        println!("  fresh trials fused:  {}", f.fused.line());
    }
}

fn table1(
    train: &TrainArgs,
    seeds: &[u64],
    cases: &[f64],
    repetitions: u32,
    data_seed: u64,
    fresh_seed: u64,
    out: &Path,
) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut rows = Vec::new();
    for &y in cases {
        let mut ds: Option<Dataset> = None;
        let mut fresh: Option<Dataset> = None;
        for split in [SplitKind::RoundTrip, SplitKind::Random] {
            let mut results = Vec::new();
            for &seed in seeds {
                let path = out.join(format!("y{y}-{split:?}-seed{seed}.json").to_lowercase());
                if let Ok(text) = std::fs::read_to_string(&path) {
                    if let Ok(r) = serde_json::from_str::<RunResult>(&text) {
                        tracing::info!(file = %path.display(), "reusing a finished run");
                        results.push(r);
                        continue;
                    }
                }
                if ds.is_none() {
                    ds = Some(paper_case(y, data_seed, repetitions, 64)?);
                    fresh = Some(paper_case(y, fresh_seed, 2, 64)?);
                }
                let (Some(d), Some(fd)) = (ds.as_ref(), fresh.as_ref()) else {
                    unreachable!()
                };
                let mut tc = train.config()?;
                tc.seed = seed;
                tc.split = split;
                let cfg = ModelConfig::reference(d.channels, 64, 5, 2);
                let label = format!("y={y}");
                tracing::info!(case = y, ?split, seed, "training");
                let (trained, mut r) = train_and_score(
                    &label,
                    d,
                    &cfg,
                    &tc,
                    &FusionConfig::default(),
                    None,
                    &mut |l| tracing::info!("{}", l.line()),
                )?;
                r.fresh = Some(score_fresh(&trained, fd, &FusionConfig::default()));
                let mut grid = Grid::paper(y, data_seed);
                grid.repetitions = repetitions;
                let rec = trained.record("table1", &d.spec, &grid.describe())?;
                modelfile::write(&path.with_extension("wlm"), &rec)?;
                print_run(&r);
                std::fs::write(&path, serde_json::to_string_pretty(&r)?)?;
                results.push(r);
            }
            rows.push((y, split, results));
        }
    }
    let mut table = String::from(
        "| case | split | estimate | RMSE x̂ | ACC₁ (speed) | ACC₂ (direction) | g |\n|---|---|---|---|---|---|---|\n",
    );
    for (y, split, rs) in &rows {
        for (name, pick) in [
            ("single window", 0),
            ("fused", 1),
            ("single, fresh trials", 2),
            ("fused, fresh trials", 3),
        ] {
            let m = |f: &dyn Fn(&RunResult) -> f64| {
                let v: Vec<f64> = rs.iter().map(f).collect();
                let (m, s) = mean_std(&v);
                if v.len() > 1 {
                    format!("{m:.4} ± {s:.4}")
                } else {
                    format!("{m:.4}")
                }
            };
            let get = move |r: &RunResult| match (pick, &r.fresh) {
                (0, _) => r.test.single.clone(),
                (1, _) => r.test.fused.clone(),
                (2, Some(f)) => f.single.clone(),
                (3, Some(f)) => f.fused.clone(),
                _ => wakeline_model::metrics::Metrics::compute(&[], 5, 2),
            };
            table.push_str(&format!(
                "| y = {y} mm | {} | {name} | {} | {} | {} | {} |\n",
                match split {
                    SplitKind::RoundTrip => "by round trip",
                    SplitKind::Trial => "by trial",
                    SplitKind::Random => "random 9:1 (paper)",
                },
                m(&|r| get(r).rmse),
                m(&|r| get(r).acc_speed),
                m(&|r| get(r).acc_dir),
                m(&|r| get(r).fitness),
            ));
        }
    }
    let total: f64 = rows
        .iter()
        .flat_map(|r| r.2.iter())
        .map(|r| r.train_s)
        .sum();
    let epochs: Vec<String> = rows
        .iter()
        .flat_map(|r| r.2.iter())
        .map(|r| r.epochs.to_string())
        .collect();
    table.push_str(&format!(
        "\n{} trainings, {} of training in all; epochs run: {}; seeds {:?}; λ = {:?}; budget: lr {}, up to {} epochs (patience {}), a training window every {} samples\n",
        rows.iter().map(|r| r.2.len()).sum::<usize>(),
        human_s(total),
        epochs.join(" "),
        seeds,
        train.lambda,
        train.lr,
        train.epochs,
        train.patience,
        train.stride
    ));
    let path = out.with_extension("md");
    std::fs::write(&path, &table).with_context(|| format!("writing {}", path.display()))?;
    println!("\n{table}\ntable: {}", path.display());
    Ok(())
}
