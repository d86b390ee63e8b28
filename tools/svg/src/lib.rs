//! SVG drawing primitives shared by the project's figure writers: `exo-sim`'s trial plots,
//! `exo-eval`'s result figures and `exo-observe`'s latency histograms.
//!
//! Plain text out (no dependency, renders anywhere): escaping, tick steps, number labels, and
//! the two reductions that keep a long trace small without losing its shape, [`decimate`]
//! (per pixel column) and [`simplify`] (Ramer–Douglas–Peucker), then [`polyline`].

use std::fmt::Write as _;

/// Escapes text for SVG (element text and attribute values).
pub fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// A "nice" tick step (1, 2 or 5 × 10^k) for a range `span` with about `n` ticks.
pub fn nice_step(span: f64, n: f64) -> f64 {
    let raw = (span / n).max(1e-9);
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    let nice = if f < 1.5 {
        1.0
    } else if f < 3.5 {
        2.0
    } else if f < 7.5 {
        5.0
    } else {
        10.0
    };
    nice * mag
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
    if p.len() < 3 {
        return p.to_vec();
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
    p.iter()
        .zip(&keep)
        .filter(|(_, k)| **k)
        .map(|(q, _)| *q)
        .collect()
}

/// Appends a `<polyline>` through `pts` (pixel coordinates, 0.1 px), optionally dashed
/// (`dash` is a `stroke-dasharray`).
pub fn polyline(out: &mut String, pts: &[(f64, f64)], color: &str, width: f64, dash: Option<&str>) {
    let mut s = String::with_capacity(pts.len() * 12);
    for (x, y) in pts {
        let _ = write!(s, "{x:.1},{y:.1} ");
    }
    let dash = dash
        .map(|d| format!(r#" stroke-dasharray="{}""#, esc(d)))
        .unwrap_or_default();
    let _ = writeln!(
        out,
        r#"<polyline fill="none" stroke="{}" stroke-width="{width}" stroke-linejoin="round"{dash} points="{}"/>"#,
        esc(color),
        s.trim_end()
    );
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
    fn nice_steps_and_labels() {
        assert_eq!(nice_step(30.0, 10.0), 2.0);
        assert_eq!(nice_step(900.0, 2.0), 500.0);
        assert_eq!(nice_step(8.0, 4.0), 2.0);
        assert_eq!(fmt_num(-0.0001), "0");
        assert_eq!(fmt_num(2.0), "2");
        assert_eq!(fmt_num(0.12345), "0.123");
    }

    #[test]
    fn text_and_polylines_are_escaped() {
        assert_eq!(esc(r#"a<b & "c">"#), "a&lt;b &amp; &quot;c&quot;&gt;");
        let mut s = String::new();
        polyline(
            &mut s,
            &[(1.0, 2.04), (3.0, 4.06)],
            "#123456",
            1.5,
            Some("5,3"),
        );
        assert_eq!(
            s,
            "<polyline fill=\"none\" stroke=\"#123456\" stroke-width=\"1.5\" \
             stroke-linejoin=\"round\" stroke-dasharray=\"5,3\" points=\"1.0,2.0 3.0,4.1\"/>\n"
        );
    }
}
