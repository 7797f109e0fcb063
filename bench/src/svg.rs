//! Hand-written SVG charts for the bench report (no plotting crate): one plot area with axes,
//! ticks, grid, labels and a legend row under the title; marks are lines, histogram bars and a
//! dashed horizontal reference line.

use std::fmt::Write;

pub enum Mark<'a> {
    Line {
        label: &'a str,
        color: &'a str,
        points: &'a [(f64, f64)],
    },
    /// (x from, x to, height) per bar.
    Bars {
        label: &'a str,
        color: &'a str,
        bars: &'a [(f64, f64, f64)],
    },
    HLine {
        label: &'a str,
        color: &'a str,
        y: f64,
    },
}

const W: f64 = 960.0;
const H: f64 = 480.0;
const LEFT: f64 = 80.0;
const RIGHT: f64 = 30.0;
const TOP: f64 = 64.0;
const BOTTOM: f64 = 60.0;

/// `bins` equal bins over [lo, hi]: (from, to, count); values outside are clamped into the ends.
pub fn histogram(values: &[f64], lo: f64, hi: f64, bins: usize) -> Vec<(f64, f64, f64)> {
    let width = (hi - lo) / bins as f64;
    let mut counts = vec![0.0; bins];
    for v in values.iter().filter(|v| v.is_finite()) {
        counts[(((v - lo) / width) as usize).min(bins - 1)] += 1.0;
    }
    counts.into_iter().enumerate().map(|(i, c)| (lo + i as f64 * width, lo + (i + 1) as f64 * width, c)).collect()
}

/// A 1, 2 or 5 times a power of ten step giving about six ticks over [lo, hi], and the ticks.
fn ticks(lo: f64, hi: f64) -> (f64, Vec<f64>) {
    let raw = (hi - lo) / 6.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (step, (first..=last).map(|i| i as f64 * step).collect())
}

fn label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 { 0 } else { (-step.log10()).ceil() as usize };
    format!("{v:.decimals$}")
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

fn data_range(marks: &[Mark]) -> (f64, f64, f64) {
    let (mut x0, mut x1, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, 0f64);
    for m in marks {
        match m {
            Mark::Line { points, .. } => points.iter().filter(|p| p.1.is_finite()).for_each(|&(x, y)| {
                (x0, x1, y1) = (x0.min(x), x1.max(x), y1.max(y));
            }),
            Mark::Bars { bars, .. } => {
                bars.iter().for_each(|&(a, b, h)| (x0, x1, y1) = (x0.min(a), x1.max(b), y1.max(h)))
            }
            Mark::HLine { y, .. } => y1 = y1.max(*y),
        }
    }
    if x0 >= x1 {
        (x0, x1) = if x0.is_finite() { (x0 - 1.0, x0 + 1.0) } else { (0.0, 1.0) };
    }
    (x0, x1, if y1 > 0.0 { y1 } else { 1.0 })
}

/// The whole SVG document: `title`, axis labels, and `marks` drawn in order.
pub fn chart(title: &str, x_label: &str, y_label: &str, marks: &[Mark]) -> String {
    let (x0, x1, ymax) = data_range(marks);
    let (ystep, _) = ticks(0.0, ymax * 1.05);
    let y1 = (ymax * 1.05 / ystep).ceil() * ystep;
    let (pw, ph) = (W - LEFT - RIGHT, H - TOP - BOTTOM);
    let px = |x: f64| LEFT + (x - x0) / (x1 - x0) * pw;
    let py = |y: f64| TOP + ph - y / y1 * ph;
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="13">"#
    );
    let _ = write!(
        s,
        r#"<rect width="{W}" height="{H}" fill="white"/><text x="{}" y="24" text-anchor="middle" font-size="17" font-weight="bold">{}</text>"#,
        W / 2.0,
        escape(title)
    );
    let (ys, yt) = ticks(0.0, y1);
    for y in yt {
        let (right, yy, tx) = (LEFT + pw, py(y), LEFT - 8.0);
        let _ = write!(
            s,
            r##"<line x1="{LEFT}" x2="{right}" y1="{yy:.1}" y2="{yy:.1}" stroke="#ddd"/><text x="{tx}" y="{:.1}" text-anchor="end">{}</text>"##,
            yy + 4.0,
            label(y, ys)
        );
    }
    let (xs, xt) = ticks(x0, x1);
    for x in xt {
        let (xx, bottom) = (px(x), TOP + ph);
        let _ = write!(
            s,
            r##"<line x1="{xx:.1}" x2="{xx:.1}" y1="{TOP}" y2="{bottom}" stroke="#eee"/><line x1="{xx:.1}" x2="{xx:.1}" y1="{bottom}" y2="{}" stroke="#333"/><text x="{xx:.1}" y="{}" text-anchor="middle">{}</text>"##,
            bottom + 5.0,
            bottom + 20.0,
            label(x, xs)
        );
    }
    for m in marks {
        match m {
            Mark::Bars { color, bars, .. } => bars.iter().filter(|b| b.2 > 0.0).for_each(|&(a, b, h)| {
                let _ = write!(
                    s,
                    r#"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="{color}" fill-opacity="0.55"/>"#,
                    px(a),
                    py(h),
                    (px(b) - px(a)).max(1.0),
                    py(0.0) - py(h)
                );
            }),
            Mark::Line { color, points, .. } => {
                let pts: Vec<String> = points
                    .iter()
                    .filter(|p| p.1.is_finite())
                    .map(|&(x, y)| format!("{:.1},{:.1}", px(x), py(y)))
                    .collect();
                let _ = write!(
                    s,
                    r#"<polyline points="{}" fill="none" stroke="{color}" stroke-width="1.3"/>"#,
                    pts.join(" ")
                );
            }
            Mark::HLine { color, y, .. } => {
                let (right, yy) = (LEFT + pw, py(*y));
                let _ = write!(
                    s,
                    r#"<line x1="{LEFT}" x2="{right}" y1="{yy:.1}" y2="{yy:.1}" stroke="{color}" stroke-width="2" stroke-dasharray="8 5"/>"#
                );
            }
        }
    }
    let _ = write!(s, r##"<rect x="{LEFT}" y="{TOP}" width="{pw}" height="{ph}" fill="none" stroke="#333"/>"##);
    let mut lx = LEFT;
    for m in marks {
        let (Mark::Line { label, color, .. } | Mark::Bars { label, color, .. } | Mark::HLine { label, color, .. }) = m;
        let _ = write!(
            s,
            r#"<rect x="{lx}" y="37" width="14" height="14" fill="{color}"/><text x="{}" y="49">{}</text>"#,
            lx + 20.0,
            escape(label)
        );
        lx += 44.0 + 7.0 * label.len() as f64;
    }
    let _ =
        write!(s, r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#, LEFT + pw / 2.0, H - 14.0, escape(x_label));
    let _ = write!(
        s,
        r#"<text transform="translate(20 {}) rotate(-90)" text-anchor="middle">{}</text></svg>"#,
        TOP + ph / 2.0,
        escape(y_label)
    );
    s + "\n"
}
