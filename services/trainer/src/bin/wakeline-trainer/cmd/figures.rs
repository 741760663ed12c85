//! `figures`: x̂ against x and the confusion matrices of a model on fresh trials.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use wakeline_estimate::FusionConfig;
use wakeline_trainer::report;
use wakeline_trainer::score::experiment::paper_case_with;
use wakeline_trainer::score::windows::evaluate_model;

use super::common::load_model;

/// Figures of a model on fresh trials: x̂ against x (SVG) and the confusion matrices of speed and
/// direction, single-window and fused (markdown).
#[derive(Args, Debug)]
pub struct Figures {
    /// Model file (default: the shipped model).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long, default_value_t = 250.0)]
    y: f64,
    #[arg(long, default_value_t = 1)]
    repetitions: u32,
    #[arg(long, default_value_t = 991)]
    data_seed: u64,
    #[arg(long, default_value = "docs/figures")]
    out: PathBuf,
}

impl Figures {
    pub fn run(self) -> Result<()> {
        let (y, repetitions, data_seed) = (self.y, self.repetitions, self.data_seed);
        let dev = wakeline_model::cpu();
        let m = load_model(self.model.as_deref(), &dev)?;
        let ds = paper_case_with(y, data_seed, repetitions, m.cfg().sl, m.meta.input.clone())?;
        let e = evaluate_model(&m, &ds, 1, &FusionConfig::default());
        std::fs::create_dir_all(&self.out)?;
        let svg = report::xhat_svg(
            &format!("x̂ against x, y = {y} mm, fresh trials (model {})", m.id()),
            &e.samples,
            f64::from(m.header.labels.x_clip_mm),
        );
        let svg_name = format!("xhat-vs-x-y{y}.svg");
        std::fs::write(self.out.join(&svg_name), svg)?;
        let classes: Vec<String> = m
            .header
            .labels
            .speed_classes_mm_min
            .iter()
            .map(|c| format!("{c:.0}"))
            .collect();
        let matrix = |title: &str, c: &[Vec<u64>], names: &[String]| {
            let mut t = format!(
                "**{title}** (rows: true, columns: estimated)\n\n| | {} |\n|---|{}\n",
                names.join(" | "),
                "---|".repeat(names.len())
            );
            for (i, row) in c.iter().enumerate() {
                t.push_str(&format!(
                    "| {} | {} |\n",
                    names[i],
                    row.iter()
                        .map(|v| v.to_string())
                        .collect::<Vec<_>>()
                        .join(" | ")
                ));
            }
            t
        };
        let dirs = m.header.labels.direction_classes.clone();
        let images = report::write_confusions(
            &self.out,
            "",
            y,
            "fresh trials",
            report::Confusions {
                speed: [&e.single.confusion_speed, &e.fused.confusion_speed],
                direction: [&e.single.confusion_dir, &e.fused.confusion_dir],
            },
            &classes,
            &dirs,
        )?;
        let report = format!(
        "# Model {} on fresh trials, y = {y} mm ({repetitions} round trip(s) per speed, seed {data_seed})\n\nsingle window: {}\n\nfused: {}\n\n![x̂ against x]({svg_name})\n\n{images}\n\n{}\n{}\n{}\n{}",
        m.id(),
        e.single.line(),
        e.fused.line(),
        matrix("Speed (mm/min), single window", &e.single.confusion_speed, &classes),
        matrix("Speed (mm/min), fused", &e.fused.confusion_speed, &classes),
        matrix("Direction, single window", &e.single.confusion_dir, &dirs),
        matrix("Direction, fused", &e.fused.confusion_dir, &dirs),
    );
        let path = self.out.join(format!("figures-y{y}.md"));
        std::fs::write(&path, &report)?;
        println!("{report}\nwritten: {}", path.display());
        Ok(())
    }
}
