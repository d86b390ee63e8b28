//! The actuator stage of the exoskeleton pipeline: predicted swing onsets in, timed assist
//! commands to the motor board out.
//!
//! The paper's controller "detects the assistance timing, then sends a control command `t_dr`
//! before \[it\] so that the motors move exactly on the necessary timing". This crate does that
//! for the predictions published by `exo-predict`, and it is where the system fails safe: a
//! prediction that is stale, late, too frequent, or arrives while the predictions have stopped
//! never turns into torque.
//!
//! * [`protocol`]: the serial framing and messages of the board (spec: `docs/board-protocol.md`),
//!   an allocation-free encoder and a resynchronising incremental decoder;
//! * [`scheduler`]: the pure decision logic (dedup of overlapping predictors, stale / late /
//!   rate-limit drops, send planning, watchdog and safe state, e-stop, shutdown);
//! * [`controller`]: the control step the service drives: the scheduler plus the board's state
//!   (CONFIG, reset, fault), the acknowledged and retried STOP, the keep-alive, the control state
//!   and the e-stop rules, unit-tested without a process;
//! * [`clock_sync`]: the host/board clock offset from TIME round trips (minimum round trip);
//! * [`link`]: the host end of the serial link, a writer for the control thread and a reader
//!   thread that turns the board's frames into `ActuatorEvent`s;
//! * [`emulator`]: a model of the board on a pseudo-terminal, for tests and for running the
//!   pipeline without hardware (`exo-actuate --board emulated`);
//! * [`config`]: the TOML configuration with its validation.
//!
//! The binary `exo-actuate` (`src/main.rs`) wires these to the iceoryx2 bus.
//!
//! # What `exo/actuator-events` carries
//!
//! | kind | made by | `cmd_seq` | `status` | board times |
//! |---|---|---|---|---|
//! | SENT | control thread, at the write (stamped just before it) | command | the command's `flags` (LATE, PROBE…) | — |
//! | ACKED | reader thread | command (0 for STOP) | 0 | board receive time, mapped |
//! | NACK | reader thread | command or 0 | board status code ([`protocol::status`]) | board receive time, mapped |
//! | STARTED | reader thread | command | board response (frame arrival → motor on), µs | motor on, mapped |
//! | DONE | reader thread | command | 0 | motor off, mapped |
//! | STOPPED | control thread, at the write (stamped just before it; every copy) | 0 | [`stop_cause`](exo_shared::payload::stop_cause) | — |
//! | STOP_ACKED | reader thread, on the board's ACK of a STOP | 0 | the STOP's `stop_cause` | board receive time, mapped |
//! | BOARD_RESET | control thread, on a STATUS showing the board unconfigured again | 0 | the STATUS fault bits | — |
//! | BOARD_FAULT | control thread, on a STATUS with a latched fault | 0 | the STATUS fault bits | — |
//! | SAFE_STATE | control thread | 0 | [`scheduler::safe_reason`] | — |
//! | RESUMED | control thread | 0 | the reason of the safe state left | — |
//! | DROPPED | control thread | 0 | `drop_reason` or [`scheduler::extra_drop_reason`] | — |
//!
//! `t_host_ns` is the write time (SENT, STOPPED), the read time of the board's frame (board
//! events) or the decision time (the others); "mapped" means `t_board_host_ns` holds the board
//! time on the host clock (0 before the first clock round trip).

pub mod clock_sync;
pub mod config;
pub mod controller;
pub mod emulator;
pub mod failsafe;
pub mod link;
pub mod live;
pub mod protocol;
pub mod scheduler;

pub use clock_sync::ClockSync;
pub use config::{ActuatorConfig, ConfigError};
pub use controller::{BoardInput, BoardLink, ControlError, Controller, Outputs};
pub use emulator::{Emulator, EmulatorConfig, EmulatorHandle, Faults};
pub use link::{BoardReader, BoardWriter, LinkShared};
pub use protocol::{Decoder, Message};
pub use scheduler::{Action, Scheduler};
