//! Dumps a simulated trial as CSV (t_s, x_mm, wake, model inputs) for exploration.
use wakeline_testbed::TestbedParams;
use wakeline_trainer::dataset::{InputStage, Series};
use wakeline_trainer::trial::{grid_params, Trial};
fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let y: f64 = a[1].parse()?;
    let v: f64 = a[2].parse()?;
    let seed: u64 = a[3].parse()?;
    let stage = if a.get(4).map(String::as_str) == Some("debiased") { InputStage::Debiased } else { InputStage::recommended() };
    let p = grid_params(&TestbedParams::default(), y, v, 2);
    let t = Trial::simulate(&p, seed)?;
    let s = Series::from_trial_with(&t, &wakeline_model::paper_labels(), &stage)?;
    for i in 0..s.len() {
        let c = s.channels;
        println!("{:.3},{},{},{:.2},{:.2},{:.2}", s.host_ns[i] as f64 * 1e-9, s.x_mm[i], s.wake[i] as u8, s.p[i*c], s.p[i*c+1], s.p[i*c+2]);
    }
    Ok(())
}
