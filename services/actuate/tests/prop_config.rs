//! Property tests of the actuator configuration loader
//! (`exo_actuate::config::ActuatorConfig::from_toml_str`): random values for every field either
//! load, and then every promise of `validate()` holds, or give an error that names the field.
//! An independent statement of the rules below decides which it must be.

use exo_actuate::config::{ActuatorConfig, ConfigError, HARD_MAX_DURATION_MS, HARD_MAX_T_DR_MS};
use proptest::prelude::*;

const U32_FIELDS: [&str; 12] = [
    "t_dr_ms",
    "late_tolerance_ms",
    "late_slack_ms",
    "max_prediction_age_ms",
    "duration_ms",
    "max_duration_ms",
    "min_interval_ms",
    "watchdog_ms",
    "resume_after",
    "board_watchdog_ms",
    "time_sync_interval_ms",
    // not a u32 but listed so that every field is drawn
    "adapt_t_dr",
];

/// Whether `c` is acceptable, stated independently of `validate()`: the documented rules.
fn acceptable(c: &ActuatorConfig) -> bool {
    c.t_dr_ms <= HARD_MAX_T_DR_MS
        && c.late_tolerance_ms <= 200
        && c.late_slack_ms <= 20
        && c.late_slack_ms <= c.late_tolerance_ms
        && (1..=1000).contains(&c.max_prediction_age_ms)
        && (1..=HARD_MAX_DURATION_MS).contains(&c.max_duration_ms)
        && c.duration_ms >= 1
        && c.duration_ms <= c.max_duration_ms
        && c.max_intensity.is_finite()
        && c.max_intensity > 0.0
        && c.max_intensity <= 1.0
        && c.intensity.is_finite()
        && c.intensity > 0.0
        && c.intensity <= c.max_intensity
        && c.min_interval_ms as u64 >= c.duration_ms as u64 + c.t_dr_ms as u64
        && c.min_interval_ms <= 10_000
        && (10..=5000).contains(&c.watchdog_ms)
        && (1..=1000).contains(&c.resume_after)
        && (10..=1000).contains(&c.time_sync_interval_ms)
        && c.board_watchdog_ms as u64 >= 2 * c.time_sync_interval_ms as u64
        && c.board_watchdog_ms <= 5000
}

/// Per u32 field (in [`U32_FIELDS`] order): a range a little wider than the valid one, so that
/// about as many configurations load as are refused.
const RANGES: [(u32, u32); 11] = [
    (0, 520),
    (0, 210),
    (0, 22),
    (0, 1010),
    (0, 410),
    (0, 410),
    (0, 10_010),
    (5, 5010),
    (0, 1010),
    (0, 5010),
    (5, 1010),
];

/// A value of field `i`: mostly near its valid range, sometimes anywhere.
fn u32_value(i: usize) -> impl Strategy<Value = u32> {
    let (lo, hi) = RANGES[i];
    prop_oneof![
        8 => lo..=hi,
        1 => Just(u32::MAX),
        1 => any::<u32>(),
    ]
}

fn u32_fields() -> impl Strategy<Value = Vec<Option<u32>>> {
    (0..11)
        .map(|i| proptest::option::weighted(0.35, u32_value(i)).boxed())
        .collect::<Vec<_>>()
}

fn f32_value() -> impl Strategy<Value = f32> {
    prop_oneof![
        12 => 0.0f32..1.2,
        1 => -1.0f32..0.1,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::MAX),
        1 => any::<f32>(),
    ]
}

fn toml_float(v: f32) -> String {
    if v.is_nan() {
        "nan".into()
    } else if v.is_infinite() {
        if v > 0.0 { "inf".into() } else { "-inf".into() }
    } else {
        // always with a decimal point or exponent, so TOML reads a float
        format!("{v:e}")
    }
}

proptest! {

    #[test]
    fn random_values_load_only_when_valid_and_errors_name_the_field(
        // None: the field is left out (its default applies)
        u in u32_fields(),
        adapt in proptest::option::of(any::<bool>()),
        intensity in proptest::option::weighted(0.5, f32_value()),
        max_intensity in proptest::option::weighted(0.5, f32_value()),
    ) {
        let mut text = String::new();
        for (name, v) in U32_FIELDS.iter().zip(&u) {
            if let Some(v) = v {
                text.push_str(&format!("{name} = {v}\n"));
            }
        }
        if let Some(a) = adapt {
            text.push_str(&format!("adapt_t_dr = {a}\n"));
        }
        if let Some(v) = intensity {
            text.push_str(&format!("intensity = {}\n", toml_float(v)));
        }
        if let Some(v) = max_intensity {
            text.push_str(&format!("max_intensity = {}\n", toml_float(v)));
        }
        // the expected configuration: defaults overridden by what the text sets
        let mut want = ActuatorConfig::default();
        let fields: [&mut u32; 11] = [
            &mut want.t_dr_ms,
            &mut want.late_tolerance_ms,
            &mut want.late_slack_ms,
            &mut want.max_prediction_age_ms,
            &mut want.duration_ms,
            &mut want.max_duration_ms,
            &mut want.min_interval_ms,
            &mut want.watchdog_ms,
            &mut want.resume_after,
            &mut want.board_watchdog_ms,
            &mut want.time_sync_interval_ms,
        ];
        for (f, v) in fields.into_iter().zip(&u) {
            if let Some(v) = v {
                *f = *v;
            }
        }
        if let Some(a) = adapt {
            want.adapt_t_dr = a;
        }
        if let Some(v) = intensity {
            want.intensity = v;
        }
        if let Some(v) = max_intensity {
            want.max_intensity = v;
        }

        match ActuatorConfig::from_toml_str(&text, "actuate.toml") {
            Ok(c) => {
                prop_assert!(acceptable(&c), "accepted an invalid configuration {:?}\n{}", c, text);
                // what was written is what was read (NaN never loads, so == is fine)
                prop_assert_eq!(&c, &want);
                prop_assert!(c.duration_ms <= c.max_duration_ms);
                prop_assert!(c.max_duration_ms <= HARD_MAX_DURATION_MS);
                prop_assert!(c.intensity <= c.max_intensity && c.max_intensity <= 1.0);
                prop_assert!(c.min_interval_ms >= c.duration_ms + c.t_dr_ms);
                prop_assert!(c.intensity_permille() <= c.max_intensity_permille());
                prop_assert!(c.max_intensity_permille() <= 1000);
            }
            Err(ConfigError::Invalid { field, value, expected }) => {
                prop_assert!(!acceptable(&want), "refused a valid configuration: {} = {} ({})\n{}", field, value, expected, text);
                prop_assert!(
                    U32_FIELDS.contains(&field) || field == "intensity" || field == "max_intensity",
                    "unknown field {}", field
                );
                let msg = ConfigError::Invalid { field, value, expected }.to_string();
                prop_assert!(msg.contains(field) && msg.contains("expected"), "{}", msg);
            }
            Err(e) => {
                // every value drawn fits its type: nothing may fail to parse
                prop_assert!(false, "parse error for well-typed values: {}\n{}", e, text);
            }
        }
    }

    #[test]
    fn wrong_types_and_unknown_fields_name_the_field(
        field in proptest::sample::select(&U32_FIELDS[..]),
        value in prop_oneof![
            Just("\"100\"".to_string()),
            Just("-5".to_string()),
            Just("1.5".to_string()),
            Just("[1, 2]".to_string()),
            Just("{ a = 1 }".to_string()),
            Just("99999999999".to_string()),
        ],
        typo in "[a-z_]{1,12}",
    ) {
        let text = format!("{field} = {value}\n");
        let e = ActuatorConfig::from_toml_str(&text, "actuate.toml");
        // adapt_t_dr is a bool: no value above is one
        let msg = e.expect_err("a wrong type never loads").to_string();
        prop_assert!(msg.contains("actuate.toml") && msg.contains(field), "{}", msg);
        prop_assert!(msg.contains("line 1"), "the error gives the line: {}", msg);

        let known = U32_FIELDS.contains(&typo.as_str())
            || ["intensity", "max_intensity"].contains(&typo.as_str());
        if !known {
            let text = format!("{typo} = 1\n");
            let msg = ActuatorConfig::from_toml_str(&text, "actuate.toml")
                .expect_err("unknown fields are refused")
                .to_string();
            prop_assert!(msg.contains(&typo) && msg.contains("unknown field"), "{}", msg);
        }
    }
}
