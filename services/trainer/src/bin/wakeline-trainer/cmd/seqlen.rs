//! `seqlen`: the CNN-BiLSTM at several window lengths.

use wakeline_trainer::report::svg;
use wakeline_trainer::score::experiment::RunResult;
use wakeline_trainer::score::full::{FullSpec, NetKind};

use super::study::{Data, Row, StudyArgs};

/// Sequence-length study: the CNN-BiLSTM at sl ∈ {32, 48, 64, 80}; markdown report + SVG.
#[derive(clap::Args, Debug)]
pub struct Seqlen {
    #[arg(long, value_delimiter = ',', default_value = "32,48,64,80")]
    sls: Vec<usize>,
    #[command(flatten)]
    study: StudyArgs,
}

impl Seqlen {
    pub fn run(self) -> anyhow::Result<()> {
        let (study, sls) = (&self.study, self.sls.as_slice());
        // The same name as the baselines' CNN-BiLSTM: sl 64 is trained once for both.
        let specs: Vec<Vec<FullSpec>> = sls
            .iter()
            .map(|&sl| {
                study
                    .seeds
                    .iter()
                    .map(|&seed| {
                        study.spec(&format!("cnn-bilstm-sl{sl}"), NetKind::CnnBilstm, sl, seed)
                    })
                    .collect()
            })
            .collect();
        study.farm(&specs.concat())?;
        let mut rows: Vec<Row> = Vec::new();
        for (&sl, specs) in sls.iter().zip(&specs) {
            let mut data: Data = None;
            let mut rs = Vec::new();
            for s in specs {
                rs.push(study.run(s, &mut data)?);
            }
            rows.push((format!("sl = {sl}"), rs));
        }
        let mean = |rs: &[RunResult], f: &dyn Fn(&RunResult) -> f64| {
            rs.iter().map(f).sum::<f64>() / rs.len().max(1) as f64
        };
        let series = |name: &str, f: &dyn Fn(&RunResult) -> f64| -> svg::Series {
            (
                name.to_owned(),
                sls.iter()
                    .zip(&rows)
                    .map(|(&sl, (_, rs))| (sl as f64, mean(rs, f)))
                    .collect(),
            )
        };
        let svg = svg::line_chart(
            &format!(
                "Sequence length, y = {} mm (test round trips, single window)",
                study.y
            ),
            "sl (samples)",
            "metric",
            &[
                series("RMSE x̂", &|r| r.test.single.rmse),
                series("ACC₁ speed", &|r| r.test.single.acc_speed),
                series("ACC₂ direction", &|r| r.test.single.acc_dir),
                series("ACC₂ fresh trials", &|r| {
                    r.fresh.as_ref().map_or(f64::NAN, |f| f.single.acc_dir)
                }),
            ],
        );
        std::fs::create_dir_all(&study.out)?;
        let svg_name = format!("seqlen-y{}.svg", study.y);
        std::fs::write(study.out.join(&svg_name), svg)?;
        let report = format!(
            "{}{}\n![sequence length]({svg_name})\n",
            study.header("Sequence length"),
            StudyArgs::table(&rows)
        );
        let path = study.out.join(format!("seqlen-y{}.md", study.y));
        std::fs::write(&path, &report)?;
        println!("{report}\nreport: {}", path.display());
        Ok(())
    }
}
