//! Raw samples as the wireless sensors would deliver them: own clocks with offset and drift,
//! packets of several samples, radio latency with jitter, and lost packets.
//!
//! A stream is one session: the sensors are strapped on once, at its start (the
//! [`TrialSensors`] of its first trial), and stay on through every trial and cycle it walks.
//! A dataset's trials ([`super::trial_to_dataset`]) are separate recordings, each with its own
//! strapping. (Until 24 Dec 2026 a stream re-strapped the sensors for every trial, every 30 s
//! of a live run, which no wearer does; a live calibration made in one trial was then wrong in
//! the next.)

use exo_shared::{AssistCommand, ImuSample, MAX_CELLS, PlantarSample, cell, flags};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::sensors::{INSOLE_JITTER_S, InsoleState, TrialSensors};
use super::wearer::{AssistEffect, AssistStats, Wearer};
use super::{NOISE, SubjectParams, TrialPlan, mix};

/// IMU sample period, device clock, ns (1000 Hz).
pub const IMU_PERIOD_NS: u64 = 1_000_000;
/// Insole sample period, device clock, ns (200 Hz).
pub const PLANTAR_PERIOD_NS: u64 = 5_000_000;
/// Number of simulated devices: IMU 0 (left shank), IMU 1 (right shank), left insole, right
/// insole.
pub const DEVICES: usize = 4;
/// `valid_mask` of the simulated insoles: heel, mid and toe.
pub const PLANTAR_VALID_MASK: u32 = (1 << cell::HEEL) | (1 << cell::MID) | (1 << cell::TOE);

pub use exo_shared::raw::Raw as RawSample;

/// How the radio behaves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RadioConfig {
    /// IMU samples per packet, inclusive range (at 1 kHz: a packet every 5–20 ms).
    pub imu_packet: (u32, u32),
    /// Insole samples per packet, inclusive range (at 200 Hz: every 5–20 ms).
    pub plantar_packet: (u32, u32),
    /// Smallest delay from the last sample of a packet to its receipt, ns.
    pub latency_min_ns: u64,
    /// Mean of the exponential jitter added to it, ns.
    pub jitter_mean_ns: u64,
    /// Probability that a packet is delayed by a retransmission (5–20 ms more).
    pub retry_prob: f64,
    /// Probability that a packet is lost (its sequence numbers never arrive).
    pub drop_prob: f64,
    /// Largest clock drift of a device, ppm (each device draws one in ±this).
    pub max_drift_ppm: f64,
    /// Largest error of the host's estimate of a measurement time, ns.
    pub max_time_error_ns: u64,
    /// Sensor noise and biases on (off: the noiseless model, for tests).
    pub noise: bool,
}

impl Default for RadioConfig {
    fn default() -> Self {
        Self {
            imu_packet: (5, 20),
            plantar_packet: (1, 4),
            latency_min_ns: 3_000_000,
            jitter_mean_ns: 1_500_000,
            retry_prob: 0.01,
            drop_prob: 0.001,
            max_drift_ppm: 50.0,
            max_time_error_ns: 500_000,
            noise: true,
        }
    }
}

const BUF: usize = 32;

struct Device {
    index: usize,
    period_ns: u64,
    /// Host ns per sample (period / (1 + drift)).
    host_period_ns: f64,
    /// Host time of sample 0 after `t0_host_ns`, ns.
    host_phase_ns: f64,
    device_time0_ns: u64,
    err0_ns: f64,
    err1_ns: f64,
    err_w: f64,
    err_ph: f64,
    next_n: u64,
    buf: [RawSample; BUF],
    len: usize,
    pos: usize,
    last_recv_ns: u64,
    done: bool,
    rng: ChaCha8Rng,
    /// The walk the device is in: (cycle, plan index), and the insole's running state in it.
    walk_key: Option<(u64, usize)>,
    insole: InsoleState,
}

/// The walks in progress: one wearer per (cycle, plan), shared by the four devices (two, as
/// the devices may straddle a trial boundary).
#[derive(Default)]
struct Walks {
    slots: [Option<((u64, usize), Wearer)>; 2],
    next: usize,
}

impl Walks {
    fn find(&mut self, key: (u64, usize)) -> Option<&mut Wearer> {
        self.slots
            .iter_mut()
            .flatten()
            .find(|(k, _)| *k == key)
            .map(|(_, w)| w)
    }

    fn get(&mut self, key: (u64, usize), make: impl FnOnce() -> Wearer) -> &mut Wearer {
        let i = match self
            .slots
            .iter()
            .position(|s| s.as_ref().is_some_and(|(k, _)| *k == key))
        {
            Some(i) => i,
            None => {
                // replace the older walk
                let i = self.next;
                self.next = 1 - i;
                self.slots[i] = Some((key, make()));
                i
            }
        };
        &mut self.slots[i].as_mut().unwrap().1
    }
}

/// Raw samples of a subject walking a list of trials, as a radio would deliver them, ordered
/// by `t_recv_ns`.
pub struct RawStream {
    subject: SubjectParams,
    plans: Vec<TrialPlan>,
    /// Start of each plan, s after `t0_host_ns`, and the total.
    starts: Vec<f64>,
    total_s: f64,
    seed: u64,
    t0_host_ns: u64,
    cycle: bool,
    config: RadioConfig,
    devices: [Device; DEVICES],
    walks: Walks,
    assists: AssistStats,
    /// The session's sensors (strapped on for the first trial, kept for all).
    sensors: Option<TrialSensors>,
}

impl RawStream {
    /// `t0_host_ns`: host time of trial t = 0 of the first plan. With `cycle`, after the last
    /// plan the stream goes on with the first again (each cycle walked afresh: the per-step
    /// variability differs, the plans do not), so it never ends.
    pub fn new(
        subject: &SubjectParams,
        plans: Vec<TrialPlan>,
        seed: u64,
        t0_host_ns: u64,
        cycle: bool,
    ) -> Self {
        Self::with_config(
            subject,
            plans,
            seed,
            t0_host_ns,
            cycle,
            RadioConfig::default(),
        )
    }

    /// The session's IMU `sensor` (0 left, 1 right) strapped on as `strap` from the start
    /// (e.g. upside down, to see that the calibration undoes it).
    pub fn restrap(&mut self, sensor: usize, strap: super::Strap) {
        if let Some(s) = &mut self.sensors {
            s.restrap(sensor, strap);
        }
    }

    /// [`RawStream::new`] with another radio.
    pub fn with_config(
        subject: &SubjectParams,
        plans: Vec<TrialPlan>,
        seed: u64,
        t0_host_ns: u64,
        cycle: bool,
        config: RadioConfig,
    ) -> Self {
        let mut starts = Vec::with_capacity(plans.len());
        let mut total = 0.0;
        for p in &plans {
            starts.push(total);
            total += p.duration_s.max(0.0);
        }
        let sensors = plans
            .first()
            .map(|p| TrialSensors::draw(Self::cycle_seed(seed, 0), subject, &p.name));
        let devices = std::array::from_fn(|d| {
            let mut rng =
                ChaCha8Rng::seed_from_u64(mix(mix(seed, subject.key), 0xDE71CE + d as u64));
            let period_ns = if d < 2 {
                IMU_PERIOD_NS
            } else {
                PLANTAR_PERIOD_NS
            };
            let drift = rng.random_range(-1.0..1.0) * config.max_drift_ppm * 1e-6;
            let emax = config.max_time_error_ns as f64;
            Device {
                index: d,
                period_ns,
                host_period_ns: period_ns as f64 / (1.0 + drift),
                host_phase_ns: rng.random_range(0.0..period_ns as f64),
                device_time0_ns: rng.random_range(1_000_000_000u64..1_000_000_000_000),
                err0_ns: rng.random_range(-0.6..0.6) * emax,
                err1_ns: rng.random_range(0.0..0.4) * emax,
                err_w: std::f64::consts::TAU / rng.random_range(20.0..60.0),
                err_ph: rng.random_range(0.0..std::f64::consts::TAU),
                next_n: 0,
                buf: [RawSample::Imu(bytemuck::Zeroable::zeroed()); BUF],
                len: 0,
                pos: 0,
                last_recv_ns: 0,
                done: plans.is_empty() || total <= 0.0,
                rng,
                walk_key: None,
                insole: InsoleState::default(),
            }
        });
        Self {
            subject: subject.clone(),
            plans,
            starts,
            total_s: total,
            seed,
            t0_host_ns,
            cycle,
            config,
            devices,
            walks: Walks::default(),
            assists: AssistStats::default(),
            sensors,
        }
    }

    /// The wearer feels the assist `cmd` (closed loop, see [`Wearer::on_assist`]); `now_ns` is
    /// the host time it was received. Commands for a walk that is not in progress are ignored.
    pub fn on_assist(&mut self, cmd: &AssistCommand, now_ns: u64) -> AssistEffect {
        let Some((cyc, plan, _)) = self.trial_at(cmd.t_assist_ns.max(cmd.t_written_ns)) else {
            return AssistEffect::Elsewhere;
        };
        let effect = match self.walks.find((cyc, plan)) {
            Some(w) => w.on_assist(cmd, now_ns),
            None => AssistEffect::Elsewhere,
        };
        self.assists.count(effect);
        effect
    }

    /// What the assists received so far did.
    pub fn assist_stats(&self) -> AssistStats {
        self.assists
    }

    /// Receipt time of the next sample, without taking it.
    pub fn peek_t_recv_ns(&mut self) -> Option<u64> {
        self.head().map(|d| self.devices[d].head().t_recv_ns())
    }

    /// Which trial a time belongs to: (cycle, plan index, trial time in s), or `None` past the
    /// end of a stream that does not cycle.
    pub fn trial_at(&self, t_host_ns: u64) -> Option<(u64, usize, f64)> {
        let tau = (t_host_ns as f64 - self.t0_host_ns as f64) * 1e-9;
        locate(&self.starts, self.total_s, self.cycle, tau.max(0.0))
    }

    /// The plans walked.
    pub fn plans(&self) -> &[TrialPlan] {
        &self.plans
    }

    /// Seed of the walk of `cycle` (cycle 0 uses the stream's seed, so it matches
    /// [`super::trial_to_dataset`] with that seed).
    pub fn cycle_seed(seed: u64, cycle: u64) -> u64 {
        if cycle == 0 {
            seed
        } else {
            mix(seed, 0xC7C1E000 + cycle)
        }
    }

    fn head(&mut self) -> Option<usize> {
        let mut best: Option<(u64, usize)> = None;
        for d in 0..DEVICES {
            if !self.ensure(d) {
                continue;
            }
            let t = self.devices[d].head().t_recv_ns();
            if best.is_none_or(|(bt, _)| t < bt) {
                best = Some((t, d));
            }
        }
        best.map(|b| b.1)
    }

    /// Makes sure device `d` has a sample buffered; false when it has ended.
    fn ensure(&mut self, d: usize) -> bool {
        loop {
            let dev = &self.devices[d];
            if dev.pos < dev.len {
                return true;
            }
            if dev.done {
                return false;
            }
            self.refill(d);
        }
    }

    /// Generates the next packet of device `d` (possibly lost: then the buffer stays empty).
    fn refill(&mut self, d: usize) {
        let cfg = self.config;
        let (lo, hi) = if d < 2 {
            cfg.imu_packet
        } else {
            cfg.plantar_packet
        };
        let (lo, hi) = (lo.clamp(1, BUF as u32), hi.clamp(1, BUF as u32));
        let dev = &mut self.devices[d];
        dev.len = 0;
        dev.pos = 0;
        let k = dev.rng.random_range(lo.min(hi)..=hi.max(lo)) as u64;
        let lost = dev.rng.random::<f64>() < cfg.drop_prob;
        let mut last_host_ns = 0.0;
        for _ in 0..k {
            let n = dev.next_n;
            let off_ns = dev.host_phase_ns + n as f64 * dev.host_period_ns;
            let tau = off_ns * 1e-9;
            let Some((cyc, plan, t_trial)) = locate(&self.starts, self.total_s, self.cycle, tau)
            else {
                dev.done = true;
                break;
            };
            dev.next_n += 1;
            last_host_ns = off_ns;
            if lost {
                continue;
            }
            if dev.walk_key != Some((cyc, plan)) {
                dev.walk_key = Some((cyc, plan));
                dev.insole = InsoleState::default();
            }
            let t0_trial = {
                let s = cyc as f64 * self.total_s + self.starts[plan];
                self.t0_host_ns + (s * 1e9).round() as u64
            };
            let (subject, plans, seed) = (&self.subject, &self.plans, self.seed);
            let session = &self.sensors;
            let wearer = self.walks.get((cyc, plan), || {
                let seed = Self::cycle_seed(seed, cyc);
                match session {
                    Some(s) => {
                        Wearer::with_sensors(subject, &plans[plan], seed, t0_trial, s.clone())
                    }
                    None => Wearer::new(subject, &plans[plan], seed, t0_trial),
                }
            });
            wearer.mark_sampled(t_trial + if d < 2 { 0.0 } else { 0.03 });
            let (walker, sensors) = (wearer.walker(), wearer.sensors());
            let t_host_ns = self.t0_host_ns as f64 + off_ns;
            let err = dev.err0_ns + dev.err1_ns * (dev.err_w * tau + dev.err_ph).sin();
            let t_meas_ns = (t_host_ns + err).max(0.0).round() as u64;
            let device_time_ns = dev.device_time0_ns + n * dev.period_ns;
            let sample = if d < 2 {
                let (mut acc, mut gyr) = walker.imu(d, t_trial);
                if cfg.noise {
                    (acc, gyr) = sensors.imu(d, t_trial, acc, gyr);
                    for i in 0..3 {
                        let na: f64 = dev.rng.sample(StandardNormal);
                        let ng: f64 = dev.rng.sample(StandardNormal);
                        acc[i] += (self.subject.acc_bias[d][i] + NOISE.acc * na) as f32;
                        gyr[i] += (self.subject.gyr_bias[d][i] + NOISE.gyr * ng) as f32;
                    }
                }
                RawSample::Imu(ImuSample {
                    seq: n,
                    device_time_ns,
                    t_meas_ns,
                    t_recv_ns: 0,
                    t_pub_ns: 0,
                    sensor: d as u32,
                    flags: flags::SIMULATED,
                    acc,
                    gyr,
                })
            } else {
                let foot = d - 2;
                let mut force = [0f32; MAX_CELLS];
                if cfg.noise {
                    let j: f64 = dev.rng.sample(StandardNormal);
                    let ti = t_trial + sensors.insole_offset_s[foot] + INSOLE_JITTER_S * j;
                    let st = &mut dev.insole;
                    let f = sensors.insole_analog(foot, st, ti, walker.force(foot, ti));
                    for c in 0..3 {
                        let noise = NOISE.force * dev.rng.sample::<f64, _>(StandardNormal);
                        force[c] = sensors.insole_adc(foot, c, st, ti, f[c] + noise);
                    }
                } else {
                    let f = walker.force(foot, t_trial);
                    for c in 0..3 {
                        force[c] = f[c].max(0.0);
                    }
                }
                RawSample::Plantar(PlantarSample {
                    seq: n,
                    device_time_ns,
                    t_meas_ns,
                    t_recv_ns: 0,
                    t_pub_ns: 0,
                    foot: foot as u32,
                    valid_mask: PLANTAR_VALID_MASK,
                    flags: flags::SIMULATED,
                    _pad: 0,
                    force,
                })
            };
            dev.buf[dev.len] = sample;
            dev.len += 1;
        }
        if dev.len == 0 {
            return;
        }
        // delivery: after the last sample of the packet, in order per device
        let u: f64 = dev.rng.random();
        let mut lat = cfg.latency_min_ns as f64 - (1.0 - u).ln() * cfg.jitter_mean_ns as f64;
        lat = lat.min(cfg.latency_min_ns as f64 + 10.0 * cfg.jitter_mean_ns as f64);
        if dev.rng.random::<f64>() < cfg.retry_prob {
            lat += dev.rng.random_range(5e6..20e6);
        }
        let recv =
            ((self.t0_host_ns as f64 + last_host_ns + lat).round() as u64).max(dev.last_recv_ns);
        // the host's clock estimate may put a measurement slightly after its true time
        let max_meas = dev.buf[..dev.len]
            .iter()
            .map(|s| s.t_meas_ns())
            .max()
            .unwrap_or(0);
        let recv = recv.max(max_meas + cfg.latency_min_ns / 2);
        dev.last_recv_ns = recv;
        for s in &mut dev.buf[..dev.len] {
            match s {
                RawSample::Imu(x) => x.t_recv_ns = recv,
                RawSample::Plantar(x) => x.t_recv_ns = recv,
            }
        }
        let _ = dev.index;
    }
}

impl Device {
    fn head(&self) -> &RawSample {
        &self.buf[self.pos]
    }
}

/// (cycle, plan, trial time) of `tau` s after the start.
fn locate(starts: &[f64], total: f64, cycle: bool, tau: f64) -> Option<(u64, usize, f64)> {
    if starts.is_empty() || total <= 0.0 {
        return None;
    }
    let (c, rem) = if tau < total {
        (0u64, tau)
    } else if cycle {
        let c = (tau / total).floor();
        (c as u64, (tau - c * total).clamp(0.0, total))
    } else {
        return None;
    };
    let i = starts.partition_point(|&s| s <= rem).max(1) - 1;
    Some((c, i, rem - starts[i]))
}

impl Iterator for RawStream {
    type Item = RawSample;

    /// Next sample in delivery order; `None` when finished (never when cycling).
    fn next(&mut self) -> Option<RawSample> {
        let d = self.head()?;
        let dev = &mut self.devices[d];
        let s = dev.buf[dev.pos];
        dev.pos += 1;
        Some(s)
    }
}

/// A [`RawStream`] in closed loop: between samples it takes the assist commands `inbox` yields
/// (without blocking) and lets the wearer feel them ([`RawStream::on_assist`]).
pub struct ClosedLoop<F: FnMut() -> Option<AssistCommand>> {
    stream: RawStream,
    inbox: F,
    since_check: u32,
    last_recv_ns: u64,
}

/// Samples between two looks at the inbox (about 10 ms of the live stream).
const INBOX_EVERY: u32 = 24;

impl<F: FnMut() -> Option<AssistCommand>> ClosedLoop<F> {
    pub fn new(stream: RawStream, inbox: F) -> Self {
        Self {
            stream,
            inbox,
            since_check: 0,
            last_recv_ns: 0,
        }
    }

    /// The stream, with the assist statistics.
    pub fn stream(&self) -> &RawStream {
        &self.stream
    }
}

impl<F: FnMut() -> Option<AssistCommand>> Iterator for ClosedLoop<F> {
    type Item = RawSample;

    fn next(&mut self) -> Option<RawSample> {
        self.since_check += 1;
        if self.since_check >= INBOX_EVERY {
            self.since_check = 0;
            while let Some(cmd) = (self.inbox)() {
                let effect = self.stream.on_assist(&cmd, self.last_recv_ns);
                tracing::debug!(
                    side = cmd.side,
                    ?effect,
                    "the simulated wearer felt an assist"
                );
            }
        }
        let s = self.stream.next()?;
        self.last_recv_ns = s.t_recv_ns();
        Some(s)
    }
}

#[cfg(test)]
mod session_tests {
    use super::*;
    use crate::sim::paper_protocol;

    /// Regression: a live stream re-strapped its sensors for every trial (every 30 s), so a
    /// wearer's live calibration from one trial was wrong in the next.
    #[test]
    fn live_stream_restrapped_its_sensors_every_trial() {
        let s = SubjectParams::generate(1, 9);
        let plans: Vec<TrialPlan> = paper_protocol(1, &s).into_iter().take(2).collect();
        let second = TrialSensors::draw(1, &s, &plans[1].name);
        let first = TrialSensors::draw(1, &s, &plans[0].name);
        assert_ne!(
            first.mount_deg, second.mount_deg,
            "the dataset's trials differ"
        );
        let t1 = plans[0].duration_s;
        let mut stream = RawStream::new(&s, plans, 1, 0, false);
        let mut seen = false;
        for x in stream.by_ref() {
            if x.t_recv_ns() as f64 * 1e-9 > t1 + 1.0 {
                seen = true;
                break;
            }
        }
        assert!(seen);
        let w = stream
            .walks
            .slots
            .iter()
            .flatten()
            .find(|(k, _)| *k == (0, 1))
            .map(|(_, w)| w)
            .expect("the second trial is being walked");
        assert_eq!(w.sensors().mount_deg, first.mount_deg);
    }
}
