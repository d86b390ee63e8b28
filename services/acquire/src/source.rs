//! Source selection: which source the samples come from, opened from the command line's
//! settings ([`SourceConfig`]), before the bus is joined so a bad dataset or a missing device
//! fails before anything starts.
//!
//! A source is either *paced* (an iterator of samples in receipt order that
//! [`crate::publish::run_with_probe`] publishes at their receipt time: the simulated subject, a
//! dataset, a recording, a BLE recording, a loadsol export) or *live* (driver threads that push
//! samples as they arrive, published by [`crate::hw::live::run`]: TSND151, emulated TSND151,
//! BLE). `exo-acquire`'s `main` opens one ([`open`]) and hands it to the publisher.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::Receiver;
use std::thread::JoinHandle;
use std::time::Duration;

use clap::ValueEnum;
use std::cell::RefCell;
use std::rc::Rc;

use exo_shared::bus::{Bus, Sub};
use exo_shared::flags;
use exo_shared::payload::AssistCommand;
use exo_shared::raw::Raw;
use exo_shared::topics;

use crate::hw::ble::{self, central};
use crate::hw::tsnd::protocol::{AccRange, AgsMethod, GyroRange};
use crate::hw::tsnd::{self, EmulatorConfig, EmulatorHandle, Faults, TsndConfig, TsndEmulator};
use crate::hw::{self, live, loadsol};
use crate::{replay, sim};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Source {
    /// The built-in simulated subject walking the paper's protocol.
    Sim,
    /// A dataset (directory or one trial CSV) replayed row by row.
    Replay,
    /// A raw recording of `exo-record` (`--session DIR`), replayed sample by sample with its
    /// original timing.
    Recording,
    /// TSND151 IMUs on serial ports (`--tsnd-left`, `--tsnd-right`: /dev/rfcommN or USB).
    Tsnd151,
    /// Two emulated TSND151 on pseudo-terminals streaming the simulated subject, read by the
    /// real driver (no hardware needed).
    Tsnd151Emulated,
    /// BLE devices through BlueZ (`--ble-profile`, `--ble-left`, `--ble-right`).
    Ble,
    /// A recorded BLE payload stream (`--ble-file`) through the same decoders.
    BleReplay,
    /// A loadsol insole export (`--loadsol-file`).
    Loadsol,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BleProfile {
    /// WitMotion WT901BLE IMU (0x55 0x61 packets).
    Wt901,
    /// DIY insole on the Nordic UART Service (framing in docs/hardware.md).
    NusInsole,
    /// Any device described by `--ble-layout FILE.toml`.
    Layout,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LoadsolCells {
    /// heel → heel, lateral forefoot → mid, medial forefoot → toe.
    LateralMid,
    /// heel → heel, medial forefoot → mid, lateral forefoot → toe.
    MedialMid,
}

pub fn parse_acc_range(s: &str) -> Result<AccRange, String> {
    match s.trim_end_matches('g') {
        "2" => Ok(AccRange::G2),
        "4" => Ok(AccRange::G4),
        "8" => Ok(AccRange::G8),
        "16" => Ok(AccRange::G16),
        _ => Err(format!("expected 2, 4, 8 or 16 (g), found {s:?}")),
    }
}

pub fn parse_gyro_range(s: &str) -> Result<GyroRange, String> {
    match s.trim_end_matches("dps") {
        "250" => Ok(GyroRange::Dps250),
        "500" => Ok(GyroRange::Dps500),
        "1000" => Ok(GyroRange::Dps1000),
        "2000" => Ok(GyroRange::Dps2000),
        _ => Err(format!(
            "expected 250, 500, 1000 or 2000 (°/s), found {s:?}"
        )),
    }
}

/// How a simulated IMU is strapped on (`--sim-strap-left`, `--sim-strap-right`).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimStrap {
    /// As intended.
    Normal,
    /// Facing the other way: turned 180° about the shank's long axis.
    Backwards,
    /// Upside down: turned 180° about the forward axis.
    UpsideDown,
}

impl From<SimStrap> for sim::Strap {
    fn from(s: SimStrap) -> Self {
        match s {
            SimStrap::Normal => sim::Strap::Normal,
            SimStrap::Backwards => sim::Strap::Backwards,
            SimStrap::UpsideDown => sim::Strap::UpsideDown,
        }
    }
}

/// Where the samples come from and the settings of each source (the command line's flags).
#[derive(clap::Args, Debug, Clone)]
pub struct SourceConfig {
    /// Where the samples come from.
    #[arg(long, value_enum, default_value_t = Source::Sim)]
    pub source: Source,
    /// Simulated subject: index into the seeded population (0 = s01).
    #[arg(long, default_value_t = 0)]
    pub subject_index: usize,
    /// Seed of the simulated population (the `exo-sim` dataset with the same seed has the same
    /// subjects).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Simulated subject: how its left shank IMU is strapped on for the session (as drawn for
    /// its first trial unless given), e.g. `upside-down` to watch the calibration undo it.
    #[arg(long, value_enum)]
    pub sim_strap_left: Option<SimStrap>,
    /// Simulated subject: the same for the right shank IMU.
    #[arg(long, value_enum)]
    pub sim_strap_right: Option<SimStrap>,
    /// Replay: dataset directory or one trial CSV.
    #[arg(long, required_if_eq("source", "replay"))]
    pub dataset: Option<PathBuf>,
    /// Recording: the session directory.
    #[arg(long, required_if_eq("source", "recording"))]
    pub session: Option<PathBuf>,
    /// Replay: only this subject.
    #[arg(long)]
    pub subject: Option<String>,
    /// Replay: only this trial.
    #[arg(long)]
    pub trial: Option<String>,
    /// Start over at the end (replay); the simulated subject always goes on.
    #[arg(long = "loop")]
    pub cycle: bool,
    /// TSND151: serial port of the left shank sensor (e.g. /dev/rfcomm0).
    #[arg(long, help_heading = "TSND151")]
    pub tsnd_left: Option<String>,
    /// TSND151: serial port of the right shank sensor (e.g. /dev/rfcomm1).
    #[arg(long, help_heading = "TSND151")]
    pub tsnd_right: Option<String>,
    /// TSND151: baud rate (an RFCOMM tty ignores it; USB uses it).
    #[arg(long, default_value_t = 115_200, help_heading = "TSND151")]
    pub tsnd_baud: u32,
    /// TSND151: sampling period, ms (1–255).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..), help_heading = "TSND151")]
    pub tsnd_period_ms: u8,
    /// TSND151: samples averaged per sent packet (rate = 1000 / (period × average) Hz).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..), help_heading = "TSND151")]
    pub tsnd_average: u8,
    /// TSND151: accelerometer range, g (2, 4, 8, 16).
    #[arg(long, default_value = "16", value_parser = parse_acc_range, help_heading = "TSND151")]
    pub tsnd_acc_range: AccRange,
    /// TSND151: gyroscope range, °/s (250, 500, 1000, 2000).
    #[arg(long, default_value = "2000", value_parser = parse_gyro_range, help_heading = "TSND151")]
    pub tsnd_gyro_range: GyroRange,
    /// TSND151: seconds between clock reads while measuring (0 = only before the start).
    #[arg(long, default_value_t = 2.0, help_heading = "TSND151")]
    pub tsnd_sync_interval: f64,
    /// Emulated TSND151: corrupt the BCC of every Nth data frame (0 = never).
    #[arg(long, default_value_t = 0, help_heading = "TSND151")]
    pub emu_bad_bcc_every: u32,
    /// Emulated TSND151: send garbage before every Nth data frame (0 = never).
    #[arg(long, default_value_t = 0, help_heading = "TSND151")]
    pub emu_garbage_every: u32,
    /// Emulated TSND151: drop one byte of every Nth data frame (0 = never).
    #[arg(long, default_value_t = 0, help_heading = "TSND151")]
    pub emu_drop_byte_every: u32,

    /// BLE: device profile.
    #[arg(long, value_enum, default_value_t = BleProfile::Wt901, help_heading = "BLE")]
    pub ble_profile: BleProfile,
    /// BLE: payload layout file for `--ble-profile layout` (see docs/hardware.md).
    #[arg(long, required_if_eq("ble_profile", "layout"), help_heading = "BLE")]
    pub ble_layout: Option<PathBuf>,
    /// BLE: left device, by address (AA:BB:CC:DD:EE:FF), name, or name prefix ending in '*'.
    #[arg(long, help_heading = "BLE")]
    pub ble_left: Option<String>,
    /// BLE: right device (as --ble-left).
    #[arg(long, help_heading = "BLE")]
    pub ble_right: Option<String>,
    /// BLE: adapter index (0 = the first BlueZ lists, usually hci0).
    #[arg(long, default_value_t = 0, help_heading = "BLE")]
    pub ble_adapter: usize,
    /// BLE: also record every notification to this file (the --ble-file format).
    #[arg(long, help_heading = "BLE")]
    pub ble_record: Option<PathBuf>,
    /// BLE replay: the recorded payload stream.
    #[arg(long, required_if_eq("source", "ble-replay"), help_heading = "BLE")]
    pub ble_file: Option<PathBuf>,

    /// Loadsol: the loadapp text export to replay.
    #[arg(long, required_if_eq("source", "loadsol"), help_heading = "Loadsol")]
    pub loadsol_file: Option<PathBuf>,
    /// Loadsol: how the forefoot cells map onto the mid and toe slots.
    #[arg(long, value_enum, default_value_t = LoadsolCells::LateralMid, help_heading = "Loadsol")]
    pub loadsol_cells: LoadsolCells,
}

/// A source that cannot be opened, with what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("loading the dataset {path}: {source}")]
    Dataset {
        path: PathBuf,
        #[source]
        source: Box<exo_shared::dataset::DatasetError>,
    },
    #[error("reading the recording {path}: {source}")]
    Recording {
        path: PathBuf,
        #[source]
        source: Box<exo_shared::recording::RecordingError>,
    },
    #[error(transparent)]
    BleReplay(#[from] ble::replay::ReplayError),
    #[error("reading the BLE layout {path}: {source}")]
    BleLayoutFile {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    BleLayout(#[from] ble::LayoutError),
    #[error(transparent)]
    Loadsol(#[from] loadsol::LoadsolError),
    #[error("starting the TSND151 emulator: {0}")]
    Emulator(#[source] tsnd::emulator::EmulatorError),
    #[error("starting the TSND151 on {path}: {source}")]
    Tsnd {
        path: String,
        #[source]
        source: tsnd::SpawnError,
    },
    #[error("starting the BLE central: {0}")]
    Ble(#[source] central::BleError),
    /// A setting that does not make sense.
    #[error("{0}")]
    Invalid(String),
}

/// Where the simulated wearer reads the assist commands the actuator sent (closed loop).
#[derive(Clone, Default)]
pub struct AssistInbox(Rc<RefCell<Option<Sub<AssistCommand>>>>);

impl AssistInbox {
    /// Connects the inbox to the bus (an observer of `exo/commands`: it never slows the
    /// actuator).
    pub fn connect(&self, bus: &Bus) -> Result<(), exo_shared::bus::BusError> {
        *self.0.borrow_mut() = Some(bus.observer(&topics::COMMANDS, 16)?);
        Ok(())
    }

    fn borrow(&self) -> std::cell::Ref<'_, Option<Sub<AssistCommand>>> {
        self.0.borrow()
    }
}

/// Puts a paced source on its time base: called with the host time of its first sample once
/// the bus is joined, so that opening the source and joining the bus are not dead time before
/// the first sample (they were, by a fixed 50 ms lead, on every restart).
pub type StartAt = Box<dyn FnOnce(u64) -> Box<dyn Iterator<Item = Raw>>>;

/// An opened source.
pub enum Opened {
    /// Samples in receipt order, to be published at their receipt time.
    Paced {
        /// What is being acquired, for the log.
        name: String,
        /// The samples, from the time base given ([`StartAt`]).
        start: StartAt,
        /// The simulated wearer's inbox of assist commands (closed loop): `main` connects it
        /// to `exo/commands` with [`AssistInbox::connect`] once the bus is joined. `None` for
        /// the sources that do not listen (everything but the simulated subject).
        assists: Option<AssistInbox>,
    },
    /// Driver threads pushing samples into a channel.
    Live(LiveSource),
}

/// Opens the source `cfg` names: the expensive part (generating the simulated subject, reading a
/// dataset, checking a recording) happens here, and errors come from here. Paced sources then
/// start at the time given to their [`StartAt`] (the simulated subject, a dataset, a recording)
/// or at the next grid line after opening ([`hw::replay_start_ns`]: the BLE and loadsol
/// replays).
pub fn open(cfg: &SourceConfig) -> Result<Opened, SourceError> {
    if matches!(
        cfg.source,
        Source::Tsnd151 | Source::Tsnd151Emulated | Source::Ble
    ) {
        return LiveSource::start(cfg).map(Opened::Live);
    }
    let args = cfg;
    let assists = AssistInbox::default();
    let (name, start): (String, StartAt) = match args.source {
        Source::Sim => {
            let subject = sim::SubjectParams::generate(args.seed, args.subject_index);
            let plans = sim::paper_protocol(args.seed, &subject);
            let name = format!(
                "simulated subject {} ({:.1} kg)",
                subject.id, subject.body_mass_kg
            );
            let seed = args.seed;
            let straps = [args.sim_strap_left, args.sim_strap_right];
            // Closed loop: the simulated wearer feels the assist commands; the inbox is
            // connected to `exo/commands` once the bus is joined (see `Opened::Paced::assists`).
            let inbox = assists.clone();
            let start: StartAt = Box::new(move |t0| {
                let mut stream = sim::RawStream::new(&subject, plans, seed, t0, true);
                for (sensor, strap) in straps.into_iter().enumerate() {
                    if let Some(s) = strap {
                        stream.restrap(sensor, s.into());
                    }
                }
                Box::new(sim::ClosedLoop::new(stream, move || {
                    inbox.borrow().as_ref()?.try_receive().ok().flatten()
                }))
            });
            (name, start)
        }
        Source::Replay => {
            let path = args.dataset.as_ref().ok_or_else(|| {
                SourceError::Invalid("--source replay needs --dataset DIR".into())
            })?;
            let sel = replay::Selection {
                subject: args.subject.clone(),
                trial: args.trial.clone(),
            };
            let trials =
                replay::Replay::load(path, &sel).map_err(|source| SourceError::Dataset {
                    path: path.clone(),
                    source: Box::new(source),
                })?;
            let n = trials.len();
            let cycle = args.cycle;
            (
                format!("replay of {n} trial(s) from {}", path.display()),
                Box::new(move |t0| Box::new(replay::Replay::new(trials, t0, cycle))),
            )
        }
        Source::Recording => {
            let dir = args.session.as_ref().ok_or_else(|| {
                SourceError::Invalid("--source recording needs --session DIR".into())
            })?;
            // Streamed: one pass to check it, then read as it is replayed (bounded memory).
            let reading = |source| SourceError::Recording {
                path: dir.clone(),
                source: Box::new(source),
            };
            let session = exo_shared::recording::open_session(dir).map_err(reading)?;
            let scan = session.scan().map_err(reading)?;
            for line in scan.corrupt_summary() {
                tracing::warn!("{line}");
            }
            let mut raw = session
                .by_receipt(Raw::Imu, Raw::Plantar)
                .map_err(reading)?
                .map_while(move |r| {
                    r.map_err(|e| tracing::error!("replay ends early: {e}"))
                        .ok()
                })
                .peekable();
            let n: u64 = scan.streams.iter().take(2).map(|s| s.records).sum();
            let start: StartAt = Box::new(move |t0| {
                // shift_for_replay moves every sample by the shift its first one needs: apply
                // it to each sample paired with the first.
                let first = raw.peek().copied();
                Box::new(raw.map(move |r| match first {
                    Some(f) => {
                        let mut pair = [f, r];
                        exo_shared::raw::shift_for_replay(&mut pair, t0);
                        pair[1]
                    }
                    None => r,
                }))
            });
            (
                format!("replay of the recording {} ({n} samples)", dir.display()),
                start,
            )
        }
        Source::BleReplay => {
            let path = args.ble_file.as_ref().ok_or_else(|| {
                SourceError::Invalid("--source ble-replay needs --ble-file FILE".into())
            })?;
            let profile = ble_profile(args)?;
            let notes = ble::replay::load(path)?;
            let start = hw::replay_start_ns();
            let (raw, stats) = ble::replay::decode(&notes, &profile, start, flags::REPLAY);
            for (side, st) in stats.iter().enumerate() {
                if st.notifications > 0 {
                    tracing::info!(
                        side = exo_shared::payload::side::NAMES[side],
                        notifications = st.notifications,
                        samples = st.samples,
                        lost = st.lost_samples,
                        skipped_bytes = st.skipped_bytes,
                        bad_frames = st.bad_frames,
                        "decoded the BLE recording"
                    );
                }
            }
            if raw.is_empty() {
                return Err(SourceError::Invalid(format!(
                    "{}: {} notification(s) but no sample decodes with the {} profile; is --ble-profile right?",
                    path.display(),
                    notes.len(),
                    profile.name
                )));
            }
            let n = raw.len();
            (
                format!(
                    "replay of the BLE recording {} ({} profile, {n} samples)",
                    path.display(),
                    profile.name
                ),
                grid_start(hw::Cycle::new(raw, args.cycle)),
            )
        }
        Source::Loadsol => {
            let path = args.loadsol_file.as_ref().ok_or_else(|| {
                SourceError::Invalid("--source loadsol needs --loadsol-file FILE".into())
            })?;
            let map = match args.loadsol_cells {
                LoadsolCells::LateralMid => loadsol::CellMap::LateralMid,
                LoadsolCells::MedialMid => loadsol::CellMap::MedialMid,
            };
            let export = loadsol::load(path, map)?;
            let st = export.stats;
            let insoles: Vec<String> = export
                .columns
                .insoles
                .iter()
                .map(|i| {
                    format!(
                        "{} ({})",
                        i.name,
                        exo_shared::payload::side::NAMES[i.foot as usize]
                    )
                })
                .collect();
            tracing::info!(
                insoles = %insoles.join(", "),
                period_ms = export.period_ns as f64 / 1e6,
                samples = st.samples,
                dropout_cells = st.dropout_cells,
                repeated_timestamps = st.repeated_timestamps,
                out_of_order = st.out_of_order,
                lost = st.lost_samples,
                "imported the loadsol export"
            );
            let raw = loadsol::to_raw(&export, hw::replay_start_ns(), 0);
            (
                format!(
                    "loadsol export {}{}",
                    path.display(),
                    export
                        .recording
                        .map(|r| format!(" ({r})"))
                        .unwrap_or_default()
                ),
                grid_start(hw::Cycle::new(raw, args.cycle)),
            )
        }
        Source::Tsnd151 | Source::Tsnd151Emulated | Source::Ble => {
            unreachable!("live sources return above")
        }
    };
    Ok(Opened::Paced {
        name,
        start,
        assists: matches!(args.source, Source::Sim).then_some(assists),
    })
}

/// A replay already on the frame grid ([`hw::replay_start_ns`]): the time base given is not
/// used.
fn grid_start(samples: impl Iterator<Item = Raw> + 'static) -> StartAt {
    Box::new(move |_| Box::new(samples))
}

fn ble_profile(args: &SourceConfig) -> Result<ble::Profile, SourceError> {
    Ok(match args.ble_profile {
        BleProfile::Wt901 => ble::Profile::wt901(),
        BleProfile::NusInsole => ble::Profile::nus_insole(),
        BleProfile::Layout => {
            let path = args.ble_layout.as_ref().ok_or_else(|| {
                SourceError::Invalid("--ble-profile layout needs --ble-layout FILE".into())
            })?;
            let text =
                std::fs::read_to_string(path).map_err(|source| SourceError::BleLayoutFile {
                    path: path.clone(),
                    source,
                })?;
            ble::Profile::from_layout(ble::Layout::parse(&text, &path.display().to_string())?)
        }
    })
}

fn tsnd_config(args: &SourceConfig, sensor: u32, flags: u32) -> Result<TsndConfig, SourceError> {
    let s = args.tsnd_sync_interval;
    if !(s >= 0.0 && s.is_finite()) {
        return Err(SourceError::Invalid(format!(
            "--tsnd-sync-interval must be 0 or a positive number of seconds, got {s}"
        )));
    }
    Ok(TsndConfig {
        sensor,
        method: AgsMethod {
            period_ms: args.tsnd_period_ms,
            average: args.tsnd_average,
            log_average: 0,
        },
        acc_range: args.tsnd_acc_range,
        gyro_range: args.tsnd_gyro_range,
        sync_interval: (s > 0.0).then(|| Duration::from_secs_f64(s)),
        flags,
        ..TsndConfig::default()
    })
}

/// The sources that push samples from driver threads.
pub struct LiveSource {
    /// What is being acquired, for the log.
    pub name: String,
    /// The samples the threads send.
    pub rx: Receiver<Raw>,
    /// Samples the channel refused (the publisher fell behind).
    pub refused: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    emulators: Vec<EmulatorHandle>,
    sensors: Vec<tsnd::SensorThread>,
    central: Option<JoinHandle<central::CentralStats>>,
}

impl LiveSource {
    /// Starts the driver threads (failing when a device is missing).
    pub fn start(cfg: &SourceConfig) -> Result<Self, SourceError> {
        let args = cfg;
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = live::channel();
        let mut emulators = Vec::new();
        let mut sensors = Vec::new();
        let mut central_thread = None;
        let name = match args.source {
            Source::Tsnd151 | Source::Tsnd151Emulated => {
                let emulated = args.source == Source::Tsnd151Emulated;
                let ports: Vec<(u32, String)> = if emulated {
                    let faults = Faults {
                        garbage_every: args.emu_garbage_every,
                        bad_bcc_every: args.emu_bad_bcc_every,
                        drop_byte_every: args.emu_drop_byte_every,
                    };
                    let mut v = Vec::new();
                    for (side, drift, serial) in
                        [(0usize, 35.0, *b"AP09000001"), (1, -22.0, *b"AP09000002")]
                    {
                        let e = TsndEmulator::spawn(EmulatorConfig {
                            side,
                            seed: args.seed,
                            subject_index: args.subject_index,
                            drift_ppm: drift,
                            serial,
                            faults,
                            fault_seed: args.seed.wrapping_add(side as u64),
                            log_capacity: 0,
                            ..EmulatorConfig::default()
                        })
                        .map_err(SourceError::Emulator)?;
                        tracing::info!(
                            side,
                            path = e.path(),
                            "emulated TSND151 on a pseudo-terminal"
                        );
                        v.push((side as u32, e.path().to_string()));
                        emulators.push(e);
                    }
                    v
                } else {
                    let v: Vec<(u32, String)> = [(0, &args.tsnd_left), (1, &args.tsnd_right)]
                        .into_iter()
                        .filter_map(|(s, p)| p.clone().map(|p| (s, p)))
                        .collect();
                    if v.is_empty() {
                        return Err(SourceError::Invalid(
                        "--source tsnd151 needs --tsnd-left PORT and/or --tsnd-right PORT (e.g. /dev/rfcomm0)"
                            .into(),
                    ));
                    }
                    v
                };
                let f = if emulated { flags::SIMULATED } else { 0 };
                for (sensor, path) in &ports {
                    let cfg = tsnd_config(args, *sensor, f)?;
                    let t = tsnd::spawn_sensor(
                        path.clone(),
                        args.tsnd_baud,
                        cfg,
                        tx.clone(),
                        stop.clone(),
                    )
                    .map_err(|source| SourceError::Tsnd {
                        path: path.clone(),
                        source,
                    })?;
                    sensors.push(t);
                }
                let list: Vec<String> = ports
                    .iter()
                    .map(|(s, p)| format!("{} {p}", exo_shared::payload::side::NAMES[*s as usize]))
                    .collect();
                format!(
                    "{}TSND151 ({})",
                    if emulated { "emulated " } else { "" },
                    list.join(", ")
                )
            }
            Source::Ble => {
                let profile = ble_profile(args)?;
                let devices: Vec<central::DeviceSpec> = [(0, &args.ble_left), (1, &args.ble_right)]
                    .into_iter()
                    .filter_map(|(side, s)| {
                        s.as_deref().map(|s| central::DeviceSpec {
                            side,
                            selector: central::Selector::parse(s),
                        })
                    })
                    .collect();
                let list: Vec<String> = devices
                    .iter()
                    .map(|d| {
                        format!(
                            "{} {}",
                            exo_shared::payload::side::NAMES[d.side as usize],
                            d.selector
                        )
                    })
                    .collect();
                let name = format!("BLE {} ({})", profile.name, list.join(", "));
                let mut cfg = central::CentralConfig::new(profile, devices);
                cfg.adapter = args.ble_adapter;
                cfg.record = args.ble_record.clone();
                central_thread =
                    Some(central::spawn(cfg, tx.clone(), stop.clone()).map_err(SourceError::Ble)?);
                name
            }
            _ => {
                return Err(SourceError::Invalid(format!(
                    "{:?} is not a live source",
                    args.source
                )));
            }
        };
        let refused = tx.refused_counter();
        // The threads hold the senders; the channel ends when they all have gone.
        drop(tx);
        Ok(Self {
            name,
            rx,
            refused,
            stop,
            emulators,
            sensors,
            central: central_thread,
        })
    }

    /// Stops the threads, waits for them and logs their counters.
    pub fn finish(self) {
        let Self {
            stop,
            rx,
            sensors,
            central: central_thread,
            emulators,
            ..
        } = self;
        stop.store(true, Ordering::Relaxed);
        drop(rx);
        for s in sensors {
            let (path, sensor) = (s.path.clone(), s.sensor);
            match s.join() {
                Ok(st) => tracing::info!(
                    port = %path,
                    sensor,
                    samples = st.samples,
                    lost = st.lost_samples,
                    dropped_frames = st.dropped_frames(),
                    bad_bcc = st.decoder.bad_bcc,
                    cut_frames = st.decoder.suspect,
                    garbage_bytes = st.decoder.garbage_bytes,
                    implausible = st.implausible,
                    clock_reads = st.sync_reads,
                    clock_timeouts = st.sync_timeouts,
                    reconnects = st.reconnects,
                    "TSND151 stopped"
                ),
                Err(e) => tracing::error!("{e}"),
            }
        }
        if let Some(t) = central_thread {
            let st = t.join().unwrap_or_default();
            for (i, s) in st.sessions.iter().enumerate() {
                tracing::info!(
                    device = i,
                    notifications = s.notifications,
                    samples = s.samples,
                    lost = s.lost_samples,
                    bad_frames = s.bad_frames,
                    skipped_bytes = s.skipped_bytes,
                    "BLE device stopped"
                );
            }
            tracing::info!(
                connects = st.connects,
                link_losses = st.link_losses,
                "BLE central stopped"
            );
        }
        drop(emulators);
    }
}
