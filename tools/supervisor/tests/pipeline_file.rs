//! The pipeline file: parsing, defaults, path resolution and error messages.

mod common;

use std::path::PathBuf;
use std::time::Duration;

use common::TempDir;
use exo_supervisor::{Pipeline, PipelineError, RestartPolicy};

fn write(dir: &TempDir, text: &str) -> PathBuf {
    let p = dir.path().join("pipe.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn err(dir: &TempDir, text: &str) -> (PipelineError, String) {
    let p = write(dir, text);
    let e = Pipeline::from_file(&p).expect_err("the file should be rejected");
    let msg = e.to_string();
    assert!(
        msg.contains(&p.display().to_string()),
        "no file name in: {msg}"
    );
    (e, msg)
}

#[test]
fn full_file_with_defaults_and_relative_paths() {
    let dir = TempDir::new("full");
    let p = write(
        &dir,
        r#"
[bus]
prefix = "exo_t_"
[supervisor]
log_dir = "out/logs"
ready_timeout_ms = 1500
stop_grace_ms = 300

[[service]]
name = "actuate"
command = "exo-actuate"
args = ["--board", "emulated"]
env = { RUST_LOG = "debug" }
restart = "always"
restart_delay_ms = 50
max_restart_delay_ms = 400
max_restarts = 2
restart_window_s = 10
ready = false

[[service]]
name = "predict"
command = "./bin/exo-predict"
cwd = "work"
"#,
    );
    let pl = Pipeline::from_file(&p).unwrap();
    assert_eq!(pl.bus_prefix, "exo_t_");
    assert_eq!(pl.base_dir, dir.path());
    assert_eq!(pl.log_dir, dir.path().join("out/logs"));
    assert_eq!(
        pl.log_path("predict"),
        dir.path().join("out/logs/predict.log")
    );
    assert_eq!(pl.ready_timeout, Duration::from_millis(1500));
    assert_eq!(pl.stop_grace, Duration::from_millis(300));
    let a = &pl.services[0];
    assert_eq!(a.name, "actuate");
    assert_eq!(a.args, ["--board", "emulated"]);
    assert_eq!(a.env.get("RUST_LOG").map(String::as_str), Some("debug"));
    assert_eq!(a.restart, RestartPolicy::Always);
    assert_eq!(a.restart_delay, Duration::from_millis(50));
    assert_eq!(a.max_restart_delay, Duration::from_millis(400));
    assert_eq!(
        (a.max_restarts, a.restart_window),
        (2, Duration::from_secs(10))
    );
    assert!(!a.ready);
    assert_eq!(a.cwd, dir.path());
    let b = pl.service("predict").unwrap();
    assert_eq!(b.restart, RestartPolicy::OnFailure);
    assert_eq!(b.restart_delay, Duration::from_millis(200));
    assert_eq!(b.max_restart_delay, Duration::from_millis(5000));
    assert_eq!(
        (b.max_restarts, b.restart_window),
        (5, Duration::from_secs(60))
    );
    assert!(b.ready);
    assert_eq!(b.cwd, dir.path().join("work"));
    pl.validate().unwrap();
}

#[test]
fn unknown_field_names_line_and_field() {
    let dir = TempDir::new("unknown");
    let (e, msg) = err(
        &dir,
        "[[service]]\nname = \"a\"\ncommand = \"x\"\n\n[[service]]\nname = \"b\"\ncommand = \"y\"\ncolour = \"red\"\n",
    );
    assert!(matches!(e, PipelineError::Syntax { .. }), "{e:?}");
    assert_eq!(e.field(), Some("service[1].colour"), "{msg}");
    assert_eq!(e.location().map(|l| l.line), Some(8), "{msg}");
    assert!(
        msg.contains(":8:") && msg.contains("unknown field `colour`"),
        "{msg}"
    );
}

#[test]
fn unknown_top_level_and_table_fields() {
    let dir = TempDir::new("unknown2");
    let (e, msg) = err(
        &dir,
        "[supervisor]\nlog_dir = \"l\"\nready_timeout = 5\n[[service]]\nname='a'\ncommand='x'\n",
    );
    assert_eq!(e.field(), Some("supervisor.ready_timeout"), "{msg}");
    assert_eq!(e.location().map(|l| l.line), Some(3));
    let (e, _) = err(&dir, "[busses]\nprefix = 'x'\n");
    assert_eq!(e.field(), Some("busses"));
}

#[test]
fn bad_restart_value() {
    let dir = TempDir::new("restart");
    let (e, msg) = err(
        &dir,
        "[[service]]\nname = \"a\"\ncommand = \"x\"\nrestart = \"sometimes\"\n",
    );
    assert_eq!(e.field(), Some("service[0].restart"), "{msg}");
    assert_eq!(e.location().map(|l| l.line), Some(4));
    assert!(
        msg.contains("sometimes") && msg.contains("on-failure"),
        "{msg}"
    );
}

#[test]
fn wrong_type_and_missing_field() {
    let dir = TempDir::new("types");
    let (e, msg) = err(
        &dir,
        "[[service]]\nname = 'a'\ncommand = 'x'\nmax_restarts = -1\n",
    );
    assert_eq!(e.field(), Some("service[0].max_restarts"), "{msg}");
    let (e, msg) = err(&dir, "[[service]]\nname = 'a'\n");
    assert_eq!(e.field(), Some("service[0].command"), "{msg}");
    assert!(msg.contains("missing field"), "{msg}");
    let (e, msg) = err(
        &dir,
        "[[service]]\nname = 'a'\ncommand = 'x'\nenv = { N = 3 }\n",
    );
    assert!(
        e.field().is_some_and(|f| f.starts_with("service[0].env")),
        "{msg}"
    );
    let (e, msg) = err(&dir, "[supervisor\n");
    assert!(
        matches!(
            e,
            PipelineError::Syntax {
                location: Some(_),
                ..
            }
        ),
        "{msg}"
    );
}

#[test]
fn duplicate_names() {
    let dir = TempDir::new("dup");
    let (e, msg) = err(
        &dir,
        "[[service]]\nname = \"a\"\ncommand = \"x\"\n[[service]]\nname = \"b\"\ncommand = \"x\"\n[[service]]\nname = \"a\"\ncommand = \"y\"\n",
    );
    assert!(matches!(e, PipelineError::Invalid { .. }), "{e:?}");
    assert_eq!(e.field(), Some("service[2].name"));
    assert_eq!(e.location().map(|l| l.line), Some(8), "{msg}");
    assert!(
        msg.contains("duplicate") && msg.contains("service[0]"),
        "{msg}"
    );
}

#[test]
fn missing_file() {
    let dir = TempDir::new("missing");
    let p = dir.path().join("nope.toml");
    let e = Pipeline::from_file(&p).unwrap_err();
    assert!(matches!(e, PipelineError::Read { .. }));
    assert!(e.to_string().contains(&p.display().to_string()), "{e}");
}

#[test]
fn invalid_values_are_named() {
    let dir = TempDir::new("invalid");
    let svc = "[[service]]\nname = 'a'\ncommand = 'x'\n";
    let cases: &[(&str, &str)] = &[
        (
            "[[service]]\nname = 'a'\ncommand = '  '\n",
            "service[0].command",
        ),
        (
            "[[service]]\nname = 'a/b'\ncommand = 'x'\n",
            "service[0].name",
        ),
        ("[[service]]\nname = ''\ncommand = 'x'\n", "service[0].name"),
        (
            &format!("{svc}restart_delay_ms = 0\n"),
            "service[0].restart_delay_ms",
        ),
        (
            &format!("{svc}restart_delay_ms = 500\nmax_restart_delay_ms = 100\n"),
            "service[0].max_restart_delay_ms",
        ),
        (
            &format!("{svc}restart_window_s = 0\n"),
            "service[0].restart_window_s",
        ),
        (
            &format!("{svc}env = {{ EXO_BUS_PREFIX = 'x' }}\n"),
            "service[0].env.EXO_BUS_PREFIX",
        ),
        (
            &format!("{svc}env = {{ EXO_READY_FD = '9' }}\n"),
            "service[0].env.EXO_READY_FD",
        ),
        (
            &format!("[supervisor]\nready_timeout_ms = 0\n{svc}"),
            "supervisor.ready_timeout_ms",
        ),
        (&format!("[bus]\nprefix = 'a b'\n{svc}"), "bus.prefix"),
        ("[supervisor]\nlog_dir = 'l'\n", "service"),
    ];
    for (text, field) in cases {
        let (e, msg) = err(&dir, text);
        assert_eq!(e.field(), Some(*field), "{text:?} gave {msg}");
        if *field != "service" {
            assert!(e.location().is_some(), "{text:?} gave no line: {msg}");
        }
    }
}

#[test]
fn from_str_uses_the_origin_for_messages_and_paths() {
    let e = Pipeline::from_str(
        "[[service]]\nname='a'\ncommand='x'\nbogus=1\n",
        "/etc/exo/p.toml",
    )
    .unwrap_err();
    assert!(e.to_string().starts_with("/etc/exo/p.toml:4:1:"), "{e}");
    let p = Pipeline::from_str("[[service]]\nname='a'\ncommand='x'\n", "/etc/exo/p.toml").unwrap();
    assert_eq!(p.services[0].cwd, PathBuf::from("/etc/exo"));
    assert_eq!(p.origin, "/etc/exo/p.toml");
}

#[test]
fn validate_catches_changes_made_in_code() {
    let mut p = Pipeline::from_str(
        "[[service]]\nname='a'\ncommand='x'\n[[service]]\nname='b'\ncommand='y'\n",
        "p.toml",
    )
    .unwrap();
    p.validate().unwrap();
    p.services[1].name = "a".into();
    let e = p.validate().unwrap_err();
    assert_eq!(e.field(), Some("service[1].name"));
    p.services[1].name = "b".into();
    p.services[0].max_restart_delay = Duration::from_millis(1);
    assert_eq!(
        p.validate().unwrap_err().field(),
        Some("service[0].max_restart_delay_ms")
    );
}

#[test]
fn the_example_file_is_valid() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/pipeline.example.toml");
    let p = Pipeline::from_file(path).unwrap();
    let names: Vec<&str> = p.services.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["actuate", "predict", "resample", "acquire"]);
    assert_eq!(p.services[0].args, ["--board", "emulated"]);
    assert_eq!(
        p.log_dir,
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("out/logs")
    );
}
