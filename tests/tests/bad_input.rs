//! Bad input to the binaries gives a clear error that names the file and what was wrong, and a
//! non-zero exit, never a panic.

use std::process::Command;

use exo_tests::*;

fn run(name: &str, args: &[&str], prefix: &str) -> (bool, String) {
    let out = Command::new(bin(name))
        .args(args)
        .env("EXO_BUS_PREFIX", prefix)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!text.contains("panicked"), "{name} panicked:\n{text}");
    (out.status.success(), text)
}

#[test]
fn missing_model_file_is_a_clear_error() {
    let prefix = unique_prefix();
    let (ok, text) = run(
        "exo-predict",
        &["--model", "/nonexistent/model.safetensors"],
        &prefix,
    );
    assert!(!ok);
    assert!(text.contains("/nonexistent/model.safetensors"), "{text}");
    remove_bus_files(&prefix);
}

#[test]
fn corrupt_model_file_is_a_clear_error() {
    let dir = temp_dir("badmodel");
    let prefix = unique_prefix();
    let p = dir.join("model.safetensors");
    std::fs::write(&p, b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\": garbage").unwrap();
    let (ok, text) = run("exo-predict", &["--model", p.to_str().unwrap()], &prefix);
    assert!(!ok);
    assert!(text.contains("model.safetensors"), "{text}");
    // a truncated copy of a real model is refused too
    let good = std::fs::read(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../services/predict/models/default.safetensors"),
    )
    .expect("the bundled model is committed");
    std::fs::write(&p, &good[..good.len() / 2]).unwrap();
    let (ok, text) = run("exo-predict", &["--model", p.to_str().unwrap()], &prefix);
    assert!(!ok);
    assert!(text.contains("model.safetensors"), "{text}");
    remove_bus_files(&prefix);
}

#[test]
fn bad_mounting_check_settings_are_a_clear_error() {
    let dir = temp_dir("badmounting");
    let prefix = unique_prefix();
    let p = dir.join("mounting.toml");
    for (text, want) in [
        (
            "max_tilt_deg = 400.0\n",
            "mounting.max_tilt_deg = 400: expected in (0, 180]",
        ),
        ("max_tilt = 30.0\n", "unknown field `max_tilt`"),
    ] {
        std::fs::write(&p, text).unwrap();
        let (ok, out) = run("exo-predict", &["--mounting", p.to_str().unwrap()], &prefix);
        assert!(!ok);
        assert!(out.contains("mounting.toml") && out.contains(want), "{out}");
    }
    remove_bus_files(&prefix);
}

/// Regression: when a service of the main job's pipeline could not start, `exo` exited with
/// the error but left its observers' node file on the bus in /dev/shm.
#[test]
fn main_job_that_could_not_start_left_its_bus_node() {
    let dir = temp_dir("nostart");
    let prefix = unique_prefix();
    let services = exo_tests::pipelines::standard(&["--model", "/nonexistent/m.safetensors"], &[]);
    let p = exo_tests::pipelines::write(&dir, &prefix, &services, "");
    let out = dir.join("out").display().to_string();
    let (ok, text) = run(
        "exo",
        &[
            "--pipeline",
            p.to_str().unwrap(),
            "--duration",
            "5",
            "--out",
            &out,
        ],
        &prefix,
    );
    assert!(!ok);
    assert!(text.contains("/nonexistent/m.safetensors"), "{text}");
    let left = exo_tests::bus_files(&prefix);
    assert!(left.is_empty(), "exo left bus files: {left:?}");
    remove_bus_files(&prefix);
}

#[test]
fn bad_pipeline_files_are_clear_errors() {
    let dir = temp_dir("badpipe");
    let prefix = unique_prefix();
    let (ok, text) = run(
        "exo-supervisor",
        &["--pipeline", "/nonexistent/pipeline.toml"],
        &prefix,
    );
    assert!(!ok);
    assert!(text.contains("/nonexistent/pipeline.toml"), "{text}");

    let p = dir.join("pipeline.toml");
    std::fs::write(
        &p,
        "[[service]]\nname = \"a\"\ncommand = \"true\"\nrestart = \"sometimes\"\n",
    )
    .unwrap();
    let (ok, text) = run(
        "exo-supervisor",
        &["--pipeline", p.to_str().unwrap()],
        &prefix,
    );
    assert!(!ok);
    assert!(
        text.contains("pipeline.toml") && text.contains("restart"),
        "{text}"
    );
    assert!(
        text.contains("pipeline.toml:4:"),
        "the error gives the line: {text}"
    );

    std::fs::write(
        &p,
        "[[service]]\nname = \"a\"\ncommand = \"true\"\nbogus = 1\n",
    )
    .unwrap();
    let (ok, text) = run(
        "exo-supervisor",
        &["--pipeline", p.to_str().unwrap()],
        &prefix,
    );
    assert!(!ok);
    assert!(text.contains("bogus"), "{text}");
    remove_bus_files(&prefix);
}

#[test]
fn bad_dataset_for_replay_is_a_clear_error() {
    let dir = temp_dir("badds");
    let prefix = unique_prefix();
    let p = dir.join("s01").join("t01.csv");
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(
        &p,
        "t,a_acc_x,a_acc_y,a_acc_z,a_gyr_x,a_gyr_y,a_gyr_z,left_toe\n0.00,0,0,9.8,0,0,0,10\n0.01,0,0,x,0,0,0,10\n",
    )
    .unwrap();
    let (ok, text) = run(
        "exo-acquire",
        &["--source", "replay", "--dataset", dir.to_str().unwrap()],
        &prefix,
    );
    assert!(!ok);
    assert!(
        text.contains("t01.csv") && text.contains("line 3") && text.contains("a_acc_z"),
        "{text}"
    );
    remove_bus_files(&prefix);
}

#[test]
fn every_binary_answers_help() {
    for b in [
        "exo",
        "exo-supervisor",
        "exo-acquire",
        "exo-resample",
        "exo-predict",
        "exo-actuate",
        "exo-sim",
        "exo-train",
        "exo-calibrate",
        "exo-eval",
        "exo-import",
        "exo-ctl",
        "exo-record",
        "exo-console",
        "exo-chaos",
        "exo-bench",
        "exo-ble-scan",
        "latency-probe",
    ] {
        let out = Command::new(bin(b)).arg("--help").output().unwrap();
        assert!(out.status.success(), "{b} --help failed");
        assert!(!out.stdout.is_empty(), "{b} --help printed nothing");
    }
}
