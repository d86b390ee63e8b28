//! A hand-written SVG figure of one trial, like the paper's Fig. 7: the six insole forces
//! (left heel, mid, toe, right heel, mid, toe) stacked on top, the IMU signals of each site
//! under them, all on one time axis. Plain polylines, axes and labels: renders anywhere.

use std::fmt::Write as _;

use anyhow::{Result, bail};
use exo_shared::dataset::{IMU_SUFFIXES, Trial};
use exo_shared::{FEET, MAX_CELLS, cell, side};
use exo_svg::{decimate, esc, fmt_num, nice_step, polyline, simplify};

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
            polyline(&mut out, &simplify(&px, 0.35), color, 1.0, None);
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
