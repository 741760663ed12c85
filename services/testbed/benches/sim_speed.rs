//! Simulation speed: simulated seconds per wall second for one reference trial on one core
//! (target ≥ 1000×). The reference trial is the paper's: y = 250 mm, 600 mm/min, 10 round trips.
//!
//!     cargo bench -p wakeline-testbed --bench sim_speed

use std::time::Instant;

use wakeline_testbed::{emulator, FaultPlan, Simulator, TestbedParams};

fn main() {
    let p = TestbedParams::default();
    let runs = 3;
    let mut physics = Vec::new();
    let mut bytes = Vec::new();
    let mut sim_s = 0.0;
    let mut frames = 0u64;
    for seed in 0..runs {
        // Physics and sensor model only.
        let mut sim = Simulator::new(p.clone(), seed).expect("valid parameters");
        let t = Instant::now();
        let mut n = 0u64;
        while sim.step().is_some() {
            n += 1;
        }
        physics.push(t.elapsed().as_secs_f64());
        sim_s = sim.timeline().end_s;
        frames = n;
        // The whole emulator: physics, firmware, frame encoding to wire bytes.
        let mut emu = emulator(p.clone(), seed, FaultPlan::default()).expect("valid parameters");
        let t = Instant::now();
        let mut total = 0usize;
        while let Some(c) = emu.next_chunk() {
            total += c.bytes.len();
        }
        bytes.push(t.elapsed().as_secs_f64());
        std::hint::black_box(total);
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (tp, tb) = (med(&mut physics), med(&mut bytes));
    println!("reference trial: y = {} mm, {} mm/min, {} round trips: {sim_s:.0} s simulated, {frames} frames", p.trial.y_mm, p.trial.speed_mm_min, p.trial.repetitions);
    println!("physics + sensor model : {tp:.3} s wall (median of {runs}) = {:.0}x real time, {:.2} us/frame", sim_s / tp, tp / frames as f64 * 1e6);
    println!("full emulator to bytes : {tb:.3} s wall (median of {runs}) = {:.0}x real time (target >= 1000x)", sim_s / tb);
}
