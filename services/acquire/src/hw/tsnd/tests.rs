//! The real driver against the emulator, over a pseudo-terminal.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use exo_shared::clock;
use exo_shared::payload::{ImuSample, flags};
use serialport::SerialPort;

use super::driver::{RunEnd, Tsnd151, TsndConfig, TsndError, run_sensor};
use super::emulator::{EmulatorConfig, EmulatorHandle, Faults, SentSample, TsndEmulator};
use super::protocol::{self, state};

const MS: u64 = 1_000_000;
/// Upper bound on how long a test waits for its samples (not a timing assertion: a slow machine
/// only makes the test slower, up to this).
const PATIENCE: Duration = Duration::from_secs(25);

fn emulator(faults: Faults) -> EmulatorHandle {
    TsndEmulator::spawn(EmulatorConfig {
        faults,
        ..EmulatorConfig::default()
    })
    .expect("emulator")
}

fn cfg() -> TsndConfig {
    TsndConfig {
        sensor: 1,
        flags: flags::SIMULATED,
        ..TsndConfig::default()
    }
}

/// Runs the driver until it has published `n` samples (or the patience runs out).
fn collect(dev: &mut Tsnd151, n: usize) -> Vec<ImuSample> {
    let stop = Arc::new(AtomicBool::new(false));
    let out = std::cell::RefCell::new(Vec::with_capacity(n));
    let watchdog = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let end = clock::now_ns() + PATIENCE.as_nanos() as u64;
            while !stop.load(Ordering::Relaxed) && clock::now_ns() < end {
                std::thread::sleep(Duration::from_millis(20));
            }
            stop.store(true, Ordering::Relaxed);
        })
    };
    let end = dev
        .run(&stop, |s| {
            let mut o = out.borrow_mut();
            o.push(s);
            if o.len() >= n {
                stop.store(true, Ordering::Relaxed);
            }
        })
        .expect("run");
    stop.store(true, Ordering::Relaxed);
    watchdog.join().unwrap();
    assert_eq!(end, RunEnd::Stopped);
    let out = out.into_inner();
    assert!(
        out.len() >= n,
        "only {} of {n} samples within {PATIENCE:?}",
        out.len()
    );
    out
}

fn by_tick(sent: &[SentSample]) -> BTreeMap<u64, SentSample> {
    sent.iter().map(|s| (s.device_ms, *s)).collect()
}

fn check_exact(s: &ImuSample, e: &SentSample) {
    assert_eq!(s.acc, e.event.acc_ms2(), "acc of tick {}", e.device_ms);
    assert_eq!(s.gyr, e.event.gyr_rads(), "gyr of tick {}", e.device_ms);
    // And the wire value is the sent value within half an LSB (unless clamped by the range).
    let half_acc = 0.5 * protocol::ACC_LSB_G * protocol::STANDARD_GRAVITY + 1e-5;
    let half_gyr = 0.5 * protocol::GYR_LSB_DPS.to_radians() + 1e-6;
    for i in 0..3 {
        if e.event.acc[i].abs() < 160_000 {
            assert!(
                (f64::from(s.acc[i]) - e.acc[i]).abs() <= half_acc,
                "acc[{i}] {} vs {}",
                s.acc[i],
                e.acc[i]
            );
        }
        if e.event.gyr[i].abs() < 200_000 {
            assert!(
                (f64::from(s.gyr[i]) - e.gyr[i]).abs() <= half_gyr,
                "gyr[{i}] {} vs {}",
                s.gyr[i],
                e.gyr[i]
            );
        }
    }
}

#[test]
fn driver_configures_the_sensor_and_decodes_exactly_what_was_sent() {
    let mut emu = emulator(Faults::default());
    let mut dev = Tsnd151::open(emu.path(), 115_200, cfg()).unwrap();
    dev.configure().unwrap();
    let info = dev.info().unwrap();
    assert_eq!(info.serial_str(), "AP09000001");
    assert_eq!(info.model_str(), "TSND151");
    assert_eq!(dev.state().unwrap(), state::BT_COMMAND);
    dev.start().unwrap();
    let got = collect(&mut dev, 1500);
    dev.stop().unwrap();
    let stats = dev.stats();
    let model = dev.clock().model().expect("clock model");
    drop(dev);
    emu.stop();
    let sent = by_tick(&emu.sent());
    assert!(emu.stats().clock_sets >= 1);

    let first_seq = got[0].seq;
    for (i, s) in got.iter().enumerate() {
        let ms = s.device_time_ns / MS;
        assert_eq!(s.device_time_ns % MS, 0);
        let e = sent
            .get(&ms)
            .unwrap_or_else(|| panic!("published tick {ms} was never sent"));
        assert!(!e.corrupted);
        check_exact(s, e);
        assert_eq!(s.sensor, 1);
        assert_eq!(s.flags, flags::SIMULATED);
        assert_eq!(s.seq, first_seq + i as u64, "no loss without faults");
        assert!(s.t_recv_ns >= e.t_due_ns, "received before it was measured");
        // The clock model maps the sensor time onto the host within its own error bound.
        let err = s.t_meas_ns.abs_diff(e.t_due_ns);
        let bound = model.min_rtt_ns / 2 + 3 * MS / 2;
        assert!(err <= bound, "t_meas off by {err} ns (bound {bound})");
        if i > 0 {
            assert_eq!(s.device_time_ns - got[i - 1].device_time_ns, MS, "1 kHz");
            assert!(s.t_meas_ns > got[i - 1].t_meas_ns);
        }
    }
    assert_eq!(stats.samples, got.len() as u64);
    assert_eq!(stats.dropped_frames(), 0);
    assert_eq!(stats.decoder.garbage_bytes, 0);
    assert!(stats.sync_reads >= 8);
}

#[test]
fn corrupted_frames_are_dropped_and_counted_never_published() {
    // Periods chosen so garbage never directly follows a frame cut short (6 ∤ 9k + 1): then
    // every corruption is detectable for certain (XOR for a changed byte, the header
    // lookahead for a cut frame). Garbage after a cut frame could hide it 1 time in 256 before
    // the plausibility checks; see docs/hardware.md.
    let mut emu = emulator(Faults {
        garbage_every: 6,
        bad_bcc_every: 11,
        drop_byte_every: 9,
    });
    let mut dev = Tsnd151::open(emu.path(), 115_200, cfg()).unwrap();
    dev.configure().unwrap();
    dev.start().unwrap();
    let got = collect(&mut dev, 2000);
    let _ = dev.stop();
    let stats = dev.stats();
    drop(dev);
    emu.stop();
    let sent = by_tick(&emu.sent());

    let published: BTreeSet<u64> = got.iter().map(|s| s.device_time_ns / MS).collect();
    assert_eq!(published.len(), got.len(), "no tick published twice");
    for s in &got {
        let ms = s.device_time_ns / MS;
        let e = sent
            .get(&ms)
            .unwrap_or_else(|| panic!("published tick {ms} was never sent"));
        assert!(!e.corrupted, "corrupted frame of tick {ms} was published");
        check_exact(s, e);
    }
    let (lo, hi) = (*published.first().unwrap(), *published.last().unwrap());
    let range: Vec<&SentSample> = sent.range(lo..=hi).map(|(_, s)| s).collect();
    let corrupted = range.iter().filter(|s| s.corrupted).count() as u64;
    let intact = range.len() as u64 - corrupted;
    assert!(corrupted > 100, "faults were injected ({corrupted})");
    // Every corrupted frame was caught by the BCC or the header lookahead, and counted.
    let caught = stats.decoder.bad_bcc + stats.decoder.suspect;
    assert!(
        caught >= corrupted,
        "caught {caught} < corrupted {corrupted}"
    );
    assert!(stats.decoder.garbage_bytes > 0);
    // What was not published in the range shows up as lost sequence numbers.
    let missing = range.len() as u64 - got.len() as u64;
    let seq_span = got.last().unwrap().seq - got[0].seq + 1;
    assert_eq!(seq_span, range.len() as u64);
    assert_eq!(stats.lost_samples, missing);
    // Resynchronisation recovers the intact frames (a false header in the garbage may rarely
    // swallow one).
    assert!(
        got.len() as u64 * 100 >= intact * 97,
        "{} of {intact} intact frames published",
        got.len()
    );
}

#[test]
fn a_measurement_left_running_is_stopped_before_configuring() {
    let emu = emulator(Faults::default());
    {
        let mut dev = Tsnd151::open(emu.path(), 115_200, cfg()).unwrap();
        dev.configure().unwrap();
        dev.start().unwrap();
        // Dropped without stop: a crashed run.
    }
    let end = clock::now_ns() + PATIENCE.as_nanos() as u64;
    while !emu.is_measuring() && clock::now_ns() < end {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(emu.is_measuring());
    let mut dev = Tsnd151::open(emu.path(), 115_200, cfg()).unwrap();
    dev.configure()
        .expect("configure after stopping the old measurement");
    assert!(!emu.is_measuring());
    dev.start().unwrap();
    let got = collect(&mut dev, 100);
    assert!(got.len() >= 100);
    assert!(emu.stats().stops >= 1);
}

#[test]
fn settings_outside_the_range_are_refused_and_explained() {
    let emu = emulator(Faults::default());
    let mut bad = cfg();
    bad.method.period_ms = 0;
    let mut dev = Tsnd151::open(emu.path(), 115_200, bad).unwrap();
    let e = dev.configure().unwrap_err();
    assert!(matches!(e, TsndError::Setting { .. }), "{e}");
    assert!(e.to_string().contains("at least 1"), "{e}");
    // The port is opened exclusively, like a real tty: close it before reopening.
    let e = Tsnd151::open(emu.path(), 115_200, cfg()).unwrap_err();
    assert!(matches!(e, TsndError::Open { .. }), "{e}");
    drop(dev);
    // A command the sensor refuses while measuring is reported as refused.
    let mut dev = Tsnd151::open(emu.path(), 115_200, cfg()).unwrap();
    dev.configure().unwrap();
    dev.start().unwrap();
    let e = dev.request(protocol::Command::SetAccRange(1)).unwrap_err();
    assert!(matches!(e, TsndError::Refused { code: 0x22, .. }), "{e}");
}

#[test]
fn a_silent_port_times_out_with_a_clear_error() {
    let (_master, slave, _) = exo_shared::pty::pair().unwrap();
    let path = slave.name().unwrap();
    let mut c = cfg();
    c.reply_timeout = Duration::from_millis(100);
    c.attempts = 2;
    let mut dev = Tsnd151::open(&path, 115_200, c.clone()).unwrap();
    let e = dev.configure().unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(
            e,
            TsndError::Timeout {
                code: 0x10,
                expected: 0x90,
                attempts: 2,
                ..
            }
        ),
        "{msg}"
    );
    assert!(msg.contains("within 100 ms"), "{msg}");
    drop(dev);
    // run_sensor reports a first connection that fails instead of retrying forever.
    let stop = AtomicBool::new(false);
    let e = run_sensor("/dev/does-not-exist-tsnd", 115_200, c, &stop, |_| {}).unwrap_err();
    assert!(matches!(e, TsndError::Open { .. }), "{e}");
    assert!(e.to_string().contains("/dev/does-not-exist-tsnd"));
}
