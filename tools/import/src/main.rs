//! `exo-import`: converts recordings of other systems into the dataset format. See
//! `exo-import --help` and `docs/dataset-format.md`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

/// Converts recordings made with other systems into the dataset format
/// (`<out>/<subject>/<trial>.csv` at 100 Hz plus `dataset.toml`), for exo-train and exo-eval.
#[derive(Debug, Parser)]
#[command(version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    Moticon(MoticonArgs),
}

/// Moticon OpenGo text exports (.txt, tab-separated, 100 Hz): the insoles' IMUs become the
/// sites foot_left and foot_right, each insole's total force is split into heel (cells 1-4),
/// mid (5-8) and toe (9-16) by their pressure. Gaps of one insole up to 0.1 s are interpolated;
/// rows where only one insole reports (start and end) are dropped.
#[derive(Debug, clap::Args)]
struct MoticonArgs {
    /// Dataset directory to write into (created; an existing dataset.toml is kept and extended).
    #[arg(long)]
    out: PathBuf,
    /// Subject the trials belong to (one person per call).
    #[arg(long)]
    subject: String,
    /// Trial names, comma separated, one per file (default: each file's stem).
    #[arg(long, value_delimiter = ',')]
    trial_names: Vec<String>,
    /// Replace trial files that exist.
    #[arg(long)]
    overwrite: bool,
    /// Split an export at gaps of one insole longer than 0.1 s (a lost radio link) into one
    /// trial per piece (<trial>_1, <trial>_2, …; pieces under 1 s left out and noted) instead
    /// of refusing it.
    #[arg(long)]
    split_at_gaps: bool,
    /// The exports.
    #[arg(required = true)]
    files: Vec<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    exo_shared::logging::init();
    let Cli { command } = Cli::parse();
    match command {
        Command::Moticon(a) => {
            let done = exo_import::import_moticon_split(
                &a.files,
                &a.out,
                &a.subject,
                &a.trial_names,
                a.overwrite,
                a.split_at_gaps,
            )
            .with_context(|| format!("importing into {}", a.out.display()))?;
            for d in &done {
                let r = &d.recording;
                println!(
                    "{} -> {}: {} frames ({:.1} s), interpolated left {} right {}, {} rows trimmed",
                    d.source.display(),
                    d.written.display(),
                    r.trial.len(),
                    r.trial.len() as f64 / 100.0,
                    r.filled[0],
                    r.filled[1],
                    r.trimmed_rows
                );
            }
            tracing::info!("{} trials imported", done.len());
        }
    }
    Ok(())
}
