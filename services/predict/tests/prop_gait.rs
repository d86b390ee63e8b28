//! Property tests of the gait settings loader (`exo_predict::gait::GaitConfig` from TOML, as
//! `exo-predict --gait FILE` reads it, checked by `GaitConfig::thresholds`): random values for
//! every field either give usable thresholds (finite, ordered) or an error naming the field.

use exo_predict::gait::{GaitConfig, GaitConfigError, GaitTracker};
use proptest::prelude::*;

const F32_FIELDS: [&str; 6] = [
    "toe_threshold_n",
    "swing_load_n",
    "hysteresis_n",
    "heel_fraction",
    "toe_off_fraction",
    "share_hysteresis",
];

fn f32_value() -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => 0.0f32..1.0,
        6 => 0.0f32..200.0,
        1 => -10.0f32..0.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        2 => Just(f32::MAX),
        1 => Just(f32::MAX / 2.0),
        1 => any::<f32>(),
    ]
}

fn toml_float(v: f32) -> String {
    if v.is_nan() {
        "nan".into()
    } else if v.is_infinite() {
        if v > 0.0 { "inf".into() } else { "-inf".into() }
    } else {
        format!("{v:e}")
    }
}

/// Regression: `swing_load_n` and `hysteresis_n` both near `f32::MAX` passed, with an infinite
/// stance threshold (`swing_load_n + hysteresis_n`), so a foot could never leave swing.
#[test]
fn huge_swing_load_and_hysteresis_gave_an_infinite_stance_threshold() {
    let cfg: GaitConfig =
        toml::from_str("swing_load_n = 3.4028235e38\nhysteresis_n = 3.4028235e38\n").unwrap();
    let e = cfg.thresholds().unwrap_err().to_string();
    assert!(
        e.contains("gait.hysteresis_n") && e.contains("stance"),
        "{e}"
    );
}

proptest! {

    #[test]
    fn random_settings_give_usable_thresholds_or_name_the_field(
        f in proptest::collection::vec(proptest::option::weighted(0.5, f32_value()), 6),
        dwell in proptest::option::of(prop_oneof![0u32..10, any::<u32>()]),
        mass in proptest::option::weighted(0.3, prop_oneof![0.0f32..600.0, f32_value()]),
        relative in proptest::option::weighted(0.3, (f32_value(), f32_value(), f32_value())),
    ) {
        let mut text = String::new();
        for (name, v) in F32_FIELDS.iter().zip(&f) {
            if let Some(v) = v {
                text.push_str(&format!("{name} = {}\n", toml_float(*v)));
            }
        }
        if let Some(d) = dwell {
            text.push_str(&format!("min_dwell_frames = {d}\n"));
        }
        if let Some(m) = mass {
            text.push_str(&format!("body_mass_kg = {}\n", toml_float(m)));
        }
        if let Some((a, b, c)) = relative {
            text.push_str(&format!(
                "[body_weight_relative]\ntoe_threshold = {}\nswing_load = {}\nhysteresis = {}\n",
                toml_float(a), toml_float(b), toml_float(c)
            ));
        }
        let cfg: GaitConfig = match toml::from_str(&text) {
            Ok(c) => c,
            Err(e) => {
                prop_assert!(false, "well-typed settings did not parse: {}\n{}", e, text);
                unreachable!()
            }
        };
        match cfg.thresholds() {
            Ok(th) => {
                prop_assert!(th.toe_n.is_finite() && th.toe_n > 0.0, "{:?}", th);
                prop_assert!(th.swing_load_n.is_finite() && th.swing_load_n >= th.toe_n, "{:?}", th);
                prop_assert!(th.stance_load_n.is_finite() && th.stance_load_n >= th.swing_load_n, "{:?}\n{}", th, text);
                prop_assert!(GaitTracker::new(&cfg).is_ok());
            }
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(msg.starts_with("gait."), "{}", msg);
                if let GaitConfigError::Value { field, .. } = &e {
                    prop_assert!(
                        F32_FIELDS.contains(field)
                            || *field == "min_dwell_frames"
                            || *field == "body_mass_kg"
                            || field.starts_with("body_weight_relative."),
                        "{}", msg
                    );
                }
                prop_assert!(GaitTracker::new(&cfg).is_err());
            }
        }
    }

    #[test]
    fn wrong_types_and_unknown_fields_name_the_field(
        field in proptest::sample::select(&F32_FIELDS[..]),
        value in prop_oneof![Just("\"50\""), Just("[1]"), Just("{ a = 1 }"), Just("true")],
        typo in "[a-z]{1,10}_[a-z]{1,5}",
    ) {
        let msg = toml::from_str::<GaitConfig>(&format!("{field} = {value}\n"))
            .expect_err("a wrong type never loads")
            .to_string();
        prop_assert!(msg.contains(field) && msg.contains("line 1"), "{}", msg);
        if !F32_FIELDS.contains(&typo.as_str()) && !["min_dwell_frames", "body_mass_kg", "body_weight_relative"].contains(&typo.as_str()) {
            let msg = toml::from_str::<GaitConfig>(&format!("{typo} = 1.0\n"))
                .expect_err("unknown fields are refused")
                .to_string();
            prop_assert!(msg.contains(&typo) && msg.contains("unknown field"), "{}", msg);
        }
    }
}
