//! The run's outcome: the counts of what the loop did, the verdict against the rules, and the
//! text report.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::ledger::Figures;

#[derive(Debug, Default, Serialize)]
pub(crate) struct Counts {
    pub(crate) swaps_started: u32,
    pub(crate) swaps_done: u32,
    pub(crate) rollbacks_done: u32,
    pub(crate) swaps_refused: u32,
    pub(crate) swaps_failed: u32,
    pub(crate) kills_by_service: BTreeMap<String, u32>,
    pub(crate) restarts_by_service: BTreeMap<String, u32>,
    pub(crate) supervisor_starts: u32,
    /// Restarted supervisors found latched / not latched after a kill -9.
    pub(crate) supervisor_restarts_latched: u32,
    pub(crate) supervisor_restarts_not_latched: u32,
    pub(crate) estops_confirmed: u32,
    pub(crate) estops_unconfirmed: u32,
    pub(crate) estop_clears_failed: u32,
}

#[derive(Debug, Serialize)]
pub(crate) struct Report {
    pub(crate) duration_s: f64,
    pub(crate) seed: u64,
    pub(crate) counts: Counts,
    pub(crate) figures: Figures,
    pub(crate) passed: bool,
    pub(crate) failures: Vec<String>,
}

/// What makes a run fail, in words: `seen` (what the loop itself saw go wrong) and every rule
/// the figures and counts break.
pub(crate) fn verdict(seen: Vec<String>, figures: &Figures, counts: &Counts) -> Vec<String> {
    let mut failures = seen;
    if figures.frames_lost_in_swaps > 0 {
        failures.push(format!(
            "{} frames without an acted-on prediction across swaps",
            figures.frames_lost_in_swaps
        ));
    }
    if !figures.stale_assists.is_empty() {
        failures.push(format!(
            "{} assists from stale data",
            figures.stale_assists.len()
        ));
    }
    if figures.assists_during_latched_estop > 0 || figures.commands_during_latched_estop > 0 {
        failures.push(format!(
            "{} assists ({} commands) during a latched e-stop",
            figures.assists_during_latched_estop, figures.commands_during_latched_estop
        ));
    }
    if figures.duplicate_acted_frames > 0 {
        failures.push(format!(
            "{} frames acted on twice",
            figures.duplicate_acted_frames
        ));
    }
    if figures.kills_back < figures.kills {
        failures.push(format!(
            "{} of {} killed stages did not come back",
            figures.kills - figures.kills_back,
            figures.kills
        ));
    }
    if figures.unrecovered > 0 {
        failures.push(format!(
            "{} kills or e-stops never recovered",
            figures.unrecovered
        ));
    }
    if counts.supervisor_restarts_not_latched > 0 {
        failures.push(format!(
            "{} supervisor restarts after kill -9 were not latched in e-stop",
            counts.supervisor_restarts_not_latched
        ));
    }
    if counts.estops_unconfirmed > 0 {
        failures.push(format!(
            "{} e-stops not latched with the motors zeroed",
            counts.estops_unconfirmed
        ));
    }
    if counts.estop_clears_failed > 0 {
        failures.push(format!(
            "{} clear-estop requests failed",
            counts.estop_clears_failed
        ));
    }
    failures
}

pub(crate) fn print_report(r: &Report) {
    let f = &r.figures;
    let c = &r.counts;
    let list = |m: &BTreeMap<String, u32>| {
        m.iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let opt = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.0}"));
    println!(
        "\nexo-chaos report ({:.1} s, seed {})",
        r.duration_s, r.seed
    );
    println!(
        "swaps           {} started, {} done, {} rollbacks done, {} refused, {} failed",
        c.swaps_started, c.swaps_done, c.rollbacks_done, c.swaps_refused, c.swaps_failed
    );
    println!(
        "kills           {} ({}), {} back; restarts {}",
        f.kills,
        list(&c.kills_by_service),
        f.kills_back,
        list(&c.restarts_by_service)
    );
    println!(
        "supervisor      {} starts; after kill -9: {} latched, {} NOT latched",
        c.supervisor_starts, c.supervisor_restarts_latched, c.supervisor_restarts_not_latched
    );
    println!(
        "e-stops         {} ({} confirmed \"motors zeroed\", {} not; {} clears failed); {} \
         latched windows",
        f.estops,
        c.estops_confirmed,
        c.estops_unconfirmed,
        c.estop_clears_failed,
        f.latched_estop_windows
    );
    println!(
        "frames          {} after the first acted-on one, {} acted on",
        f.frames, f.frames_acted
    );
    println!(
        "without an acted-on prediction: {} across swaps, {} during outages and e-stops, {} other",
        f.frames_lost_in_swaps, f.frames_lost_in_outages, f.frames_lost_other
    );
    for (what, ranges) in [
        ("across swaps", &f.lost_swap_ranges),
        ("other", &f.lost_other_ranges),
    ] {
        if !ranges.is_empty() {
            println!(
                "  lost {what}: {}",
                ranges
                    .iter()
                    .map(|l| format!("{}–{} at {:.1} s ({})", l.first, l.last, l.at_s, l.after))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
    }
    println!(
        "duplicates      {} frames acted on twice ({} frames had two active predictions); \
         {} frames published again by a restarted resampler ({} with other held values)",
        f.duplicate_acted_frames,
        f.frames_with_two_active,
        f.frames_republished,
        f.frames_republished_gap_changed
    );
    println!(
        "assists         {} motor starts on the board ({} commands), {} from stale data \
         (allowance {:.0} ms), {} during a latched e-stop ({} commands; {} onsets predicted \
         while latched)",
        f.assists,
        f.commands,
        f.stale_assists.len(),
        f.stale_allowance_ms,
        f.assists_during_latched_estop,
        f.commands_during_latched_estop,
        f.predicted_onsets_while_latched
    );
    if let Some(ms) = f.latest_start_past_horizon_ms {
        println!(
            "  the latest fresh motor start came {ms:.1} ms after the end of its prediction's \
             horizon (stale beyond {:.0} ms)",
            f.stale_allowance_ms
        );
    }
    for b in f.stale_assists.iter().take(10) {
        println!(
            "  frame {} ({}): {}",
            b.frame_index, b.predictor_id, b.reason
        );
    }
    println!(
        "swing onsets    {} measured; outside outages {} of {} assisted; {} missed during \
         outages",
        f.measured_onsets,
        f.onsets_outside_outages_assisted,
        f.onsets_outside_outages,
        f.assists_missed_in_outages
    );
    println!(
        "recovery        p50 {} ms, max {} ms over kills ({} unrecovered)",
        opt(f.recovery_ms_p50),
        opt(f.recovery_ms_max),
        f.unrecovered
    );
    println!(
        "  {:<11} {:>5} {:>14} {:>14} {:>16}",
        "stage", "kills", "frames p50/max", "ms p50/max", "onsets missed"
    );
    for (s, v) in &f.recovery_by_stage {
        println!(
            "  {s:<11} {:>5} {:>14} {:>14} {:>16}",
            v.kills,
            format!(
                "{}/{}",
                v.frames_p50.map_or("-".into(), |x| x.to_string()),
                v.frames_max.map_or("-".into(), |x| x.to_string())
            ),
            format!("{}/{}", opt(v.recovery_ms_p50), opt(v.recovery_ms_max)),
            format!("{} of {}", v.assists_missed, v.onsets_in_outages)
        );
    }
    println!(
        "result          {}",
        if r.passed {
            "PASS".to_string()
        } else {
            format!("FAIL: {}", r.failures.join("; "))
        }
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ledger::{BadAssist, Ledger};

    const MS: u64 = 1_000_000;

    fn clean() -> (Figures, Counts) {
        (
            Ledger::default().figures(50 * MS, 1_000 * MS),
            Counts::default(),
        )
    }

    #[test]
    fn a_clean_run_passes_and_what_the_loop_saw_is_kept() {
        let (f, c) = clean();
        assert!(verdict(Vec::new(), &f, &c).is_empty());
        let seen = vec!["services [12] still alive".to_string()];
        assert_eq!(verdict(seen.clone(), &f, &c), seen);
    }

    #[test]
    fn every_broken_rule_fails_the_run_in_words() {
        let (mut f, mut c) = clean();
        f.stale_assists.push(BadAssist {
            frame_index: 7,
            predictor_id: "p".into(),
            reason: "late".into(),
        });
        f.frames_lost_in_swaps = 2;
        f.duplicate_acted_frames = 1;
        f.kills = 3;
        f.kills_back = 2;
        c.supervisor_restarts_not_latched = 1;
        c.estops_unconfirmed = 1;
        let v = verdict(Vec::new(), &f, &c);
        for want in [
            "2 frames without an acted-on prediction across swaps",
            "1 assists from stale data",
            "1 frames acted on twice",
            "1 of 3 killed stages did not come back",
            "1 supervisor restarts after kill -9 were not latched in e-stop",
            "1 e-stops not latched with the motors zeroed",
        ] {
            assert!(v.iter().any(|s| s == want), "{want:?} not in {v:?}");
        }
        assert_eq!(v.len(), 6, "{v:?}");
    }
}
