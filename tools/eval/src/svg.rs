//! Hand-written SVG figures (no plotting dependency), in the style of the project's other
//! figures (`exo-sim`'s trial plot, `exo`'s latency histograms): plain polylines, rectangles,
//! axes and labels that render anywhere.
//!
//! * [`trace_figure`]: the paper's Fig. 7: measured (blue, dashed) and predicted (red) force of
//!   every cell of one trial, with the measured (black, dashed) and predicted (red) assist
//!   timings of the cell's foot as vertical lines, and switch presses (blue) when present;
//! * [`line_chart`]: the n- and s-curves (categorical x axis, one polyline per series);
//! * [`bar_chart`]: grouped bars per subject with reference lines and an optional band;
//! * [`box_chart`]: the paper's Fig. 12: grouped box plots of signed time differences per
//!   subject (Tukey boxes: quartiles, median, whiskers to the furthest value within 1.5 IQR,
//!   outliers as dots, the mean as a cross).

use std::fmt::Write as _;

use exo_predict::model::parse_cell_name;
use exo_shared::payload::event;
pub use exo_svg::esc;
use exo_svg::{fmt_num, nice_step, polyline, simplify};

use crate::timing::{TrialTiming, presses, quantile};
use crate::trace::TrialRun;

const MEASURED: &str = "#1f5fa8";
const PREDICTED: &str = "#d62728";
const SWITCH: &str = "#1f77b4";
const FONT: &str = r#"font-family="Helvetica, Arial, sans-serif" font-size="11""#;

/// A value label: 3 decimals below 1, 1 below 100, none above.
fn label_num(v: f64) -> String {
    if v.abs() < 1.0 {
        format!("{v:.3}")
    } else if v.abs() < 100.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.0}")
    }
}

/// Value axis: rounded range and step for values `lo..hi` with about `ticks` ticks.
fn value_axis(mut lo: f64, mut hi: f64, ticks: f64) -> (f64, f64, f64) {
    if !lo.is_finite() || !hi.is_finite() {
        (lo, hi) = (0.0, 1.0);
    } else if hi <= lo {
        hi = lo + 1.0;
    }
    let step = nice_step(hi - lo, ticks);
    ((lo / step).floor() * step, (hi / step).ceil() * step, step)
}

/// Value axis fitted to `lo..hi` with a 4 % margin, ticks every `step` inside it.
fn tight_axis(lo: f64, hi: f64, ticks: f64) -> (f64, f64, f64) {
    if !lo.is_finite() || !hi.is_finite() || hi <= lo {
        return value_axis(lo, hi, ticks);
    }
    let m = (hi - lo) * 0.04;
    let (lo, hi) = (lo - m, hi + m);
    (lo, hi, nice_step(hi - lo, ticks))
}

/// Horizontal grid lines and value labels of a panel.
#[allow(clippy::too_many_arguments)]
fn y_grid(out: &mut String, left: f64, width: f64, top: f64, h: f64, lo: f64, hi: f64, step: f64) {
    let mut v = (lo / step - 1e-9).ceil() * step;
    while v <= hi + step * 1e-6 {
        let y = top + h - (v - lo) / (hi - lo) * h;
        let _ = writeln!(
            out,
            r##"<line x1="{left}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#e6e6e6" stroke-width="0.6"/><text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"##,
            left + width,
            left - 4.0,
            y + 4.0,
            fmt_num(v)
        );
        v += step;
    }
}

fn header(out: &mut String, w: f64, h: f64, title: &str) {
    let _ = writeln!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" {FONT}>"#
    );
    let _ = writeln!(out, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        out,
        r#"<text x="20" y="22" font-size="14" font-weight="bold">{}</text>"#,
        esc(title)
    );
}

/// How a legend entry is drawn.
#[derive(Clone, Copy)]
enum Key<'a> {
    Line(Option<&'a str>),
    Bar,
    /// A filled swatch with an outline (box plots: a white box stays visible).
    Boxed,
    /// A hollow marker (isolated reference points).
    Marker,
}

fn legend(out: &mut String, x: f64, y: f64, items: &[(&str, &str, Key)]) {
    let mut x = x;
    for (label, color, key) in items {
        match key {
            Key::Bar => {
                let _ = write!(
                    out,
                    r#"<rect x="{x:.1}" y="{:.1}" width="14" height="9" fill="{color}"/>"#,
                    y - 8.0
                );
            }
            Key::Boxed => {
                let _ = write!(
                    out,
                    r##"<rect x="{x:.1}" y="{:.1}" width="14" height="9" fill="{color}" stroke="#222" stroke-width="0.8"/>"##,
                    y - 8.0
                );
            }
            Key::Marker => {
                let _ = write!(
                    out,
                    r#"<circle cx="{:.1}" cy="{:.1}" r="3.5" fill="white" stroke="{color}" stroke-width="1.5"/>"#,
                    x + 9.0,
                    y - 4.0
                );
            }
            Key::Line(dash) => {
                let dash = dash
                    .map(|d| format!(r#" stroke-dasharray="{d}""#))
                    .unwrap_or_default();
                let _ = write!(
                    out,
                    r#"<line x1="{x:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{color}" stroke-width="2"{dash}/>"#,
                    y - 4.0,
                    x + 18.0,
                    y - 4.0
                );
            }
        }
        let _ = writeln!(
            out,
            r#"<text x="{:.1}" y="{y:.1}">{}</text>"#,
            x + 22.0,
            esc(label)
        );
        x += 30.0 + 6.2 * label.chars().count() as f64;
    }
}

/// The paper's Fig. 7 for `run` between `from_s` and `to_s`.
pub fn trace_figure(
    run: &TrialRun,
    timing: &TrialTiming,
    from_s: f64,
    to_s: f64,
    title: &str,
) -> String {
    const WIDTH: f64 = 1100.0;
    const LEFT: f64 = 64.0;
    const RIGHT: f64 = 110.0;
    const TOP: f64 = 58.0;
    const PANEL: f64 = 82.0;
    const GAP: f64 = 10.0;
    const BOTTOM: f64 = 44.0;
    let k = run.n_cells();
    let rows: Vec<usize> = (0..run.frames())
        .filter(|&i| run.t[i] >= from_s && run.t[i] <= to_s)
        .collect();
    let height = TOP + k as f64 * (PANEL + GAP) + BOTTOM;
    let plot_w = WIDTH - LEFT - RIGHT;
    let span = (to_s - from_s).max(1e-9);
    let xs = |t: f64| LEFT + (t - from_s) / span * plot_w;
    let mut out = String::with_capacity(128 * 1024);
    header(&mut out, WIDTH, height, title);
    let mut items = vec![
        ("measured force", MEASURED, Key::Line(Some("5,3"))),
        ("predicted force", PREDICTED, Key::Line(None)),
        ("measured assist timing", "#000", Key::Line(Some("4,3"))),
        ("predicted assist timing", PREDICTED, Key::Line(None)),
    ];
    if run.switch.is_some() {
        items.push(("switch", SWITCH, Key::Line(None)));
    }
    legend(&mut out, LEFT, 42.0, &items);
    let in_view = |i: usize| run.t[i] >= from_s && run.t[i] <= to_s;
    let switch_frames: Vec<usize> = run
        .switch
        .as_deref()
        .map(presses)
        .unwrap_or_default()
        .into_iter()
        .filter(|&i| in_view(i))
        .collect();
    let t_step = nice_step(span, 10.0);
    for c in 0..k {
        let y0 = TOP + c as f64 * (PANEL + GAP);
        let foot = parse_cell_name(&run.cells[c]).map(|(f, _)| f);
        let (mut lo, mut hi) = (0f64, f64::NEG_INFINITY);
        for &i in &rows {
            for v in [run.measured[i * k + c], run.predicted[i * k + c]] {
                lo = lo.min(v as f64);
                hi = hi.max(v as f64);
            }
        }
        let (lo, hi, step) = tight_axis(lo, hi, 3.0);
        let ys = |v: f64| y0 + PANEL - (v - lo) / (hi - lo) * PANEL;
        let _ = writeln!(
            out,
            r##"<rect x="{LEFT}" y="{y0:.1}" width="{plot_w:.1}" height="{PANEL}" fill="none" stroke="#444" stroke-width="0.8"/>"##
        );
        y_grid(&mut out, LEFT, plot_w, y0, PANEL, lo, hi, step);
        let mut tk = (from_s / t_step).ceil() * t_step;
        while tk <= to_s + 1e-9 {
            let x = xs(tk);
            let _ = writeln!(
                out,
                r##"<line x1="{x:.1}" y1="{y0:.1}" x2="{x:.1}" y2="{:.1}" stroke="#e6e6e6" stroke-width="0.6"/>"##,
                y0 + PANEL
            );
            if c + 1 == k {
                let _ = writeln!(
                    out,
                    r#"<text x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
                    y0 + PANEL + 14.0,
                    fmt_num(tk)
                );
            }
            tk += t_step;
        }
        // timing lines of this cell's foot
        if let Some(f) = foot {
            let line = |out: &mut String, i: usize, color: &str, width: f64, dash: &str| {
                let x = xs(run.t[i]);
                let _ = writeln!(
                    out,
                    r#"<line x1="{x:.1}" y1="{y0:.1}" x2="{x:.1}" y2="{:.1}" stroke="{color}" stroke-width="{width}"{dash}/>"#,
                    y0 + PANEL
                );
            };
            // predicted first: a measured (dashed, black) line on the same frame stays visible
            let bit = event::swing_onset(f);
            for i in rows
                .iter()
                .copied()
                .filter(|&i| run.events_predicted[i] & bit != 0)
            {
                line(&mut out, i, PREDICTED, 2.0, "");
            }
            for o in timing.onsets.iter().filter(|o| o.foot == f) {
                if in_view(o.measured) {
                    line(
                        &mut out,
                        o.measured,
                        "#000",
                        1.1,
                        r#" stroke-dasharray="4,3""#,
                    );
                }
            }
        }
        for &i in &switch_frames {
            let x = xs(run.t[i]);
            let _ = writeln!(
                out,
                r#"<line x1="{x:.1}" y1="{y0:.1}" x2="{x:.1}" y2="{:.1}" stroke="{SWITCH}" stroke-width="1.4" opacity="0.8"/>"#,
                y0 + PANEL
            );
        }
        for (vals, color, dash) in [
            (&run.measured, MEASURED, Some("5,3")),
            (&run.predicted, PREDICTED, None),
        ] {
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .map(|&i| (xs(run.t[i]), ys(vals[i * k + c] as f64)))
                .collect();
            polyline(&mut out, &simplify(&pts, 0.3), color, 1.1, dash);
        }
        let _ = writeln!(
            out,
            r##"<text x="{:.1}" y="{:.1}" font-weight="bold">{}</text><text x="{:.1}" y="{:.1}" fill="#555">N</text>"##,
            LEFT + plot_w + 8.0,
            y0 + 16.0,
            esc(&run.cells[c].replace('_', " ")),
            LEFT + plot_w + 8.0,
            y0 + 30.0
        );
    }
    let _ = writeln!(
        out,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">time (s)</text>"#,
        LEFT + plot_w / 2.0,
        height - 10.0
    );
    out.push_str("</svg>\n");
    out
}

/// One series of a chart: a value per category (None: no point or bar).
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub color: &'static str,
    pub values: Vec<Option<f64>>,
    /// Reference data: hollow markers (line charts; joined by a dashed line where neighbours).
    pub dashed: bool,
}

/// A horizontal reference line across a bar chart.
#[derive(Debug, Clone)]
pub struct RefLine {
    pub label: String,
    pub value: f64,
    pub color: &'static str,
}

/// A chart over categories.
#[derive(Debug, Clone)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub categories: Vec<String>,
    pub series: Vec<Series>,
    pub lines: Vec<RefLine>,
    /// A shaded value range with its label (e.g. the paper's per-subject range).
    pub band: Option<(f64, f64, String)>,
}

const CW: f64 = 640.0;
const CH: f64 = 380.0;
const CL: f64 = 64.0;
const CR: f64 = 20.0;
const CT: f64 = 58.0;
const CB: f64 = 52.0;

fn chart_range(ch: &Chart) -> (f64, f64, f64) {
    let mut hi = f64::NEG_INFINITY;
    for s in &ch.series {
        for v in s.values.iter().flatten() {
            hi = hi.max(*v);
        }
    }
    for l in &ch.lines {
        hi = hi.max(l.value);
    }
    if let Some((_, b, _)) = &ch.band {
        hi = hi.max(*b);
    }
    value_axis(0.0, hi * 1.08, 5.0)
}

fn chart_frame(out: &mut String, ch: &Chart, lo: f64, hi: f64, step: f64) -> (f64, f64) {
    let (pw, ph) = (CW - CL - CR, CH - CT - CB);
    header(out, CW, CH, &ch.title);
    y_grid(out, CL, pw, CT, ph, lo, hi, step);
    if let Some((a, b, label)) = &ch.band {
        let ys = |v: f64| CT + ph - (v - lo) / (hi - lo) * ph;
        let _ = writeln!(
            out,
            r##"<rect x="{CL}" y="{:.1}" width="{pw:.1}" height="{:.1}" fill="#999" opacity="0.15"/><text x="{:.1}" y="{:.1}" text-anchor="end" fill="#666">{}</text>"##,
            ys(*b),
            (ys(*a) - ys(*b)).max(0.5),
            CL + pw - 4.0,
            ys(*b) + 12.0,
            esc(label)
        );
    }
    let _ = writeln!(
        out,
        r##"<rect x="{CL}" y="{CT}" width="{pw:.1}" height="{ph:.1}" fill="none" stroke="#444" stroke-width="0.8"/>"##
    );
    let _ = writeln!(
        out,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text><text transform="translate(16,{:.1}) rotate(-90)" text-anchor="middle">{}</text>"#,
        CL + pw / 2.0,
        CH - 12.0,
        esc(&ch.x_label),
        CT + ph / 2.0,
        esc(&ch.y_label)
    );
    (pw, ph)
}

fn chart_legend(out: &mut String, ch: &Chart, bars: bool) {
    let mut items: Vec<(&str, &str, Key)> = ch
        .series
        .iter()
        .map(|s| {
            let key = match (bars, s.dashed) {
                (true, _) => Key::Bar,
                (false, true) => Key::Marker,
                (false, false) => Key::Line(None),
            };
            (s.name.as_str(), s.color, key)
        })
        .collect();
    for l in &ch.lines {
        items.push((l.label.as_str(), l.color, Key::Line(Some("6,3"))));
    }
    legend(out, CL, 42.0, &items);
}

fn category_labels(out: &mut String, ch: &Chart, x_of: impl Fn(usize) -> f64) {
    for (i, c) in ch.categories.iter().enumerate() {
        let _ = writeln!(
            out,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
            x_of(i),
            CH - CB + 16.0,
            esc(c)
        );
    }
}

/// A line chart over categories (evenly spaced), with the value next to each point of the
/// first series.
pub fn line_chart(ch: &Chart) -> String {
    let (lo, hi, step) = chart_range(ch);
    let mut out = String::with_capacity(16 * 1024);
    let (pw, ph) = chart_frame(&mut out, ch, lo, hi, step);
    let m = ch.categories.len().max(1);
    let x_of = |i: usize| CL + pw * (i as f64 + 0.5) / m as f64;
    let ys = |v: f64| CT + ph - (v - lo) / (hi - lo) * ph;
    category_labels(&mut out, ch, x_of);
    for (si, s) in ch.series.iter().enumerate() {
        // lines join neighbouring values only: isolated reference points stay markers
        let mut run: Vec<(f64, f64)> = Vec::new();
        for (i, v) in s.values.iter().enumerate() {
            if let Some(v) = v {
                run.push((x_of(i), ys(*v)));
            }
            if (v.is_none() || i + 1 == s.values.len()) && !run.is_empty() {
                if run.len() > 1 {
                    polyline(&mut out, &run, s.color, 1.8, s.dashed.then_some("5,3"));
                }
                run.clear();
            }
        }
        for (i, v) in s.values.iter().enumerate() {
            let Some(v) = v else { continue };
            let fill = if s.dashed { "white" } else { s.color };
            let _ = writeln!(
                out,
                r#"<circle cx="{:.1}" cy="{:.1}" r="3.5" fill="{fill}" stroke="{}" stroke-width="1.5"/>"#,
                x_of(i),
                ys(*v),
                s.color
            );
            if si == 0 {
                let _ = writeln!(
                    out,
                    r#"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="10" fill="{}">{v:.2}</text>"#,
                    x_of(i),
                    ys(*v) - 8.0,
                    s.color
                );
            }
        }
    }
    chart_legend(&mut out, ch, false);
    out.push_str("</svg>\n");
    out
}

/// Grouped bars per category, with reference lines and an optional band.
pub fn bar_chart(ch: &Chart) -> String {
    let (lo, hi, step) = chart_range(ch);
    let mut out = String::with_capacity(16 * 1024);
    let (pw, ph) = chart_frame(&mut out, ch, lo, hi, step);
    let m = ch.categories.len().max(1);
    let group = pw / m as f64;
    let ns = ch.series.len().max(1);
    let bw = group * 0.75 / ns as f64;
    let x_of = |i: usize| CL + group * (i as f64 + 0.5);
    let ys = |v: f64| CT + ph - (v - lo) / (hi - lo) * ph;
    category_labels(&mut out, ch, x_of);
    for (si, s) in ch.series.iter().enumerate() {
        for (i, v) in s.values.iter().enumerate() {
            let Some(v) = v else { continue };
            let x = x_of(i) - group * 0.375 + si as f64 * bw;
            let y = ys(v.max(lo));
            let _ = writeln!(
                out,
                r#"<rect x="{x:.1}" y="{y:.1}" width="{:.1}" height="{:.1}" fill="{}"/>"#,
                (bw - 1.0).max(0.5),
                (CT + ph - y).max(0.0),
                s.color
            );
            if ns <= 2 && m <= 12 {
                let _ = writeln!(
                    out,
                    r#"<text x="{:.1}" y="{:.1}" text-anchor="middle" font-size="9">{}</text>"#,
                    x + bw / 2.0,
                    y - 3.0,
                    label_num(*v)
                );
            }
        }
    }
    for l in &ch.lines {
        let y = ys(l.value);
        let _ = writeln!(
            out,
            r#"<line x1="{CL}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="{}" stroke-width="1.4" stroke-dasharray="6,3"/>"#,
            CL + pw,
            l.color
        );
    }
    chart_legend(&mut out, ch, true);
    out.push_str("</svg>\n");
    out
}

/// One series of a box chart: the values of each category.
#[derive(Debug, Clone)]
pub struct BoxSeries {
    pub name: String,
    pub fill: &'static str,
    pub values: Vec<Vec<f64>>,
}

/// Grouped box plots over categories.
#[derive(Debug, Clone)]
pub struct BoxChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub categories: Vec<String>,
    pub series: Vec<BoxSeries>,
}

/// Tukey box of a sample: (q1, median, q3, lower whisker, upper whisker, mean, outliers).
pub type BoxStats = (f64, f64, f64, f64, f64, f64, Vec<f64>);

/// The Tukey box of `values` (None when empty).
pub fn box_stats(values: &[f64]) -> Option<BoxStats> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    let (q1, med, q3) = (quantile(&v, 0.25)?, quantile(&v, 0.5)?, quantile(&v, 0.75)?);
    let iqr = q3 - q1;
    let (lo_f, hi_f) = (q1 - 1.5 * iqr, q3 + 1.5 * iqr);
    let inside: Vec<f64> = v
        .iter()
        .copied()
        .filter(|x| *x >= lo_f && *x <= hi_f)
        .collect();
    let lo = inside.first().copied().unwrap_or(q1).min(q1);
    let hi = inside.last().copied().unwrap_or(q3).max(q3);
    let outliers = v
        .iter()
        .copied()
        .filter(|x| *x < lo_f || *x > hi_f)
        .collect();
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    Some((q1, med, q3, lo, hi, mean, outliers))
}

/// Grouped Tukey box plots with a zero line and the number of values under each box.
pub fn box_chart(ch: &BoxChart) -> String {
    const W: f64 = 900.0;
    const H: f64 = 400.0;
    let (pw, ph) = (W - CL - CR, H - CT - CB - 14.0);
    let (mut lo, mut hi) = (0f64, 0f64);
    for s in &ch.series {
        for x in s.values.iter().flatten().filter(|x| x.is_finite()) {
            lo = lo.min(*x);
            hi = hi.max(*x);
        }
    }
    let (lo, hi, step) = tight_axis(lo, hi, 6.0);
    let mut out = String::with_capacity(32 * 1024);
    header(&mut out, W, H, &ch.title);
    y_grid(&mut out, CL, pw, CT, ph, lo, hi, step);
    let ys = |v: f64| CT + ph - (v - lo) / (hi - lo) * ph;
    let _ = writeln!(
        out,
        r##"<line x1="{CL}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#000" stroke-width="0.9"/>"##,
        ys(0.0),
        CL + pw,
        ys(0.0)
    );
    let _ = writeln!(
        out,
        r##"<rect x="{CL}" y="{CT}" width="{pw:.1}" height="{ph:.1}" fill="none" stroke="#444" stroke-width="0.8"/>"##
    );
    let m = ch.categories.len().max(1);
    let group = pw / m as f64;
    let ns = ch.series.len().max(1);
    let bw = group * 0.8 / ns as f64;
    for (i, c) in ch.categories.iter().enumerate() {
        let _ = writeln!(
            out,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
            CL + group * (i as f64 + 0.5),
            CT + ph + 28.0,
            esc(c)
        );
    }
    for (si, s) in ch.series.iter().enumerate() {
        for (i, vals) in s.values.iter().enumerate() {
            let x = CL + group * (i as f64 + 0.1) + si as f64 * bw;
            let cx = x + bw / 2.0;
            let _ = writeln!(
                out,
                r##"<text x="{cx:.1}" y="{:.1}" text-anchor="middle" font-size="8" fill="#666">{}</text>"##,
                CT + ph + 12.0,
                vals.len()
            );
            let Some((q1, med, q3, wlo, whi, mean, outliers)) = box_stats(vals) else {
                continue;
            };
            let bx = x + bw * 0.12;
            let bwid = (bw * 0.76).max(1.0);
            let _ = writeln!(
                out,
                r##"<line x1="{cx:.1}" y1="{:.1}" x2="{cx:.1}" y2="{:.1}" stroke="#222" stroke-width="0.9"/><line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#222" stroke-width="0.9"/><line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#222" stroke-width="0.9"/>"##,
                ys(whi),
                ys(wlo),
                cx - bwid / 4.0,
                ys(whi),
                cx + bwid / 4.0,
                ys(whi),
                cx - bwid / 4.0,
                ys(wlo),
                cx + bwid / 4.0,
                ys(wlo)
            );
            let _ = writeln!(
                out,
                r##"<rect x="{bx:.1}" y="{:.1}" width="{bwid:.1}" height="{:.1}" fill="{}" stroke="#222" stroke-width="0.9"/><line x1="{bx:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#000" stroke-width="1.6"/>"##,
                ys(q3),
                (ys(q1) - ys(q3)).max(0.8),
                s.fill,
                ys(med),
                bx + bwid,
                ys(med)
            );
            let (my, d) = (ys(mean), (bwid / 5.0).clamp(1.5, 3.5));
            let _ = writeln!(
                out,
                r##"<path d="M{:.1},{:.1}L{:.1},{:.1}M{:.1},{:.1}L{:.1},{:.1}" stroke="#b00" stroke-width="1.1"/>"##,
                cx - d,
                my - d,
                cx + d,
                my + d,
                cx - d,
                my + d,
                cx + d,
                my - d
            );
            for o in outliers {
                let _ = writeln!(
                    out,
                    r##"<circle cx="{cx:.1}" cy="{:.1}" r="1.8" fill="none" stroke="#222" stroke-width="0.8"/>"##,
                    ys(o)
                );
            }
        }
    }
    let _ = writeln!(
        out,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text><text transform="translate(16,{:.1}) rotate(-90)" text-anchor="middle">{}</text>"#,
        CL + pw / 2.0,
        H - 12.0,
        esc(&ch.x_label),
        CT + ph / 2.0,
        esc(&ch.y_label)
    );
    let mut items: Vec<(&str, &str, Key)> = ch
        .series
        .iter()
        .map(|s| (s.name.as_str(), s.fill, Key::Boxed))
        .collect();
    items.push(("mean", "#b00", Key::Line(None)));
    legend(&mut out, CL, 42.0, &items);
    out.push_str("</svg>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every element is closed: counts `<x` openings against `</x>` and `/>` closings.
    pub(crate) fn assert_well_formed(svg: &str) {
        assert!(svg.starts_with("<svg xmlns=\"http://www.w3.org/2000/svg\""));
        assert!(svg.trim_end().ends_with("</svg>"));
        let opens = svg.matches('<').count() - svg.matches("</").count();
        let closes = svg.matches("</").count() + svg.matches("/>").count();
        assert_eq!(opens, closes, "unbalanced tags");
        assert!(
            !svg.contains("NaN") && !svg.contains("inf"),
            "non-finite coordinate"
        );
    }

    fn chart() -> Chart {
        Chart {
            title: "MAE <per> subject".into(),
            x_label: "subject".into(),
            y_label: "N".into(),
            categories: vec!["s01".into(), "s02".into(), "s03".into()],
            series: vec![
                Series {
                    name: "ours".into(),
                    color: "#d62728",
                    values: vec![Some(20.0), None, Some(35.5)],
                    dashed: false,
                },
                Series {
                    name: "paper".into(),
                    color: "#555",
                    values: vec![Some(30.0), Some(31.0), None],
                    dashed: true,
                },
            ],
            lines: vec![RefLine {
                label: "paper overall".into(),
                value: 33.9,
                color: "#000",
            }],
            band: Some((23.5, 48.8, "paper range".into())),
        }
    }

    #[test]
    fn charts_are_well_formed() {
        let b = bar_chart(&chart());
        assert_well_formed(&b);
        assert!(b.contains("MAE &lt;per&gt; subject"));
        // 2 + 2 bars (None skipped) plus the background, frame, band and 2 legend swatches
        assert_eq!(b.matches("<rect").count(), 4 + 1 + 1 + 1 + 2);
        let l = line_chart(&chart());
        assert_well_formed(&l);
        // 4 points and the reference series' legend marker
        assert_eq!(l.matches("<circle").count(), 4 + 1);
        // no line bridges a gap: only the two neighbouring reference points are joined
        assert_eq!(l.matches("<polyline").count(), 1);
        assert!(l.contains(">35.50<"));
        // empty charts do not produce NaN
        let mut c = chart();
        c.series.clear();
        c.lines.clear();
        c.band = None;
        assert_well_formed(&line_chart(&c));
        assert_well_formed(&bar_chart(&c));
    }

    #[test]
    fn box_plots_follow_tukey() {
        // 1..=9 and an outlier at 40: q1 3, median 5.5... with 10 values
        let mut v: Vec<f64> = (1..=9).map(|x| x as f64).collect();
        v.push(40.0);
        let (q1, med, q3, lo, hi, mean, out) = box_stats(&v).unwrap();
        assert_eq!((q1, med, q3), (3.25, 5.5, 7.75));
        assert_eq!((lo, hi), (1.0, 9.0));
        assert_eq!(out, [40.0]);
        assert!((mean - 8.5).abs() < 1e-12);
        assert!(box_stats(&[]).is_none());
        let ch = BoxChart {
            title: "Δt <walking>".into(),
            x_label: "subject".into(),
            y_label: "s".into(),
            categories: vec!["s01".into(), "all".into()],
            series: vec![
                BoxSeries {
                    name: "predicted − measured".into(),
                    fill: "#555",
                    values: vec![v.clone(), vec![]],
                },
                BoxSeries {
                    name: "predicted − switch".into(),
                    fill: "#ccc",
                    values: vec![vec![-0.1, 0.2], vec![0.05]],
                },
            ],
        };
        let svg = box_chart(&ch);
        assert_well_formed(&svg);
        assert!(svg.contains("Δt &lt;walking&gt;"));
        // 3 boxes (the empty sample has none) + background + frame + 2 legend swatches
        assert_eq!(svg.matches("<rect").count(), 3 + 2 + 2);
        assert_eq!(svg.matches("<circle").count(), 1); // the outlier
        assert!(svg.contains(">10</text>") && svg.contains(">0</text>"));
    }

    #[test]
    fn simplify_keeps_spikes() {
        let p: Vec<(f64, f64)> = (0..1000)
            .map(|i| (i as f64, if i == 500 { 80.0 } else { 0.0 }))
            .collect();
        let q = simplify(&p, 0.3);
        assert!(q.len() <= 5, "{}", q.len());
        assert!(q.contains(&(500.0, 80.0)));
    }

    #[test]
    fn nice_steps() {
        assert_eq!(nice_step(30.0, 10.0), 2.0);
        assert_eq!(nice_step(900.0, 2.0), 500.0);
        assert_eq!(value_axis(0.0, 0.0, 5.0), (0.0, 1.0, 0.2));
    }
}
