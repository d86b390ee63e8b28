//! The figure of one trial, like the paper's Fig. 7: the six insole forces (left heel, mid,
//! toe, right heel, mid, toe) stacked on top, the IMU signals of each site under them, all on
//! one time axis (through `plotters`, [`exo_svg`]).

use anyhow::{Result, bail};
use exo_shared::dataset::{IMU_SUFFIXES, Trial};
use exo_shared::{FEET, MAX_CELLS, cell, side};
use exo_svg::plotters::prelude::*;
use exo_svg::{
    Area, FigureError, Key, MUTED, PanelLayout, bold, font, legend_row, render, thin, time_panel,
};

const WIDTH: u32 = 1200;
const LEFT: u32 = 78;
const RIGHT: u32 = 128;
/// The figure's title takes this much of [`TOP`].
const TITLE: u32 = 32;
const TOP: u32 = 46;
const FORCE_H: u32 = 62;
const IMU_H: u32 = 112;
const GAP: u32 = 10;
const BOTTOM: u32 = 44;
const FORCE_COLOR: RGBColor = RGBColor(0x1f, 0x5f, 0xa8);
const AXIS_COLORS: [RGBColor; 3] = [
    RGBColor(0xd6, 0x27, 0x28),
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0x1f, 0x77, 0xb4),
];

struct Panel {
    label: String,
    unit: &'static str,
    series: Vec<(String, RGBColor, Vec<f64>)>,
    height: u32,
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

    let plot_w = (WIDTH - LEFT - RIGHT) as usize;
    let height = TOP + panels.iter().map(|p| p.height + GAP).sum::<u32>() + BOTTOM;
    let title = format!("{title}: insole forces and shank IMU signals");
    Ok(render(WIDTH, height, &title, |body| {
        // one row per panel; the last one also holds the time axis
        let mut rest = body.margin(TOP - TITLE, 0, 0, 0);
        for (pi, p) in panels.iter().enumerate() {
            let last = pi + 1 == panels.len();
            let (area, below) =
                rest.split_vertically(p.height + GAP + if last { BOTTOM } else { 0 });
            draw_panel(&area, p, &ts, (t0, t1), plot_w, last)?;
            rest = below;
        }
        Ok(())
    })?)
}

/// One panel of the trial plot: its series over `t0..t1`, grid, value axis, label and unit at
/// the right, the legend of its series under them; the time axis when `last`.
fn draw_panel(
    area: &Area<'_>,
    p: &Panel,
    ts: &[f64],
    (t0, t1): (f64, f64),
    plot_w: usize,
    last: bool,
) -> Result<(), FigureError> {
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
    let layout = PanelLayout {
        left: LEFT,
        right: RIGHT,
        gap: GAP,
        time_axis: if last { BOTTOM } else { 0 },
    };
    let y_labels = if p.height > 80 { 5 } else { 3 };
    let mut chart = time_panel(area, layout, t0..t1, lo..hi, y_labels)?;
    let px = chart.plotting_area().dim_in_pixel();
    for (_, color, vals) in &p.series {
        let pts = thin(ts, vals, (&(t0..t1), &(lo..hi)), px);
        chart.draw_series(LineSeries::new(pts, color.stroke_width(1)))?;
    }
    let x = LEFT as i32 + plot_w as i32 + 8;
    area.draw(&Text::new(p.label.clone(), (x, 4), bold(11)))?;
    area.draw(&Text::new(p.unit, (x, 18), font(11).color(&MUTED)))?;
    let keys: Vec<(&str, RGBColor, Key)> = p
        .series
        .iter()
        .filter(|(name, _, _)| !name.is_empty())
        .map(|(name, color, _)| (name.as_str(), *color, Key::Line { dashed: false }))
        .collect();
    for (i, key) in keys.iter().enumerate() {
        legend_row(area, (x, 40 + 13 * i as i32), std::slice::from_ref(key))?;
    }
    Ok(())
}
