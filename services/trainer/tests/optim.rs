//! The optimisers on standard benchmark functions: 30 dimensions, 30 agents, 500 iterations, the
//! mean over 5 seeded runs. WOA must reach what Mirjalili & Lewis's reference code reaches.

use wakeline_trainer::optim::{bench, minimize, Method, OptConfig};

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

#[test]
fn ga_and_pso_make_real_progress() {
    for method in [Method::Ga, Method::Pso] {
        let sphere = mean_best(method, bench::sphere, 100.0);
        let rastrigin = mean_best(method, bench::rastrigin, 5.12);
        let ackley = mean_best(method, bench::ackley, 32.0);
        let rosenbrock = mean_best(method, bench::rosenbrock, 30.0);
        eprintln!("{method:?}: sphere {sphere:.3e}, rastrigin {rastrigin:.3e}, ackley {ackley:.3e}, rosenbrock {rosenbrock:.3}");
        // A random population's best is ≈ 6e4 on the sphere, ≈ 4e2 on Rastrigin, ≈ 20 on
        // Ackley and ≈ 1e7 on Rosenbrock: floors far below those.
        assert!(sphere < 10.0, "{method:?} sphere {sphere}");
        assert!(rastrigin < 150.0, "{method:?} rastrigin {rastrigin}");
        assert!(ackley < 5.0, "{method:?} ackley {ackley}");
        assert!(rosenbrock < 1e4, "{method:?} rosenbrock {rosenbrock}");
    }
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
