//! The hot standby predictor (`[swap] standby = true`): a second process of the predictor
//! service with the same model and `--role standby`, warm on the same frames.
//!
//! * **Who decides the takeover of a frame: the actuator.** It acts on a standby prediction
//!   only when the active prediction of that frame has not come one frame period after the
//!   standby's (or when the standby's next frame comes first), and then follows the standby at
//!   once; every frame still goes through its first-one-per-frame rule, so no frame is acted on
//!   twice, whatever the predictors do. That costs at most one frame period on the first frame
//!   and needs no message from here.
//! * **The supervisor makes it official:** when the active process ends (reaped) and the
//!   standby is warm, the standby becomes the service's process and is announced active from
//!   the next frame (the handover fields of the control state, as in a swap); it never waits for
//!   a restart. Then a new standby is started (the crashed active's restart becomes the new
//!   standby), after the service's restart delay. An active process that is alive but stopped
//!   publishing (the standby is [`HANG_FRAMES`] frames ahead of it) is killed, which leads to
//!   the same promotion.
//! * **A standby that dies** is restarted after its own backoff; the active is not touched.
//! * **Swaps:** the standby keeps watching during a swap (it covers a crash of the active until
//!   the handover; it is not named in the candidate's handover, so it stays a standby). When
//!   the swap is done it runs the old model: it is stopped and a standby of the new model
//!   started. While a handover is under way a crash of the active is not promoted (the
//!   handover already names the next active); the actuator's fallback covers the frames.

use std::time::Duration;

use exo_shared::clock;
use exo_shared::payload::{Prediction, role};

use super::{Phase, Supervisor, SupervisorEvent, since};
use crate::process::{self, Proc, ReadyCheck, SpawnRequest};
use crate::restart::{Decision, RestartTracker};
use crate::swap::{SwapPhase, args_with, from_pid, model_of};

/// Frames the standby may be ahead of a live active predictor before the active one counts as
/// hung (it stopped publishing) and is killed: 0.5 s, beyond the 30–100 ms stalls a loaded
/// machine gives any process. The actuator has followed the standby since the first missed
/// frame; this only ends the hung process (and so makes the standby the service's process).
pub const HANG_FRAMES: u64 = 50;

/// How long a promotion's handover stays in the control state without the promoted process's
/// active predictions being seen.
const PROMOTION_KEEP: Duration = Duration::from_millis(2_000);

/// The CPUs of a new standby: `standby` (`[swap] standby_cpu_affinity`) unless the active
/// process already runs there (it is a promoted standby), then the service's own `service`;
/// with no standby CPUs named, the service's.
fn standby_cpus(service: &[usize], standby: &[usize], active: &[usize]) -> Vec<usize> {
    if standby.is_empty() || active == standby {
        service.to_vec()
    } else {
        standby.to_vec()
    }
}

/// One standby process.
pub(crate) struct StandbyProc {
    proc: Proc,
    ready: bool,
    /// The newest frame it published a prediction for.
    last_frame: Option<u64>,
}

/// The standby of the predictor service.
pub(crate) struct StandbyRun {
    /// The predictor's slot.
    slot: usize,
    current: Option<StandbyProc>,
    /// When the next standby is to be started (none running), `None`: not now.
    due_ns: Option<u64>,
    /// Backoff and budget of the standby's own failures.
    tracker: RestartTracker,
    /// The active process (pid) and the newest frame it published an active prediction for.
    active_last: Option<(u32, u64)>,
    /// A promotion announced (pid, when) whose active predictions were not seen yet: the
    /// handover stays in the control state meanwhile.
    promotion: Option<(u32, u64)>,
    takeovers: u32,
}

impl StandbyRun {
    pub(crate) fn new(slot: usize, spec: &crate::pipeline::ServiceSpec) -> Self {
        Self {
            slot,
            current: None,
            due_ns: Some(clock::now_ns()),
            tracker: RestartTracker::new(spec),
            active_last: None,
            promotion: None,
            takeovers: 0,
        }
    }

    /// The predictor's slot.
    pub(crate) fn slot(&self) -> usize {
        self.slot
    }

    /// Whether a standby process exists (starting or ready).
    pub(crate) fn has_proc(&self) -> bool {
        self.current.is_some()
    }

    /// The standby's pid once it is ready.
    pub(crate) fn ready_pid(&self) -> Option<u32> {
        self.current
            .as_ref()
            .filter(|c| c.ready)
            .map(|c| c.proc.pid())
    }

    /// Promotions so far.
    pub(crate) fn takeovers(&self) -> u32 {
        self.takeovers
    }

    /// Whether the control state must keep its handover fields (a promotion under way).
    pub(crate) fn keeps_handover(&self) -> bool {
        self.promotion.is_some()
    }

    /// Takes the running standby process out (supervisor stop).
    pub(crate) fn take_proc(&mut self) -> Option<Proc> {
        self.due_ns = None;
        self.current.take().map(|c| c.proc)
    }

    /// One prediction seen on the bus; `active_pid`: the service's process. Returns whether a
    /// promotion's takeover was seen (the handover may be forgotten).
    pub(crate) fn on_prediction(&mut self, p: &Prediction, active_pid: Option<u32>) -> bool {
        if let Some(c) = self.current.as_mut()
            && from_pid(p, c.proc.pid())
        {
            c.last_frame = Some(c.last_frame.map_or(p.frame_index, |l| l.max(p.frame_index)));
        }
        if p.role == role::ACTIVE
            && let Some(pid) = active_pid.filter(|&pid| from_pid(p, pid))
        {
            let last = match self.active_last {
                Some((q, k)) if q == pid => k.max(p.frame_index),
                _ => p.frame_index,
            };
            self.active_last = Some((pid, last));
            if self
                .promotion
                .is_some_and(|(pid, _)| active_pid == Some(pid))
            {
                self.promotion = None;
                return true;
            }
        }
        false
    }
}

impl Supervisor {
    /// The standby's slot, if the pipeline runs one.
    fn standby_slot(&self) -> Option<usize> {
        self.live.as_ref()?.standby.as_ref().map(|s| s.slot)
    }

    /// The service's active process in slot `i` ended: if `i` has a warm standby, it becomes
    /// the service's process, announced active from the next frame, and a new standby is due.
    /// Returns whether it did (then the restart policy is not applied).
    pub(super) fn promote_standby(
        &mut self,
        i: usize,
        old_pid: u32,
        events: &mut Vec<SupervisorEvent>,
    ) -> bool {
        if self.standby_slot() != Some(i) {
            return false;
        }
        let name = self.slots[i].spec.name.clone();
        let Some(live) = self.live.as_mut() else {
            return false;
        };
        if live
            .swap
            .as_ref()
            .is_some_and(|r| matches!(r.phase, SwapPhase::Handover { .. }))
        {
            return false;
        }
        let Some(sb) = live.standby.as_mut() else {
            return false;
        };
        // Only a warm one: ready and publishing.
        if !sb
            .current
            .as_ref()
            .is_some_and(|c| c.ready && c.last_frame.is_some())
        {
            return false;
        }
        let Some(cur) = sb.current.take() else {
            return false;
        };
        let pid = cur.proc.pid();
        // From the next frame: a frame it has processed already keeps its standby role (the
        // actuator took it from the standby if the active one was missing).
        let from_frame = live
            .plane
            .last_frame()
            .max(cur.last_frame)
            .map_or(1, |k| k + 1);
        let announced = live.plane.announce_handover(from_frame, pid);
        sb.takeovers += 1;
        sb.active_last = cur.last_frame.map(|k| (pid, k));
        sb.promotion = Some((pid, clock::now_ns()));
        let now = clock::now_ns();
        let next = match self.slots[i].tracker.on_down(now) {
            Decision::Restart { delay, .. } => Some(now + delay.as_nanos() as u64),
            Decision::GiveUp { in_window } => {
                tracing::error!(
                    service = %name,
                    "{in_window} predictor failures within {} s: no new standby",
                    self.slots[i].spec.restart_window.as_secs()
                );
                None
            }
        };
        sb.due_ns = next;
        let message = match announced {
            Ok(()) => format!(
                "standby pid {pid} promoted: active from frame {from_frame} (pid {old_pid} \
                 ended); a new standby {}",
                next.map_or("is not started (restart budget used up)".to_string(), |t| {
                    format!("starts in {:.3} s", t.saturating_sub(now) as f64 / 1e9)
                })
            ),
            Err(e) => format!(
                "standby pid {pid} promoted, but announcing it failed ({e}): the actuator \
                 follows its standby predictions"
            ),
        };
        tracing::warn!(service = %name, "{message}");
        let after = since(cur.proc.started_ns());
        let slot = &mut self.slots[i];
        process::log_line(&slot.log, &format!("=== standby pid {pid}: {message} ==="));
        slot.proc = Some(cur.proc);
        slot.phase = Phase::Running;
        events.push(SupervisorEvent::Standby {
            service: name.clone(),
            message,
        });
        // The service is up again, with the promoted process.
        events.push(SupervisorEvent::Ready {
            service: name,
            pid,
            after,
        });
        true
    }

    /// After a swap is done: the standby runs the old model; replace it.
    pub(super) fn replace_standby(&mut self, events: &mut Vec<SupervisorEvent>) {
        let old = self
            .live
            .as_mut()
            .and_then(|l| l.standby.as_mut())
            .map(|sb| {
                sb.due_ns = Some(clock::now_ns());
                sb.active_last = None;
                sb.current.take()
            });
        let Some(Some(mut old)) = old else {
            return;
        };
        let pid = old.proc.pid();
        let r = self.stop_proc(&mut old.proc);
        if let Some(i) = self.standby_slot() {
            let message = format!(
                "standby pid {pid} stopped after the swap ({}); one on the new model starts",
                r.map_or_else(|e| e.to_string(), |(s, _)| s.to_string())
            );
            process::log_line(&self.slots[i].log, &format!("=== {message} ==="));
            events.push(SupervisorEvent::Standby {
                service: self.slots[i].spec.name.clone(),
                message,
            });
        }
    }

    /// Slot `i` is being stopped on request: its standby too, and none is started until the
    /// service is started again.
    pub(super) fn stop_standby_of(&mut self, i: usize) {
        if self.standby_slot() != Some(i) {
            return;
        }
        let proc = self
            .live
            .as_mut()
            .and_then(|l| l.standby.as_mut())
            .and_then(StandbyRun::take_proc);
        if let Some(mut p) = proc {
            let pid = p.pid();
            let r = self.stop_proc(&mut p);
            process::log_line(
                &self.slots[i].log,
                &format!(
                    "=== standby pid {pid} stopped with its service ({}) ===",
                    r.map_or_else(|e| e.to_string(), |(s, _)| s.to_string())
                ),
            );
        }
    }

    /// Slot `i` was started again (by request): a standby is due again.
    pub(super) fn standby_due_again(&mut self, i: usize) {
        if self.standby_slot() != Some(i) {
            return;
        }
        if let Some(sb) = self.live.as_mut().and_then(|l| l.standby.as_mut()) {
            sb.tracker.reset();
            if sb.current.is_none() {
                sb.due_ns = Some(clock::now_ns());
            }
        }
    }

    /// One pass over the standby: its exit, its readiness, a start that is due, a hung active
    /// predictor, a promotion's handover that can be forgotten.
    pub(super) fn advance_standby(&mut self, events: &mut Vec<SupervisorEvent>) {
        let Some(i) = self.standby_slot() else {
            return;
        };
        let now = clock::now_ns();
        // A crashed predictor's node holds a publisher port of the predictions until it is
        // cleaned: clean before a standby asks for one.
        let spawn_due = self.live.as_ref().is_some_and(|l| {
            l.swap.is_none()
                && l.standby
                    .as_ref()
                    .is_some_and(|sb| sb.current.is_none() && sb.due_ns.is_some_and(|t| now >= t))
        }) && matches!(self.slots[i].phase, Phase::Running);
        if spawn_due && let Some(e) = self.sweep_nodes() {
            events.push(e);
        }
        let ready_timeout = self.pipeline.ready_timeout;
        let prefix = self.pipeline.bus_prefix.clone();
        let Self {
            live,
            slots,
            pipeline,
            ..
        } = self;
        let standby_cpu_affinity = &pipeline.swap.standby_cpu_affinity;
        let (Some(live), slot) = (live.as_mut(), &mut slots[i]) else {
            return;
        };
        let swapping = live.swap.is_some();
        let Some(sb) = live.standby.as_mut() else {
            return;
        };
        let name = slot.spec.name.clone();
        let log = slot.log.clone();
        let say = |events: &mut Vec<SupervisorEvent>, message: String| {
            tracing::info!(service = %name, "{message}");
            process::log_line(&log, &format!("=== {message} ==="));
            events.push(SupervisorEvent::Standby {
                service: name.clone(),
                message,
            });
        };
        if let Some((_, t)) = sb.promotion
            && now.saturating_sub(t) > PROMOTION_KEEP.as_nanos() as u64
        {
            sb.promotion = None;
            if !swapping {
                live.plane.forget_handover();
            }
        }
        // The standby ended on its own, or is not ready in time.
        let mut down = None;
        if let Some(cur) = sb.current.as_mut() {
            match cur.proc.try_reap() {
                Ok(Some(status)) => down = Some(format!("ended ({status})")),
                Ok(None) if !cur.ready => match cur.proc.check_ready(Duration::ZERO) {
                    Ok(ReadyCheck::Ready { .. }) => {
                        cur.ready = true;
                        let pid = cur.proc.pid();
                        let after = since(cur.proc.started_ns()).as_secs_f64();
                        say(
                            events,
                            format!("standby pid {pid} ready after {after:.3} s"),
                        );
                    }
                    _ if since(cur.proc.started_ns()) > ready_timeout => {
                        let _ = cur.proc.kill();
                        down = Some(format!(
                            "not ready within {} ms, killed",
                            ready_timeout.as_millis()
                        ));
                    }
                    _ => {}
                },
                Ok(None) => {}
                Err(e) => tracing::warn!(service = %name, "waiting for the standby: {e}"),
            }
        }
        if let Some(why) = down
            && let Some(cur) = sb.current.take()
        {
            let pid = cur.proc.pid();
            let next = match sb.tracker.on_down(now) {
                Decision::Restart { delay, .. } => {
                    sb.due_ns = Some(now + delay.as_nanos() as u64);
                    format!("a new one starts in {:.3} s", delay.as_secs_f64())
                }
                Decision::GiveUp { in_window } => {
                    sb.due_ns = None;
                    format!("{in_window} standby failures in the window: no new standby")
                }
            };
            say(
                events,
                format!("standby pid {pid} {why}; the active predictor is not affected; {next}"),
            );
        }
        // A start that is due, once the service's process runs and no swap is under way (a
        // swap's candidate is its own second process).
        if sb.current.is_none()
            && sb.due_ns.is_some_and(|t| now >= t)
            && matches!(slot.phase, Phase::Running)
            && slot.proc.is_some()
            && !swapping
        {
            let mut spec = slot.spec.clone();
            spec.args = args_with(&slot.spec.args, &model_of(&slot.spec.args), Some("standby"));
            spec.tuning.cpu_affinity = standby_cpus(
                &slot.spec.tuning.cpu_affinity,
                standby_cpu_affinity,
                slot.proc.as_ref().map_or(&[], Proc::cpu_affinity),
            );
            match process::spawn(&SpawnRequest {
                spec: &spec,
                program: &slot.program,
                bus_prefix: &prefix,
                log_path: &slot.log,
                start_no: slot.starts + 1,
            }) {
                Ok(proc) => {
                    slot.starts += 1;
                    sb.due_ns = None;
                    let pid = proc.pid();
                    sb.current = Some(StandbyProc {
                        proc,
                        ready: false,
                        last_frame: None,
                    });
                    say(events, format!("standby started as pid {pid}"));
                }
                Err(e) => {
                    let next = match sb.tracker.on_down(now) {
                        Decision::Restart { delay, .. } => {
                            sb.due_ns = Some(now + delay.as_nanos() as u64);
                            format!("again in {:.3} s", delay.as_secs_f64())
                        }
                        Decision::GiveUp { .. } => {
                            sb.due_ns = None;
                            "no more tries".to_string()
                        }
                    };
                    say(events, format!("starting the standby failed: {e}; {next}"));
                }
            }
        }
        // An active process that is alive but stopped publishing: the standby is far ahead of
        // it. Kill it; its reap promotes the standby.
        let active_pid = slot.proc.as_ref().map(Proc::pid);
        let hung = !swapping
            && sb.current.as_ref().is_some_and(|c| {
                c.ready
                    && c.last_frame.is_some_and(|k| {
                        sb.active_last.is_some_and(|(pid, a)| {
                            Some(pid) == active_pid && k > a.saturating_add(HANG_FRAMES)
                        })
                    })
            });
        if hung && let Some(pid) = active_pid {
            tracing::error!(
                service = %name,
                pid,
                "the active predictor published nothing for {HANG_FRAMES} frames while its \
                 standby did: killing it (the standby takes over)"
            );
            let _ = nix_kill(pid);
            sb.active_last = None;
        }
    }
}

/// SIGKILL to `pid` (reaped by the next poll, which promotes the standby).
fn nix_kill(pid: u32) -> std::io::Result<()> {
    // SAFETY: kill(2) on a child we have not reaped yet (its pid cannot be reused).
    if unsafe { libc::kill(pid as i32, libc::SIGKILL) } == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

#[cfg(test)]
mod tests {
    use super::standby_cpus;

    #[test]
    fn a_new_standby_never_shares_the_active_predictors_cpus() {
        // No standby CPUs: the service's, whoever is active.
        assert_eq!(standby_cpus(&[2], &[], &[2]), vec![2]);
        // The active one on the service's CPUs: the standby's.
        assert_eq!(standby_cpus(&[2], &[0], &[2]), vec![0]);
        // A promoted standby is active on the standby's CPUs: the new one takes the service's.
        assert_eq!(standby_cpus(&[2], &[0], &[0]), vec![2]);
        // No active process known (not pinned): the standby's.
        assert_eq!(standby_cpus(&[2], &[0], &[]), vec![0]);
    }
}
