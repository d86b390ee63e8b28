//! The evaluation's figures, through `plotters` ([`exo_svg`]):
//!
//! * [`trace_figure`]: the paper's Fig. 7: measured (blue, dashed) and predicted (red) force of
//!   every cell of one trial, with the measured (black, dashed) and predicted (red) assist
//!   timings of the cell's foot as vertical lines, and switch presses (blue) when present;
//! * [`line_chart`]: the n- and s-curves (categorical x axis, one line per series);
//! * [`bar_chart`]: grouped bars per subject with reference lines and an optional band;
//! * [`box_chart`]: the paper's Fig. 12: grouped box plots of signed time differences per
//!   subject (Tukey boxes: quartiles, median, whiskers to the furthest value within 1.5 IQR,
//!   outliers as dots, the mean as a cross).

use std::ops::Range;

use exo_predict::model::parse_cell_name;
use exo_shared::payload::event;
use exo_svg::plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint};
use exo_svg::plotters::coord::types::RangedCoordf64;
use exo_svg::plotters::prelude::*;
use exo_svg::plotters::style::text_anchor::{HPos, Pos, VPos};
use exo_svg::{
    Area, FRAME, FigureError, GRID, Key, MUTED, PanelLayout, bold, fmt_num, font, legend_row,
    render, thin, time_panel,
};

use crate::timing::{TrialTiming, presses, quantile};
use crate::trace::TrialRun;

const MEASURED: RGBColor = RGBColor(0x1f, 0x5f, 0xa8);
const PREDICTED: RGBColor = RGBColor(0xd6, 0x27, 0x28);
const SWITCH: RGBColor = RGBColor(0x1f, 0x77, 0xb4);
const MEAN: RGBColor = RGBColor(0xbb, 0x00, 0x00);
const BAND: RGBColor = RGBColor(0x99, 0x99, 0x99);
/// The figure's title takes this much of the top margin.
const TITLE: u32 = 32;
/// Where the legend row sits under the title.
const LEGEND_Y: i32 = 8;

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

/// A value range for `lo..hi` with a 4 % margin (a unit range when empty or not finite).
fn padded(lo: f64, hi: f64) -> Range<f64> {
    if !lo.is_finite() || !hi.is_finite() {
        return 0.0..1.0;
    }
    if hi <= lo {
        return lo..lo + 1.0;
    }
    let m = (hi - lo) * 0.04;
    lo - m..hi + m
}

/// The paper's Fig. 7 for `run` between `from_s` and `to_s`.
pub fn trace_figure(
    run: &TrialRun,
    timing: &TrialTiming,
    from_s: f64,
    to_s: f64,
    title: &str,
) -> Result<String, FigureError> {
    const WIDTH: u32 = 1100;
    const TOP: u32 = 58;
    const PANEL: u32 = 82;
    const GAP: u32 = 10;
    const BOTTOM: u32 = 44;
    let k = run.n_cells();
    let height = TOP + k as u32 * (PANEL + GAP) + BOTTOM;
    let mut items = vec![
        ("measured force", MEASURED, Key::Line { dashed: true }),
        ("predicted force", PREDICTED, Key::Line { dashed: false }),
        ("measured assist timing", BLACK, Key::Line { dashed: true }),
        (
            "predicted assist timing",
            PREDICTED,
            Key::Line { dashed: false },
        ),
    ];
    if run.switch.is_some() {
        items.push(("switch", SWITCH, Key::Line { dashed: false }));
    }
    let view = TraceView::new(run, from_s, to_s);
    render(WIDTH, height, title, |body| {
        legend_row(body, (TRACE_LEFT as i32, LEGEND_Y), &items)?;
        let mut rest = body.margin(TOP - TITLE, 0, 0, 0);
        for c in 0..k {
            let last = c + 1 == k;
            let (area, below) = rest.split_vertically(PANEL + GAP + if last { BOTTOM } else { 0 });
            view.panel(&area, timing, c, GAP, if last { BOTTOM } else { 0 })?;
            rest = below;
        }
        Ok(())
    })
}

const TRACE_LEFT: u32 = 64;
const TRACE_RIGHT: u32 = 110;

/// The frames of a trial a trace figure shows.
struct TraceView<'a> {
    run: &'a TrialRun,
    from_s: f64,
    to_s: f64,
    rows: Vec<usize>,
    ts: Vec<f64>,
    switch_frames: Vec<usize>,
}

impl<'a> TraceView<'a> {
    fn new(run: &'a TrialRun, from_s: f64, to_s: f64) -> Self {
        let in_view = |i: usize| run.t[i] >= from_s && run.t[i] <= to_s;
        let rows: Vec<usize> = (0..run.frames()).filter(|&i| in_view(i)).collect();
        let ts = rows.iter().map(|&i| run.t[i]).collect();
        let switch_frames = run
            .switch
            .as_deref()
            .map(presses)
            .unwrap_or_default()
            .into_iter()
            .filter(|&i| in_view(i))
            .collect();
        Self {
            run,
            from_s,
            to_s,
            rows,
            ts,
            switch_frames,
        }
    }

    fn in_view(&self, i: usize) -> bool {
        self.run.t[i] >= self.from_s && self.run.t[i] <= self.to_s
    }

    /// The panel of cell `c`: its two forces, the timing lines of its foot, the switch presses.
    fn panel(
        &self,
        area: &Area<'_>,
        timing: &TrialTiming,
        c: usize,
        gap: u32,
        x_axis: u32,
    ) -> Result<(), FigureError> {
        let (run, k) = (self.run, self.run.n_cells());
        let column = |vals: &[f32]| -> Vec<f64> {
            self.rows.iter().map(|&i| vals[i * k + c] as f64).collect()
        };
        let (measured, predicted) = (column(&run.measured), column(&run.predicted));
        let (mut lo, mut hi) = (0f64, f64::NEG_INFINITY);
        for v in measured.iter().chain(&predicted) {
            lo = lo.min(*v);
            hi = hi.max(*v);
        }
        let span = (self.to_s - self.from_s).max(1e-9);
        let layout = PanelLayout {
            left: TRACE_LEFT,
            right: TRACE_RIGHT,
            gap,
            time_axis: x_axis,
        };
        let t = self.from_s..self.from_s + span;
        let mut chart = time_panel(area, layout, t, padded(lo, hi), 4)?;
        let y = chart.y_range();
        let vline = |t: f64| vec![(t, y.start), (t, y.end)];
        // predicted first: a measured (dashed, black) line on the same frame stays visible
        if let Some(f) = parse_cell_name(&run.cells[c]).map(|(f, _)| f) {
            let bit = event::swing_onset(f);
            chart.draw_series(
                self.rows
                    .iter()
                    .filter(|&&i| run.events_predicted[i] & bit != 0)
                    .map(|&i| PathElement::new(vline(run.t[i]), PREDICTED.stroke_width(2))),
            )?;
            for o in timing
                .onsets
                .iter()
                .filter(|o| o.foot == f && self.in_view(o.measured))
            {
                chart.draw_series(DashedLineSeries::new(
                    vline(run.t[o.measured]),
                    4,
                    3,
                    BLACK.stroke_width(1),
                ))?;
            }
        }
        chart.draw_series(
            self.switch_frames
                .iter()
                .map(|&i| PathElement::new(vline(run.t[i]), SWITCH.mix(0.8).stroke_width(1))),
        )?;
        let (x, px) = (chart.x_range(), chart.plotting_area().dim_in_pixel());
        let fit = |v: &[f64]| thin(&self.ts, v, (&x, &y), px);
        chart.draw_series(DashedLineSeries::new(
            fit(&measured),
            5,
            3,
            MEASURED.stroke_width(1),
        ))?;
        chart.draw_series(LineSeries::new(fit(&predicted), PREDICTED.stroke_width(1)))?;
        let (w, _) = area.dim_in_pixel();
        let x = (w - TRACE_RIGHT) as i32 + 8;
        area.draw(&Text::new(run.cells[c].replace('_', " "), (x, 6), bold(11)))?;
        area.draw(&Text::new("N", (x, 20), font(11).color(&MUTED)))?;
        Ok(())
    }
}

/// One series of a chart: a value per category (None: no point or bar).
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub color: RGBColor,
    pub values: Vec<Option<f64>>,
    /// Reference data: hollow markers (line charts; joined by a dashed line where neighbours).
    pub dashed: bool,
}

/// A horizontal reference line across a bar chart.
#[derive(Debug, Clone)]
pub struct RefLine {
    pub label: String,
    pub value: f64,
    pub color: RGBColor,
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

const CW: u32 = 640;
const CH: u32 = 380;
const CL: u32 = 64;
const CR: u32 = 20;
const CT: u32 = 58;
const CB: u32 = 52;

/// The value range of a line or bar chart: from 0 to 8 % above the highest value, line or band.
fn chart_range(ch: &Chart) -> Range<f64> {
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
    if !hi.is_finite() || hi <= 0.0 {
        return 0.0..1.0;
    }
    0.0..hi * 1.08
}

/// A category axis over `0..m`: category `i` spans `i..i + 1`, its label and tick at the
/// middle (bars and boxes of a group sit at fractions of it).
struct Categories {
    x: RangedCoordf64,
    m: usize,
}

impl Categories {
    fn new(m: usize) -> Self {
        let m = m.max(1);
        Self {
            x: (0.0..m as f64).into(),
            m,
        }
    }
}

impl Ranged for Categories {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.x.map(value, limit)
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            return Vec::new();
        }
        (0..self.m).map(|i| i as f64 + 0.5).collect()
    }

    fn range(&self) -> Range<f64> {
        self.x.range()
    }
}

type CategoryChart<'a, 'b> =
    ChartContext<'a, SVGBackend<'b>, Cartesian2d<Categories, RangedCoordf64>>;

/// The frame of a chart over `categories` with values `y`: axes, grid, labels.
fn category_chart<'a, 'b>(
    area: &'a Area<'b>,
    categories: &[String],
    y: Range<f64>,
    (x_label, y_label): (&str, &str),
    top: u32,
) -> Result<CategoryChart<'a, 'b>, FigureError> {
    let mut chart = ChartBuilder::on(area)
        .margin_top(top)
        .margin_right(CR)
        .y_label_area_size(CL)
        .x_label_area_size(CB)
        .build_cartesian_2d(Categories::new(categories.len()), y)?;
    let name = |v: &f64| {
        categories
            .get(v.floor().max(0.0) as usize)
            .cloned()
            .unwrap_or_default()
    };
    chart
        .configure_mesh()
        .disable_x_mesh()
        .light_line_style(TRANSPARENT)
        .bold_line_style(GRID)
        .y_labels(6)
        .x_label_formatter(&name)
        .y_label_formatter(&|v| fmt_num(*v))
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(font(11))
        .axis_desc_style(font(11))
        .draw()?;
    Ok(chart)
}

/// The chart's legend row (series, then reference lines) and its band.
fn chart_extras(
    body: &Area<'_>,
    chart: &mut CategoryChart<'_, '_>,
    ch: &Chart,
    bars: bool,
) -> Result<(), FigureError> {
    if let Some((a, b, label)) = &ch.band {
        let m = ch.categories.len().max(1) as f64;
        chart.draw_series(std::iter::once(Rectangle::new(
            [(0.0, *a), (m, *b)],
            BAND.mix(0.15).filled(),
        )))?;
        chart.draw_series(std::iter::once(Text::new(
            label.clone(),
            (m - 0.02, *b),
            font(11).color(&MUTED).pos(Pos::new(HPos::Right, VPos::Top)),
        )))?;
    }
    let mut items: Vec<(&str, RGBColor, Key)> = ch
        .series
        .iter()
        .map(|s| {
            let key = match (bars, s.dashed) {
                (true, _) => Key::Bar,
                (false, true) => Key::Marker,
                (false, false) => Key::Line { dashed: false },
            };
            (s.name.as_str(), s.color, key)
        })
        .collect();
    for l in &ch.lines {
        items.push((l.label.as_str(), l.color, Key::Line { dashed: true }));
    }
    legend_row(body, (CL as i32, LEGEND_Y), &items)
}

/// A line chart over categories (evenly spaced), with the value next to each point of the
/// first series.
pub fn line_chart(ch: &Chart) -> Result<String, FigureError> {
    render(CW, CH, &ch.title, |body| {
        let mut chart = category_chart(
            body,
            &ch.categories,
            chart_range(ch),
            (&ch.x_label, &ch.y_label),
            CT - TITLE,
        )?;
        chart_extras(body, &mut chart, ch, false)?;
        let x_of = |i: usize| i as f64 + 0.5;
        for (si, s) in ch.series.iter().enumerate() {
            // lines join neighbouring values only: isolated reference points stay markers
            let mut run: Vec<(f64, f64)> = Vec::new();
            for (i, v) in s.values.iter().enumerate() {
                if let Some(v) = v {
                    run.push((x_of(i), *v));
                }
                if (v.is_none() || i + 1 == s.values.len()) && !run.is_empty() {
                    if run.len() > 1 {
                        let style = s.color.stroke_width(2);
                        if s.dashed {
                            chart.draw_series(DashedLineSeries::new(run.clone(), 5, 3, style))?;
                        } else {
                            chart.draw_series(LineSeries::new(run.clone(), style))?;
                        }
                    }
                    run.clear();
                }
            }
            let points = s
                .values
                .iter()
                .enumerate()
                .filter_map(|(i, v)| v.map(|v| (x_of(i), v)));
            for (x, v) in points {
                let marker = if s.dashed {
                    Circle::new((x, v), 3, s.color.stroke_width(2))
                } else {
                    Circle::new((x, v), 3, s.color.filled())
                };
                chart.draw_series(std::iter::once(marker))?;
                if si == 0 {
                    chart.draw_series(std::iter::once(Text::new(
                        format!("{v:.2}"),
                        (x, v),
                        font(10)
                            .color(&s.color)
                            .pos(Pos::new(HPos::Center, VPos::Bottom)),
                    )))?;
                }
            }
        }
        Ok(())
    })
}

/// Grouped bars per category, with reference lines and an optional band.
pub fn bar_chart(ch: &Chart) -> Result<String, FigureError> {
    render(CW, CH, &ch.title, |body| {
        let y = chart_range(ch);
        let mut chart = category_chart(
            body,
            &ch.categories,
            y.clone(),
            (&ch.x_label, &ch.y_label),
            CT - TITLE,
        )?;
        chart_extras(body, &mut chart, ch, true)?;
        let m = ch.categories.len().max(1);
        let ns = ch.series.len().max(1);
        let bw = 0.75 / ns as f64;
        for (si, s) in ch.series.iter().enumerate() {
            for (i, v) in s.values.iter().enumerate() {
                let Some(v) = *v else { continue };
                let x = i as f64 + 0.125 + si as f64 * bw;
                let top = v.max(y.start);
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(x, y.start), (x + bw * 0.95, top)],
                    s.color.filled(),
                )))?;
                if ns <= 2 && m <= 12 {
                    chart.draw_series(std::iter::once(Text::new(
                        label_num(v),
                        (x + bw / 2.0, top),
                        font(9).pos(Pos::new(HPos::Center, VPos::Bottom)),
                    )))?;
                }
            }
        }
        for l in &ch.lines {
            chart.draw_series(DashedLineSeries::new(
                [(0.0, l.value), (m as f64, l.value)],
                6,
                3,
                l.color.stroke_width(1),
            ))?;
        }
        Ok(())
    })
}

/// One series of a box chart: the values of each category.
#[derive(Debug, Clone)]
pub struct BoxSeries {
    pub name: String,
    pub fill: RGBColor,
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
pub fn box_chart(ch: &BoxChart) -> Result<String, FigureError> {
    const W: u32 = 900;
    const H: u32 = 400;
    let (mut lo, mut hi) = (0f64, 0f64);
    for s in &ch.series {
        for x in s.values.iter().flatten().filter(|x| x.is_finite()) {
            lo = lo.min(*x);
            hi = hi.max(*x);
        }
    }
    render(W, H, &ch.title, |body| {
        let mut chart = category_chart(
            body,
            &ch.categories,
            padded(lo, hi),
            (&ch.x_label, &ch.y_label),
            CT - TITLE,
        )?;
        let y = chart.y_range();
        let m = ch.categories.len().max(1) as f64;
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(0.0, 0.0), (m, 0.0)],
            BLACK.stroke_width(1),
        )))?;
        let ns = ch.series.len().max(1);
        let bw = 0.8 / ns as f64;
        for (si, s) in ch.series.iter().enumerate() {
            for (i, vals) in s.values.iter().enumerate() {
                let x = i as f64 + 0.1 + si as f64 * bw;
                let cx = x + bw / 2.0;
                // the number of values, under the box at the bottom of the plot
                chart.draw_series(std::iter::once(Text::new(
                    vals.len().to_string(),
                    (cx, y.start),
                    font(8)
                        .color(&MUTED)
                        .pos(Pos::new(HPos::Center, VPos::Bottom)),
                )))?;
                let Some(b) = box_stats(vals) else {
                    continue;
                };
                draw_box(&mut chart, (x + bw * 0.12, cx, x + bw * 0.88), &b, s.fill)?;
            }
        }
        let mut items: Vec<(&str, RGBColor, Key)> = ch
            .series
            .iter()
            .map(|s| (s.name.as_str(), s.fill, Key::Boxed))
            .collect();
        items.push(("mean", MEAN, Key::Line { dashed: false }));
        legend_row(body, (CL as i32, LEGEND_Y), &items)
    })
}

/// One Tukey box from `x0` to `x1` around `cx`: whiskers with caps, the box, the median, the
/// mean as a cross, the outliers as circles.
fn draw_box(
    chart: &mut CategoryChart<'_, '_>,
    (x0, cx, x1): (f64, f64, f64),
    &(q1, med, q3, wlo, whi, mean, ref outliers): &BoxStats,
    fill: RGBColor,
) -> Result<(), FigureError> {
    let line = FRAME.stroke_width(1);
    let cap = (x1 - x0) / 4.0;
    chart.draw_series([
        PathElement::new(vec![(cx, wlo), (cx, whi)], line),
        PathElement::new(vec![(cx - cap, whi), (cx + cap, whi)], line),
        PathElement::new(vec![(cx - cap, wlo), (cx + cap, wlo)], line),
    ])?;
    chart.draw_series([
        Rectangle::new([(x0, q1), (x1, q3)], fill.filled()),
        Rectangle::new([(x0, q1), (x1, q3)], line),
    ])?;
    chart.draw_series(std::iter::once(PathElement::new(
        vec![(x0, med), (x1, med)],
        BLACK.stroke_width(2),
    )))?;
    chart.draw_series(std::iter::once(
        EmptyElement::at((cx, mean))
            + PathElement::new(vec![(-3, -3), (3, 3)], MEAN.stroke_width(1))
            + PathElement::new(vec![(-3, 3), (3, -3)], MEAN.stroke_width(1)),
    ))?;
    chart.draw_series(
        outliers
            .iter()
            .map(|&o| Circle::new((cx, o), 2, FRAME.stroke_width(1))),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every element is closed: counts `<x` openings against `</x>` and `/>` closings.
    pub(crate) fn assert_well_formed(svg: &str) {
        assert!(svg.starts_with("<svg ") && svg.contains(r#"xmlns="http://www.w3.org/2000/svg""#));
        assert!(svg.trim_end().ends_with("</svg>"));
        let opens = svg.matches('<').count() - svg.matches("</").count();
        let closes = svg.matches("</").count() + svg.matches("/>").count();
        assert_eq!(opens, closes, "unbalanced tags");
        assert!(
            !svg.contains("NaN") && !svg.contains("inf"),
            "non-finite coordinate"
        );
    }

    /// How many `<tag` elements carry `attr`.
    fn count(svg: &str, tag: &str, attr: &str) -> usize {
        svg.split('<')
            .filter(|e| e.starts_with(tag) && e.contains(attr))
            .count()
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
                    color: RGBColor(0xd6, 0x27, 0x28),
                    values: vec![Some(20.0), None, Some(35.5)],
                    dashed: false,
                },
                Series {
                    name: "paper".into(),
                    color: RGBColor(0x55, 0x55, 0x55),
                    values: vec![Some(30.0), Some(31.0), None],
                    dashed: true,
                },
            ],
            lines: vec![RefLine {
                label: "paper overall".into(),
                value: 33.9,
                color: BLACK,
            }],
            band: Some((23.5, 48.8, "paper range".into())),
        }
    }

    #[test]
    fn charts_are_well_formed() {
        let b = bar_chart(&chart()).unwrap();
        assert_well_formed(&b);
        let texts = exo_svg::texts(&b);
        for t in [
            "MAE &lt;per&gt; subject",
            "s01",
            "s03",
            "paper range",
            "35.5",
            "N",
        ] {
            assert!(texts.contains(&t), "{t}: {texts:?}");
        }
        // 2 bars each (None skipped) and a legend swatch
        assert_eq!(count(&b, "rect", r##"fill="#D62728""##), 2 + 1);
        assert_eq!(count(&b, "rect", r##"fill="#555555""##), 2 + 1);
        let l = line_chart(&chart()).unwrap();
        assert_well_formed(&l);
        // 4 points and the reference series' legend marker
        assert_eq!(l.matches("<circle").count(), 4 + 1);
        // no line bridges a gap: "ours" has no neighbours, so only its legend key is a line
        assert_eq!(count(&l, "polyline", r##"stroke="#D62728""##), 1);
        assert!(count(&l, "polyline", r##"stroke="#555555""##) >= 1);
        assert!(exo_svg::texts(&l).contains(&"35.50"));
        // empty charts do not produce NaN
        let mut c = chart();
        c.series.clear();
        c.lines.clear();
        c.band = None;
        assert_well_formed(&line_chart(&c).unwrap());
        assert_well_formed(&bar_chart(&c).unwrap());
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
                    fill: RGBColor(0x55, 0x55, 0x55),
                    values: vec![v.clone(), vec![]],
                },
                BoxSeries {
                    name: "predicted − switch".into(),
                    fill: RGBColor(0xcc, 0xcc, 0xcc),
                    values: vec![vec![-0.1, 0.2], vec![0.05]],
                },
            ],
        };
        let svg = box_chart(&ch).unwrap();
        assert_well_formed(&svg);
        let texts = exo_svg::texts(&svg);
        for t in ["Δt &lt;walking&gt;", "s01", "all", "10", "0", "mean"] {
            assert!(texts.contains(&t), "{t}: {texts:?}");
        }
        // one box (the empty sample has none) + its legend swatch; two boxes + swatch
        assert_eq!(count(&svg, "rect", r##"fill="#555555""##), 1 + 1);
        assert_eq!(count(&svg, "rect", r##"fill="#CCCCCC""##), 2 + 1);
        assert_eq!(svg.matches("<circle").count(), 1); // the outlier
    }

    #[test]
    fn ranges_are_padded_and_never_empty() {
        assert_eq!(padded(0.0, 100.0), -4.0..104.0);
        assert_eq!(padded(5.0, 5.0), 5.0..6.0);
        assert_eq!(padded(f64::NAN, 1.0), 0.0..1.0);
        let mut c = chart();
        c.series.clear();
        c.lines.clear();
        c.band = None;
        assert_eq!(chart_range(&c), 0.0..1.0);
        assert!((chart_range(&chart()).end - 48.8 * 1.08).abs() < 1e-9);
    }
}
