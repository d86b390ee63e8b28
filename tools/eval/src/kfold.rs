//! `exo-eval kfold`: cross-validation the way a gait researcher reports it, every trial tested
//! exactly once.
//!
//! * `--over trials`: within each subject, the subject's trials are dealt into k folds (trial
//!   `i` of the subject, in dataset order, goes to fold `i mod k`); each fold's trials are
//!   tested by a model trained on the subject's other trials (per-subject models);
//! * `--over subjects`: the subjects are dealt into k folds the same way; each fold's subjects
//!   are tested by one model trained on every trial of the other subjects (a new wearer);
//! * `--over paper`: the paper's split as one more mode: per subject, 8 trials train and 2
//!   test (the last patterned and the first random trial). Not every trial is tested.
//!
//! k is capped at the number of trials of the subject (or of subjects). Each model is trained
//! with exo-train's defaults (IMU alignment, load-relative targets, toe-off weighting,
//! augmentation, validation blocks inside the training trials, so no training trial is taken
//! away) unless the options change them, and every test trial runs through the live
//! predictor's [`exo_predict::step::PredictionStep`] after the session calibration of that
//! trial ([`crate::trace`]).
//!
//! Scored per fold and over all folds (pooled over every test frame and event):
//! * MAE over all frames and over walking frames only: a frame is *standing* when it lies in a
//!   run of at least 1 s ([`timing::PAUSE_FRAMES`]) in which the measured phase of both feet is
//!   a stance phase, else walking;
//! * toe-off (swing onset: the gait tracker's event when the toe force falls to the threshold,
//!   50 N by default) and heel-strike timing, predicted − measured, matched per foot within
//!   ±0.3 s ([`exo_train::eval::match_events`]), the first step after standing apart from
//!   later steps ([`timing::start_flags`]: the first event after a pause of ≥ 1 s with both feet
//!   loaded); measured events without a match are *missed*, predicted ones left over are
//!   *spurious*.
//!
//! Output: `kfold-<over>.json` and `kfold-<over>.md` (the per-fold table) in the output
//! directory.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use exo_predict::gait::{GaitConfig, heel_strike_event};
use exo_predict::model::Model;
use exo_shared::dataset::read_dataset;
use exo_shared::payload::FEET;
use exo_train::config::TrainConfig;
use exo_train::data::Split;
use exo_train::eval::match_events;
use exo_train::progress::Progress;
use exo_train::train_and_save;
use serde::Serialize;

use crate::experiment::{Loaded, ModelDir, gait_for, parallel, train_err};
use crate::timing::{self, Diffs, PAUSE_FRAMES, TimingStats, both_loaded, start_flags};
use crate::trace::TrialRun;
use crate::{EvalError, summary};

/// What the folds are made of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Over {
    Trials,
    Subjects,
    Paper,
}

impl Over {
    pub fn name(self) -> &'static str {
        match self {
            Over::Trials => "trials",
            Over::Subjects => "subjects",
            Over::Paper => "paper",
        }
    }
}

/// What `exo-eval kfold` does.
#[derive(Debug, Clone)]
pub struct KfoldOptions {
    pub data: PathBuf,
    pub out: PathBuf,
    pub over: Over,
    /// k (ignored by [`Over::Paper`]).
    pub folds: usize,
    pub train: TrainConfig,
    pub gait: GaitConfig,
    pub jobs: usize,
    pub keep_models: Option<PathBuf>,
    /// The command line, for the report.
    pub command: String,
}

/// One fold before training: what trains, what tests.
#[derive(Debug, Clone)]
struct FoldPlan {
    label: String,
    /// Subject whose mass sets a body-weight-relative gait config for exo-train's own metrics.
    subject: String,
    split: Split,
}

/// Scores of a set of test trials.
#[derive(Debug, Clone, Serialize)]
pub struct FoldScores {
    pub frames: usize,
    pub mae_n: f64,
    pub rmse_n: f64,
    pub mae_pct_bw: Option<f64>,
    pub walking_frames: usize,
    /// MAE over walking frames only (None without any), N.
    pub mae_walking_n: Option<f64>,
    /// Toe-off (swing onset) timing, first step after standing and later steps.
    pub toe_off_first: TimingStats,
    pub toe_off_later: TimingStats,
    pub toe_off_spurious: usize,
    pub heel_strike_first: TimingStats,
    pub heel_strike_later: TimingStats,
    pub heel_strike_spurious: usize,
}

/// One fold's result.
#[derive(Debug, Clone, Serialize)]
pub struct Fold {
    pub label: String,
    pub split: String,
    pub train_trials: Vec<String>,
    pub test_trials: Vec<String>,
    pub model_id: String,
    pub epochs_run: usize,
    pub best_epoch: usize,
    pub train_secs: f64,
    pub scores: FoldScores,
}

/// `kfold-<over>.json`.
#[derive(Debug, Clone, Serialize)]
pub struct KfoldReport {
    pub tool: String,
    pub command: String,
    pub dataset: String,
    pub over: Over,
    /// k asked for (the folds actually made are listed).
    pub folds_asked: usize,
    pub train: TrainConfig,
    pub gait: GaitConfig,
    pub folds: Vec<Fold>,
    /// Pooled over every fold's test trials.
    pub all: FoldScores,
    /// Mean and sample sd of the per-fold MAE, N.
    pub fold_mae_mean_n: f64,
    pub fold_mae_sd_n: Option<f64>,
    /// Trials of the dataset that no fold tested (only `--over paper` leaves any).
    pub untested_trials: Vec<String>,
    pub notes: Vec<String>,
    pub wall_s: f64,
}

/// Deals `items` into `k` folds round-robin (item `i` to fold `i mod k`).
pub fn deal<T: Clone>(items: &[T], k: usize) -> Vec<Vec<T>> {
    let k = k.clamp(1, items.len().max(1));
    let mut folds = vec![Vec::new(); k];
    for (i, it) in items.iter().enumerate() {
        folds[i % k].push(it.clone());
    }
    folds
}

fn plan(ld: &Loaded, over: Over, k: usize) -> Result<(Vec<FoldPlan>, Vec<String>), EvalError> {
    let bad = |detail: String| EvalError::Option {
        option: "--over",
        detail,
    };
    let mut notes = Vec::new();
    let subjects = &ld.data.subjects;
    let trials_of = |s: &str| -> Vec<String> {
        ld.data
            .trials
            .iter()
            .filter(|t| t.subject == s)
            .map(|t| t.label())
            .collect()
    };
    let mut plans = Vec::new();
    match over {
        Over::Trials => {
            for s in subjects {
                let all = trials_of(s);
                if all.len() < 2 {
                    return Err(bad(format!(
                        "trials: subject {s} has {} trial(s); k-fold over trials needs at least 2 per subject",
                        all.len()
                    )));
                }
                let folds = deal(&all, k);
                if folds.len() < k {
                    notes.push(format!(
                        "subject {s}: {} trials, so {} folds instead of {k}",
                        all.len(),
                        folds.len()
                    ));
                }
                let kk = folds.len();
                for (j, test) in folds.into_iter().enumerate() {
                    let train = all.iter().filter(|t| !test.contains(t)).cloned().collect();
                    plans.push(FoldPlan {
                        label: format!("{s} {}/{kk}", j + 1),
                        subject: s.clone(),
                        split: Split::Trials { train, test },
                    });
                }
            }
        }
        Over::Subjects => {
            if subjects.len() < 2 {
                return Err(bad(format!(
                    "subjects: the dataset has {} subject(s); k-fold over subjects needs at least 2",
                    subjects.len()
                )));
            }
            let folds = deal(subjects, k);
            if folds.len() < k {
                notes.push(format!(
                    "{} subjects, so {} folds instead of {k}",
                    subjects.len(),
                    folds.len()
                ));
            }
            let kk = folds.len();
            for (j, test) in folds.into_iter().enumerate() {
                plans.push(FoldPlan {
                    label: format!("{}/{kk} ({})", j + 1, test.join(",")),
                    subject: test[0].clone(),
                    split: Split::Loso(test),
                });
            }
        }
        Over::Paper => {
            for s in subjects {
                plans.push(FoldPlan {
                    label: format!("{s} paper"),
                    subject: s.clone(),
                    split: Split::Paper(s.clone()),
                });
            }
        }
    }
    Ok((plans, notes))
}

/// Frames of a run that are walking: not inside a run of at least [`PAUSE_FRAMES`] frames with
/// both feet loaded (measured).
pub fn walking_mask(run: &TrialRun) -> Vec<bool> {
    let ph = &run.phases_measured;
    let mut walk = vec![true; ph.len()];
    let mut i = 0;
    while i < ph.len() {
        if !both_loaded(&ph[i]) {
            i += 1;
            continue;
        }
        let j = (i..ph.len())
            .find(|&j| !both_loaded(&ph[j]))
            .unwrap_or(ph.len());
        if j - i >= PAUSE_FRAMES {
            walk[i..j].iter_mut().for_each(|w| *w = false);
        }
        i = j;
    }
    walk
}

fn frames_of(events: &[u32], bits: u32) -> Vec<usize> {
    events
        .iter()
        .enumerate()
        .filter(|(_, e)| **e & bits != 0)
        .map(|(i, _)| i)
        .collect()
}

/// Heel-strike differences of a run (predicted − measured, s; first step after standing apart)
/// and the predicted heel strikes matched to none.
pub fn heel_strikes(run: &TrialRun) -> (Diffs, usize) {
    let both = heel_strike_event(0) | heel_strike_event(1);
    let all = frames_of(&run.events_measured, both);
    let first = start_flags(&run.phases_measured, &all, PAUSE_FRAMES);
    let mut d = Diffs::default();
    let mut spurious = 0;
    for foot in 0..FEET {
        let m = frames_of(&run.events_measured, heel_strike_event(foot));
        let p = frames_of(&run.events_predicted, heel_strike_event(foot));
        let mi: Vec<i64> = m.iter().map(|&x| x as i64).collect();
        let pi: Vec<i64> = p.iter().map(|&x| x as i64).collect();
        let mut matched = vec![None; m.len()];
        let (_, sp) = match_events(&mi, &pi, |a, b| {
            if let Ok(k) = m.binary_search(&(a as usize)) {
                matched[k] = Some(run.t[b as usize] - run.t[a as usize]);
            }
        });
        spurious += sp;
        for (k, &mf) in m.iter().enumerate() {
            let is_first = all.binary_search(&mf).map(|j| first[j]).unwrap_or(false);
            d.push(is_first, matched[k]);
        }
    }
    (d, spurious)
}

/// Scores of these runs.
pub fn score(runs: &[&TrialRun]) -> FoldScores {
    let timings: Vec<timing::TrialTiming> = runs.iter().map(|r| timing::trial_timing(r)).collect();
    let tr: Vec<&timing::TrialTiming> = timings.iter().collect();
    let base = summary::scores(runs, &tr);
    let (mut walk_abs, mut walk_frames) = (0f64, 0usize);
    let mut hs = Diffs::default();
    let mut hs_spurious = 0;
    for r in runs {
        let k = r.n_cells().max(1);
        for (i, w) in walking_mask(r).into_iter().enumerate() {
            if !w {
                continue;
            }
            let m = &r.measured[i * k..(i + 1) * k];
            let p = &r.predicted[i * k..(i + 1) * k];
            walk_abs += m
                .iter()
                .zip(p)
                .map(|(a, b)| (b - a).abs() as f64)
                .sum::<f64>()
                / k as f64;
            walk_frames += 1;
        }
        let (d, sp) = heel_strikes(r);
        hs.walking.extend(d.walking);
        hs.start.extend(d.start);
        hs.missed.0 += d.missed.0;
        hs.missed.1 += d.missed.1;
        hs_spurious += sp;
    }
    let (hs_later, hs_first) = hs.stats();
    FoldScores {
        frames: base.frames,
        mae_n: base.mae_n,
        rmse_n: base.rmse_n,
        mae_pct_bw: base.mae_pct_bw,
        walking_frames: walk_frames,
        mae_walking_n: (walk_frames > 0).then(|| walk_abs / walk_frames as f64),
        toe_off_first: base.start,
        toe_off_later: base.walking,
        toe_off_spurious: base.spurious,
        heel_strike_first: hs_first,
        heel_strike_later: hs_later,
        heel_strike_spurious: hs_spurious,
    }
}

/// Runs the cross-validation and writes `kfold-<over>.{json,md}` into `opts.out`.
pub fn run(opts: &KfoldOptions) -> Result<KfoldReport, EvalError> {
    let t0 = Instant::now();
    let opt = |option, detail: &str| EvalError::Option {
        option,
        detail: detail.to_string(),
    };
    if opts.folds < 2 && opts.over != Over::Paper {
        return Err(opt("--folds", "expected at least 2"));
    }
    if opts.jobs == 0 {
        return Err(opt("--jobs", "expected at least 1"));
    }
    if opts.train.epochs == 0 {
        return Err(opt("--epochs", "expected at least 1"));
    }
    if opts.train.stride == 0 {
        return Err(opt("--stride", "expected at least 1"));
    }
    opts.gait.thresholds().map(|_| ()).or_else(|e| match e {
        exo_predict::gait::GaitConfigError::MissingBodyMass => Ok(()),
        e => Err(EvalError::Gait(e)),
    })?;
    let ds = read_dataset(&opts.data).map_err(|source| EvalError::Dataset {
        path: opts.data.clone(),
        error: Box::new(source),
    })?;
    let ld = Loaded::new(&ds)?;
    let (plans, mut notes) = plan(&ld, opts.over, opts.folds)?;
    std::fs::create_dir_all(&opts.out).map_err(|e| EvalError::io(&opts.out, e))?;
    let dir = ModelDir::new(opts.keep_models.as_deref())?;
    tracing::info!(
        "k-fold over {}: {} folds, {} epochs max, windows every {} frames, {} jobs",
        opts.over.name(),
        plans.len(),
        opts.train.epochs,
        opts.train.stride,
        opts.jobs
    );
    let bar = Progress::jobs(&format!("k-fold over {}", opts.over.name()), plans.len());
    let done = parallel(plans.len(), opts.jobs, |i| {
        let p = &plans[i];
        let mass = ld.mass.get(&p.subject).copied().flatten();
        let out = dir
            .path
            .join(format!("{}-fold{:03}.safetensors", opts.over.name(), i + 1));
        let o = train_and_save(
            &ld.data,
            &p.split,
            &opts.train,
            &gait_for(&opts.gait, mass),
            &out,
            |e, best| {
                tracing::debug!(
                    "[{}] epoch {} train mse {:.4} val mse {:.4}{}",
                    p.label,
                    e.epoch,
                    e.train_mse,
                    e.val_mse,
                    if best { " *" } else { "" }
                )
            },
        )
        .map_err(|e| train_err(format!("fold {}", p.label), e))?;
        let model = Model::load(&out)?;
        let mut runs = Vec::new();
        for label in &o.metrics.trials {
            let ti = ld
                .data
                .trials
                .iter()
                .position(|t| t.label() == *label)
                .ok_or_else(|| EvalError::Mismatch {
                    file: out.display().to_string(),
                    detail: format!("test trial {label} is not in the dataset"),
                })?;
            runs.push(ld.run(&model, ti, &opts.gait)?);
        }
        let refs: Vec<&TrialRun> = runs.iter().collect();
        let scores = score(&refs);
        bar.suspend(|| {
            tracing::info!(
                "[{}] MAE {:.1} N (walking {}), best epoch {}/{}, {:.0} s",
                p.label,
                scores.mae_n,
                scores
                    .mae_walking_n
                    .map(|v| format!("{v:.1} N"))
                    .unwrap_or_else(|| "–".into()),
                o.best_epoch,
                o.epochs_run,
                o.train_secs
            )
        });
        bar.job_done(&p.label);
        let training = &model.meta().training;
        let train_trials = training
            .get("train_trials")
            .and_then(|v| v.as_array())
            .map(|a| {
                a.iter()
                    .filter_map(|v| v.as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default();
        let fold = Fold {
            label: p.label.clone(),
            split: p.split.to_string(),
            train_trials,
            test_trials: o.metrics.trials.clone(),
            model_id: format!("{:016x}", o.model_id),
            epochs_run: o.epochs_run,
            best_epoch: o.best_epoch,
            train_secs: o.train_secs,
            scores,
        };
        Ok((fold, runs, o.notes))
    })?;
    bar.finish();
    let mut folds = Vec::new();
    let mut runs = Vec::new();
    for (f, r, n) in done {
        folds.push(f);
        runs.extend(r);
        for n in n {
            if !notes.contains(&n) {
                notes.push(n);
            }
        }
    }
    let tested: Vec<String> = runs.iter().map(|r| r.label()).collect();
    let untested: Vec<String> = ld
        .data
        .trials
        .iter()
        .map(|t| t.label())
        .filter(|l| !tested.contains(l))
        .collect();
    if opts.over != Over::Paper && !untested.is_empty() {
        return Err(EvalError::Mismatch {
            file: opts.data.display().to_string(),
            detail: format!("internal: no fold tested {}", untested.join(", ")),
        });
    }
    let refs: Vec<&TrialRun> = runs.iter().collect();
    let all = score(&refs);
    let maes: Vec<f64> = folds.iter().map(|f| f.scores.mae_n).collect();
    let mean = maes.iter().sum::<f64>() / maes.len().max(1) as f64;
    let sd = (maes.len() > 1).then(|| {
        (maes.iter().map(|m| (m - mean) * (m - mean)).sum::<f64>() / (maes.len() - 1) as f64).sqrt()
    });
    let report = KfoldReport {
        tool: concat!("exo-eval ", env!("CARGO_PKG_VERSION")).to_string(),
        command: opts.command.clone(),
        dataset: opts.data.display().to_string(),
        over: opts.over,
        folds_asked: opts.folds,
        train: opts.train.clone(),
        gait: opts.gait.clone(),
        folds,
        all,
        fold_mae_mean_n: mean,
        fold_mae_sd_n: sd,
        untested_trials: untested,
        notes,
        wall_s: t0.elapsed().as_secs_f64(),
    };
    let base = format!("kfold-{}", opts.over.name());
    crate::predictions::write_json(&opts.out.join(format!("{base}.json")), &report)?;
    let md = opts.out.join(format!("{base}.md"));
    std::fs::write(&md, markdown(&report)).map_err(|e| EvalError::io(&md, e))?;
    Ok(report)
}

fn ms(v: Option<f64>) -> String {
    v.map(|s| format!("{:.0}", s * 1000.0))
        .unwrap_or_else(|| "–".into())
}

fn missed(t: &TimingStats) -> String {
    if t.events == 0 {
        "–".into()
    } else {
        format!(
            "{}/{} ({:.1} %)",
            t.missed,
            t.events,
            t.missed as f64 * 100.0 / t.events as f64
        )
    }
}

fn row(label: &str, tests: usize, s: &FoldScores) -> String {
    let both_missed = |a: &TimingStats, b: &TimingStats| {
        missed(&TimingStats {
            events: a.events + b.events,
            missed: a.missed + b.missed,
            ..TimingStats::default()
        })
    };
    format!(
        "| {label} | {tests} | {} | {:.1} | {} | {} / {} | {} | {} | {} / {} | {} | {} |\n",
        s.frames,
        s.mae_n,
        s.mae_walking_n
            .map(|v| format!("{v:.1}"))
            .unwrap_or_else(|| "–".into()),
        ms(s.toe_off_first.mean_abs_s),
        ms(s.toe_off_later.mean_abs_s),
        both_missed(&s.toe_off_first, &s.toe_off_later),
        s.toe_off_spurious,
        ms(s.heel_strike_first.mean_abs_s),
        ms(s.heel_strike_later.mean_abs_s),
        both_missed(&s.heel_strike_first, &s.heel_strike_later),
        s.heel_strike_spurious,
    )
}

/// `kfold-<over>.md`: settings, the per-fold table and the pooled row.
pub fn markdown(r: &KfoldReport) -> String {
    let mut s = String::new();
    let what = match r.over {
        Over::Trials => {
            "k-fold over trials within each subject (per-subject models; every trial tested once)"
        }
        Over::Subjects => {
            "k-fold over subjects (one model per fold, tested on subjects it never saw; every trial tested once)"
        }
        Over::Paper => "the paper's split (per subject: 8 trials train, 2 test)",
    };
    let _ = writeln!(s, "# exo-eval kfold: {what}\n");
    let _ = writeln!(s, "Dataset `{}`; command `{}`.", r.dataset, r.command);
    let _ = writeln!(
        s,
        "Training: n = {}, s = {}, at most {} epochs (patience {}), windows every {} frames, seed {}, \
         align {}, load-relative targets {}, toe-off weight {}, validation {:?}.\n",
        r.train.n,
        r.train.s,
        r.train.epochs,
        r.train.patience,
        r.train.stride,
        r.train.seed,
        r.train.align,
        r.train.load_norm,
        r.train.toe_off_weight,
        r.train.val_mode
    );
    let _ = writeln!(
        s,
        "MAE in N over every cell and test frame; *walking* leaves out frames inside ≥ 1 s of both \
         feet loaded. Timing: mean |predicted − measured| in ms of the gait tracker's events on \
         predicted and measured force, matched per foot within ±0.3 s; *first* is the first event \
         after ≥ 1 s of standing, *later* every other one; missed = measured events without a \
         match (first and later together), spurious = predicted events matched to none.\n"
    );
    s.push_str(
        "| fold | test trials | frames | MAE N | MAE walking N | toe-off first / later ms | toe-off missed | toe-off spurious | heel strike first / later ms | heel strike missed | heel strike spurious |\n",
    );
    s.push_str("|---|---|---|---|---|---|---|---|---|---|---|\n");
    for f in &r.folds {
        s.push_str(&row(&f.label, f.test_trials.len(), &f.scores));
    }
    let tests: usize = r.folds.iter().map(|f| f.test_trials.len()).sum();
    s.push_str(&row("**all folds**", tests, &r.all));
    let _ = writeln!(
        s,
        "\nPer-fold MAE: mean {:.1} N{}.",
        r.fold_mae_mean_n,
        r.fold_mae_sd_n
            .map(|v| format!(", sd {v:.1} N"))
            .unwrap_or_default()
    );
    if !r.untested_trials.is_empty() {
        let _ = writeln!(
            s,
            "\nNot tested by any fold ({}): {}.",
            r.untested_trials.len(),
            r.untested_trials.join(", ")
        );
    }
    if !r.notes.is_empty() {
        s.push_str("\nNotes:\n");
        for n in &r.notes {
            let _ = writeln!(s, "- {n}");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_shared::payload::phase;

    #[test]
    fn deal_is_round_robin_and_capped() {
        assert_eq!(deal(&[1, 2, 3, 4, 5], 2), [vec![1, 3, 5], vec![2, 4]]);
        assert_eq!(deal(&[1, 2], 5), [vec![1], vec![2]]);
        assert_eq!(deal(&[1, 2, 3], 1), [vec![1, 2, 3]]);
    }

    fn run_with(phases: Vec<[u32; FEET]>, em: Vec<u32>, ep: Vec<u32>) -> TrialRun {
        let len = phases.len();
        TrialRun {
            subject: "s01".into(),
            trial: "t01".into(),
            random: false,
            body_mass_kg: None,
            first: 0,
            n: 1,
            s: 0,
            t: (0..len).map(|i| i as f64 / 100.0).collect(),
            cells: vec!["left_toe".into()],
            measured: vec![0.0; len],
            predicted: (0..len).map(|i| i as f32).collect(),
            phases_measured: phases,
            phases_predicted: vec![[phase::SUPPORT; FEET]; len],
            made_at: (0..len).collect(),
            events_measured: em,
            events_predicted: ep,
            switch: None,
            mounting: vec![exo_predict::mounting::Mounting::Ok; len],
        }
    }

    #[test]
    fn standing_of_a_second_or_more_is_not_walking() {
        let stand = [phase::SUPPORT, phase::SUPPORT];
        let swing = [phase::SWING, phase::SUPPORT];
        let mut ph = vec![stand; 150];
        ph.extend(vec![swing; 10]);
        ph.extend(vec![stand; 50]); // a short double support: walking
        ph.extend(vec![swing; 10]);
        ph.extend(vec![stand; 100]);
        let len = ph.len();
        let r = run_with(ph, vec![0; len], vec![0; len]);
        let w = walking_mask(&r);
        assert!(w[..150].iter().all(|w| !w));
        assert!(w[150..220].iter().all(|w| *w));
        assert!(w[220..].iter().all(|w| !w));
        // walking MAE only over the walking frames: predicted = frame index, measured 0
        let s = score(&[&r]);
        assert_eq!(s.walking_frames, 70);
        let want = (150..220).map(|i| i as f64).sum::<f64>() / 70.0;
        assert!((s.mae_walking_n.unwrap() - want).abs() < 1e-9);
        assert!((s.mae_n - (0..len).map(|i| i as f64).sum::<f64>() / len as f64).abs() < 1e-9);
    }

    #[test]
    fn heel_strikes_split_first_step_from_later_and_count_missed_and_spurious() {
        let stand = [phase::SUPPORT, phase::SUPPORT];
        let swing = [phase::SWING, phase::SUPPORT];
        let mut ph = vec![stand; 120];
        ph.extend(vec![swing; 30]);
        ph.extend(vec![stand; 30]);
        ph.extend(vec![swing; 30]);
        ph.extend(vec![stand; 30]);
        ph.extend(vec![swing; 30]);
        ph.extend(vec![stand; 30]);
        let len = ph.len();
        let hs = heel_strike_event(0);
        let mut em = vec![0; len];
        let mut ep = vec![0; len];
        // measured heel strikes at 150 (first step), 210, 270; predicted 153, 205, none near
        // 270 (missed), and one at 20 (spurious)
        for f in [150, 210, 270] {
            em[f] = hs;
        }
        for f in [153, 205, 20] {
            ep[f] = hs;
        }
        let r = run_with(ph, em, ep);
        let (d, spurious) = heel_strikes(&r);
        assert_eq!(d.start.len(), 1);
        assert!((d.start[0] - 0.03).abs() < 1e-9);
        assert_eq!(d.walking.len(), 1);
        assert!((d.walking[0] + 0.05).abs() < 1e-9);
        assert_eq!(d.missed, (1, 0));
        assert_eq!(spurious, 1);
        // the other foot's events are matched separately
        let mut r2 = r.clone();
        r2.events_predicted[153] = heel_strike_event(1);
        let (d, spurious) = heel_strikes(&r2);
        assert_eq!(d.missed, (1, 1));
        assert_eq!(spurious, 2);
    }
}
