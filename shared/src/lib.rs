//! Common types of the exoskeleton controller.
//!
//! This crate is the single place that defines what travels between the processes of the
//! pipeline (`acquire` → `resample` → `predict` → `actuate`) and how they reach each other:
//!
//! * [`payload`]: every `#[repr(C)]` sample struct sent over iceoryx2 shared memory, with
//!   versioned type names and compile-time layout checks;
//! * [`topics`]: every service name together with its quality of service, so that the first
//!   process that creates a service and every later one that opens it agree;
//! * [`bus`]: thin wrappers that pair a publish-subscribe service with an event service of the
//!   same name, so consumers block in a WaitSet instead of spinning;
//! * [`clock`]: CLOCK_MONOTONIC nanoseconds, the only host time base of the project;
//! * [`shutdown`] and [`ready`]: SIGINT/SIGTERM handling and the readiness handshake with the
//!   supervisor;
//! * [`runner`]: the one service runner of every stage's `main` (logging, exit code, signals,
//!   readiness, joining the bus, the wait/deadline loop around a library step);
//! * [`raw`]: a raw sample of either stream ([`raw::Raw`]) and the merge/shift helpers of
//!   recorded streams;
//! * [`dataset`]: the on-disk dataset format (100 Hz CSV) read and written by the tools;
//! * [`hash`]: FNV-1a 64 (model ids, data fingerprints, the simulator's trial seeds);
//! * [`access`]: access rights: no file or segment of the pipeline is accessible by other users
//!   (umask, the bus's node counter segment).
//!
//! The paper's general form holds throughout: `m` IMUs with 6 channels each and `k` force cells
//! per foot. Capacities are fixed ([`payload::MAX_IMUS`], [`payload::MAX_CELLS`]); the counts in
//! use travel in the payload.

pub mod access;
pub mod bus;
pub mod clock;
pub mod dataset;
pub mod hash;
pub mod logging;
pub mod payload;
pub mod pty;
pub mod raw;
pub mod ready;
pub mod recording;
pub mod runner;
pub mod shutdown;
pub mod topics;

pub use payload::*;
