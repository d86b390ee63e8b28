//! The `exo-eval` binary end to end on tiny synthetic datasets: a `--sweep --quick` run writes
//! valid JSON, markdown, CSV and SVG; the kept per-subject model evaluates with `--model`; a
//! dataset with `assist_switch` gets the switch-timing section; bad inputs give clear errors.

mod common;

use common::{exo_eval, ok};

use std::path::Path;

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&read(p)).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Balanced tags, an svg root, no non-finite coordinates, at least one drawn line.
fn check_svg(p: &Path) {
    let s = read(p);
    assert!(
        s.starts_with("<svg ") && s.contains(r#"xmlns="http://www.w3.org/2000/svg""#),
        "{}",
        p.display()
    );
    assert!(s.trim_end().ends_with("</svg>"), "{}", p.display());
    let opens = s.matches('<').count() - s.matches("</").count();
    let closes = s.matches("</").count() + s.matches("/>").count();
    assert_eq!(opens, closes, "{}: unbalanced tags", p.display());
    assert!(!s.contains("NaN"), "{}: NaN", p.display());
    assert!(
        s.contains("<polyline") || s.contains("<rect x="),
        "{}",
        p.display()
    );
}

fn finite(v: &serde_json::Value, what: &str) -> f64 {
    let x = v.as_f64().unwrap_or_else(|| panic!("{what}: {v}"));
    assert!(x.is_finite(), "{what}: {x}");
    x
}

#[test]
fn quick_sweep_writes_everything_and_the_model_evaluates_alone() {
    let dir = common::tmp_dir("sweep");
    let data = dir.join("data");
    common::write_dataset(&data, 2, 4, 10.0, false);
    let out = dir.join("results");
    let models = dir.join("models");
    let o = exo_eval(&[
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--sweep",
        "--quick",
        "--n-values",
        "1,20",
        "--s-values",
        "1,20,500",
        "--epochs",
        "2",
        "--jobs",
        "2",
        "--keep-models",
        models.to_str().unwrap(),
    ]);
    ok(&o);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("n-curve (s = 20): n=1:"), "{stdout}");

    let m = json(&out.join("metrics.json"));
    assert_eq!(m["mode"], "per-subject models");
    assert_eq!(m["settings"]["quick"], true);
    let sweep = &m["sweep"];
    let n_curve = sweep["n_curve"].as_array().unwrap();
    let s_curve = sweep["s_curve"].as_array().unwrap();
    assert_eq!(n_curve.len(), 2);
    assert_eq!(s_curve.len(), 3);
    assert_eq!(n_curve[0]["n"], 1);
    assert_eq!(s_curve[2]["s"], 500);
    for p in n_curve.iter().chain(s_curve) {
        assert!(finite(&p["mae_n"], "mae_n") > 0.0);
        assert!(finite(&p["mae_pct_bw"], "mae_pct_bw") > 0.0);
        assert!(p["epochs_run"].as_u64().unwrap() <= 2);
    }
    // the shared point (20, 20) is one model in both curves
    assert_eq!(n_curve[1]["mae_n"], s_curve[1]["mae_n"]);
    let ev = &m["evaluation"];
    let overall = &ev["overall"];
    assert!(finite(&overall["mae_n"], "overall MAE") > 0.0);
    assert_eq!(overall["trials"].as_array().unwrap().len(), 4); // t03 + t04 per subject
    assert_eq!(ev["subjects"].as_array().unwrap().len(), 2);
    // every trial has two bouts: starts and walking onsets exist and are measured
    assert!(
        overall["start"]["events"].as_u64().unwrap() >= 4,
        "{}",
        overall["start"]
    );
    assert!(
        overall["walking"]["events"].as_u64().unwrap() >= 8,
        "{}",
        overall["walking"]
    );
    assert!(overall["switch"].is_null());
    assert_eq!(m["paper"]["mae_overall_n"], 33.9);

    let md = read(&out.join("results.md"));
    for needle in [
        "## Summary: ours and the paper's",
        "| mean absolute error, all test frames (N) |",
        "| 33.9 |",
        "## (a) Error against the input window n (s = 20)",
        "## (b) Error against the horizon s (n = 20)",
        "| 500 | 5.00 |",
        "## (c) Prediction error per subject",
        "| s02 |",
        "## (d) Assist timing",
        "| start of walking |",
        "![trace](trace.svg)",
        "**quick mode**",
    ] {
        assert!(md.contains(needle), "results.md lacks {needle:?}:\n{md}");
    }
    assert!(!md.contains("Switch timing"));
    assert!(!out.join("switch_timing_walking.svg").exists());
    assert!(!out.join("switch_timing_start.svg").exists());
    // the predicted-onset assist windows are scored without a switch column too (every test
    // frame is inside or outside), switch ones not
    let assist = &overall["assist"];
    let po = &assist["predicted_onset"];
    assert_eq!(
        po["frames"].as_u64().unwrap() + po["outside_frames"].as_u64().unwrap(),
        overall["frames"].as_u64().unwrap(),
        "{assist}"
    );
    assert!(assist["switch"].is_null(), "{assist}");
    for f in [
        "trace.svg",
        "n_curve.svg",
        "s_curve.svg",
        "subject_mae.svg",
        "subject_timing.svg",
    ] {
        check_svg(&out.join(f));
    }
    // per-frame CSV: at most two trials, header then one row per evaluated frame
    let csvs: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "csv"))
        .collect();
    assert_eq!(csvs.len(), 2, "{csvs:?}");
    let csv = read(&out.join("frames_s01_t03.csv"));
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header[0], "t");
    assert_eq!(header[1], "left_heel_measured");
    assert_eq!(header[2], "left_heel_predicted");
    assert_eq!(header.len(), 1 + 12 + 2);
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 1000 - 39); // frames from n - 1 + s = 39 on
    assert!(rows.iter().all(|r| r.split(',').count() == header.len()));
    let t0: f64 = rows[0].split(',').next().unwrap().parse().unwrap();
    assert!((t0 - 0.39).abs() < 1e-9);

    // the kept model of s01, evaluated alone on every subject's test trials
    let model = models.join("s01.safetensors");
    assert!(model.exists());
    let out2 = dir.join("results-model");
    let o = exo_eval(&[
        "--data",
        data.to_str().unwrap(),
        "--out",
        out2.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--trace-trial",
        "s02/t04",
    ]);
    ok(&o);
    let m2 = json(&out2.join("metrics.json"));
    assert_eq!(m2["mode"], "given model");
    assert!(m2["sweep"].is_null());
    assert_eq!(m2["trace"]["trial"], "s02/t04");
    assert_eq!(
        m2["evaluation"]["overall"]["trials"]
            .as_array()
            .unwrap()
            .len(),
        4
    );
    // the same model on s01's test trials gives the same error as in the first run
    let s01 = |m: &serde_json::Value| m["evaluation"]["subjects"][0]["mae_n"].clone();
    assert_eq!(s01(&m), s01(&m2));
    let md2 = read(&out2.join("results.md"));
    assert!(md2.contains("the given model"), "{md2}");
    assert!(md2.contains("Not run (add `--sweep`)"));
    assert!(!out2.join("n_curve.svg").exists());
    check_svg(&out2.join("trace.svg"));
    assert!(out2.join("frames_s02_t04.csv").exists());
    assert!(out2.join("frames_s02_t03.csv").exists());
}

#[test]
fn switch_column_gives_the_switch_timing_section() {
    let dir = common::tmp_dir("switch");
    let data = dir.join("data");
    common::write_dataset(&data, 1, 4, 10.0, true);
    let out = dir.join("results");
    let o = exo_eval(&[
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quick",
        "--epochs",
        "10",
        "--stride",
        "2",
    ]);
    ok(&o);
    let m = json(&out.join("metrics.json"));
    assert_eq!(m["dataset"]["switch_column"], true);
    assert_eq!(m["settings"]["per_subject"]["stride"], 2);
    let sw = &m["evaluation"]["overall"]["switch"];
    assert!(sw.is_object(), "{sw}");
    // two bouts of ~2.5 steps per foot in each of the 2 test trials
    assert!(sw["presses"].as_u64().unwrap() >= 8, "{sw}");
    // presses come ~0.05 s before the measured swing onset: matched, and the onset is later
    let mw = &sw["measured_walking"];
    assert!(mw["matched"].as_u64().unwrap() >= 4, "{mw}");
    assert!(finite(&mw["mean_s"], "measured - switch") > 0.0, "{mw}");
    assert!(
        sw["measured_start"]["events"].as_u64().unwrap() >= 2,
        "{sw}"
    );
    // the model learned enough to predict most walking onsets near the presses
    let pw = &sw["predicted_walking"];
    assert!(pw["matched"].as_u64().unwrap() >= 8, "{pw}");
    assert!(
        finite(&pw["mean_abs_s"], "predicted - switch") < 0.3,
        "{pw}"
    );
    // the distribution of measured − switch: n, sd and quartiles in order
    let (q1, med, q3) = (
        finite(&mw["q1_s"], "q1"),
        finite(&mw["median_s"], "median"),
        finite(&mw["q3_s"], "q3"),
    );
    assert!(q1 <= med && med <= q3, "{mw}");
    assert!(finite(&mw["sd_s"], "sd") >= 0.0, "{mw}");
    // the error while assisting, after predicted onsets and after presses
    let assist = &m["evaluation"]["overall"]["assist"];
    assert_eq!(assist["window_s"], 0.1);
    for k in ["predicted_onset", "switch"] {
        let w = &assist[k];
        assert!(w["windows"].as_u64().unwrap() >= 8, "{k}: {w}");
        assert!(finite(&w["mae_n"], k) > 0.0, "{k}: {w}");
        assert!(finite(&w["outside_mae_n"], k) > 0.0, "{k}: {w}");
        let frames = w["frames"].as_u64().unwrap() + w["outside_frames"].as_u64().unwrap();
        assert_eq!(
            frames,
            m["evaluation"]["overall"]["frames"].as_u64().unwrap()
        );
    }
    let md = read(&out.join("results.md"));
    assert!(
        md.contains("## Switch timing (experiment 2, Fig. 12)"),
        "{md}"
    );
    assert!(md.contains("| predicted − switch, walking |"), "{md}");
    assert!(md.contains("| measured − switch, start |"), "{md}");
    assert!(
        md.contains("| Δt | n | mean (s) | sd (s) | q1 (s) | median (s) | q3 (s) |"),
        "{md}"
    );
    assert!(
        md.contains("### Prediction error while the exoskeleton assists"),
        "{md}"
    );
    assert!(md.contains("| switch press |"), "{md}");
    assert!(md.contains("![switch timing while walking](switch_timing_walking.svg)"));
    for f in ["switch_timing_walking.svg", "switch_timing_start.svg"] {
        check_svg(&out.join(f));
        let svg = read(&out.join(f));
        // one box group per subject and one for all; all three comparisons in the legend
        let texts = exo_svg::texts(&svg);
        assert!(texts.contains(&"all") && texts.contains(&"s01"), "{f}");
        assert!(texts.contains(&"measured onset − switch"), "{f}");
    }
    let csv = read(&out.join("frames_s01_t03.csv"));
    assert!(csv.lines().next().unwrap().ends_with(",assist_switch"));
    let trace = read(&out.join("trace.svg"));
    assert!(exo_svg::texts(&trace).contains(&"switch"));
}

#[test]
fn bad_inputs_give_clear_errors() {
    let dir = common::tmp_dir("bad");
    let missing = dir.join("no-such-dataset");
    let o = exo_eval(&[
        "--data",
        missing.to_str().unwrap(),
        "--out",
        dir.join("o").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("reading the dataset"), "{err}");
    assert!(err.contains(missing.to_str().unwrap()), "{err}");
    assert!(!err.contains("panicked"), "{err}");

    // a broken value names the file, line and column
    let data = dir.join("data");
    common::write_dataset(&data, 1, 3, 9.0, false);
    let f = data.join("s01/t02.csv");
    let text = read(&f);
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let mut fields: Vec<String> = lines[5].split(',').map(String::from).collect();
    fields[3] = "oops".into();
    lines[5] = fields.join(",");
    std::fs::write(&f, lines.join("\n")).unwrap();
    let o = exo_eval(&[
        "--data",
        data.to_str().unwrap(),
        "--out",
        dir.join("o").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("t02.csv: line 6, column 4 (shank_left_acc_z)"),
        "{err}"
    );

    // a missing model file is named
    common::write_dataset(&data, 1, 3, 9.0, false);
    let model = dir.join("nothing.safetensors");
    let o = exo_eval(&[
        "--data",
        data.to_str().unwrap(),
        "--out",
        dir.join("o").to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("nothing.safetensors"), "{err}");

    // a bad option value
    let o = exo_eval(&[
        "--data",
        data.to_str().unwrap(),
        "--out",
        dir.join("o").to_str().unwrap(),
        "--sweep",
        "--n-values",
        "0,20",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--n-values: n must be at least 1"), "{err}");

    let o = exo_eval(&["--help"]);
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("--sweep"));
}
