//! Real data end to end, as CI runs it: Moticon OpenGo exports of one person
//! (`tests/fixtures/moticon/`, three walks) imported with `exo-import`'s library, then
//! `exo-eval kfold --over trials` (train a model per fold, run every test trial through the live
//! predictor after its session calibration, score it) and `exo-eval predict` with a fold's model
//! (the per-frame CSV). The IMU is the insole's, at the foot: the general IMU-site form carries it.
//! Tiny trainings: this proves the path, not the accuracy (docs/results/moticon.md has that).

mod common;

use common::{exo_eval, kfold, ok};

use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/moticon")
        .join(name)
}

#[test]
fn moticon_exports_import_train_predict_and_evaluate() {
    let dir = common::tmp_dir("moticon");
    let data = dir.join("data");
    let files: Vec<PathBuf> = [
        "230927_102114.txt",
        "230927_102137.txt",
        "230927_102231.txt",
    ]
    .iter()
    .map(|f| fixture(f))
    .collect();
    let names: Vec<String> = ["t01", "t02", "t03"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let imported = exo_import::import_moticon(&files, &data, "p01", &names, false).unwrap();
    let frames: usize = imported.iter().map(|i| i.recording.trial.len()).sum();

    let out = dir.join("out");
    let models = dir.join("models");
    let r = kfold(&data, &out, "trials", "3", Some(&models));
    let folds = r["folds"].as_array().unwrap();
    assert_eq!(folds.len(), 3);
    let mut tested: Vec<String> = Vec::new();
    for f in folds {
        let s = &f["scores"];
        assert!(s["mae_n"].as_f64().unwrap().is_finite(), "{f}");
        // the measured toe-offs of real walking are found and scored (matched or missed)
        let toe_offs = s["toe_off_first"]["events"].as_u64().unwrap()
            + s["toe_off_later"]["events"].as_u64().unwrap();
        assert!(toe_offs >= 4, "{s}");
        for t in f["test_trials"].as_array().unwrap() {
            tested.push(t.as_str().unwrap().to_string());
        }
    }
    tested.sort();
    assert_eq!(tested, ["p01/t01", "p01/t02", "p01/t03"]);
    // every frame a prediction is for is scored: all but the first n + s − 1 of each trial
    let scored = r["all"]["frames"].as_u64().unwrap() as usize;
    assert_eq!(scored, frames - 3 * (20 + 20 - 1), "{}", r["all"]);

    let pred = dir.join("pred");
    ok(&exo_eval(&[
        "predict",
        "--data",
        data.to_str().unwrap(),
        "--model",
        models.join("trials-fold001.safetensors").to_str().unwrap(),
        "--out",
        pred.to_str().unwrap(),
    ]));
    let csv = std::fs::read_to_string(pred.join("predictions.csv")).unwrap();
    let header = csv.lines().next().unwrap();
    for c in [
        "left_heel",
        "left_mid",
        "left_toe",
        "right_heel",
        "right_mid",
        "right_toe",
    ] {
        for suffix in ["measured", "predicted"] {
            let col = format!("{c}_{suffix}");
            assert!(header.split(',').any(|h| h == col), "{col} in {header}");
        }
    }
    assert_eq!(csv.lines().count() - 1, scored, "one row per scored frame");
    // real walking with the insole's foot IMU does not trip the predictor's mounting check:
    // past its first second every prediction would have been acted on
    let col = header.split(',').position(|h| h == "mounting").unwrap();
    let verdicts: Vec<&str> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(col).unwrap())
        .collect();
    let ok = verdicts.iter().filter(|v| **v == "ok").count();
    assert!(
        verdicts.iter().all(|v| *v == "ok" || *v == "settling") && ok > scored / 2,
        "{ok} of {scored} ok: {:?}",
        verdicts.iter().find(|v| **v != "ok" && **v != "settling")
    );
    // the foot IMUs' swing sign is recorded with the model's calibration
    let m = exo_predict::model::Model::load(models.join("trials-fold001.safetensors")).unwrap();
    let known = m.file_meta().align.as_ref().unwrap().swing_known.clone();
    assert_eq!(known.map(|k| k.len()), Some(2));
}
