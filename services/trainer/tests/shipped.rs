//! The shipped model on freshly simulated trials (seeds it was not trained on), single-window
//! and fused, against floors it reaches with a margin (figures in models/README.md).

use wakeline_model::cpu;
use wakeline_model::fusion::FusionConfig;
use wakeline_model::modelfile;
use wakeline_testbed::TestbedParams;
use wakeline_trainer::dataset::{Dataset, SplitKind};
use wakeline_trainer::eval::evaluate_fused;
use wakeline_trainer::experiment::Grid;

// Floors, with a margin below what the model reaches here (see models/README.md). The
// single-window speed accuracy on trials the model never saw is at chance, so no floor is set
// for it: the speed the model learnt on its training trials does not transfer (DESIGN.md's
// leakage, at the level of a trial's drift and turbulence; see the README).
const SINGLE_RMSE: f64 = 0.20;
const SINGLE_ACC2: f64 = 0.80;
const FUSED_RMSE: f64 = 0.20;
const FUSED_ACC2: f64 = 0.93;
const FUSED_ACC1: f64 = 0.25;

#[test]
fn the_shipped_model_meets_its_floors_on_fresh_trials() {
    let m = modelfile::shipped(&cpu()).expect("the shipped model loads");
    assert_eq!((m.cfg().sl, m.cfg().channels), (64, 3));
    // Both cases, three of the five speeds, one round trip each, seeds 991 000+.
    let grid = Grid {
        ys: vec![250.0, 300.0],
        speeds: vec![400.0, 600.0, 800.0],
        repetitions: 1,
        per_config: 1,
        seed: 991,
    };
    let trials = grid.simulate(&TestbedParams::default()).expect("simulates");
    let ds = Dataset::with_input(&trials, m.header.labels.clone(), m.cfg().sl, m.meta.input.clone()).expect("dataset");
    let windows = ds.windows(2);
    let e = evaluate_fused(
        &m.net,
        &ds,
        &m.norm,
        m.cfg(),
        SplitKind::Random,
        &windows,
        &FusionConfig::default(),
    );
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
