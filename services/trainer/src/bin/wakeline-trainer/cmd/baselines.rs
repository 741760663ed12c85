//! `baselines`: the CNN-BiLSTM beside a plain 1-D CNN and an STFT + 2-D CNN, same splits, heads
//! and budget.

use wakeline_trainer::report::svg;
use wakeline_trainer::score::experiment::RunResult;
use wakeline_trainer::score::full::{FullSpec, NetKind};

use super::common::{fresh_of, Metric};
use super::study::{Data, Row, StudyArgs};

/// Baselines beside the CNN-BiLSTM (same splits, heads and budget): a plain 1-D CNN and an
/// STFT + 2-D CNN; markdown report.
#[derive(clap::Args, Debug)]
pub struct Baselines {
    #[command(flatten)]
    study: StudyArgs,
}

impl Baselines {
    pub fn run(self) -> anyhow::Result<()> {
        let study = &self.study;
        let models = [
            ("CNN-BiLSTM", "cnn-bilstm-sl64", NetKind::CnnBilstm),
            ("1-D CNN", "cnn1d", NetKind::Cnn1d),
            ("STFT + 2-D CNN", "stft2d", NetKind::Stft2d),
        ];
        let specs: Vec<Vec<FullSpec>> = models
            .iter()
            .map(|(_, name, net)| {
                study
                    .seeds
                    .iter()
                    .map(|&seed| study.spec(name, *net, 64, seed))
                    .collect()
            })
            .collect();
        study.farm(&specs.concat())?;
        let mut data: Data = None;
        let mut rows: Vec<Row> = Vec::new();
        for ((title, _, _), specs) in models.iter().zip(&specs) {
            let mut rs = Vec::new();
            for s in specs {
                rs.push(study.run(s, &mut data)?);
            }
            rows.push(((*title).into(), rs));
        }
        let mean = |rs: &[RunResult], f: &Metric<'_>| {
            rs.iter().map(f).sum::<f64>() / rs.len().max(1) as f64
        };
        let bars: Vec<(String, Vec<f64>)> = rows
            .iter()
            .map(|(name, rs)| {
                (
                    name.clone(),
                    vec![
                        mean(rs, &|r| r.test.single.rmse),
                        mean(rs, &|r| r.test.single.acc_speed),
                        mean(rs, &|r| r.test.single.acc_dir),
                        mean(rs, &|r| fresh_of(r).single.acc_speed),
                        mean(rs, &|r| fresh_of(r).single.acc_dir),
                    ],
                )
            })
            .collect();
        let groups: Vec<String> = ["RMSE x̂", "ACC₁ v̂", "ACC₂ d̂", "ACC₁ fresh", "ACC₂ fresh"]
            .map(String::from)
            .to_vec();
        let svg_name = format!("baselines-y{}.svg", study.y);
        std::fs::write(
            study.out.join(&svg_name),
            svg::bar_chart(
                &format!(
                    "Baselines, y = {} mm, single window (mean over seeds {:?})",
                    study.y, study.seeds
                ),
                "metric",
                &groups,
                &bars,
            ),
        )?;
        let report = format!(
            "{}{}\n![baselines]({svg_name})\n",
            study.header("Baselines"),
            StudyArgs::table(&rows)
        );
        let path = study.out.join(format!("baselines-y{}.md", study.y));
        std::fs::write(&path, &report)?;
        println!("{report}\nreport: {}", path.display());
        Ok(())
    }
}
