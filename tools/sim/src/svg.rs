//! A hand-written SVG figure of one trial, like the paper's Fig. 7: the six insole forces
//! (left heel, mid, toe, right heel, mid, toe) stacked on top, the IMU signals of each site
//! under them, all on one time axis. Plain polylines, axes and labels: renders anywhere.

use std::fmt::Write as _;

use anyhow::{Result, bail};
use exo_shared::dataset::{IMU_SUFFIXES, Trial};
use exo_shared::{FEET, MAX_CELLS, cell, side};

const WIDTH: f64 = 1200.0;
const LEFT: f64 = 78.0;
const RIGHT: f64 = 128.0;
const TOP: f64 = 46.0;
const FORCE_H: f64 = 62.0;
const IMU_H: f64 = 112.0;
const GAP: f64 = 10.0;
const BOTTOM: f64 = 44.0;
const FORCE_COLOR: &str = "#1f5fa8";
const AXIS_COLORS: [&str; 3] = ["#d62728", "#2ca02c", "#1f77b4"];

struct Panel {
    label: String,
    unit: &'static str,
    series: Vec<(String, &'static str, Vec<f64>)>,
    height: f64,
}

/// "Nice" tick step for a range spanning `span` with about `n` ticks.
fn nice_step(span: f64, n: f64) -> f64 {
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

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// The SVG text of `trial` between `from_s` and `to_s` (defaults: the whole trial).
pub fn plot_trial(
    trial: &Trial,
    title: &str,
    from_s: Option<f64>,
    to_s: Option<f64>,
) -> Result<String> {
    if trial.is_empty() {
        bail!("the trial has no rows");
    }
    let t_first = trial.t[0];
    let t_last = *trial.t.last().unwrap();
    let t0 = from_s.unwrap_or(t_first).max(t_first);
    let t1 = to_s.unwrap_or(t_last).min(t_last);
    if t1 <= t0 {
        bail!("empty time window {t0:.2}..{t1:.2} s (the trial spans {t_first:.2}..{t_last:.2} s)");
    }
    let rows: Vec<usize> = (0..trial.len())
        .filter(|&r| trial.t[r] >= t0 && trial.t[r] <= t1)
        .collect();
    let ts: Vec<f64> = rows.iter().map(|&r| trial.t[r]).collect();

    let mut panels = Vec::new();
    for foot in 0..FEET {
        for slot in 0..MAX_CELLS {
            if trial.has_force(foot, slot) {
                let v = rows
                    .iter()
                    .map(|&r| trial.force[r][foot][slot] as f64)
                    .collect();
                panels.push(Panel {
                    label: format!("{} {}", side::NAMES[foot], cell::NAMES[slot]),
                    unit: "N",
                    series: vec![(String::new(), FORCE_COLOR, v)],
                    height: FORCE_H,
                });
            }
        }
    }
    for (s, site) in trial.sites.iter().enumerate() {
        for (group, unit, off) in [("acc", "m/s²", 0usize), ("gyr", "rad/s", 3)] {
            let series = (0..3)
                .map(|k| {
                    let name = IMU_SUFFIXES[off + k]
                        .rsplit('_')
                        .next()
                        .unwrap_or("")
                        .to_string();
                    let v = rows
                        .iter()
                        .map(|&r| trial.imu[r][s][off + k] as f64)
                        .collect();
                    (name, AXIS_COLORS[k], v)
                })
                .collect();
            panels.push(Panel {
                label: format!("{site} {group}"),
                unit,
                series,
                height: IMU_H,
            });
        }
    }

    let plot_w = WIDTH - LEFT - RIGHT;
    let height = TOP + panels.iter().map(|p| p.height + GAP).sum::<f64>() + BOTTOM;
    let xs = |t: f64| LEFT + (t - t0) / (t1 - t0) * plot_w;
    let mut out = String::with_capacity(64 * 1024);
    let _ = writeln!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{height:.0}" viewBox="0 0 {WIDTH} {height:.0}" font-family="Helvetica, Arial, sans-serif" font-size="11">"#
    );
    let _ = writeln!(out, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        out,
        r#"<text x="{LEFT}" y="24" font-size="15" font-weight="bold">{}</text>"#,
        esc(&format!("{title}: insole forces and shank IMU signals"))
    );
    let t_step = nice_step(t1 - t0, 10.0);
    let mut y = TOP;
    for (pi, p) in panels.iter().enumerate() {
        let h = p.height;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (_, _, v) in &p.series {
            for &x in v {
                lo = lo.min(x);
                hi = hi.max(x);
            }
        }
        if p.unit == "N" {
            lo = lo.min(0.0);
        }
        if !lo.is_finite() || !hi.is_finite() {
            (lo, hi) = (0.0, 1.0);
        } else if hi <= lo {
            hi = lo + 1.0;
        }
        let step = nice_step(hi - lo, if h > 80.0 { 4.0 } else { 2.0 });
        let lo = (lo / step).floor() * step;
        let hi = (hi / step).ceil() * step;
        let ys = |v: f64| y + h - (v - lo) / (hi - lo) * h;
        // frame, grid and ticks
        let _ = writeln!(
            out,
            r##"<rect x="{LEFT}" y="{y:.1}" width="{plot_w:.1}" height="{h:.1}" fill="none" stroke="#444" stroke-width="0.8"/>"##
        );
        let mut tk = (t0 / t_step).ceil() * t_step;
        while tk <= t1 + 1e-9 {
            let x = xs(tk);
            let _ = writeln!(
                out,
                r##"<line x1="{x:.1}" y1="{y:.1}" x2="{x:.1}" y2="{:.1}" stroke="#ddd" stroke-width="0.6"/>"##,
                y + h
            );
            if pi + 1 == panels.len() {
                let _ = writeln!(
                    out,
                    r#"<text x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
                    y + h + 14.0,
                    fmt_num(tk)
                );
            }
            tk += t_step;
        }
        let mut v = lo;
        while v <= hi + step * 1e-6 {
            let yy = ys(v);
            let _ = writeln!(
                out,
                r##"<line x1="{LEFT}" y1="{yy:.1}" x2="{:.1}" y2="{yy:.1}" stroke="#eee" stroke-width="0.6"/>"##,
                LEFT + plot_w
            );
            let _ = writeln!(
                out,
                r#"<text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"#,
                LEFT - 4.0,
                yy + 4.0,
                fmt_num(v)
            );
            v += step;
        }
        // label
        let _ = writeln!(
            out,
            r##"<text x="{:.1}" y="{:.1}" font-weight="bold">{}</text><text x="{:.1}" y="{:.1}" fill="#555">{}</text>"##,
            LEFT + plot_w + 8.0,
            y + 14.0,
            esc(&p.label),
            LEFT + plot_w + 8.0,
            y + 28.0,
            esc(p.unit)
        );
        // series
        for (si, (name, color, vals)) in p.series.iter().enumerate() {
            let px: Vec<(f64, f64)> = decimate(&ts, vals, plot_w as usize)
                .into_iter()
                .map(|(x, v)| (xs(x), ys(v)))
                .collect();
            let mut pts = String::with_capacity(px.len() * 12);
            for (x, y) in simplify(&px, 0.35) {
                let _ = write!(pts, "{x:.1},{y:.1} ");
            }
            let _ = writeln!(
                out,
                r#"<polyline fill="none" stroke="{color}" stroke-width="1" stroke-linejoin="round" points="{}"/>"#,
                pts.trim_end()
            );
            if !name.is_empty() {
                let ly = y + 44.0 + 13.0 * si as f64;
                let lx = LEFT + plot_w + 8.0;
                let _ = writeln!(
                    out,
                    r#"<line x1="{lx:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{color}" stroke-width="2"/><text x="{:.1}" y="{:.1}">{}</text>"#,
                    ly - 4.0,
                    lx + 16.0,
                    ly - 4.0,
                    lx + 20.0,
                    ly,
                    esc(name)
                );
            }
        }
        y += h + GAP;
    }
    let _ = writeln!(
        out,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">time (s)</text>"#,
        LEFT + plot_w / 2.0,
        y + 26.0
    );
    out.push_str("</svg>\n");
    Ok(out)
}

fn fmt_num(v: f64) -> String {
    let r = (v * 1000.0).round() / 1000.0;
    if r == 0.0 {
        "0".into()
    } else if r.fract() == 0.0 {
        format!("{r:.0}")
    } else {
        format!("{r}")
    }
}

/// Keeps every point when there are few; otherwise the first, min, max and last of each pixel
/// column, so peaks survive.
fn decimate(ts: &[f64], vs: &[f64], columns: usize) -> Vec<(f64, f64)> {
    if ts.len() <= 4 * columns.max(1) {
        return ts.iter().copied().zip(vs.iter().copied()).collect();
    }
    let (t0, t1) = (ts[0], ts[ts.len() - 1]);
    let mut out = Vec::with_capacity(4 * columns);
    let mut i = 0;
    for c in 0..columns {
        let edge = t0 + (t1 - t0) * (c + 1) as f64 / columns as f64;
        let start = i;
        while i < ts.len() && (ts[i] <= edge || c + 1 == columns) {
            i += 1;
        }
        if i == start {
            continue;
        }
        let seg = start..i;
        let (mut imin, mut imax) = (start, start);
        for j in seg.clone() {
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
fn simplify(p: &[(f64, f64)], eps: f64) -> Vec<(f64, f64)> {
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
        let (x0, y0) = p[a];
        let (x1, y1) = p[b];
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
    fn nice_steps() {
        assert_eq!(nice_step(30.0, 10.0), 2.0);
        assert_eq!(nice_step(900.0, 2.0), 500.0);
        assert_eq!(nice_step(8.0, 4.0), 2.0);
    }
}
