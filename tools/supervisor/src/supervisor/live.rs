//! The supervisor's live operations: the control socket's requests (status, swap, rollback,
//! e-stop, restart) and the swap state machine (see [`crate::swap`]).

use std::time::Duration;

use exo_shared::clock;

use super::{Phase, Supervisor, SupervisorEvent, since};
use crate::control::{
    PredictorReport, Request, Response, Server, ServiceReport, StatusReport, SwapReport,
};
use crate::error::SupervisorError;
use crate::pipeline::Pipeline;
use crate::process::{self, Proc, ReadyCheck, SpawnRequest};
use crate::swap::{
    AgreementMeter, ControlPlane, ModelChoice, SwapPhase, args_with, finished, from_pid,
    model_name, model_of, old_caught_up, took_over,
};

/// How long after the candidate's takeover the old predictor may take to publish its last
/// active frame before it is stopped anyway.
const OLD_CATCH_UP_MS: u64 = 1_000;

/// Lines of the candidate's log quoted when it is refused.
const REFUSAL_LINES: usize = 6;

/// The control socket, the supervisor's bus node and the swap in progress.
pub(crate) struct Live {
    plane: ControlPlane,
    server: Server,
    swap: Option<SwapRun>,
    last_swap: Option<SwapReport>,
    /// Models active before, most recent last.
    previous: Vec<ModelChoice>,
    swaps: u32,
    rollbacks: u32,
}

struct SwapRun {
    slot: usize,
    model: ModelChoice,
    proc: Proc,
    phase: SwapPhase,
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
}

impl Live {
    pub(crate) fn open(pipeline: &Pipeline) -> Result<Self, SupervisorError> {
        let plane = ControlPlane::open(&pipeline.bus_prefix)?;
        let server =
            Server::bind(&pipeline.control_socket).map_err(|e| SupervisorError::Control {
                detail: e.to_string(),
            })?;
        Ok(Self {
            plane,
            server,
            swap: None,
            last_swap: None,
            previous: Vec::new(),
            swaps: 0,
            rollbacks: 0,
        })
    }

    pub(crate) fn has_candidate(&self) -> bool {
        self.swap.is_some()
    }

    /// Stops a candidate that is still running (supervisor stop).
    pub(crate) fn stop_candidate(&mut self, grace: Duration) {
        if let Some(mut run) = self.swap.take() {
            let _ = run.proc.stop(grace);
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
                swap: live
                    .swap
                    .as_ref()
                    .map(|r| self.run_report(r))
                    .or_else(|| live.last_swap.clone()),
            })
        });
        StatusReport {
            uptime_s: self.uptime().as_secs_f64(),
            bus_prefix: self.pipeline.bus_prefix.clone(),
            services,
            estop: live.is_some_and(|l| l.plane.state().estop != 0),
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

    /// One pass of the live side: requests (waiting up to `timeout` for the first), the bus,
    /// the swap.
    pub(super) fn poll_live(&mut self, timeout: Duration, events: &mut Vec<SupervisorEvent>) {
        if self.live.is_none() {
            if !timeout.is_zero() {
                std::thread::sleep(timeout);
            }
            return;
        }
        let mut wait = timeout;
        loop {
            let next = self.live.as_ref().and_then(|l| l.server.next(wait));
            let Some(pending) = next else { break };
            wait = Duration::ZERO;
            let response = self.handle_into(&pending.request, events);
            pending.reply(response);
        }
        self.pump(events);
        self.advance_swap(events);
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

    fn set_estop(&mut self, on: bool, events: &mut Vec<SupervisorEvent>) -> Response {
        let Some(live) = self.live.as_mut() else {
            return Response::error("no control plane");
        };
        let was = live.plane.state().estop != 0;
        if let Err(e) = live.plane.set_estop(on) {
            return Response::error(format!("publishing the e-stop failed: {e}"));
        }
        let message = match (on, was) {
            (true, _) => {
                "e-stop latched: the actuator stops the motors and sends no assist until clear-estop"
            }
            (false, true) => "e-stop cleared: the actuator resumes on fresh predictions",
            (false, false) => "e-stop was not latched",
        };
        if on {
            tracing::warn!("{message}");
        } else {
            tracing::info!("{message}");
        }
        events.push(SupervisorEvent::Control {
            message: message.into(),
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
            });
        }
        Response::ok(message)
    }

    /// Reads the bus: frames (the last index) and predictions (agreement, takeover).
    fn pump(&mut self, events: &mut Vec<SupervisorEvent>) {
        let Some(live) = self.live.as_mut() else {
            return;
        };
        let swap = &mut live.swap;
        let r = live.plane.pump(|p| {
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
        });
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
                        let _ = run.proc.stop(self.pipeline.stop_grace);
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
                            let message = format!(
                                "agreement {mae:.1} N MAE over {} frames; pid {pid} active from \
                                 frame {from_frame}",
                                agreement.frames
                            );
                            tracing::info!(service = %name, "{message}");
                            events.push(SupervisorEvent::Swap {
                                service: name,
                                message,
                            });
                        }
                        Some(Err(e)) => {
                            let _ = run.proc.stop(self.pipeline.stop_grace);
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
                    let _ = run.proc.stop(self.pipeline.stop_grace);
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
                    let _ = run.proc.stop(self.pipeline.stop_grace);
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
        let grace = self.pipeline.stop_grace;
        let i = run.slot;
        let old_model = model_of(&self.slots[i].spec.args);
        let old = self.slots[i].proc.take();
        let old_pid = old.as_ref().map(Proc::pid);
        if let Some(mut old) = old {
            match old.stop(grace) {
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
            if run.rollback {
                live.previous.pop();
                live.rollbacks += 1;
            } else {
                live.previous.push(old_model);
                live.swaps += 1;
            }
            live.last_swap = Some(report);
        }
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
        let _ = run.proc.stop(self.pipeline.stop_grace);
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
