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
    /// Whether the actuator acts on these predictions. A shadow becomes active when the
    /// supervisor hands over to it (a live swap).
    #[arg(long, value_enum, default_value_t = Role::Active)]
    role: Role,
    /// Refuse a model whose horizon s is shorter than this many frames (the pipeline's delay
    /// t_d: a shorter horizon cannot act on time).
    #[arg(long, value_name = "FRAMES", default_value_t = 0)]
    min_horizon: u32,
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

/// A frame older than this on arrival is from the service's history (warm-up).
const WARMUP_AGE_NS: u64 = 3 * FRAME_PERIOD_NS;

/// Refuses a model that cannot serve this pipeline, naming what does not fit.
fn check_fit(model: &Model, origin: &str, args: &Args) -> anyhow::Result<()> {
    if model.sites().len() > args.imus as usize {
        bail!(
            "{origin} does not fit: the model needs {} IMU sites ({:?}) but the frames carry {} \
             (--imus)",
            model.sites().len(),
            model.sites(),
            args.imus
        );
    }
    let rate = model.meta().frame_rate_hz;
    let grid = 1e9 / FRAME_PERIOD_NS as f64;
    if (rate - grid).abs() > 1e-6 * grid {
        bail!(
            "{origin} does not fit: it was trained on frames at {rate} Hz but the pipeline's \
             frames are at {grid} Hz (its window and horizon would mean other times)"
        );
    }
    let mask = model.force_mask();
    for foot in 0..exo_shared::payload::FEET {
        let toe = 1u32 << (foot * exo_shared::payload::MAX_CELLS + exo_shared::payload::cell::TOE);
        if mask & toe == 0 {
            bail!(
                "{origin} does not fit: it does not predict the {} toe force, which the assist \
                 timing needs (toe force falls to the threshold: swing starts)",
                exo_shared::payload::side::NAMES[foot]
            );
        }
    }
    if (model.horizon() as u32) < args.min_horizon {
        bail!(
            "{origin} does not fit: its horizon is s = {} frames ({} ms) but this pipeline needs \
             at least {} frames (--min-horizon: the measured delay t_d)",
            model.horizon(),
            model.horizon() * 10,
            args.min_horizon
        );
    }
    Ok(())
}

/// The role this predictor's predictions carry, frame by frame, through handovers.
///
/// The supervisor announces a handover some frames ahead: "from frame F, the predictor with
/// pid P is active". P becomes active at F, every other predictor a shadow at F, so each frame
/// has exactly one active prediction. Announcements older than this process are about its
/// predecessors and are ignored (the control state is kept for late joiners).
struct Handover {
    current: u32,
    pending: Option<(u64, u32)>,
    last_seq: Option<u64>,
}

impl Handover {
    fn new(initial: u32) -> Self {
        Self {
            current: initial,
            pending: None,
            last_seq: None,
        }
    }

    fn on_control(&mut self, c: &exo_shared::payload::Control, started_ns: u64, my_pid: u32) {
        if c.from_frame == 0 || c.t_ns < started_ns || self.last_seq == Some(c.seq) {
            return;
        }
        self.last_seq = Some(c.seq);
        let new = if c.active_pid == my_pid {
            role::ACTIVE
        } else {
            role::SHADOW
        };
        tracing::info!(
            from_frame = c.from_frame,
            active_pid = c.active_pid,
            "handover announced: {} from frame {}",
            if new == role::ACTIVE {
                "active"
            } else {
                "shadow"
            },
            c.from_frame
        );
        self.pending = Some((c.from_frame, new));
    }

    fn role_for(&mut self, frame: u64) -> u32 {
        if let Some((from, new)) = self.pending
            && frame >= from
        {
            self.current = new;
            self.pending = None;
        }
        self.current
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    let model = load_model(args.model.as_ref())?;
    let gait_cfg = load_gait(args.gait.as_ref())?;
    let origin = args
        .model
        .as_ref()
        .map_or("the bundled model".to_string(), |p| p.display().to_string());
    check_fit(&model, &origin, &args)?;
    let mut gait = GaitTracker::new(&gait_cfg).context("gait settings")?;
    let mut predictor = Predictor::new(&model);
    let horizon = model.horizon() as u32;
    let force_mask = model.force_mask();
    let model_id = model.model_id();
    let predictor_id = ((std::process::id() as u64) << 32) ^ (clock::now_ns() & 0xffff_ffff);
    let initial_role = match args.role {
        Role::Active => role::ACTIVE,
        Role::Shadow => role::SHADOW,
    };

    let started_ns = clock::now_ns();
    let my_pid = std::process::id();
    let bus = Bus::open("predict").context("joining the bus")?;
    // The frames the service kept: the window fills at once (a live swap, a restart).
    let frames = bus.subscriber_with_history(&topics::FRAMES, topics::FRAME_HISTORY)?;
    let control = bus.subscriber_with_history(&topics::CONTROL, 1)?;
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
    let (mut published, mut resets, mut warmup) = (0u64, 0u64, 0u64);
    let mut handover = Handover::new(initial_role);
    // Frames from the service's history are older than one period: they fill the window and
    // the gait state, their predictions are not published (their time has passed).
    let mut warming = true;
    let mut failure: Option<anyhow::Error> = None;
    while !shutdown.requested() && failure.is_none() {
        frames.wait(Duration::from_millis(100))?;
        frames.drain(|f: &Frame| {
            if failure.is_some() {
                return;
            }
            // A handover is announced ahead of its frame: look before every frame.
            loop {
                match control.try_receive() {
                    Ok(Some(c)) => handover.on_control(&c, started_ns, my_pid),
                    Ok(None) => break,
                    Err(e) => {
                        failure = Some(e.into());
                        return;
                    }
                }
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
            if warming {
                if t_in.saturating_sub(f.t_frame_ns) > WARMUP_AGE_NS {
                    // Still stepping the gait tracker so its state is current.
                    if let Err(e) = predictor.predict(&mut output) {
                        failure = Some(anyhow::anyhow!("frame {}: {e}", f.index));
                        return;
                    }
                    let mut force =
                        [[0f32; exo_shared::payload::MAX_CELLS]; exo_shared::payload::FEET];
                    model.scatter_output(&output, &mut force);
                    gait.update(&force, force_mask);
                    warmup += 1;
                    return;
                }
                warming = false;
                tracing::info!(warmup, index = f.index, "window filled; predicting");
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
            p.role = handover.role_for(f.index);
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
    tracing::info!(published, resets, warmup, "predictor stopped");
    match failure {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_shared::payload::Control;

    fn handover(seq: u64, t_ns: u64, from_frame: u64, active_pid: u32) -> Control {
        Control {
            seq,
            t_ns,
            from_frame,
            active_pid,
            estop: 0,
        }
    }

    #[test]
    fn the_named_predictor_becomes_active_and_the_other_shadow_at_the_same_frame() {
        let (mut old, mut new) = (Handover::new(role::ACTIVE), Handover::new(role::SHADOW));
        let c = handover(1, 100, 50, 2);
        old.on_control(&c, 10, 1);
        new.on_control(&c, 20, 2);
        for k in 40..60 {
            let (a, b) = (old.role_for(k), new.role_for(k));
            // Exactly one active prediction per frame.
            assert_ne!(a, b, "frame {k}");
            assert_eq!(b == role::ACTIVE, k >= 50, "frame {k}");
        }
    }

    #[test]
    fn a_handover_published_before_the_process_started_is_ignored() {
        // A predictor restarted after a crash reads the kept control state: the handover in it
        // was for its predecessors and must not demote it.
        let mut h = Handover::new(role::ACTIVE);
        h.on_control(&handover(1, 100, 50, 99), 200, 7);
        assert_eq!(h.role_for(60), role::ACTIVE);
        // The same message again (history and live) counts once; an e-stop-only state
        // (from_frame 0) is no handover.
        h.on_control(&handover(2, 300, 0, 0), 200, 7);
        assert_eq!(h.role_for(61), role::ACTIVE);
    }

    #[test]
    fn a_later_handover_replaces_one_not_yet_reached() {
        let mut h = Handover::new(role::SHADOW);
        h.on_control(&handover(1, 100, 50, 7), 10, 7);
        // Handed back before frame 50 arrived (the swap was abandoned).
        h.on_control(&handover(2, 110, 55, 3), 10, 7);
        assert_eq!(h.role_for(52), role::SHADOW);
        assert_eq!(h.role_for(56), role::SHADOW);
    }
}
