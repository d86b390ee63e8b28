//! The chaos test: under replay, live swaps and rollbacks, kill -9 of every stage, of the
//! actuator and of the supervisor, and operator e-stops, bounded in time (one round of actions).
//! The longer run is `exo-chaos --duration 600` (see docs/robustness.md).

use std::time::Duration;

use exo_tests::pipelines::fixture;
use exo_tests::*;

#[test]
fn swaps_kills_and_estops_under_replay_lose_no_frame_across_swaps_and_send_no_stale_or_latched_assist()
 {
    let dir = temp_dir("chaos");
    let prefix = unique_prefix();
    let out = dir.join("out");
    let json = dir.join("report.json");
    let alt = fixture("models/alt-n10-s15.safetensors");
    let mut p = Proc::spawn(
        "exo-chaos",
        &[
            "--duration",
            "45",
            "--seed",
            "3",
            "--interval",
            "1",
            "--latched-hold",
            "1",
            "--shadow-frames",
            "50",
            "--prefix",
            &prefix,
            "--out",
            &out.display().to_string(),
            "--json",
            &json.display().to_string(),
            "--model",
            &alt.display().to_string(),
        ],
        &prefix,
        &dir.join("chaos.log"),
    );
    let status = p.wait_timeout(Duration::from_secs(150));
    let log = read(&dir.join("chaos.log"));
    assert!(status.is_some(), "exo-chaos did not finish:\n{log}");
    let r: serde_json::Value =
        serde_json::from_str(&read(&json)).unwrap_or_else(|e| panic!("no report ({e}):\n{log}"));
    let f = &r["figures"];
    let c = &r["counts"];
    // The report and the log, then what failed again at the end: a CI excerpt keeps the head
    // and the tail of a long message.
    let why = format!(
        "{r:#}\n{log}\nfailures: {}\nstale assists: {:#}",
        r["failures"], f["stale_assists"]
    );
    // The run did what it is for: swaps both ways and kills, every stage back.
    assert!(c["swaps_done"].as_u64().unwrap() >= 1, "{why}");
    assert!(c["rollbacks_done"].as_u64().unwrap() >= 1, "{why}");
    // One round: every stage, the actuator and the supervisor killed once, one e-stop.
    for target in ["acquire", "resample", "predict", "actuate", "supervisor"] {
        assert!(
            c["kills_by_service"][target].as_u64().unwrap_or(0) >= 1,
            "{target} was not killed: {why}"
        );
    }
    assert!(f["estops"].as_u64().unwrap() >= 1, "{why}");
    // The restarted supervisor came up latched, the e-stop held while predictions flowed.
    assert!(
        c["supervisor_restarts_latched"].as_u64().unwrap() >= 1,
        "{why}"
    );
    assert_eq!(c["supervisor_restarts_not_latched"], 0, "{why}");
    assert_eq!(c["estops_unconfirmed"], 0, "{why}");
    assert_eq!(f["kills_back"], f["kills"], "{why}");
    assert_eq!(f["unrecovered"], 0, "{why}");
    // The safety figures.
    assert_eq!(f["frames_lost_in_swaps"], 0, "{why}");
    assert_eq!(f["stale_assists"].as_array().unwrap().len(), 0, "{why}");
    assert_eq!(f["assists_during_latched_estop"], 0, "{why}");
    assert_eq!(f["commands_during_latched_estop"], 0, "{why}");
    assert_eq!(f["duplicate_acted_frames"], 0, "{why}");
    // Recovery is reported per stage in frames.
    for target in [
        "acquire",
        "resample",
        "predict",
        "actuate",
        "supervisor",
        "estop",
    ] {
        assert!(
            f["recovery_by_stage"][target]["frames_max"].is_u64(),
            "no recovery figures for {target}: {why}"
        );
    }
    assert!(f["assists"].as_u64().unwrap() > 0, "{why}");
    assert_eq!(r["passed"], true, "{why}");
    assert!(status.unwrap().success(), "{log}");

    assert_bus_clean(&prefix, Duration::ZERO);
}
