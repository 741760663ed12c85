//! wakeline-estimator: the live estimation service over zenoh, and a look inside a model file.
//! Training, evaluation and Table I are `wakeline-trainer`'s.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use wakeline_common::ZenohArgs;
use wakeline_estimator::service::{self, EstimatorConfig};
use wakeline_model::cpu;
use wakeline_model::modelfile::{self, LoadedModel};
use wakeline_schema::{AnyModelRecord, RobotId};

#[derive(Parser, Debug)]
#[command(
    name = "wakeline-estimator",
    version,
    about = "The live wake estimator: pressure of every robot -> CNN-BiLSTM -> fused estimates on zenoh"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

// Parsed once at start-up: the size of its largest variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand, Debug)]
enum Cmd {
    /// Estimate live: subscribe to every robot's pressure, publish wakeline/<robot>/estimate.
    Run {
        /// Model file (default: the model shipped with the repository).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Node name (status at wakeline/<node>/status/estimator).
        #[arg(long, default_value = "estimator")]
        node: String,
        /// Pressure key expression.
        #[arg(long, default_value = wakeline_schema::keys::ALL_PRESSURE)]
        key: String,
        /// Most samples per inference batch.
        #[arg(long, default_value_t = 256)]
        max_batch: usize,
        /// Estimate each robot at every N-th sample (1: every sample; 5 at 50 Hz: 10 a second).
        /// The fusion weighs each estimate by the samples it stands for.
        #[arg(long, default_value_t = 1)]
        every: usize,
        /// Swap in models published on wakeline/models/NAME (default: the loaded model's name).
        #[arg(long)]
        follow: Option<String>,
        /// Keep the loaded model; ignore published ones.
        #[arg(long, conflicts_with = "follow")]
        no_follow: bool,
        /// Public key file(s) of trainers (`wakeline-trainer keygen`): load only models signed
        /// by one of them, at start-up (--model) and when published. Repeatable.
        #[arg(long = "trust")]
        trust: Vec<PathBuf>,
        /// File keeping the highest release version run per model name, so that an older
        /// record put again is refused after a restart too (default: `$STATE_DIRECTORY`, else
        /// ~/.local/state/wakeline/estimator-<node>-models.json).
        #[arg(long)]
        model_state: Option<PathBuf>,
        /// Published model records larger than this are refused before they are decoded, bytes.
        #[arg(long, default_value_t = wakeline_estimator::gate::DEFAULT_MAX_MODEL_BYTES)]
        max_model_bytes: usize,
        /// Share the fleet with the other members of estimator pool NAME: each robot is
        /// estimated by one member (rendezvous hashing over the live members), and a member's
        /// robots go to the others when it leaves or dies.
        #[arg(long)]
        pool: Option<String>,
        /// This member's capacity weight in a pool (1: one share; a GPU host might take 4).
        #[arg(long, default_value_t = 1.0, requires = "pool")]
        weight: f64,
        /// Seconds a joining member fills the windows of the robots it will own before it
        /// declares itself (default: 1 s plus the model's window at 50 Hz).
        #[arg(long, requires = "pool")]
        pool_warmup: Option<f64>,
        #[command(flatten)]
        device: DeviceArgs,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// Describe a model file: name, id, architecture, normalisation, labels, what it was trained
    /// on and its validation figures; checks that it loads.
    Inspect {
        /// Model file (default: the model shipped with the repository).
        #[arg(long)]
        model: Option<PathBuf>,
    },
    /// Check that this CPU computes what the reference does: the LSTM step's vector path
    /// (AVX2 or NEON) against the scalar one bit for bit, the rows kernel's product against its
    /// definition, and the fused engine against burn on the model; then time a batch of one.
    /// Exits non-zero on any difference (run it on a new robot, or under qemu).
    Check {
        /// Model file (default: the model shipped with the repository).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Batch-of-one calls timed.
        #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..=100_000))]
        calls: u32,
    },
}

#[derive(Args, Debug, Clone)]
struct DeviceArgs {
    /// Inference device: cpu (flex) or wgpu (needs the `wgpu` cargo feature and a GPU driver).
    #[arg(long, default_value = "cpu")]
    device: String,
}

impl DeviceArgs {
    fn device(&self) -> Result<burn::tensor::Device> {
        match self.device.as_str() {
            "cpu" => Ok(cpu()),
            #[cfg(feature = "wgpu")]
            "wgpu" => Ok(burn::tensor::Device::wgpu(
                burn::tensor::DeviceKind::DefaultDevice,
            )),
            #[cfg(not(feature = "wgpu"))]
            "wgpu" => bail!("this build has no GPU backend: rebuild with `--features wgpu`"),
            other => bail!("unknown device {other:?} (cpu or wgpu)"),
        }
    }
}

fn main() {
    wakeline_common::run_main("wakeline-estimator", async {
        let cli = Cli::parse();
        match cli.cmd {
            Cmd::Run {
                model,
                node,
                key,
                max_batch,
                every,
                follow,
                no_follow,
                trust,
                model_state,
                max_model_bytes,
                pool,
                weight,
                pool_warmup,
                device,
                zenoh,
            } => {
                // Every local argument before the network.
                if max_batch == 0 {
                    bail!("--max-batch must be at least 1");
                }
                if every == 0 {
                    bail!("--every must be at least 1");
                }
                wakeline_common::validate_key_expr("--key", &key)?;
                let mut cfg = EstimatorConfig::new(RobotId::new(&node).context("--node")?);
                if let Some(name) = pool {
                    let w = weight * f64::from(wakeline_estimator::pool::UNIT_WEIGHT);
                    if !w.is_finite() || w < 1.0 || w > f64::from(wakeline_schema::keys::MAX_WEIGHT)
                    {
                        bail!(
                            "--weight must be between 0.001 and {}",
                            wakeline_schema::keys::MAX_WEIGHT
                                / wakeline_estimator::pool::UNIT_WEIGHT
                        );
                    }
                    let weight = w.round() as u32;
                    wakeline_schema::keys::pool_member(&name, &node, weight).context("--pool")?;
                    let warmup = match pool_warmup {
                        Some(s) if s.is_finite() && (0.0..=600.0).contains(&s) => {
                            Some(std::time::Duration::from_secs_f64(s))
                        }
                        Some(s) => bail!("--pool-warmup {s}: give 0 to 600 seconds"),
                        None => None,
                    };
                    cfg.pool = Some(service::PoolConfig {
                        name,
                        weight,
                        warmup,
                    });
                }
                let device = device.device()?;
                let trust = if trust.is_empty() {
                    None
                } else {
                    let t = wakeline_trust::TrustSet::read(&trust).context("--trust")?;
                    tracing::info!(keys = ?t.names(), "loading only models signed by these keys");
                    Some(t)
                };
                let model = load_model(model.as_deref(), trust.as_ref(), &device)?;
                cfg.trust = trust;
                cfg.model_state =
                    model_state.or_else(|| wakeline_estimator::gate::default_state_path(&node));
                if let Some(p) = &cfg.model_state {
                    tracing::info!(state = %p.display(), "model releases run are kept here");
                }
                cfg.max_model_bytes = max_model_bytes;
                cfg.key = key;
                cfg.max_batch = max_batch;
                cfg.every = every;
                cfg.follow = if no_follow {
                    None
                } else {
                    Some(follow.unwrap_or_else(|| model.header.name.clone()))
                };
                if let Some(name) = &cfg.follow {
                    wakeline_schema::keys::model(name).context("--follow")?;
                }
                let session = zenoh.open().await?;
                let shutdown = wakeline_common::Shutdown::on_signal();
                let report = service::run(cfg, model, device, &session, shutdown).await?;
                tracing::info!(?report, "estimator stopped");
                wakeline_common::close(session).await
            }
            Cmd::Inspect { model } => inspect(model.as_deref()),
            Cmd::Check { model, calls } => check(model.as_deref(), calls as usize),
        }
    });
}

/// What a model path means in an error.
fn which(path: Option<&Path>) -> String {
    path.map_or("the shipped model".into(), |p| {
        format!("model {}", p.display())
    })
}

/// Loads the start-up model. With a trust set a model file must be signed by one of its keys;
/// the model built into the binary is trusted as the binary is.
fn load_model(
    path: Option<&Path>,
    trust: Option<&wakeline_trust::TrustSet>,
    device: &burn::tensor::Device,
) -> Result<LoadedModel> {
    let rec = modelfile::record_at(path).with_context(|| which(path))?;
    let trust = trust.filter(|_| path.is_some());
    let admitted =
        modelfile::admit(AnyModelRecord::V2(rec), trust, device).with_context(|| which(path))?;
    if let Some(signer) = &admitted.signer {
        tracing::info!(signer, "start-up model signed by a trusted key");
    }
    let m = admitted.model;
    tracing::info!(model = %m.id(), sl = m.cfg().sl, data = %m.meta.data, "model loaded");
    Ok(m)
}

fn check(path: Option<&Path>, calls: usize) -> Result<()> {
    let c = wakeline_model::kernels::check_this_cpu()
        .map_err(anyhow::Error::msg)
        .context("this CPU's vector paths differ from the scalar code")?;
    println!(
        "lstm step: {} path, {} values equal to the scalar path bit for bit",
        c.path, c.lstm_values
    );
    if c.product_values > 0 {
        println!(
            "rows kernel: avx512 path, {} values equal to the avx2 path bit for bit",
            c.product_values
        );
    }
    println!(
        "rows kernel: largest relative error {:.1e} against the definition",
        c.product_rel_err
    );
    let rec = modelfile::record_at(path).with_context(|| which(path))?;
    let dev = cpu();
    let m = modelfile::load(rec, &dev).with_context(|| which(path))?;
    let cfg = m.cfg();
    let per = cfg.channels * cfg.sl;
    // Windows on the normalised scale (uniform on ±1.7: zero mean, unit spread) of a fixed
    // stream, in batch sizes through every path of the engine: one window, halves, blocks of
    // every height.
    let mut rng = wakeline_model::kernels::DropoutRng::new(0x5eed);
    let mut value = move || (rng.uniform() - 0.5) * 3.4;
    let mut worst = 0.0f32;
    for b in [1, 2, 7, 40] {
        let x: Vec<f32> = (0..b * per).map(|_| value()).collect();
        let fused = m.engine.predict(&x);
        let burn = wakeline_model::model::predict_burn(&m.net, &x, cfg, &dev);
        if fused.len() != b || burn.len() != b {
            bail!(
                "batch {b}: the fused engine gave {} predictions and burn {}",
                fused.len(),
                burn.len()
            );
        }
        for (f, r) in fused.iter().zip(&burn) {
            let d = std::iter::once((f.x_norm - r.x_norm).abs())
                .chain(
                    f.speed_probs
                        .iter()
                        .zip(&r.speed_probs)
                        .map(|(a, b)| (a - b).abs()),
                )
                .chain(
                    f.direction_probs
                        .iter()
                        .zip(&r.direction_probs)
                        .map(|(a, b)| (a - b).abs()),
                )
                .fold(0.0f32, f32::max);
            if d.is_nan() || d > 1e-4 {
                bail!(
                    "the fused engine differs from burn by {d:e} at batch {b} on model {}",
                    m.id()
                );
            }
            worst = worst.max(d);
        }
    }
    println!(
        "fused engine against burn on model {}: largest difference {worst:.1e} over batches of 1, 2, 7 and 40",
        m.id()
    );
    let x: Vec<f32> = (0..per).map(|_| value()).collect();
    let mut us: Vec<f64> = (0..calls + 10)
        .map(|_| {
            let t = std::time::Instant::now();
            let _ = m.engine.predict(&x);
            t.elapsed().as_secs_f64() * 1e6
        })
        .skip(10)
        .collect();
    us.sort_by(f64::total_cmp);
    println!(
        "batch of one: p50 {:.0} µs, p99 {:.0} µs over {calls} calls ({} threads)",
        us[us.len() / 2],
        us[(us.len() - 1) * 99 / 100],
        rayon::current_num_threads()
    );
    Ok(())
}

fn inspect(path: Option<&Path>) -> Result<()> {
    let rec = modelfile::record_at(path).with_context(|| which(path))?;
    let weights = rec.weights.len();
    let signed = if rec.signature.is_empty() {
        "unsigned".to_owned()
    } else {
        format!(
            "signed by key {}",
            wakeline_trust::fingerprint(&rec.signer_key)
        )
    };
    let m = modelfile::load(rec, &cpu()).with_context(|| which(path))?;
    let h = &m.header;
    println!("model {} (name {}), {signed}", h.model_id, h.name);
    println!(
        "  created {} ms after the Unix epoch; {weights} bytes of weights",
        h.created_unix_ms
    );
    let c = m.cfg();
    println!(
        "  input: {} channels x sl {} samples; {} speed classes {:?} mm/min, directions {:?}, x clip ±{} mm",
        h.channels, h.sl, c.speed_classes, h.labels.speed_classes_mm_min, h.labels.direction_classes, h.labels.x_clip_mm
    );
    println!("  architecture: {}", serde_json::to_string(c)?);
    println!(
        "  normalisation: mean {:?} Pa, std {:?} Pa, then per window: {:?}",
        m.norm.mean, m.norm.std, m.norm.window
    );
    println!("  trained on: {}", m.meta.data);
    println!("  input stage: {}", m.meta.input.describe());
    println!("  per-pass stage: {}", serde_json::to_string(&m.meta.pass)?);
    if let Some(t) = &m.meta.train {
        println!("  recipe: {}", serde_json::to_string(t)?);
    }
    if let (Some(v), Some(e)) = (&m.meta.val, m.meta.best_epoch) {
        println!("  validation (best epoch {e}): {}", v.line());
    }
    Ok(())
}
