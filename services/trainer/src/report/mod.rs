//! One markdown report of everything an experiment profile wrote (`run-experiments` calls it
//! last): Table I by split and in the paper's own layout, the figures of the paper's results
//! section drawn from the profile's own runs (x̂ against x, confusion matrices of speed and
//! direction), the task-weight search, the baselines, the sequence-length study, the optimisers
//! on the benchmark functions and the wall time of every step.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::score::experiment::RunResult;
use anyhow::{Context, Result};

use crate::fit::optim::{bench, Method};
pub mod svg;

/// The paper grid's label clip, mm (x̂ and x are normalised by it).
const X_CLIP_MM: f64 = 120.0;

/// The sub-reports, in the order of the paper's experiments section.
const PARTS: [(&str, &str); 7] = [
    ("Task weights, y = 250 mm", "weights/report-y250.md"),
    ("Task weights, y = 300 mm", "weights/report-y300.md"),
    ("Baselines, y = 250 mm", "studies/baselines-y250.md"),
    ("Baselines, y = 300 mm", "studies/baselines-y300.md"),
    ("Sequence length, y = 250 mm", "studies/seqlen-y250.md"),
    ("Sequence length, y = 300 mm", "studies/seqlen-y300.md"),
    ("Leg-kick recordings (CSV import)", "legkick.md"),
];

/// A sub-report's text, one heading level down, its relative links made relative to `dir`.
fn embed(text: &str, sub: &Path) -> String {
    let prefix = sub
        .parent()
        .map(|p| p.display().to_string())
        .unwrap_or_default();
    let mut out = String::new();
    for line in text.lines() {
        let line = if line.starts_with('#') {
            format!("#{line}")
        } else {
            line.to_owned()
        };
        let mut rest = line.as_str();
        let mut fixed = String::new();
        while let Some(i) = rest.find("](") {
            let (head, tail) = rest.split_at(i + 2);
            fixed.push_str(head);
            let relative =
                !tail.starts_with("http") && !tail.starts_with('/') && !tail.starts_with('#');
            if relative && !prefix.is_empty() {
                fixed.push_str(&prefix);
                fixed.push('/');
            }
            rest = tail;
        }
        fixed.push_str(rest);
        out.push_str(&fixed);
        out.push('\n');
    }
    out
}

fn runs(dir: &Path, prefix: &str) -> Vec<RunResult> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(Result::ok)
                .map(|e| e.path())
                .filter(|p| {
                    p.extension().is_some_and(|x| x == "json")
                        && p.file_name()
                            .and_then(|n| n.to_str())
                            .is_some_and(|n| n.starts_with(prefix))
                })
                .collect()
        })
        .unwrap_or_default();
    files.sort();
    files
        .iter()
        .filter_map(|p| std::fs::read_to_string(p).ok())
        .filter_map(|t| serde_json::from_str(&t).ok())
        .collect()
}

fn add(into: &mut Vec<Vec<u64>>, m: &[Vec<u64>]) {
    if into.is_empty() {
        *into = m.to_vec();
        return;
    }
    for (a, b) in into.iter_mut().zip(m) {
        for (x, y) in a.iter_mut().zip(b) {
            *x += y;
        }
    }
}

/// The confusion matrices of one case, `[single window, fused]` for each head.
#[derive(Debug, Clone, Copy)]
pub struct Confusions<'a> {
    pub speed: [&'a [Vec<u64>]; 2],
    pub direction: [&'a [Vec<u64>]; 2],
}

/// Writes the four confusion matrices as `confusion-{speed,direction}-{single,fused}-y<y>.svg`
/// into `dir`, titled `<what>, y = <y> mm, <context>`; returns their markdown image links,
/// prefixed with `link_prefix` (the folder as the markdown file sees it).
pub fn write_confusions(
    dir: &Path,
    link_prefix: &str,
    y: f64,
    context: &str,
    c: Confusions<'_>,
    speeds: &[String],
    directions: &[String],
) -> Result<String> {
    let mut links = String::new();
    for (what, key, m, names) in [
        (
            "Speed (mm/min), single window",
            "speed-single",
            c.speed[0],
            speeds,
        ),
        ("Speed (mm/min), fused", "speed-fused", c.speed[1], speeds),
        (
            "Direction, single window",
            "direction-single",
            c.direction[0],
            directions,
        ),
        (
            "Direction, fused",
            "direction-fused",
            c.direction[1],
            directions,
        ),
    ] {
        let name = format!("confusion-{key}-y{y}.svg");
        let path = dir.join(&name);
        std::fs::write(
            &path,
            svg::confusion(&format!("{what}, y = {y} mm, {context}"), names, m),
        )
        .with_context(|| format!("writing {}", path.display()))?;
        let _ = write!(links, "![{what}]({link_prefix}{name}) ");
    }
    Ok(links)
}

/// x̂ against x (mm) of kept samples `[x, single-window x̂, fused x̂]`, normalised by `clip_mm`.
pub fn xhat_svg(title: &str, samples: &[[f32; 3]], clip_mm: f64) -> String {
    let pts = |k: usize| -> Vec<(f64, f64)> {
        samples
            .iter()
            .map(|s| (f64::from(s[0]) * clip_mm, f64::from(s[k]) * clip_mm))
            .collect()
    };
    svg::scatter(
        title,
        "x from the laser (mm)",
        "x̂ (mm)",
        -clip_mm,
        clip_mm,
        &[("single window".into(), pts(1)), ("fused".into(), pts(2))],
    )
}

/// The paper's results figures for one case, from the profile's Table I runs (split by round
/// trip): confusion matrices summed over the seeds, x̂ against x from the first run that kept
/// its samples (Table I's, else the baselines' CNN-BiLSTM of the same budget).
fn case_figures(dir: &Path, y: u32, out: &mut String) -> Result<()> {
    let table1 = runs(&dir.join("table1"), &format!("y{y}-roundtrip-"));
    if table1.is_empty() {
        let _ = writeln!(
            out,
            "(no Table I runs for y = {y} mm under {})\n",
            dir.display()
        );
        return Ok(());
    }
    let figs = dir.join("figures");
    std::fs::create_dir_all(&figs).with_context(|| format!("creating {}", figs.display()))?;
    let speeds: Vec<String> = ["400", "500", "600", "700", "800"]
        .map(String::from)
        .to_vec();
    let dirs: Vec<String> = ["P", "N"].map(String::from).to_vec();
    let seeds: Vec<u64> = table1.iter().map(|r| r.seed).collect();
    let _ = writeln!(
        out,
        "Test round trips of the Table I runs (split by round trip), seeds {seeds:?}, confusion matrices summed over the seeds; rows true, columns estimated.\n"
    );
    let mut summed = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    for r in &table1 {
        add(&mut summed[0], &r.test.single.confusion_speed);
        add(&mut summed[1], &r.test.fused.confusion_speed);
        add(&mut summed[2], &r.test.single.confusion_dir);
        add(&mut summed[3], &r.test.fused.confusion_dir);
    }
    let links = write_confusions(
        &figs,
        "figures/",
        f64::from(y),
        "test round trips",
        Confusions {
            speed: [&summed[0], &summed[1]],
            direction: [&summed[2], &summed[3]],
        },
        &speeds,
        &dirs,
    )?;
    let _ = writeln!(out, "{links}\n");
    let studies = runs(&dir.join("studies"), &format!("cnn-bilstm-sl64-y{y}-"));
    let with_samples = table1
        .iter()
        .map(|r| ("Table I", r))
        .chain(studies.iter().map(|r| ("baselines' CNN-BiLSTM", r)))
        .find(|(_, r)| !r.test.samples.is_empty());
    match with_samples {
        Some((from, r)) => {
            let name = format!("xhat-vs-x-y{y}.svg");
            std::fs::write(
                figs.join(&name),
                xhat_svg(
                    &format!("x̂ against x, y = {y} mm, test round trips, seed {}", r.seed),
                    &r.test.samples,
                    X_CLIP_MM,
                ),
            )?;
            let _ = writeln!(
                out,
                "![x̂ against x](figures/{name})\n\nx̂ against x: every 10th test window of the {from} run with seed {} (single-window RMSE {:.4}, fused {:.4}).\n",
                r.seed, r.test.single.rmse, r.test.fused.rmse
            );
        }
        None => {
            let _ = writeln!(
                out,
                "(x̂ against x: these runs predate the kept samples; `wakeline-trainer figures` draws it for a saved model.)\n"
            );
        }
    }
    Ok(())
}

/// The optimisers on the standard functions (30-D, 30 agents, 500 iterations), beside the
/// targets the reference code reaches.
fn benchmark(runs_per: u64) -> String {
    let targets = ["< 1e-20", "< 1e-8", "< 1e-10", "25 … 29"];
    let mut t = format!("| function | WOA target | WOA | GA | PSO |\n|---|---|---|---|---|\n");
    for ((name, f, bound), target) in bench::FUNCTIONS.iter().zip(targets) {
        let mean = |m: Method| {
            let rs = bench::runs(m, *f, *bound, runs_per);
            rs.iter().map(|r| r.best_fitness).sum::<f64>() / rs.len().max(1) as f64
        };
        let _ = writeln!(
            t,
            "| {name} | {target} | {:.3e} | {:.3e} | {:.3e} |",
            mean(Method::Woa),
            mean(Method::Ga),
            mean(Method::Pso)
        );
    }
    let _ = write!(
        t,
        "\nMean best value over {runs_per} runs (seeds 1…{runs_per}).\n"
    );
    t
}

/// Writes `<dir>/report.md` and the figures under `<dir>/figures/`.
pub fn write(dir: &Path, benchmark_runs: u64) -> Result<PathBuf> {
    let mut out = String::from("# wakeline: the paper's experiments on the simulated testbed\n\n");
    let _ = writeln!(
        out,
        "Everything below was written by `run-experiments` into `{}`; rerunning it reuses every finished run.\n",
        dir.display()
    );
    if let Ok(t) = std::fs::read_to_string(dir.join("timings.md")) {
        let _ = writeln!(out, "## Wall time of each step on this machine\n\n{t}");
    }
    out.push_str("## Table I: both cases, both splits (by round trip is the headline)\n\n");
    match std::fs::read_to_string(dir.join("table1.md")) {
        Ok(t) => out.push_str(t.trim_start()),
        Err(_) => {
            let _ = write!(out, "(no table1.md under {})", dir.display());
        }
    }
    out.push_str("\n\n## Estimation results (the paper's figure of x̂, v̂ and d̂)\n\n");
    for y in [250, 300] {
        let _ = writeln!(out, "### y = {y} mm\n");
        case_figures(dir, y, &mut out)?;
    }
    for (title, file) in PARTS {
        let p = Path::new(file);
        if let Ok(t) = std::fs::read_to_string(dir.join(p)) {
            let _ = writeln!(out, "## {title}\n");
            // The sub-report's own title is replaced by this heading.
            let body = t.split_once('\n').map_or("", |(first, rest)| {
                if first.starts_with('#') {
                    rest
                } else {
                    t.as_str()
                }
            });
            out.push_str(&embed(body, p));
            out.push('\n');
        }
    }
    if benchmark_runs > 0 {
        out.push_str(
            "## WOA, GA and PSO on the benchmark functions (30-D, 30 agents, 500 iterations)\n\n",
        );
        out.push_str(&benchmark(benchmark_runs));
    }
    let path = dir.join("report.md");
    std::fs::write(&path, &out).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_reports_go_one_level_down_with_links_rebased() {
        let t =
            "## Table\n![c](convergence-y250.svg) and [web](https://x.org) and ![d](/abs.svg)\n";
        let e = embed(t, Path::new("weights/report-y250.md"));
        assert_eq!(
            e,
            "### Table\n![c](weights/convergence-y250.svg) and [web](https://x.org) and ![d](/abs.svg)\n"
        );
    }

    #[test]
    fn confusion_matrices_add_up_over_seeds() {
        let mut m = Vec::new();
        add(&mut m, &[vec![1, 2], vec![3, 4]]);
        add(&mut m, &[vec![10, 20], vec![30, 40]]);
        assert_eq!(m, vec![vec![11, 22], vec![33, 44]]);
    }

    #[test]
    fn a_report_is_written_from_what_is_there_and_says_what_is_missing() {
        let dir = std::env::temp_dir().join(format!("wakeline-report-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("studies")).expect("dir");
        std::fs::write(
            dir.join("studies/baselines-y250.md"),
            "# Baselines, y = 250 mm\n\n| a |\n\n![b](baselines-y250.svg)\n",
        )
        .expect("write");
        let p = write(&dir, 0).expect("report");
        let r = std::fs::read_to_string(p).expect("read");
        assert!(r.contains("(no table1.md under"));
        assert!(r.contains("(no Table I runs for y = 250 mm"));
        assert!(r.contains("## Baselines, y = 250 mm\n\n\n| a |"));
        assert!(r.contains("![b](studies/baselines-y250.svg)"));
        assert!(!r.contains("Sequence length"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
