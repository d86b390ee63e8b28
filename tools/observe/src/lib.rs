//! Read-only observers of a running pipeline.
//!
//! The stages stamp CLOCK_MONOTONIC times into every message (`t_in_ns` when the input arrived,
//! `t_pub_ns` when the output was published, sample and frame times). This crate correlates the
//! messages by frame index and command sequence and turns the stamps into the delay chain of the
//! paper, `t_d = t_dm + t_dc + t_dr`, hop by hop ([`Chain`]); it also scores the predictions
//! against the measured force that arrives `s` frames later ([`Accuracy`]).
//!
//! It is fed from observer subscriptions (`Bus::observer`), which can fall behind and lose
//! samples but never slow a control stage. The main job (`exo`), `latency-probe` and the console
//! all use it, so they report the same numbers.

pub mod accuracy;
pub mod chain;
pub mod stats;
pub mod svg;

pub use accuracy::{Accuracy, AccuracyReport, TimingReport};
pub use chain::{Chain, Hop};
pub use stats::Samples;
