//! A dependency-free SVG chart of a trial: the carriage position above the debiased pressure of
//! each sensor over time, like the seed paper's Fig. 5.

use std::fmt::Write;

/// One line on a panel.
#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub colour: &'static str,
    pub y: Vec<f64>,
}

/// A panel of lines over a shared time axis.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    pub unit: String,
    pub series: Vec<Series>,
}

fn nice_step(span: f64) -> f64 {
    let raw = span / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let n = raw / mag;
    mag * if n < 1.5 {
        1.0
    } else if n < 3.5 {
        2.0
    } else if n < 7.5 {
        5.0
    } else {
        10.0
    }
}

/// Renders panels stacked vertically over time `t` (s). Lines are decimated to ≤ 2000 points by
/// min/max per pixel bucket, so peaks survive.
pub fn render(title: &str, t: &[f64], panels: &[Panel]) -> String {
    let (w, ph, ml, mr, mt, gap) = (1100.0, 260.0, 70.0, 150.0, 60.0, 50.0);
    let h = mt + panels.len() as f64 * (ph + gap);
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">"#
    );
    let _ = write!(
        s,
        r#"<rect width="100%" height="100%" fill="white"/><text x="{ml}" y="22" font-size="15">{}</text>"#,
        esc(title)
    );
    let (t0, t1) = (
        t.first().copied().unwrap_or(0.0),
        t.last().copied().unwrap_or(1.0).max(1e-9),
    );
    let pw = w - ml - mr;
    let xs = |x: f64| ml + (x - t0) / (t1 - t0).max(1e-9) * pw;
    for (pi, p) in panels.iter().enumerate() {
        let top = mt + pi as f64 * (ph + gap);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in p
            .series
            .iter()
            .flat_map(|se| se.y.iter())
            .filter(|v| v.is_finite())
        {
            lo = lo.min(*v);
            hi = hi.max(*v);
        }
        if !lo.is_finite() {
            (lo, hi) = (0.0, 1.0);
        }
        let pad = (hi - lo).max(1e-6) * 0.05;
        (lo, hi) = (lo - pad, hi + pad);
        let ys = |v: f64| top + ph - (v - lo) / (hi - lo) * ph;
        let _ = write!(
            s,
            r##"<rect x="{ml}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#888"/>"##
        );
        let _ = write!(
            s,
            r#"<text x="{ml}" y="{}">{} [{}]</text>"#,
            top - 6.0,
            esc(&p.title),
            esc(&p.unit)
        );
        let step = nice_step(hi - lo);
        let mut g = (lo / step).ceil() * step;
        while g <= hi {
            let y = ys(g);
            let _ = write!(
                s,
                r##"<line x1="{ml}" x2="{}" y1="{y:.1}" y2="{y:.1}" stroke="#eee"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
                ml + pw,
                ml - 6.0,
                y + 4.0,
                trim(g)
            );
            g += step;
        }
        let tstep = nice_step(t1 - t0);
        let mut tg = (t0 / tstep).ceil() * tstep;
        while tg <= t1 {
            let x = xs(tg);
            let _ = write!(
                s,
                r##"<line x1="{x:.1}" x2="{x:.1}" y1="{top}" y2="{}" stroke="#eee"/><text x="{x:.1}" y="{}" text-anchor="middle">{}</text>"##,
                top + ph,
                top + ph + 16.0,
                trim(tg)
            );
            tg += tstep;
        }
        for (si, se) in p.series.iter().enumerate() {
            let mut d = String::new();
            let buckets = 1000usize;
            let n = se.y.len().min(t.len());
            let per = (n as f64 / buckets as f64).max(1.0);
            let mut i = 0usize;
            let mut first = true;
            while i < n {
                let j = ((i as f64 + per) as usize).min(n).max(i + 1);
                let (mut a, mut b) = (i, i);
                for k in i..j {
                    if se.y[k] < se.y[a] {
                        a = k;
                    }
                    if se.y[k] > se.y[b] {
                        b = k;
                    }
                }
                for k in if a <= b { [a, b] } else { [b, a] } {
                    let _ = write!(
                        d,
                        "{}{:.1},{:.1} ",
                        if first { "M" } else { "L" },
                        xs(t[k]),
                        ys(se.y[k])
                    );
                    first = false;
                }
                i = j;
            }
            let _ = write!(
                s,
                r#"<path d="{d}" fill="none" stroke="{}" stroke-width="1"/>"#,
                se.colour
            );
            let ly = top + 16.0 + si as f64 * 18.0;
            let _ = write!(
                s,
                r#"<line x1="{}" x2="{}" y1="{ly}" y2="{ly}" stroke="{}" stroke-width="2"/><text x="{}" y="{}">{}</text>"#,
                ml + pw + 10.0,
                ml + pw + 30.0,
                se.colour,
                ml + pw + 35.0,
                ly + 4.0,
                esc(&se.label)
            );
        }
    }
    let _ = write!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">time [s]</text></svg>"#,
        ml + pw / 2.0,
        h - 8.0
    );
    s
}

fn trim(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.into()
    }
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}
