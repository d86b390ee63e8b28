//! `exo-acquire` with its hardware sources, end to end over the bus: the emulated TSND151 pair,
//! a replayed BLE payload stream (WT901 and NUS insole) and a loadsol export. Each test runs
//! the real binary on its own bus prefix, subscribes to the raw topics and checks what arrives.

use std::process::{Child, Command, Stdio};
use std::time::Duration;

use exo_acquire::hw::ble::{nus, replay, wt901};
use exo_shared::bus::{Bus, Sub};
use exo_shared::payload::{ImuSample, PlantarSample, cell, flags};
use exo_shared::{clock, topics};
use exo_testkit::{BusPrefix, temp_dir};

/// Longest a test waits for the binary (it stops by itself well before).
const PATIENCE_NS: u64 = 25_000_000_000;

struct Run {
    imu: Vec<ImuSample>,
    plantar: Vec<PlantarSample>,
    log: String,
    success: bool,
}

/// Subscribes on a fresh prefix, runs `exo-acquire args`, drains both topics until it exits.
fn run_acquire(args: &[&str]) -> Run {
    let prefix = BusPrefix::new();
    let dir = temp_dir("acquire-hw");
    let bus = Bus::open_with_prefix("hw-test", &prefix).unwrap();
    let imu: Sub<ImuSample> = bus.subscriber(&topics::IMU).unwrap();
    let plantar: Sub<PlantarSample> = bus.subscriber(&topics::PLANTAR).unwrap();
    let log = dir.join("acquire.log");
    let out = std::fs::File::create(&log).unwrap();
    let mut child: Child = Command::new(env!("CARGO_BIN_EXE_exo-acquire"))
        .args(args)
        .env("EXO_BUS_PREFIX", prefix.as_str())
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .spawn()
        .expect("starting exo-acquire");
    let (mut got_imu, mut got_plantar) = (Vec::new(), Vec::new());
    let end = clock::now_ns() + PATIENCE_NS;
    let status = loop {
        let _ = imu.wait(Duration::from_millis(10));
        imu.drain(|s| got_imu.push(*s)).unwrap();
        plantar.drain(|s| got_plantar.push(*s)).unwrap();
        if let Some(st) = child.try_wait().unwrap() {
            break Some(st);
        }
        if clock::now_ns() > end {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
    };
    imu.drain(|s| got_imu.push(*s)).unwrap();
    plantar.drain(|s| got_plantar.push(*s)).unwrap();
    drop((imu, plantar, bus));
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    Run {
        imu: got_imu,
        plantar: got_plantar,
        success: status.is_some_and(|s| s.success()),
        log: text,
    }
}

#[test]
fn emulated_tsnd151_pair_streams_through_the_real_driver() {
    let r = run_acquire(&[
        "--source",
        "tsnd151-emulated",
        "--duration",
        "1.5",
        "--emu-bad-bcc-every",
        "40",
        "--emu-garbage-every",
        "25",
    ]);
    assert!(r.success, "exo-acquire failed:\n{}", r.log);
    assert!(r.plantar.is_empty());
    for sensor in 0..2u32 {
        let s: Vec<&ImuSample> = r.imu.iter().filter(|s| s.sensor == sensor).collect();
        assert!(
            s.len() > 300,
            "sensor {sensor}: {} samples\n{}",
            s.len(),
            r.log
        );
        for w in s.windows(2) {
            assert!(w[1].seq > w[0].seq, "seq increases");
            assert_eq!(
                w[1].device_time_ns - w[0].device_time_ns,
                (w[1].seq - w[0].seq) * 1_000_000,
                "a seq gap is a lost 1 ms sample"
            );
            assert!(w[1].t_meas_ns > w[0].t_meas_ns);
        }
        for x in &s {
            assert_eq!(x.flags, flags::SIMULATED);
            assert!(x.t_pub_ns >= x.t_recv_ns && x.t_recv_ns > 0);
            let g = x.acc.iter().map(|a| a * a).sum::<f32>().sqrt();
            assert!(g > 2.0 && g < 60.0, "|acc| = {g}");
        }
        // Every 40th frame had a bad BCC: dropped, so seq gaps, never published.
        let gaps: u64 = s.windows(2).map(|w| w[1].seq - w[0].seq - 1).sum();
        assert!(gaps > 0, "corrupted frames were dropped");
    }
    assert!(r.log.contains("TSND151 stopped"), "{}", r.log);
}

#[test]
fn replayed_wt901_stream_decodes_to_the_exact_values_sent() {
    let dir = temp_dir("acquire-hw");
    let file = dir.join("wt901.txt");
    let mut text = String::from("# exo-ble-replay v1\n");
    let mut sent: [Vec<[i16; 9]>; 2] = [Vec::new(), Vec::new()];
    for i in 0..120i16 {
        for side in 0..2u32 {
            let raw = [
                i * 7 - 300,
                -i * 3,
                2048 + i,
                i * 11,
                -(i * 13),
                500 - i,
                0,
                0,
                i,
            ];
            sent[side as usize].push(raw);
            let mut payload = wt901::encode(raw).to_vec();
            if i % 10 == 3 {
                // A register reply and junk in the same notification: skipped, not published.
                payload.extend_from_slice(&[
                    0x55, 0x71, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x42,
                ]);
            }
            let t = u64::from(i as u16) * 10_000_000 + u64::from(side) * 1_000_000;
            text.push_str(&replay::format_line(t, side, &payload));
            text.push('\n');
        }
    }
    std::fs::write(&file, text).unwrap();
    let r = run_acquire(&[
        "--source",
        "ble-replay",
        "--ble-profile",
        "wt901",
        "--ble-file",
        file.to_str().unwrap(),
        "--speed",
        "4",
    ]);
    assert!(r.success, "exo-acquire failed:\n{}", r.log);
    for side in 0..2u32 {
        let got: Vec<&ImuSample> = r.imu.iter().filter(|s| s.sensor == side).collect();
        assert_eq!(got.len(), 120, "side {side}\n{}", r.log);
        for (k, (s, raw)) in got.iter().zip(&sent[side as usize]).enumerate() {
            assert_eq!(s.seq, k as u64);
            assert_eq!(
                s.acc,
                [
                    wt901::acc_ms2(raw[0]),
                    wt901::acc_ms2(raw[1]),
                    wt901::acc_ms2(raw[2])
                ]
            );
            assert_eq!(
                s.gyr,
                [
                    wt901::gyr_rads(raw[3]),
                    wt901::gyr_rads(raw[4]),
                    wt901::gyr_rads(raw[5])
                ]
            );
            assert_eq!(s.flags, flags::REPLAY);
        }
    }
}

#[test]
fn replayed_nus_insole_stream_decodes_to_the_exact_forces_sent() {
    let dir = temp_dir("acquire-hw");
    let file = dir.join("nus.txt");
    let mut text = String::new();
    let mut expect = Vec::new();
    let mut t = 0u64;
    for i in 0..150u32 {
        let heel = (i * 37 % 9000) as f32 * 0.1;
        let toe = if i % 17 == 0 {
            None
        } else {
            Some((i * 53 % 7000) as f32 * 0.1)
        };
        let (f, n) = nus::encode_force(
            i as u8,
            2_000_000 + i * 5_000,
            1,
            0b111,
            [Some(heel), Some(12.3), toe, None],
        );
        let mut bytes = f[..n].to_vec();
        if i == 40 {
            bytes[7] ^= 0x10; // corrupted on the way: CRC fails, dropped
        } else {
            expect.push((i, heel, toe));
        }
        // Frames split across notifications at an arbitrary point, as a byte stream may be.
        let cut = (i as usize % 5) + 3;
        for (k, part) in [&bytes[..cut], &bytes[cut..]].into_iter().enumerate() {
            text.push_str(&replay::format_line(t + k as u64 * 200_000, 0, part));
            text.push('\n');
        }
        t += 5_000_000;
    }
    std::fs::write(&file, text).unwrap();
    let r = run_acquire(&[
        "--source",
        "ble-replay",
        "--ble-profile",
        "nus-insole",
        "--ble-file",
        file.to_str().unwrap(),
        "--speed",
        "4",
    ]);
    assert!(r.success, "exo-acquire failed:\n{}", r.log);
    assert!(r.imu.is_empty());
    assert_eq!(r.plantar.len(), expect.len(), "{}", r.log);
    for (p, (i, heel, toe)) in r.plantar.iter().zip(&expect) {
        assert_eq!(p.seq, u64::from(*i));
        assert_eq!(p.foot, 1, "foot from the frame");
        assert_eq!(
            p.device_time_ns,
            (2_000_000 + u64::from(*i) * 5_000) * 1_000
        );
        assert_eq!(p.force[cell::HEEL], (heel / 0.1).round() * 0.1);
        assert_eq!(p.force[cell::MID], 123.0 * 0.1);
        match toe {
            Some(t) => {
                assert_eq!(p.valid_mask, 0b111);
                assert_eq!(p.force[cell::TOE], (t / 0.1).round() * 0.1);
            }
            None => assert_eq!(p.valid_mask, 0b011, "no toe reading"),
        }
    }
    assert!(r.log.contains("bad_frames=1"), "{}", r.log);
}

#[test]
fn loadsol_export_replays_as_plantar_samples() {
    let dir = temp_dir("acquire-hw");
    let file = dir.join("export.txt");
    let mut text = String::from(
        "loadapp_2024_01_17_14_48_48_148.loadflux\ncomment walk\n\
\tX-L::heel\tX-L::medial\tX-L::lateral\tX-L\t\tY-R::lateral\tY-R::medial\tY-R::heel\tY-R\t\n\
Time[secs]\tForce[N]\tForce[N]\tForce[N]\tForce[N]\tTime[secs]\tForce[N]\tForce[N]\tForce[N]\tForce[N]\t\n",
    );
    for i in 0..100u32 {
        let t = format!("{}.{:03}", i * 5 / 1000, i * 5 % 1000);
        let l = if i == 50 {
            "-1.000\t-1.000\t-1.000".to_string()
        } else {
            format!("{}.5\t{}.25\t{}.75", i, i + 1, i + 2)
        };
        text.push_str(&format!(
            "{t}\t{l}\t0\t{t}\t{}.0\t{}.0\t{}.0\t0\t\n",
            i + 3,
            i + 4,
            i + 5
        ));
    }
    std::fs::write(&file, text).unwrap();
    let r = run_acquire(&[
        "--source",
        "loadsol",
        "--loadsol-file",
        file.to_str().unwrap(),
        "--speed",
        "4",
    ]);
    assert!(r.success, "exo-acquire failed:\n{}", r.log);
    let left: Vec<&PlantarSample> = r.plantar.iter().filter(|p| p.foot == 0).collect();
    let right: Vec<&PlantarSample> = r.plantar.iter().filter(|p| p.foot == 1).collect();
    assert_eq!((left.len(), right.len()), (100, 100), "{}", r.log);
    for (i, p) in left.iter().enumerate() {
        assert_eq!(p.seq, i as u64);
        assert_eq!(p.flags, flags::REPLAY);
        if i == 50 {
            assert_eq!(p.valid_mask, 0, "dropout");
            continue;
        }
        assert_eq!(p.valid_mask, 0b111);
        assert_eq!(p.force[cell::HEEL], i as f32 + 0.5);
        assert_eq!(p.force[cell::TOE], (i + 1) as f32 + 0.25, "medial → toe");
        assert_eq!(p.force[cell::MID], (i + 2) as f32 + 0.75, "lateral → mid");
    }
    let p = right[10];
    assert_eq!(
        (p.force[cell::MID], p.force[cell::TOE], p.force[cell::HEEL]),
        (13.0, 14.0, 15.0)
    );
}

#[test]
fn bad_hardware_arguments_fail_with_clear_messages() {
    let r = run_acquire(&[
        "--source",
        "ble-replay",
        "--ble-file",
        "/nonexistent/rec.txt",
    ]);
    assert!(!r.success);
    assert!(
        r.log.contains("cannot read /nonexistent/rec.txt"),
        "{}",
        r.log
    );
    let r = run_acquire(&["--source", "tsnd151"]);
    assert!(!r.success);
    assert!(r.log.contains("--tsnd-left"), "{}", r.log);
    let r = run_acquire(&[
        "--source",
        "tsnd151",
        "--tsnd-right",
        "/dev/nonexistent-tty",
    ]);
    assert!(!r.success);
    assert!(
        r.log
            .contains("cannot open the serial port /dev/nonexistent-tty"),
        "{}",
        r.log
    );
    let r = run_acquire(&["--source", "tsnd151-emulated", "--tsnd-acc-range", "3"]);
    assert!(!r.success);
    assert!(r.log.contains("expected 2, 4, 8 or 16"), "{}", r.log);
}
