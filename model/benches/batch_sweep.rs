//! The fused engine's inference cost per window against the batch size (one thread unless
//! `--threads` says more): the estimator's worker batches what arrived together (25–50 windows
//! at 1 000 robots), so a small batch should cost per window what a large one does.
//!
//!     cargo bench -p wakeline-model --bench batch_sweep -- [--rounds 3] [--threads 1]
//!         [--sizes 1,25,256]   # only these batch sizes (the last is the ratios' base)
//!
//! For each batch size, the median over the rounds of each round's mean µs per window (enough
//! calls for about 1 500 windows after 5 untimed calls; the sizes interleaved within a round),
//! and its ratio to the last size's (batch 256 by default). Inputs are standard normal (the
//! house generator), prepared before the timers start. On a CPU with AVX-512 each figure is
//! given for it and for the AVX2 path as well (`kernels::cap_isa`), interleaved in each round.

use std::time::Instant;

use burn::tensor::Device;
use wakeline_model::kernels::{cap_isa, isa, FusedNet, Isa};
use wakeline_model::model::{ModelConfig, WakeNet};

const SIZES: [usize; 11] = [1, 2, 4, 8, 16, 25, 32, 50, 64, 128, 256];
const MAX: usize = 4096;

fn usage() -> ! {
    eprintln!("usage: batch_sweep [--rounds N] [--threads N] [--sizes B,B,...] (1 ≤ B ≤ {MAX})");
    std::process::exit(2)
}

fn main() {
    let (mut rounds, mut threads) = (3usize, 1usize);
    let mut sizes = SIZES.to_vec();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut num = || {
            args.next()
                .and_then(|v| v.parse::<usize>().ok())
                .filter(|&n| n > 0)
                .unwrap_or_else(|| usage())
        };
        match a.as_str() {
            "--rounds" => rounds = num(),
            "--threads" => threads = num(),
            "--sizes" => {
                sizes = args
                    .next()
                    .map(|v| {
                        v.split(',')
                            .map(|b| b.trim().parse::<usize>().ok())
                            .collect()
                    })
                    .and_then(|v: Option<Vec<usize>>| v)
                    .filter(|v| !v.is_empty() && v.iter().all(|&b| (1..=MAX).contains(&b)))
                    .unwrap_or_else(|| usage())
            }
            "--bench" => {}
            _ => usage(),
        }
    }
    let cfg = ModelConfig::reference(3, 64, 5, 2);
    let dev = Device::flex();
    dev.seed(1);
    let e = FusedNet::from_net(&WakeNet::new(&cfg, &dev), &cfg).with_threads(threads);
    let per = cfg.channels * cfg.sl;
    let mut rng = wakeline_rng::Rng::new(7);
    let x: Vec<f32> = (0..sizes.iter().max().copied().unwrap_or(1) * per)
        .map(|_| rng.normal() as f32)
        .collect();
    let paths: Vec<Isa> = if isa() == Isa::Avx512 {
        vec![Isa::Avx512, Isa::Avx2]
    } else {
        vec![isa()]
    };
    println!("reference model, fused inference, {threads} thread(s), {rounds} rounds");
    let mut us: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); sizes.len()]; paths.len()];
    for _ in 0..rounds {
        for (i, &b) in sizes.iter().enumerate() {
            let input = &x[..b * per];
            for (p, &path) in paths.iter().enumerate() {
                cap_isa(path);
                for _ in 0..5 {
                    let _ = e.predict(input);
                }
                let calls = (1500 / b).max(20);
                let t = Instant::now();
                for _ in 0..calls {
                    let _ = e.predict(input);
                }
                us[p][i].push(t.elapsed().as_secs_f64() * 1e6 / (calls * b) as f64);
            }
        }
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let last = sizes[sizes.len() - 1];
    let meds: Vec<Vec<f64>> = us
        .iter_mut()
        .map(|per_size| per_size.iter_mut().map(med).collect())
        .collect();
    print!("{:>6}", "batch");
    for path in &paths {
        print!(
            " {:>22} {:>8}",
            format!("{} µs/window", path.name()),
            format!("÷ b{last}")
        );
    }
    println!();
    for (i, b) in sizes.iter().enumerate() {
        print!("{b:>6}");
        for m in &meds {
            print!(" {:>22.1} {:>8.2}", m[i], m[i] / m[sizes.len() - 1]);
        }
        println!();
    }
}
