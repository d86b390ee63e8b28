//! `exo-ble-scan` on a machine without Bluetooth (CI) must explain, not panic; with an adapter
//! it lists what it saw. Either way the exit status says which.

use std::process::Command;

fn run(args: &[&str]) -> (Option<i32>, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_exo-ble-scan"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("running exo-ble-scan");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn scans_or_explains_why_it_cannot() {
    let (code, stdout, stderr) = run(&["--seconds", "0.5"]);
    assert!(!stderr.contains("panicked"), "{stderr}");
    match code {
        Some(0) => assert!(stdout.contains("device(s) seen"), "{stdout}"),
        Some(2) => assert!(
            stderr.contains("BlueZ") || stderr.contains("adapter"),
            "no reason given: {stderr}"
        ),
        other => panic!("unexpected exit {other:?}: {stderr}"),
    }
}

#[test]
fn bad_arguments_are_refused() {
    let (code, _, stderr) = run(&["--seconds", "0"]);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("--seconds"), "{stderr}");
    let (code, _, stderr) = run(&["--seconds", "abc"]);
    assert_eq!(code, Some(2), "clap usage error: {stderr}");
}
