//! `exo-eval kfold` end to end on a tiny synthetic dataset: over trials within each subject,
//! over subjects and the paper split. Every trial is tested exactly once by a model that never
//! trained on it, and a fold's MAE equals the one recomputed from `exo-eval predict`'s CSV of the
//! fold's kept model on its test trials.

mod common;

use common::{TINY, exo_eval, kfold, ok, strings};

use std::collections::BTreeSet;
use std::path::Path;

/// Each trial tested once, never by a model that trained on it; returns the folds.
fn check_folds(r: &serde_json::Value, all_trials: &[&str]) -> Vec<serde_json::Value> {
    let folds = r["folds"].as_array().unwrap().clone();
    let mut tested = Vec::new();
    for f in &folds {
        let train: BTreeSet<String> = strings(&f["train_trials"]).into_iter().collect();
        let test = strings(&f["test_trials"]);
        assert!(!test.is_empty());
        for t in &test {
            assert!(
                !train.contains(t),
                "{t} trained and tested in {}",
                f["label"]
            );
        }
        tested.extend(test.clone());
        let s = &f["scores"];
        assert!(s["mae_n"].as_f64().unwrap().is_finite());
        assert!(s["frames"].as_u64().unwrap() > 0);
        assert!(s["walking_frames"].as_u64().unwrap() < s["frames"].as_u64().unwrap());
        // the measured toe-offs of the test trials are counted (matched or missed): two bouts
        // a trial, each with a first step
        let first = &s["toe_off_first"]["events"];
        assert!(first.as_u64().unwrap() >= 2 * test.len() as u64, "{s}");
    }
    let mut sorted = tested.clone();
    sorted.sort();
    let mut want: Vec<String> = all_trials.iter().map(|s| s.to_string()).collect();
    want.sort();
    assert_eq!(sorted, want, "every trial tested exactly once");
    let frames: u64 = folds
        .iter()
        .map(|f| f["scores"]["frames"].as_u64().unwrap())
        .sum();
    assert_eq!(r["all"]["frames"].as_u64().unwrap(), frames);
    folds
}

/// MAE over the rows of `trials` in a predictions CSV.
fn csv_mae(csv: &Path, trials: &[String]) -> f64 {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let pairs: Vec<(usize, usize)> = header
        .iter()
        .enumerate()
        .filter_map(|(i, h)| {
            let cell = h.strip_suffix("_measured")?;
            let j = header
                .iter()
                .position(|k| *k == format!("{cell}_predicted"))?;
            (!h.starts_with("measured_")).then_some((i, j))
        })
        .collect();
    assert!(!pairs.is_empty());
    let (mut sum, mut count) = (0f64, 0usize);
    for l in lines {
        let v: Vec<&str> = l.split(',').collect();
        if !trials.contains(&format!("{}/{}", v[0], v[1])) {
            continue;
        }
        for &(m, p) in &pairs {
            let (m, p): (f64, f64) = (v[m].parse().unwrap(), v[p].parse().unwrap());
            sum += (p as f32 - m as f32).abs() as f64;
            count += 1;
        }
    }
    sum / count as f64
}

#[test]
fn kfold_over_trials_tests_every_trial_once_and_agrees_with_the_predictions_csv() {
    let dir = common::tmp_dir("kfold-trials");
    let data = dir.join("data");
    common::write_dataset_with(
        &data,
        &common::Synth {
            subjects: 2,
            trials: 3,
            ..common::Synth::default()
        },
    );
    let out = dir.join("out");
    let models = dir.join("models");
    let r = kfold(&data, &out, "trials", "3", Some(&models));
    let all = [
        "s01/t01", "s01/t02", "s01/t03", "s02/t01", "s02/t02", "s02/t03",
    ];
    let folds = check_folds(&r, &all);
    assert_eq!(folds.len(), 6);
    for f in &folds {
        // per-subject models: training trials of the test trial's own subject only
        let subject = f["label"].as_str().unwrap().split(' ').next().unwrap();
        let train = strings(&f["train_trials"]);
        assert_eq!(train.len(), 2, "{f}");
        assert!(train.iter().all(|t| t.starts_with(subject)), "{f}");
    }
    // the fold's MAE is the live predictor's, as `exo-eval predict` writes it
    let f = &folds[1];
    let model = models.join("trials-fold002.safetensors");
    let pred = dir.join("pred");
    ok(&exo_eval(&[
        "predict",
        "--data",
        data.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--out",
        pred.to_str().unwrap(),
    ]));
    let want = csv_mae(&pred.join("predictions.csv"), &strings(&f["test_trials"]));
    let got = f["scores"]["mae_n"].as_f64().unwrap();
    assert!((got - want).abs() < 1e-4 * (1.0 + want), "{got} vs {want}");
    let md = std::fs::read_to_string(out.join("kfold-trials.md")).unwrap();
    assert!(md.contains("| s01 1/3 | 1 |"), "{md}");
    assert!(md.contains("| **all folds** | 6 |"), "{md}");
    assert!(md.contains("toe-off first / later ms"), "{md}");
}

#[test]
fn kfold_over_subjects_never_trains_on_a_test_subject() {
    let dir = common::tmp_dir("kfold-subjects");
    let data = dir.join("data");
    common::write_dataset_with(
        &data,
        &common::Synth {
            subjects: 3,
            trials: 1,
            body_mass: false,
            ..common::Synth::default()
        },
    );
    let out = dir.join("out");
    let r = kfold(&data, &out, "subjects", "3", None);
    let folds = check_folds(&r, &["s01/t01", "s02/t01", "s03/t01"]);
    assert_eq!(folds.len(), 3);
    for f in &folds {
        let test = strings(&f["test_trials"]);
        let test_subjects: BTreeSet<&str> =
            test.iter().map(|t| t.split('/').next().unwrap()).collect();
        for t in strings(&f["train_trials"]) {
            assert!(!test_subjects.contains(t.split('/').next().unwrap()), "{f}");
        }
        assert!(f["scores"]["mae_pct_bw"].is_null());
    }
    // asking for more folds than subjects caps k and says so
    let r = kfold(&data, &dir.join("out5"), "subjects", "5", None);
    assert_eq!(r["folds"].as_array().unwrap().len(), 3);
    assert!(
        r["notes"]
            .to_string()
            .contains("3 subjects, so 3 folds instead of 5")
    );
}

#[test]
fn the_paper_split_stays_a_mode_and_lists_what_it_does_not_test() {
    let dir = common::tmp_dir("kfold-paper");
    let data = dir.join("data");
    common::write_dataset_with(
        &data,
        &common::Synth {
            subjects: 1,
            trials: 4,
            ..common::Synth::default()
        },
    );
    let out = dir.join("out");
    let r = kfold(&data, &out, "paper", "5", None);
    let folds = r["folds"].as_array().unwrap();
    assert_eq!(folds.len(), 1);
    // the last patterned trial (t03) and the first random one (t04)
    assert_eq!(strings(&folds[0]["test_trials"]), ["s01/t03", "s01/t04"]);
    assert_eq!(strings(&r["untested_trials"]), ["s01/t01", "s01/t02"]);
    let md = std::fs::read_to_string(out.join("kfold-paper.md")).unwrap();
    assert!(md.contains("Not tested by any fold (2)"), "{md}");
}

#[test]
fn kfold_refuses_too_few_trials_or_folds_clearly() {
    let dir = common::tmp_dir("kfold-bad");
    let data = dir.join("data");
    common::write_dataset_with(
        &data,
        &common::Synth {
            subjects: 1,
            trials: 1,
            ..common::Synth::default()
        },
    );
    let run = |over: &str, folds: &str| {
        let mut a = vec![
            "kfold",
            "--data",
            data.to_str().unwrap(),
            "--out",
            dir.to_str().unwrap(),
            "--over",
            over,
            "--folds",
            folds,
        ];
        a.extend_from_slice(TINY);
        let o = exo_eval(&a);
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let e = run("trials", "2");
    assert!(e.contains("subject s01 has 1 trial(s)"), "{e}");
    let e = run("subjects", "2");
    assert!(e.contains("the dataset has 1 subject(s)"), "{e}");
    let e = run("trials", "1");
    assert!(e.contains("--folds: expected at least 2"), "{e}");
}
