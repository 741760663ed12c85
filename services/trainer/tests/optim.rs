//! The optimisers on standard benchmark functions: 30 dimensions, 30 agents, 500 iterations, the
//! mean over 5 seeded runs. WOA must reach what Mirjalili & Lewis's reference code reaches.

use wakeline_trainer::fit::optim::{bench, minimize, Method, OptConfig};

fn mean_best(method: Method, f: fn(&[f64]) -> f64, bound: f64) -> f64 {
    let rs = bench::runs(method, f, bound, 5);
    for r in &rs {
        assert_eq!(r.curve.len(), 500);
        assert!(
            r.curve.windows(2).all(|w| w[1] <= w[0]),
            "the best so far never worsens"
        );
        assert!((f(&r.best) - r.best_fitness).abs() <= 1e-12 * r.best_fitness.abs().max(1.0));
    }
    rs.iter().map(|r| r.best_fitness).sum::<f64>() / rs.len() as f64
}

#[test]
fn woa_reaches_the_reference_figures() {
    let sphere = mean_best(Method::Woa, bench::sphere, 100.0);
    let rastrigin = mean_best(Method::Woa, bench::rastrigin, 5.12);
    let ackley = mean_best(Method::Woa, bench::ackley, 32.0);
    let rosenbrock = mean_best(Method::Woa, bench::rosenbrock, 30.0);
    eprintln!("WOA: sphere {sphere:.3e}, rastrigin {rastrigin:.3e}, ackley {ackley:.3e}, rosenbrock {rosenbrock:.3}");
    assert!(sphere < 1e-20, "sphere {sphere:e}");
    assert!(rastrigin < 1e-8, "rastrigin {rastrigin:e}");
    assert!(ackley < 1e-10, "ackley {ackley:e}");
    assert!(
        rosenbrock > 25.0 && rosenbrock < 29.0,
        "rosenbrock {rosenbrock}"
    );
}

/// PSO at the published budget (30-D, 30 agents, 500 iterations) reaches the PSO column of
/// Mirjalili, Mirjalili & Lewis, "Grey Wolf Optimizer", Adv. Eng. Softw. 69 (2014), Tables 5 and 6
/// (the same column the WOA paper compares against): mean ± std over 30 runs of sphere (F1)
/// 1.36e-4 ± 2.02e-4, Rosenbrock (F5) 96.7 ± 60.1, Rastrigin (F9) 46.7 ± 11.6, Ackley (F10)
/// 0.276 ± 0.509. The floors are those means plus one standard deviation; measured here over 5
/// runs: 1.47e-4, 49.0, 30.3, 1.96e-3.
#[test]
fn pso_reaches_the_published_pso_column() {
    let sphere = mean_best(Method::Pso, bench::sphere, 100.0);
    let rastrigin = mean_best(Method::Pso, bench::rastrigin, 5.12);
    let ackley = mean_best(Method::Pso, bench::ackley, 32.0);
    let rosenbrock = mean_best(Method::Pso, bench::rosenbrock, 30.0);
    eprintln!("Pso: sphere {sphere:.3e}, rastrigin {rastrigin:.3e}, ackley {ackley:.3e}, rosenbrock {rosenbrock:.3}");
    assert!(sphere < 1.36e-4 + 2.02e-4, "PSO sphere {sphere:e}");
    assert!(rastrigin < 46.7 + 11.6, "PSO rastrigin {rastrigin}");
    assert!(ackley < 0.276 + 0.509, "PSO ackley {ackley}");
    assert!(rosenbrock < 96.7 + 60.1, "PSO rosenbrock {rosenbrock}");
}

/// GA: no published column at this budget was found to check against, so the floors are this
/// implementation's measured means (5 runs: sphere 5.27, Rastrigin 45.8, Ackley 1.28, Rosenbrock
/// 942) times two. A random population's best is ≈ 6e4, 4e2, 20 and 1e7.
#[test]
fn ga_holds_its_measured_figures() {
    let sphere = mean_best(Method::Ga, bench::sphere, 100.0);
    let rastrigin = mean_best(Method::Ga, bench::rastrigin, 5.12);
    let ackley = mean_best(Method::Ga, bench::ackley, 32.0);
    let rosenbrock = mean_best(Method::Ga, bench::rosenbrock, 30.0);
    eprintln!("Ga: sphere {sphere:.3e}, rastrigin {rastrigin:.3e}, ackley {ackley:.3e}, rosenbrock {rosenbrock:.3}");
    assert!(sphere < 2.0 * 5.27, "GA sphere {sphere}");
    assert!(rastrigin < 2.0 * 45.8, "GA rastrigin {rastrigin}");
    assert!(ackley < 2.0 * 1.28, "GA ackley {ackley}");
    assert!(rosenbrock < 2.0 * 942.0, "GA rosenbrock {rosenbrock}");
}

#[test]
fn same_seed_same_result() {
    let cfg = OptConfig {
        method: Method::Woa,
        agents: 10,
        iterations: 50,
        lower: vec![-5.0; 3],
        upper: vec![5.0; 3],
        seed: 9,
    };
    let mut f = |x: &[f64]| bench::rastrigin(x);
    let a = minimize(&cfg, &mut f);
    let b = minimize(&cfg, &mut f);
    assert_eq!(a, b);
    assert_eq!(a.evaluations, 500);
}
