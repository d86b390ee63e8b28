//! Pipeline files for the end-to-end tests: the four services from the build directory.

use std::path::{Path, PathBuf};

use crate::bin;

/// One service of a test pipeline.
pub struct Svc<'a> {
    pub name: &'a str,
    pub command: &'a str,
    pub args: &'a [&'a str],
    /// More TOML lines of the service's table (e.g. `cpu_affinity = [0]`), or "".
    pub more: &'a str,
}

/// The default four: actuate (emulated board), predict (`predict_args`), resample, acquire
/// (`acquire_args`), none with more settings.
pub fn standard<'a>(predict_args: &'a [&'a str], acquire_args: &'a [&'a str]) -> Vec<Svc<'a>> {
    vec![
        Svc {
            name: "actuate",
            command: "exo-actuate",
            args: &["--board", "emulated"],
            more: "",
        },
        Svc {
            name: "predict",
            command: "exo-predict",
            args: predict_args,
            more: "",
        },
        Svc {
            name: "resample",
            command: "exo-resample",
            args: &[],
            more: "",
        },
        Svc {
            name: "acquire",
            command: "exo-acquire",
            args: acquire_args,
            more: "",
        },
    ]
}

/// Writes `<dir>/pipeline.toml` for `services` on bus `prefix`, restart on failure after
/// 100 ms, with `extra` TOML appended (e.g. a `[swap]` table).
pub fn write(dir: &Path, prefix: &str, services: &[Svc], extra: &str) -> PathBuf {
    let mut text = format!(
        "[bus]\nprefix = \"{prefix}\"\n[supervisor]\nlog_dir = \"logs\"\nready_timeout_ms = \
         15000\nstop_grace_ms = 3000\n{extra}\n"
    );
    for s in services {
        let args = s
            .args
            .iter()
            .map(|a| format!("{a:?}"))
            .collect::<Vec<_>>()
            .join(", ");
        text.push_str(&format!(
            "[[service]]\nname = \"{}\"\ncommand = {:?}\nargs = [{args}]\nrestart = \
             \"on-failure\"\nrestart_delay_ms = 100\n{}\n",
            s.name,
            bin(s.command).display().to_string(),
            s.more
        ));
    }
    let p = dir.join("pipeline.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// The repository's test fixtures directory (`tests/fixtures`).
pub fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures")
        .join(rel)
}
