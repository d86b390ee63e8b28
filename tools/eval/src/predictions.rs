//! `exo-eval predict`: the live streaming predictor over every trial of a dataset, written as
//! one per-frame CSV a researcher can score in pandas (`predictions.csv`), with a JSON sidecar
//! describing the columns and the run (`predictions.json`).
//!
//! Every trial goes through the same per-frame loop as the evaluation ([`crate::trace`]): the
//! model calibrated to the trial as a wearer would run it ([`exo_train::eval::for_trial`]), then
//! the live predictor's own [`exo_predict::step::PredictionStep`] frame by frame. A row is the
//! frame a prediction is **for** (its target): `frame` and `t` are that frame's index and time,
//! `input_frame = frame − s` is the last IMU frame the prediction was made from, so at run time
//! the prediction was available `s` frames (s × 10 ms) before `t`. The first row of a trial is
//! frame `n − 1 + s`; predictions made in the last `s` frames (no measured force to compare)
//! are not written.
//!
//! Columns, in order:
//! `subject, trial, frame, t, input_frame`, then `<cell>_measured` for every model cell, then
//! `<cell>_predicted` (N; cells in model order, e.g. `left_heel`), then per foot
//! `phase_<foot>` (the predicted-force gait phase: `unknown`, `heel-strike`, `support`,
//! `toe-off`, `swing`), `swing_onset_<foot>` and `heel_strike_<foot>` (1 in the frame the gait
//! tracker on the predicted force fires that event, else 0), and the same three from the same
//! tracker settings on the measured force (`measured_phase_<foot>`, `measured_swing_onset_<foot>`,
//! `measured_heel_strike_<foot>`) so timing can be scored without re-implementing the tracker,
//! and last `mounting`: the live predictor's mounting check when the prediction was made
//! (`ok`, `settling`, `tilted`, `reversed`, `unconfirmed`; anything but `ok` and the actuator would not have
//! assisted on that prediction, see `exo_predict::mounting`).
//!
//! One file for all trials (the `subject` and `trial` columns tell them apart: one
//! `pd.read_csv`, then `groupby`), in dataset order.

use std::io::Write;
use std::path::{Path, PathBuf};

use exo_predict::gait::{GaitConfig, heel_strike_event};
use exo_predict::model::Model;
use exo_predict::mounting::Mounting;
use exo_shared::dataset::read_dataset;
use exo_shared::payload::{FEET, event, phase, side};
use serde::Serialize;

use crate::EvalError;
use crate::experiment::{Loaded, parallel};
use crate::trace::{self, TrialRun};

/// The CSV file name in the output directory.
pub const CSV_FILE: &str = "predictions.csv";
/// The JSON sidecar.
pub const JSON_FILE: &str = "predictions.json";

/// What `exo-eval predict` does.
#[derive(Debug, Clone)]
pub struct PredictOptions {
    pub data: PathBuf,
    pub model: PathBuf,
    pub out: PathBuf,
    pub gait: GaitConfig,
    /// The live predictor's mounting check settings (the `mounting` column).
    pub mounting: exo_predict::mounting::MountingConfig,
    /// Trials run at once.
    pub jobs: usize,
}

/// One trial in the CSV.
#[derive(Debug, Clone, Serialize)]
pub struct TrialRows {
    pub subject: String,
    pub trial: String,
    /// Rows written (0 for a trial shorter than n + s frames).
    pub rows: usize,
    /// Trial frame of its first row.
    pub first_frame: usize,
}

/// The JSON sidecar.
#[derive(Debug, Clone, Serialize)]
pub struct PredictSummary {
    pub tool: String,
    pub dataset: String,
    pub model: String,
    pub model_id: String,
    /// Window and horizon, frames.
    pub n: usize,
    pub s: usize,
    pub frame_rate_hz: f64,
    /// What a row is.
    pub row: String,
    pub columns: Vec<String>,
    pub force_unit: String,
    pub gait: GaitConfig,
    pub trials: Vec<TrialRows>,
    pub rows: usize,
    pub notes: Vec<String>,
}

/// The CSV header for these cells.
pub fn columns(cells: &[String]) -> Vec<String> {
    let mut c: Vec<String> = ["subject", "trial", "frame", "t", "input_frame"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    c.extend(cells.iter().map(|k| format!("{k}_measured")));
    c.extend(cells.iter().map(|k| format!("{k}_predicted")));
    for prefix in ["", "measured_"] {
        for foot in side::NAMES.iter().take(FEET) {
            c.push(format!("{prefix}phase_{foot}"));
        }
        for foot in side::NAMES.iter().take(FEET) {
            c.push(format!("{prefix}swing_onset_{foot}"));
        }
        for foot in side::NAMES.iter().take(FEET) {
            c.push(format!("{prefix}heel_strike_{foot}"));
        }
    }
    c.push("mounting".into());
    c
}

fn mounting_name(m: &Mounting) -> &'static str {
    match m {
        Mounting::Ok => "ok",
        Mounting::Settling => "settling",
        Mounting::Tilted { .. } => "tilted",
        Mounting::Reversed { .. } => "reversed",
        Mounting::Unconfirmed => "unconfirmed",
    }
}

fn phase_name(p: u32) -> &'static str {
    phase::NAMES.get(p as usize).copied().unwrap_or("unknown")
}

/// A CSV field: quoted when it holds a comma, quote or line break.
fn field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Appends the rows of one run.
pub fn write_rows(w: &mut impl Write, run: &TrialRun) -> std::io::Result<()> {
    let k = run.n_cells();
    let (subject, trial) = (field(&run.subject), field(&run.trial));
    let mut line = String::new();
    for i in 0..run.frames() {
        use std::fmt::Write as _;
        line.clear();
        let _ = write!(
            line,
            "{subject},{trial},{},{},{}",
            run.first + i,
            run.t[i],
            run.made_at[i]
        );
        for v in &run.measured[i * k..(i + 1) * k] {
            let _ = write!(line, ",{v}");
        }
        for v in &run.predicted[i * k..(i + 1) * k] {
            let _ = write!(line, ",{v}");
        }
        for (phases, events) in [
            (&run.phases_predicted[i], run.events_predicted[i]),
            (&run.phases_measured[i], run.events_measured[i]),
        ] {
            for p in phases.iter() {
                let _ = write!(line, ",{}", phase_name(*p));
            }
            for foot in 0..FEET {
                let _ = write!(line, ",{}", (events & event::swing_onset(foot) != 0) as u8);
            }
            for foot in 0..FEET {
                let _ = write!(line, ",{}", (events & heel_strike_event(foot) != 0) as u8);
            }
        }
        let _ = write!(line, ",{}", run.mounting.get(i).map_or("", mounting_name));
        line.push('\n');
        w.write_all(line.as_bytes())?;
    }
    Ok(())
}

/// Runs the model over every trial of the dataset and writes `predictions.csv` and
/// `predictions.json` into `opts.out`.
pub fn run(opts: &PredictOptions) -> Result<PredictSummary, EvalError> {
    if opts.jobs == 0 {
        return Err(EvalError::Option {
            option: "--jobs",
            detail: "expected at least 1".into(),
        });
    }
    opts.gait.thresholds().map(|_| ()).or_else(|e| match e {
        // the mass may come from dataset.toml per subject
        exo_predict::gait::GaitConfigError::MissingBodyMass => Ok(()),
        e => Err(EvalError::Gait(e)),
    })?;
    let ds = read_dataset(&opts.data).map_err(|source| EvalError::Dataset {
        path: opts.data.clone(),
        error: Box::new(source),
    })?;
    opts.mounting.validate().map_err(EvalError::Mounting)?;
    let mut ld = Loaded::new(&ds)?;
    ld.mounting = opts.mounting;
    let file = opts.model.display().to_string();
    let model = Model::load(&opts.model)?;
    trace::check_model(&model, &ld.data, &file)?;
    std::fs::create_dir_all(&opts.out).map_err(|e| EvalError::io(&opts.out, e))?;
    let (n, s) = (model.window(), model.horizon());
    let mut notes = Vec::new();
    let training = &model.meta().training;
    let seen: Vec<&str> = ["train_trials"]
        .iter()
        .filter_map(|k| training.get(*k).and_then(|v| v.as_array()))
        .flatten()
        .filter_map(|v| v.as_str())
        .collect();
    let trained_on: Vec<String> = ld
        .data
        .trials
        .iter()
        .map(|t| t.label())
        .filter(|l| seen.contains(&l.as_str()))
        .collect();
    if !trained_on.is_empty() {
        notes.push(format!(
            "the model was trained on {} of these trials ({}): their rows are not test predictions",
            trained_on.len(),
            trained_on.join(", ")
        ));
    }
    tracing::info!(
        "predicting {} trials of {} with {file} (n = {n}, s = {s})",
        ld.data.trials.len(),
        opts.data.display()
    );
    let runs = parallel(ld.data.trials.len(), opts.jobs, |i| {
        ld.run(&model, i, &opts.gait)
    })?;
    let cells = model.meta().outputs.clone();
    let cols = columns(&cells);
    let path = opts.out.join(CSV_FILE);
    let io = |e| EvalError::io(&path, e);
    let f = std::fs::File::create(&path).map_err(io)?;
    let mut w = std::io::BufWriter::new(f);
    writeln!(w, "{}", cols.join(",")).map_err(io)?;
    let mut trials = Vec::new();
    let mut rows = 0;
    for run in &runs {
        write_rows(&mut w, run).map_err(io)?;
        if run.frames() == 0 {
            notes.push(format!(
                "{}: shorter than n + s = {} frames, no prediction",
                run.label(),
                n + s
            ));
        }
        rows += run.frames();
        trials.push(TrialRows {
            subject: run.subject.clone(),
            trial: run.trial.clone(),
            rows: run.frames(),
            first_frame: run.first,
        });
    }
    w.flush().map_err(io)?;
    let summary = PredictSummary {
        tool: concat!("exo-eval ", env!("CARGO_PKG_VERSION")).to_string(),
        dataset: opts.data.display().to_string(),
        model: file,
        model_id: format!("{:016x}", model.model_id()),
        n,
        s,
        frame_rate_hz: model.meta().frame_rate_hz,
        row: format!(
            "the frame a prediction is for: `frame`/`t` are the target frame, the prediction was \
             made from the window ending at `input_frame` = frame - {s} ({} ms earlier)",
            s as f64 * 1000.0 / model.meta().frame_rate_hz
        ),
        columns: cols,
        force_unit: "N".into(),
        gait: opts.gait.clone(),
        trials,
        rows,
        notes,
    };
    write_json(&opts.out.join(JSON_FILE), &summary)?;
    Ok(summary)
}

pub(crate) fn write_json(path: &Path, v: &impl Serialize) -> Result<(), EvalError> {
    let text = serde_json::to_string_pretty(v).map_err(|e| EvalError::Io {
        path: path.to_path_buf(),
        error: std::io::Error::other(e),
    })?;
    std::fs::write(path, text + "\n").map_err(|e| EvalError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_names_cells_and_both_trackers() {
        let c = columns(&["left_heel".into(), "left_toe".into()]);
        assert_eq!(
            &c[..9],
            [
                "subject",
                "trial",
                "frame",
                "t",
                "input_frame",
                "left_heel_measured",
                "left_toe_measured",
                "left_heel_predicted",
                "left_toe_predicted"
            ]
        );
        assert!(c.contains(&"swing_onset_right".to_string()));
        assert!(c.contains(&"measured_heel_strike_left".to_string()));
        assert_eq!(c.len(), 9 + 2 * 6 + 1);
        assert_eq!(c.last().map(String::as_str), Some("mounting"));
    }

    #[test]
    fn fields_with_commas_are_quoted() {
        assert_eq!(field("s01"), "s01");
        assert_eq!(field("a,b"), "\"a,b\"");
        assert_eq!(field("say \"hi\""), "\"say \"\"hi\"\"\"");
    }
}
