//! Histograms of hop latencies (through `plotters`, [`exo_svg`]).

use exo_svg::plotters::prelude::*;
use exo_svg::plotters::style::text_anchor::{HPos, Pos, VPos};
use exo_svg::{Area, FigureError, MUTED, bold, font, render};
use hdrhistogram::Histogram;

/// Bars of a histogram.
const BINS: usize = 40;
const BAR: RGBColor = RGBColor(0x4a, 0x7a, 0xb5);

/// Histograms of durations (ns, as recorded in [`crate::Samples`]), one `w` × `h` px panel
/// each, titled, x axis in ms, in a grid of `cols` columns: one SVG document.
pub fn histograms(
    panels: &[(&str, &Histogram<u64>)],
    cols: usize,
    w: u32,
    h: u32,
) -> Result<String, FigureError> {
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols).max(1);
    render(w * cols as u32, h * rows as u32, "", |root| {
        for ((title, values), area) in panels.iter().zip(root.split_evenly((rows, cols))) {
            panel(&area, title, values)?;
        }
        Ok(())
    })
}

/// One panel: 40 bars from the minimum to p99.9 (so one outlier does not squash it), p50 and
/// p99 as dashed lines with their values, the sample count.
fn panel(area: &Area<'_>, title: &str, values_ns: &Histogram<u64>) -> Result<(), FigureError> {
    let (w, h) = area.dim_in_pixel();
    let (w, h) = (w as i32, h as i32);
    area.draw(&Rectangle::new(
        [(0, 0), (w - 1, h - 1)],
        RGBColor(0xcc, 0xcc, 0xcc),
    ))?;
    area.draw(&Text::new(
        title.to_string(),
        (w / 2, 6),
        bold(12).pos(Pos::new(HPos::Center, VPos::Top)),
    ))?;
    if values_ns.is_empty() {
        area.draw(&Text::new(
            "no samples",
            (w / 2, h / 2),
            font(11)
                .color(&MUTED)
                .pos(Pos::new(HPos::Center, VPos::Center)),
        ))?;
        return Ok(());
    }
    let ms = |ns: u64| ns as f64 / 1e6;
    let lo = ms(values_ns.min());
    let hi = ms(values_ns.value_at_quantile(0.999)).max(lo + 1e-3);
    let mut counts = [0u64; BINS];
    for v in values_ns.iter_recorded() {
        let x = ms(values_ns.median_equivalent(v.value_iterated_to()));
        let b = (((x - lo) / (hi - lo)) * BINS as f64).max(0.0) as usize;
        counts[b.min(BINS - 1)] += v.count_at_value();
    }
    let cmax = counts.iter().copied().max().unwrap_or(1).max(1);
    let mut chart = ChartBuilder::on(area)
        .margin_top(24)
        .margin_right(12)
        .x_label_area_size(28)
        .y_label_area_size(44)
        .build_cartesian_2d(lo..hi, 0u64..cmax)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(4)
        .y_labels(3)
        .x_desc("ms")
        .label_style(font(10))
        .axis_desc_style(font(10))
        .draw()?;
    let bw = (hi - lo) / BINS as f64;
    chart.draw_series(counts.iter().enumerate().map(|(i, &c)| {
        let x0 = lo + i as f64 * bw;
        Rectangle::new([(x0, 0), (x0 + bw * 0.9, c)], BAR.filled())
    }))?;
    let q = |p: f64| ms(values_ns.value_at_quantile(p)).clamp(lo, hi);
    for (p, color, row) in [
        (0.5, RGBColor(0x22, 0xaa, 0x22), 0),
        (0.99, RGBColor(0xdd, 0x22, 0x22), 1),
    ] {
        let x = q(p);
        // a label near the right edge goes left of its line (it would be cut off)
        let right_half = (x - lo) / (hi - lo) > 0.6;
        chart.draw_series(DashedLineSeries::new(
            [(x, 0), (x, cmax)],
            3,
            2,
            color.stroke_width(1),
        ))?;
        chart.draw_series(std::iter::once(
            EmptyElement::at((x, cmax))
                + Text::new(
                    format!(
                        "p{} {:.3}",
                        (p * 100.0) as u32,
                        ms(values_ns.value_at_quantile(p))
                    ),
                    (if right_half { -3 } else { 3 }, 2 + 12 * row),
                    font(10).color(&color).pos(Pos::new(
                        if right_half { HPos::Right } else { HPos::Left },
                        VPos::Top,
                    )),
                ),
        ))?;
    }
    area.draw(&Text::new(
        format!("n={}", values_ns.len()),
        (6, 6),
        font(10).color(&MUTED),
    ))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_is_svg_with_bars_and_percentiles() {
        let mut v = crate::Samples::default();
        for i in 0..1000 {
            v.push(1_000_000 + i * 1000);
        }
        let p50 = v.summary().p50_ns as f64 / 1e6;
        assert!((p50 - 1.5).abs() < 0.002, "{p50}");
        let empty = crate::Samples::default();
        let doc = histograms(
            &[("a<b", v.histogram()), ("empty", empty.histogram())],
            2,
            300,
            150,
        )
        .unwrap();
        assert!(doc.starts_with("<svg") && doc.trim_end().ends_with("</svg>"));
        assert!(
            doc.contains(r#"width="600" height="150""#),
            "two panels side by side"
        );
        let texts = exo_svg::texts(&doc);
        for t in [
            "a&lt;b",
            "empty",
            "no samples",
            "n=1000",
            &format!("p50 {p50:.3}"),
        ] {
            assert!(texts.contains(&t), "{t}: {texts:?}");
        }
        assert_eq!(doc.matches(r##"fill="#4A7AB5""##).count(), BINS);
    }
}
