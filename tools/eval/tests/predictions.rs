//! `exo-eval predict` end to end: a tiny model trained on a synthetic dataset runs over every
//! trial; each CSV row must equal what the live predictor's own `PredictionStep` gives when
//! driven directly (after the same session calibration), for the frame the prediction is for.
//! A dataset with only heel and toe cells, no body mass and long quiet standing works as it is.

mod common;

use common::{exo_eval, ok};

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use exo_predict::gait::{GaitConfig, heel_strike_event};
use exo_predict::model::Model;
use exo_predict::mounting::{Mounting, MountingConfig};
use exo_predict::step::PredictionStep;
use exo_shared::dataset::read_dataset;
use exo_shared::payload::{FEET, event, phase};
use exo_train::config::TrainConfig;
use exo_train::data::Split;
use exo_train::trials::Data;

/// A model trained for one epoch on `train` (exo-train's defaults otherwise: aligned inputs,
/// load-relative targets), tested on `test`.
fn tiny_model(data_dir: &Path, train: &[&str], test: &[&str], out: &Path) -> Model {
    let ds = read_dataset(data_dir).unwrap();
    let data = Data::from_dataset(&ds).unwrap();
    let cfg = TrainConfig {
        epochs: 1,
        stride: 10,
        hidden: 8,
        fc: vec![8],
        n: 10,
        s: 5,
        ..TrainConfig::default()
    };
    let labels = |v: &[&str]| v.iter().map(|s| s.to_string()).collect();
    let split = Split::Trials {
        train: labels(train),
        test: labels(test),
    };
    exo_train::train_and_save(&data, &split, &cfg, &GaitConfig::default(), out, |_, _| {}).unwrap();
    Model::load(out).unwrap()
}

type Rows = Vec<BTreeMap<String, String>>;

fn read_csv(p: &Path) -> (Vec<String>, Rows) {
    let text = std::fs::read_to_string(p).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            assert_eq!(v.len(), header.len(), "{l}");
            header
                .iter()
                .cloned()
                .zip(v.into_iter().map(String::from))
                .collect()
        })
        .collect();
    (header, rows)
}

fn f32_of(row: &BTreeMap<String, String>, k: &str) -> f32 {
    row.get(k)
        .unwrap_or_else(|| panic!("no column {k}"))
        .parse()
        .unwrap_or_else(|e| panic!("{k}: {e}"))
}

/// Every row against a direct run of `PredictionStep` on the calibrated model of its trial.
fn check_against_direct_step(
    data_dir: &Path,
    model: &Model,
    csv: &Path,
    mounting: &MountingConfig,
) -> usize {
    let ds = read_dataset(data_dir).unwrap();
    let data = Data::from_dataset(&ds).unwrap();
    let raw: Vec<_> = ds.subjects.iter().flat_map(|s| &s.trials).collect();
    let (_, rows) = read_csv(csv);
    let (n, s) = (model.window(), model.horizon());
    let ni = data.n_inputs();
    let no = data.n_outputs();
    let mut k = 0;
    for (ti, t) in data.trials.iter().enumerate() {
        let m = exo_train::eval::for_trial(model, &data, t).unwrap();
        let mut step = PredictionStep::with_mounting(m, &GaitConfig::default(), mounting).unwrap();
        let mut produced = 0;
        for e in 0..t.len {
            let Some(p) = step.step(&t.x[e * ni..(e + 1) * ni]).unwrap() else {
                continue;
            };
            if e + s >= t.len {
                break;
            }
            produced += 1;
            let target = e + s;
            let row = &rows[k];
            k += 1;
            assert_eq!(row["subject"], t.subject);
            assert_eq!(row["trial"], t.trial);
            // the row is the frame the prediction is FOR
            assert_eq!(row["frame"], target.to_string(), "{}", t.label());
            assert_eq!(row["input_frame"], e.to_string());
            assert_eq!(row["t"].parse::<f64>().unwrap(), raw[ti].t[target]);
            for (c, name) in data.outputs.iter().enumerate() {
                assert_eq!(
                    f32_of(row, &format!("{name}_measured")),
                    t.y[target * no + c],
                    "{} frame {target} {name}",
                    t.label()
                );
                assert_eq!(
                    f32_of(row, &format!("{name}_predicted")),
                    p.outputs[c],
                    "{} frame {target} {name}",
                    t.label()
                );
            }
            let verdict = match p.mounting {
                Mounting::Ok => "ok",
                Mounting::Settling => "settling",
                Mounting::Tilted { .. } => "tilted",
                Mounting::Reversed { .. } => "reversed",
                Mounting::Unconfirmed => "unconfirmed",
            };
            assert_eq!(row["mounting"], verdict, "{} frame {target}", t.label());
            for (foot, side) in ["left", "right"].iter().enumerate().take(FEET) {
                assert_eq!(
                    row[&format!("phase_{side}")],
                    phase::NAMES[p.phase[foot] as usize]
                );
                let bit = |b: u32| if p.events & b != 0 { "1" } else { "0" };
                assert_eq!(
                    row[&format!("swing_onset_{side}")],
                    bit(event::swing_onset(foot))
                );
                assert_eq!(
                    row[&format!("heel_strike_{side}")],
                    bit(heel_strike_event(foot))
                );
            }
        }
        assert_eq!(produced, t.len - (n - 1 + s), "{}", t.label());
    }
    assert_eq!(k, rows.len(), "rows left over");
    k
}

fn sum_col(rows: &Rows, k: &str) -> usize {
    rows.iter().map(|r| r[k].parse::<usize>().unwrap()).sum()
}

#[test]
fn predictions_csv_rows_equal_a_direct_prediction_step_run() {
    let dir = common::tmp_dir("predict");
    let data = dir.join("data");
    common::write_dataset_with(
        &data,
        &common::Synth {
            subjects: 2,
            trials: 2,
            ..common::Synth::default()
        },
    );
    let model_file = dir.join("m.safetensors");
    let model = tiny_model(&data, &["s01/t01", "s02/t01"], &["s01/t02"], &model_file);
    assert!(
        model.file_meta().align.is_some(),
        "the test needs an aligned model (calibrated per trial)"
    );
    // exo-eval predict into `out`, with extra arguments
    let predict = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "predict",
            "--data",
            data.to_str().unwrap(),
            "--model",
            model_file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        exo_eval(&args)
    };
    let out = dir.join("out");
    ok(&predict(&out, &["--jobs", "2"]));
    let csv = out.join("predictions.csv");
    let rows = check_against_direct_step(&data, &model, &csv, &MountingConfig::default());
    assert_eq!(rows, 4 * (1000 - (10 - 1 + 5)));
    // --mounting: the same check settings as exo-predict's (here a longer settling and the
    // stricter rule)
    let strict_file = dir.join("strict.toml");
    std::fs::write(&strict_file, "settle_frames = 500\nrequire_swing = true\n").unwrap();
    let strict_out = dir.join("strict");
    let strict_arg = ["--mounting", strict_file.to_str().unwrap()];
    ok(&predict(&strict_out, &strict_arg));
    let strict = MountingConfig {
        settle_frames: 500,
        require_swing: true,
        ..Default::default()
    };
    let strict_csv = strict_out.join("predictions.csv");
    check_against_direct_step(&data, &model, &strict_csv, &strict);
    let (_, strict_rows) = read_csv(&strict_csv);
    let held = |rows: &Rows, v: &str| rows.iter().filter(|r| r["mounting"] == v).count();
    let default_rows = read_csv(&csv).1;
    assert!(held(&strict_rows, "settling") > held(&default_rows, "settling"));
    assert_eq!(held(&default_rows, "unconfirmed"), 0);
    // a setting out of range is refused naming the file and the field
    std::fs::write(&strict_file, "max_heading_deg = 0\n").unwrap();
    let o = predict(&strict_out, &strict_arg);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("strict.toml") && err.contains("mounting.max_heading_deg = 0"),
        "{err}"
    );
    let (header, rows) = read_csv(&csv);
    assert_eq!(
        &header[..5],
        ["subject", "trial", "frame", "t", "input_frame"]
    );
    assert!(header.contains(&"left_mid_predicted".to_string()));
    // the measured force's tracker finds the walking's toe-offs in every trial
    assert!(sum_col(&rows, "measured_swing_onset_left") >= 4 * 4);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("predictions.json")).unwrap())
            .unwrap();
    assert_eq!(meta["rows"], rows.len());
    assert_eq!(meta["s"], 5);
    assert!(meta["row"].as_str().unwrap().contains("frame - 5"));
    assert_eq!(meta["columns"].as_array().unwrap().len(), header.len());
    let notes = meta["notes"].to_string();
    assert!(
        notes.contains("trained on 2 of these trials (s01/t01, s02/t01)"),
        "{notes}"
    );
}

#[test]
fn heel_and_toe_cells_without_body_mass_and_long_standing_work_as_they_are() {
    let dir = common::tmp_dir("predict-heeltoe");
    let data = dir.join("data");
    common::write_dataset_with(
        &data,
        &common::Synth {
            subjects: 1,
            trials: 2,
            secs: 40.0,
            heel_toe_only: true,
            body_mass: false,
            standing_s: 30.0,
            ..common::Synth::default()
        },
    );
    let model_file = dir.join("m.safetensors");
    let model = tiny_model(&data, &["s01/t01"], &["s01/t02"], &model_file);
    assert_eq!(
        model.meta().outputs,
        ["left_heel", "left_toe", "right_heel", "right_toe"]
    );
    let out: PathBuf = dir.join("out");
    let o = exo_eval(&[
        "predict",
        "--data",
        data.to_str().unwrap(),
        "--model",
        model_file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    ok(&o);
    let csv = out.join("predictions.csv");
    assert_eq!(
        check_against_direct_step(&data, &model, &csv, &MountingConfig::default()),
        2 * (4000 - 14)
    );
    let (header, rows) = read_csv(&csv);
    assert!(!header.iter().any(|h| h.contains("mid")), "{header:?}");
    for r in &rows {
        for c in ["left_toe_predicted", "right_heel_predicted"] {
            assert!(f32_of(r, c).is_finite());
        }
    }
    // 30 s of quiet standing, then the bouts: the measured tracker on heel + toe alone finds
    // the toe-offs, none of them during the standing
    let onsets: Vec<f64> = rows
        .iter()
        .filter(|r| r["measured_swing_onset_left"] == "1")
        .map(|r| r["t"].parse().unwrap())
        .collect();
    assert!(onsets.len() >= 2 * 4, "{onsets:?}");
    assert!(onsets.iter().all(|&t| t > 30.0), "{onsets:?}");
}

#[test]
fn a_model_for_other_cells_is_refused_naming_the_file() {
    let dir = common::tmp_dir("predict-mismatch");
    let full = dir.join("full");
    common::write_dataset_with(&full, &common::Synth::default());
    let heel_toe = dir.join("heeltoe");
    common::write_dataset_with(
        &heel_toe,
        &common::Synth {
            heel_toe_only: true,
            ..common::Synth::default()
        },
    );
    let model_file = dir.join("m.safetensors");
    tiny_model(&full, &["s01/t01", "s01/t02"], &["s01/t03"], &model_file);
    let o = exo_eval(&[
        "predict",
        "--data",
        heel_toe.to_str().unwrap(),
        "--model",
        model_file.to_str().unwrap(),
        "--out",
        dir.join("out").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("m.safetensors does not fit the dataset"),
        "{err}"
    );
    assert!(err.contains("predicts cells"), "{err}");
}
