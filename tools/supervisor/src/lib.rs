//! The supervisor of the exoskeleton pipeline.
//!
//! It runs the processes of the controller (`acquire` → `resample` → `predict` → `actuate`)
//! from a TOML [`Pipeline`] file:
//!
//! * **start** – in file order; each service gets `EXO_BUS_PREFIX` and, unless `ready =
//!   false`, a readiness pipe in `EXO_READY_FD` (see `exo_shared::ready`). The next service
//!   starts only after the previous one wrote `ready <pid>`; a service that exits first or is
//!   not ready within `ready_timeout_ms` fails the start with an error that names it and shows
//!   the tail of its log;
//! * **watch** – [`Supervisor::poll`] reaps every exited child (a zombie would keep its
//!   iceoryx2 node alive), applies the restart policy (`never` / `on-failure` / `always`) with
//!   a doubling backoff and a budget of `max_restarts` per `restart_window_s`, and cleans the
//!   dead iceoryx2 nodes of the bus before a replacement starts;
//! * **stop** – in reverse start order: SIGTERM to the service's process group, `stop_grace_ms`
//!   to exit, then SIGKILL; reap; clean dead nodes. Dropping a [`Supervisor`] does the same.
//!
//! * **tune** – per service, optionally: SCHED_FIFO priority, CPU affinity and the memory-lock
//!   limit, applied between fork and exec ([`tuning`]); a knob the kernel refuses is reported
//!   ([`SupervisorEvent::TuningNotApplied`]) and the service runs without it.
//!
//! * **operate** – the supervisor answers a control socket ([`control`]: `exo-ctl`, the
//!   console): status, e-stop, restart, and the **live predictor swap** ([`swap`]): a shadow
//!   predictor with the new model, its agreement with the active one, a handover at an
//!   announced frame so that every frame has exactly one active prediction, rollback. It is
//!   on the bus for that: it publishes the control state (`exo/control`) and observes frames
//!   and predictions.
//!
//! Children run in their own process groups, so a terminal Ctrl-C reaches only the
//! supervisor, which then stops them in its order; and they get `PR_SET_PDEATHSIG = SIGTERM`,
//! so a SIGKILLed supervisor leaves no orphans. Linux delivers that signal when the spawning
//! *thread* ends, so drive a [`Supervisor`] from one long-lived thread.
//!
//! Each service's stdout and stderr are appended to `<log_dir>/<name>.log`, with a line
//! `=== start #N pid P at <monotonic s> ===` before each start and a supervisor line after each
//! exit or stop. The supervisor's own messages go through `tracing`.
//!
//! ```no_run
//! use exo_supervisor::{Pipeline, Supervisor};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let pipeline = Pipeline::from_file("configs/pipeline.toml")?;
//! let mut sup = Supervisor::start(pipeline)?;
//! for _ in 0..100 {
//!     for event in sup.poll()? {
//!         println!("{event}");
//!     }
//!     std::thread::sleep(std::time::Duration::from_millis(50));
//! }
//! let report = sup.stop()?;
//! # let _ = report; Ok(()) }
//! ```

pub mod childwatch;
pub mod control;
pub mod error;
mod fd;
pub mod nodes;
pub mod pipeline;
pub mod process;
pub mod restart;
pub mod state;
pub mod supervisor;
pub mod swap;
pub mod tuning;

pub use error::{Location, PipelineError, SupervisorError};
pub use nodes::{NodeSweep, clean_dead_nodes};
pub use pipeline::{Pipeline, RestartPolicy, ServiceSpec};
pub use process::StopHow;
pub use supervisor::{
    ServiceState, ServiceStatus, StopReport, StoppedService, Supervisor, SupervisorEvent,
};
pub use tuning::{Knob, Tuning, TuningFailure};

/// One line summarising every service, e.g. `actuate running pid 12 | predict backoff in 0.4 s
/// (2 restarts)`.
pub fn status_line(statuses: &[ServiceStatus]) -> String {
    statuses
        .iter()
        .map(|s| s.to_string())
        .collect::<Vec<_>>()
        .join(" | ")
}
