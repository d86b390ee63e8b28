//! The experiment driver: reads the dataset, trains what is needed with [`exo_train`], runs the
//! test trials through the models ([`crate::trace`]), scores them ([`crate::summary`]) and writes
//! every output ([`crate::report`]); what it produced is a [`crate::metrics::Report`].
//!
//! * `sweep`: one model per point of the n-curve (n ∈ `n_values`, s = 20) and of the s-curve
//!   (n = 20, s ∈ `s_values`), the shared point (20, 20) trained once; the pooled split (every
//!   subject's 8 training trials together, each subject's 2 test trials), the same seed for all;
//! * without `model`: one model per subject, the paper split (8 trials train, 2 test: the last
//!   patterned and the first random trial), for (c), (d) and (e);
//! * with `model`: that model, on every subject's 2 test trials, no training.
//!
//! Independent trainings run on `jobs` threads (one matmul thread each; the binary sets
//! `RAYON_NUM_THREADS=1`), so 2 cores train two models at once. Results do not depend on
//! `jobs`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

use exo_predict::gait::GaitConfig;
use exo_predict::model::Model;
use exo_shared::dataset::{Dataset, Trial, read_dataset};
use exo_train::config::TrainConfig;
use exo_train::data::{self, Split};
use exo_train::progress::Progress;
use exo_train::trials::Data;
use exo_train::trials::unit_to_newton;
use exo_train::{Outcome, train_and_save};

use crate::metrics::{
    DatasetInfo, ModelInfo, QUICK_PATIENCE, QUICK_SUBJECT_EPOCHS, QUICK_SWEEP_EPOCHS,
    QUICK_SWEEP_STRIDE, QUICK_SWEEP_SUBJECTS, Report, Settings, SweepPoint, SweepResult,
    SweepSettings, TraceInfo,
};
use crate::summary;
use crate::timing::{self, TrialTiming};
use crate::trace::{self, TrialInput, TrialRun};
use crate::{EvalError, paper, report};

/// The fixed s of the n-curve and the fixed n of the s-curve (the paper's choice).
pub const CURVE_FIXED: usize = 20;

/// What to do (the command line).
#[derive(Debug, Clone)]
pub struct Options {
    pub data: PathBuf,
    pub out: PathBuf,
    /// Evaluate this model instead of training per-subject models.
    pub model: Option<PathBuf>,
    /// Train the n- and s-curves.
    pub sweep: bool,
    pub quick: bool,
    pub n_values: Vec<usize>,
    pub s_values: Vec<usize>,
    /// Overrides of the training settings (both the sweep and the per-subject models).
    pub epochs: Option<usize>,
    pub stride: Option<usize>,
    /// Subjects of the sweep: the first this many (default: all, `--quick`: 3).
    pub sweep_subjects: Option<usize>,
    pub seed: u64,
    pub jobs: usize,
    pub gait: GaitConfig,
    /// `subject/trial` of the trace figure (default: the first subject's patterned test trial).
    pub trace_trial: Option<String>,
    /// Start of the trace figure, s (default: 1 s before the first start of walking).
    pub trace_from_s: Option<f64>,
    pub trace_seconds: f64,
    /// Keep the trained models here (default: a temporary directory, removed at the end).
    pub keep_models: Option<PathBuf>,
    /// The command line, for the report.
    pub command: String,
}

impl Options {
    /// Defaults for everything but the paths.
    pub fn new(data: impl Into<PathBuf>, out: impl Into<PathBuf>) -> Options {
        Options {
            data: data.into(),
            out: out.into(),
            model: None,
            sweep: false,
            quick: false,
            n_values: paper::N_VALUES.to_vec(),
            s_values: paper::S_VALUES.to_vec(),
            epochs: None,
            stride: None,
            sweep_subjects: None,
            seed: 1,
            jobs: 1,
            gait: GaitConfig::default(),
            trace_trial: None,
            trace_from_s: None,
            trace_seconds: 10.0,
            keep_models: None,
            command: String::new(),
        }
    }
}

/// Runs `f(0..count)` on up to `jobs` threads; the results in index order, or the first error.
pub(crate) fn parallel<T, F>(count: usize, jobs: usize, f: F) -> Result<Vec<T>, EvalError>
where
    T: Send,
    F: Fn(usize) -> Result<T, EvalError> + Sync,
{
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let results: Mutex<Vec<Option<Result<T, EvalError>>>> =
        Mutex::new((0..count).map(|_| None).collect());
    std::thread::scope(|sc| {
        for _ in 0..jobs.clamp(1, count.max(1)) {
            sc.spawn(|| {
                loop {
                    if failed.load(Ordering::Relaxed) {
                        break;
                    }
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= count {
                        break;
                    }
                    let r = f(i);
                    if r.is_err() {
                        failed.store(true, Ordering::Relaxed);
                    }
                    results.lock().unwrap_or_else(|e| e.into_inner())[i] = Some(r);
                }
            });
        }
    });
    let mut out = Vec::with_capacity(count);
    for r in results.into_inner().unwrap_or_else(|e| e.into_inner()) {
        match r {
            Some(Ok(v)) => out.push(v),
            Some(Err(e)) => return Err(e),
            None => {}
        }
    }
    Ok(out)
}

/// A directory for model files, removed on drop unless kept.
pub(crate) struct ModelDir {
    pub(crate) path: PathBuf,
    remove: bool,
}

impl ModelDir {
    pub(crate) fn new(keep: Option<&Path>) -> Result<ModelDir, EvalError> {
        let (path, remove) = match keep {
            Some(p) => (p.to_path_buf(), false),
            None => (
                std::env::temp_dir().join(format!("exo-eval-models-{}", std::process::id())),
                true,
            ),
        };
        std::fs::create_dir_all(&path).map_err(|e| EvalError::io(&path, e))?;
        Ok(ModelDir { path, remove })
    }
}

impl Drop for ModelDir {
    fn drop(&mut self) {
        if self.remove {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// The gait settings of a subject: a body-weight-relative configuration without a mass gets
/// the subject's mass from `dataset.toml`.
pub fn gait_for(base: &GaitConfig, body_mass_kg: Option<f64>) -> GaitConfig {
    let mut g = base.clone();
    if g.body_weight_relative.is_some() && g.body_mass_kg.is_none() {
        g.body_mass_kg = body_mass_kg.map(|m| m as f32);
    }
    g
}

pub(crate) fn train_err(what: String, e: anyhow::Error) -> EvalError {
    EvalError::Train {
        what,
        error: format!("{e:#}"),
    }
}

/// The dataset, flattened, with the raw trials and masses aligned to `data.trials`.
pub(crate) struct Loaded<'a> {
    pub(crate) data: Data,
    pub(crate) trials: Vec<&'a Trial>,
    pub(crate) mass: BTreeMap<String, Option<f64>>,
    unit: f32,
    /// The live predictor's mounting check settings (default: exo-predict's).
    pub(crate) mounting: exo_predict::mounting::MountingConfig,
}

impl<'a> Loaded<'a> {
    pub(crate) fn new(ds: &'a Dataset) -> Result<Loaded<'a>, EvalError> {
        let data = Data::from_dataset(ds).map_err(|source| EvalError::Data {
            path: ds.root.clone(),
            error: Box::new(source),
        })?;
        let trials: Vec<&Trial> = ds.subjects.iter().flat_map(|s| &s.trials).collect();
        let aligned = trials.len() == data.trials.len()
            && trials
                .iter()
                .zip(&data.trials)
                .all(|(t, d)| t.name == d.trial && t.len() == d.len);
        if !aligned {
            return Err(EvalError::Mismatch {
                file: ds.root.display().to_string(),
                detail: "internal: the flattened trials do not line up with the dataset".into(),
            });
        }
        let unit = unit_to_newton(&data.force_unit).ok_or_else(|| EvalError::Option {
            option: "dataset.toml force_unit",
            detail: format!("{:?}: expected N, kgf or lbf", data.force_unit),
        })?;
        let mass = ds
            .subjects
            .iter()
            .map(|s| (s.id.clone(), s.meta.body_mass_kg))
            .collect();
        Ok(Loaded {
            data,
            trials,
            mass,
            unit,
            mounting: Default::default(),
        })
    }

    fn index_of(&self, label: &str) -> Option<usize> {
        self.data.trials.iter().position(|t| t.label() == label)
    }

    /// Runs `model` over trial `i` as a wearer would run it: with the session calibration of
    /// that trial ([`exo_train::eval::for_trial`]: IMU rotation and standing load, for models
    /// that carry them), then the live predictor's per-frame step.
    pub(crate) fn run(
        &self,
        model: &Model,
        i: usize,
        gait: &GaitConfig,
    ) -> Result<TrialRun, EvalError> {
        let td = &self.data.trials[i];
        let calibrated = exo_train::eval::for_trial(model, &self.data, td).map_err(|e| {
            EvalError::Calibration {
                trial: td.label(),
                error: format!("{e:#}"),
            }
        })?;
        let model = &calibrated;
        let mass = self.mass.get(&td.subject).copied().flatten();
        let input = TrialInput {
            data: td,
            t: &self.trials[i].t,
            switch: self.trials[i].assist_switch.as_deref(),
            body_mass_kg: mass,
            unit_to_n: self.unit,
            n_inputs: self.data.n_inputs(),
            mounting: &self.mounting,
        };
        trace::run_trial(model, &input, &gait_for(gait, mass))
    }
}

fn check(opts: &Options) -> Result<(), EvalError> {
    let bad = |option, detail: &str| {
        Err(EvalError::Option {
            option,
            detail: detail.to_string(),
        })
    };
    if opts.sweep && opts.n_values.is_empty() {
        return bad("--n-values", "expected at least one value");
    }
    if opts.sweep && opts.s_values.is_empty() {
        return bad("--s-values", "expected at least one value");
    }
    if opts.n_values.contains(&0) {
        return bad("--n-values", "n must be at least 1 frame");
    }
    if opts.epochs == Some(0) {
        return bad("--epochs", "expected at least 1");
    }
    if opts.stride == Some(0) {
        return bad("--stride", "expected at least 1");
    }
    if opts.sweep_subjects == Some(0) {
        return bad("--sweep-subjects", "expected at least 1");
    }
    if opts.jobs == 0 {
        return bad("--jobs", "expected at least 1");
    }
    if !(opts.trace_seconds > 0.0 && opts.trace_seconds.is_finite()) {
        return bad("--trace-seconds", "expected a duration > 0 s");
    }
    opts.gait.thresholds().map(|_| ()).or_else(|e| match e {
        // the mass may come from dataset.toml per subject
        exo_predict::gait::GaitConfigError::MissingBodyMass => Ok(()),
        e => Err(EvalError::Gait(e)),
    })
}

/// The training settings of the sweep and of the per-subject models.
fn train_configs(opts: &Options) -> (TrainConfig, TrainConfig) {
    // The paper's experiment as the paper trained it: none of exo-train's robustness measures
    // (alignment, load-relative targets, toe-off weighting, augmentation, validation blocks).
    // (The per-frame loop does calibrate each test trial, `Loaded::run`, so a given aligned
    // model runs as a wearer would run it; `exo-eval kfold` trains with the robust defaults.)
    let base = TrainConfig {
        seed: opts.seed,
        align: false,
        load_norm: false,
        toe_off_weight: 0.0,
        augment: exo_train::robust::Augment::none(),
        val_mode: exo_train::config::ValMode::Trials,
        ..TrainConfig::default()
    };
    let (mut sweep, mut subject) = if opts.quick {
        (
            TrainConfig {
                epochs: QUICK_SWEEP_EPOCHS,
                stride: QUICK_SWEEP_STRIDE,
                patience: QUICK_PATIENCE,
                ..base.clone()
            },
            TrainConfig {
                epochs: QUICK_SUBJECT_EPOCHS,
                patience: QUICK_PATIENCE,
                ..base
            },
        )
    } else {
        (base.clone(), base)
    };
    for c in [&mut sweep, &mut subject] {
        if let Some(e) = opts.epochs {
            c.epochs = e;
        }
        if let Some(s) = opts.stride {
            c.stride = s;
        }
        c.n = CURVE_FIXED;
        c.s = CURVE_FIXED;
    }
    (sweep, subject)
}

/// MAE in % of body weight from exo-train's per-subject MAEs (frame weighted).
fn pct_from_outcome(o: &Outcome, mass: &BTreeMap<String, Option<f64>>) -> Option<f64> {
    let mut sum = 0f64;
    let mut frames = 0usize;
    for (subject, mae, f) in &o.metrics.mae_per_subject_n {
        let m = mass.get(subject).copied().flatten().filter(|m| *m > 0.0)?;
        sum += mae / (m * exo_predict::gait::G as f64) * 100.0 * *f as f64;
        frames += f;
    }
    (frames > 0).then(|| sum / frames as f64)
}

fn sweep(
    ds: &Dataset,
    opts: &Options,
    cfg: &TrainConfig,
    mass: &BTreeMap<String, Option<f64>>,
    dir: &Path,
) -> Result<(SweepSettings, SweepResult), EvalError> {
    let k = opts
        .sweep_subjects
        .unwrap_or(if opts.quick {
            QUICK_SWEEP_SUBJECTS
        } else {
            usize::MAX
        })
        .min(ds.subjects.len());
    let sub = Dataset {
        root: ds.root.clone(),
        meta: ds.meta.clone(),
        subjects: ds.subjects[..k].to_vec(),
    };
    let data = Data::from_dataset(&sub).map_err(|source| EvalError::Data {
        path: ds.root.clone(),
        error: Box::new(source),
    })?;
    let mut points: Vec<(usize, usize)> = Vec::new();
    for &n in &opts.n_values {
        points.push((n, CURVE_FIXED));
    }
    for &s in &opts.s_values {
        points.push((CURVE_FIXED, s));
    }
    points.sort_unstable();
    points.dedup();
    // the longest windows first, so the threads finish together
    points.sort_by_key(|&(n, s)| std::cmp::Reverse((n, std::cmp::Reverse(s))));
    let settings = SweepSettings {
        subjects: data.subjects.clone(),
        split: "pooled (each subject: last patterned + first random trial test, 8 train)".into(),
        n_values: opts.n_values.clone(),
        s_values: opts.s_values.clone(),
        train: cfg.clone(),
    };
    tracing::info!(
        "sweep: {} models on subjects {} ({} epochs max, windows every {} frames, {} jobs)",
        points.len(),
        data.subjects.join(","),
        cfg.epochs,
        cfg.stride,
        opts.jobs
    );
    let bar = Progress::jobs("sweep", points.len());
    let results = parallel(points.len(), opts.jobs, |i| {
        let (n, s) = points[i];
        let c = TrainConfig {
            n,
            s,
            ..cfg.clone()
        };
        let out = dir.join(format!("sweep_n{n}_s{s}.safetensors"));
        let label = format!("n={n} s={s}");
        let t0 = Instant::now();
        let o = train_and_save(&data, &Split::Pooled, &c, &opts.gait, &out, |e, best| {
            tracing::debug!(
                "[{label}] epoch {} train mse {:.4} val mse {:.4}{}",
                e.epoch,
                e.train_mse,
                e.val_mse,
                if best { " *" } else { "" }
            )
        })
        .map_err(|e| train_err(format!("the sweep point {label}"), e))?;
        let m = &o.metrics;
        let (w, st) = (&m.swing_onset_walking, &m.swing_onset_start);
        let matched = w.matched + st.matched;
        let onset_abs_ms = (matched > 0).then(|| {
            let part = |t: &exo_train::eval::Timing| {
                if t.matched > 0 {
                    t.mean_abs_ms * t.matched as f64
                } else {
                    0.0
                }
            };
            (part(w) + part(st)) / matched as f64
        });
        let p = SweepPoint {
            n,
            s,
            mae_n: m.mae_n,
            rmse_n: m.rmse_n,
            mae_pct_bw: pct_from_outcome(&o, mass),
            onset_abs_ms,
            onsets_matched: matched,
            onsets_missed: w.missed + st.missed,
            test_frames: m.frames,
            train_windows: o.train_windows,
            epochs_run: o.epochs_run,
            best_epoch: o.best_epoch,
            train_secs: o.train_secs,
        };
        bar.suspend(|| {
            tracing::info!(
                "[{label}] test MAE {:.1} N ({}), best epoch {}/{}, {:.0} s",
                p.mae_n,
                p.mae_pct_bw
                    .map(|v| format!("{v:.2} % BW"))
                    .unwrap_or_else(|| "no body mass".into()),
                p.best_epoch,
                p.epochs_run,
                t0.elapsed().as_secs_f64()
            )
        });
        bar.job_done(&label);
        Ok(p)
    })?;
    bar.finish();
    let find = |n: usize, s: usize| results.iter().find(|p| p.n == n && p.s == s).cloned();
    let result = SweepResult {
        n_curve: opts
            .n_values
            .iter()
            .filter_map(|&n| find(n, CURVE_FIXED))
            .collect(),
        s_curve: opts
            .s_values
            .iter()
            .filter_map(|&s| find(CURVE_FIXED, s))
            .collect(),
    };
    Ok((settings, result))
}

/// Trained per-subject models and their test runs.
fn per_subject(
    ld: &Loaded,
    opts: &Options,
    cfg: &TrainConfig,
    dir: &Path,
    notes: &mut Vec<String>,
) -> Result<(Vec<ModelInfo>, Vec<TrialRun>), EvalError> {
    let subjects = ld.data.subjects.clone();
    tracing::info!(
        "per-subject models (paper split): {} subjects, {} epochs max, windows every {} frames",
        subjects.len(),
        cfg.epochs,
        cfg.stride
    );
    let bar = Progress::jobs("per-subject models", subjects.len());
    let done = parallel(subjects.len(), opts.jobs, |i| {
        let id = &subjects[i];
        let mass = ld.mass.get(id).copied().flatten();
        let gait = gait_for(&opts.gait, mass);
        let out = dir.join(format!("{id}.safetensors"));
        let o = train_and_save(
            &ld.data,
            &Split::Paper(id.clone()),
            cfg,
            &gait,
            &out,
            |e, best| {
                tracing::debug!(
                    "[{id}] epoch {} train mse {:.4} val mse {:.4}{}",
                    e.epoch,
                    e.train_mse,
                    e.val_mse,
                    if best { " *" } else { "" }
                )
            },
        )
        .map_err(|e| train_err(format!("the model of subject {id}"), e))?;
        for n in &o.notes {
            tracing::warn!("{n}");
        }
        let model = Model::load(&out)?;
        let mut runs = Vec::new();
        for label in &o.metrics.trials {
            let ti = ld.index_of(label).ok_or_else(|| EvalError::Mismatch {
                file: out.display().to_string(),
                detail: format!("test trial {label} is not in the dataset"),
            })?;
            runs.push(ld.run(&model, ti, &gait)?);
        }
        bar.suspend(|| {
            tracing::info!(
                "[{id}] test MAE {:.1} N over {}, best epoch {}/{}, {:.0} s",
                o.metrics.mae_n,
                o.metrics.trials.join(" + "),
                o.best_epoch,
                o.epochs_run,
                o.train_secs
            )
        });
        bar.job_done(id);
        let info = ModelInfo {
            label: id.clone(),
            model_id: format!("{:016x}", o.model_id),
            n: cfg.n,
            s: cfg.s,
            test_trials: o.metrics.trials.clone(),
            epochs_run: Some(o.epochs_run),
            best_epoch: Some(o.best_epoch),
            train_windows: Some(o.train_windows),
            train_secs: Some(o.train_secs),
        };
        Ok((info, runs, o.notes))
    })?;
    bar.finish();
    let mut infos = Vec::new();
    let mut runs = Vec::new();
    for (i, r, n) in done {
        infos.push(i);
        runs.extend(r);
        notes.extend(n);
    }
    Ok((infos, runs))
}

/// The given model on every subject's paper-split test trials.
fn given_model(
    ld: &Loaded,
    opts: &Options,
    model: &Model,
    path: &Path,
    notes: &mut Vec<String>,
) -> Result<(Vec<ModelInfo>, Vec<TrialRun>), EvalError> {
    let file = path.display().to_string();
    let (n, s) = (model.window(), model.horizon());
    let windows_of = |i: usize| data::window_ends(ld.data.trials[i].len, n, s, 1).count();
    let (parts, split_notes) = data::split(&ld.data, &Split::Pooled, windows_of, 0.0, opts.seed)
        .map_err(|source| EvalError::Data {
            path: opts.data.clone(),
            error: Box::new(source),
        })?;
    notes.extend(split_notes);
    let labels: Vec<String> = parts
        .test
        .iter()
        .map(|&i| ld.data.trials[i].label())
        .collect();
    let training = &model.meta().training;
    let seen: Vec<&str> = ["train_trials", "val_trials"]
        .iter()
        .filter_map(|k| training.get(*k).and_then(|v| v.as_array()))
        .flatten()
        .filter_map(|v| v.as_str())
        .collect();
    let overlap: Vec<&String> = labels
        .iter()
        .filter(|l| seen.contains(&l.as_str()))
        .collect();
    if !overlap.is_empty() {
        let msg = format!(
            "the model was trained on {} of the {} test trials ({}): its errors there are not test errors",
            overlap.len(),
            labels.len(),
            overlap
                .iter()
                .map(|s| s.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
        tracing::warn!("{msg}");
        notes.push(msg);
    }
    tracing::info!(
        "evaluating {file} (n = {n}, s = {s}) on {} test trials",
        labels.len()
    );
    let runs = parallel(parts.test.len(), opts.jobs, |k| {
        ld.run(model, parts.test[k], &opts.gait)
    })?;
    let info = ModelInfo {
        label: file,
        model_id: format!("{:016x}", model.model_id()),
        n,
        s,
        test_trials: labels,
        epochs_run: None,
        best_epoch: None,
        train_windows: None,
        train_secs: None,
    };
    Ok((vec![info], runs))
}

/// Picks the trace trial (and the trials of the per-frame CSV: it and its subject's other test
/// trial) and the figure's time span.
fn pick_trace(
    runs: &[TrialRun],
    timings: &[TrialTiming],
    opts: &Options,
) -> Result<(usize, Vec<usize>, f64, f64), EvalError> {
    let usable: Vec<usize> = (0..runs.len()).filter(|&i| runs[i].frames() > 1).collect();
    let idx = match &opts.trace_trial {
        Some(label) => usable
            .iter()
            .copied()
            .find(|&i| runs[i].label() == *label)
            .ok_or_else(|| EvalError::Option {
                option: "--trace-trial",
                detail: format!(
                    "{label:?} is not an evaluated test trial (test trials: {})",
                    runs.iter()
                        .map(|r| r.label())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            })?,
        None => usable
            .iter()
            .copied()
            .find(|&i| !runs[i].random)
            .or_else(|| usable.first().copied())
            .ok_or_else(|| EvalError::Option {
                option: "--data",
                detail: "no test trial is longer than n + s frames: nothing to evaluate".into(),
            })?,
    };
    let run = &runs[idx];
    let mut csv = vec![idx];
    if let Some(j) = usable
        .iter()
        .copied()
        .find(|&j| j != idx && runs[j].subject == run.subject)
    {
        csv.push(j);
    }
    let (t0, t1) = (run.t[0], run.t[run.t.len() - 1]);
    let from = match opts.trace_from_s {
        Some(f) => f,
        None => timings[idx]
            .onsets
            .iter()
            .find(|o| o.start)
            .map(|o| run.t[o.measured] - 1.0)
            .unwrap_or(t0),
    };
    let from = from.clamp(t0, t1);
    let to = (from + opts.trace_seconds).min(t1);
    if to <= from {
        return Err(EvalError::Option {
            option: "--trace-from",
            detail: format!(
                "{from:.2} s leaves no time in {} (evaluated {t0:.2}..{t1:.2} s)",
                run.label()
            ),
        });
    }
    Ok((idx, csv, from, to))
}

/// Runs the whole evaluation and writes every output into `opts.out`.
pub fn run(opts: &Options) -> Result<Report, EvalError> {
    let t_start = Instant::now();
    check(opts)?;
    let ds = read_dataset(&opts.data).map_err(|source| EvalError::Dataset {
        path: opts.data.clone(),
        error: Box::new(source),
    })?;
    let ld = Loaded::new(&ds)?;
    tracing::info!(
        "dataset {}: {} subjects, {} trials, cells {:?}{}",
        opts.data.display(),
        ld.data.subjects.len(),
        ld.data.trials.len(),
        ld.data.outputs,
        if ld.trials.iter().any(|t| t.assist_switch.is_some()) {
            ", with assist_switch"
        } else {
            ""
        }
    );
    let mut notes = Vec::new();
    for (id, m) in &ld.mass {
        if m.is_none() {
            notes.push(format!(
                "subject {id} has no body_mass_kg in dataset.toml: no % of body weight"
            ));
        }
    }
    // a given model is checked before anything is trained
    let given = match &opts.model {
        Some(p) => {
            let m = Model::load(p)?;
            trace::check_model(&m, &ld.data, &p.display().to_string())?;
            Some((m, p))
        }
        None => None,
    };
    std::fs::create_dir_all(&opts.out).map_err(|e| EvalError::io(&opts.out, e))?;
    let dir = ModelDir::new(opts.keep_models.as_deref())?;
    let (sweep_cfg, subject_cfg) = train_configs(opts);

    let (sweep_settings, sweep_result) = if opts.sweep {
        let (s, r) = sweep(&ds, opts, &sweep_cfg, &ld.mass, &dir.path)?;
        (Some(s), Some(r))
    } else {
        (None, None)
    };
    let (models, runs) = match &given {
        Some((m, p)) => given_model(&ld, opts, m, p, &mut notes)?,
        None => per_subject(&ld, opts, &subject_cfg, &dir.path, &mut notes)?,
    };
    let timings: Vec<TrialTiming> = runs.iter().map(timing::trial_timing).collect();
    let evaluation = summary::evaluate(&runs, &timings);
    let (trace_idx, csv_idx, from_s, to_s) = pick_trace(&runs, &timings, opts)?;

    let mut report = Report {
        tool: concat!("exo-eval ", env!("CARGO_PKG_VERSION")).to_string(),
        command: opts.command.clone(),
        dataset: DatasetInfo {
            path: opts.data.display().to_string(),
            description: ds.meta.description.clone(),
            subjects: ld.data.subjects.clone(),
            trials: ld.data.trials.len(),
            frames: ld.data.trials.iter().map(|t| t.len).sum(),
            force_unit: ld.data.force_unit.clone(),
            cells: ld.data.outputs.clone(),
            switch_column: ld.trials.iter().any(|t| t.assist_switch.is_some()),
            body_mass_kg: ld.mass.clone(),
        },
        mode: if opts.model.is_some() {
            "given model".into()
        } else {
            "per-subject models".into()
        },
        settings: Settings {
            quick: opts.quick,
            jobs: opts.jobs,
            seed: opts.seed,
            sweep: sweep_settings,
            per_subject: opts.model.is_none().then_some(subject_cfg),
            model: opts.model.as_ref().map(|p| p.display().to_string()),
            gait: opts.gait.clone(),
            start_pause_s: timing::PAUSE_FRAMES as f64 / exo_shared::dataset::FRAME_RATE_HZ,
            match_window_s: timing::MATCH_FRAMES as f64 / exo_shared::dataset::FRAME_RATE_HZ,
        },
        sweep: sweep_result,
        evaluation,
        models,
        trace: TraceInfo {
            trial: runs[trace_idx].label(),
            from_s,
            to_s,
        },
        files: Vec::new(),
        notes,
        paper: paper::numbers(),
        wall_s: 0.0,
    };
    report.wall_s = t_start.elapsed().as_secs_f64();
    report::write_all(&opts.out, &mut report, &runs, &timings, trace_idx, &csv_idx)?;
    tracing::info!(
        "wrote {} files to {} in {:.0} s",
        report.files.len(),
        opts.out.display(),
        report.wall_s
    );
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parallel_keeps_order_and_reports_the_first_error() {
        let v = parallel(7, 3, |i| Ok(i * 10)).unwrap();
        assert_eq!(v, [0, 10, 20, 30, 40, 50, 60]);
        let e = parallel(5, 2, |i| {
            if i == 2 {
                Err(EvalError::Option {
                    option: "x",
                    detail: format!("job {i}"),
                })
            } else {
                Ok(i)
            }
        })
        .unwrap_err();
        assert_eq!(e.to_string(), "x: job 2");
        assert!(parallel(0, 2, Ok::<usize, EvalError>).unwrap().is_empty());
    }

    #[test]
    fn quick_settings_and_overrides() {
        let mut o = Options::new("d", "o");
        o.quick = true;
        let (sw, su) = train_configs(&o);
        assert_eq!((sw.epochs, sw.stride, sw.patience), (10, 10, 3));
        assert_eq!((su.epochs, su.stride, su.patience), (15, 5, 3));
        assert_eq!(
            (su.n, su.s, su.hidden, su.fc.as_slice()),
            (20, 20, 32, &[16][..])
        );
        o.epochs = Some(2);
        o.stride = Some(7);
        let (sw, su) = train_configs(&o);
        assert_eq!((sw.epochs, sw.stride, su.epochs, su.stride), (2, 7, 2, 7));
        o.quick = false;
        o.epochs = None;
        let (sw, _) = train_configs(&o);
        assert_eq!(sw.epochs, TrainConfig::default().epochs);
    }

    #[test]
    fn option_checks() {
        let mut o = Options::new("d", "o");
        o.sweep = true;
        o.n_values = vec![0, 5];
        assert!(check(&o).unwrap_err().to_string().contains("--n-values"));
        o.n_values = vec![5];
        o.trace_seconds = 0.0;
        assert!(
            check(&o)
                .unwrap_err()
                .to_string()
                .contains("--trace-seconds")
        );
        o.trace_seconds = 5.0;
        assert!(check(&o).is_ok());
        o.gait.toe_threshold_n = -1.0;
        assert!(
            check(&o)
                .unwrap_err()
                .to_string()
                .contains("toe_threshold_n")
        );
    }
}
