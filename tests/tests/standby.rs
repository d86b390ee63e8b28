//! The hot standby predictor (`[swap] standby = true`) through the real supervisor, `exo-ctl`
//! and the four services, each test on its own bus: a kill -9 of the active predictor mid-walk
//! costs no more than one frame without an acted-on prediction, a standby that dies itself
//! leaves the active one alone and is replaced, and a live swap with a standby present still
//! hands over frame-exact and puts the standby on the new model.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use exo_shared::bus::{Bus, Sub};
use exo_shared::payload::{ActuatorEvent, Frame, Prediction, actuator_event, role};
use exo_shared::{clock, topics};
use exo_tests::pipelines::{self, fixture};
use exo_tests::*;

/// `scheduler::acted::STANDBY`: the ACTED prediction came from the standby.
const ACTED_STANDBY: u32 = 1 << 2;

struct Watch {
    _bus: Bus,
    frames: Sub<Frame>,
    events: Sub<ActuatorEvent>,
    predictions: Sub<Prediction>,
    /// frame index → (predictor id, status) of the ACTED events for it.
    acted: BTreeMap<u64, Vec<(u64, u32)>>,
    /// frame index → time of the frame.
    frames_seen: BTreeMap<u64, u64>,
    /// pid → model id of its predictions (the last seen), and whether it published as standby.
    models: BTreeMap<u32, (u64, u32)>,
}

impl Watch {
    fn new(prefix: &str) -> Self {
        let bus = Bus::open_with_prefix("test-watch", prefix).unwrap();
        Self {
            frames: bus.observer(&topics::FRAMES, 128).unwrap(),
            events: bus.observer(&topics::ACTUATOR_EVENTS, 256).unwrap(),
            predictions: bus.observer(&topics::PREDICTIONS, 128).unwrap(),
            _bus: bus,
            acted: BTreeMap::new(),
            frames_seen: BTreeMap::new(),
            models: BTreeMap::new(),
        }
    }

    fn poll(&mut self) {
        let fs = &mut self.frames_seen;
        self.frames
            .drain(|f| {
                fs.insert(f.index, f.t_frame_ns);
            })
            .unwrap();
        let acted = &mut self.acted;
        self.events
            .drain(|e| {
                if e.kind == actuator_event::ACTED {
                    acted
                        .entry(e.frame_index)
                        .or_default()
                        .push((e.predictor_id, e.status));
                }
            })
            .unwrap();
        let models = &mut self.models;
        self.predictions
            .drain(|p| {
                models.insert((p.predictor_id >> 32) as u32, (p.model_id, p.role));
            })
            .unwrap();
    }

    fn run_for(&mut self, d: Duration) {
        let end = std::time::Instant::now() + d;
        while std::time::Instant::now() < end {
            self.poll();
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn until(&mut self, timeout: Duration, mut pred: impl FnMut(&Self) -> bool) -> bool {
        eventually(timeout, || {
            self.poll();
            pred(self).then_some(())
        })
        .is_some()
    }

    /// The frames made from `t_ns` on (all but the last `tail` seen, which may still be on
    /// their way): those without an acted-on prediction, and those acted on more than once.
    fn outage_since(&self, t_ns: u64, tail: usize) -> (Vec<u64>, Vec<u64>, usize) {
        let frames: Vec<u64> = self
            .frames_seen
            .iter()
            .filter(|(_, t)| **t >= t_ns)
            .map(|(k, _)| *k)
            .collect();
        let frames = &frames[..frames.len().saturating_sub(tail)];
        let missing = frames
            .iter()
            .filter(|k| !self.acted.contains_key(k))
            .copied()
            .collect();
        let twice = frames
            .iter()
            .filter(|k| self.acted.get(k).is_some_and(|v| v.len() > 1))
            .copied()
            .collect();
        (missing, twice, frames.len())
    }

    /// Frames from `t_ns` on acted on with a prediction of process `pid`.
    fn acted_from(&self, pid: u32, t_ns: u64) -> usize {
        self.frames_seen
            .iter()
            .filter(|(_, t)| **t >= t_ns)
            .filter(|(k, _)| {
                self.acted
                    .get(k)
                    .is_some_and(|v| v.iter().any(|(id, _)| (*id >> 32) as u32 == pid))
            })
            .count()
    }
}

fn start(dir: &Path, prefix: &str) -> Proc {
    start_pinned(dir, prefix, None)
}

/// With `cpus` = (the predictor's CPU, the standby's CPU): `cpu_affinity` and `[swap]
/// standby_cpu_affinity`.
fn start_pinned(dir: &Path, prefix: &str, cpus: Option<(usize, usize)>) -> Proc {
    let (predict_cpus, standby_cpus) = match cpus {
        Some((a, s)) => (
            format!("cpu_affinity = [{a}]"),
            format!("standby_cpu_affinity = [{s}]\n"),
        ),
        None => (String::new(), String::new()),
    };
    let mut services = pipelines::standard(&["--min-horizon", "12"], &["--source", "sim"]);
    services[1].more = &predict_cpus;
    let p = pipelines::write(
        dir,
        prefix,
        &services,
        &format!(
            "state_dir = \"state\"\n[swap]\nshadow_frames = 100\nstandby = true\n{standby_cpus}"
        ),
    );
    Proc::spawn(
        "exo-supervisor",
        &["--pipeline", &p.display().to_string()],
        prefix,
        &dir.join("supervisor.log"),
    )
}

fn ctl(prefix: &str, args: &[&str]) -> (bool, String) {
    let out = Command::new(bin("exo-ctl"))
        .arg("--prefix")
        .arg(prefix)
        .args(args)
        .env("EXO_BUS_PREFIX", prefix)
        .output()
        .expect("running exo-ctl");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

fn status(prefix: &str) -> serde_json::Value {
    let (ok, text) = ctl(prefix, &["--json", "status"]);
    assert!(ok, "{text}");
    serde_json::from_str::<serde_json::Value>(&text).unwrap()["status"].clone()
}

/// (the predictor service's pid, the ready standby's pid).
fn pids(prefix: &str) -> (Option<u32>, Option<u32>) {
    let st = status(prefix);
    (
        st["services"][1]["pid"].as_u64().map(|p| p as u32),
        st["predictor"]["standby_pid"].as_u64().map(|p| p as u32),
    )
}

fn logs(dir: &Path) -> String {
    format!(
        "supervisor:\n{}\npredict:\n{}\nactuate:\n{}",
        read(&dir.join("supervisor.log")),
        read(&dir.join("logs/predict.log")),
        read(&dir.join("logs/actuate.log"))
    )
}

fn stop_clean(mut sup: Proc, watch: Watch, prefix: &str, dir: &Path) {
    drop(watch);
    sup.signal(libc::SIGINT);
    let st = sup.wait_timeout(Duration::from_secs(20));
    assert!(
        st.is_some_and(|s| s.success()),
        "supervisor: {st:?}\n{}",
        read(&dir.join("supervisor.log"))
    );
    assert_bus_clean(prefix, Duration::from_secs(5));
}

/// Starts the pipeline and waits until the actuator acts and the standby is ready and
/// publishing; returns (active pid, standby pid).
fn walking_with_a_standby(w: &mut Watch, prefix: &str, dir: &Path) -> (u32, u32) {
    assert!(
        w.until(Duration::from_secs(40), |w| w.acted.len() >= 150),
        "no acted-on predictions\n{}",
        logs(dir)
    );
    let got = eventually(Duration::from_secs(30), || match pids(prefix) {
        (Some(a), Some(s)) => Some((a, s)),
        _ => None,
    });
    let (active, standby) = got.unwrap_or_else(|| panic!("no standby came up\n{}", logs(dir)));
    assert!(
        w.until(Duration::from_secs(10), |w| w
            .models
            .get(&standby)
            .is_some_and(|(_, r)| *r == role::STANDBY)),
        "the standby publishes no standby predictions\n{}",
        logs(dir)
    );
    // Walk on a little with both.
    w.run_for(Duration::from_secs(1));
    (active, standby)
}

fn kill9(pid: u32) -> u64 {
    let t = clock::now_ns();
    // SAFETY: kill(2) on a pid the supervisor reported as its child.
    unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    t
}

/// The CPUs a process may run on (`Cpus_allowed_list` of /proc/PID/status), e.g. "1".
fn cpus_of(pid: u32) -> String {
    read(Path::new(&format!("/proc/{pid}/status")))
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .map(|v| v.trim().to_string())
        .unwrap_or_default()
}

/// With two CPUs the predictor is pinned to CPU 0 and its standby to CPU 1
/// (`standby_cpu_affinity`), and the CPUs are checked before the kill and after the promotion.
#[test]
fn kill_9_of_the_active_predictor_mid_walk_costs_at_most_one_frame() {
    let dir = temp_dir("standby-kill");
    let prefix = unique_prefix();
    let mut w = Watch::new(&prefix);
    let pinned = std::thread::available_parallelism().is_ok_and(|n| n.get() >= 2);
    if !pinned {
        eprintln!("one CPU: the standby's CPUs are not checked");
    }
    let sup = start_pinned(&dir, &prefix, pinned.then_some((0, 1)));
    let (active, standby) = walking_with_a_standby(&mut w, &prefix, &dir);
    if pinned {
        assert_eq!(cpus_of(active), "0", "the active predictor's CPUs");
        assert_eq!(
            cpus_of(standby),
            "1",
            "the standby's CPUs (standby_cpu_affinity)"
        );
    }

    // Frames from a little before the kill on.
    let t_kill = kill9(active);
    let t_from = t_kill - 300_000_000;
    w.run_for(Duration::from_secs(3));

    let (missing, twice, n) = w.outage_since(t_from, 10);
    assert!(
        n >= 250,
        "only {n} frames seen after the kill\n{}",
        logs(&dir)
    );
    assert!(
        missing.len() <= 1,
        "{} of {n} frames without an acted-on prediction around the kill: {missing:?}\n{}",
        missing.len(),
        logs(&dir)
    );
    assert!(twice.is_empty(), "frames acted on twice: {twice:?}");
    // The standby's predictions were acted on (first as standby, then promoted).
    assert!(
        w.acted_from(standby, t_kill) >= 200,
        "the standby pid {standby} was not acted on after the kill\n{}",
        logs(&dir)
    );
    // Which path carried the first frames: the actuator's own takeover (the standby's
    // prediction of a frame the active one missed, `ACTED_STANDBY`) or the supervisor's
    // promotion. Since the supervisor reaps on SIGCHLD it often promotes the standby before the
    // next frame is due, and then no frame needs the takeover; either way the frames above
    // were covered. The takeover rule itself is unit-tested in `exo_actuate::scheduler`
    // (`the_standby_takes_over_one_frame_period_after_the_active_one_missed_a_frame`).
    let taken = w
        .acted
        .values()
        .flatten()
        .filter(|(id, st)| (*id >> 32) as u32 == standby && st & ACTED_STANDBY != 0)
        .count();
    eprintln!("frames taken from the standby before its promotion: {taken}");
    // Promoted: the service's process is the old standby; a new standby comes up.
    let st = status(&prefix);
    assert_eq!(
        st["services"][1]["pid"].as_u64(),
        Some(u64::from(standby)),
        "{st}"
    );
    assert_eq!(st["predictor"]["takeovers"], 1, "{st}");
    let new_standby = eventually(Duration::from_secs(20), || {
        pids(&prefix).1.filter(|&p| p != standby && p != active)
    });
    let Some(new_standby) = new_standby else {
        panic!("no new standby\n{}", logs(&dir));
    };
    if pinned {
        // The promoted standby stays where it ran; the new standby takes the other CPU, so the
        // two never share a core.
        assert_eq!(cpus_of(standby), "1", "the promoted standby's CPUs");
        assert_eq!(cpus_of(new_standby), "0", "the new standby's CPUs");
    }
    stop_clean(sup, w, &prefix, &dir);
}

#[test]
fn a_standby_that_dies_leaves_the_active_predictor_alone_and_a_new_one_comes_up() {
    let dir = temp_dir("standby-dies");
    let prefix = unique_prefix();
    let mut w = Watch::new(&prefix);
    let sup = start(&dir, &prefix);
    let (active, standby) = walking_with_a_standby(&mut w, &prefix, &dir);

    let t_kill = kill9(standby);
    w.run_for(Duration::from_secs(2));
    let (missing, twice, n) = w.outage_since(t_kill - 300_000_000, 10);
    assert!(n >= 150, "only {n} frames seen\n{}", logs(&dir));
    assert!(
        missing.is_empty(),
        "frames without an acted-on prediction after the standby died: {missing:?}\n{}",
        logs(&dir)
    );
    assert!(twice.is_empty(), "frames acted on twice: {twice:?}");
    // Every frame from the active one, none from the standby.
    assert!(w.acted_from(active, t_kill) >= n.saturating_sub(30));
    assert_eq!(w.acted_from(standby, t_kill), 0);
    let new_standby = eventually(Duration::from_secs(20), || {
        pids(&prefix).1.filter(|&p| p != standby)
    })
    .unwrap_or_else(|| panic!("no new standby\n{}", logs(&dir)));
    let st = status(&prefix);
    assert_eq!(
        st["services"][1]["pid"].as_u64(),
        Some(u64::from(active)),
        "{st}"
    );
    assert_eq!(st["predictor"]["takeovers"], 0, "{st}");
    assert_ne!(new_standby, active);
    stop_clean(sup, w, &prefix, &dir);
}

#[test]
fn a_swap_with_a_standby_present_hands_over_and_the_standby_follows_the_new_model() {
    let dir = temp_dir("standby-swap");
    let prefix = unique_prefix();
    let mut w = Watch::new(&prefix);
    let sup = start(&dir, &prefix);
    let (old_active, old_standby) = walking_with_a_standby(&mut w, &prefix, &dir);
    let old_model = w.models[&old_active].0;

    let alt = fixture("models/alt-n10-s15.safetensors");
    let (ok, text) = ctl(
        &prefix,
        &["--json", "swap", &alt.display().to_string(), "--wait"],
    );
    assert!(ok, "swap failed: {text}\n{}", logs(&dir));
    let report: serde_json::Value =
        serde_json::from_str(&text[text.rfind("\n{").map_or(0, |i| i + 1)..]).unwrap();
    assert_eq!(report["phase"], "done", "{report}");
    let from = report["from_frame"].as_u64().unwrap();
    w.run_for(Duration::from_secs(2));

    // Exactly one acted-on prediction per frame around the handover: the old active predictor's
    // never from F on, the candidate's never before F. (A standby's may stand in for a frame
    // its active predictor was more than a frame period late with, as at any time: it is
    // counted, not refused.)
    let (new_active, _) = pids(&prefix);
    let new_active = new_active.unwrap();
    assert_ne!(new_active, old_active);
    assert_ne!(new_active, old_standby);
    let (mut checked, mut from_standby) = (0, 0);
    for k in from - 60..from + 60 {
        if !w.frames_seen.contains_key(&k) {
            continue;
        }
        let by = w.acted.get(&k).cloned().unwrap_or_default();
        assert_eq!(by.len(), 1, "frame {k} (handover at {from}): {by:x?}");
        let pid = (by[0].0 >> 32) as u32;
        if by[0].1 & ACTED_STANDBY != 0 {
            // Taken from a standby (the old one, or the new one started after the swap).
            assert!(
                pid != old_active && pid != new_active,
                "frame {k}: a standby-flagged frame from an active predictor {pid}"
            );
            from_standby += 1;
        } else {
            let expect = if k < from { old_active } else { new_active };
            assert_eq!(
                pid, expect,
                "frame {k}: acted on by pid {pid}, handover at {from}"
            );
        }
        checked += 1;
    }
    assert!(checked >= 100, "only {checked} frames around the handover");
    assert!(
        from_standby <= checked / 4,
        "{from_standby} of {checked} frames around the handover taken from the standby"
    );

    // The old standby ran the old model: it is replaced by one of the new model.
    let new_standby = eventually(Duration::from_secs(20), || {
        pids(&prefix).1.filter(|&p| p != old_standby)
    })
    .unwrap_or_else(|| panic!("no standby after the swap\n{}", logs(&dir)));
    assert!(!processes_on_bus(&prefix).contains(&(old_standby as i32)));
    assert!(
        w.until(Duration::from_secs(10), |w| w
            .models
            .contains_key(&new_standby)),
        "{}",
        logs(&dir)
    );
    let new_model = w.models[&new_active].0;
    assert_ne!(new_model, old_model);
    assert_eq!(w.models[&new_standby], (new_model, role::STANDBY));

    // And it still takes over.
    w.run_for(Duration::from_secs(1));
    let t_kill = kill9(new_active);
    w.run_for(Duration::from_secs(3));
    let (missing, twice, _) = w.outage_since(t_kill - 300_000_000, 10);
    assert!(
        missing.len() <= 1 && twice.is_empty(),
        "after the swap, kill -9 of the active: missing {missing:?}, twice {twice:?}\n{}",
        logs(&dir)
    );
    assert_eq!(pids(&prefix).0, Some(new_standby));
    stop_clean(sup, w, &prefix, &dir);
}
