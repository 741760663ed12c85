//! The fused engine against burn's own autodiff: outputs, losses, every parameter's gradient,
//! the running statistics and Adam updates, to 1e-5.

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};

use super::*;
use crate::model::{losses, predict_burn, Targets};

fn cfg() -> ModelConfig {
    let mut c = ModelConfig::reference(3, 32, 5, 2);
    c.conv = vec![8, 16];
    c.hidden = 12;
    c.trunk = 10;
    c.dropout = 0.0; // burn's dropout mask cannot be reproduced; tested on its own below
    c
}

fn batch(b: usize, cfg: &ModelConfig, seed: u64) -> (Vec<f32>, Vec<Label>) {
    let mut rng = DropoutRng::new(seed);
    let x = (0..b * cfg.channels * cfg.sl)
        .map(|_| 3.0 * (rng.uniform() - 0.5))
        .collect();
    let labels = (0..b)
        .map(|i| Label {
            x_norm: 2.0 * rng.uniform() - 1.0,
            speed: (i % cfg.speed_classes) as u8,
            dir: ((i / 3) % cfg.direction_classes) as u8,
            pass: 0,
            in_range: true,
            motion: true,
        })
        .collect();
    (x, labels)
}

fn close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let worst = got
        .iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= tol, "{what}: max |Δ| {worst:e} > {tol:e}");
}

/// The flat gradient of a burn module, laid out as the engine lays out its parameters.
fn burn_grads(net: &WakeNet, grads: &burn::tensor::Gradients, lay: &Layout) -> Vec<f32> {
    let mut g = vec![0.0; lay.total];
    let mut put = |s: Span, t: Option<Vec<f32>>| {
        let v = t.expect("every parameter has a gradient");
        g[s.range()].copy_from_slice(&v);
    };
    let gr = |p: &Param<Tensor<1>>| p.val().grad(grads).map(to_vec);
    for (j, blk) in net.blocks.iter().enumerate() {
        put(lay.conv_w[j], blk.conv.weight.val().grad(grads).map(to_vec));
        put(lay.conv_b[j], blk.conv.bias.as_ref().and_then(gr));
        put(lay.bn_g[j], gr(&blk.bn.gamma));
        put(lay.bn_b[j], gr(&blk.bn.beta));
    }
    put(lay.wi, net.lstm.input.val().grad(grads).map(to_vec));
    put(lay.lb, net.lstm.bias.val().grad(grads).map(to_vec));
    put(lay.wr, net.lstm.recurrent.val().grad(grads).map(to_vec));
    for (lin, ws, bs) in [
        (&net.trunk, lay.tw, lay.tb),
        (&net.head_x, lay.xw, lay.xb),
        (&net.head_speed, lay.sw, lay.sb),
        (&net.head_dir, lay.dw, lay.db),
    ]
    .into_iter()
    .chain(net.head_in.as_ref().map(|h| (h, lay.iw, lay.ib)))
    {
        put(ws, lin.weight.val().grad(grads).map(to_vec));
        put(bs, lin.bias.as_ref().and_then(gr));
    }
    g
}

fn burn_input(x: &[f32], b: usize, cfg: &ModelConfig, dev: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(x.to_vec(), [b, cfg.channels, cfg.sl]), dev)
}

#[test]
fn weights_survive_the_round_trip_through_burn() {
    for cfg in [cfg(), cfg().with_in_range_head()] {
        let dev = Device::flex();
        let net = crate::seeded::<WakeNet>(&cfg, &dev, 3);
        let e = FusedNet::from_net(&net, &cfg);
        let back = FusedNet::from_net(&e.to_net(&dev), &cfg);
        assert_eq!(e.w, back.w);
        assert_eq!(e.running, back.running);
        // burn counts the BatchNorm running statistics among a module's parameters.
        let running: usize = cfg.conv.iter().map(|c| 2 * c).sum();
        assert_eq!(e.num_params() + running, net.num_params());
    }
}

#[test]
fn inference_matches_burn() {
    inference_of(&cfg());
}

#[test]
fn inference_of_the_in_range_head_matches_burn() {
    inference_of(&cfg().with_in_range_head());
}

fn inference_of(cfg: &ModelConfig) {
    let dev = Device::flex().autodiff();
    let mut net = crate::seeded::<WakeNet>(cfg, &dev, 5);
    // One training-mode pass so the running statistics are not the initial 0 / 1.
    let (x, _) = batch(16, cfg, 1);
    let _ = net.forward(burn_input(&x, 16, cfg, &dev));
    net = net.clone();
    let valid = net.valid();
    // On one thread, and on two (a batch split in halves, a single window's two LSTM
    // directions on two threads). Each size twice in a row on other windows: the second pass
    // runs on the first one's buffers, stale values and all.
    for threads in [1, 2] {
        let e = FusedNet::from_net(&valid, cfg).with_threads(threads);
        for (k, b) in [1, 7, 7, 40, 40, 1, 2, 3].into_iter().enumerate() {
            let (x, _) = batch(b, cfg, 10 + k as u64);
            let want = predict_burn(&valid, &x, cfg, &Device::flex());
            let got = e.predict(&x);
            assert_eq!(got.len(), b);
            for (g, w) in got.iter().zip(&want) {
                close("x̂", &[g.x_norm], &[w.x_norm], 1e-5);
                close("speed", &g.speed_probs, &w.speed_probs, 1e-5);
                close("direction", &g.direction_probs, &w.direction_probs, 1e-5);
                assert_eq!(g.in_range.is_some(), cfg.in_range_head);
                assert_eq!(w.in_range.is_some(), cfg.in_range_head);
                if let (Some(gi), Some(wi)) = (g.in_range, w.in_range) {
                    close("in range", &[gi], &[wi], 1e-5);
                }
            }
        }
    }
}

#[test]
fn training_loss_and_gradients_match_burn() {
    loss_and_gradients_match_burn(&cfg(), &|_, _| {});
}

/// With the in-range head and a third of the windows beyond the range: those train the head
/// alone (burn's masked losses, `crate::model::losses`, against the engine's).
#[test]
fn the_in_range_head_and_windows_beyond_the_range_match_burn() {
    let cfg = cfg().with_in_range_head();
    let lay = Layout::new(&cfg);
    let without = ModelConfig {
        in_range_head: false,
        ..cfg.clone()
    };
    assert_eq!(lay.total, Layout::new(&without).total + cfg.trunk + 1);
    loss_and_gradients_match_burn(&cfg, &|i, l| l.in_range = i % 3 != 1);
}

/// A batch mixing sweep windows, windows of a closed-loop column (no known motion: x̂ and the
/// in-range head learn from them, the speed and direction heads do not) and windows beyond the
/// range. Then a batch of column windows alone: both cross-entropies and every gradient of the
/// speed and direction heads are zero, and x̂ still learns.
#[test]
fn windows_without_a_known_motion_train_x_alone_as_burn_does() {
    let cfg = cfg().with_in_range_head();
    loss_and_gradients_match_burn(&cfg, &|i, l| {
        l.motion = i % 4 != 2;
        l.in_range = i % 5 != 3;
    });
    let dev = Device::flex().autodiff();
    let e = FusedNet::from_net(&crate::seeded::<WakeNet>(&cfg, &dev, 8).valid(), &cfg);
    let (x, mut labels) = batch(16, &cfg, 3);
    for l in &mut labels {
        l.motion = false;
    }
    let (loss, s) = e.loss_and_grad(&x, &labels, [1.0; 3], None, Scratch::default());
    assert_eq!((loss.ce_speed, loss.ce_dir), (0.0, 0.0));
    assert!(loss.mse > 0.0);
    for span in [e.lay.sw, e.lay.sb, e.lay.dw, e.lay.db] {
        assert!(s.g[span.range()].iter().all(|&v| v == 0.0));
    }
    assert!(s.g[e.lay.xw.range()].iter().any(|v| v.abs() > 1e-6));
}

fn loss_and_gradients_match_burn(cfg: &ModelConfig, mark: &dyn Fn(usize, &mut Label)) {
    let dev = Device::flex().autodiff();
    let net = crate::seeded::<WakeNet>(cfg, &dev, 7);
    let e = FusedNet::from_net(&net.valid(), cfg);
    let b = 24;
    let (x, mut labels) = batch(b, cfg, 2);
    for (i, l) in labels.iter_mut().enumerate() {
        mark(i, l);
    }
    let lambda = [1.5, 1.0, 0.7];
    let out = net.forward(burn_input(&x, b, cfg, &dev));
    let l = losses(&out, &Targets::new(&labels, 5, 2, &dev), lambda);
    let want_loss = [
        to_vec(l.total.clone().detach())[0],
        to_vec(l.mse.clone().detach())[0],
        to_vec(l.ce_speed.clone().detach())[0],
        to_vec(l.ce_dir.clone().detach())[0],
        to_vec(l.bce_in.clone().detach())[0],
    ];
    let grads = l.total.backward();
    let want = burn_grads(&net, &grads, &e.lay);
    let (loss, s) = e.loss_and_grad(&x, &labels, lambda, None, Scratch::default());
    let got = s.g;
    close(
        "losses",
        &[
            loss.total,
            loss.mse,
            loss.ce_speed,
            loss.ce_dir,
            loss.bce_in,
        ],
        &want_loss,
        1e-5,
    );
    assert_eq!(loss.bce_in > 0.0, cfg.in_range_head);
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert!(scale > 1e-3, "the gradient is not trivially zero ({scale})");
    for (n, s) in named(&e.lay) {
        close(&n, &got[s.range()], &want[s.range()], 1e-5);
    }
    if cfg.in_range_head {
        let head = &got[e.lay.iw.range()];
        assert!(
            head.iter().any(|v| v.abs() > 1e-4),
            "the head learns: {head:?}"
        );
    }
}

/// Every parameter tensor by name.
fn named(lay: &Layout) -> Vec<(String, Span)> {
    let mut named: Vec<(String, Span)> = Vec::new();
    for j in 0..lay.conv_w.len() {
        named.push((format!("conv{j}.weight"), lay.conv_w[j]));
        named.push((format!("conv{j}.bias"), lay.conv_b[j]));
        named.push((format!("bn{j}.gamma"), lay.bn_g[j]));
        named.push((format!("bn{j}.beta"), lay.bn_b[j]));
    }
    for (n, s) in [
        ("lstm.input", lay.wi),
        ("lstm.bias", lay.lb),
        ("lstm.recurrent", lay.wr),
        ("trunk.weight", lay.tw),
        ("trunk.bias", lay.tb),
        ("head_x.weight", lay.xw),
        ("head_x.bias", lay.xb),
        ("head_speed.weight", lay.sw),
        ("head_speed.bias", lay.sb),
        ("head_dir.weight", lay.dw),
        ("head_dir.bias", lay.db),
        ("head_in.weight", lay.iw),
        ("head_in.bias", lay.ib),
    ] {
        named.push((n.to_owned(), s));
    }
    named
}

#[test]
fn training_steps_match_burn_with_adam_and_running_statistics() {
    let cfg = cfg();
    let dev = Device::flex().autodiff();
    let mut net = crate::seeded::<WakeNet>(&cfg, &dev, 11);
    let mut e = FusedNet::from_net(&net.valid(), &cfg);
    let mut optim = AdamConfig::new().with_epsilon(1e-8).init();
    let mut adam = e.adam(1e-8);
    let mut rng = DropoutRng::new(0);
    let lambda = [1.0, 1.0, 1.0];
    let lr = 1e-3;
    for step in 0..4 {
        let (x, labels) = batch(20, &cfg, 100 + step);
        let out = net.forward(burn_input(&x, 20, &cfg, &dev));
        let l = losses(&out, &Targets::new(&labels, 5, 2, &dev), lambda);
        let grads = GradientsParams::from_grads(l.total.backward(), &net);
        net = optim.step(lr, net, grads);
        e.train_step(&x, &labels, lambda, lr, &mut adam, &mut rng);
    }
    let burned = FusedNet::from_net(&net.valid(), &cfg);
    for (name, s) in named(&e.lay) {
        if name.starts_with("conv") && name.ends_with("bias") {
            // A bias before BatchNorm has no effect on the output: its true gradient is 0 and
            // both gradients are rounding noise (≈ 1e-9), which Adam scales up to steps of
            // ≈ lr in either direction. Only its size is comparable.
            let worst = e.w[s.range()]
                .iter()
                .zip(&burned.w[s.range()])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst <= 8.0 * lr as f32, "{name}: {worst}");
            continue;
        }
        close(
            &format!("{name} after 4 Adam steps"),
            &e.w[s.range()],
            &burned.w[s.range()],
            1e-5,
        );
    }
    for (j, (ours, theirs)) in e.running.iter().zip(&burned.running).enumerate() {
        // The running mean carries the conv bias (see above); the variance does not.
        close(
            &format!("running mean {j}"),
            &ours.0,
            &theirs.0,
            8.0 * lr as f32,
        );
        close(&format!("running var {j}"), &ours.1, &theirs.1, 1e-5);
    }
}

#[test]
fn dropout_drops_at_its_rate_and_rescales() {
    let mut c = cfg();
    c.dropout = 0.25;
    let dev = Device::flex();
    let e = FusedNet::from_net(&crate::seeded::<WakeNet>(&c, &dev, 13), &c);
    let (x, _) = batch(64, &c, 4);
    let mut rng = DropoutRng::new(9);
    let tape = e.forward(&x, 64, Some(&mut rng), Tape::default(), 2);
    let dropped = tape.mask.iter().filter(|m| **m == 0.0).count() as f64;
    let rate = dropped / tape.mask.len() as f64;
    assert!((rate - 0.25).abs() < 0.05, "drop rate {rate}");
    assert!(tape
        .mask
        .iter()
        .all(|m| *m == 0.0 || (*m - 1.0 / 0.75).abs() < 1e-6));
    // Without a generator nothing drops.
    let tape = e.forward(&x, 64, None, tape, 2);
    assert!(tape.mask.iter().all(|m| *m == 1.0));
}

#[test]
fn training_is_deterministic_under_a_seed() {
    let mut c = cfg();
    c.dropout = 0.2;
    let run = || {
        let dev = Device::flex();
        let mut e = FusedNet::from_net(&crate::seeded::<WakeNet>(&c, &dev, 21), &c);
        let mut adam = e.adam(1e-8);
        let mut rng = DropoutRng::new(5);
        for s in 0..3 {
            let (x, labels) = batch(64, &c, s);
            e.train_step(&x, &labels, [1.0; 3], 1e-3, &mut adam, &mut rng);
        }
        e
    };
    let (a, b) = (run(), run());
    assert_eq!(a.w, b.w);
    assert_eq!(a.running, b.running);
}

#[test]
fn an_average_of_weights_mixes_every_weight_and_statistic_by_its_decay() {
    let c = cfg();
    let dev = Device::flex();
    let start = FusedNet::from_net(&crate::seeded::<WakeNet>(&c, &dev, 21), &c);
    let mut now = start.clone();
    let mut adam = now.adam(1e-8);
    let mut rng = DropoutRng::new(5);
    let (x, labels) = batch(64, &c, 0);
    now.train_step(&x, &labels, [1.0; 3], 1e-3, &mut adam, &mut rng);
    assert_ne!(now.running, start.running, "a step moves the statistics");
    let mut avg = start.clone();
    avg.average_toward(&now, 0.75).expect("one configuration");
    let mixed = |a: f32, b: f32| 0.75 * a + 0.25 * b;
    for ((got, a), b) in avg.w.iter().zip(&start.w).zip(&now.w) {
        assert_eq!(*got, mixed(*a, *b));
    }
    for (((gm, gv), (am, av)), (bm, bv)) in avg.running.iter().zip(&start.running).zip(&now.running)
    {
        for k in 0..gm.len() {
            assert_eq!((gm[k], gv[k]), (mixed(am[k], bm[k]), mixed(av[k], bv[k])));
        }
    }
    // Decay 0 is the network now; 1 leaves the average alone.
    let mut zero = start.clone();
    zero.average_toward(&now, 0.0).expect("decay 0");
    assert_eq!((zero.w, zero.running), (now.w.clone(), now.running.clone()));
    let mut one = start.clone();
    one.average_toward(&now, 1.0).expect("decay 1");
    assert_eq!(one, start);
    // Another configuration, or a decay outside [0, 1], is refused and changes nothing.
    let mut other_cfg = c.clone();
    other_cfg.hidden = 8;
    let other = FusedNet::from_net(&crate::seeded::<WakeNet>(&other_cfg, &dev, 21), &other_cfg);
    let mut kept = start.clone();
    assert!(kept.average_toward(&other, 0.5).is_err());
    assert!(kept.average_toward(&now, 1.5).is_err());
    assert!(kept.average_toward(&now, f32::NAN).is_err());
    assert_eq!(kept, start);
}

#[test]
fn the_reference_size_matches_burn_too() {
    // The shipped architecture (conv 32, 64; hidden 64), a batch on both threads.
    let mut c = ModelConfig::reference(3, 64, 5, 2);
    c.dropout = 0.0;
    let dev = Device::flex().autodiff();
    let net = crate::seeded::<WakeNet>(&c, &dev, 17);
    let e = FusedNet::from_net(&net.valid(), &c);
    let b = 32;
    let (x, labels) = batch(b, &c, 3);
    let out = net.forward(burn_input(&x, b, &c, &dev));
    let l = losses(&out, &Targets::new(&labels, 5, 2, &dev), [1.0; 3]);
    let grads = l.total.backward();
    let want = burn_grads(&net, &grads, &e.lay);
    let (_, s) = e.loss_and_grad(&x, &labels, [1.0; 3], None, Scratch::default());
    let got = s.g;
    close("gradients (reference size)", &got, &want, 1e-5);
}

#[test]
fn the_exponential_and_its_activations_are_accurate() {
    let mut worst = (0.0f32, 0.0f32, 0.0f32);
    for i in -80_000..=80_000 {
        let x = i as f32 * 1e-3;
        let rel = ((exp(x) - x.exp()) / x.exp()).abs();
        worst.0 = worst.0.max(rel);
        worst.1 = worst.1.max((tanh(x) - x.tanh()).abs());
        worst.2 = worst.2.max((sigmoid(x) - 1.0 / (1.0 + (-x).exp())).abs());
    }
    assert!(worst.0 < 3e-7, "exp relative error {}", worst.0);
    assert!(worst.1 < 3e-7, "tanh absolute error {}", worst.1);
    assert!(worst.2 < 2e-7, "sigmoid absolute error {}", worst.2);
    assert_eq!(exp(-1000.0), (-87f32).exp().max(exp(-87.0)));
    assert!(exp(1000.0).is_finite() && tanh(1000.0) == 1.0 && tanh(-1000.0) == -1.0);
}

#[test]
fn this_cpus_vector_paths_compute_what_the_scalar_code_does() {
    // On x86-64 with AVX2 (or AVX-512) the LSTM step's vector build against its scalar build,
    // bit for bit (on aarch64 the NEON intrinsics, which `wakeline-estimator check` runs under qemu), and
    // the rows kernel against the definition.
    let c = check_this_cpu().expect("the vector paths agree with the scalar one");
    assert_eq!(c.lstm_values, 97 * 64 * 7, "{c:?}");
    assert!(c.product_rel_err < 1e-6, "{c:?}");
    // With AVX-512, the rows kernel's products on it against the AVX2 path's, bit for bit.
    let products = (1..=17).map(|r| r * 256).sum::<usize>() + 5 * 80 + 3 * 5 + 64 * 32;
    let want = if crate::kernels::isa() == crate::kernels::Isa::Avx512 {
        products
    } else {
        0
    };
    assert_eq!(c.product_values, want, "{c:?}");
}

#[test]
fn a_window_gets_the_same_bits_in_any_batch() {
    // The live estimator batches whatever arrived together and the offline chain batches a
    // trial's windows: both must say the same of every window, bit for bit, so a window's
    // prediction may not depend on the batch it is in (its size, its position in it, the split
    // into halves over two threads).
    let mut reference = ModelConfig::reference(3, 64, 5, 2);
    reference.dropout = 0.0;
    for cfg in [cfg(), reference] {
        let dev = Device::flex().autodiff();
        let net = crate::seeded::<WakeNet>(&cfg, &dev, 9);
        let (x, _) = batch(16, &cfg, 3);
        let _ = net.forward(burn_input(&x, 16, &cfg, &dev));
        let valid = net.valid();
        let per = cfg.channels * cfg.sl;
        let n = 70;
        let (all, _) = batch(n, &cfg, 4);
        for threads in [1, 2] {
            let e = FusedNet::from_net(&valid, &cfg).with_threads(threads);
            let alone: Vec<Prediction> = (0..n)
                .flat_map(|i| e.predict(&all[i * per..(i + 1) * per]))
                .collect();
            for size in [2, 3, 5, 16, 17, 33, 70] {
                let mut got = Vec::new();
                for chunk in all.chunks(size * per) {
                    got.extend(e.predict(chunk));
                }
                for (i, (g, w)) in got.iter().zip(&alone).enumerate() {
                    let bits = |p: &Prediction| {
                        std::iter::once(p.x_norm)
                            .chain(p.speed_probs.iter().copied())
                            .chain(p.direction_probs.iter().copied())
                            .map(f32::to_bits)
                            .collect::<Vec<_>>()
                    };
                    assert_eq!(
                        bits(g),
                        bits(w),
                        "hidden {}: window {i} in batches of {size} on {threads} thread(s)",
                        cfg.hidden
                    );
                }
            }
        }
    }
}
