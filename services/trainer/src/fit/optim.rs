//! Population optimisers behind one interface, seeded: the Whale Optimization Algorithm as in
//! Mirjalili & Lewis 2016 and their reference code, a real-coded genetic algorithm and particle
//! swarm optimisation. Each iteration hands the whole population to the evaluator at once, so
//! an evaluator can score the candidates in parallel (one training per core).

use serde::{Deserialize, Serialize};
use wakeline_rng::Rng;

/// Scores a population (lower is better).
pub trait Evaluate {
    fn evaluate(&mut self, population: &[Vec<f64>]) -> Vec<f64>;
}

/// Any function of one candidate, evaluated one after the other.
impl<F: FnMut(&[f64]) -> f64> Evaluate for F {
    fn evaluate(&mut self, population: &[Vec<f64>]) -> Vec<f64> {
        population.iter().map(|x| self(x)).collect()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    Woa,
    Ga,
    Pso,
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "woa" => Ok(Self::Woa),
            "ga" => Ok(Self::Ga),
            "pso" => Ok(Self::Pso),
            _ => Err(format!("unknown optimiser {s:?} (woa, ga or pso)")),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptConfig {
    pub method: Method,
    pub agents: usize,
    pub iterations: usize,
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    pub seed: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptResult {
    pub best: Vec<f64>,
    pub best_fitness: f64,
    /// Best fitness after each iteration (convergence curve).
    pub curve: Vec<f64>,
    pub evaluations: usize,
}

fn clip(x: &mut [f64], lo: &[f64], hi: &[f64]) {
    for ((v, l), h) in x.iter_mut().zip(lo).zip(hi) {
        *v = v.clamp(*l, *h);
    }
}

fn random_population(cfg: &OptConfig, rng: &mut Rng) -> Vec<Vec<f64>> {
    (0..cfg.agents)
        .map(|_| {
            cfg.lower
                .iter()
                .zip(&cfg.upper)
                .map(|(l, h)| l + rng.uniform() * (h - l))
                .collect()
        })
        .collect()
}

pub fn minimize(cfg: &OptConfig, eval: &mut dyn Evaluate) -> OptResult {
    assert_eq!(cfg.lower.len(), cfg.upper.len(), "bounds of equal length");
    let mut rng = Rng::fork(cfg.seed, 0x0b7);
    match cfg.method {
        Method::Woa => woa(cfg, eval, &mut rng),
        Method::Ga => ga(cfg, eval, &mut rng),
        Method::Pso => pso(cfg, eval, &mut rng),
    }
}

/// WOA, following the authors' MATLAB reference (WOA.m): a decreases linearly from 2 to 0,
/// a2 from −1 to −2 (so l ∈ [a2, 1] widens), A = 2a·r1 − a and C = 2·r2 per agent, p = 0.5
/// between the shrinking encirclement (|A| < 1 around the leader, otherwise around a random
/// agent) and the spiral with b = 1.
fn woa(cfg: &OptConfig, eval: &mut dyn Evaluate, rng: &mut Rng) -> OptResult {
    let n = cfg.lower.len();
    let mut pos = random_population(cfg, rng);
    let mut leader = vec![0.0; n];
    let mut leader_f = f64::INFINITY;
    let mut curve = Vec::with_capacity(cfg.iterations);
    let mut evaluations = 0;
    let t_max = cfg.iterations as f64;
    for t in 0..cfg.iterations {
        for x in pos.iter_mut() {
            clip(x, &cfg.lower, &cfg.upper);
        }
        let f = eval.evaluate(&pos);
        evaluations += f.len();
        for (x, fx) in pos.iter().zip(&f) {
            if *fx < leader_f {
                leader_f = *fx;
                leader.clone_from(x);
            }
        }
        let tf = t as f64;
        let a = 2.0 - tf * (2.0 / t_max);
        let a2 = -1.0 + tf * (-1.0 / t_max);
        for i in 0..pos.len() {
            let (r1, r2) = (rng.uniform(), rng.uniform());
            let big_a = 2.0 * a * r1 - a;
            let c = 2.0 * r2;
            let b = 1.0;
            let l = (a2 - 1.0) * rng.uniform() + 1.0;
            let p = rng.uniform();
            for j in 0..n {
                let xij = pos[i][j];
                pos[i][j] = if p < 0.5 {
                    if big_a.abs() >= 1.0 {
                        // As the reference: a random agent per dimension, read in place (agents
                        // already moved this iteration are seen at their new positions).
                        let k = (rng.uniform() * pos.len() as f64).floor() as usize % pos.len();
                        let x_rand = pos[k][j];
                        x_rand - big_a * (c * x_rand - xij).abs()
                    } else {
                        leader[j] - big_a * (c * leader[j] - xij).abs()
                    }
                } else {
                    let d = (leader[j] - xij).abs();
                    d * (b * l).exp() * (2.0 * std::f64::consts::PI * l).cos() + leader[j]
                };
            }
        }
        curve.push(leader_f);
    }
    OptResult {
        best: leader,
        best_fitness: leader_f,
        curve,
        evaluations,
    }
}

/// Real-coded GA: tournament selection (size 2), blend crossover (BLX-0.5, rate 0.9), Gaussian
/// mutation (rate 1/n, σ 10 % of the range, shrinking to 1 % over the run), one elite.
fn ga(cfg: &OptConfig, eval: &mut dyn Evaluate, rng: &mut Rng) -> OptResult {
    let n = cfg.lower.len();
    let mut pop = random_population(cfg, rng);
    let mut fit = eval.evaluate(&pop);
    let mut evaluations = fit.len();
    let mut curve = Vec::with_capacity(cfg.iterations);
    let best_of = |f: &[f64]| (0..f.len()).fold(0, |b, i| if f[i] < f[b] { i } else { b });
    for t in 0..cfg.iterations {
        let frac = t as f64 / cfg.iterations.max(1) as f64;
        let sigma = 0.1 - 0.09 * frac;
        let pick = |rng: &mut Rng| {
            let i = (rng.next_u64() % pop.len() as u64) as usize;
            let j = (rng.next_u64() % pop.len() as u64) as usize;
            if fit[i] < fit[j] {
                i
            } else {
                j
            }
        };
        let elite = best_of(&fit);
        let mut next = vec![pop[elite].clone()];
        while next.len() < pop.len() {
            let (pa, pb) = (pick(rng), pick(rng));
            let mut child = pop[pa].clone();
            if rng.uniform() < 0.9 {
                for j in 0..n {
                    let (x, y) = (pop[pa][j].min(pop[pb][j]), pop[pa][j].max(pop[pb][j]));
                    let d = y - x;
                    child[j] = x - 0.5 * d + rng.uniform() * 2.0 * d;
                }
            }
            for (j, v) in child.iter_mut().enumerate() {
                if rng.uniform() < 1.0 / n as f64 {
                    *v += sigma * (cfg.upper[j] - cfg.lower[j]) * rng.normal();
                }
            }
            clip(&mut child, &cfg.lower, &cfg.upper);
            next.push(child);
        }
        pop = next;
        fit = eval.evaluate(&pop);
        evaluations += fit.len();
        curve.push(fit[best_of(&fit)].min(curve.last().copied().unwrap_or(f64::INFINITY)));
    }
    let b = best_of(&fit);
    OptResult {
        best: pop[b].clone(),
        best_fitness: fit[b],
        curve,
        evaluations,
    }
}

/// PSO's velocity limit as a fraction of each dimension's range.
const PSO_VMAX_FRACTION: f64 = 0.03;

/// PSO as in the PSO column of Mirjalili's GWO and WOA comparisons: inertia decreasing linearly
/// from 0.9 to 0.2, c1 = c2 = 2, velocity clamped to ±Vmax with Vmax = 6 on the sphere's ±100,
/// i.e. 3 % of each dimension's range here (so it carries to any search box).
fn pso(cfg: &OptConfig, eval: &mut dyn Evaluate, rng: &mut Rng) -> OptResult {
    let n = cfg.lower.len();
    let vmax: Vec<f64> = cfg
        .lower
        .iter()
        .zip(&cfg.upper)
        .map(|(l, h)| PSO_VMAX_FRACTION * (h - l))
        .collect();
    let mut pos = random_population(cfg, rng);
    let mut vel = vec![vec![0.0; n]; pos.len()];
    let mut pbest = pos.clone();
    let mut pbest_f = vec![f64::INFINITY; pos.len()];
    let (mut gbest, mut gbest_f) = (pos[0].clone(), f64::INFINITY);
    let mut curve = Vec::with_capacity(cfg.iterations);
    let mut evaluations = 0;
    for t in 0..cfg.iterations {
        let f = eval.evaluate(&pos);
        evaluations += f.len();
        for i in 0..pos.len() {
            if f[i] < pbest_f[i] {
                pbest_f[i] = f[i];
                pbest[i].clone_from(&pos[i]);
            }
            if f[i] < gbest_f {
                gbest_f = f[i];
                gbest.clone_from(&pos[i]);
            }
        }
        let w = 0.9 - 0.7 * t as f64 / cfg.iterations.max(1) as f64;
        for i in 0..pos.len() {
            for j in 0..n {
                let v = w * vel[i][j]
                    + 2.0 * rng.uniform() * (pbest[i][j] - pos[i][j])
                    + 2.0 * rng.uniform() * (gbest[j] - pos[i][j]);
                vel[i][j] = v.clamp(-vmax[j], vmax[j]);
                pos[i][j] += vel[i][j];
            }
            clip(&mut pos[i], &cfg.lower, &cfg.upper);
        }
        curve.push(gbest_f);
    }
    OptResult {
        best: gbest,
        best_fitness: gbest_f,
        curve,
        evaluations,
    }
}

/// Standard benchmark functions (minimum 0 except as noted).
pub mod bench {
    use std::f64::consts::PI;

    use super::{minimize, Method, OptConfig, OptResult};

    /// A benchmark function.
    pub type BenchFn = fn(&[f64]) -> f64;

    /// The four functions with their usual bounds (±bound in every dimension).
    pub const FUNCTIONS: [(&str, BenchFn, f64); 4] = [
        ("sphere", sphere, 100.0),
        ("rastrigin", rastrigin, 5.12),
        ("ackley", ackley, 32.0),
        ("rosenbrock", rosenbrock, 30.0),
    ];

    /// The validation protocol: 30-D, 30 agents, 500 iterations, seeds 1..=runs.
    pub fn runs(method: Method, f: BenchFn, bound: f64, runs: u64) -> Vec<OptResult> {
        (1..=runs.max(1))
            .map(|seed| {
                let cfg = OptConfig {
                    method,
                    agents: 30,
                    iterations: 500,
                    lower: vec![-bound; 30],
                    upper: vec![bound; 30],
                    seed,
                };
                let mut eval = |x: &[f64]| f(x);
                minimize(&cfg, &mut eval)
            })
            .collect()
    }

    pub fn sphere(x: &[f64]) -> f64 {
        x.iter().map(|v| v * v).sum()
    }

    pub fn rastrigin(x: &[f64]) -> f64 {
        x.iter()
            .map(|v| v * v - 10.0 * (2.0 * PI * v).cos() + 10.0)
            .sum()
    }

    pub fn ackley(x: &[f64]) -> f64 {
        let n = x.len() as f64;
        let s1 = x.iter().map(|v| v * v).sum::<f64>() / n;
        let s2 = x.iter().map(|v| (2.0 * PI * v).cos()).sum::<f64>() / n;
        -20.0 * (-0.2 * s1.sqrt()).exp() - s2.exp() + 20.0 + std::f64::consts::E
    }

    pub fn rosenbrock(x: &[f64]) -> f64 {
        x.windows(2)
            .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (w[0] - 1.0).powi(2))
            .sum()
    }
}
