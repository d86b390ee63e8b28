//! One hop, one-way: how long a 200-byte [`Frame`] takes from the sender's last write to the
//! receiver's hands, for three transports.
//!
//! * **iceoryx2**, two processes, exactly as the services do it through [`exo_shared::bus`]:
//!   the sender `Pub::send_stamped` (loan, copy, stamp, send, then notify the event service);
//!   the receiver blocks in `Sub::wait` (a blocking iceoryx2 listener wait) and `Sub::drain`s.
//!   The topic is the real `exo/frames` with its QoS, on a bus prefix of its own;
//! * **Unix domain socket**, two processes: a `SOCK_STREAM` connection, `write_all` of the 200
//!   bytes, blocking `read_exact` on the other side (the classic baseline for local IPC);
//! * **`std::sync::mpsc`**, two threads of one process: a bounded `sync_channel(128)`, blocking
//!   `recv` (the in-process floor: no process boundary, same futex wake-up).
//!
//! The sender stamps CLOCK_MONOTONIC into `t_pub_ns` as its last write before sending; the
//! receiver takes CLOCK_MONOTONIC right after it has the message. The sender is this same
//! binary started again with a hidden `peer` subcommand (killed with the benchmark, in its own
//! process group). Two patterns:
//! * **rate**: one message per period (10 ms = the 100 Hz frame rate), each sent on its own;
//! * **burst**: `burst` messages back to back (each a full send, with its notify), one burst
//!   per period: the receiver wakes once and finds a queue, like a radio packet of samples.
//!
//! The first `warmup` messages (page faults, connection set-up) are not counted.
//!
//! A fourth row is no transport at all: a thread that only sleeps until each period boundary
//! (`clock_nanosleep`, absolute) and measures how late it woke up, with the normal scheduler and
//! with SCHED_FIFO ([`run_timer`]). Every blocking receiver above waits for a wake-up like this
//! one, so it is the floor of what any of them can reach on this machine; on a virtual machine
//! its tail is the hypervisor's.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use bytemuck::Zeroable;
use exo_shared::bus::Bus;
use exo_shared::payload::Frame;
use exo_shared::shutdown::Shutdown;
use exo_shared::{clock, topics};
use serde::Serialize;

use crate::error::BenchError;
use crate::sys::{self, Peer};

/// A transport under test.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mech {
    Iceoryx2,
    Uds,
    Channel,
}

impl Mech {
    pub const ALL: [Mech; 3] = [Mech::Iceoryx2, Mech::Uds, Mech::Channel];

    pub fn name(self) -> &'static str {
        match self {
            Mech::Iceoryx2 => "iceoryx2",
            Mech::Uds => "uds",
            Mech::Channel => "channel",
        }
    }

    /// What exactly is measured.
    pub fn describe(self) -> &'static str {
        match self {
            Mech::Iceoryx2 => "iceoryx2 publish + notify → blocking listener wait (2 processes)",
            Mech::Uds => "Unix stream socket write → blocking read (2 processes)",
            Mech::Channel => "std::sync::mpsc::sync_channel send → blocking recv (2 threads)",
        }
    }

    pub fn parse(s: &str) -> Option<Mech> {
        Mech::ALL.into_iter().find(|m| m.name() == s)
    }
}

/// How the sender paces the messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Plan {
    /// Messages that count (after the warm-up).
    pub messages: usize,
    /// Messages sent first and not counted.
    pub warmup: usize,
    /// Period between bursts, ns (a burst of 1 is the plain rate pattern).
    pub period_ns: u64,
    /// Messages back to back per period.
    pub burst: usize,
}

impl Plan {
    /// Every message sent, warm-up included.
    pub fn total(&self) -> usize {
        self.messages + self.warmup
    }

    /// How long the sender needs, ns.
    pub fn duration_ns(&self) -> u64 {
        (self.total().div_ceil(self.burst.max(1)) as u64) * self.period_ns
    }
}

/// What one run of one transport gave.
#[derive(Debug, Clone, Default)]
pub struct HopRun {
    /// One-way latency per counted message, ns.
    pub latencies_ns: Vec<u64>,
    /// Counted messages that never arrived.
    pub lost: usize,
}

/// Delay before the first message: the peer's start-up is over by then.
const LEAD_NS: u64 = 100_000_000;
/// Longest time to wait for a peer to connect or for the next message.
const PEER_TIMEOUT_NS: u64 = 10_000_000_000;

/// The frame sent as message `i` of `total`.
fn message(i: usize, total: usize) -> Frame {
    let mut f = Frame::zeroed();
    f.index = i as u64;
    f.trigger_seq = total as u64;
    f.n_imus = 2;
    for (k, imu) in f.imu.iter_mut().enumerate() {
        for (c, v) in imu.iter_mut().enumerate() {
            *v = (i * 7 + k * 6 + c) as f32 * 0.01;
        }
    }
    f
}

/// Sends the plan: bursts at absolute period boundaries from `t0`.
fn pace(
    plan: &Plan,
    t0: u64,
    mut send: impl FnMut(usize) -> Result<(), BenchError>,
) -> Result<(), BenchError> {
    let total = plan.total();
    let burst = plan.burst.max(1);
    let mut i = 0;
    let mut k = 0u64;
    while i < total {
        clock::sleep_until_ns(t0 + k * plan.period_ns);
        for _ in 0..burst.min(total - i) {
            send(i)?;
            i += 1;
        }
        k += 1;
    }
    Ok(())
}

/// Receiver-side bookkeeping.
struct Collector {
    warmup: usize,
    total: usize,
    got: Vec<bool>,
    lat: Vec<u64>,
    last_seen: bool,
}

impl Collector {
    fn new(plan: &Plan) -> Self {
        Self {
            warmup: plan.warmup,
            total: plan.total(),
            got: vec![false; plan.total()],
            lat: Vec::with_capacity(plan.messages),
            last_seen: false,
        }
    }

    fn on(&mut self, f: &Frame, t_rx: u64) {
        let i = f.index as usize;
        if i >= self.total || self.got[i] {
            return;
        }
        self.got[i] = true;
        if i >= self.warmup {
            self.lat.push(t_rx.saturating_sub(f.t_pub_ns));
        }
        if i + 1 == self.total {
            self.last_seen = true;
        }
    }

    fn finish(self) -> HopRun {
        let counted = self.got[self.warmup..].iter().filter(|&&g| g).count();
        HopRun {
            lost: self.total - self.warmup - counted,
            latencies_ns: self.lat,
        }
    }
}

/// Wake-up latency of a sleeping thread: `plan.total()` absolute sleeps one period apart
/// (burst ignored), SCHED_FIFO at `rt_priority` when given.
pub fn run_timer(plan: &Plan, rt_priority: Option<u8>) -> Result<HopRun, BenchError> {
    let p = *plan;
    let t = std::thread::Builder::new()
        .name("bench-timer".into())
        .spawn(move || -> Result<HopRun, BenchError> {
            if let Some(prio) = rt_priority {
                let param = libc::sched_param {
                    sched_priority: libc::c_int::from(prio),
                };
                // SAFETY: a valid sched_param; pid 0 = this thread.
                if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
                    return Err(BenchError::io(format!(
                        "SCHED_FIFO {prio} for the timer thread"
                    ))(std::io::Error::last_os_error()));
                }
            }
            let mut lat = Vec::with_capacity(p.messages);
            let t0 = clock::now_ns() + LEAD_NS;
            for k in 0..p.total() as u64 {
                let target = t0 + k * p.period_ns;
                clock::sleep_until_ns(target);
                let late = clock::now_ns().saturating_sub(target);
                if k as usize >= p.warmup {
                    lat.push(late);
                }
            }
            Ok(HopRun {
                latencies_ns: lat,
                lost: 0,
            })
        })
        .map_err(BenchError::io("starting the timer thread"))?;
    t.join().map_err(|_| BenchError::Failed {
        what: "timer thread".into(),
        detail: "panicked".into(),
    })?
}

fn peer_command(exe: &Path, mech: Mech, endpoint: &str, plan: &Plan) -> Command {
    let mut cmd = Command::new(exe);
    cmd.arg("peer")
        .arg("--mech")
        .arg(mech.name())
        .arg("--endpoint")
        .arg(endpoint)
        .arg("--total")
        .arg(plan.total().to_string())
        .arg("--period-ns")
        .arg(plan.period_ns.to_string())
        .arg("--burst")
        .arg(plan.burst.to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    cmd
}

/// Runs one measurement of `mech`. `exe` is this benchmark's binary (the peer).
pub fn run(mech: Mech, plan: &Plan, exe: &Path, shutdown: &Shutdown) -> Result<HopRun, BenchError> {
    match mech {
        Mech::Iceoryx2 => run_iceoryx2(plan, exe, shutdown),
        Mech::Uds => run_uds(plan, exe, shutdown),
        Mech::Channel => run_channel(plan, shutdown),
    }
}

fn run_iceoryx2(plan: &Plan, exe: &Path, shutdown: &Shutdown) -> Result<HopRun, BenchError> {
    let prefix = sys::unique_prefix();
    let result = (|| {
        let bus = Bus::open_with_prefix("bench-hop-rx", &prefix)?;
        // The subscriber exists before the publisher: no message is lost to the start-up.
        let sub = bus.subscriber(&topics::FRAMES)?;
        let mut peer = Some(
            Peer::spawn(peer_command(exe, Mech::Iceoryx2, &prefix, plan))
                .map_err(BenchError::io("starting the iceoryx2 peer"))?,
        );
        let mut c = Collector::new(plan);
        let deadline = clock::now_ns() + LEAD_NS + plan.duration_ns() + PEER_TIMEOUT_NS;
        while !c.last_seen {
            if shutdown.requested() {
                return Err(BenchError::Interrupted);
            }
            if clock::now_ns() > deadline {
                break; // what did not come by now is lost
            }
            sub.wait(Duration::from_millis(100))?;
            sub.drain(|f| c.on(f, clock::now_ns()))?;
            if c.last_seen {
                break;
            }
            // A peer that exited has sent everything it will: drain once more and stop.
            if let Some(p) = peer.as_mut()
                && p.exited()
            {
                let p = peer.take().expect("checked");
                let status = p.finish(0);
                sub.drain(|f| c.on(f, clock::now_ns()))?;
                if !status.is_some_and(|s| s.success()) {
                    return Err(BenchError::Peer {
                        mech: "iceoryx2",
                        detail: format!("failed ({status:?})"),
                    });
                }
                break;
            }
        }
        if let Some(p) = peer {
            p.finish(PEER_TIMEOUT_NS);
        }
        drop(sub);
        drop(bus);
        Ok(c.finish())
    })();
    sys::remove_bus(&prefix);
    result
}

fn run_uds(plan: &Plan, exe: &Path, shutdown: &Shutdown) -> Result<HopRun, BenchError> {
    let dir = std::env::temp_dir().join(format!("exo-bench-{}", sys::unique_prefix()));
    std::fs::create_dir_all(&dir).map_err(BenchError::io(format!("creating {}", dir.display())))?;
    let path: PathBuf = dir.join("hop.sock");
    let result = (|| {
        let listener = UnixListener::bind(&path)
            .map_err(BenchError::io(format!("binding {}", path.display())))?;
        listener
            .set_nonblocking(true)
            .map_err(BenchError::io("setting the listener non-blocking"))?;
        let peer = Peer::spawn(peer_command(exe, Mech::Uds, &path.to_string_lossy(), plan))
            .map_err(BenchError::io("starting the socket peer"))?;
        let connect_deadline = clock::now_ns() + PEER_TIMEOUT_NS;
        let mut stream = loop {
            if shutdown.requested() {
                return Err(BenchError::Interrupted);
            }
            match listener.accept() {
                Ok((s, _)) => break s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if clock::now_ns() > connect_deadline {
                        return Err(BenchError::Peer {
                            mech: "uds",
                            detail: "did not connect within 10 s".into(),
                        });
                    }
                    clock::sleep_until_ns(clock::now_ns() + 2_000_000);
                }
                Err(e) => return Err(BenchError::io("accepting the peer")(e)),
            }
        };
        stream
            .set_nonblocking(false)
            .and_then(|_| stream.set_read_timeout(Some(Duration::from_millis(200))))
            .map_err(BenchError::io("configuring the socket"))?;
        let mut c = Collector::new(plan);
        let mut buf = [0u8; core::mem::size_of::<Frame>()];
        let mut filled = 0;
        let deadline = clock::now_ns() + LEAD_NS + plan.duration_ns() + PEER_TIMEOUT_NS;
        while !c.last_seen && clock::now_ns() < deadline {
            if shutdown.requested() {
                return Err(BenchError::Interrupted);
            }
            match stream.read(&mut buf[filled..]) {
                Ok(0) => break, // the peer closed: everything sent has arrived
                Ok(n) => {
                    filled += n;
                    if filled == buf.len() {
                        let t = clock::now_ns();
                        let f: Frame = bytemuck::pod_read_unaligned(&buf);
                        c.on(&f, t);
                        filled = 0;
                    }
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock
                            | std::io::ErrorKind::TimedOut
                            | std::io::ErrorKind::Interrupted
                    ) => {}
                Err(e) => return Err(BenchError::io("reading from the peer")(e)),
            }
        }
        let status = peer.finish(PEER_TIMEOUT_NS);
        if !status.is_some_and(|s| s.success()) {
            return Err(BenchError::Peer {
                mech: "uds",
                detail: format!("failed ({status:?})"),
            });
        }
        Ok(c.finish())
    })();
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn run_channel(plan: &Plan, shutdown: &Shutdown) -> Result<HopRun, BenchError> {
    let (tx, rx) = mpsc::sync_channel::<Frame>(128);
    let p = *plan;
    let sender = std::thread::Builder::new()
        .name("bench-chan-tx".into())
        .spawn(move || {
            let total = p.total();
            let t0 = clock::now_ns() + LEAD_NS;
            pace(&p, t0, |i| {
                let mut f = message(i, total);
                f.t_pub_ns = clock::now_ns();
                tx.send(f).map_err(|_| BenchError::Failed {
                    what: "channel".into(),
                    detail: "the receiver hung up".into(),
                })
            })
        })
        .map_err(BenchError::io("starting the sender thread"))?;
    let mut c = Collector::new(plan);
    while !c.last_seen {
        if shutdown.requested() {
            break;
        }
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(f) => c.on(&f, clock::now_ns()),
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    drop(rx);
    let sent = sender.join().map_err(|_| BenchError::Failed {
        what: "channel".into(),
        detail: "the sender thread panicked".into(),
    })?;
    if shutdown.requested() {
        return Err(BenchError::Interrupted);
    }
    sent?;
    Ok(c.finish())
}

/// The hidden `peer` subcommand: sends the plan over `mech` to `endpoint` (a bus prefix or a
/// socket path), then exits.
pub fn peer_main(mech: Mech, endpoint: &str, plan: &Plan) -> Result<(), BenchError> {
    let total = plan.total();
    match mech {
        Mech::Iceoryx2 => {
            let bus = Bus::open_with_prefix("bench-hop-tx", endpoint)?;
            let publisher = bus.publisher(&topics::FRAMES)?;
            pace(plan, clock::now_ns() + LEAD_NS, |i| {
                publisher
                    .send_stamped(message(i, total), |f, t| f.t_pub_ns = t)
                    .map_err(BenchError::from)
            })?;
            // Let the receiver take the last samples before the publisher goes away.
            clock::sleep_until_ns(clock::now_ns() + 50_000_000);
            Ok(())
        }
        Mech::Uds => {
            let mut s = UnixStream::connect(endpoint)
                .map_err(BenchError::io(format!("connecting to {endpoint}")))?;
            pace(plan, clock::now_ns() + LEAD_NS, |i| {
                let mut f = message(i, total);
                f.t_pub_ns = clock::now_ns();
                s.write_all(bytemuck::bytes_of(&f))
                    .map_err(BenchError::io("writing to the socket"))
            })
        }
        Mech::Channel => Err(BenchError::Failed {
            what: "peer".into(),
            detail: "the channel is measured between two threads, it has no peer process".into(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_sizes() {
        let p = Plan {
            messages: 100,
            warmup: 10,
            period_ns: 10_000_000,
            burst: 16,
        };
        assert_eq!(p.total(), 110);
        assert_eq!(p.duration_ns(), 7 * 10_000_000);
        assert_eq!(Mech::parse("uds"), Some(Mech::Uds));
        assert_eq!(Mech::parse("tcp"), None);
    }

    #[test]
    fn collector_counts_loss_and_skips_warmup_and_duplicates() {
        let p = Plan {
            messages: 4,
            warmup: 2,
            period_ns: 1,
            burst: 1,
        };
        let mut c = Collector::new(&p);
        for i in [0usize, 1, 2, 2, 5, 9] {
            let mut f = message(i, p.total());
            f.t_pub_ns = 1_000;
            c.on(&f, 1_000 + 10 * i as u64);
        }
        assert!(c.last_seen);
        let r = c.finish();
        assert_eq!(r.latencies_ns, [20, 50]); // 2 once, 5; 0/1 warm-up; 9 out of range
        assert_eq!(r.lost, 2); // 3 and 4
    }

    #[test]
    fn timer_counts_every_period_after_the_warmup() {
        let p = Plan {
            messages: 5,
            warmup: 2,
            period_ns: 1_000_000,
            burst: 1,
        };
        let r = run_timer(&p, None).unwrap();
        assert_eq!(r.latencies_ns.len(), 5);
        assert_eq!(r.lost, 0);
    }

    #[test]
    fn channel_hop_delivers_everything() {
        let p = Plan {
            messages: 20,
            warmup: 2,
            period_ns: 1_000_000,
            burst: 4,
        };
        let r = run_channel(&p, &Shutdown::never()).unwrap();
        assert_eq!(r.lost, 0);
        assert_eq!(r.latencies_ns.len(), 20);
    }
}
