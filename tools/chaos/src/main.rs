//! `exo-chaos`: runs the pipeline under replay and, for as long as asked, swaps the predictor
//! live (and rolls it back), kill -9s a stage, the actuator or the supervisor itself, and
//! e-stops the pipeline as an operator would; then reports what the wearer got.
//!
//! The pipeline runs under a real `exo-supervisor` process, driven through its control socket
//! like `exo-ctl`; the motor board is an emulated one that lives in this process (the actuator
//! opens it as a serial device), so its motor log — the motor starts as the board made them —
//! survives every kill and is what the run is judged on (see [`ledger`] for the staleness
//! rule).
//!
//! Actions come in rounds: each round has one kill of every target (every service the
//! supervisor's status lists, so a new service is covered, and `supervisor`), one e-stop and a
//! swap and its rollback, in an order shuffled by `--seed`. Actions never overlap: one waits
//! until no swap is in progress, 1.5 s have passed since the last swap settled, and the last
//! kill or e-stop has recovered. So a frame lost within a second of a handover is the swap's
//! fault alone, and is counted so.
//!
//! * a kill -9 of a stage: the supervisor restarts it; the outage runs from the last frame the
//!   actuator acted on before the kill to the recovery (the actuator again acts, fresh and
//!   assisting, on a frame measured after the kill);
//! * a kill -9 of the supervisor: its services get SIGTERM (PR_SET_PDEATHSIG); once they are
//!   gone a new supervisor is started, which by design starts the pipeline **latched** in e-stop
//!   (unclean exit). The run checks that it is latched, holds it `--latched-hold` seconds while
//!   predictions flow (no motor may start), then clears it as an operator would and waits for
//!   the recovery;
//! * an e-stop: `estop` (must answer "motors zeroed"), hold, `clear-estop`, recovery.
//!
//! Exit code 0 only when no frame was lost across swaps, no assist came from stale data, no
//! motor started while the e-stop was latched, no frame was acted on twice, every killed stage
//! came back and recovered, and every e-stop was latched and confirmed.

mod launch;
mod ledger;
mod observe;
mod report;
mod run;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

const MS: u64 = 1_000_000;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Chaos run: live predictor swaps, kill -9 of every stage and of the supervisor, \
             e-stops, under replay, with a report of what the wearer got"
)]
struct Args {
    /// Length of the run, seconds.
    #[arg(long, default_value_t = 600.0)]
    duration: f64,
    /// Seed of the action schedule.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Model files to swap to (repeat the flag): swap to the first, roll back, swap to the
    /// next, roll back, …
    #[arg(long = "model", value_name = "FILE", required = true)]
    models: Vec<PathBuf>,
    /// Dataset to replay (looped). Default: `exo-sim` writes a small one into OUT/data.
    #[arg(long, value_name = "DIR")]
    dataset: Option<PathBuf>,
    /// Output directory (logs, pipeline.toml, the e-stop state, report.json).
    #[arg(long, default_value = "out/chaos")]
    out: PathBuf,
    /// Bus prefix (default: chaos_<pid>_).
    #[arg(long)]
    prefix: Option<String>,
    /// Mean pause between two actions, seconds (after the previous one has settled).
    #[arg(long, default_value_t = 3.0)]
    interval: f64,
    /// Frames compared in shadow before each handover.
    #[arg(long, default_value_t = 100)]
    shadow_frames: u32,
    /// Run the predictor with a hot standby (`[swap] standby`), as the main job does: a kill
    /// of the active predictor then costs at most a frame. `--standby false` measures a
    /// predictor that only the supervisor's restart brings back.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    standby: bool,
    /// What to kill: `all` (every service in the supervisor's status, and the supervisor), or
    /// a list of service names and `supervisor`.
    #[arg(long, value_delimiter = ',', default_value = "all")]
    kill: Vec<String>,
    /// E-stops per round (0: none).
    #[arg(long, default_value_t = 1)]
    estops: u32,
    /// How long an e-stop (or the latch after a supervisor kill) is held while predictions
    /// flow, seconds.
    #[arg(long, default_value_t = 2.0)]
    latched_hold: f64,
    /// Staleness allowance over the prediction's horizon, ms: a motor start later than
    /// frame time + horizon + this is stale (default: the actuator's late_tolerance_ms, 40,
    /// plus one frame period).
    #[arg(long, default_value_t = 50)]
    stale_allowance_ms: u64,
    /// Write the report as JSON here too.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

fn main() -> ExitCode {
    exo_shared::logging::init();
    match run::run(Args::parse()) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("exo-chaos: {e:#}");
            ExitCode::from(2)
        }
    }
}
