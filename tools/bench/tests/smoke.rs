//! Smoke test of the `exo-bench` binary: a short run of the hop and Table 1 parts and of the
//! chain (whose service binaries must be built next to it: the test fails, it does not skip,
//! when one is missing) whose JSON report must parse and hold every part. No timing is
//! asserted: this machine is noisy.

use std::path::{Path, PathBuf};
use std::process::Command;

use exo_testkit::temp_dir;

fn exe() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_exo-bench"))
}

fn run(args: &[&str], out: &Path) -> serde_json::Value {
    let json = out.join("r.json");
    let o = Command::new(exe())
        .args(args)
        .arg("--out")
        .arg(out)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success(),
        "exo-bench {args:?} failed\n{stdout}\n{stderr}"
    );
    assert!(stdout.contains("== Targets =="), "{stdout}");
    let text = std::fs::read_to_string(&json).unwrap();
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("report does not parse: {e}\n{text}"))
}

/// No file of this run's bus prefixes is left (`xb<pid>…` of the child).
fn assert_clean(report: &serde_json::Value) {
    assert_eq!(report["leftovers"], serde_json::json!([]), "{report:#}");
}

#[test]
fn help_and_bad_arguments() {
    let o = Command::new(exe()).arg("--help").output().unwrap();
    assert!(o.status.success());
    let help = String::from_utf8_lossy(&o.stdout);
    for word in ["--quick", "--only", "--model", "--rt-priority", "--json"] {
        assert!(help.contains(word), "--help lacks {word}:\n{help}");
    }
    assert!(
        !help.contains("peer"),
        "the peer subcommand is internal:\n{help}"
    );
    let o = Command::new(exe())
        .args(["--only", "disk"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let o = Command::new(exe())
        .args(["--rt-priority", "0"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn quick_hop_and_table1_report_parses() {
    let out = temp_dir("bench-hop");
    let r = run(&["--quick", "--only", "hop,table1", "--runs", "1"], &out);
    for pattern in ["rate", "burst"] {
        for t in ["iceoryx2", "uds", "channel"] {
            let h = &r["hop"][pattern]["transports"][t];
            assert_eq!(h["runs"], 1, "{pattern} {t}: {h:#}");
            assert!(h["samples"].as_u64().unwrap() > 0, "{pattern} {t}: {h:#}");
            assert!(
                h["p99"]["median"].as_f64().unwrap() > 0.0,
                "{pattern} {t}: {h:#}"
            );
        }
    }
    assert!(r["hop_ratios"]["rate p50 iceoryx2/uds"].as_f64().unwrap() > 0.0);
    let t1 = r["table1"].as_array().unwrap();
    let ns: Vec<u64> = t1.iter().map(|row| row["n"].as_u64().unwrap()).collect();
    assert_eq!(ns, [1, 10, 20, 30, 40]);
    assert_eq!(t1[2]["paper_pi3b_ms"], 24.0);
    let targets = r["targets"].as_array().unwrap();
    // compute; chain p99; CPU; the predict stage beyond compute, event and spin; chain p99 spin
    assert_eq!(targets.len(), 6);
    assert!(targets[0]["pass"].is_boolean(), "{:#}", targets[0]);
    for t in &targets[1..] {
        assert!(t["pass"].is_null(), "chain not run: {t:#}");
    }
    assert_clean(&r);
}

/// Regression: this test returned early, and passed, when the service binaries were not built,
/// so a run that never started the chain counted as a passing chain. A missing binary now fails
/// it, naming the binary and the command that builds it.
#[test]
fn short_chain_fails_instead_of_skipping_when_a_service_is_not_built() {
    let dir = exe().parent().unwrap().to_path_buf();
    let missing: Vec<&str> = ["exo-resample", "exo-predict", "exo-actuate"]
        .into_iter()
        .filter(|b| !dir.join(b).is_file())
        .collect();
    assert!(
        missing.is_empty(),
        "the chain needs {missing:?}, not found in {}: build them first \
         (`cargo build --release -p exo-resample -p exo-predict -p exo-actuate`, or the README's \
         `cargo build --release --workspace`), then run this test again",
        dir.display()
    );
    let out = temp_dir("bench-chain");
    let r = run(
        &[
            "--only",
            "chain",
            "--runs",
            "1",
            "--chain-seconds",
            "1.5",
            "--baseline-only",
        ],
        &out,
    );
    let c = &r["chain"]["baseline"];
    assert_eq!(c["runs"], 1, "{c:#}");
    assert!(c["frames"].as_u64().unwrap() > 0, "{c:#}");
    assert!(c["predictions"].as_u64().unwrap() > 0, "{c:#}");
    assert!(
        c["hops"]["raw→frame"]["samples"].as_u64().unwrap() > 0,
        "{c:#}"
    );
    for s in ["actuate", "predict", "resample"] {
        assert!(c["cpu_percent"][s]["median"].is_number(), "{s}: {c:#}");
    }
    assert!(
        r["targets"][2]["value"].is_number(),
        "{:#}",
        r["targets"][2]
    );
    assert_clean(&r);
}
