//! `exo-calibrate`: a wearer's session calibration of a model, from a recording of standing
//! then walking. See `exo-calibrate --help` and `exo_predict::session`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use exo_predict::model::Model;
use exo_predict::session::{LoadFrom, calibrate};

/// Calibrates a model for one wearer: from a trial CSV of the wearer standing still for a second
/// and then walking at least 10 steps (e.g. `exo-record export` of a short session), the IMU
/// mounting of every site (gravity from the standing, the swing axis from the steps) and the
/// quiet-standing load (from the recording's insole force, or given), folded into a new model
/// file. Run it whenever the sensors are strapped on again, then hand the model to the running
/// pipeline with `exo-ctl swap FILE --wait`. A site that cannot be calibrated is an error: no
/// model is written.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The model to calibrate (trained with IMU alignment for the rotation to apply).
    #[arg(long)]
    model: PathBuf,
    /// The recording: one trial CSV of the dataset format with the model's IMU sites.
    #[arg(long)]
    trial: PathBuf,
    /// The calibrated model file to write.
    #[arg(long)]
    out: PathBuf,
    /// The wearer's quiet-standing load (sum of the model's cells standing still), in the
    /// model's force unit, when the recording has no insole force.
    #[arg(long, conflicts_with = "keep_load")]
    standing_load: Option<f32>,
    /// Keep the model's own reference load (its training wearers' mean) when the recording has
    /// no insole force.
    #[arg(long)]
    keep_load: bool,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    exo_shared::logging::init();
    if let Some(l) = args.standing_load {
        anyhow::ensure!(
            l.is_finite() && l > 0.0,
            "--standing-load {l}: expected a load above 0"
        );
    }
    let model = Model::load(&args.model)?;
    let trial = exo_shared::dataset::read_trial(&args.trial)?;
    let load = match (args.standing_load, args.keep_load) {
        (Some(l), _) => LoadFrom::Given(l),
        (None, true) => LoadFrom::Model,
        (None, false) => LoadFrom::Recording,
    };
    let label = args.trial.display().to_string();
    let c = calibrate(&model, &trial, load, &label)
        .with_context(|| format!("calibrating {} on {label}", args.model.display()))?;
    let id = c.model.save(&args.out)?;
    for (site, r) in model.sites().iter().zip(&c.rotations) {
        let angle =
            exo_predict::align::angle_between(r, &exo_predict::align::IDENTITY).to_degrees();
        println!("{site}: sensor rotated {angle:.1}° from the segment frame");
    }
    for site in &c.sign_unresolved {
        tracing::warn!(
            "{site}: the swing was too symmetric to tell forward from backward; the axis sign \
             follows the sensor's own axes, so a sensor strapped facing the other way than in \
             training (turned 180° about the vertical) is not corrected"
        );
    }
    if c.rotations.is_empty() {
        println!("the model has no IMU alignment: the sensors' axes are used as they are");
    }
    match c.load {
        Some(l) => println!("quiet-standing load {l:.1} {}", model.meta().force_unit),
        None => println!("the model has no load scaling"),
    }
    println!("wrote {} (id {id:016x})", args.out.display());
    Ok(())
}
