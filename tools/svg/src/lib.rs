//! What the project's figures share (`exo-sim`'s trial plot, `exo-eval`'s result figures, the
//! latency-probe's histograms), drawn through `plotters`' SVG backend: [`render`] (a white page,
//! a title, the drawing, the SVG text back), the typeface and palette, a row of legend keys
//! ([`legend_row`]) and [`thin`], which keeps a long trace small without losing its peaks; tick labels
//! ([`fmt_num`]).

use std::ops::Range;

pub use plotters;
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// The drawing area of a figure.
pub type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

/// Drawing a figure failed (plotters' error, kept as the source).
#[derive(Debug, thiserror::Error)]
#[error("drawing the figure")]
pub struct FigureError(#[source] Box<dyn std::error::Error + Send + Sync>);

impl<E: std::error::Error + Send + Sync + 'static> From<DrawingAreaErrorKind<E>> for FigureError {
    fn from(e: DrawingAreaErrorKind<E>) -> Self {
        Self(Box::new(e))
    }
}

/// plotters' SVG backend writes a font's size divided by this.
const SVG_FONT_SCALE: f64 = 1.24;

/// The typeface of every figure, `size` px as rendered.
pub fn font(size: u32) -> TextStyle<'static> {
    (
        "Helvetica, Arial, sans-serif",
        f64::from(size) * SVG_FONT_SCALE,
    )
        .into_font()
        .into()
}

/// [`font`] in bold.
pub fn bold(size: u32) -> TextStyle<'static> {
    (
        "Helvetica, Arial, sans-serif",
        f64::from(size) * SVG_FONT_SCALE,
    )
        .into_font()
        .style(FontStyle::Bold)
        .into()
}

/// The text of every `<text>` element of `svg`, in order (trimmed, still escaped): what a
/// figure says, for tests and checks.
pub fn texts(svg: &str) -> Vec<&str> {
    svg.split("<text")
        .skip(1)
        .filter_map(|t| {
            let body = &t[t.find('>')? + 1..];
            Some(body[..body.find("</text>")?].trim())
        })
        .collect()
}

/// Grid lines.
pub const GRID: RGBColor = RGBColor(0xe6, 0xe6, 0xe6);
/// Plot frames and box outlines.
pub const FRAME: RGBColor = RGBColor(0x44, 0x44, 0x44);
/// Secondary text (units, counts).
pub const MUTED: RGBColor = RGBColor(0x66, 0x66, 0x66);

/// A `w` × `h` px figure: a white page with `title` (bold, at the top left; none when empty),
/// `draw` on the area below it; returns the SVG document.
pub fn render(
    w: u32,
    h: u32,
    title: &str,
    draw: impl FnOnce(&Area<'_>) -> Result<(), FigureError>,
) -> Result<String, FigureError> {
    let mut out = String::with_capacity(64 * 1024);
    {
        let root = SVGBackend::with_string(&mut out, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let body = if title.is_empty() {
            root.clone()
        } else {
            root.draw(&Text::new(title.to_string(), (20, 10), bold(14)))?;
            root.margin(32, 0, 0, 0)
        };
        draw(&body)?;
        root.present()?;
    }
    Ok(out)
}

/// A chart over time (s) and a value, as the stacked panels of the trial plots are.
pub type TimeChart<'a, 'b> =
    ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Where a [`time_panel`] sits in its area, px: the value labels at the left, the space kept at
/// the right (labels), below it (the gap to the next panel) and for the time axis (0: none).
#[derive(Debug, Clone, Copy)]
pub struct PanelLayout {
    pub left: u32,
    pub right: u32,
    pub gap: u32,
    pub time_axis: u32,
}

/// One panel of a stack over time: `t` × `y` in `area`, light grid, about `y_labels` value
/// labels, the time axis ("time (s)") only when the layout has room for it.
pub fn time_panel<'a, 'b>(
    area: &'a Area<'b>,
    layout: PanelLayout,
    t: Range<f64>,
    y: Range<f64>,
    y_labels: usize,
) -> Result<TimeChart<'a, 'b>, FigureError> {
    let mut chart = ChartBuilder::on(area)
        .margin_bottom(layout.gap)
        .margin_right(layout.right)
        .y_label_area_size(layout.left)
        .x_label_area_size(layout.time_axis)
        .build_cartesian_2d(t, y)?;
    chart
        .configure_mesh()
        .x_labels(10)
        .y_labels(y_labels)
        .x_desc(if layout.time_axis > 0 { "time (s)" } else { "" })
        .light_line_style(TRANSPARENT)
        .bold_line_style(GRID)
        .x_label_formatter(&|v| fmt_num(*v))
        .y_label_formatter(&|v| fmt_num(*v))
        .label_style(font(11))
        .draw()?;
    Ok(chart)
}

/// How a legend entry is drawn.
#[derive(Debug, Clone, Copy)]
pub enum Key {
    /// A line, dashed or solid.
    Line { dashed: bool },
    /// A filled swatch.
    Bar,
    /// A filled swatch with an outline (box plots: a white box stays visible).
    Boxed,
    /// A hollow marker (isolated reference points).
    Marker,
}

/// A row of legend entries from `(x, y)` (px in `area`, `y` the text's middle).
pub fn legend_row(
    area: &Area<'_>,
    (x, y): (i32, i32),
    items: &[(&str, RGBColor, Key)],
) -> Result<(), FigureError> {
    let mut x = x;
    for &(label, color, key) in items {
        match key {
            Key::Bar => area.draw(&Rectangle::new(
                [(x, y - 5), (x + 14, y + 4)],
                color.filled(),
            ))?,
            Key::Boxed => {
                area.draw(&Rectangle::new(
                    [(x, y - 5), (x + 14, y + 4)],
                    color.filled(),
                ))?;
                area.draw(&Rectangle::new([(x, y - 5), (x + 14, y + 4)], FRAME))?;
            }
            Key::Marker => area.draw(&Circle::new((x + 9, y), 3, color.stroke_width(2)))?,
            Key::Line { dashed: false } => area.draw(&PathElement::new(
                vec![(x, y), (x + 18, y)],
                color.stroke_width(2),
            ))?,
            Key::Line { dashed: true } => area.draw(&DashedPathElement::new(
                vec![(x, y), (x + 18, y)],
                4,
                3,
                color.stroke_width(2),
            ))?,
        }
        area.draw(&Text::new(
            label.to_string(),
            (x + 22, y),
            font(11).pos(Pos::new(HPos::Left, VPos::Center)),
        ))?;
        x += 30 + (6.2 * label.chars().count() as f64) as i32;
    }
    Ok(())
}

/// A tick label: rounded to 3 decimals, no trailing zeros, "0" for zero (and −0).
pub fn fmt_num(v: f64) -> String {
    let r = (v * 1000.0).round() / 1000.0;
    if r == 0.0 {
        "0".into()
    } else if r.fract() == 0.0 {
        format!("{r:.0}")
    } else {
        format!("{r}")
    }
}

/// The points of a trace `ts`/`vs` worth drawing in a plot `w_px` × `h_px` wide showing
/// `x` × `y`: [`decimate`]d to the pixel columns, then [`simplify`]d to within 0.35 px (a flat
/// stretch costs a few points, a peak stays).
pub fn thin(
    ts: &[f64],
    vs: &[f64],
    (x, y): (&std::ops::Range<f64>, &std::ops::Range<f64>),
    (w_px, h_px): (u32, u32),
) -> Vec<(f64, f64)> {
    let pts = decimate(ts, vs, w_px.max(1) as usize);
    let sx = f64::from(w_px) / (x.end - x.start).abs().max(1e-12);
    let sy = f64::from(h_px) / (y.end - y.start).abs().max(1e-12);
    let px: Vec<(f64, f64)> = pts.iter().map(|&(t, v)| (t * sx, v * sy)).collect();
    let keep = rdp_keep(&px, 0.35);
    pts.into_iter()
        .zip(keep)
        .filter(|(_, k)| *k)
        .map(|(q, _)| q)
        .collect()
}

/// Keeps every point when there are few; otherwise the first, min, max and last of each of
/// `columns` pixel columns, so peaks survive. `ts` must be sorted.
pub fn decimate(ts: &[f64], vs: &[f64], columns: usize) -> Vec<(f64, f64)> {
    let n = ts.len().min(vs.len());
    let (ts, vs) = (&ts[..n], &vs[..n]);
    if n <= 4 * columns.max(1) {
        return ts.iter().copied().zip(vs.iter().copied()).collect();
    }
    let (t0, t1) = (ts[0], ts[n - 1]);
    let mut out = Vec::with_capacity(4 * columns);
    let mut i = 0;
    for c in 0..columns {
        let edge = t0 + (t1 - t0) * (c + 1) as f64 / columns as f64;
        let start = i;
        while i < n && (ts[i] <= edge || c + 1 == columns) {
            i += 1;
        }
        if i == start {
            continue;
        }
        let (mut imin, mut imax) = (start, start);
        for j in start..i {
            if vs[j] < vs[imin] {
                imin = j;
            }
            if vs[j] > vs[imax] {
                imax = j;
            }
        }
        let mut idx = [start, imin, imax, i - 1];
        idx.sort_unstable();
        let mut last = usize::MAX;
        for j in idx {
            if j != last {
                out.push((ts[j], vs[j]));
                last = j;
            }
        }
    }
    out
}

/// Ramer–Douglas–Peucker: drops the points closer than `eps` pixels to the line through their
/// kept neighbours (flat stretches shrink to a few points, the shape stays within `eps`).
pub fn simplify(p: &[(f64, f64)], eps: f64) -> Vec<(f64, f64)> {
    p.iter()
        .zip(rdp_keep(p, eps))
        .filter(|(_, k)| *k)
        .map(|(q, _)| *q)
        .collect()
}

/// Which points of `p` [`simplify`] keeps.
fn rdp_keep(p: &[(f64, f64)], eps: f64) -> Vec<bool> {
    if p.len() < 3 {
        return vec![true; p.len()];
    }
    let mut keep = vec![false; p.len()];
    keep[0] = true;
    keep[p.len() - 1] = true;
    let mut stack = vec![(0usize, p.len() - 1)];
    while let Some((a, b)) = stack.pop() {
        if b <= a + 1 {
            continue;
        }
        let ((x0, y0), (x1, y1)) = (p[a], p[b]);
        let (dx, dy) = (x1 - x0, y1 - y0);
        let len = (dx * dx + dy * dy).sqrt().max(1e-12);
        let (mut best, mut dmax) = (a, -1.0);
        for (i, &(x, y)) in p.iter().enumerate().take(b).skip(a + 1) {
            let d = ((x - x0) * dy - (y - y0) * dx).abs() / len;
            if d > dmax {
                (best, dmax) = (i, d);
            }
        }
        if dmax > eps {
            keep[best] = true;
            stack.push((a, best));
            stack.push((best, b));
        }
    }
    keep
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_extremes() {
        let ts: Vec<f64> = (0..10_000).map(|i| i as f64 * 0.001).collect();
        let mut vs = vec![0.0; ts.len()];
        vs[5_003] = 9.0;
        vs[7_777] = -4.0;
        let d = decimate(&ts, &vs, 100);
        assert!(d.len() <= 400);
        assert!(d.iter().any(|p| p.1 == 9.0) && d.iter().any(|p| p.1 == -4.0));
        assert!(d.windows(2).all(|w| w[0].0 < w[1].0));
        // Few points: all kept; mismatched lengths: the common part.
        assert_eq!(decimate(&ts[..10], &vs[..8], 100).len(), 8);
    }

    #[test]
    fn simplification_stays_close() {
        let p: Vec<(f64, f64)> = (0..2000)
            .map(|i| {
                let x = i as f64 * 0.5;
                (
                    x,
                    if (400.0..420.0).contains(&x) {
                        50.0
                    } else {
                        (x * 0.01).sin()
                    },
                )
            })
            .collect();
        let q = simplify(&p, 0.35);
        assert!(q.len() < p.len() / 5, "{}", q.len());
        assert!(q.iter().any(|v| v.1 == 50.0), "the spike survives");
        assert_eq!(q.first(), p.first());
        assert_eq!(q.last(), p.last());
    }

    #[test]
    fn labels_and_thinning() {
        assert_eq!(fmt_num(-0.0001), "0");
        assert_eq!(fmt_num(2.0), "2");
        assert_eq!(fmt_num(0.12345), "0.123");
        let ts: Vec<f64> = (0..3000).map(|i| i as f64 * 0.01).collect();
        let mut vs = vec![0.0; ts.len()];
        vs[1234] = 500.0;
        let t = thin(&ts, &vs, (&(0.0..30.0), &(0.0..600.0)), (1000, 80));
        assert!(t.len() < 20, "{}", t.len());
        assert!(t.contains(&(ts[1234], 500.0)), "the peak stays");
        assert_eq!((t[0], *t.last().unwrap()), ((0.0, 0.0), (ts[2999], 0.0)));
    }

    #[test]
    fn a_figure_is_one_escaped_svg_document() {
        let svg = render(200, 100, "a<b & c", |area| {
            legend_row(
                area,
                (10, 10),
                &[
                    ("line", RED, Key::Line { dashed: false }),
                    ("dashed", RED, Key::Line { dashed: true }),
                    ("bar", BLUE, Key::Bar),
                    ("box", WHITE, Key::Boxed),
                    ("marker", BLACK, Key::Marker),
                ],
            )
        })
        .unwrap();
        assert!(svg.starts_with("<svg ") && svg.contains(r#"xmlns="http://www.w3.org/2000/svg""#));
        assert!(svg.trim_end().ends_with("</svg>"));
        assert!(!svg.contains("a<b"));
        assert_eq!(
            texts(&svg),
            ["a&lt;b &amp; c", "line", "dashed", "bar", "box", "marker"]
        );
        assert!(
            svg.contains(r#"font-size="14""#),
            "sizes as rendered: {svg}"
        );
        assert_eq!(svg.matches("<circle").count(), 1);
    }
}
