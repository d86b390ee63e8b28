//! The whole software chain at full rate: raw sample published → frame → prediction →
//! command written, with the real services.
//!
//! `exo-resample`, `exo-predict` and `exo-actuate --board emulated` run under the supervisor
//! (`exo_supervisor`, so the pipeline file's tuning knobs apply) on a bus prefix of their own.
//! The benchmark plays `exo-acquire`: a thread publishes the simulated subject's raw samples
//! ([`exo_acquire::sim::RawStream`], paced as [`exo_acquire::publish::run`] does: 2 × 1000 Hz
//! IMU and 2 × 200 Hz insoles in radio bursts, in real time). Read-only observers (as `latency-probe`
//! uses them) pick up every message and correlate the stamps:
//!
//! | hop | from → to |
//! |---|---|
//! | `raw→frame` | trigger sample's `t_pub_ns` (acquire) → `Frame::t_pub_ns` (resample) |
//! | `frame→prediction` | `Frame::t_pub_ns` → `Prediction::t_pub_ns` (predict), from [`exo_observe::Chain`] |
//! | `compute` | `Prediction::compute_ns`: the network inside predict |
//! | `raw→prediction` | trigger sample published → prediction published (per frame) |
//! | `prediction→actuator` | `Prediction::t_pub_ns` → `AssistCommand::t_in_ns` (actuate received it) |
//! | `actuator send` | `max(t_in, t_send_planned)` → `t_written_ns`: the actuator's own delay once the command is due |
//! | `chain` | per command: `raw→prediction` + `prediction→actuator` + `actuator send`, i.e. everything but the planned wait `t_dr` ahead of the onset |
//!
//! Two rows describe the source side (the benchmark's own publisher in the acquire role):
//! `packet publish` (first sample stamped → last notify returned) and `publisher lateness`
//! (packet receipt time → the publisher ready to send it); the hops of [`exo_observe::Chain`]
//! that involve the simulated radio or the emulated board are reported as `latency-probe`
//! reports them.
//!
//! The *trigger* of a frame is the raw sample that completed it (`trigger_sensor`,
//! `trigger_seq`); frames the resampler emitted on its deadline have none and are not timed.
//! CPU time of each service comes from `/proc/<pid>/stat` over the measured interval (after a
//! warm-up), as % of one core.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use exo_acquire::sim;
use exo_observe::stats::{Samples, Summary};
use exo_observe::{Chain, Hop};
use exo_shared::bus::Bus;
use exo_shared::payload::*;
use exo_shared::shutdown::Shutdown;
use exo_shared::{clock, topics};
use exo_supervisor::{Pipeline, Supervisor, SupervisorEvent, Tuning};
use serde::Serialize;

use crate::error::BenchError;
use crate::sys;

/// The hops of the chain table, in order.
pub const HOPS: [&str; 7] = [
    "raw→frame",
    "frame→prediction",
    "compute",
    "raw→prediction",
    "prediction→actuator",
    "actuator send",
    "chain",
];

/// What each hop is, for the report.
pub fn hop_meaning(hop: &str) -> &'static str {
    match hop {
        "raw→frame" => "resample: sample published → frame published",
        "frame→prediction" => "predict: frame published → prediction published",
        "compute" => "the network inside predict (compute_ns)",
        "raw→prediction" => "sample published → prediction published, per frame",
        "prediction→actuator" => "prediction published → received by actuate",
        "actuator send" => "command due → written to the board",
        "chain" => "sample → command written, minus the planned t_dr lead, per command",
        _ => "",
    }
}

/// The services the benchmark starts, in start order.
pub const SERVICES: [&str; 3] = ["actuate", "predict", "resample"];

/// Which model the predictor runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelChoice {
    /// The model bundled into `exo-predict`.
    Bundled,
    /// A model file (`--model`).
    File(PathBuf),
}

/// One configuration of the chain benchmark.
#[derive(Debug, Clone)]
pub struct ChainConfig {
    /// Short name (`baseline`, `rt`, `rt+pinned`).
    pub name: String,
    /// Applied to every service.
    pub tuning: Tuning,
    /// CPUs the benchmark's observer (its main thread) is confined to during the run (empty:
    /// unchanged). The publisher thread plays acquire and gets `tuning` instead.
    pub bench_cpus: Vec<usize>,
    /// One service in spin mode (`wait = "spin"`) on a CPU of its own; the other services get
    /// the other CPUs.
    pub spin: Option<Spin>,
}

/// A service of the chain that busy-polls ([`exo_shared::runner::WaitMode::Spin`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Spin {
    pub service: &'static str,
    /// Its CPU, which no other service of the chain gets.
    pub cpu: usize,
    /// CPUs of the other services.
    pub others: Vec<usize>,
}

/// How long and with what a run goes.
#[derive(Debug, Clone)]
pub struct ChainPlan {
    /// Measured time, after the warm-up.
    pub duration: Duration,
    /// Start-up time not measured (predictor window filling, actuator leaving its safe state).
    pub warmup: Duration,
    pub model: ModelChoice,
    /// Directory of the service binaries (default: next to this binary, then PATH).
    pub bin_dir: Option<PathBuf>,
    /// Service logs go to `<log_dir>/<service>.log`.
    pub log_dir: PathBuf,
    /// Seed of the simulated subject.
    pub seed: u64,
}

/// CPU use of one process or thread over the measured interval.
#[derive(Debug, Clone, Serialize)]
pub struct CpuUse {
    pub name: String,
    /// % of one core.
    pub percent: f64,
}

/// What one run gave.
#[derive(Debug, Clone, Default)]
pub struct ChainRun {
    pub hops: BTreeMap<&'static str, Summary>,
    /// Frames, predictions and commands seen in the measured interval.
    pub frames: u64,
    pub predictions: u64,
    pub commands: u64,
    /// Frames whose trigger sample was not found among the observed raw samples.
    pub untimed_frames: u64,
    /// Per service (start order), then the benchmark's publisher and simulation threads.
    pub cpu: Vec<CpuUse>,
    /// Sum over the services.
    pub cpu_services_percent: f64,
    /// Scheduling and CPUs of each service as read back from /proc.
    pub applied: Vec<(String, String, String)>,
    /// Tuning knobs the kernel refused (supervisor warnings).
    pub warnings: Vec<String>,
    /// Extra hops as `latency-probe` reports them (simulated radio, emulated board).
    pub probe_hops: BTreeMap<&'static str, Summary>,
    /// 1-minute load average when the run started.
    pub load1: f64,
    /// Unused CPU time of the machine during the measured interval, % of all CPUs (how idle
    /// the machine was apart from the pipeline and the benchmark).
    pub machine_idle_percent: f64,
    /// CPU time the hypervisor took from the virtual CPUs, % of all CPUs.
    pub steal_percent: f64,
}

const RAW_RING: usize = 4096;
const RING: usize = 1024;
/// Raw stamp ring slots: IMU sensors 0..MAX_IMUS, then insoles.
const DEVICES: usize = MAX_IMUS + FEET;

/// The publish times of recent raw samples, by device and sequence number, written by the
/// publisher thread as it stamps each sample and read by the observer: lock-free, so the
/// benchmark needs no observer on the raw topics (whose notifications would fan out to more
/// listeners than in the real pipeline).
pub struct RawStamps {
    /// Per slot: sequence number + 1 (0 = empty) and the publish time.
    slots: Vec<(AtomicU64, AtomicU64)>,
}

impl Default for RawStamps {
    fn default() -> Self {
        Self::new()
    }
}

impl RawStamps {
    pub fn new() -> Self {
        Self {
            slots: (0..DEVICES * RAW_RING)
                .map(|_| (AtomicU64::new(0), AtomicU64::new(0)))
                .collect(),
        }
    }

    fn slot(device: usize, seq: u64) -> usize {
        device * RAW_RING + (seq as usize % RAW_RING)
    }

    /// Records that sample `seq` of `device` (IMU site, or `MAX_IMUS + foot`) was stamped
    /// `t_pub`.
    pub fn put(&self, device: usize, seq: u64, t_pub: u64) {
        if device < DEVICES {
            let (s, t) = &self.slots[Self::slot(device, seq)];
            s.store(0, Ordering::Release);
            t.store(t_pub, Ordering::Release);
            s.store(seq.wrapping_add(1), Ordering::Release);
        }
    }

    /// Device slot of a frame's `trigger_sensor` (IMU site, or `0x100 + foot`).
    fn device_of_trigger(sensor: u32) -> Option<usize> {
        match sensor {
            s if (s as usize) < MAX_IMUS => Some(s as usize),
            s if (0x100..0x100 + FEET as u32).contains(&s) => Some(MAX_IMUS + (s - 0x100) as usize),
            _ => None,
        }
    }

    fn get(&self, sensor: u32, seq: u64) -> Option<u64> {
        let d = Self::device_of_trigger(sensor)?;
        let (s, t) = &self.slots[Self::slot(d, seq)];
        let want = seq.wrapping_add(1);
        if s.load(Ordering::Acquire) != want {
            return None;
        }
        let v = t.load(Ordering::Acquire);
        (s.load(Ordering::Acquire) == want).then_some(v)
    }
}

/// Correlates the observed messages into the hops of [`HOPS`].
pub struct Correlator {
    raw: Arc<RawStamps>,
    /// frame index → (index, raw t_pub of its trigger or 0)
    frames: Vec<(u64, u64)>,
    /// frame index → (index, prediction t_pub, raw t_pub or 0)
    preds: Vec<(u64, u64, u64)>,
    hops: BTreeMap<&'static str, Samples>,
    chain: Chain,
    /// Messages published before this are not timed (warm-up).
    pub measure_from_ns: u64,
    pub frames_seen: u64,
    pub predictions_seen: u64,
    pub commands_seen: u64,
    pub untimed_frames: u64,
}

impl Correlator {
    /// A correlator reading the raw publish times from `raw`.
    pub fn new(raw: Arc<RawStamps>) -> Self {
        Self {
            raw,
            frames: vec![(u64::MAX, 0); RING],
            preds: vec![(u64::MAX, 0, 0); RING],
            hops: HOPS.iter().map(|h| (*h, Samples::default())).collect(),
            chain: Chain::new(),
            measure_from_ns: 0,
            frames_seen: 0,
            predictions_seen: 0,
            commands_seen: 0,
            untimed_frames: 0,
        }
    }

    fn push(&mut self, hop: &'static str, ns: i64) {
        if let Some(s) = self.hops.get_mut(hop) {
            s.push_signed(ns);
        }
    }

    pub fn frame(&mut self, f: &Frame) {
        let raw = self.raw.get(f.trigger_sensor, f.trigger_seq).unwrap_or(0);
        self.frames[f.index as usize % RING] = (f.index, raw);
        if f.t_pub_ns < self.measure_from_ns {
            return;
        }
        self.chain.frame(f);
        self.frames_seen += 1;
        if raw == 0 {
            if f.trigger_sensor != u32::MAX {
                self.untimed_frames += 1;
            }
            return;
        }
        self.push("raw→frame", f.t_pub_ns as i64 - raw as i64);
    }

    pub fn prediction(&mut self, p: &Prediction) {
        if p.role != role::ACTIVE {
            return;
        }
        let (fi, raw) = self.frames[p.frame_index as usize % RING];
        let raw = if fi == p.frame_index { raw } else { 0 };
        self.preds[p.frame_index as usize % RING] = (p.frame_index, p.t_pub_ns, raw);
        if p.t_pub_ns < self.measure_from_ns {
            return;
        }
        self.chain.prediction(p);
        self.predictions_seen += 1;
        self.push("compute", p.compute_ns as i64);
        if raw != 0 {
            self.push("raw→prediction", p.t_pub_ns as i64 - raw as i64);
        }
    }

    pub fn command(&mut self, c: &AssistCommand) {
        if c.t_written_ns < self.measure_from_ns {
            return;
        }
        self.chain.command(c);
        self.commands_seen += 1;
        let due = c.t_in_ns.max(c.t_send_planned_ns);
        let send = c.t_written_ns as i64 - due as i64;
        self.push("actuator send", send);
        let (fi, t_pred, raw) = self.preds[c.frame_index as usize % RING];
        if fi != c.frame_index || t_pred == 0 {
            return;
        }
        let to_act = c.t_in_ns as i64 - t_pred as i64;
        self.push("prediction→actuator", to_act);
        if raw != 0 && to_act >= 0 && send >= 0 {
            self.push("chain", t_pred as i64 - raw as i64 + to_act + send);
        }
    }

    pub fn actuator_event(&mut self, e: &ActuatorEvent) {
        if e.t_host_ns >= self.measure_from_ns {
            self.chain.actuator_event(e);
        }
    }

    /// The summaries: [`HOPS`] (with `frame→prediction` from [`Chain`]) and the extra hops.
    pub fn summaries(
        &self,
    ) -> (
        BTreeMap<&'static str, Summary>,
        BTreeMap<&'static str, Summary>,
    ) {
        let mut hops: BTreeMap<&'static str, Summary> =
            self.hops.iter().map(|(k, v)| (*k, v.summary())).collect();
        hops.insert(
            "frame→prediction",
            self.chain.summary(Hop::FrameToPrediction),
        );
        let probe = [
            Hop::MeasureToReceive,
            Hop::ReceiveToFrame,
            Hop::SendLateness,
            Hop::CommandToMotor,
        ]
        .into_iter()
        .map(|h| (h.name(), self.chain.summary(h)))
        .collect();
        (hops, probe)
    }
}

/// The pipeline of the benchmark: the three services, no restarts, on `prefix`.
pub fn pipeline(cfg: &ChainConfig, plan: &ChainPlan, prefix: &str) -> Result<Pipeline, BenchError> {
    let mut text = String::from("[supervisor]\nready_timeout_ms = 20000\nstop_grace_ms = 3000\n");
    for s in SERVICES {
        text.push_str(&format!(
            "[[service]]\nname = \"{s}\"\ncommand = \"exo-{s}\"\nrestart = \"never\"\n"
        ));
    }
    let mut p = Pipeline::from_str(&text, "exo-bench pipeline")?;
    p.set_bus_prefix(prefix);
    p.log_dir = plan.log_dir.clone();
    for s in &mut p.services {
        if let Some(dir) = &plan.bin_dir {
            s.command = dir.join(&s.command).to_string_lossy().into_owned();
        }
        match s.name.as_str() {
            "actuate" => s.args = vec!["--board".into(), "emulated".into()],
            "predict" => {
                if let ModelChoice::File(m) = &plan.model {
                    s.args = vec!["--model".into(), m.to_string_lossy().into_owned()];
                }
            }
            _ => {}
        }
        s.tuning = cfg.tuning.clone();
        if let Some(spin) = &cfg.spin {
            if s.name == spin.service {
                s.tuning.cpu_affinity = vec![spin.cpu];
                s.env.insert(
                    exo_shared::runner::WAIT_ENV.to_string(),
                    exo_shared::runner::WaitMode::Spin.name().to_string(),
                );
            } else {
                s.tuning.cpu_affinity = spin.others.clone();
            }
        }
        // The benchmark itself logs at warn (see main); the services keep their usual level.
        s.env.insert("RUST_LOG".into(), "info".into());
    }
    p.validate()?;
    Ok(p)
}

/// Confines every thread of this process that exists now to `cpus`; returns the previous
/// mask of the calling thread to restore. Threads started later inherit the mask of their
/// creator (the publisher then sets its own).
fn confine(cpus: &[usize]) -> Result<Option<libc::cpu_set_t>, BenchError> {
    if cpus.is_empty() {
        return Ok(None);
    }
    // SAFETY: zeroed cpu_set_t is the empty set; the calls fill or read valid sets.
    unsafe {
        let mut old: libc::cpu_set_t = std::mem::zeroed();
        libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut old);
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        set_all_threads(&set)?;
        Ok(Some(old))
    }
}

fn set_all_threads(set: &libc::cpu_set_t) -> Result<(), BenchError> {
    let tasks =
        std::fs::read_dir("/proc/self/task").map_err(BenchError::io("listing /proc/self/task"))?;
    for t in tasks.flatten() {
        if let Some(tid) = t.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) {
            // SAFETY: a valid set for a thread of this process.
            let r = unsafe {
                libc::sched_setaffinity(tid, std::mem::size_of::<libc::cpu_set_t>(), set)
            };
            if r != 0 {
                return Err(BenchError::io("sched_setaffinity of the benchmark")(
                    std::io::Error::last_os_error(),
                ));
            }
        }
    }
    Ok(())
}

/// Counters and timings of the publisher thread.
#[derive(Debug, Default, Clone)]
pub struct Published {
    pub imu: u64,
    pub plantar: u64,
    /// Wake-ups of the subscribers (one per radio packet).
    pub bursts: u64,
    /// Per packet: receipt time → the publisher ready to send it, ns: the wake-up error of its
    /// sleep, or more when the thread was held up (preempted, or its virtual CPU not running).
    pub late: Samples,
    /// Per packet: first sample stamped → last notify returned, ns.
    pub packet_publish: Samples,
}

/// Applies the scheduling knobs of `t` to the calling thread; returns what was refused.
fn tune_this_thread(t: &Tuning) -> Vec<String> {
    let mut refused = Vec::new();
    if !t.cpu_affinity.is_empty() {
        // SAFETY: zeroed cpu_set_t is the empty set; CPUs below CPU_SETSIZE (validated by the
        // pipeline); pid 0 = the calling thread.
        let r = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for &c in &t.cpu_affinity {
                libc::CPU_SET(c, &mut set);
            }
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
        };
        if r != 0 {
            refused.push(format!(
                "bench publisher: cpu_affinity {:?}: {}",
                t.cpu_affinity,
                std::io::Error::last_os_error()
            ));
        }
    }
    if let Some(p) = t.realtime_priority {
        let param = libc::sched_param {
            sched_priority: libc::c_int::from(p),
        };
        // SAFETY: a valid sched_param; pid 0 = the calling thread.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
            refused.push(format!(
                "bench publisher: realtime_priority {p}: {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    refused
}

/// What the publisher threads report when they are up.
struct PublisherStarted {
    /// The publisher (acquire role).
    tid: i32,
    /// The simulation feeding it.
    sim_tid: i32,
    refused: Vec<String>,
}

type Handle<T> = std::thread::JoinHandle<Result<T, BenchError>>;

/// Samples the simulation may run ahead of the publisher (about 1.7 s at 2400 samples/s).
const LOOKAHEAD: usize = 4096;

/// Two threads in the role of `exo-acquire --source sim`:
/// * the *simulation* ([`sim::RawStream`], the subject walking the paper's protocol) runs ahead
///   in a thread of its own with the normal scheduler, so its occasional long steps (a new
///   trial's gait is computed at once) never hold up the real-time threads;
/// * the *publisher* sleeps until each radio packet's receipt time, sends its samples (each
///   stamp also goes to `stamps`) and notifies once per packet, like
///   [`exo_acquire::publish::run`]. It gets the configuration's tuning, as acquire would from
///   the pipeline file.
///
/// `exo_acquire::publish::run` pulls samples from the lazy stream between the sends of one
/// packet, so there the simulation of the next packet delays the notify of the current one;
/// a real receiver decodes a packet at once, which is what this models.
#[allow(clippy::too_many_arguments)]
fn spawn_publisher(
    prefix: String,
    seed: u64,
    measure_from_ns: u64,
    until_ns: u64,
    stop: Shutdown,
    stamps: Arc<RawStamps>,
    tuning: Tuning,
) -> Result<(Handle<Published>, Handle<()>, PublisherStarted), BenchError> {
    let (samples_tx, samples_rx) = std::sync::mpsc::sync_channel::<sim::RawSample>(LOOKAHEAD);
    let (tid_tx, tid_rx) = std::sync::mpsc::channel();
    let start = clock::now_ns() + 100_000_000;
    let sim_stop = stop.clone();
    let simulation = std::thread::Builder::new()
        .name("bench-sim".into())
        .spawn(move || {
            let _ = tid_tx.send(sys::gettid());
            let subject = sim::SubjectParams::generate(seed, 0);
            let plans = sim::paper_protocol(seed, &subject);
            for sample in sim::RawStream::new(&subject, plans, seed, start, true) {
                if sim_stop.requested() || samples_tx.send(sample).is_err() {
                    break; // the publisher is done
                }
            }
            Ok(())
        })
        .map_err(BenchError::io("starting the simulation thread"))?;
    let sim_tid = tid_rx
        .recv_timeout(Duration::from_secs(5))
        .map_err(|_| BenchError::Failed {
            what: "simulation thread".into(),
            detail: "did not start".into(),
        })?;

    let (tx, rx) = std::sync::mpsc::channel();
    let publisher = std::thread::Builder::new()
        .name("bench-acquire".into())
        .spawn(move || {
            let refused = tune_this_thread(&tuning);
            let _ = tx.send((sys::gettid(), refused));
            let bus = Bus::open_with_prefix("bench-acquire", &prefix)?;
            let imu = bus.publisher(&topics::IMU)?;
            let plantar = bus.publisher(&topics::PLANTAR)?;
            let mut n = Published::default();
            let mut burst: Vec<sim::RawSample> = Vec::with_capacity(64);
            let next = |rx: &std::sync::mpsc::Receiver<sim::RawSample>| loop {
                match rx.recv_timeout(Duration::from_millis(100)) {
                    Ok(s) => return Some(s),
                    Err(std::sync::mpsc::RecvTimeoutError::Timeout) if !stop.requested() => {}
                    Err(_) => return None,
                }
            };
            let mut ahead = next(&samples_rx);
            while let Some(first) = ahead.take() {
                if stop.requested() {
                    break;
                }
                // One packet: every sample received at the same instant.
                burst.clear();
                let due = first.t_recv_ns().max(start);
                burst.push(first);
                while let Some(s) = next(&samples_rx) {
                    if s.t_recv_ns().max(start) <= due {
                        burst.push(s);
                    } else {
                        ahead = Some(s);
                        break;
                    }
                }
                if due > until_ns {
                    break;
                }
                clock::sleep_until_ns(due);
                let t_awake = clock::now_ns();
                if due >= measure_from_ns {
                    n.late.push(t_awake.saturating_sub(due));
                }
                let (mut any_imu, mut any_plantar) = (false, false);
                for sample in &burst {
                    match *sample {
                        sim::RawSample::Imu(v) => {
                            imu.send_stamped_quiet(v, |v, now| {
                                v.t_pub_ns = now;
                                stamps.put(v.sensor as usize, v.seq, now);
                            })?;
                            any_imu = true;
                            n.imu += 1;
                        }
                        sim::RawSample::Plantar(v) => {
                            plantar.send_stamped_quiet(v, |v, now| {
                                v.t_pub_ns = now;
                                stamps.put(MAX_IMUS + v.foot as usize, v.seq, now);
                            })?;
                            any_plantar = true;
                            n.plantar += 1;
                        }
                    }
                }
                // Wake the subscribers once per packet.
                if any_imu {
                    imu.notify()?;
                }
                if any_plantar {
                    plantar.notify()?;
                }
                if due >= measure_from_ns {
                    n.packet_publish.push(clock::now_ns() - t_awake);
                }
                n.bursts += 1;
            }
            Ok(n)
        })
        .map_err(BenchError::io("starting the publisher thread"))?;
    let (tid, refused) =
        rx.recv_timeout(Duration::from_secs(5))
            .map_err(|_| BenchError::Failed {
                what: "publisher thread".into(),
                detail: "did not start".into(),
            })?;
    Ok((
        publisher,
        simulation,
        PublisherStarted {
            tid,
            sim_tid,
            refused,
        },
    ))
}

struct Observers {
    frames: exo_shared::bus::Sub<Frame>,
    preds: exo_shared::bus::Sub<Prediction>,
    cmds: exo_shared::bus::Sub<AssistCommand>,
    events: exo_shared::bus::Sub<ActuatorEvent>,
}

impl Observers {
    fn drain(&self, c: &mut Correlator) -> Result<(), BenchError> {
        self.frames.drain(|f| c.frame(f))?;
        self.preds.drain(|p| c.prediction(p))?;
        self.cmds.drain(|m| c.command(m))?;
        self.events.drain(|e| c.actuator_event(e))?;
        Ok(())
    }
}

/// One run of one configuration. Starts and stops everything; the bus prefix is removed
/// afterwards whatever happened.
pub fn run(
    cfg: &ChainConfig,
    plan: &ChainPlan,
    shutdown: &Shutdown,
) -> Result<ChainRun, BenchError> {
    let prefix = sys::unique_prefix();
    let restore = confine(&cfg.bench_cpus)?;
    let r = run_on(cfg, plan, shutdown, &prefix);
    if let Some(old) = restore {
        let _ = set_all_threads(&old);
    }
    let left = sys::remove_bus(&prefix);
    if !left.is_empty() {
        tracing::warn!(
            "bus {prefix:?}: {} file(s) could not be removed",
            left.len()
        );
    }
    r
}

fn run_on(
    cfg: &ChainConfig,
    plan: &ChainPlan,
    shutdown: &Shutdown,
    prefix: &str,
) -> Result<ChainRun, BenchError> {
    let load1 = sys::load1();
    let pipeline = pipeline(cfg, plan, prefix)?;
    let bus = Bus::open_with_prefix("bench-observer", prefix)?;
    let obs = Observers {
        frames: bus.observer(&topics::FRAMES, 128)?,
        preds: bus.observer(&topics::PREDICTIONS, 128)?,
        cmds: bus.observer(&topics::COMMANDS, 64)?,
        events: bus.observer(&topics::ACTUATOR_EVENTS, 256)?,
    };
    let mut sup = Supervisor::start_with(pipeline, shutdown)?;
    let mut out = ChainRun {
        load1,
        ..ChainRun::default()
    };
    for ev in sup.poll()? {
        if let SupervisorEvent::TuningNotApplied { .. } = ev {
            out.warnings.push(ev.to_string());
        }
    }
    let pids: Vec<(String, u32)> = sup
        .status()
        .into_iter()
        .filter_map(|s| s.pid.map(|p| (s.name, p)))
        .collect();
    for (name, pid) in &pids {
        out.applied.push((
            name.clone(),
            sys::sched_of(*pid).unwrap_or_else(|e| e.to_string()),
            sys::cpus_of(*pid).unwrap_or_else(|e| e.to_string()),
        ));
    }

    let t0 = clock::now_ns();
    let measure_from = t0 + plan.warmup.as_nanos() as u64;
    let end = measure_from + plan.duration.as_nanos() as u64;
    let stop = Shutdown::never();
    // The publisher goes on past `end` (until stopped): its thread must still exist for the
    // final CPU snapshot.
    let stamps = Arc::new(RawStamps::new());
    let (publisher, simulation, started) = spawn_publisher(
        prefix.to_string(),
        plan.seed,
        measure_from,
        end + 5_000_000_000,
        stop.clone(),
        stamps.clone(),
        cfg.tuning.clone(),
    )?;
    let pub_tid = started.tid;
    out.warnings.extend(started.refused);
    out.applied.push((
        "bench publisher".into(),
        sys::thread_sched(pub_tid).unwrap_or_else(|e| e.to_string()),
        sys::thread_cpus(pub_tid).unwrap_or_else(|e| e.to_string()),
    ));
    let mut c = Correlator::new(stamps);
    c.measure_from_ns = measure_from;

    let result = (|| -> Result<(), BenchError> {
        let mut cpu0: Option<(u64, Vec<u64>, sys::CpuTimes)> = None;
        let stats: Vec<String> = pids
            .iter()
            .map(|(_, p)| sys::process_stat(*p))
            .chain([sys::thread_stat(pub_tid), sys::thread_stat(started.sim_tid)])
            .collect();
        let snapshot = || -> Result<Vec<u64>, BenchError> {
            stats
                .iter()
                .map(|p| sys::cpu_ticks(p).map_err(BenchError::from))
                .collect()
        };
        loop {
            if shutdown.requested() {
                return Err(BenchError::Interrupted);
            }
            let now = clock::now_ns();
            if now >= end {
                break;
            }
            if cpu0.is_none() && now >= measure_from {
                cpu0 = Some((now, snapshot()?, sys::CpuTimes::now()?));
            }
            obs.frames.wait(Duration::from_millis(20))?;
            obs.drain(&mut c)?;
            for ev in sup.poll()? {
                match &ev {
                    SupervisorEvent::Exited { service, .. } => {
                        return Err(BenchError::Failed {
                            what: format!("service {service}"),
                            detail: format!(
                                "{ev}; see {}",
                                plan.log_dir.join(format!("{service}.log")).display()
                            ),
                        });
                    }
                    SupervisorEvent::TuningNotApplied { .. } => out.warnings.push(ev.to_string()),
                    _ => {}
                }
            }
        }
        let t1 = clock::now_ns();
        let ticks1 = snapshot()?;
        let machine1 = sys::CpuTimes::now()?;
        if let Some((t0c, ticks0, machine0)) = cpu0 {
            (out.machine_idle_percent, out.steal_percent) = machine1.since(&machine0);
            let hz = sys::clock_ticks() as f64;
            let wall = (t1 - t0c) as f64 * 1e-9;
            let names = pids.iter().map(|(n, _)| n.clone()).chain([
                "bench publisher (acquire role)".to_string(),
                "bench simulation (not in a real pipeline)".to_string(),
            ]);
            for ((name, a), b) in names.zip(&ticks0).zip(&ticks1) {
                let percent = (b.saturating_sub(*a)) as f64 / hz / wall * 100.0;
                out.cpu.push(CpuUse { name, percent });
            }
            out.cpu_services_percent = out.cpu[..pids.len()].iter().map(|u| u.percent).sum();
        }
        Ok(())
    })();
    stop.request();
    let published = publisher.join();
    let _ = simulation.join();
    // Whatever is still in flight.
    let _ = obs.drain(&mut c);
    let report = sup.stop()?;
    for (name, e) in &report.errors {
        tracing::warn!("stopping {name}: {e}");
    }
    drop(obs);
    drop(bus);
    result?;
    match published {
        Ok(Ok(n)) => {
            tracing::debug!(
                imu = n.imu,
                plantar = n.plantar,
                bursts = n.bursts,
                "published"
            );
            out.probe_hops
                .insert("publisher lateness (acquire)", n.late.summary());
            out.probe_hops
                .insert("packet publish (acquire)", n.packet_publish.summary());
        }
        Ok(Err(e)) => return Err(e),
        Err(_) => {
            return Err(BenchError::Failed {
                what: "publisher thread".into(),
                detail: "panicked".into(),
            });
        }
    }
    let (hops, probe) = c.summaries();
    out.hops = hops;
    out.probe_hops.extend(probe);
    out.frames = c.frames_seen;
    out.predictions = c.predictions_seen;
    out.commands = c.commands_seen;
    out.untimed_frames = c.untimed_frames;
    Ok(out)
}

/// Writes a random model of the paper's shape (n = 20, s = 20, LSTM 32, FC 16) to `path`.
pub fn write_random_model(path: &Path) -> Result<(), BenchError> {
    let model = exo_predict::model::testing::random_model(20, 20, 2, 32, &[16], 7);
    model.save(path).map_err(|e| BenchError::Failed {
        what: format!("writing the model {}", path.display()),
        detail: e.to_string(),
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;
    use exo_shared::runner::WAIT_ENV;

    const US: u64 = 1_000;

    #[test]
    fn hops_from_stamps() {
        let raw = Arc::new(RawStamps::new());
        let mut c = Correlator::new(raw.clone());
        c.measure_from_ns = 1;
        raw.put(1, 77, 1_000 * US); // IMU 1
        raw.put(MAX_IMUS + 1, 5, 1_005 * US); // right insole
        // A slot reused by a later sequence number does not answer for the old one.
        raw.put(0, 3, 7);
        raw.put(0, 3 + RAW_RING as u64, 8);
        assert_eq!(raw.get(0, 3), None);
        assert_eq!(raw.get(0, 3 + RAW_RING as u64), Some(8));

        let mut f = Frame::zeroed();
        f.index = 9;
        f.trigger_sensor = 1;
        f.trigger_seq = 77;
        f.t_pub_ns = 1_030 * US;
        c.frame(&f);
        // A frame triggered by the right insole.
        let mut g = f;
        g.index = 10;
        g.trigger_sensor = 0x101;
        g.trigger_seq = 5;
        g.t_pub_ns = 1_045 * US;
        c.frame(&g);
        // A frame whose trigger was never observed.
        let mut h = f;
        h.index = 11;
        h.trigger_seq = 78;
        c.frame(&h);

        let mut p = Prediction::zeroed();
        p.frame_index = 9;
        p.t_pub_ns = 1_080 * US;
        p.compute_ns = 12 * US;
        c.prediction(&p);
        let mut cmd = AssistCommand::zeroed();
        cmd.frame_index = 9;
        cmd.t_in_ns = 1_100 * US;
        cmd.t_send_planned_ns = 100_000 * US;
        cmd.t_written_ns = 100_070 * US;
        c.command(&cmd);

        let (hops, _) = c.summaries();
        assert_eq!(hops["raw→frame"].count, 2);
        assert_eq!(hops["raw→frame"].max_ns, 40 * US);
        assert_eq!(hops["raw→frame"].mean_ns, 35.0 * US as f64);
        assert_eq!(hops["compute"].p50_ns, 12 * US);
        assert_eq!(hops["raw→prediction"].p50_ns, 80 * US);
        assert_eq!(hops["frame→prediction"].p50_ns, 50 * US);
        assert_eq!(hops["prediction→actuator"].p50_ns, 20 * US);
        assert_eq!(hops["actuator send"].p50_ns, 70 * US);
        // 80 + 20 + 70: the planned wait is not software latency.
        assert_eq!(hops["chain"].p50_ns, 170 * US);
        assert_eq!(c.untimed_frames, 1);
        assert_eq!(
            (c.frames_seen, c.predictions_seen, c.commands_seen),
            (3, 1, 1)
        );
    }

    #[test]
    fn warmup_messages_are_not_timed_and_late_sends_count_from_receipt() {
        let mut c = Correlator::new(Arc::new(RawStamps::new()));
        c.measure_from_ns = 1_000 * US;
        let mut f = Frame::zeroed();
        f.index = 1;
        f.trigger_sensor = u32::MAX;
        f.t_pub_ns = 999 * US;
        c.frame(&f);
        assert_eq!(c.frames_seen, 0);
        // A command sent at once (its planned time had passed): counted from receipt.
        let mut p = Prediction::zeroed();
        p.frame_index = 2;
        p.t_pub_ns = 2_000 * US;
        c.prediction(&p);
        let mut cmd = AssistCommand::zeroed();
        cmd.frame_index = 2;
        cmd.t_in_ns = 2_010 * US;
        cmd.t_send_planned_ns = 1_500 * US;
        cmd.t_written_ns = 2_050 * US;
        c.command(&cmd);
        let (hops, _) = c.summaries();
        assert_eq!(hops["actuator send"].p50_ns, 40 * US);
        assert_eq!(hops["chain"].count, 0, "no raw stamp for frame 2");
    }

    #[test]
    fn trigger_devices() {
        assert_eq!(RawStamps::device_of_trigger(0), Some(0));
        assert_eq!(RawStamps::device_of_trigger(0x100), Some(MAX_IMUS));
        assert_eq!(RawStamps::device_of_trigger(0x101), Some(MAX_IMUS + 1));
        assert_eq!(RawStamps::device_of_trigger(0x102), None);
        assert_eq!(RawStamps::device_of_trigger(u32::MAX), None);
    }

    #[test]
    fn the_pipeline_carries_model_bins_and_tuning() {
        let cfg = ChainConfig {
            name: "rt".into(),
            tuning: Tuning {
                realtime_priority: Some(40),
                cpu_affinity: vec![1],
                lock_memory: false,
            },
            bench_cpus: vec![],
            spin: None,
        };
        let plan = ChainPlan {
            duration: Duration::from_secs(1),
            warmup: Duration::from_secs(1),
            model: ModelChoice::File("/m/x.safetensors".into()),
            bin_dir: Some("/opt/exo/bin".into()),
            log_dir: "/tmp/logs".into(),
            seed: 1,
        };
        let p = pipeline(&cfg, &plan, "xbtest_").unwrap();
        let names: Vec<&str> = p.services.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, SERVICES);
        assert_eq!(p.bus_prefix, "xbtest_");
        assert_eq!(p.services[0].args, ["--board", "emulated"]);
        assert_eq!(p.services[1].args, ["--model", "/m/x.safetensors"]);
        assert_eq!(p.services[2].command, "/opt/exo/bin/exo-resample");
        assert!(p.services.iter().all(|s| s.tuning == cfg.tuning));
        assert!(p.services.iter().all(|s| !s.env.contains_key(WAIT_ENV)));

        // Spin mode: the predictor alone on its CPU, busy-polling; the others elsewhere.
        let cfg = ChainConfig {
            name: "spin".into(),
            tuning: Tuning::default(),
            bench_cpus: vec![0],
            spin: Some(Spin {
                service: "predict",
                cpu: 1,
                others: vec![0],
            }),
        };
        let p = pipeline(&cfg, &plan, "xbtest_").unwrap();
        for s in &p.services {
            let spins = s.name == "predict";
            assert_eq!(
                s.tuning.cpu_affinity,
                if spins { [1] } else { [0] },
                "{}",
                s.name
            );
            assert_eq!(
                s.env.get(WAIT_ENV).map(String::as_str),
                spins.then_some("spin"),
                "{}",
                s.name
            );
        }
    }
}
