//! Property tests of the pipeline loader (`exo_supervisor::Pipeline::from_str`): arbitrary
//! TOML-ish text and random mutations of a valid pipeline never panic; every error names the
//! file and carries `line:column` or the offending field; whatever loads passes `validate()`.

use exo_supervisor::{Pipeline, PipelineError};
use proptest::prelude::*;

const VALID: &str = r#"# a pipeline
[bus]
prefix = "proptest_"

[supervisor]
log_dir = "logs"
ready_timeout_ms = 10000
stop_grace_ms = 2000

[[service]]
name = "actuate"
command = "exo-actuate"
args = ["--board", "emulated"]
restart = "on-failure"
restart_delay_ms = 100

[[service]]
name = "predict"
command = "exo-predict"
restart = "always"
max_restarts = 3

[[service]]
name = "acquire"
command = "/bin/true"
args = ["--source", "sim"]
restart = "never"
"#;

const ORIGIN: &str = "/etc/exo/pipeline.toml";

/// The checks every outcome must pass.
fn check(text: &str) -> Result<(), TestCaseError> {
    match Pipeline::from_str(text, ORIGIN) {
        Ok(p) => {
            prop_assert!(
                p.validate().is_ok(),
                "loaded but invalid: {:?}",
                p.validate()
            );
            prop_assert!(!p.services.is_empty());
        }
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(msg.starts_with(ORIGIN), "the error names the file: {}", msg);
            match &e {
                PipelineError::Read { .. } => prop_assert!(false, "from_str never reads"),
                PipelineError::Syntax {
                    location, field, ..
                } => {
                    prop_assert!(
                        location.is_some() || field.is_some(),
                        "a syntax error without line:column or field: {}",
                        msg
                    );
                }
                PipelineError::Invalid { field, .. } => {
                    prop_assert!(!field.is_empty(), "{}", msg);
                    prop_assert!(msg.contains(&format!("field `{field}`")), "{}", msg);
                }
            }
            if let Some(l) = e.location() {
                prop_assert!(l.line >= 1 && l.column >= 1);
                prop_assert!(
                    l.line <= text.lines().count().max(1) + 1,
                    "line {} of {}",
                    l.line,
                    text.lines().count()
                );
                prop_assert!(
                    msg.contains(&format!("{ORIGIN}:{}:{}", l.line, l.column)),
                    "{}",
                    msg
                );
            }
        }
    }
    Ok(())
}

/// A mutation of a text.
#[derive(Debug, Clone)]
enum Mutation {
    DeleteLine(usize),
    DuplicateLine(usize),
    /// Replaces the value after the `=` of a line.
    Value(usize, String),
    /// Inserts text at a byte position (moved to a char boundary).
    Insert(usize, String),
    /// Removes a byte range.
    Cut(usize, usize),
}

fn value() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("\"\"".to_string()),
        Just("-1".to_string()),
        Just("0".to_string()),
        Just("18446744073709551615".to_string()),
        Just("99999999999999999999999".to_string()),
        Just("1.5".to_string()),
        Just("true".to_string()),
        Just("[]".to_string()),
        Just("[1, \"a\"]".to_string()),
        Just("{ x = 1 }".to_string()),
        Just("\"sometimes\"".to_string()),
        Just("\"a/../b\"".to_string()),
        Just("\"bad prefix!\"".to_string()),
        Just("\"\\u0000\"".to_string()),
        Just("\"unterminated".to_string()),
        "\"[ -~]{0,20}\"",
        "[0-9]{1,25}",
    ]
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        any::<usize>().prop_map(Mutation::DeleteLine),
        any::<usize>().prop_map(Mutation::DuplicateLine),
        (any::<usize>(), value()).prop_map(|(l, v)| Mutation::Value(l, v)),
        (
            any::<usize>(),
            "[\\[\\]=\"',.#{}a-z0-9 \n\t\u{e9}\u{1F600}]{1,8}"
        )
            .prop_map(|(p, s)| Mutation::Insert(p, s)),
        (any::<usize>(), 1usize..40).prop_map(|(p, n)| Mutation::Cut(p, n)),
    ]
}

fn apply(text: &str, m: &Mutation) -> String {
    let lines: Vec<&str> = text.lines().collect();
    let n = lines.len().max(1);
    let floor = |mut p: usize| {
        p = p.min(text.len());
        while !text.is_char_boundary(p) {
            p -= 1;
        }
        p
    };
    match m {
        Mutation::DeleteLine(i) => {
            let mut l = lines.clone();
            if !l.is_empty() {
                l.remove(i % n);
            }
            l.join("\n")
        }
        Mutation::DuplicateLine(i) => {
            let mut l = lines.clone();
            if !l.is_empty() {
                let x = l[i % n];
                l.insert(i % n, x);
            }
            l.join("\n")
        }
        Mutation::Value(i, v) => {
            let with_value: Vec<usize> = (0..lines.len())
                .filter(|&k| lines[k].contains('='))
                .collect();
            if with_value.is_empty() {
                return text.to_string();
            }
            let k = with_value[i % with_value.len()];
            let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
            let key = lines[k].split('=').next().unwrap_or("");
            l[k] = format!("{key}= {v}");
            l.join("\n")
        }
        Mutation::Insert(p, s) => {
            let p = floor(p % (text.len() + 1));
            format!("{}{}{}", &text[..p], s, &text[p..])
        }
        Mutation::Cut(p, len) => {
            let a = floor(p % (text.len() + 1));
            let b = floor(a + len);
            format!("{}{}", &text[..a], &text[b..])
        }
    }
}

#[test]
fn the_valid_pipeline_loads() {
    let p = Pipeline::from_str(VALID, ORIGIN).unwrap();
    assert_eq!(p.services.len(), 3);
}

proptest! {

    #[test]
    fn arbitrary_text_never_panics_and_errors_are_located(
        text in "([\\[\\]=\"',.#{}a-z_0-9 \t\n-]|service|name|command|args|restart|bus|prefix|supervisor){0,120}",
    ) {
        check(&text)?;
    }

    #[test]
    fn arbitrary_unicode_never_panics(text in "\\PC{0,200}") {
        check(&text)?;
    }

    #[test]
    fn mutations_of_a_valid_pipeline_load_or_name_what_is_wrong(
        ms in proptest::collection::vec(mutation(), 1..4),
    ) {
        let mut text = VALID.to_string();
        for m in &ms {
            text = apply(&text, m);
        }
        check(&text)?;
    }

    #[test]
    fn a_bad_value_names_its_field(line in any::<usize>(), v in value()) {
        let text = apply(VALID, &Mutation::Value(line, v));
        check(&text)?;
        if let Err(e) = Pipeline::from_str(&text, ORIGIN) {
            // a single replaced value: the error points at a line of the file
            prop_assert!(e.location().is_some() || e.field().is_some(), "{}", e);
        }
    }
}
