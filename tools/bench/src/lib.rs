//! `exo-bench`: what the controller costs on this machine, measured with the real code paths
//! and set against baselines in the same run.
//!
//! * [`hop`]: one hop between two processes over iceoryx2 exactly as the services use it
//!   (publish + notify, blocking listener wait), against a Unix domain socket and an
//!   in-process `std::sync::mpsc` channel, at 100 Hz and in bursts;
//! * [`chain`]: the whole software chain with the real `exo-resample`, `exo-predict` and
//!   `exo-actuate` (emulated board) under the supervisor, fed with raw samples at full rate,
//!   hop by hop from the stamps in the messages, plus the CPU time of each service; with and
//!   without the supervisor's real-time knobs (`realtime_priority`, `cpu_affinity`);
//! * [`table1`]: the paper's Table 1 (computation time against n) on this machine.
//!
//! Every measurement is repeated and the median over the runs is reported ([`stats`]): this
//! kind of machine (2 noisy vCPUs) gives very different tails from one run to the next. The
//! targets (prediction compute for n = 20 below 20 µs, software chain p99 below 200 µs, all
//! services below 10 % of one core) are reported as pass/miss, never asserted.
//! `docs/performance.md` has the results and how to reproduce them.

pub mod chain;
pub mod error;
pub mod hop;
pub mod report;
pub mod stats;
pub mod sys;
pub mod table1;

pub use error::BenchError;
