//! The shipped model on freshly simulated trials (seeds it was not trained on), single-window,
//! fused and per pass, against floors it reaches with a margin.

use wakeline_estimate::fusion::FusionConfig;
use wakeline_model::cpu;
use wakeline_model::modelfile;
use wakeline_testbed::TestbedParams;
use wakeline_trainer::data::dataset::Dataset;
use wakeline_trainer::score::experiment::Grid;
use wakeline_trainer::score::passes;
use wakeline_trainer::score::windows::evaluate_model;

// Floors, with a margin below what the model reaches on these trials (see docs/figures.md,
// "Estimates on trials the model never saw"): about 0.1 below each accuracy and 0.03 above each
// RMSE, rounded. Measured here with paper-grid-dde61ca43161 (the in-range head, trained with an
// average of weights): single RMSE 0.0845, ACC2 0.918; fused RMSE 0.0887, ACC1 0.605, ACC2
// 0.986; per pass at the end of the pass speed 23 of 24, direction 24 of 24, direction on every
// window from 5 s into the range 1.000, at 5 s 24 of 24, x̂ RMSE inside ±100 mm 0.0685 for the
// single window, over ±120 mm 0.0952 for the single window and 0.0744 with the pass's context.
// (With paper-grid-f348d7907bfd, the model before: single 0.0955 / 0.908, fused 0.0981 / 0.638 /
// 0.991, the same pass counts, x̂ 0.0703, 0.0860 and 0.0757.)
// No floor for the single-window speed: one 1.28 s window carries little of it (0.30 on 200
// fresh trials, chance 0.20).
const SINGLE_RMSE: f64 = 0.14;
const SINGLE_ACC2: f64 = 0.85;
const FUSED_RMSE: f64 = 0.14;
const FUSED_ACC2: f64 = 0.95;
const FUSED_ACC1: f64 = 0.52;
const PASS_END_ACC1: f64 = 0.85;
const PASS_END_ACC2: f64 = 0.95;
const PASS_ACC2_AFTER_5S: f64 = 0.97;
const RMSE_INSIDE_100: f64 = 0.09;
const PASS_ACC2_AT_5S: f64 = 0.95;

/// Both cases, three of the five speeds, seeds 991 000+, through the model's own input stage.
fn fresh(m: &modelfile::LoadedModel, repetitions: u32) -> Dataset {
    let grid = Grid {
        ys: vec![250.0, 300.0],
        speeds: vec![400.0, 600.0, 800.0],
        repetitions,
        per_config: 1,
        seed: 991,
    };
    let trials = grid.simulate(&TestbedParams::default()).expect("simulates");
    Dataset::for_model(&trials, m).expect("dataset")
}

#[test]
fn the_shipped_model_meets_its_floors_on_fresh_trials() {
    let m = modelfile::shipped(&cpu()).expect("the shipped model loads");
    assert_eq!((m.cfg().sl, m.cfg().channels), (64, 3));
    let ds = fresh(&m, 1);
    let e = evaluate_model(&m, &ds, 2, &FusionConfig::default());
    eprintln!(
        "shipped model on fresh trials: single {} | fused {}",
        e.single.line(),
        e.fused.line()
    );
    assert!(e.single.rmse < SINGLE_RMSE, "single {}", e.single.line());
    assert!(e.single.acc_dir > SINGLE_ACC2, "single {}", e.single.line());
    assert!(e.fused.acc_dir > FUSED_ACC2, "fused {}", e.fused.line());
    assert!(e.fused.acc_speed > FUSED_ACC1, "fused {}", e.fused.line());
    assert!(e.fused.rmse < FUSED_RMSE, "fused {}", e.fused.line());
}

/// The per-pass stage of the shipped model on fresh trials: every pass of both cases at three
/// speeds, two round trips each (24 passes), replayed as the live estimator runs it.
#[test]
fn the_shipped_models_per_pass_estimates_meet_their_floors() {
    let m = modelfile::shipped(&cpu()).expect("the shipped model loads");
    let ds = fresh(&m, 2);
    let all: Vec<usize> = (0..ds.series.len()).collect();
    let hop = 4;
    let reps = passes::replay(&m.net, &ds, &m.norm, m.cfg(), &all, hop);
    let r = passes::score(&reps, &ds, &FusionConfig::default(), &m.meta.pass, hop);
    eprintln!("{}", r.markdown(&m.header.labels.speed_classes_mm_min));
    assert_eq!(r.passes, 24, "every pass has labelled windows");
    let end = r.checkpoints.len() - 1;
    let pass = 2; // Source::Pass
    assert!(
        r.speed[pass][end].0 >= PASS_END_ACC1,
        "speed at the end of a pass {:?}",
        r.speed[pass]
    );
    assert!(
        r.direction[pass][end].0 >= PASS_END_ACC2,
        "direction at the end {:?}",
        r.direction[pass]
    );
    assert!(
        r.direction_after_5s[pass].0 >= PASS_ACC2_AFTER_5S,
        "{:?}",
        r.direction_after_5s
    );
    assert!(
        r.direction[pass][0].0 >= PASS_ACC2_AT_5S,
        "direction 5 s into the range {:?}",
        r.direction[pass]
    );
    // At the edges of the range the pass's context must do better than the window alone.
    assert!(
        r.x_tracked.rmse_120 < r.x_single.rmse_120,
        "x̂ RMSE over ±120 mm: with the pass {} against the window {}",
        r.x_tracked.rmse_120,
        r.x_single.rmse_120
    );
    assert!(
        r.x_single.rmse_100 < RMSE_INSIDE_100,
        "x̂ RMSE inside ±100 mm {}",
        r.x_single.rmse_100
    );
}
