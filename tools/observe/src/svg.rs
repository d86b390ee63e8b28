//! Small hand-written SVG figures: histograms of hop latencies.

use std::fmt::Write as _;

use exo_svg::esc;
use hdrhistogram::Histogram;

/// A histogram of durations (ns, as recorded in [`crate::Samples`]) as an SVG panel `w` × `h`
/// px, titled `title`, x axis in ms.
pub fn histogram(title: &str, values_ns: &Histogram<u64>, w: f64, h: f64) -> String {
    let mut s = String::new();
    let (ml, mr, mt, mb) = (50.0, 10.0, 24.0, 34.0);
    let _ = write!(
        s,
        r##"<g><rect width="{w}" height="{h}" fill="white" stroke="#ccc"/><text x="{}" y="16" font-size="12" text-anchor="middle" font-family="sans-serif">{}</text>"##,
        w / 2.0,
        esc(title)
    );
    if values_ns.is_empty() {
        let _ = write!(
            s,
            r##"<text x="{}" y="{}" font-size="11" text-anchor="middle" fill="#888" font-family="sans-serif">no samples</text></g>"##,
            w / 2.0,
            h / 2.0
        );
        return s;
    }
    let ms = |ns: u64| ns as f64 / 1e6;
    // range: up to p99.9 so one outlier does not squash the plot
    let lo = ms(values_ns.min());
    let hi = ms(values_ns.value_at_quantile(0.999)).max(lo + 1e-3);
    let bins = 40usize;
    let mut counts = vec![0u64; bins];
    for v in values_ns.iter_recorded() {
        let x = ms(values_ns.median_equivalent(v.value_iterated_to()));
        let b = ((((x - lo) / (hi - lo)) * bins as f64).max(0.0)) as usize;
        counts[b.min(bins - 1)] += v.count_at_value();
    }
    let cmax = *counts.iter().max().unwrap() as f64;
    let pw = w - ml - mr;
    let ph = h - mt - mb;
    let bw = pw / bins as f64;
    for (i, &c) in counts.iter().enumerate() {
        let bh = ph * c as f64 / cmax;
        let _ = write!(
            s,
            r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="#4a7ab5"/>"##,
            ml + i as f64 * bw,
            mt + ph - bh,
            (bw - 1.0).max(0.5),
            bh
        );
    }
    let q = |p: f64| ms(values_ns.value_at_quantile(p));
    for (p, color) in [(0.5, "#2a2"), (0.99, "#d22")] {
        let x = ml + pw * ((q(p) - lo) / (hi - lo)).clamp(0.0, 1.0);
        let _ = write!(
            s,
            r##"<line x1="{x:.1}" y1="{mt}" x2="{x:.1}" y2="{:.1}" stroke="{color}" stroke-dasharray="3,2"/><text x="{:.1}" y="{:.1}" font-size="10" fill="{color}" font-family="sans-serif">p{} {:.3}</text>"##,
            mt + ph,
            x + 2.0,
            mt + 10.0 + if p > 0.9 { 12.0 } else { 0.0 },
            (p * 100.0) as u32,
            q(p)
        );
    }
    let _ = write!(
        s,
        r##"<line x1="{ml}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="black"/><text x="{ml}" y="{:.1}" font-size="10" font-family="sans-serif">{lo:.3}</text><text x="{:.1}" y="{:.1}" font-size="10" text-anchor="end" font-family="sans-serif">{hi:.3} ms</text><text x="8" y="{:.1}" font-size="10" font-family="sans-serif">n={}</text></g>"##,
        mt + ph,
        ml + pw,
        mt + ph,
        mt + ph + 14.0,
        ml + pw,
        mt + ph + 14.0,
        mt + 12.0,
        values_ns.len()
    );
    s
}

/// Panels stacked in a grid of `cols` columns, as one SVG document.
pub fn grid(panels: &[String], cols: usize, w: f64, h: f64) -> String {
    let rows = panels.len().div_ceil(cols.max(1));
    let mut s = format!(
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{}" height="{}" viewBox="0 0 {} {}">"##,
        w * cols as f64,
        h * rows as f64,
        w * cols as f64,
        h * rows as f64
    );
    for (i, p) in panels.iter().enumerate() {
        let _ = write!(
            s,
            r##"<g transform="translate({},{})">{p}</g>"##,
            (i % cols) as f64 * w,
            (i / cols) as f64 * h
        );
    }
    s.push_str("</svg>\n");
    s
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
        let doc = grid(
            &[
                histogram("a<b", v.histogram(), 300.0, 150.0),
                histogram("empty", empty.histogram(), 300.0, 150.0),
            ],
            2,
            300.0,
            150.0,
        );
        assert!(doc.starts_with("<svg"));
        assert!(doc.contains("a&lt;b"));
        assert!(doc.contains(&format!("p50 {p50:.3}")), "{doc}");
        assert!(doc.contains("n=1000"), "{doc}");
        assert!(doc.contains("no samples"));
        assert_eq!(doc.matches("fill=\"#4a7ab5\"").count(), 40);
    }
}
