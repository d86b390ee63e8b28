//! A software TSND151 on a pseudo-terminal.
//!
//! [`TsndEmulator::spawn`] creates a pty pair; a thread ([`exo_shared::pty`]) owns the master
//! side and plays the sensor, and the driver opens the returned slave path exactly like
//! `/dev/rfcomm0`. The
//! emulator:
//!
//! * answers the command set the driver uses (device info, set/get clock, accel+gyro method,
//!   ranges, state, battery, start, stop) and refuses settings while measuring, like the real
//!   sensor;
//! * keeps its own clock: what 0x11 set, running `drift_ppm` fast, read back truncated to the
//!   millisecond by 0x12;
//! * streams 0x80 events at the configured period and averaging from the simulated subject
//!   ([`crate::sim::Walker`]: the noiseless truth of the shank IMU, plus the subject's sensor
//!   bias and, if enabled, white noise), clamped to the configured ranges and quantised to the
//!   wire units; events are written in bursts every `burst_ms`, as Bluetooth delivers them;
//! * injects faults into data frames ([`Faults`]): garbage bytes (sometimes including a false
//!   header) before a frame, a wrong BCC, a dropped byte;
//! * logs every data frame it sent ([`SentSample`]: tick, the values before quantisation, the
//!   raw wire values, whether it was corrupted), so tests can check that the driver decoded
//!   exactly what was sent and never published a corrupted frame.
//!
//! A pty has no baud timing; the emulator does not add wire delay (the link latency of SPP is
//! not modelled). The handle stops the thread when dropped.

use std::collections::VecDeque;
use std::io::Write;
use std::sync::Arc;
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serialport::{SerialPort, TTYPort};

use exo_shared::clock;
use exo_shared::pty::{self, PtyError};

use super::protocol::{
    self, AccRange, AgsEvent, AgsMethod, Command, Decoder, DecoderStats, DeviceClock, DeviceInfo,
    GyroRange, Reply, TICKS_PER_DAY, state,
};
use crate::sim::{self, SubjectParams, TrialPlan, Walker};

/// Fault injection into data frames (0 = off for every field).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Faults {
    /// Write 1–8 garbage bytes before every Nth data frame (a third of the time starting with a
    /// false `0x9A 0x80` header).
    pub garbage_every: u32,
    /// Corrupt the BCC of every Nth data frame.
    pub bad_bcc_every: u32,
    /// Drop one byte (a parameter or the BCC) of every Nth data frame.
    pub drop_byte_every: u32,
}

/// Settings of the emulated sensor.
#[derive(Debug, Clone)]
pub struct EmulatorConfig {
    /// Which shank the sensor is on (0 = left, 1 = right): which leg of the walker it follows.
    pub side: usize,
    /// Simulated population seed and subject index (as `exo-acquire --seed --subject-index`).
    pub seed: u64,
    pub subject_index: usize,
    /// Add the simulated white noise (the subject's bias is always added).
    pub noise: bool,
    /// The sensor clock runs this much fast (ppm; negative = slow).
    pub drift_ppm: f64,
    /// Sensor clock before the host sets it, ms since 2000 (a sensor whose clock was never
    /// set, or set on another day).
    pub initial_clock_ms: u64,
    /// Serial number reported by 0x10 (10 ASCII characters).
    pub serial: [u8; 10],
    /// Data frames are written in bursts this often.
    pub burst_ms: u32,
    pub faults: Faults,
    /// Seed of the fault positions and of the noise.
    pub fault_seed: u64,
    /// Data frames kept in the sent log (oldest dropped beyond this).
    pub log_capacity: usize,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        Self {
            side: 0,
            seed: 1,
            subject_index: 0,
            noise: true,
            drift_ppm: 35.0,
            initial_clock_ms: 631_152_000_000, // 2020-01-01
            serial: *b"AP09000001",
            burst_ms: 5,
            faults: Faults::default(),
            fault_seed: 7,
            log_capacity: 200_000,
        }
    }
}

/// One data frame as the emulator sent it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SentSample {
    /// Sensor clock of the sample, ms since 2000 (the tick is this modulo one day).
    pub device_ms: u64,
    /// Host time at which the sensor clock read `device_ms` (the true measurement time).
    pub t_due_ns: u64,
    /// The values before quantisation: m/s² and rad/s.
    pub acc: [f64; 3],
    pub gyr: [f64; 3],
    /// What went on the wire.
    pub event: AgsEvent,
    /// A fault was injected into this frame (it must never be published).
    pub corrupted: bool,
}

/// Counters of the emulator.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct EmulatorStats {
    pub decoder: DecoderStats,
    pub commands: u64,
    pub refused: u64,
    pub data_frames: u64,
    pub corrupted_frames: u64,
    pub garbage_bytes: u64,
    pub starts: u64,
    pub stops: u64,
    pub clock_sets: u64,
    pub tx_errors: u64,
}

/// Why the emulator could not start.
#[derive(Debug, thiserror::Error)]
pub enum EmulatorError {
    #[error(transparent)]
    Pty(#[from] PtyError),
    #[error("invalid emulator setting: {0}")]
    Config(String),
}

#[derive(Default)]
struct Inner {
    log: VecDeque<SentSample>,
    stats: EmulatorStats,
    measuring: bool,
    faults: Faults,
}

/// What the emulator thread and its handle share.
type Shared = pty::State<Inner>;

/// Entry point: see [`TsndEmulator::spawn`].
pub struct TsndEmulator;

/// Controls a running emulator; dropping it stops the thread.
pub struct EmulatorHandle {
    shared: Arc<Shared>,
    thread: pty::Thread,
    path: String,
}

impl EmulatorHandle {
    /// The pty slave path the driver opens.
    pub fn path(&self) -> &str {
        &self.path
    }

    pub fn stats(&self) -> EmulatorStats {
        self.shared.lock().stats
    }

    /// A copy of the sent log.
    pub fn sent(&self) -> Vec<SentSample> {
        self.shared.lock().log.iter().copied().collect()
    }

    pub fn is_measuring(&self) -> bool {
        self.shared.lock().measuring
    }

    /// Changes the fault injection from now on.
    pub fn set_faults(&self, f: Faults) {
        self.shared.lock().faults = f;
    }

    /// Stops the thread and waits for it.
    pub fn stop(&mut self) {
        self.thread.stop();
    }
}

impl TsndEmulator {
    /// Starts an emulated sensor; returns its handle (with the slave path).
    pub fn spawn(cfg: EmulatorConfig) -> Result<EmulatorHandle, EmulatorError> {
        if cfg.side > 1 {
            return Err(EmulatorError::Config(format!(
                "side must be 0 (left) or 1 (right), got {}",
                cfg.side
            )));
        }
        if !cfg.drift_ppm.is_finite() || cfg.drift_ppm.abs() > 1000.0 {
            return Err(EmulatorError::Config(format!(
                "drift must be within ±1000 ppm, got {}",
                cfg.drift_ppm
            )));
        }
        let (master, slave, path) = pty::pair()?;
        let shared = Arc::new(pty::State::new(Inner {
            faults: cfg.faults,
            ..Inner::default()
        }));
        let sensor = Sensor::new(cfg, master, slave, shared.clone());
        let thread = pty::Thread::spawn("tsnd-emulator", sensor)?;
        Ok(EmulatorHandle {
            shared,
            thread,
            path,
        })
    }
}

/// The walk the sensor follows: the paper's protocol of the configured subject, cycling.
struct Truth {
    subject: SubjectParams,
    plans: Vec<TrialPlan>,
    seed: u64,
    cycle: u64,
    plan: usize,
    walker: Walker,
    /// Measurement time where the current trial began, s.
    t_trial0: f64,
}

impl Truth {
    fn new(seed: u64, index: usize) -> Self {
        let subject = SubjectParams::generate(seed, index);
        let plans = sim::paper_protocol(seed, &subject);
        let walker = Walker::new(&subject, &plans[0], seed);
        Self {
            subject,
            plans,
            seed,
            cycle: 0,
            plan: 0,
            walker,
            t_trial0: 0.0,
        }
    }

    /// Truth of shank `side` at `t` s after the measurement started (monotonic calls).
    fn imu(&mut self, side: usize, t: f64) -> ([f64; 3], [f64; 3]) {
        while t - self.t_trial0 >= self.walker.duration_s() && self.walker.duration_s() > 0.0 {
            self.t_trial0 += self.walker.duration_s();
            self.plan += 1;
            if self.plan == self.plans.len() {
                self.plan = 0;
                self.cycle += 1;
            }
            let seed = sim::RawStream::cycle_seed(self.seed, self.cycle);
            self.walker = Walker::new(&self.subject, &self.plans[self.plan], seed);
        }
        let (a, g) = self.walker.imu(side, t - self.t_trial0);
        let ab = self.subject.acc_bias[side];
        let gb = self.subject.gyr_bias[side];
        (
            std::array::from_fn(|i| f64::from(a[i]) + ab[i]),
            std::array::from_fn(|i| f64::from(g[i]) + gb[i]),
        )
    }
}

struct Sensor {
    cfg: EmulatorConfig,
    master: TTYPort,
    /// Held open so the master never sees EIO while the driver has the slave closed.
    _slave: TTYPort,
    shared: Arc<Shared>,
    decoder: Decoder,
    rng: ChaCha8Rng,
    truth: Truth,
    // Clock: device_ms(h) = base_device_ms + (h − base_host_ns) · (1 + drift) / 1e6.
    base_device_ms: f64,
    base_host_ns: u64,
    method: AgsMethod,
    acc_range: AccRange,
    gyro_range: GyroRange,
    measuring: bool,
    /// Device time of the measurement start and of the next sample, ms.
    start_ms: u64,
    next_sample_ms: u64,
    next_burst_ns: u64,
    frame_index: u64,
    stats: EmulatorStats,
    out: Vec<u8>,
    pending_log: Vec<SentSample>,
}

const MS: u64 = 1_000_000;

impl pty::Device for Sensor {
    fn port(&mut self) -> &mut TTYPort {
        &mut self.master
    }

    /// A burst of events when one is due, then what changed goes to the handle.
    fn tick(&mut self, now: u64) -> u64 {
        if self.measuring && now >= self.next_burst_ns {
            self.stream(now);
            self.next_burst_ns = now + u64::from(self.cfg.burst_ms.max(1)) * MS;
        }
        self.publish();
        if self.measuring {
            self.next_burst_ns
        } else {
            now + 5 * MS
        }
    }

    fn on_bytes(&mut self, bytes: &[u8], _t_ns: u64) {
        self.receive(bytes);
    }

    fn finish(&mut self) {
        self.publish();
    }
}

impl Sensor {
    fn new(cfg: EmulatorConfig, master: TTYPort, slave: TTYPort, shared: Arc<Shared>) -> Self {
        let now = clock::now_ns();
        Self {
            rng: ChaCha8Rng::seed_from_u64(cfg.fault_seed),
            truth: Truth::new(cfg.seed, cfg.subject_index),
            base_device_ms: cfg.initial_clock_ms as f64,
            base_host_ns: now,
            method: AgsMethod {
                period_ms: 10,
                average: 1,
                log_average: 0,
            },
            acc_range: AccRange::G8,
            gyro_range: GyroRange::Dps1000,
            cfg,
            master,
            _slave: slave,
            shared,
            decoder: Decoder::device(),
            measuring: false,
            start_ms: 0,
            next_sample_ms: 0,
            next_burst_ns: 0,
            frame_index: 0,
            stats: EmulatorStats::default(),
            out: Vec::with_capacity(4096),
            pending_log: Vec::with_capacity(64),
        }
    }

    fn drift(&self) -> f64 {
        self.cfg.drift_ppm * 1e-6
    }

    /// Sensor clock at host time `h`, ms (fractional).
    fn device_ms(&self, h: u64) -> f64 {
        self.base_device_ms + (h as f64 - self.base_host_ns as f64) * (1.0 + self.drift()) / 1e6
    }

    /// Host time at which the sensor clock reads `d` ms.
    fn host_of(&self, d: u64) -> u64 {
        let dh = (d as f64 - self.base_device_ms) * 1e6 / (1.0 + self.drift());
        (self.base_host_ns as f64 + dh).max(0.0) as u64
    }

    fn publish(&mut self) {
        let mut inner = self.shared.lock();
        self.stats.decoder = self.decoder.stats();
        inner.stats = self.stats;
        inner.measuring = self.measuring;
        let cap = self.cfg.log_capacity;
        for s in self.pending_log.drain(..) {
            if cap > 0 && inner.log.len() >= cap {
                inner.log.pop_front();
            }
            if cap > 0 {
                inner.log.push_back(s);
            }
        }
    }

    fn send(&mut self, bytes: &[u8]) -> bool {
        let _ = self.master.set_timeout(Duration::from_millis(200));
        match self.master.write_all(bytes) {
            Ok(()) => true,
            Err(e) => {
                self.stats.tx_errors += 1;
                tracing::trace!("tsnd emulator write: {e}");
                false
            }
        }
    }

    fn reply(&mut self, r: Reply) {
        let f = r.encode();
        self.send(f.as_bytes());
    }

    fn receive(&mut self, bytes: &[u8]) {
        let mut cmds: [Option<Command>; 32] = [None; 32];
        let mut n = 0;
        self.decoder.feed(bytes, |f| {
            if n < cmds.len() {
                cmds[n] = Command::parse(f);
                n += 1;
            }
        });
        for c in cmds.into_iter().take(n).flatten() {
            self.on_command(c);
        }
    }

    fn refuse(&mut self) {
        self.stats.refused += 1;
        self.reply(Reply::Ack(false));
    }

    fn on_command(&mut self, c: Command) {
        self.stats.commands += 1;
        let now = clock::now_ns();
        match c {
            Command::DeviceInfo => self.reply(Reply::DeviceInfo(DeviceInfo {
                serial: self.cfg.serial,
                bt_address: [0x00, 0x07, 0x80, 0x51, 0x00, self.cfg.side as u8 + 1],
                firmware: [1, 3, 0, 0],
                model: *b"TSND151\0\0\0",
            })),
            Command::SetClock(c) => match c.ms_since_2000() {
                Some(ms) if !self.measuring => {
                    self.base_device_ms = ms as f64;
                    self.base_host_ns = now;
                    self.stats.clock_sets += 1;
                    self.reply(Reply::Ack(true));
                }
                _ => self.refuse(),
            },
            Command::GetClock => {
                let ms = self.device_ms(now).max(0.0).floor() as u64;
                self.reply(Reply::Clock(DeviceClock::from_ms_since_2000(ms)));
            }
            Command::SetAgsMethod(m) => {
                if self.measuring {
                    self.refuse();
                } else {
                    self.method = m;
                    self.reply(Reply::Ack(true));
                }
            }
            Command::GetAgsMethod => self.reply(Reply::AgsMethod(self.method)),
            Command::SetAccRange(r) => match AccRange::from_code(r) {
                Some(r) if !self.measuring => {
                    self.acc_range = r;
                    self.reply(Reply::Ack(true));
                }
                _ => self.refuse(),
            },
            Command::GetAccRange => self.reply(Reply::AccRange(self.acc_range.code())),
            Command::SetGyroRange(r) => match GyroRange::from_code(r) {
                Some(r) if !self.measuring => {
                    self.gyro_range = r;
                    self.reply(Reply::Ack(true));
                }
                _ => self.refuse(),
            },
            Command::GetGyroRange => self.reply(Reply::GyroRange(self.gyro_range.code())),
            Command::GetBattery => self.reply(Reply::Battery([0x10, 0x0E, 87])),
            Command::GetState => self.reply(Reply::State(if self.measuring {
                state::BT_MEASURING
            } else {
                state::BT_COMMAND
            })),
            Command::Start(s) => {
                if self.measuring || self.method.send_interval_ms() == 0 {
                    self.refuse();
                    return;
                }
                let d = self.device_ms(now).max(0.0).ceil() as u64;
                let c = DeviceClock::from_ms_since_2000(d);
                let mut b = [0u8; 13];
                b[1..7].copy_from_slice(&[c.year, c.month, c.day, c.hour, c.minute, c.second]);
                b[7..13].copy_from_slice(&s.end[1..7]);
                self.reply(Reply::StartAccepted(b));
                self.reply(Reply::Started);
                self.measuring = true;
                self.start_ms = d;
                let interval = u64::from(self.method.send_interval_ms());
                self.next_sample_ms = d + interval;
                self.next_burst_ns = now;
                self.stats.starts += 1;
            }
            Command::Stop => {
                self.reply(Reply::Ack(true));
                if self.measuring {
                    self.measuring = false;
                    self.reply(Reply::Ended(0));
                    self.stats.stops += 1;
                }
            }
            Command::Other(_) => self.refuse(),
        }
    }

    /// Writes every sample whose sensor time has passed.
    fn stream(&mut self, now: u64) {
        let interval = u64::from(self.method.send_interval_ms().max(1));
        let period = u64::from(self.method.period_ms.max(1));
        let avg = u64::from(self.method.average.max(1));
        self.out.clear();
        let faults = self.shared.lock().faults;
        let mut count = 0;
        while self.host_of(self.next_sample_ms) <= now && count < 2000 {
            count += 1;
            let d = self.next_sample_ms;
            self.next_sample_ms += interval;
            // Mean of the averaged sub-samples, each at its own sensor time.
            let (mut acc, mut gyr) = ([0f64; 3], [0f64; 3]);
            for j in 0..avg {
                let t = (d - (avg - 1 - j) * period).saturating_sub(self.start_ms) as f64 * 1e-3;
                let (a, g) = self.truth.imu(self.cfg.side, t);
                for i in 0..3 {
                    acc[i] += a[i];
                    gyr[i] += g[i];
                }
            }
            for i in 0..3 {
                acc[i] /= avg as f64;
                gyr[i] /= avg as f64;
                if self.cfg.noise {
                    acc[i] += sim::NOISE.acc * self.rng.sample::<f64, _>(StandardNormal);
                    gyr[i] += sim::NOISE.gyr * self.rng.sample::<f64, _>(StandardNormal);
                }
            }
            let am = self.acc_range.max_raw();
            let gm = self.gyro_range.max_raw();
            let event = AgsEvent {
                tick_ms: (d % TICKS_PER_DAY) as u32,
                acc: acc.map(|v| protocol::acc_ms2_to_raw(v).clamp(-am, am)),
                gyr: gyr.map(|v| protocol::gyr_rads_to_raw(v).clamp(-gm, gm)),
            };
            let frame = Reply::Ags(event).encode();
            let mut bytes = [0u8; 32];
            let len = frame.as_bytes().len();
            bytes[..len].copy_from_slice(frame.as_bytes());
            self.frame_index += 1;
            let k = self.frame_index;
            let hit = |every: u32| every > 0 && k.is_multiple_of(u64::from(every));
            if hit(faults.garbage_every) {
                let n = self.rng.random_range(1..=8usize);
                let false_header = self.rng.random_range(0..3) == 0;
                for i in 0..n {
                    let b = if false_header && i == 0 {
                        protocol::HEADER
                    } else if false_header && i == 1 {
                        protocol::rsp::AGS
                    } else {
                        self.rng.random::<u8>()
                    };
                    self.out.push(b);
                }
                self.stats.garbage_bytes += n as u64;
            }
            let mut corrupted = false;
            let mut out_len = len;
            if hit(faults.bad_bcc_every) {
                bytes[len - 1] ^= self.rng.random_range(1..=255u8);
                corrupted = true;
            }
            if hit(faults.drop_byte_every) {
                // Any byte after the code (a lost header or code is just garbage).
                let at = self.rng.random_range(2..len);
                bytes.copy_within(at + 1..len, at);
                out_len -= 1;
                corrupted = true;
            }
            if corrupted {
                self.stats.corrupted_frames += 1;
            }
            self.out.extend_from_slice(&bytes[..out_len]);
            self.stats.data_frames += 1;
            self.pending_log.push(SentSample {
                device_ms: d,
                t_due_ns: self.host_of(d),
                acc,
                gyr,
                event,
                corrupted,
            });
        }
        if !self.out.is_empty() {
            let out = std::mem::take(&mut self.out);
            if !self.send(&out) {
                // What reached the wire is unknown: count the burst as corrupted.
                for s in &mut self.pending_log {
                    s.corrupted = true;
                }
            }
            self.out = out;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_settings_are_refused() {
        assert!(matches!(
            TsndEmulator::spawn(EmulatorConfig {
                side: 2,
                ..EmulatorConfig::default()
            }),
            Err(EmulatorError::Config(_))
        ));
        assert!(matches!(
            TsndEmulator::spawn(EmulatorConfig {
                drift_ppm: f64::NAN,
                ..EmulatorConfig::default()
            }),
            Err(EmulatorError::Config(_))
        ));
    }

    #[test]
    fn truth_cycles_through_the_trials() {
        let mut t = Truth::new(1, 0);
        let d = t.walker.duration_s();
        let (a0, _) = t.imu(0, 0.5);
        assert!(a0.iter().all(|v| v.is_finite()));
        let _ = t.imu(0, d + 0.5);
        assert_eq!(t.plan, 1);
        // Quiet standing at a trial start: about 1 g in total.
        let g = (a0[0] * a0[0] + a0[1] * a0[1] + a0[2] * a0[2]).sqrt();
        assert!((g - 9.81).abs() < 1.5, "{g}");
    }
}
