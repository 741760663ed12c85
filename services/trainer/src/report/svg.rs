//! Minimal SVG line charts for the reports (no plotting dependency).

use std::fmt::Write;

/// Series of (x, y) points with a name.
pub type Series = (String, Vec<(f64, f64)>);

const COLOURS: [&str; 6] = [
    "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf",
];

/// A line chart, 640 × 420, with axes, round ticks and a legend under the axis.
pub fn line_chart(title: &str, x_label: &str, y_label: &str, series: &[Series]) -> String {
    let (w, h, l, r, t, b) = (640.0, 420.0, 70.0, 20.0, 40.0, 90.0);
    let pts = series.iter().flat_map(|s| s.1.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in pts {
        if x.is_finite() && y.is_finite() {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    let (x0, x1, xs) = nice_range(x0, x1);
    let (y0, y1, ys) = nice_range(y0, y1);
    let sx = |x: f64| l + (x - x0) / (x1 - x0) * (w - l - r);
    let plot = Plot { w, h, l, r, t, b };
    let sy = |y: f64| plot.sy(y, y0, y1);
    let mut s = plot.open(title, y_label);
    let ticks = |lo: f64, hi: f64, step: f64| {
        let n = ((hi - lo) / step).round() as i64;
        (0..=n).map(move |k| lo + step * k as f64)
    };
    plot.y_grid(&mut s, ticks(y0, y1, ys), &sy);
    for fx in ticks(x0, x1, xs) {
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{}" text-anchor="middle">{}</text>"#,
            sx(fx),
            h - b + 16.0,
            num(fx)
        );
    }
    let _ = write!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
        (l + w - r) / 2.0,
        h - b + 36.0,
        esc(x_label)
    );
    let lw = (w - l - r) / series.len().clamp(1, 4) as f64;
    for (i, (name, p)) in series.iter().enumerate() {
        let c = COLOURS[i % COLOURS.len()];
        let d: Vec<String> = p
            .iter()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|&(x, y)| format!("{:.1},{:.1}", sx(x), sy(y)))
            .collect();
        let _ = write!(
            s,
            r#"<polyline fill="none" stroke="{c}" stroke-width="2" points="{}"/>"#,
            d.join(" ")
        );
        for pt in &d {
            if let Some((px, py)) = pt.split_once(',') {
                let _ = write!(s, r#"<circle cx="{px}" cy="{py}" r="3" fill="{c}"/>"#);
            }
        }
        // The legend: up to four names a row, under the axis label.
        let (lx, ly) = (l + lw * (i % 4) as f64, h - 30.0 + 16.0 * (i / 4) as f64);
        let _ = write!(
            s,
            r#"<line x1="{lx:.1}" y1="{ly}" x2="{:.1}" y2="{ly}" stroke="{c}" stroke-width="3"/><text x="{:.1}" y="{}">{}</text>"#,
            lx + 20.0,
            lx + 25.0,
            ly + 4.0,
            esc(name)
        );
    }
    s.push_str("</svg>\n");
    s
}

/// A chart's canvas and margins (left, right, top, bottom), px.
#[derive(Debug, Clone, Copy)]
struct Plot {
    w: f64,
    h: f64,
    l: f64,
    r: f64,
    t: f64,
    b: f64,
}

impl Plot {
    /// The y pixel of `v` on an axis from `lo` (bottom) to `hi` (top).
    fn sy(&self, v: f64, lo: f64, hi: f64) -> f64 {
        self.h - self.b - (v - lo) / (hi - lo) * (self.h - self.t - self.b)
    }

    /// The opening of the SVG: white background, the title, both axes, the y axis' label.
    fn open(&self, title: &str, y_label: &str) -> String {
        let Plot { w, h, l, r, t, b } = *self;
        let mut s = String::new();
        let _ = write!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12"><rect width="100%" height="100%" fill="white"/><text x="{}" y="22" text-anchor="middle" font-size="15">{}</text><line x1="{l}" y1="{}" x2="{}" y2="{}" stroke="black"/><line x1="{l}" y1="{t}" x2="{l}" y2="{}" stroke="black"/><text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">{}</text>"#,
            w / 2.0,
            esc(title),
            h - b,
            w - r,
            h - b,
            h - b,
            (t + h - b) / 2.0,
            (t + h - b) / 2.0,
            esc(y_label)
        );
        s
    }

    /// A labelled horizontal grid line at each value.
    fn y_grid(&self, s: &mut String, values: impl Iterator<Item = f64>, sy: &dyn Fn(f64) -> f64) {
        for v in values {
            let _ = write!(
                s,
                r#"<text x="{}" y="{:.1}" text-anchor="end">{}</text><line x1="{}" y1="{:.1}" x2="{}" y2="{:.1}" stroke="lightgray"/>"#,
                self.l - 6.0,
                sy(v) + 4.0,
                num(v),
                self.l,
                sy(v),
                self.w - self.r,
                sy(v)
            );
        }
    }
}

/// Round axis ends around [lo, hi] and the tick step between them (about five ticks).
fn nice_range(lo: f64, hi: f64) -> (f64, f64, f64) {
    let span = if hi - lo > 1e-12 {
        hi - lo
    } else {
        lo.abs().max(1.0)
    };
    let step = nice_ceil(span / 5.0);
    let a = (lo / step + 1e-9).floor() * step;
    let mut b = (hi / step - 1e-9).ceil() * step;
    if b - a < step * 0.5 {
        b = a + step;
    }
    (a, b, step)
}

/// A square scatter plot over [lo, hi]² with the diagonal (perfect estimate) dashed.
pub fn scatter(
    title: &str,
    x_label: &str,
    y_label: &str,
    lo: f64,
    hi: f64,
    series: &[Series],
) -> String {
    let (w, m) = (480.0, 60.0);
    let sc = |v: f64| m + (v - lo) / (hi - lo) * (w - 2.0 * m);
    let sy = |v: f64| w - m - (v - lo) / (hi - lo) * (w - 2.0 * m);
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{w}" font-family="sans-serif" font-size="12"><rect width="100%" height="100%" fill="white"/><text x="{}" y="22" text-anchor="middle" font-size="14">{}</text>"#,
        w / 2.0,
        esc(title)
    );
    let _ = write!(
        s,
        r#"<rect x="{m}" y="{m}" width="{}" height="{}" fill="none" stroke="black"/><line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="red" stroke-dasharray="5,4"/>"#,
        w - 2.0 * m,
        w - 2.0 * m,
        sc(lo),
        sy(lo),
        sc(hi),
        sy(hi)
    );
    for k in 0..=4 {
        let v = lo + (hi - lo) * k as f64 / 4.0;
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{}" text-anchor="middle">{}</text><text x="{}" y="{:.1}" text-anchor="end">{}</text>"#,
            sc(v),
            w - m + 16.0,
            num(v),
            m - 6.0,
            sy(v) + 4.0,
            num(v)
        );
    }
    let _ = write!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">{}</text><text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">{}</text>"#,
        w / 2.0,
        w - 14.0,
        esc(x_label),
        w / 2.0,
        w / 2.0,
        esc(y_label)
    );
    for (i, (name, p)) in series.iter().enumerate() {
        let c = COLOURS[i % COLOURS.len()];
        for &(x, y) in p.iter().filter(|(x, y)| x.is_finite() && y.is_finite()) {
            let _ = write!(
                s,
                r#"<circle cx="{:.1}" cy="{:.1}" r="1.6" fill="{c}" fill-opacity="0.5"/>"#,
                sc(x),
                sy(y)
            );
        }
        let _ = write!(
            s,
            r#"<circle cx="{}" cy="{}" r="4" fill="{c}"/><text x="{}" y="{}">{}</text>"#,
            m + 10.0,
            m + 14.0 + 16.0 * i as f64,
            m + 18.0,
            m + 18.0 + 16.0 * i as f64,
            esc(name)
        );
    }
    s.push_str("</svg>\n");
    s
}

/// A confusion matrix as a heat map: rows true, columns estimated, each cell shaded by its share
/// of its row and labelled with the count and that share.
pub fn confusion(title: &str, names: &[String], m: &[Vec<u64>]) -> String {
    let n = names.len().max(1);
    let cell = if n <= 2 { 110.0 } else { 72.0 };
    let (l, t) = (110.0, 70.0);
    let w = l + cell * n as f64 + 30.0;
    let h = t + cell * n as f64 + 60.0;
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12"><rect width="100%" height="100%" fill="white"/><text x="{}" y="22" text-anchor="middle" font-size="14">{}</text><text x="{}" y="{}" text-anchor="middle">estimated</text><text x="18" y="{}" text-anchor="middle" transform="rotate(-90 18 {})">true</text>"#,
        w / 2.0,
        esc(title),
        l + cell * n as f64 / 2.0,
        t - 26.0,
        t + cell * n as f64 / 2.0,
        t + cell * n as f64 / 2.0,
    );
    for (j, name) in names.iter().enumerate() {
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{}" text-anchor="middle">{}</text><text x="{}" y="{:.1}" text-anchor="end">{}</text>"#,
            l + cell * (j as f64 + 0.5),
            t - 8.0,
            esc(name),
            l - 8.0,
            t + cell * (j as f64 + 0.5) + 4.0,
            esc(name)
        );
    }
    for (i, row) in m.iter().enumerate().take(n) {
        let total: u64 = row.iter().sum();
        for (j, &v) in row.iter().enumerate().take(n) {
            let share = if total > 0 {
                v as f64 / total as f64
            } else {
                0.0
            };
            // White → dark blue with the share; text turns white on dark cells.
            let shade = |c: f64| (255.0 - share * (255.0 - c)).round() as u8;
            let fill = format!("rgb({},{},{})", shade(8.0), shade(48.0), shade(107.0));
            let ink = if share > 0.5 { "white" } else { "black" };
            let (x, y) = (l + cell * j as f64, t + cell * i as f64);
            let _ = write!(
                s,
                r#"<rect x="{x:.1}" y="{y:.1}" width="{cell}" height="{cell}" fill="{fill}" stroke="gray"/><text x="{:.1}" y="{:.1}" text-anchor="middle" fill="{ink}">{v}</text><text x="{:.1}" y="{:.1}" text-anchor="middle" fill="{ink}" font-size="11">{:.1} %</text>"#,
                x + cell / 2.0,
                y + cell / 2.0 - 2.0,
                x + cell / 2.0,
                y + cell / 2.0 + 13.0,
                100.0 * share
            );
        }
    }
    s.push_str("</svg>\n");
    s
}

/// Grouped bars: one group per metric, one bar per series (e.g. a model) in each group.
pub fn bar_chart(
    title: &str,
    y_label: &str,
    groups: &[String],
    series: &[(String, Vec<f64>)],
) -> String {
    let (w, h, l, r, t, b) = (640.0, 420.0, 70.0, 20.0, 40.0, 70.0);
    let top = nice_ceil(
        series
            .iter()
            .flat_map(|s| s.1.iter().copied())
            .filter(|v| v.is_finite())
            .fold(0.0_f64, f64::max)
            .max(1e-9)
            * 1.08,
    );
    let plot = Plot { w, h, l, r, t, b };
    let sy = |v: f64| plot.sy(v, 0.0, top);
    let gw = (w - l - r) / groups.len().max(1) as f64;
    let bw = gw * 0.8 / series.len().max(1) as f64;
    let mut s = plot.open(title, y_label);
    plot.y_grid(&mut s, (0..=5).map(|k| top * k as f64 / 5.0), &sy);
    for (g, name) in groups.iter().enumerate() {
        let gx = l + gw * g as f64 + gw * 0.1;
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{}" text-anchor="middle">{}</text>"#,
            l + gw * (g as f64 + 0.5),
            h - b + 16.0,
            esc(name)
        );
        for (i, (_, vals)) in series.iter().enumerate() {
            let Some(&v) = vals.get(g) else { continue };
            if !v.is_finite() {
                continue;
            }
            let x = gx + bw * i as f64;
            let _ = write!(
                s,
                r#"<rect x="{x:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="{}"/><text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="10">{}</text>"#,
                sy(v),
                bw * 0.9,
                (h - b) - sy(v),
                COLOURS[i % COLOURS.len()],
                x + bw * 0.45,
                sy(v) - 3.0,
                num(v)
            );
        }
    }
    // The legend in a row under the axis, clear of the bars.
    let lw = (w - l - r) / series.len().max(1) as f64;
    for (i, (name, _)) in series.iter().enumerate() {
        let lx = l + lw * i as f64;
        let _ = write!(
            s,
            r#"<rect x="{lx:.1}" y="{}" width="14" height="10" fill="{}"/><text x="{:.1}" y="{}">{}</text>"#,
            h - 24.0,
            COLOURS[i % COLOURS.len()],
            lx + 20.0,
            h - 15.0,
            esc(name)
        );
    }
    s.push_str("</svg>\n");
    s
}

/// The smallest of 1, 2, 2.5, 5 × 10ᵏ at or above `v` (> 0): an axis end with round ticks.
fn nice_ceil(v: f64) -> f64 {
    let step = 10f64.powf(v.log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * step)
        .find(|&c| c >= v * (1.0 - 1e-12))
        .unwrap_or(10.0 * step)
}

fn num(v: f64) -> String {
    if v.abs() >= 100.0 || v.fract() == 0.0 {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_chart_has_one_polyline_per_series() {
        let s = super::line_chart(
            "t <1>",
            "x",
            "y",
            &[
                ("a".into(), vec![(0.0, 1.0), (1.0, 0.5)]),
                ("b".into(), vec![(0.0, 2.0)]),
            ],
        );
        assert_eq!(s.matches("<polyline").count(), 2);
        assert!(s.contains("t &lt;1&gt;") && s.ends_with("</svg>\n"));
    }

    #[test]
    fn a_confusion_matrix_has_a_cell_per_entry_with_its_row_share() {
        let names = vec!["P".to_string(), "N".to_string()];
        let s = super::confusion("d", &names, &[vec![3, 1], vec![0, 4]]);
        assert_eq!(s.matches("<rect x=").count(), 4);
        assert!(s.contains(">75.0 %<") && s.contains(">25.0 %<") && s.contains(">100.0 %<"));
        assert!(s.contains(">0.0 %<"));
    }

    #[test]
    fn bars_are_drawn_per_series_and_group_skipping_missing_values() {
        let g = vec!["RMSE".to_string(), "ACC".to_string()];
        let s = super::bar_chart(
            "b",
            "v",
            &g,
            &[
                ("a".into(), vec![0.5, 0.9]),
                ("b".into(), vec![0.4, f64::NAN]),
            ],
        );
        // 3 bars + 2 legend swatches (+ the background rect).
        assert_eq!(s.matches("<rect x=").count(), 5);
    }

    #[test]
    fn ranges_are_widened_to_round_ticks() {
        assert_eq!(super::nice_range(32.0, 80.0), (30.0, 80.0, 10.0));
        let (a, b, st) = super::nice_range(0.246, 0.941);
        assert!((a - 0.2).abs() < 1e-12 && (b - 1.0).abs() < 1e-12 && (st - 0.2).abs() < 1e-12);
        let (a, b, _) = super::nice_range(1.0, 1.0);
        assert!(a <= 1.0 && b > 1.0);
    }

    #[test]
    fn axis_ends_are_round() {
        assert_eq!(super::nice_ceil(0.94), 1.0);
        assert_eq!(super::nice_ceil(1.2), 2.0);
        assert_eq!(super::nice_ceil(0.21), 0.25);
        assert_eq!(super::nice_ceil(370.0), 500.0);
        assert_eq!(super::nice_ceil(5.0), 5.0);
    }
}
