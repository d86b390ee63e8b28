//! Error types of the supervisor library.

use std::fmt;
use std::path::PathBuf;
use std::process::ExitStatus;
use std::time::Duration;

/// Where in a pipeline file something is: 1-based line and column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Location {
    /// 1-based line.
    pub line: usize,
    /// 1-based column (in characters).
    pub column: usize,
}

impl Location {
    /// The location of byte `offset` in `text` (clamped to the text).
    pub fn of_offset(text: &str, offset: usize) -> Self {
        let mut offset = offset.min(text.len());
        while !text.is_char_boundary(offset) {
            offset -= 1;
        }
        let before = &text[..offset];
        let line = before.bytes().filter(|&b| b == b'\n').count() + 1;
        let line_start = before.rfind('\n').map_or(0, |i| i + 1);
        let column = text[line_start..offset].chars().count() + 1;
        Self { line, column }
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.line, self.column)
    }
}

/// A pipeline file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The file could not be read.
    #[error("cannot read pipeline file {}: {error}", path.display())]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    /// The text is not valid TOML or does not match the schema (unknown field, wrong type, bad
    /// enum value, missing field).
    #[error("{origin}:{}{}: {message}", fmt_loc(location), fmt_field(field))]
    Syntax {
        /// The file (or the name given to `Pipeline::from_str`).
        origin: String,
        location: Option<Location>,
        /// Dotted path of the offending field, e.g. `service[1].restart`, when known.
        field: Option<String>,
        /// What toml / serde said.
        message: String,
    },
    /// The file parsed but a value is not acceptable (duplicate name, empty command, delays out
    /// of range, ...).
    #[error("{origin}:{}{}: {message}", fmt_loc(location), fmt_field(&Some(field.clone())))]
    Invalid {
        origin: String,
        location: Option<Location>,
        /// Dotted path of the offending field, e.g. `service[2].name`.
        field: String,
        message: String,
    },
}

fn fmt_loc(location: &Option<Location>) -> String {
    match location {
        Some(l) => l.to_string(),
        None => "?".to_string(),
    }
}

fn fmt_field(field: &Option<String>) -> String {
    match field {
        Some(f) => format!(": field `{f}`"),
        None => String::new(),
    }
}

impl PipelineError {
    /// The offending field's dotted path, if known.
    pub fn field(&self) -> Option<&str> {
        match self {
            Self::Read { .. } => None,
            Self::Syntax { field, .. } => field.as_deref(),
            Self::Invalid { field, .. } => Some(field),
        }
    }

    /// The location in the file, if known.
    pub fn location(&self) -> Option<Location> {
        match self {
            Self::Read { .. } => None,
            Self::Syntax { location, .. } | Self::Invalid { location, .. } => *location,
        }
    }
}

/// Something the supervisor could not do.
#[derive(Debug, thiserror::Error)]
pub enum SupervisorError {
    #[error(transparent)]
    Pipeline(#[from] PipelineError),

    #[error("bus: {0}")]
    Bus(#[from] exo_shared::bus::BusError),

    #[error(
        "service '{service}': command {command:?} not found (looked in: {})",
        searched.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    )]
    CommandNotFound {
        service: String,
        command: String,
        searched: Vec<PathBuf>,
    },

    #[error("service '{service}': cannot open log file {}: {error}", path.display())]
    LogFile {
        service: String,
        path: PathBuf,
        error: std::io::Error,
    },

    #[error("service '{service}': cannot start {}: {error}", program.display())]
    Spawn {
        service: String,
        program: PathBuf,
        error: std::io::Error,
    },

    #[error("service '{service}': {op} failed: {error}")]
    Os {
        service: String,
        op: &'static str,
        error: std::io::Error,
    },

    #[error(
        "service '{service}' (pid {pid}) did not become ready within {} ms; it was killed.{}",
        waited.as_millis(), fmt_tail(log, log_tail)
    )]
    ReadyTimeout {
        service: String,
        pid: u32,
        waited: Duration,
        log: PathBuf,
        log_tail: String,
    },

    #[error(
        "service '{service}' (pid {pid}) exited before it became ready ({status}).{}",
        fmt_tail(log, log_tail)
    )]
    ExitedBeforeReady {
        service: String,
        pid: u32,
        status: ExitStatus,
        log: PathBuf,
        log_tail: String,
    },

    #[error("interrupted by a stop request while starting service '{service}'")]
    Interrupted { service: String },

    #[error("no service named '{name}' in the pipeline (known: {})", known.join(", "))]
    UnknownService { name: String, known: Vec<String> },

    #[error("control: {detail}")]
    Control { detail: String },

    #[error("listing the iceoryx2 nodes of bus prefix {prefix:?} failed: {detail}")]
    NodeList { prefix: String, detail: String },
}

fn fmt_tail(log: &std::path::Path, tail: &str) -> String {
    if tail.trim().is_empty() {
        format!(" Its log {} is empty.", log.display())
    } else {
        format!(" Last lines of {}:\n{}", log.display(), tail.trim_end())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn location_of_offset() {
        let t = "ab\ncdé\nx";
        assert_eq!(Location::of_offset(t, 0), Location { line: 1, column: 1 });
        assert_eq!(Location::of_offset(t, 3), Location { line: 2, column: 1 });
        // after 'é' (2 bytes): column counts characters
        assert_eq!(Location::of_offset(t, 7), Location { line: 2, column: 4 });
        assert_eq!(Location::of_offset(t, 8), Location { line: 3, column: 1 });
        // past the end and inside a multi-byte char: clamped, no panic
        assert_eq!(Location::of_offset(t, 100).line, 3);
        assert_eq!(Location::of_offset(t, 6), Location { line: 2, column: 3 });
    }

    #[test]
    fn display_names_origin_line_and_field() {
        let e = PipelineError::Invalid {
            origin: "p.toml".into(),
            location: Some(Location { line: 4, column: 8 }),
            field: "service[0].name".into(),
            message: "duplicate".into(),
        };
        assert_eq!(
            e.to_string(),
            "p.toml:4:8: field `service[0].name`: duplicate"
        );
    }
}
