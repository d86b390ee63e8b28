//! The outputs of a run, all in one directory:
//!
//! * `metrics.json`: the whole [`Report`] (settings, sweep, per-subject and pooled scores,
//!   timing, the paper's numbers);
//! * `results.md`: markdown tables, our numbers next to the paper's;
//! * `frames_<subject>_<trial>.csv`: per frame of at most two test trials, `t`, then
//!   `<cell>_measured` and `<cell>_predicted` (N) per cell, `swing_onset_measured` and
//!   `swing_onset_predicted` (bit 1 left, bit 2 right) and `assist_switch` when present;
//! * `trace.svg` (Fig. 7), `n_curve.svg` and `s_curve.svg` (with a sweep), `subject_mae.svg`
//!   and `subject_timing.svg`;
//! * with an `assist_switch` column, the paper's Fig. 12: `switch_timing_walking.svg` and
//!   `switch_timing_start.svg`, box plots per subject and for all of them of predicted −
//!   measured, predicted − switch and measured − switch.

use std::fmt::Write as _;
use std::path::Path;

use exo_shared::payload::event;

use crate::metrics::{self, Report, SweepPoint};
use crate::svg::{self, BoxChart, BoxSeries, Chart, RefLine, Series};
use crate::timing::{SwitchDiffs, TimingStats, TrialTiming, switch_diffs};
use crate::trace::TrialRun;
use crate::{EvalError, paper};
use exo_svg::plotters::style::{BLACK, RGBColor};

const OURS: RGBColor = RGBColor(0xd6, 0x27, 0x28);
const OURS2: RGBColor = RGBColor(0x1f, 0x5f, 0xa8);
const PAPER: RGBColor = RGBColor(0x55, 0x55, 0x55);

fn write(dir: &Path, name: &str, text: &str, files: &mut Vec<String>) -> Result<(), EvalError> {
    let p = dir.join(name);
    std::fs::write(&p, text).map_err(|e| EvalError::io(&p, e))?;
    files.push(name.to_string());
    Ok(())
}

/// Writes every output of `report` into `dir` and records the file names in `report.files`.
pub fn write_all(
    dir: &Path,
    report: &mut Report,
    runs: &[TrialRun],
    timings: &[TrialTiming],
    trace: usize,
    csv: &[usize],
) -> Result<(), EvalError> {
    let mut files = Vec::new();
    for &i in csv.iter().take(2) {
        let r = &runs[i];
        write(
            dir,
            &format!("frames_{}_{}.csv", r.subject, r.trial),
            &frames_csv(r),
            &mut files,
        )?;
    }
    let tr = &runs[trace];
    let title = format!(
        "{}: measured and predicted plantar force (n = {}, s = {}) and assist timing",
        tr.label(),
        tr.n,
        tr.s
    );
    write(
        dir,
        "trace.svg",
        &svg::trace_figure(
            tr,
            &timings[trace],
            report.trace.from_s,
            report.trace.to_s,
            &title,
        )?,
        &mut files,
    )?;
    if let Some(sw) = &report.sweep {
        let (n_chart, s_chart) = curve_charts(&sw.n_curve, &sw.s_curve);
        write(dir, "n_curve.svg", &svg::line_chart(&n_chart)?, &mut files)?;
        write(dir, "s_curve.svg", &svg::line_chart(&s_chart)?, &mut files)?;
    }
    let (mae_chart, timing_chart) = subject_charts(report);
    write(
        dir,
        "subject_mae.svg",
        &svg::bar_chart(&mae_chart)?,
        &mut files,
    )?;
    write(
        dir,
        "subject_timing.svg",
        &svg::bar_chart(&timing_chart)?,
        &mut files,
    )?;
    if report.dataset.switch_column {
        let (walking, start) = switch_charts(report, runs, timings);
        write(
            dir,
            "switch_timing_walking.svg",
            &svg::box_chart(&walking)?,
            &mut files,
        )?;
        write(
            dir,
            "switch_timing_start.svg",
            &svg::box_chart(&start)?,
            &mut files,
        )?;
    }
    files.push("results.md".into());
    files.push("metrics.json".into());
    report.files = files.clone();
    let mut f2 = Vec::new();
    let mut md = markdown(report);
    md.push_str(&more_results(dir));
    write(dir, "results.md", &md, &mut f2)?;
    let json = serde_json::to_string_pretty(&*report).map_err(|e| EvalError::Io {
        path: dir.join("metrics.json"),
        error: std::io::Error::other(e),
    })?;
    write(dir, "metrics.json", &json, &mut f2)?;
    Ok(())
}

/// The per-frame CSV of one run.
pub fn frames_csv(r: &TrialRun) -> String {
    let k = r.n_cells();
    let mut s = String::with_capacity(r.frames() * (12 + 16 * k));
    s.push('t');
    for c in &r.cells {
        let _ = write!(s, ",{c}_measured,{c}_predicted");
    }
    s.push_str(",swing_onset_measured,swing_onset_predicted");
    if r.switch.is_some() {
        s.push_str(",assist_switch");
    }
    s.push('\n');
    let onsets = event::SWING_ONSET_LEFT | event::SWING_ONSET_RIGHT;
    for i in 0..r.frames() {
        let _ = write!(s, "{:.3}", r.t[i]);
        for c in 0..k {
            let _ = write!(
                s,
                ",{:.1},{:.1}",
                r.measured[i * k + c],
                r.predicted[i * k + c]
            );
        }
        let _ = write!(
            s,
            ",{},{}",
            r.events_measured[i] & onsets,
            r.events_predicted[i] & onsets
        );
        if let Some(sw) = &r.switch {
            let _ = write!(s, ",{}", sw[i]);
        }
        s.push('\n');
    }
    s
}

fn curve_charts(n_curve: &[SweepPoint], s_curve: &[SweepPoint]) -> (Chart, Chart) {
    let chart = |points: &[SweepPoint],
                 param: fn(&SweepPoint) -> usize,
                 first: usize,
                 last: usize,
                 ends: (f64, f64),
                 title: &str,
                 x_label: &str| {
        let pct: Vec<Option<f64>> = points.iter().map(|p| p.mae_pct_bw).collect();
        let use_pct = pct.iter().all(|v| v.is_some());
        let ours: Vec<Option<f64>> = if use_pct {
            pct
        } else {
            points.iter().map(|p| Some(p.mae_n)).collect()
        };
        let mut series = vec![Series {
            name: if use_pct {
                "ours (% body weight)".into()
            } else {
                "ours (N: no body mass)".into()
            },
            color: OURS,
            values: ours,
            dashed: false,
        }];
        if use_pct {
            series.push(Series {
                name: "paper (end points in the text)".into(),
                color: PAPER,
                values: points
                    .iter()
                    .map(|p| {
                        if param(p) == first {
                            Some(ends.0)
                        } else if param(p) == last {
                            Some(ends.1)
                        } else {
                            None
                        }
                    })
                    .collect(),
                dashed: true,
            });
        }
        Chart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: if use_pct {
                "mean absolute error (% body weight)".into()
            } else {
                "mean absolute error (N)".into()
            },
            categories: points.iter().map(|p| param(p).to_string()).collect(),
            series,
            lines: vec![],
            band: None,
        }
    };
    (
        chart(
            n_curve,
            |p| p.n,
            paper::N_VALUES[0],
            paper::N_VALUES[paper::N_VALUES.len() - 1],
            paper::N_CURVE_PCT_BW,
            "Prediction error against the input window n (s = 20)",
            "n (frames of 10 ms)",
        ),
        chart(
            s_curve,
            |p| p.s,
            paper::S_VALUES[0],
            paper::S_VALUES[paper::S_VALUES.len() - 1],
            paper::S_CURVE_PCT_BW,
            "Prediction error against the horizon s (n = 20)",
            "s (frames of 10 ms)",
        ),
    )
}

fn subject_charts(report: &Report) -> (Chart, Chart) {
    let ev = &report.evaluation;
    let cats: Vec<String> = ev.subjects.iter().map(|s| s.subject.clone()).collect();
    let mae = Chart {
        title: "Mean absolute error per subject (test trials)".into(),
        x_label: "subject".into(),
        y_label: "mean absolute error (N)".into(),
        categories: cats.clone(),
        series: vec![Series {
            name: "ours".into(),
            color: OURS,
            values: ev.subjects.iter().map(|s| Some(s.scores.mae_n)).collect(),
            dashed: false,
        }],
        lines: vec![
            RefLine {
                label: format!("ours, all ({:.1} N)", ev.overall.mae_n),
                value: ev.overall.mae_n,
                color: OURS,
            },
            RefLine {
                label: format!("paper, all ({} N)", paper::MAE_OVERALL_N),
                value: paper::MAE_OVERALL_N,
                color: BLACK,
            },
        ],
        band: Some((
            paper::MAE_SUBJECT_RANGE_N.0,
            paper::MAE_SUBJECT_RANGE_N.1,
            format!(
                "paper per-subject range {}–{} N",
                paper::MAE_SUBJECT_RANGE_N.0,
                paper::MAE_SUBJECT_RANGE_N.1
            ),
        )),
    };
    let timing = Chart {
        title: "Assist timing, mean |predicted − measured| per subject".into(),
        x_label: "subject".into(),
        y_label: "mean |Δt| (s)".into(),
        categories: cats,
        series: vec![
            Series {
                name: "walking".into(),
                color: OURS2,
                values: ev
                    .subjects
                    .iter()
                    .map(|s| s.scores.walking.mean_abs_s)
                    .collect(),
                dashed: false,
            },
            Series {
                name: "start of walking".into(),
                color: OURS,
                values: ev
                    .subjects
                    .iter()
                    .map(|s| s.scores.start.mean_abs_s)
                    .collect(),
                dashed: false,
            },
        ],
        lines: vec![
            RefLine {
                label: format!("paper walking {} s", paper::TIMING_WALKING_S),
                value: paper::TIMING_WALKING_S,
                color: OURS2,
            },
            RefLine {
                label: format!("paper start {} s", paper::TIMING_START_S),
                value: paper::TIMING_START_S,
                color: OURS,
            },
        ],
        band: None,
    };
    (mae, timing)
}

/// Box fills of the Fig. 12 comparisons: the paper's dark grey (predicted − measured) and light
/// grey (predicted − switch), and white for measured − switch.
const BOX_FILLS: [RGBColor; 3] = [
    RGBColor(0x66, 0x66, 0x66),
    RGBColor(0xc8, 0xc8, 0xc8),
    RGBColor(0xff, 0xff, 0xff),
];

/// The Fig. 12 box plots, walking and start of walking: per subject and all subjects pooled.
fn switch_charts(
    report: &Report,
    runs: &[TrialRun],
    timings: &[TrialTiming],
) -> (BoxChart, BoxChart) {
    let subjects = &report.dataset.subjects;
    let mut groups: Vec<(String, SwitchDiffs)> = subjects
        .iter()
        .filter_map(|id| {
            let t: Vec<&TrialTiming> = runs
                .iter()
                .zip(timings)
                .filter(|(r, _)| &r.subject == id)
                .map(|(_, t)| t)
                .collect();
            (!t.is_empty()).then(|| (id.clone(), switch_diffs(t)))
        })
        .collect();
    groups.push(("all".into(), switch_diffs(timings)));
    let chart = |start: bool| {
        let pick = |f: fn(&SwitchDiffs) -> &crate::timing::Diffs| {
            groups
                .iter()
                .map(|(_, d)| {
                    let d = f(d);
                    if start {
                        d.start.clone()
                    } else {
                        d.walking.clone()
                    }
                })
                .collect::<Vec<_>>()
        };
        BoxChart {
            title: format!(
                "Assist timing differences {} (Fig. 12{})",
                if start {
                    "at the start of walking"
                } else {
                    "while walking"
                },
                if start { "b" } else { "a" }
            ),
            x_label: "subject (the number of values under each box)".into(),
            y_label: "Δt (s), positive: the onset comes later".into(),
            categories: groups.iter().map(|(c, _)| c.clone()).collect(),
            series: vec![
                BoxSeries {
                    name: "predicted − measured onset".into(),
                    fill: BOX_FILLS[0],
                    values: pick(|d| &d.predicted_measured),
                },
                BoxSeries {
                    name: "predicted onset − switch".into(),
                    fill: BOX_FILLS[1],
                    values: pick(|d| &d.predicted_switch),
                },
                BoxSeries {
                    name: "measured onset − switch".into(),
                    fill: BOX_FILLS[2],
                    values: pick(|d| &d.measured_switch),
                },
            ],
        }
    };
    (chart(false), chart(true))
}

/// A row of the experiment 2 table: n, mean, sd, quartiles, mean |Δt|, missed.
fn dist_row(name: &str, t: &TimingStats, paper: &str) -> String {
    format!(
        "| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {paper} |\n",
        t.matched,
        opt(t.mean_s, 3),
        opt(t.sd_s, 3),
        opt(t.q1_s, 3),
        opt(t.median_s, 3),
        opt(t.q3_s, 3),
        opt(t.mean_abs_s, 3),
        t.missed
    )
}

const DIST_HEADER: &str = "| Δt | n | mean (s) | sd (s) | q1 (s) | median (s) | q3 (s) | mean \\|Δt\\| (s) | unmatched | paper mean \\|Δt\\| (s) |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";

fn window_row(name: &str, w: &crate::summary::WindowError) -> String {
    format!(
        "| {name} | {} | {} | {} | {} | {} | {} |\n",
        w.windows,
        w.frames,
        opt(w.mae_n, 1),
        opt(w.mae_pct_bw, 2),
        w.outside_frames,
        opt(w.outside_mae_n, 1)
    )
}

fn opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v:.digits$}"),
        _ => "–".into(),
    }
}

fn timing_row(name: &str, t: &TimingStats, paper: &str) -> String {
    format!(
        "| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {paper} |\n",
        t.events,
        t.matched,
        t.missed,
        opt(t.mean_abs_s, 3),
        opt(t.mean_s, 3),
        opt(t.median_abs_s, 3),
        opt(t.p90_abs_s, 3),
        opt(t.max_abs_s, 3)
    )
}

const TIMING_HEADER: &str = "| | events | matched | missed | mean \\|Δt\\| (s) | mean Δt (s) | median \\|Δt\\| (s) | p90 \\|Δt\\| (s) | max \\|Δt\\| (s) | paper mean \\|Δt\\| (s) |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";

fn curve_table(md: &mut String, points: &[SweepPoint], n_curve: bool) {
    let (first, last, ends) = if n_curve {
        (
            paper::N_VALUES[0],
            *paper::N_VALUES.last().unwrap_or(&0),
            paper::N_CURVE_PCT_BW,
        )
    } else {
        (
            paper::S_VALUES[0],
            *paper::S_VALUES.last().unwrap_or(&0),
            paper::S_CURVE_PCT_BW,
        )
    };
    let name = if n_curve { "n" } else { "s" };
    let _ = writeln!(
        md,
        "| {name} | {} (s) | MAE (N) | MAE (% BW) | RMSE (N) | onset \\|Δt\\| (ms) | onsets matched / missed | best epoch / run | training windows | training (s) | paper (% BW) |",
        if n_curve { "window" } else { "horizon" }
    );
    md.push_str("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for p in points {
        let v = if n_curve { p.n } else { p.s };
        let paper_v = if v == first {
            format!("{}", ends.0)
        } else if v == last {
            format!("{}", ends.1)
        } else {
            "–".into()
        };
        let _ = writeln!(
            md,
            "| {v} | {:.2} | {:.1} | {} | {:.1} | {} | {} / {} | {} / {} | {} | {:.0} | {paper_v} |",
            v as f64 / exo_shared::dataset::FRAME_RATE_HZ,
            p.mae_n,
            opt(p.mae_pct_bw, 2),
            p.rmse_n,
            opt(p.onset_abs_ms, 0),
            p.onsets_matched,
            p.onsets_missed,
            p.best_epoch,
            p.epochs_run,
            p.train_windows,
            p.train_secs
        );
    }
}

/// The pages beside `results.md` that say more, with what each one holds: those of them that
/// exist in `dir` (the repository's `docs/results/` has them all), as a last section.
pub const MORE_RESULTS: [(&str, &str); 5] = [
    (
        "crossval.md",
        "k-fold over trials and over subjects with the project's training defaults, beside the paper and real people; per-wearer fine-tuning",
    ),
    (
        "experiment2.md",
        "experiment 2: the switch timing (Fig. 12) and the force error while assisting",
    ),
    (
        "robustness.md",
        "what each robustness measure of the training buys (ablation)",
    ),
    ("moticon.md", "real walking: the Moticon recordings"),
    (
        "simulator.md",
        "what the simulated subject is and is not, and how it was calibrated",
    ),
];

/// The "More results" section for the pages of [`MORE_RESULTS`] present in `dir` (empty when
/// none is).
pub fn more_results(dir: &Path) -> String {
    let present: Vec<_> = MORE_RESULTS
        .iter()
        .filter(|(f, _)| dir.join(f).is_file())
        .collect();
    if present.is_empty() {
        return String::new();
    }
    let mut md = String::from("\n## More results\n\n");
    for (f, what) in present {
        let _ = writeln!(md, "- [{f}]({f}): {what}");
    }
    md
}

/// `results.md`, section by section.
pub fn markdown(r: &Report) -> String {
    let mut md = String::with_capacity(16 * 1024);
    for section in [
        md_header,
        md_summary,
        md_per_subject,
        md_timing,
        md_switch,
        md_sweep,
        md_trace,
        md_settings,
    ] {
        section(&mut md, r);
    }
    md
}

/// The title, who wrote it, the dataset and which models (c)–(e) use.
fn md_header(md: &mut String, r: &Report) {
    let _ = writeln!(
        md,
        "# {} on `{}`\n",
        if r.dataset.switch_column {
            "Experiment 1 and the switch timing of experiment 2"
        } else {
            "Experiment 1"
        },
        r.dataset.path
    );
    let _ = writeln!(
        md,
        "Written by {}{} in {:.0} s ({} job{}){}.\n",
        r.tool,
        if r.command.is_empty() {
            String::new()
        } else {
            format!(" (`{}`)", r.command)
        },
        r.wall_s,
        r.settings.jobs,
        if r.settings.jobs == 1 { "" } else { "s" },
        if r.settings.quick {
            ", **quick mode** (fewer subjects in the sweep, fewer epochs: see Settings)"
        } else {
            ""
        }
    );
    if !r.dataset.description.is_empty() {
        let _ = writeln!(md, "Dataset: {}\n", r.dataset.description);
    }
    let _ = writeln!(
        md,
        "{} subjects, {} trials, {} frames at 100 Hz; cells {}; force unit {}{}. Errors are over every \
         test frame and cell; % BW divides by the subject's body weight (`body_mass_kg` · g).\n",
        r.dataset.subjects.len(),
        r.dataset.trials,
        r.dataset.frames,
        r.dataset.cells.join(", "),
        r.dataset.force_unit,
        if r.dataset.switch_column {
            "; with an `assist_switch` column"
        } else {
            ""
        }
    );
    let _ = writeln!(
        md,
        "Models for (c)–(e): {}.\n",
        match &r.settings.model {
            Some(m) => format!(
                "the given model `{m}`, evaluated on every subject's 2 test trials (last patterned + first random), no training"
            ),
            None => "one per subject, trained on 8 trials and tested on 2 (the last patterned and the first random trial), as in the paper".into(),
        }
    );
    md.push_str(
        "Cross-validation with every trial tested (k folds over each subject's trials, or over \
         subjects: a new wearer) is `exo-eval kfold --over trials|subjects`: its per-fold table \
         (MAE over all and over walking frames, toe-off and heel-strike timing first step vs \
         later, missed and spurious events) goes to `kfold-<over>.md`. `exo-eval predict` writes \
         the live predictor's per-frame predictions of every trial as CSV.\n\n",
    );
}

/// The summary table: ours beside the paper's figures.
fn md_summary(md: &mut String, r: &Report) {
    let ev = &r.evaluation;
    let o = &ev.overall;
    md.push_str(
        "## Summary: ours and the paper's\n\n| quantity | ours | paper |\n|---|---:|---:|\n",
    );
    let pct_paper =
        paper::MAE_OVERALL_N / (paper::BODY_MASS_KG * exo_predict::gait::G as f64) * 100.0;
    let _ = writeln!(
        md,
        "| mean absolute error, all test frames (N) | {:.1} | {} |",
        o.mae_n,
        paper::MAE_OVERALL_N
    );
    let _ = writeln!(
        md,
        "| mean absolute error, all test frames (% BW) | {} | ≈ {pct_paper:.1} (33.9 N at the mean 72.7 kg) |",
        opt(o.mae_pct_bw, 2)
    );
    let _ = writeln!(
        md,
        "| per-subject MAE, range (N) | {:.1}–{:.1} | {}–{} |",
        ev.subject_mae_range_n.0,
        ev.subject_mae_range_n.1,
        paper::MAE_SUBJECT_RANGE_N.0,
        paper::MAE_SUBJECT_RANGE_N.1
    );
    let max_pct = ev
        .subjects
        .iter()
        .filter_map(|s| s.scores.mae_pct_bw)
        .reduce(f64::max);
    let _ = writeln!(
        md,
        "| largest per-subject MAE (% BW) | {} | ≈ {} |",
        opt(max_pct, 2),
        paper::MAE_SUBJECT_MAX_PCT_BW
    );
    let _ = writeln!(
        md,
        "| assist timing while walking, mean \\|Δt\\| (s) | {} | {} |",
        opt(o.walking.mean_abs_s, 3),
        paper::TIMING_WALKING_S
    );
    let _ = writeln!(
        md,
        "| ... largest per-subject mean (s) | {} | < {} |",
        opt(ev.subject_walking_max_s, 3),
        paper::TIMING_WALKING_MAX_S
    );
    let _ = writeln!(
        md,
        "| assist timing at the start of walking, mean \\|Δt\\| (s) | {} | {} |",
        opt(o.start.mean_abs_s, 3),
        paper::TIMING_START_S
    );
    let _ = writeln!(
        md,
        "| ... largest per-subject mean (s) | {} | < {} |",
        opt(ev.subject_start_max_s, 3),
        paper::TIMING_START_MAX_S
    );
    if let Some(sw) = &r.sweep {
        let ends =
            |pts: &[SweepPoint], param: fn(&SweepPoint) -> usize| match (pts.first(), pts.last()) {
                (Some(a), Some(b)) => format!(
                    "{} → {} ({} → {})",
                    opt(a.mae_pct_bw, 2),
                    opt(b.mae_pct_bw, 2),
                    param(a),
                    param(b)
                ),
                _ => "–".into(),
            };
        let _ = writeln!(
            md,
            "| n-curve (s = 20), first → last point (% BW) | {} | {} → {} (n = 1 → 100) |",
            ends(&sw.n_curve, |p| p.n),
            paper::N_CURVE_PCT_BW.0,
            paper::N_CURVE_PCT_BW.1
        );
        let _ = writeln!(
            md,
            "| s-curve (n = 20), first → last point (% BW) | {} | {} → {} (s = 1 → 500) |",
            ends(&sw.s_curve, |p| p.s),
            paper::S_CURVE_PCT_BW.0,
            paper::S_CURVE_PCT_BW.1
        );
    }
    md.push('\n');
}

/// (c) The prediction error per subject and per cell.
fn md_per_subject(md: &mut String, r: &Report) {
    let ev = &r.evaluation;
    let o = &ev.overall;
    md.push_str("## (c) Prediction error per subject\n\n");
    md.push_str("| subject | body mass (kg) | test trials | frames | MAE (N) | MAE (% BW) | RMSE (N) | model: best epoch / run |\n|---|---:|---|---:|---:|---:|---:|---:|\n");
    for s in &ev.subjects {
        let model = r
            .models
            .iter()
            .find(|m| m.label == s.subject)
            .and_then(|m| Some(format!("{} / {}", m.best_epoch?, m.epochs_run?)))
            .unwrap_or_else(|| "–".into());
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {:.1} | {} | {:.1} | {model} |",
            s.subject,
            opt(s.body_mass_kg, 1),
            s.scores.trials.join(", "),
            s.scores.frames,
            s.scores.mae_n,
            opt(s.scores.mae_pct_bw, 2),
            s.scores.rmse_n
        );
    }
    let _ = writeln!(
        md,
        "| **all** | | {} trials | {} | **{:.1}** | **{}** | {:.1} | |",
        o.trials.len(),
        o.frames,
        o.mae_n,
        opt(o.mae_pct_bw, 2),
        o.rmse_n
    );
    let _ = writeln!(
        md,
        "| mean of subjects | | | | {:.1} | | | |\n",
        ev.subject_mae_mean_n
    );
    md.push_str("Per cell, all test frames:\n\n| cell | MAE (N) |\n|---|---:|\n");
    for (c, v) in &o.mae_per_cell_n {
        let _ = writeln!(md, "| {c} | {v:.1} |");
    }
    md.push_str("\n![MAE per subject](subject_mae.svg)\n\n");
}

/// (d) The assist timing: predicted versus measured swing onsets.
fn md_timing(md: &mut String, r: &Report) {
    let ev = &r.evaluation;
    let o = &ev.overall;
    md.push_str("## (d) Assist timing: predicted versus measured swing onset\n\n");
    let _ = writeln!(
        md,
        "The same gait tracker (swing onset when the toe force falls to {} N and the foot's load to {} N) runs on the \
         predicted and on the measured force. Per foot, each measured onset takes the nearest predicted onset within \
         ±{:.1} s. An onset is at the **start of walking** when it is the first after a pause of at least {:.1} s with \
         both feet in stance (measured); all others are **while walking**. Δt = predicted − measured.\n",
        r.settings.gait.toe_threshold_n,
        r.settings.gait.swing_load_n,
        r.settings.match_window_s,
        r.settings.start_pause_s
    );
    md.push_str(TIMING_HEADER);
    md.push_str(&timing_row(
        "while walking",
        &o.walking,
        &paper::TIMING_WALKING_S.to_string(),
    ));
    md.push_str(&timing_row(
        "start of walking",
        &o.start,
        &paper::TIMING_START_S.to_string(),
    ));
    let _ = writeln!(
        md,
        "\nPredicted onsets without a measured one (spurious): {}.\n",
        o.spurious
    );
    md.push_str("| subject | walking: matched / events | walking mean \\|Δt\\| (s) | start: matched / events | start mean \\|Δt\\| (s) | spurious |\n|---|---:|---:|---:|---:|---:|\n");
    for s in &ev.subjects {
        let (w, st) = (&s.scores.walking, &s.scores.start);
        let _ = writeln!(
            md,
            "| {} | {} / {} | {} | {} / {} | {} | {} |",
            s.subject,
            w.matched,
            w.events,
            opt(w.mean_abs_s, 3),
            st.matched,
            st.events,
            opt(st.mean_abs_s, 3),
            s.scores.spurious
        );
    }
    md.push_str("\n![Timing per subject](subject_timing.svg)\n\n");
}

/// The switch timing of experiment 2 and the error while assisting (with an `assist_switch` column).
fn md_switch(md: &mut String, r: &Report) {
    let ev = &r.evaluation;
    let o = &ev.overall;
    if let Some(sw) = &o.switch {
        md.push_str("## Switch timing (experiment 2, Fig. 12)\n\n");
        let _ = writeln!(
            md,
            "{} presses of `assist_switch` (rising edges). Each press takes the nearest predicted and the nearest measured \
             swing onset (either foot) within ±{:.1} s; a press is at the start of walking when it is the first after a \
             pause of at least {:.1} s with both feet in stance. Δt = onset − reference (positive: the onset comes after the \
             press, or after the measured onset); n counts the matched references, *unmatched* the references with no \
             onset within the window. The paper: predicted − measured about 0.05 s while walking and 0.08 s at the start; \
             predicted − switch larger, because the wearers press ahead of the swing to make up for the exoskeleton's \
             delay (no number given).\n",
            sw.presses, r.settings.match_window_s, r.settings.start_pause_s
        );
        md.push_str(DIST_HEADER);
        md.push_str(&dist_row(
            "predicted − measured, walking",
            &o.walking,
            &paper::EXP2_TIMING_WALKING_S.to_string(),
        ));
        md.push_str(&dist_row(
            "predicted − measured, start",
            &o.start,
            &paper::EXP2_TIMING_START_S.to_string(),
        ));
        md.push_str(&dist_row(
            "predicted − switch, walking",
            &sw.predicted_walking,
            "–",
        ));
        md.push_str(&dist_row(
            "predicted − switch, start",
            &sw.predicted_start,
            "–",
        ));
        md.push_str(&dist_row(
            "measured − switch, walking",
            &sw.measured_walking,
            "–",
        ));
        md.push_str(&dist_row(
            "measured − switch, start",
            &sw.measured_start,
            "–",
        ));
        md.push_str(
            "\nBoxes: quartiles and median, whiskers to the furthest value within 1.5 IQR, dots beyond, crosses the mean; \
             dark grey predicted − measured, light grey predicted − switch (the paper's two), white measured − switch.\n\n\
             ![switch timing while walking](switch_timing_walking.svg)\n\n![switch timing at the start](switch_timing_start.svg)\n\n",
        );
        md.push_str("Per subject, mean Δt (s):\n\n| subject | presses | predicted − switch, walking | predicted − switch, start | measured − switch, walking | measured − switch, start |\n|---|---:|---:|---:|---:|---:|\n");
        for s in &ev.subjects {
            if let Some(x) = &s.scores.switch {
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {} | {} | {} |",
                    s.subject,
                    x.presses,
                    opt(x.predicted_walking.mean_s, 3),
                    opt(x.predicted_start.mean_s, 3),
                    opt(x.measured_walking.mean_s, 3),
                    opt(x.measured_start.mean_s, 3)
                );
            }
        }
        let a = &o.assist;
        let _ = writeln!(
            md,
            "\n### Prediction error while the exoskeleton assists\n\n\
             The motor turns for {:.1} s from each assist instant (the paper's 0.1 s rotation). An assist window is the \
             {} frames from a trigger: each predicted swing onset (the controller's assists) or each switch press (switch \
             control). The error is the mean absolute error over every cell of the frames inside at least one window, next \
             to the frames outside every window; all test frames: {:.1} N ({}). The paper reports 40.3 N overall while \
             assisted (27.3–62.0 N per subject) against 33.9 N without the exoskeleton.\n",
            a.window_s,
            (a.window_s * exo_shared::dataset::FRAME_RATE_HZ).round(),
            o.mae_n,
            o.mae_pct_bw
                .map(|v| format!("{v:.2} % BW"))
                .unwrap_or_else(|| "no body mass".into())
        );
        md.push_str("| windows from | windows | frames inside | MAE inside (N) | MAE inside (% BW) | frames outside | MAE outside (N) |\n|---|---:|---:|---:|---:|---:|---:|\n");
        md.push_str(&window_row("predicted swing onset", &a.predicted_onset));
        if let Some(w) = &a.switch {
            md.push_str(&window_row("switch press", w));
        }
        md.push('\n');
    }
}

/// (a), (b) The error against n and against s.
fn md_sweep(md: &mut String, r: &Report) {
    match &r.sweep {
        Some(sw) => {
            let subjects = r
                .settings
                .sweep
                .as_ref()
                .map(|s| s.subjects.join(", "))
                .unwrap_or_default();
            let _ = writeln!(
                md,
                "## (a) Error against the input window n (s = 20)\n\nOne model per point, pooled split over subjects {subjects} \
                 (every subject's 8 training trials together, tested on every subject's 2 test trials), the same seed. \
                 The onset column is exo-train's timing metric (all swing onsets, ±0.3 s matching).\n"
            );
            curve_table(md, &sw.n_curve, true);
            md.push_str(
                "\n![n-curve](n_curve.svg)\n\n## (b) Error against the horizon s (n = 20)\n\n",
            );
            curve_table(md, &sw.s_curve, false);
            md.push_str("\n![s-curve](s_curve.svg)\n\n");
        }
        None => md.push_str("## (a), (b) Error against n and s\n\nNot run (add `--sweep`).\n\n"),
    }
}

/// (e) The trace of one test trial and the per-frame CSV files.
fn md_trace(md: &mut String, r: &Report) {
    let _ = writeln!(
        md,
        "## (e) Trace of one test trial (Fig. 7)\n\n`{}` from {:.1} s to {:.1} s: measured (blue, dashed) and predicted (red) force \
         of every cell, measured (black, dashed) and predicted (red) assist timing of the cell's foot{}.\n\n![trace](trace.svg)\n",
        r.trace.trial,
        r.trace.from_s,
        r.trace.to_s,
        if r.dataset.switch_column {
            ", switch presses (blue)"
        } else {
            ""
        }
    );
    let csv: Vec<&String> = r.files.iter().filter(|f| f.ends_with(".csv")).collect();
    if !csv.is_empty() {
        let _ = writeln!(
            md,
            "Per-frame values: {} (`t`, then `<cell>_measured`, `<cell>_predicted` in N, `swing_onset_measured` and \
             `swing_onset_predicted` with bit 1 = left and bit 2 = right{}).\n",
            csv.iter()
                .map(|f| format!("[`{f}`]({f})"))
                .collect::<Vec<_>>()
                .join(", "),
            if r.dataset.switch_column {
                ", `assist_switch`"
            } else {
                ""
            }
        );
    }
}

/// The settings and the notes.
fn md_settings(md: &mut String, r: &Report) {
    md.push_str("## Settings\n\n");
    if let Some(s) = &r.settings.sweep {
        let t = &s.train;
        let _ = writeln!(
            md,
            "- sweep: subjects {}; split {}; LSTM {} + FC {:?}; at most {} epochs, patience {}, batch {}, lr {}, weight decay {}, \
             windows every {} frames, validation {} of the training windows (whole trials), seed {}",
            s.subjects.join(", "),
            s.split,
            t.hidden,
            t.fc,
            t.epochs,
            t.patience,
            t.batch,
            t.lr,
            t.weight_decay,
            t.stride,
            t.val_fraction,
            t.seed
        );
    }
    if let Some(t) = &r.settings.per_subject {
        let _ = writeln!(
            md,
            "- per-subject models: n = {}, s = {}; LSTM {} + FC {:?}; at most {} epochs, patience {}, batch {}, lr {}, \
             weight decay {}, windows every {} frames, seed {}",
            t.n,
            t.s,
            t.hidden,
            t.fc,
            t.epochs,
            t.patience,
            t.batch,
            t.lr,
            t.weight_decay,
            t.stride,
            t.seed
        );
    }
    for m in &r.models {
        if r.settings.model.is_some() {
            let _ = writeln!(
                md,
                "- model `{}` (id {}): n = {}, s = {}",
                m.label, m.model_id, m.n, m.s
            );
        }
    }
    let g = &r.settings.gait;
    let _ = writeln!(
        md,
        "- gait: toe threshold {} N, swing load {} N, hysteresis {} N, min dwell {} frames{}",
        g.toe_threshold_n,
        g.swing_load_n,
        g.hysteresis_n,
        g.min_dwell_frames,
        if g.body_weight_relative.is_some() {
            " (body-weight relative settings given)"
        } else {
            ""
        }
    );
    if r.settings.quick {
        let _ = writeln!(
            md,
            "- `--quick`: sweep on the first {} subjects, windows every {} frames, at most {} epochs; per-subject models on all \
             subjects with at most {} epochs; patience {} (explicit `--epochs`, `--stride`, `--sweep-subjects` override these)",
            metrics::QUICK_SWEEP_SUBJECTS,
            metrics::QUICK_SWEEP_STRIDE,
            metrics::QUICK_SWEEP_EPOCHS,
            metrics::QUICK_SUBJECT_EPOCHS,
            metrics::QUICK_PATIENCE
        );
    }
    if !r.notes.is_empty() {
        md.push_str("\n## Notes\n\n");
        for n in &r.notes {
            let _ = writeln!(md, "- {n}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn more_results_lists_the_pages_that_exist() {
        let dir = std::env::temp_dir().join(format!("exo-eval-more-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(more_results(&dir), "");
        std::fs::write(dir.join("crossval.md"), "x").unwrap();
        std::fs::write(dir.join("moticon.md"), "x").unwrap();
        let md = more_results(&dir);
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(
            md.starts_with("\n## More results\n\n- [crossval.md](crossval.md): k-fold"),
            "{md}"
        );
        assert!(
            md.contains("- [moticon.md](moticon.md): real walking"),
            "{md}"
        );
        assert!(!md.contains("experiment2.md"), "{md}");
    }
}
