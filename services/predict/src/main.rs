//! `exo-predict`: frames in, predictions out.
//!
//! Keeps the last `n` frames, runs the network once per frame, derives the walking phase and
//! the assist events from the predicted force, and publishes one [`Prediction`] per frame.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, bail};
use bytemuck::Zeroable;
use clap::{Parser, ValueEnum};
use exo_predict::gait::{GaitConfig, GaitTracker};
use exo_predict::lstm::Predictor;
use exo_predict::model::Model;
use exo_shared::bus::Bus;
use exo_shared::payload::{FRAME_PERIOD_NS, Frame, MAX_IMUS, Prediction, flags, role};
use exo_shared::{clock, logging, ready, shutdown::Shutdown, topics};

/// The model bundled into the binary (`services/predict/models/default.safetensors`).
static BUNDLED_MODEL: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/default_model.bin"));

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Role {
    /// Predictions are acted on by the actuator.
    Active,
    /// Predictions are published for comparison only.
    Shadow,
}

/// Predicts the plantar force s frames ahead from the last n frames of IMU data.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Model file (safetensors with exo metadata). Default: the bundled model.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Gait detection settings (TOML with the fields of the `[gait]` table). Default: the
    /// paper's 50 N toe threshold.
    #[arg(long)]
    gait: Option<PathBuf>,
    /// Number of IMUs in the frames (the model must not need more).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=MAX_IMUS as i64))]
    imus: u32,
    /// Whether the actuator acts on these predictions.
    #[arg(long, value_enum, default_value_t = Role::Active)]
    role: Role,
}

fn main() -> ExitCode {
    logging::init();
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

fn load_model(path: Option<&PathBuf>) -> anyhow::Result<Model> {
    match path {
        Some(p) => Ok(Model::load(p)?),
        None => {
            if BUNDLED_MODEL.is_empty() {
                bail!(
                    "no bundled model in this build: train one with `exo-train` into \
                     services/predict/models/default.safetensors and rebuild, or pass --model FILE"
                );
            }
            Model::from_bytes(BUNDLED_MODEL)
                .map_err(|e| anyhow::anyhow!("the bundled model is invalid: {e}"))
        }
    }
}

fn load_gait(path: Option<&PathBuf>) -> anyhow::Result<GaitConfig> {
    let Some(p) = path else {
        return Ok(GaitConfig::default());
    };
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    toml::from_str(&text).with_context(|| format!("{}: invalid gait settings", p.display()))
}

fn run(args: Args) -> anyhow::Result<()> {
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    let model = load_model(args.model.as_ref())?;
    let gait_cfg = load_gait(args.gait.as_ref())?;
    let origin = args
        .model
        .as_ref()
        .map_or("the bundled model".to_string(), |p| p.display().to_string());
    if model.sites().len() > args.imus as usize {
        bail!(
            "{origin}: the model needs {} IMU sites ({:?}) but the frames carry {} (--imus)",
            model.sites().len(),
            model.sites(),
            args.imus
        );
    }
    let mut gait = GaitTracker::new(&gait_cfg).context("gait settings")?;
    let mut predictor = Predictor::new(&model);
    let horizon = model.horizon() as u32;
    let force_mask = model.force_mask();
    let model_id = model.model_id();
    let predictor_id = ((std::process::id() as u64) << 32) ^ (clock::now_ns() & 0xffff_ffff);
    let role = match args.role {
        Role::Active => role::ACTIVE,
        Role::Shadow => role::SHADOW,
    };

    let bus = Bus::open("predict").context("joining the bus")?;
    let frames = bus.subscriber(&topics::FRAMES)?;
    let predictions = bus.publisher(&topics::PREDICTIONS)?;
    ready::notify_ready();
    tracing::info!(
        prefix = bus.prefix(),
        model = %origin,
        model_id = format!("{model_id:016x}"),
        n = model.window(),
        s = horizon,
        predictor_id = format!("{predictor_id:016x}"),
        ?args.role,
        "predictor ready"
    );

    let mut input = vec![0f32; model.n_inputs()];
    let mut output = vec![0f32; model.n_outputs()];
    let mut last_index: Option<u64> = None;
    let (mut published, mut resets) = (0u64, 0u64);
    let mut failure: Option<anyhow::Error> = None;
    while !shutdown.requested() && failure.is_none() {
        frames.wait(Duration::from_millis(100))?;
        frames.drain(|f: &Frame| {
            if failure.is_some() {
                return;
            }
            let t_in = clock::now_ns();
            // A hole in the frame sequence (resampler restarted, frames lost): the window is
            // no longer contiguous, start over.
            if last_index.is_some_and(|k| f.index != k + 1) {
                predictor.reset();
                gait.reset();
                resets += 1;
                tracing::debug!(index = f.index, "frame sequence broken, window restarted");
            }
            last_index = Some(f.index);
            model.gather_input(&f.imu, &mut input);
            if let Err(e) = predictor.push_frame(&input) {
                failure = Some(anyhow::anyhow!("frame {}: {e}", f.index));
                return;
            }
            if !predictor.ready() {
                return;
            }
            if let Err(e) = predictor.predict(&mut output) {
                failure = Some(anyhow::anyhow!("frame {}: {e}", f.index));
                return;
            }
            let mut p = Prediction::zeroed();
            model.scatter_output(&output, &mut p.force);
            let (phase, events) = gait.update(&p.force, force_mask);
            p.frame_index = f.index;
            p.t_frame_ns = f.t_frame_ns;
            p.t_target_ns = f.t_frame_ns + horizon as u64 * FRAME_PERIOD_NS;
            p.predictor_id = predictor_id;
            p.model_id = model_id;
            p.t_in_ns = t_in;
            p.horizon = horizon;
            p.role = role;
            p.flags = f.flags & (flags::PROBE | flags::REPLAY | flags::SIMULATED | flags::GAP);
            p.force_mask = force_mask;
            p.phase = phase;
            p.events = events;
            p.compute_ns = clock::now_ns() - t_in;
            tracing::trace!(index = f.index, events, "prediction");
            match predictions.send_stamped(p, |p, t| p.t_pub_ns = t) {
                Ok(()) => published += 1,
                Err(e) => failure = Some(e.into()),
            }
        })?;
    }
    tracing::info!(published, resets, "predictor stopped");
    match failure {
        Some(e) => Err(e),
        None => Ok(()),
    }
}
