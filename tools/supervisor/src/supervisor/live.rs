//! The supervisor's live operations: the control socket's requests (status, swap, rollback,
//! e-stop, restart) and the swap state machine (see [`crate::swap`]).

use std::collections::VecDeque;
use std::time::Duration;

use exo_shared::clock;
use exo_shared::payload::{ActuatorEvent, actuator_event};

use super::standby::StandbyRun;
use super::{Phase, Supervisor, SupervisorEvent, since};
use crate::childwatch::ChildWatch;
use crate::control::{
    Pending, PredictorReport, Request, Response, Server, ServiceReport, StatusReport, SwapReport,
};
use crate::error::SupervisorError;
use crate::pipeline::Pipeline;
use crate::process::{self, Proc, ReadyCheck, SpawnRequest};
use crate::state::LatchFile;
use crate::swap::{
    AgreementMeter, ControlPlane, ModelChoice, SwapPhase, args_with, finished, from_pid,
    model_name, model_of, old_caught_up, took_over,
};

/// How long after the candidate's takeover the old predictor may take to publish its last
/// active frame before it is stopped anyway.
const OLD_CATCH_UP_MS: u64 = 1_000;

/// Lines of the candidate's log quoted when it is refused.
const REFUSAL_LINES: usize = 6;

/// How long an `estop` on the control socket waits for the actuator's STOPPED and then the
/// board's STOP_ACKED before it answers "motors NOT confirmed zeroed" (the e-stop is latched
/// either way).
pub const ESTOP_CONFIRM_TIMEOUT: Duration = Duration::from_millis(1000);

/// An e-stop whose answer waits for the motors' confirmation.
struct EstopWait {
    pending: Pending,
    /// When the e-stop was published.
    t_pub_ns: u64,
    deadline_ns: u64,
    /// The actuator's STOPPED (write time) after `t_pub_ns`.
    stopped_ns: Option<u64>,
    /// The board's STOP_ACKED after the STOPPED.
    acked_ns: Option<u64>,
    /// What the request's answer says besides the confirmation (a persistence warning).
    note: String,
}

/// The control socket, the supervisor's bus node and the swap in progress.
pub(crate) struct Live {
    pub(super) plane: ControlPlane,
    server: Server,
    /// Ends the server's wait when a child exits (`None`: its thread could not start; the poll
    /// still reaps).
    _child_watch: Option<ChildWatch>,
    /// The e-stop latch on disk.
    latch: LatchFile,
    /// Why the e-stop is latched (for the status).
    estop_reason: Option<String>,
    /// Requests that came while the supervisor was busy (restarting or stopping a service),
    /// in arrival order: carried out once it is free, unless their client gave up.
    deferred: VecDeque<Pending>,
    estop_waits: Vec<EstopWait>,
    pub(super) swap: Option<SwapRun>,
    /// The hot standby predictor (`[swap] standby = true`).
    pub(super) standby: Option<StandbyRun>,
    last_swap: Option<SwapReport>,
    /// Models active before, most recent last.
    previous: Vec<ModelChoice>,
    swaps: u32,
    rollbacks: u32,
}

pub(super) struct SwapRun {
    slot: usize,
    model: ModelChoice,
    proc: Proc,
    pub(super) phase: SwapPhase,
    meter: AgreementMeter,
    shadow_frames: u32,
    force: bool,
    rollback: bool,
    started_ns: u64,
    /// The candidate's active predictions past the handover frame were seen.
    taken_over: bool,
    /// When [`Self::taken_over`] was first seen.
    taken_over_ns: Option<u64>,
    /// The old predictor's prediction of the frame before the handover (or later) was seen.
    old_caught_up: bool,
    /// When the shadow comparison had its frames (the wait for the candidate's mounting
    /// check, `swap.trust_wait_ms`, counts from here).
    compared_ns: Option<u64>,
}

impl Live {
    /// Binds the control socket (refused if another supervisor answers on it), restores the
    /// e-stop latch from the state directory, publishes the first control state (before any
    /// service starts) and records that a supervisor runs (so that a crash is known at the
    /// next start).
    pub(crate) fn open(pipeline: &Pipeline) -> Result<Self, SupervisorError> {
        let server =
            Server::bind(&pipeline.control_socket).map_err(|e| SupervisorError::Control {
                detail: e.to_string(),
            })?;
        let child_watch = ChildWatch::start(server.waker())
            .map_err(|e| {
                tracing::warn!(
                    "cannot watch SIGCHLD ({e}): exited services are noticed at the next poll"
                )
            })
            .ok();
        let (latch, restored) = LatchFile::open(&pipeline.state_dir, &pipeline.bus_prefix)
            .map_err(|e| SupervisorError::Control {
                detail: e.to_string(),
            })?;
        if let Some(why) = &restored.reason {
            tracing::warn!("starting with the e-stop LATCHED: {why}");
        }
        let plane = ControlPlane::open(&pipeline.bus_prefix, restored.estop)?;
        latch
            .record(restored.estop, restored.reason.as_deref(), true)
            .map_err(|e| SupervisorError::Control {
                detail: format!(
                    "{e}: the supervisor cannot keep the e-stop across a crash, so it does not \
                     start (name a writable directory in [supervisor] state_dir or --state-dir)"
                ),
            })?;
        Ok(Self {
            plane,
            server,
            _child_watch: child_watch,
            latch,
            estop_reason: restored.reason,
            deferred: VecDeque::new(),
            estop_waits: Vec::new(),
            swap: None,
            standby: None,
            last_swap: None,
            previous: Vec::new(),
            swaps: 0,
            rollbacks: 0,
        })
    }

    pub(crate) fn has_candidate(&self) -> bool {
        self.swap.is_some()
    }

    /// Whether a standby process exists (starting or ready).
    pub(crate) fn has_standby(&self) -> bool {
        self.standby.as_ref().is_some_and(StandbyRun::has_proc)
    }

    /// Takes the standby process that is still running (supervisor stop).
    pub(crate) fn take_standby(&mut self) -> Option<crate::process::Proc> {
        self.standby.as_mut().and_then(StandbyRun::take_proc)
    }

    /// Takes the candidate that is still running (supervisor stop).
    pub(crate) fn take_candidate(&mut self) -> Option<crate::process::Proc> {
        self.swap.take().map(|r| r.proc)
    }

    /// The supervisor stops: answers the e-stops still waiting, refuses what was deferred, and
    /// records the stop — clean unless `clean` is false (a panic) — with the latch.
    pub(crate) fn close(&mut self, clean: bool) {
        for w in self.estop_waits.drain(..) {
            let r = Response::ok(format!(
                "e-stop latched; motors NOT confirmed zeroed: the supervisor is stopping{}",
                w.note
            ));
            w.pending.reply(Response {
                motors_zeroed: Some(false),
                ..r
            });
        }
        for p in self.deferred.drain(..) {
            if p.claim() {
                let name = p.request.name();
                p.reply(Response::error(format!(
                    "the supervisor is stopping: {name} not carried out"
                )));
            }
        }
        let estop = self.plane.state().estop != 0;
        if !clean {
            tracing::error!("the supervisor is stopping on a panic: not recorded as a clean stop");
            return;
        }
        match self
            .latch
            .record_clean_stop(estop, self.estop_reason.as_deref())
        {
            Ok(()) => tracing::info!(
                state = %self.latch.path().display(),
                estop,
                "clean stop recorded"
            ),
            Err(e) => tracing::error!("{e}: the next start will be latched"),
        }
    }
}

impl Supervisor {
    /// The control socket's path.
    pub fn control_socket(&self) -> &std::path::Path {
        &self.pipeline.control_socket
    }

    /// Answers one control request (what the socket's requests come to; also callable in
    /// process, e.g. by a chaos tool that owns the supervisor).
    pub fn handle(&mut self, request: &Request) -> Response {
        let mut events = Vec::new();
        let r = self.handle_into(request, &mut events);
        self.pending.extend(events);
        r
    }

    /// The state `status` reports.
    pub fn status_report(&self) -> StatusReport {
        let services = self
            .status()
            .into_iter()
            .map(|s| ServiceReport {
                state: s.state.as_str().into(),
                pid: s.pid,
                starts: s.starts,
                restarts: s.restarts,
                uptime_s: s.uptime.map(|d| d.as_secs_f64()),
                last_exit: s.last_exit.map(|e| e.to_string()),
                name: s.name,
            })
            .collect();
        let live = self.live.as_ref();
        let predictor = self.pipeline.swap.service.as_ref().and_then(|name| {
            let slot = self.slots.iter().find(|s| &s.spec.name == name)?;
            let live = live?;
            Some(PredictorReport {
                service: name.clone(),
                model: model_name(&model_of(&slot.spec.args)),
                previous: live.previous.iter().map(model_name).collect(),
                swaps: live.swaps,
                rollbacks: live.rollbacks,
                standby_pid: live.standby.as_ref().and_then(StandbyRun::ready_pid),
                takeovers: live.standby.as_ref().map_or(0, StandbyRun::takeovers),
                swap: live
                    .swap
                    .as_ref()
                    .map(|r| self.run_report(r))
                    .or_else(|| live.last_swap.clone()),
            })
        });
        let estop = live.is_some_and(|l| l.plane.state().estop != 0);
        StatusReport {
            uptime_s: self.uptime().as_secs_f64(),
            bus_prefix: self.pipeline.bus_prefix.clone(),
            services,
            estop,
            estop_reason: live.and_then(|l| l.estop_reason.clone()).filter(|_| estop),
            predictor,
        }
    }

    fn run_report(&self, r: &SwapRun) -> SwapReport {
        SwapReport {
            phase: r.phase.name().into(),
            model: model_name(&r.model),
            candidate_pid: Some(r.proc.pid()),
            from_frame: match r.phase {
                SwapPhase::Handover { from_frame } => Some(from_frame),
                _ => None,
            },
            agreement: r.meter.report(self.pipeline.swap.gate_mae_n),
            message: format!(
                "{} for {:.1} s; {} of {} frames compared",
                r.phase.name(),
                since(r.started_ns).as_secs_f64(),
                r.meter.frames(),
                r.shadow_frames
            ),
            rollback: r.rollback,
        }
    }

    /// Ends the supervisor's wait early (a child's exit or readiness).
    pub(super) fn waker(&self) -> Option<crate::control::Waker> {
        self.live.as_ref().map(|l| l.server.waker())
    }

    /// One pass of the live side: requests (waiting up to `timeout` for the first), the bus,
    /// the swap, the e-stops waiting for their confirmation.
    pub(super) fn poll_live(&mut self, timeout: Duration, events: &mut Vec<SupervisorEvent>) {
        if self.live.is_none() {
            if !timeout.is_zero() {
                std::thread::sleep(timeout);
            }
            return;
        }
        self.serve(timeout, true, events);
        self.pump(events);
        self.check_estop_waits(events);
        self.advance_swap(events);
        self.advance_standby(events);
    }

    /// What the supervisor does while it is busy in a blocking step (stopping a service,
    /// waiting for one to be ready): answers e-stops and status at once, defers the rest,
    /// reads the bus. Called every few ms by those steps, so that an e-stop never waits more
    /// than one poll behind them.
    pub(super) fn tick(&mut self) {
        if self.live.is_none() {
            return;
        }
        let mut events = Vec::new();
        self.serve(Duration::ZERO, false, &mut events);
        self.pump(&mut events);
        self.check_estop_waits(&mut events);
        self.pending.extend(events);
    }

    /// Publishes the control state again (after a service was spawned or became ready).
    pub(super) fn republish_control(&mut self, why: &str) {
        let Some(live) = self.live.as_mut() else {
            return;
        };
        let keep = live.swap.is_some()
            || live
                .standby
                .as_ref()
                .is_some_and(StandbyRun::keeps_handover);
        match live.plane.republish(keep) {
            Ok(()) => tracing::debug!(
                estop = live.plane.state().estop,
                seq = live.plane.state().seq,
                "control state published ({why})"
            ),
            Err(e) => tracing::warn!("publishing the control state ({why}) failed: {e}"),
        }
    }

    /// Takes requests: the deferred ones first (with `all`), then the socket's, waiting up to
    /// `timeout` for the first. Without `all` (busy), only urgent requests are carried out.
    fn serve(&mut self, timeout: Duration, all: bool, events: &mut Vec<SupervisorEvent>) {
        if all {
            while let Some(p) = self.live.as_mut().and_then(|l| l.deferred.pop_front()) {
                self.dispatch(p, events);
            }
        }
        let mut wait = timeout;
        loop {
            let next = self.live.as_ref().and_then(|l| l.server.next(wait));
            let Some(pending) = next else { break };
            wait = Duration::ZERO;
            if !all && !pending.request.is_urgent() {
                tracing::debug!(cmd = pending.request.name(), "busy: request deferred");
                if let Some(live) = self.live.as_mut() {
                    live.deferred.push_back(pending);
                }
                continue;
            }
            self.dispatch(pending, events);
        }
    }

    /// Carries out one socket request, unless its client gave up.
    fn dispatch(&mut self, pending: Pending, events: &mut Vec<SupervisorEvent>) {
        let name = pending.request.name();
        if !pending.claim() {
            let message =
                format!("{name} request dropped: its client gave up before it was taken up");
            tracing::info!("{message}");
            events.push(SupervisorEvent::Control { message });
            return;
        }
        if pending.request != Request::Estop {
            let r = self.handle_into(&pending.request, events);
            pending.reply(r);
            return;
        }
        let t_pub_ns = clock::now_ns();
        let r = self.set_estop(true, events);
        let Some(live) = self.live.as_mut() else {
            pending.reply(r);
            return;
        };
        // A clear-estop that came before this e-stop must not release it afterwards.
        let mut kept = VecDeque::with_capacity(live.deferred.len());
        for p in live.deferred.drain(..) {
            if p.request == Request::ClearEstop {
                if p.claim() {
                    p.reply(Response::error(
                        "clear-estop dropped: an e-stop came after it while the supervisor was busy",
                    ));
                }
            } else {
                kept.push_back(p);
            }
        }
        live.deferred = kept;
        if !r.ok {
            let status = self.status_report();
            pending.reply(r.with_status(status));
            return;
        }
        let note = r
            .message
            .split_once("; WARNING")
            .map(|(_, w)| format!("; WARNING{w}"))
            .unwrap_or_default();
        live.estop_waits.push(EstopWait {
            pending,
            t_pub_ns,
            deadline_ns: t_pub_ns + ESTOP_CONFIRM_TIMEOUT.as_nanos() as u64,
            stopped_ns: None,
            acked_ns: None,
            note,
        });
    }

    /// Answers the e-stops whose confirmation came, or whose deadline passed.
    fn check_estop_waits(&mut self, events: &mut Vec<SupervisorEvent>) {
        let Some(live) = self.live.as_mut() else {
            return;
        };
        if live.estop_waits.is_empty() {
            return;
        }
        let now = clock::now_ns();
        let (done, waiting): (Vec<_>, Vec<_>) = live
            .estop_waits
            .drain(..)
            .partition(|w| w.acked_ns.is_some() || now >= w.deadline_ns);
        live.estop_waits = waiting;
        let ms = |a: u64, b: u64| b.saturating_sub(a) as f64 / 1e6;
        for w in done {
            let (zeroed, message) = match (w.stopped_ns, w.acked_ns) {
                (Some(s), Some(a)) => (
                    true,
                    format!(
                        "e-stop latched: motors zeroed (the actuator wrote STOP {:.1} ms and the \
                         board acknowledged it {:.1} ms after the e-stop){}",
                        ms(w.t_pub_ns, s),
                        ms(w.t_pub_ns, a),
                        w.note
                    ),
                ),
                (Some(s), None) => (
                    false,
                    format!(
                        "e-stop latched; motors NOT confirmed zeroed within {} ms: the actuator \
                         wrote STOP {:.1} ms after the e-stop, but the board did not acknowledge \
                         it{}",
                        ESTOP_CONFIRM_TIMEOUT.as_millis(),
                        ms(w.t_pub_ns, s),
                        w.note
                    ),
                ),
                _ => (
                    false,
                    format!(
                        "e-stop latched; motors NOT confirmed zeroed within {} ms: no STOP from \
                         the actuator (is it running?){}",
                        ESTOP_CONFIRM_TIMEOUT.as_millis(),
                        w.note
                    ),
                ),
            };
            if zeroed {
                tracing::info!("{message}");
            } else {
                tracing::error!("{message}");
            }
            events.push(SupervisorEvent::Control {
                message: message.clone(),
            });
            let status = self.status_report();
            w.pending.reply(Response {
                motors_zeroed: Some(zeroed),
                ..Response::ok(message).with_status(status)
            });
        }
    }

    fn handle_into(&mut self, request: &Request, events: &mut Vec<SupervisorEvent>) -> Response {
        let r = match request {
            Request::Status => Response::ok("status"),
            Request::Estop => self.set_estop(true, events),
            Request::ClearEstop => self.set_estop(false, events),
            Request::Swap {
                model,
                force,
                shadow_frames,
            } => self.begin_swap(Some(model.clone()), *force, *shadow_frames, false, events),
            Request::Rollback { force } => {
                let prev = self.live.as_ref().and_then(|l| l.previous.last().cloned());
                match prev {
                    None => Response::error("nothing to roll back to: no swap has been made"),
                    Some(m) => self.begin_swap(m, *force, None, true, events),
                }
            }
            Request::AbortSwap => self.abort_swap("aborted on request", "aborted", events),
            Request::Restart { service } => match self.restart_service(service) {
                Ok(()) => {
                    events.push(SupervisorEvent::Control {
                        message: format!("{service} restarted on request"),
                    });
                    Response::ok(format!("{service} restarted"))
                }
                Err(e) => Response::error(e.to_string()),
            },
        };
        r.with_status(self.status_report())
    }

    /// Latches (published first, then saved) or clears (saved first, then published) the
    /// e-stop: a failure leaves it latched.
    fn set_estop(&mut self, on: bool, events: &mut Vec<SupervisorEvent>) -> Response {
        let uptime = self.uptime().as_secs_f64();
        let Some(live) = self.live.as_mut() else {
            return Response::error("no control plane");
        };
        let keep = live.swap.is_some();
        let was = live.plane.state().estop != 0;
        let message = if on {
            let published = live.plane.set_estop(true, keep);
            let reason = format!(
                "e-stop requested on the control socket at {uptime:.1} s of the supervisor's uptime"
            );
            live.estop_reason = Some(reason.clone());
            let saved = live.latch.record(true, Some(&reason), true);
            if let Err(e) = published {
                return Response::error(format!("publishing the e-stop failed: {e}"));
            }
            let mut m = String::from(
                "e-stop latched: the actuator stops the motors and sends no assist until clear-estop",
            );
            if let Err(e) = saved {
                m.push_str(&format!(
                    "; WARNING: not saved ({e}); a restart after a crash still starts latched"
                ));
            }
            m
        } else {
            if !was {
                return Response::ok("e-stop was not latched");
            }
            if let Err(e) = live.latch.record(false, None, true) {
                return Response::error(format!(
                    "clear-estop refused: the cleared state could not be saved ({e}); the e-stop \
                     stays latched"
                ));
            }
            if let Err(e) = live.plane.set_estop(false, keep) {
                // Not delivered: stay latched, on the bus and on disk.
                let _ = live.plane.set_estop(true, keep);
                let _ = live.latch.record(true, live.estop_reason.as_deref(), true);
                return Response::error(format!(
                    "clear-estop failed: publishing it failed ({e}); the e-stop stays latched"
                ));
            }
            live.estop_reason = None;
            "e-stop cleared: the actuator resumes on fresh predictions".to_string()
        };
        if on {
            tracing::warn!("{message}");
        } else {
            tracing::info!("{message}");
        }
        events.push(SupervisorEvent::Control {
            message: message.clone(),
        });
        Response::ok(message)
    }

    fn begin_swap(
        &mut self,
        model: ModelChoice,
        force: bool,
        shadow_frames: Option<u32>,
        rollback: bool,
        events: &mut Vec<SupervisorEvent>,
    ) -> Response {
        let Some(name) = self.pipeline.swap.service.clone() else {
            return Response::error(
                "this pipeline has no predictor service to swap (name one with [swap] service = …)",
            );
        };
        let Some(live) = self.live.as_ref() else {
            return Response::error("no control plane");
        };
        if let Some(r) = &live.swap {
            return Response::error(format!(
                "a swap to {} is in progress ({}); abort-swap first",
                model_name(&r.model),
                r.phase.name()
            ));
        }
        let Some(i) = self.slots.iter().position(|s| s.spec.name == name) else {
            return Response::error(format!("no service named {name}"));
        };
        let slot = &self.slots[i];
        if !matches!(slot.phase, Phase::Running) || slot.proc.is_none() {
            return Response::error(format!(
                "{name} is not running ({}): swap a running predictor, or restart it",
                self.service_status(&name)
                    .map(|s| s.state.as_str())
                    .unwrap_or("?")
            ));
        }
        let model = match model {
            None => None,
            Some(p) => {
                let p = if p.is_absolute() {
                    p
                } else {
                    slot.spec.cwd.join(p)
                };
                match std::fs::metadata(&p) {
                    Ok(m) if m.is_file() => Some(p),
                    Ok(_) => {
                        return Response::error(format!("model {}: not a file", p.display()));
                    }
                    Err(e) => return Response::error(format!("model {}: {e}", p.display())),
                }
            }
        };
        if model == model_of(&slot.spec.args) && !rollback {
            return Response::error(format!(
                "{} is the active model already",
                model_name(&model)
            ));
        }
        let mut spec = slot.spec.clone();
        spec.args = args_with(&slot.spec.args, &model, Some("shadow"));
        let start_no = slot.starts + 1;
        let proc = match process::spawn(&SpawnRequest {
            spec: &spec,
            program: &slot.program,
            bus_prefix: &self.pipeline.bus_prefix,
            log_path: &slot.log,
            start_no,
        }) {
            Ok(p) => p,
            Err(e) => return Response::error(format!("starting the candidate failed: {e}")),
        };
        self.slots[i].starts = start_no;
        let pid = proc.pid();
        let frames = shadow_frames
            .unwrap_or(self.pipeline.swap.shadow_frames)
            .max(1);
        let what = if rollback { "rollback" } else { "swap" };
        let message = format!(
            "{what} to {} started: candidate pid {pid} in shadow for {frames} frames",
            model_name(&model)
        );
        tracing::info!(service = %name, "{message}");
        events.push(SupervisorEvent::Swap {
            service: name,
            message: message.clone(),
        });
        if let Some(live) = self.live.as_mut() {
            live.swap = Some(SwapRun {
                slot: i,
                model,
                proc,
                phase: SwapPhase::Starting,
                meter: AgreementMeter::new(),
                shadow_frames: frames,
                force,
                rollback,
                started_ns: clock::now_ns(),
                taken_over: false,
                taken_over_ns: None,
                old_caught_up: false,
                compared_ns: None,
            });
        }
        Response::ok(message)
    }

    /// Reads the bus: frames (the last index) and predictions (agreement, takeover).
    fn pump(&mut self, events: &mut Vec<SupervisorEvent>) {
        let active_pid = self
            .live
            .as_ref()
            .and_then(|l| l.standby.as_ref())
            .and_then(|sb| self.slots.get(sb.slot()))
            .and_then(|s| s.proc.as_ref().map(Proc::pid));
        let Some(live) = self.live.as_mut() else {
            return;
        };
        let swap = &mut live.swap;
        let standby = &mut live.standby;
        let mut promoted_seen = false;
        let waits = &mut live.estop_waits;
        let on_event = |e: &ActuatorEvent| {
            for w in waits.iter_mut() {
                match e.kind {
                    actuator_event::STOPPED
                        if w.stopped_ns.is_none() && e.t_host_ns >= w.t_pub_ns =>
                    {
                        w.stopped_ns = Some(e.t_host_ns);
                    }
                    actuator_event::STOP_ACKED
                        if w.acked_ns.is_none()
                            && w.stopped_ns.is_some_and(|s| e.t_host_ns >= s) =>
                    {
                        w.acked_ns = Some(e.t_host_ns);
                    }
                    _ => {}
                }
            }
        };
        let r = live.plane.pump(
            |p| {
                if let Some(sb) = standby.as_mut()
                    && sb.on_prediction(p, active_pid)
                {
                    promoted_seen = true;
                }
                let Some(run) = swap.as_mut() else { return };
                let pid = run.proc.pid();
                match run.phase {
                    SwapPhase::Shadow => {
                        if from_pid(p, pid) {
                            run.meter.candidate(p);
                        } else if p.role == exo_shared::payload::role::ACTIVE {
                            run.meter.active(p);
                        }
                    }
                    SwapPhase::Handover { from_frame } => {
                        if took_over(p, pid, from_frame) && !run.taken_over {
                            run.taken_over = true;
                            run.taken_over_ns = Some(clock::now_ns());
                        }
                        if old_caught_up(p, pid, from_frame) {
                            run.old_caught_up = true;
                        }
                    }
                    SwapPhase::Starting => {}
                }
            },
            on_event,
        );
        // The promoted standby publishes active predictions: later control states need not
        // carry its handover (a swap keeps its own).
        if promoted_seen && live.swap.is_none() {
            live.plane.forget_handover();
        }
        if let Err(e) = r {
            tracing::warn!("control plane: {e}");
            events.push(SupervisorEvent::Control {
                message: format!("bus error: {e}"),
            });
        }
    }

    fn advance_swap(&mut self, events: &mut Vec<SupervisorEvent>) {
        let Some(live) = self.live.as_mut() else {
            return;
        };
        let Some(mut run) = live.swap.take() else {
            return;
        };
        let name = self.slots[run.slot].spec.name.clone();
        let settings = self.pipeline.swap.clone();
        // The candidate ended on its own.
        match run.proc.try_reap() {
            Ok(Some(status)) => {
                let log = &self.slots[run.slot].log;
                process::log_line(
                    log,
                    &format!(
                        "=== exit #{} pid {} (swap candidate): {status} ===",
                        run.proc.start_no(),
                        run.proc.pid()
                    ),
                );
                let (phase, message) = match run.phase {
                    SwapPhase::Starting => (
                        "refused",
                        format!(
                            "{} refused: the candidate exited before it was ready ({status}); the \
                             running predictor stays. Its log says:\n{}",
                            model_name(&run.model),
                            error_lines(log)
                        ),
                    ),
                    SwapPhase::Shadow => (
                        "failed",
                        format!(
                            "the candidate exited in shadow ({status}); the running predictor stays"
                        ),
                    ),
                    SwapPhase::Handover { .. } => {
                        let back = self.hand_back(&name);
                        (
                            "failed",
                            format!("the candidate exited during the handover ({status}); {back}"),
                        )
                    }
                };
                self.finish(run, phase, message, events);
                return;
            }
            Ok(None) => {}
            Err(e) => tracing::warn!(service = %name, "waiting for the swap candidate: {e}"),
        }
        let elapsed = since(run.started_ns);
        match run.phase {
            SwapPhase::Starting => match run.proc.check_ready(Duration::ZERO) {
                Ok(ReadyCheck::Ready { .. }) => {
                    run.phase = SwapPhase::Shadow;
                    let message = format!(
                        "candidate pid {} ready after {:.3} s; comparing in shadow",
                        run.proc.pid(),
                        elapsed.as_secs_f64()
                    );
                    tracing::info!(service = %name, "{message}");
                    events.push(SupervisorEvent::Swap {
                        service: name,
                        message,
                    });
                }
                _ if elapsed > self.pipeline.ready_timeout => {
                    let _ = run.proc.kill();
                    let message = format!(
                        "{} refused: the candidate was not ready within {} ms; the running \
                         predictor stays",
                        model_name(&run.model),
                        self.pipeline.ready_timeout.as_millis()
                    );
                    self.finish(run, "refused", message, events);
                    return;
                }
                _ => {}
            },
            SwapPhase::Shadow => {
                if run.meter.frames() >= u64::from(run.shadow_frames) {
                    let agreement = run.meter.report(settings.gate_mae_n);
                    let mae = agreement.mae_n.unwrap_or(f64::INFINITY);
                    if mae > settings.gate_mae_n && !run.force {
                        let _ = self.stop_proc(&mut run.proc);
                        let message = format!(
                            "{} refused: it disagrees with the active predictor by {mae:.1} N MAE \
                             over {} frames (gate {:.1} N; --force swaps anyway); the running \
                             predictor stays",
                            model_name(&run.model),
                            agreement.frames,
                            settings.gate_mae_n
                        );
                        self.finish(run, "refused", message, events);
                        return;
                    }
                    // A candidate that joined mid-walk holds its predictions until the swing
                    // confirms each IMU: while the old model still assists, hand over only
                    // once it trusts them too, or after `trust_wait`.
                    let now = clock::now_ns();
                    let first_compared = run.compared_ns.is_none();
                    let waited = since(*run.compared_ns.get_or_insert(now));
                    let held = run.meter.candidate_held();
                    if held && waited < settings.trust_wait {
                        if first_compared {
                            let message = format!(
                                "the candidate's mounting check holds its predictions (it \
                                 confirms the IMUs on the swing); the active predictor keeps \
                                 assisting, handover when it trusts them or in {:.1} s",
                                settings.trust_wait.as_secs_f64()
                            );
                            tracing::info!(service = %name, "{message}");
                            events.push(SupervisorEvent::Swap {
                                service: name,
                                message,
                            });
                        }
                        self.put_back(run);
                        return;
                    }
                    let Some(last) = self.live.as_ref().and_then(|l| l.plane.last_frame()) else {
                        self.put_back(run);
                        return;
                    };
                    let from_frame = last + u64::from(settings.handover_margin_frames);
                    let pid = run.proc.pid();
                    let announced = self
                        .live
                        .as_mut()
                        .map(|l| l.plane.announce_handover(from_frame, pid));
                    match announced {
                        Some(Ok(())) => {
                            run.phase = SwapPhase::Handover { from_frame };
                            let waited = if held {
                                format!(
                                    "; its mounting check still holds its predictions after \
                                     {:.1} s (its assists stay held until it trusts the IMUs)",
                                    waited.as_secs_f64()
                                )
                            } else if waited > Duration::from_millis(100) {
                                format!(
                                    "; its mounting check trusted the IMUs after {:.1} s",
                                    waited.as_secs_f64()
                                )
                            } else {
                                String::new()
                            };
                            let message = format!(
                                "agreement {mae:.1} N MAE over {} frames; pid {pid} active from \
                                 frame {from_frame}{waited}",
                                agreement.frames
                            );
                            tracing::info!(service = %name, "{message}");
                            events.push(SupervisorEvent::Swap {
                                service: name,
                                message,
                            });
                        }
                        Some(Err(e)) => {
                            let _ = self.stop_proc(&mut run.proc);
                            self.finish(
                                run,
                                "failed",
                                format!("announcing the handover failed: {e}"),
                                events,
                            );
                            return;
                        }
                        None => {}
                    }
                } else if elapsed > settings.timeout {
                    let _ = self.stop_proc(&mut run.proc);
                    let message = format!(
                        "abandoned: only {} of {} frames compared in {:.1} s (are frames and the \
                         active predictor flowing?); the running predictor stays",
                        run.meter.frames(),
                        run.shadow_frames,
                        elapsed.as_secs_f64()
                    );
                    self.finish(run, "failed", message, events);
                    return;
                }
            }
            SwapPhase::Handover { from_frame } => {
                // Stop the old process only once it has published its last active frame too
                // (it may be a few frames behind the candidate); if it never does (it died or
                // hangs), after OLD_CATCH_UP_MS: a prediction that late would be stale anyway.
                let old_waited = run
                    .taken_over_ns
                    .is_some_and(|t| since(t) > Duration::from_millis(OLD_CATCH_UP_MS));
                if run.taken_over && (run.old_caught_up || old_waited) {
                    if !run.old_caught_up {
                        tracing::warn!(
                            service = %name,
                            "the old predictor published nothing at or after frame {} within \
                             {OLD_CATCH_UP_MS} ms of the takeover; stopping it anyway",
                            from_frame.saturating_sub(1)
                        );
                    }
                    self.complete(run, from_frame, events);
                    return;
                }
                if elapsed > settings.timeout {
                    let back = self.hand_back(&name);
                    let _ = self.stop_proc(&mut run.proc);
                    let message = format!(
                        "abandoned: no active prediction of the candidate from frame \
                         {from_frame} within {:.1} s; {back}",
                        elapsed.as_secs_f64()
                    );
                    self.finish(run, "failed", message, events);
                    return;
                }
            }
        }
        self.put_back(run);
    }

    fn put_back(&mut self, run: SwapRun) {
        if let Some(live) = self.live.as_mut() {
            live.swap = Some(run);
        }
    }

    /// After a failed handover: the service's own process is active again from the next frame
    /// + margin. Returns what was done, for the message.
    fn hand_back(&mut self, name: &str) -> String {
        let pid = self
            .slots
            .iter()
            .find(|s| s.spec.name == name)
            .and_then(|s| s.proc.as_ref().map(Proc::pid));
        let Some(live) = self.live.as_mut() else {
            return "no control plane".into();
        };
        let Some(pid) = pid else {
            return "the old predictor is not running either (its restart policy brings it back, \
                    active)"
                .into();
        };
        let from = live.plane.last_frame().unwrap_or(0)
            + u64::from(self.pipeline.swap.handover_margin_frames);
        match live.plane.announce_handover(from, pid) {
            Ok(()) => format!("handed back to pid {pid} from frame {from}"),
            Err(e) => format!("handing back to pid {pid} failed: {e}"),
        }
    }

    /// The candidate's predictions are active: it replaces the service's process.
    fn complete(&mut self, run: SwapRun, from_frame: u64, events: &mut Vec<SupervisorEvent>) {
        let i = run.slot;
        let old_model = model_of(&self.slots[i].spec.args);
        let old = self.slots[i].proc.take();
        let old_pid = old.as_ref().map(Proc::pid);
        // Stopping the old process blocks, and status is answered meanwhile: it must show this
        // swap as still in progress, not the previous swap's "done" (`exo-ctl swap/rollback
        // --wait` returned on that before the new model was in place: a flaky swap test).
        if let Some(live) = self.live.as_mut() {
            live.last_swap = Some(finished(
                "completing",
                &run.model,
                Some(run.proc.pid()),
                Some(from_frame),
                run.meter.report(self.pipeline.swap.gate_mae_n),
                format!(
                    "active from frame {from_frame}; stopping the old predictor (pid {})",
                    old_pid.map_or("-".into(), |p| p.to_string())
                ),
                run.rollback,
            ));
        }
        if let Some(mut old) = old {
            match self.stop_proc(&mut old) {
                Ok((status, _)) => process::log_line(
                    &self.slots[i].log,
                    &format!(
                        "=== stop #{} pid {}: replaced by a swap ({status}) ===",
                        old.start_no(),
                        old.pid()
                    ),
                ),
                Err(e) => tracing::warn!("stopping the old predictor: {e}"),
            }
        }
        let slot = &mut self.slots[i];
        slot.spec.args = args_with(&slot.spec.args, &run.model, None);
        slot.phase = Phase::Running;
        let pid = run.proc.pid();
        let message = format!(
            "{} {} active from frame {from_frame} (pid {pid}); old pid {} stopped",
            if run.rollback {
                "rolled back:"
            } else {
                "done:"
            },
            model_name(&run.model),
            old_pid.map_or("-".into(), |p| p.to_string())
        );
        tracing::info!(service = %slot.spec.name, "{message}");
        events.push(SupervisorEvent::Swap {
            service: slot.spec.name.clone(),
            message: message.clone(),
        });
        let agreement = run.meter.report(self.pipeline.swap.gate_mae_n);
        let report = finished(
            "done",
            &run.model,
            Some(pid),
            Some(from_frame),
            agreement,
            message,
            run.rollback,
        );
        slot.proc = Some(run.proc);
        if let Some(live) = self.live.as_mut() {
            live.plane.forget_handover();
            if run.rollback {
                live.previous.pop();
                live.rollbacks += 1;
            } else {
                live.previous.push(old_model);
                live.swaps += 1;
            }
            live.last_swap = Some(report);
        }
        // The standby runs the old model: one of the new model replaces it.
        self.replace_standby(events);
    }

    fn finish(
        &mut self,
        run: SwapRun,
        phase: &str,
        message: String,
        events: &mut Vec<SupervisorEvent>,
    ) {
        let name = self.slots[run.slot].spec.name.clone();
        tracing::warn!(service = %name, "{message}");
        events.push(SupervisorEvent::Swap {
            service: name,
            message: message.clone(),
        });
        let from = match run.phase {
            SwapPhase::Handover { from_frame } => Some(from_frame),
            _ => None,
        };
        let report = finished(
            phase,
            &run.model,
            Some(run.proc.pid()),
            from,
            run.meter.report(self.pipeline.swap.gate_mae_n),
            message,
            run.rollback,
        );
        if let Some(live) = self.live.as_mut() {
            live.plane.forget_handover();
            live.last_swap = Some(report);
            live.swap = None;
        }
    }

    fn abort_swap(
        &mut self,
        why: &str,
        phase: &str,
        events: &mut Vec<SupervisorEvent>,
    ) -> Response {
        let Some(mut run) = self.live.as_mut().and_then(|l| l.swap.take()) else {
            return Response::error("no swap in progress");
        };
        let name = self.slots[run.slot].spec.name.clone();
        let back = if matches!(run.phase, SwapPhase::Handover { .. }) {
            format!("; {}", self.hand_back(&name))
        } else {
            String::new()
        };
        let _ = self.stop_proc(&mut run.proc);
        let message = format!("{why}: candidate pid {} stopped{back}", run.proc.pid());
        self.finish(run, phase, message.clone(), events);
        Response::ok(message)
    }
}

/// The lines of a log's tail that carry an error (else the last lines).
fn error_lines(log: &std::path::Path) -> String {
    let tail = process::log_tail(log, 40);
    let errors: Vec<&str> = tail
        .lines()
        .filter(|l| l.contains("ERROR") || l.contains("error") || l.contains("does not fit"))
        .collect();
    let lines: Vec<&str> = if errors.is_empty() {
        tail.lines().rev().take(REFUSAL_LINES).collect::<Vec<_>>()
    } else {
        errors.into_iter().rev().take(REFUSAL_LINES).collect()
    };
    lines.into_iter().rev().collect::<Vec<_>>().join("\n")
}
