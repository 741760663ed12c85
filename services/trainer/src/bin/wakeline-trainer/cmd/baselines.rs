//! `baselines`: the CNN-BiLSTM beside a plain 1-D CNN and an STFT + 2-D CNN, same splits, heads
//! and budget.

use wakeline_trainer::report::svg;
use wakeline_trainer::score::experiment::{paper_case, RunResult};

use super::common::{fresh_of, Metric};
use super::study::{Row, StudyArgs};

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
        use wakeline_model::baselines::{Cnn1dNet, StftNet};
        use wakeline_model::model::WakeNet;
        let ds = paper_case(study.y, study.data_seed, study.repetitions, 64)?;
        let fresh = study.fresh(64)?;
        let mut rows: Vec<Row> = vec![
            ("CNN-BiLSTM".into(), vec![]),
            ("1-D CNN".into(), vec![]),
            ("STFT + 2-D CNN".into(), vec![]),
        ];
        for &seed in &study.seeds {
            rows[0]
                .1
                .push(study.run::<WakeNet>("cnn-bilstm-sl64", &ds, &fresh, seed)?);
            rows[1]
                .1
                .push(study.run::<Cnn1dNet>("cnn1d", &ds, &fresh, seed)?);
            rows[2]
                .1
                .push(study.run::<StftNet>("stft2d", &ds, &fresh, seed)?);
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
