//! Speed of the reference model (sl 64, ≈ 82k parameters) on the CPU, three ways in one
//! interleaved run: burn 0.22's flex backend with its autodiff (the path before the fused
//! engine), the fused engine (`wakeline_model::kernels`, what the trainer and the estimator run),
//! and, with `--torch PYTHON`, PyTorch running `tools/bench/torch_ref.py` (the same network,
//! batch sizes and Adam step) on the same machine in the same run.
//!
//!     tools/bench-vs-torch                  # installs torch into its own venv, then runs this
//!     cargo bench -p wakeline-model --bench model_speed -- [--torch PYTHON] [--rounds 3]
//!         [--engine burn|fused|fused-avx2]...   # only these (e.g. under `perf record`)
//!
//! On a CPU with AVX-512, `fused-avx2` is the fused engine with its own kernels held to their
//! AVX2 paths (`kernels::cap_isa`; `gemm`, which runs training's products, still picks its
//! AVX-512 kernel), and the run first checks that both paths predict the same bits.
//!
//! The statistics are torch_ref.py's, for every engine: training windows/s at batch 64 is the
//! mean over 200 timed steps (forward, loss, backward, Adam; 20 untimed first), batch-1 latency
//! the median and p99 of 500 calls (50 untimed first), batch-256 windows/s the mean over 50
//! calls (5 untimed first). Inputs are prepared before the timers start; dropout 0.2 and loss
//! weights 1, 1, 1 as in torch_ref.py. Each figure is printed as min / median / max over the
//! rounds, with the ratio of medians to PyTorch's (throughput: > 1 is faster than PyTorch;
//! latency: < 1 is faster).

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use wakeline_model::kernels::{cap_isa, isa, DropoutRng, FusedNet, Isa};
use wakeline_model::labels::Label;
use wakeline_model::model::{losses, predict_burn, to_vec, ModelConfig, Targets, WakeNet};

const B: usize = 64;
const BATCHES: usize = 50;
const TRAIN_STEPS: usize = 200;

#[derive(Debug, Default, Clone, Copy)]
struct Figures {
    train_wps: f64,
    b1_p50_us: f64,
    b1_p99_us: f64,
    b256_wps: f64,
}

/// Deterministic standard-normal inputs and uniform labels, prepared once.
struct Data {
    x: Vec<Vec<f32>>,
    labels: Vec<Vec<Label>>,
    x1: Vec<f32>,
    x256: Vec<f32>,
}

fn normal(seed: u64, n: usize) -> Vec<f32> {
    // Box–Muller over a splitmix stream.
    let mut s = seed;
    let mut next = || {
        s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = s;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let (u, v) = (next().max(1e-12), next());
            ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
        })
        .collect()
}

impl Data {
    fn new(cfg: &ModelConfig) -> Self {
        let per = cfg.channels * cfg.sl;
        let u = normal(99, BATCHES * B);
        Self {
            x: (0..BATCHES).map(|i| normal(i as u64, B * per)).collect(),
            labels: (0..BATCHES)
                .map(|i| {
                    (0..B)
                        .map(|j| Label {
                            x_norm: (u[i * B + j] * 0.5).clamp(-1.0, 1.0),
                            speed: ((i * 7 + j) % 5) as u8,
                            dir: ((i + j) % 2) as u8,
                            pass: 0,
                            in_range: true,
                            motion: true,
                        })
                        .collect()
                })
                .collect(),
            x1: normal(1000, per),
            x256: normal(1001, 256 * per),
        }
    }
}

fn median(v: &mut [f64]) -> f64 {
    pct(v, 0.5)
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).floor() as usize]
}

fn latency<F: FnMut()>(mut f: F) -> (f64, f64) {
    for _ in 0..50 {
        f();
    }
    let mut us: Vec<f64> = (0..500)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    (median(&mut us), pct(&mut us, 0.99))
}

fn throughput<F: FnMut()>(mut f: F) -> f64 {
    for _ in 0..5 {
        f();
    }
    let t = Instant::now();
    for _ in 0..50 {
        f();
    }
    50.0 * 256.0 / t.elapsed().as_secs_f64()
}

fn burn_round(cfg: &ModelConfig, d: &Data) -> Figures {
    let dev = Device::flex().autodiff();
    dev.seed(1);
    let mut model = WakeNet::new(cfg, &dev);
    let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
    let inputs: Vec<Tensor<3>> =
        d.x.iter()
            .map(|x| Tensor::from_data(TensorData::new(x.clone(), [B, cfg.channels, cfg.sl]), &dev))
            .collect();
    let tgts: Vec<_> = d
        .labels
        .iter()
        .map(|l| Targets::new(l, 5, 2, &dev))
        .collect();
    let mut step = |i: usize, model: WakeNet| {
        let out = model.forward(inputs[i % BATCHES].clone());
        let l = losses(&out, &tgts[i % BATCHES], [1.0; 3]);
        let _ = to_vec(l.total.clone().detach()); // the loss read back, as the trainer does
        let grads = GradientsParams::from_grads(l.total.backward(), &model);
        optim.step(1e-4, model, grads)
    };
    for i in 0..20 {
        model = step(i, model);
    }
    let t = Instant::now();
    for i in 0..TRAIN_STEPS {
        model = step(i, model);
    }
    let train_wps = (TRAIN_STEPS * B) as f64 / t.elapsed().as_secs_f64();
    let cpu = Device::flex();
    let net = model.valid();
    let (b1_p50_us, b1_p99_us) = latency(|| {
        let _ = predict_burn(&net, &d.x1, cfg, &cpu);
    });
    let b256_wps = throughput(|| {
        let _ = predict_burn(&net, &d.x256, cfg, &cpu);
    });
    Figures {
        train_wps,
        b1_p50_us,
        b1_p99_us,
        b256_wps,
    }
}

fn fused_round(cfg: &ModelConfig, d: &Data) -> Figures {
    let dev = Device::flex();
    dev.seed(1);
    let mut e = FusedNet::from_net(&WakeNet::new(cfg, &dev), cfg);
    let mut adam = e.adam(1e-8);
    let mut rng = DropoutRng::new(1);
    let mut step = |i: usize, e: &mut FusedNet| {
        let l = e.train_step(
            &d.x[i % BATCHES],
            &d.labels[i % BATCHES],
            [1.0; 3],
            1e-4,
            &mut adam,
            &mut rng,
        );
        assert!(l.total.is_finite());
    };
    for i in 0..20 {
        step(i, &mut e);
    }
    let t = Instant::now();
    for i in 0..TRAIN_STEPS {
        step(i, &mut e);
    }
    let train_wps = (TRAIN_STEPS * B) as f64 / t.elapsed().as_secs_f64();
    let (b1_p50_us, b1_p99_us) = latency(|| {
        let _ = e.predict(&d.x1);
    });
    let b256_wps = throughput(|| {
        let _ = e.predict(&d.x256);
    });
    Figures {
        train_wps,
        b1_p50_us,
        b1_p99_us,
        b256_wps,
    }
}

/// The fused engine's predictions on the AVX2 path and on the AVX-512 one, bit for bit, for
/// batches of 1, 7 and 256.
fn same_bits_on_both_paths(cfg: &ModelConfig, d: &Data) -> Result<(), String> {
    let dev = Device::flex();
    dev.seed(2);
    let e = FusedNet::from_net(&WakeNet::new(cfg, &dev), cfg);
    let per = cfg.channels * cfg.sl;
    for x in [&d.x1[..], &d.x256[..7 * per], &d.x256[..]] {
        cap_isa(Isa::Avx2);
        let narrow = e.predict(x);
        cap_isa(Isa::Avx512);
        let wide = e.predict(x);
        let bits = |p: &wakeline_model::model::Prediction| {
            let mut v = vec![p.x_norm.to_bits()];
            v.extend(
                p.speed_probs
                    .iter()
                    .chain(&p.direction_probs)
                    .chain(&p.in_range)
                    .map(|q| q.to_bits()),
            );
            v
        };
        if let Some(i) = (0..wide.len()).find(|&i| bits(&wide[i]) != bits(&narrow[i])) {
            return Err(format!(
                "window {i} of {}: {:?} on the avx512 path, {:?} on the avx2 path",
                wide.len(),
                wide[i],
                narrow[i]
            ));
        }
    }
    Ok(())
}

fn torch_round(python: &PathBuf, script: &PathBuf, threads: usize) -> Result<Figures, String> {
    let out = Command::new(python)
        .arg(script)
        .arg(threads.to_string())
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    if !out.status.success() {
        return Err(format!(
            "torch_ref.py failed: {}",
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or_default();
    let v: serde_json::Value =
        serde_json::from_str(line).map_err(|e| format!("torch_ref.py printed {line:?}: {e}"))?;
    let f = |k: &str| {
        v.get(k)
            .and_then(serde_json::Value::as_f64)
            .ok_or_else(|| format!("torch_ref.py gave no {k}"))
    };
    Ok(Figures {
        train_wps: f("train_windows_per_s_b64")?,
        b1_p50_us: f("infer_latency_b1_median_us")?,
        b1_p99_us: f("infer_latency_b1_p99_us")?,
        b256_wps: f("infer_windows_per_s_b256")?,
    })
}

fn mmm(v: &[f64]) -> (f64, f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    (s[0], s[s.len() / 2], s[s.len() - 1])
}

fn main() {
    let mut torch: Option<PathBuf> = None;
    let mut rounds = 3usize;
    let mut only: Vec<String> = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--torch" => torch = args.next().map(PathBuf::from),
            "--rounds" => {
                rounds = args
                    .next()
                    .and_then(|r| r.parse().ok())
                    .filter(|r| *r > 0)
                    .unwrap_or_else(|| {
                        eprintln!("--rounds takes a positive number");
                        std::process::exit(2)
                    })
            }
            "--engine" => only.extend(args.next()),
            "--bench" => {}
            other => {
                eprintln!(
                    "unknown argument {other:?}; usage: model_speed [--torch PYTHON] [--rounds N] [--engine burn|fused|fused-avx2]..."
                );
                std::process::exit(2)
            }
        }
    }
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tools/bench/torch_ref.py");
    let threads = rayon::current_num_threads();
    let mut cfg = ModelConfig::reference(3, 64, 5, 2);
    cfg.dropout = 0.2;
    let d = Data::new(&cfg);
    println!(
        "reference model ({} parameters), sl 64, {threads} threads for every engine, {rounds} interleaved rounds",
        WakeNet::new(&cfg, &Device::flex()).num_params()
    );
    let mut all: Vec<(&str, Vec<Figures>)> = vec![("burn", vec![]), ("fused", vec![])];
    if isa() == Isa::Avx512 {
        if let Err(e) = same_bits_on_both_paths(&cfg, &d) {
            eprintln!("the fused engine's avx512 and avx2 paths differ: {e}");
            std::process::exit(1)
        }
        println!(
            "fused engine: avx512f path, the same bits as its avx2 path on batches of 1, 7 and 256"
        );
        all.push(("fused-avx2", vec![]));
    } else {
        println!("fused engine: {} path", isa().name());
    }
    if !only.is_empty() {
        all.retain(|(name, _)| only.iter().any(|o| o == name));
    }
    if torch.is_some() {
        all.insert(0, ("PyTorch", vec![]));
    }
    for r in 1..=rounds {
        for (name, v) in &mut all {
            let f = match *name {
                "PyTorch" => {
                    let py = torch.as_ref().expect("torch is set");
                    match torch_round(py, &script, threads) {
                        Ok(f) => f,
                        Err(e) => {
                            eprintln!("{e}");
                            std::process::exit(1)
                        }
                    }
                }
                "burn" => burn_round(&cfg, &d),
                "fused-avx2" => {
                    cap_isa(Isa::Avx2);
                    let f = fused_round(&cfg, &d);
                    cap_isa(Isa::Avx512);
                    f
                }
                _ => fused_round(&cfg, &d),
            };
            println!(
                "round {r} {name:>7}: train b64 {:>7.0} win/s | b1 p50 {:>6.0} µs p99 {:>6.0} µs | b256 {:>7.0} win/s",
                f.train_wps, f.b1_p50_us, f.b1_p99_us, f.b256_wps
            );
            v.push(f);
        }
    }
    println!();
    println!(
        "figure (min / median / max){}",
        if torch.is_some() {
            ", ratio of medians to PyTorch"
        } else {
            ""
        }
    );
    type Pick = fn(&Figures) -> f64;
    let rows: [(&str, Pick); 4] = [
        ("training b64, win/s", |f| f.train_wps),
        ("inference b1 p50, µs", |f| f.b1_p50_us),
        ("inference b1 p99, µs", |f| f.b1_p99_us),
        ("inference b256, win/s", |f| f.b256_wps),
    ];
    for (label, pick) in rows {
        let base = torch
            .is_some()
            .then(|| mmm(&all[0].1.iter().map(pick).collect::<Vec<_>>()).1);
        let mut line = format!("{label:<22}");
        for (name, v) in &all {
            let (lo, mid, hi) = mmm(&v.iter().map(pick).collect::<Vec<_>>());
            line += &format!(" | {name} {lo:.0} / {mid:.0} / {hi:.0}");
            if let Some(b) = base.filter(|_| *name != "PyTorch") {
                line += &format!(" ({:.2}×)", mid / b);
            }
        }
        println!("{line}");
    }
}
