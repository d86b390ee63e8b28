//! The actuator's configuration: assist profile, timing and safety limits.
//!
//! Read from a TOML file (`exo-actuate --config FILE`); every field is optional and defaults to
//! the values below, unknown fields are refused (a typo must not silently fall back to a
//! default). [`ActuatorConfig::validate`] rejects nonsense when the file loads, not when the first
//! assist is due.
//!
//! ```toml
//! t_dr_ms = 80                # board response time: commands are sent this long ahead
//! adapt_t_dr = false          # follow the response time measured from ACK→STARTED instead
//! late_tolerance_ms = 40      # send late (flag LATE) up to this much after the planned time
//! late_slack_ms = 1           # lateness below this is on time (timer granularity)
//! max_prediction_age_ms = 150 # older predictions (now − t_frame) never cause an assist
//! duration_ms = 100           # assist duration (the paper: 0.1 s)
//! max_duration_ms = 400       # limit sent to the board; duration_ms must not exceed it
//! intensity = 0.6             # fraction of the maximum torque
//! max_intensity = 1.0         # limit sent to the board; intensity must not exceed it
//! min_interval_ms = 400       # minimum time between two assists on one side (≥ duration + t_dr)
//! watchdog_ms = 100           # no fresh prediction for this long → STOP, safe state
//! resume_after = 3            # fresh predictions needed to leave the safe state
//! board_watchdog_ms = 250     # the board zeroes torque after this long without a frame
//! time_sync_interval_ms = 100 # TIME round trips (clock offset, board keep-alive)
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The longest assist the actuator allows, whatever the file says.
pub const HARD_MAX_DURATION_MS: u32 = 400;
/// The longest response time the scheduler accepts.
pub const HARD_MAX_T_DR_MS: u32 = 500;

/// All settings of `exo-actuate`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActuatorConfig {
    pub t_dr_ms: u32,
    pub adapt_t_dr: bool,
    pub late_tolerance_ms: u32,
    pub late_slack_ms: u32,
    pub max_prediction_age_ms: u32,
    pub duration_ms: u32,
    pub max_duration_ms: u32,
    pub intensity: f32,
    pub max_intensity: f32,
    pub min_interval_ms: u32,
    pub watchdog_ms: u32,
    pub resume_after: u32,
    pub board_watchdog_ms: u32,
    pub time_sync_interval_ms: u32,
    /// The built-in board of `--board emulated` (ignored with a real board).
    pub emulated_board: EmulatedBoard,
}

/// `[emulated_board]`: how the built-in board behaves, to try the controller against a slower
/// actuator or a noisy serial link before the real board exists.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EmulatedBoard {
    /// Response time, ASSIST arrival → motor start, ms (default: the `t_dr_ms` in use).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub t_dr_ms: Option<u32>,
    /// STATUS period, ms.
    pub status_interval_ms: u32,
    /// Battery voltage reported in STATUS, mV.
    pub battery_mv: u32,
    /// Link faults, 0 = off: drop every Nth byte from the host …
    pub rx_drop_every: u32,
    /// … flip a bit of every Nth byte from the host …
    pub rx_flip_every: u32,
    /// … send garbage (with a false sync word) before every Nth frame to the host.
    pub tx_garbage_every: u32,
}

impl Default for EmulatedBoard {
    fn default() -> Self {
        Self {
            t_dr_ms: None,
            status_interval_ms: 100,
            battery_mv: 24_000,
            rx_drop_every: 0,
            rx_flip_every: 0,
            tx_garbage_every: 0,
        }
    }
}

impl Default for ActuatorConfig {
    fn default() -> Self {
        Self {
            t_dr_ms: 80,
            adapt_t_dr: false,
            late_tolerance_ms: 40,
            late_slack_ms: 1,
            max_prediction_age_ms: 150,
            duration_ms: 100,
            max_duration_ms: HARD_MAX_DURATION_MS,
            intensity: 0.6,
            max_intensity: 1.0,
            min_interval_ms: 400,
            watchdog_ms: 100,
            resume_after: 3,
            board_watchdog_ms: 250,
            time_sync_interval_ms: 100,
            emulated_board: EmulatedBoard::default(),
        }
    }
}

/// A configuration that could not be read or makes no sense.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read the configuration file {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{origin}: {source}")]
    Parse {
        origin: String,
        #[source]
        source: Box<toml::de::Error>,
    },
    #[error("configuration field `{field}` = {value}: expected {expected}")]
    Invalid {
        field: &'static str,
        value: String,
        expected: String,
    },
}

fn invalid(field: &'static str, value: impl ToString, expected: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field,
        value: value.to_string(),
        expected: expected.into(),
    }
}

fn range_u32(field: &'static str, v: u32, lo: u32, hi: u32, unit: &str) -> Result<(), ConfigError> {
    if v < lo || v > hi {
        return Err(invalid(field, v, format!("{lo}..={hi} {unit}")));
    }
    Ok(())
}

impl ActuatorConfig {
    /// Reads and validates a TOML file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and validates TOML text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let cfg: Self = toml::from_str(text).map_err(|source| ConfigError::Parse {
            origin: origin.to_string(),
            source: Box::new(source),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every field and the relations between them.
    pub fn validate(&self) -> Result<(), ConfigError> {
        range_u32("t_dr_ms", self.t_dr_ms, 0, HARD_MAX_T_DR_MS, "ms")?;
        range_u32("late_tolerance_ms", self.late_tolerance_ms, 0, 200, "ms")?;
        range_u32("late_slack_ms", self.late_slack_ms, 0, 20, "ms")?;
        if self.late_slack_ms > self.late_tolerance_ms {
            return Err(invalid(
                "late_slack_ms",
                self.late_slack_ms,
                format!("at most late_tolerance_ms ({})", self.late_tolerance_ms),
            ));
        }
        range_u32(
            "max_prediction_age_ms",
            self.max_prediction_age_ms,
            1,
            1_000,
            "ms",
        )?;
        range_u32(
            "max_duration_ms",
            self.max_duration_ms,
            1,
            HARD_MAX_DURATION_MS,
            "ms",
        )?;
        range_u32(
            "duration_ms",
            self.duration_ms,
            1,
            self.max_duration_ms,
            "ms (max_duration_ms)",
        )?;
        if !(self.max_intensity.is_finite()
            && self.max_intensity > 0.0
            && self.max_intensity <= 1.0)
        {
            return Err(invalid(
                "max_intensity",
                self.max_intensity,
                "a fraction of the maximum torque in (0, 1]",
            ));
        }
        if !(self.intensity.is_finite()
            && self.intensity > 0.0
            && self.intensity <= self.max_intensity)
        {
            return Err(invalid(
                "intensity",
                self.intensity,
                format!("a fraction in (0, max_intensity = {}]", self.max_intensity),
            ));
        }
        let min_interval = self.duration_ms + self.t_dr_ms;
        if self.min_interval_ms < min_interval || self.min_interval_ms > 10_000 {
            return Err(invalid(
                "min_interval_ms",
                self.min_interval_ms,
                format!(
                    "{min_interval}..=10000 ms (at least duration_ms + t_dr_ms: the next ASSIST \
                     of a side must reach the board after the previous assist ended)"
                ),
            ));
        }
        range_u32("watchdog_ms", self.watchdog_ms, 10, 5_000, "ms")?;
        range_u32("resume_after", self.resume_after, 1, 1_000, "predictions")?;
        range_u32(
            "time_sync_interval_ms",
            self.time_sync_interval_ms,
            10,
            1_000,
            "ms",
        )?;
        let min_board_wd = 2 * self.time_sync_interval_ms;
        if self.board_watchdog_ms < min_board_wd || self.board_watchdog_ms > 5_000 {
            return Err(invalid(
                "board_watchdog_ms",
                self.board_watchdog_ms,
                format!(
                    "{min_board_wd}..=5000 ms (at least two time-sync intervals, which keep the \
                     board alive; the protocol allows at most 5000)"
                ),
            ));
        }
        let e = &self.emulated_board;
        if let Some(t) = e.t_dr_ms {
            range_u32("emulated_board.t_dr_ms", t, 0, HARD_MAX_T_DR_MS, "ms")?;
        }
        range_u32(
            "emulated_board.status_interval_ms",
            e.status_interval_ms,
            10,
            10_000,
            "ms",
        )?;
        range_u32(
            "emulated_board.battery_mv",
            e.battery_mv,
            0,
            u32::from(u16::MAX),
            "mV (the protocol's u16)",
        )?;
        for (field, v) in [
            ("emulated_board.rx_drop_every", e.rx_drop_every),
            ("emulated_board.rx_flip_every", e.rx_flip_every),
            ("emulated_board.tx_garbage_every", e.tx_garbage_every),
        ] {
            range_u32(
                field,
                v,
                0,
                1_000_000,
                "(0 = off, else every Nth byte or frame)",
            )?;
        }
        Ok(())
    }

    /// Intensity as the board's per-mille.
    pub fn intensity_permille(&self) -> u16 {
        permille(self.intensity)
    }

    /// Intensity limit as the board's per-mille.
    pub fn max_intensity_permille(&self) -> u16 {
        permille(self.max_intensity)
    }
}

fn permille(x: f32) -> u16 {
    (x.clamp(0.0, 1.0) * 1000.0).round() as u16
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_match_the_paper() {
        let c = ActuatorConfig::default();
        c.validate().unwrap();
        assert_eq!(c.duration_ms, 100);
        assert_eq!(c.intensity_permille(), 600);
        assert_eq!(ActuatorConfig::from_toml_str("", "empty").unwrap(), c);
    }

    #[test]
    fn partial_file_keeps_other_defaults() {
        let c = ActuatorConfig::from_toml_str("t_dr_ms = 60\nintensity = 0.25\n", "t").unwrap();
        assert_eq!(c.t_dr_ms, 60);
        assert_eq!(c.intensity_permille(), 250);
        assert_eq!(c.watchdog_ms, 100);
    }

    fn field_of(err: ConfigError) -> &'static str {
        match err {
            ConfigError::Invalid { field, .. } => field,
            other => panic!("expected Invalid, got {other}"),
        }
    }

    #[test]
    fn nonsense_is_rejected_with_the_field_name() {
        let cases = [
            ("intensity = 1.5", "intensity"),
            ("intensity = 0.0", "intensity"),
            ("intensity = nan", "intensity"),
            ("max_intensity = 0.5\nintensity = 0.6", "intensity"),
            ("max_intensity = 2.0", "max_intensity"),
            ("duration_ms = 500", "duration_ms"),
            ("duration_ms = 0", "duration_ms"),
            ("max_duration_ms = 1000", "max_duration_ms"),
            ("duration_ms = 200\nmax_duration_ms = 150", "duration_ms"),
            ("min_interval_ms = 50", "min_interval_ms"),
            ("min_interval_ms = 150", "min_interval_ms"), // < 100 ms + 80 ms
            ("watchdog_ms = 0", "watchdog_ms"),
            ("resume_after = 0", "resume_after"),
            ("t_dr_ms = 900", "t_dr_ms"),
            ("board_watchdog_ms = 100", "board_watchdog_ms"),
            (
                "late_slack_ms = 50\nlate_tolerance_ms = 40",
                "late_slack_ms",
            ),
            ("max_prediction_age_ms = 0", "max_prediction_age_ms"),
        ];
        for (text, field) in cases {
            let err = ActuatorConfig::from_toml_str(text, "t").unwrap_err();
            let msg = err.to_string();
            assert_eq!(field_of(err), field, "{text}: {msg}");
        }
    }

    #[test]
    fn unknown_fields_and_bad_types_are_parse_errors() {
        let err = ActuatorConfig::from_toml_str("t_dr = 80", "my.toml").unwrap_err();
        assert!(matches!(err, ConfigError::Parse { .. }));
        let msg = err.to_string();
        assert!(msg.contains("my.toml") && msg.contains("t_dr"), "{msg}");
        let err = ActuatorConfig::from_toml_str("t_dr_ms = \"fast\"", "x").unwrap_err();
        assert!(matches!(err, ConfigError::Parse { .. }));
    }

    #[test]
    fn missing_file_names_the_path() {
        let err = ActuatorConfig::load(Path::new("/nonexistent/actuate.toml")).unwrap_err();
        assert!(err.to_string().contains("/nonexistent/actuate.toml"));
    }
}
