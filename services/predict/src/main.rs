//! `exo-predict`: frames in, predictions out.
//!
//! Keeps the last `n` frames, runs the network once per frame, derives the walking phase and
//! the assist events from the predicted force, and publishes one [`Prediction`] per frame. The
//! logic is the library's [`FrameStep`]; this file loads the model, opens the ports and hands
//! the step to the shared runner.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, bail};
use bytemuck::Zeroable;
use clap::{Parser, ValueEnum};
use exo_predict::gait::GaitConfig;
use exo_predict::model::Model;
use exo_predict::mounting::MountingConfig;
use exo_predict::step::{FrameError, FrameStep, Identity, check_fit};
use exo_shared::bus::{BusError, Pub, Sub};
use exo_shared::payload::{Control, Frame, MAX_IMUS, Prediction, role};
use exo_shared::runner::{self, Monotonic, Service, Stage, WaitMode};
use exo_shared::{clock, topics};

/// The model bundled into the binary (`services/predict/models/default.safetensors`).
static BUNDLED_MODEL: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/default_model.bin"));

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Role {
    /// Predictions are acted on by the actuator.
    Active,
    /// Predictions are published for comparison only.
    Shadow,
    /// Hot standby: the actuator acts on these only for a frame the active predictor missed;
    /// the supervisor promotes it to active when the active one dies.
    Standby,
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

    /// Mounting check settings (TOML with the fields of `exo_predict::mounting::MountingConfig`,
    /// e.g. `max_tilt_deg = 45.0`, `max_heading_deg = 60.0`, `enabled = false`). Default: on,
    /// 45° / 60°, for a model with an IMU calibration
    #[arg(long, value_name = "FILE")]
    mounting: Option<PathBuf>,
    /// Number of IMUs in the frames (the model must not need more).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=MAX_IMUS as i64))]
    imus: u32,
    /// Whether the actuator acts on these predictions. A shadow becomes active when the
    /// supervisor hands over to it (a live swap); a standby when the supervisor promotes it
    /// after the active predictor died.
    #[arg(long, value_enum, default_value_t = Role::Active)]
    role: Role,
    /// Refuse a model whose horizon s is shorter than this many frames (the pipeline's delay
    /// t_d: a shorter horizon cannot act on time).
    #[arg(long, value_name = "FRAMES", default_value_t = 0)]
    min_horizon: u32,
}

fn main() -> ExitCode {
    runner::main(|| run(Args::parse()))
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

fn load_mounting(path: Option<&PathBuf>) -> anyhow::Result<MountingConfig> {
    let Some(p) = path else {
        return Ok(MountingConfig::default());
    };
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let cfg: MountingConfig = toml::from_str(&text)
        .with_context(|| format!("{}: invalid mounting check settings", p.display()))?;
    cfg.validate().with_context(|| format!("{}", p.display()))?;
    Ok(cfg)
}

fn load_gait(path: Option<&PathBuf>) -> anyhow::Result<GaitConfig> {
    let Some(p) = path else {
        return Ok(GaitConfig::default());
    };
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    toml::from_str(&text).with_context(|| format!("{}: invalid gait settings", p.display()))
}

/// Why the predictor stops.
#[derive(Debug, thiserror::Error)]
enum Stop {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Frame(#[from] FrameError),
}

/// The frame step with its ports.
struct Live {
    step: FrameStep,
    frames: Sub<Frame>,
    out: Out,
    /// Spin mode: nothing waits on the frames' listener, so the wake clears it.
    spin: bool,
}

/// Everything a frame goes out through.
struct Out {
    control: Sub<Control>,
    predictions: Pub<Prediction>,
    published: u64,
}

impl Out {
    fn frame(&mut self, step: &mut FrameStep, f: &Frame) -> Result<(), Stop> {
        // A handover is announced ahead of its frame: look before every frame.
        while let Some(c) = self.control.try_receive()? {
            step.on_control(&c);
        }
        let mut p = Prediction::zeroed();
        if step.on_frame(&Monotonic, f, &mut p)? {
            tracing::trace!(index = f.index, events = p.events, "prediction");
            self.predictions.send_stamped(p, |p, t| p.t_pub_ns = t)?;
            self.published += 1;
        }
        Ok(())
    }
}

impl Stage for Live {
    type Error = Stop;

    fn wait(&self, timeout: Duration) -> Result<(), BusError> {
        self.frames.wait(timeout)
    }

    fn wake(&mut self, _now: u64) -> Result<(), Stop> {
        let Live {
            step,
            frames,
            out,
            spin,
        } = self;
        if !*spin {
            // The wait has taken the notifications already: take the frames without asking
            // the listener again (one system call less per frame).
            while let Some(f) = frames.try_receive()? {
                out.frame(step, &f)?;
            }
            return Ok(());
        }
        let mut failure: Option<Stop> = None;
        frames.drain(|f: &Frame| {
            if failure.is_none()
                && let Err(e) = out.frame(step, f)
            {
                failure = Some(e);
            }
        })?;
        failure.map_or(Ok(()), Err)
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    let svc = Service::start("predict")?;
    let model = load_model(args.model.as_ref())?;
    let gait_cfg = load_gait(args.gait.as_ref())?;
    let mounting_cfg = load_mounting(args.mounting.as_ref())?;
    let origin = args
        .model
        .as_ref()
        .map_or("the bundled model".to_string(), |p| p.display().to_string());
    check_fit(&model, &origin, args.imus, args.min_horizon)?;
    let id = Identity {
        predictor_id: ((std::process::id() as u64) << 32) ^ (clock::now_ns() & 0xffff_ffff),
        pid: std::process::id(),
        started_ns: clock::now_ns(),
        initial_role: match args.role {
            Role::Active => role::ACTIVE,
            Role::Shadow => role::SHADOW,
            Role::Standby => role::STANDBY,
        },
    };
    let (n, s, model_id) = (model.window(), model.horizon(), model.model_id());
    let step = FrameStep::with_mounting(model, &gait_cfg, &mounting_cfg, id)
        .context("gait and mounting check settings")?;
    if step.mounting_checked() {
        tracing::info!(
            max_tilt_deg = mounting_cfg.max_tilt_deg,
            max_heading_deg = mounting_cfg.max_heading_deg,
            "mounting check on: assists held while an IMU does not sit as the model expects"
        );
    } else if mounting_cfg.enabled {
        tracing::info!("mounting check off: the model has no IMU calibration (raw sensor axes)");
    } else {
        tracing::warn!("mounting check off (--mounting: enabled = false)");
    }

    let bus = svc.join().context("joining the bus")?;
    let mut live = Live {
        step,
        // The frames the service kept: the window fills at once (a live swap, a restart).
        frames: bus.subscriber_with_history(&topics::FRAMES, topics::FRAME_HISTORY)?,
        out: Out {
            control: bus.subscriber_with_history(&topics::CONTROL, 1)?,
            predictions: bus.publisher(&topics::PREDICTIONS)?,
            published: 0,
        },
        spin: svc.mode() == WaitMode::Spin,
    };
    svc.ready();
    tracing::info!(
        prefix = bus.prefix(),
        model = %origin,
        model_id = format!("{model_id:016x}"),
        n,
        s,
        predictor_id = format!("{:016x}", id.predictor_id),
        ?args.role,
        "predictor ready"
    );
    let result = svc.run(&mut live);
    let st = live.step.stats();
    tracing::info!(
        published = live.out.published,
        resets = st.resets,
        repeated = st.repeated,
        warmup = st.warmup,
        "predictor stopped"
    );
    result?;
    Ok(())
}
