//! Tests that catch a broken gait model, protocol or radio.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use exo_shared::flags;

use super::*;

// --- allocation counter (this thread only), to check that the stream's hot path allocates nothing
struct Counting;
thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(p, l, n) }
    }
}
#[global_allocator]
static GLOBAL: Counting = Counting;
fn allocs() -> u64 {
    ALLOCS.with(|c| c.get())
}

const SEED: u64 = 7;

fn sum6(w: &Walker, t: f64) -> f64 {
    (0..2)
        .map(|f| w.force(f, t).iter().map(|&x| x as f64).sum::<f64>())
        .sum()
}

/// Every (subject, trial) of a small population.
fn walks() -> Vec<(SubjectParams, TrialPlan, Walker)> {
    let mut out = Vec::new();
    for i in 0..4 {
        let s = SubjectParams::generate(SEED, i);
        for p in paper_protocol(SEED, &s) {
            let w = Walker::new(&s, &p, SEED);
            out.push((s.clone(), p, w));
        }
    }
    out
}

/// Stances from a heel strike to the next toe-off of the same foot.
fn stances(w: &Walker) -> Vec<(usize, f64, f64)> {
    let ev = w.events();
    let mut out = Vec::new();
    for (i, e) in ev.iter().enumerate() {
        if e.kind != EventKind::HeelStrike {
            continue;
        }
        let next = ev[i + 1..]
            .iter()
            .find(|x| x.foot == e.foot && x.bout == e.bout);
        if let Some(to) = next.filter(|to| to.kind == EventKind::ToeOff) {
            out.push((e.foot, e.t_s, to.t_s));
        }
    }
    out
}

/// Swings (toe-off → heel strike) with the step index and the bout's step count.
fn swings(w: &Walker) -> Vec<(usize, f64, f64, u32, u32)> {
    let ev = w.events();
    let mut out = Vec::new();
    for e in ev.iter().filter(|e| e.kind == EventKind::ToeOff) {
        let hs = ev
            .iter()
            .find(|x| {
                x.kind == EventKind::HeelStrike
                    && x.foot == e.foot
                    && x.bout == e.bout
                    && x.step == e.step
            })
            .unwrap();
        out.push((e.foot, e.t_s, hs.t_s, e.step, w.bouts()[e.bout].steps));
    }
    out
}

#[test]
fn subjects_vary_and_are_sane() {
    let subs: Vec<SubjectParams> = (0..9).map(|i| SubjectParams::generate(1, i)).collect();
    assert_eq!(subs[0].id, "s01");
    assert_eq!(subs[8].id, "s09");
    for s in &subs {
        assert!(
            (45.0..=110.0).contains(&s.body_mass_kg),
            "{}",
            s.body_mass_kg
        );
        for c in s.stand_cells {
            assert!((c.iter().sum::<f64>() - 1.0).abs() < 1e-9 && c.iter().all(|&x| x > 0.0));
        }
    }
    let mean = subs.iter().map(|s| s.body_mass_kg).sum::<f64>() / 9.0;
    assert!((55.0..90.0).contains(&mean), "mean mass {mean}");
    assert!(subs.windows(2).all(|w| w[0].body_mass_kg != w[1].body_mass_kg && w[0].cadence_spm != w[1].cadence_spm));
    assert_eq!(SubjectParams::generate(1, 3), subs[3]);
    assert_ne!(SubjectParams::generate(2, 3), subs[3]);
}

#[test]
fn protocol_is_the_papers() {
    let mut legs = [0usize; 2];
    for i in 0..9 {
        let s = SubjectParams::generate(1, i);
        let plans = paper_protocol(1, &s);
        assert_eq!(plans.len(), 10);
        assert_eq!(
            plans
                .iter()
                .filter(|p| p.kind == TrialKind::Patterned)
                .count(),
            8
        );
        assert_eq!(plans[8].kind, TrialKind::Random);
        assert_eq!(plans[9].kind, TrialKind::Random);
        assert_eq!(plans[0].name, "t01");
        assert_eq!(plans[9].name, "t10");
        let mut right_first = 0;
        for p in &plans {
            assert_eq!(p.duration_s, 30.0);
            assert!(p.bouts.len() >= 3, "{}: {} bouts", p.name, p.bouts.len());
            for b in &p.bouts {
                legs[b.start_leg] += 1;
                assert!(b.steps >= 2);
                if p.kind == TrialKind::Patterned {
                    assert!((2..=8).contains(&b.steps));
                    assert_eq!(
                        b.start_leg, p.bouts[0].start_leg,
                        "a patterned trial starts every bout with one leg"
                    );
                }
            }
            if p.kind == TrialKind::Patterned {
                right_first += (p.first_leg() == Some(1)) as usize;
                for w in p.bouts.windows(2) {
                    let end = w[0].t_start_s + gait::nominal_bout_s(&s, w[0].steps, w[0].speed);
                    assert!(
                        w[1].t_start_s - end >= 1.5 - 1e-9,
                        "pause {:.2}",
                        w[1].t_start_s - end
                    );
                }
            }
            let w = Walker::new(&s, p, 1);
            let last = w.bouts().last().unwrap();
            assert!(
                last.t_still_s < p.duration_s,
                "{} {}: walk ends at {:.2}",
                s.id,
                p.name,
                last.t_still_s
            );
            assert!(w.bouts()[0].t_shift_s > 0.5, "quiet standing first");
        }
        assert_eq!(
            right_first, 4,
            "half of the patterned trials start with the right leg"
        );
        // every step count 2..8 appears in the patterned trials
        for n in 2..=8 {
            assert!(
                plans[..8]
                    .iter()
                    .any(|p| p.bouts.iter().any(|b| b.steps == n)),
                "no bout of {n} steps"
            );
        }
        assert_eq!(paper_protocol(1, &s), plans, "deterministic");
    }
    assert!(legs[0] > 0 && legs[1] > 0);
}

#[test]
fn standing_force_sums_to_body_weight() {
    for (s, p, w) in walks() {
        let bw = s.body_weight_n();
        assert!((w.body_weight_n() - bw).abs() < 1e-9);
        let mut quiet = vec![(0.0, w.bouts()[0].t_shift_s)];
        for b in w.bouts().windows(2) {
            quiet.push((b[0].t_still_s, b[1].t_shift_s));
        }
        quiet.push((w.bouts().last().unwrap().t_still_s, p.duration_s));
        for (a, b) in quiet {
            let mut t = a;
            while t < b {
                let total = sum6(&w, t);
                assert!(
                    (total - bw).abs() < 0.005 * bw,
                    "{} {} t={t:.2}: {total:.1} N vs {bw:.1} N",
                    s.id,
                    p.name
                );
                for f in 0..2 {
                    let load: f32 = w.force(f, t).iter().sum();
                    assert!(load as f64 > 0.3 * bw, "both feet loaded when standing");
                    // IMU at rest: gravity on z, little rotation
                    let (acc, gyr) = w.imu(f, t);
                    let g = acc.iter().map(|&x| (x * x) as f64).sum::<f64>().sqrt();
                    assert!((g - G).abs() < 0.05, "|acc| {g}");
                    assert!(acc[2] > 9.5, "z up: {acc:?}");
                    assert!(gyr.iter().all(|x| x.abs() < 0.1), "{gyr:?}");
                }
                t += 0.05;
            }
        }
    }
}

#[test]
fn load_moves_smoothly_and_stays_near_body_weight_in_walking() {
    for (s, p, w) in walks().into_iter().take(12) {
        let bw = s.body_weight_n();
        let mut prev = sum6(&w, 0.0);
        let mut t = 0.0;
        while t < p.duration_s {
            let total = sum6(&w, t);
            assert!(
                total > 0.55 * bw && total < 1.45 * bw,
                "{} {} t={t:.3}: {total:.0} of {bw:.0}",
                s.id,
                p.name
            );
            // 1 ms steps: no jumps
            assert!(
                (total - prev).abs() < 0.03 * bw,
                "t={t:.3}: {prev:.0} → {total:.0}"
            );
            prev = total;
            t += 0.001;
        }
    }
}

#[test]
fn swinging_foot_reads_zero() {
    for (_, _, w) in walks() {
        for (foot, to, hs, _, _) in swings(&w) {
            let mut t = to + 0.005;
            while t < hs - 0.005 {
                assert_eq!(
                    w.force(foot, t),
                    [0.0; 3],
                    "foot {foot} t={t:.3} in swing {to:.3}..{hs:.3}"
                );
                t += 0.01;
            }
            // and it carries load shortly after heel strike
            let f = w.force(foot, hs + 0.04);
            assert!(
                f[0] > 20.0 && f[0] > f[2],
                "heel first at heel strike: {f:?}"
            );
        }
    }
}

#[test]
fn heel_peak_precedes_toe_peak_in_each_stance() {
    let mut n = 0;
    for (s, p, w) in walks() {
        for (foot, hs, to) in stances(&w) {
            let (mut th, mut hmax, mut tt, mut tmax) = (hs, -1.0f32, hs, -1.0f32);
            let mut t = hs;
            while t <= to {
                let f = w.force(foot, t);
                if f[0] > hmax {
                    (hmax, th) = (f[0], t);
                }
                if f[2] > tmax {
                    (tmax, tt) = (f[2], t);
                }
                t += 0.002;
            }
            let d = to - hs;
            assert!(
                th < tt,
                "{} {} foot {foot} stance {hs:.2}..{to:.2}: heel peak {th:.3} toe peak {tt:.3}",
                s.id,
                p.name
            );
            assert!(
                th < hs + 0.4 * d && tt > hs + 0.6 * d,
                "heel peak early, toe peak late: {th:.3} {tt:.3} in {hs:.3}..{to:.3}"
            );
            assert!(hmax as f64 > 0.3 * s.body_weight_n() && tmax as f64 > 0.3 * s.body_weight_n());
            n += 1;
        }
    }
    assert!(n > 300, "{n} stances");
}

#[test]
fn shank_pitch_rate_peaks_in_swing_before_heel_strike() {
    let mut steady = Vec::new();
    for (s, _, w) in walks() {
        for (foot, to, hs, step, steps) in swings(&w) {
            let (mut tmin, mut gmin) = (to, f32::MAX);
            let mut t = to - 0.3;
            while t < hs + 0.3 {
                let (_, g) = w.imu(foot, t);
                if g[1] < gmin {
                    (gmin, tmin) = (g[1], t);
                }
                t += 0.001;
            }
            assert!(
                tmin > to && tmin < hs - 0.05,
                "{} foot {foot}: peak at {tmin:.3}, swing {to:.3}..{hs:.3}",
                s.id
            );
            let (_, g_hs) = w.imu(foot, hs);
            assert!(
                g_hs[1] > 0.3 * gmin,
                "the swing has slowed down by heel strike"
            );
            let first_or_last = step == 0 || step + 1 == steps;
            if !first_or_last {
                steady.push(gmin);
                assert!(gmin < -1.5, "{gmin}");
            } else {
                // a shuffle (a short first or last step) swings slower
                assert!(gmin < -0.8, "{gmin}");
            }
            // the other axes stay smaller than pitch
            let (_, g_mid) = w.imu(foot, tmin);
            assert!(
                // (yaw: the swing's own, plus the heading rate in a turn)
                g_mid[0].abs() < 0.5 * g_mid[1].abs() && g_mid[2].abs() < g_mid[1].abs(),
                "{g_mid:?}"
            );
        }
    }
    let mean = steady.iter().sum::<f32>() / steady.len() as f32;
    assert!(
        (-5.5..-3.0).contains(&mean),
        "steady swing pitch rate {mean:.2} rad/s"
    );
}

#[test]
fn motion_leads_the_first_toe_off() {
    for (s, p, w) in walks() {
        for b in w.bouts() {
            let to = b.t_first_toe_off_s;
            let lead = b.start_leg;
            let stance = 1 - lead;
            let bw = s.body_weight_n();
            // before the first toe-off: forward tilt / roll shows on the gyros of both shanks …
            let t_cue = to - 0.12;
            let (acc0, _) = w.imu(stance, b.t_shift_s - 0.05);
            let (acc1, _) = w.imu(stance, t_cue);
            let moved = (0..3)
                .map(|k| (acc1[k] - acc0[k]).abs())
                .fold(0.0, f32::max);
            let gyr_any = (0..2)
                .map(|f| {
                    w.imu(f, t_cue)
                        .1
                        .iter()
                        .map(|x| x.abs())
                        .fold(0.0, f32::max)
                })
                .fold(0.0, f32::max);
            assert!(
                moved > 0.1 || gyr_any > 0.1,
                "{} {}: no IMU cue 0.12 s before the first toe-off ({moved}, {gyr_any})",
                s.id,
                p.name
            );
            // … and the weight has moved to the stance foot
            let load: f32 = w.force(stance, to - 0.03).iter().sum();
            assert!(
                load as f64 > 0.8 * bw,
                "stance foot carries the body before the first toe-off"
            );
            let shift = to - b.t_shift_s;
            assert!(
                (0.2 - 1e-9..=0.4 + 1e-9).contains(&shift),
                "weight shift {shift:.3} s"
            );
        }
    }
}

#[test]
fn start_and_stop_are_less_regular_than_steady_gait() {
    // relative spread of step times (toe-off to toe-off of the other foot) at the start and in
    // steady gait, over all bouts of a few subjects
    let (mut first, mut steady) = (Vec::new(), Vec::new());
    for (s, _, w) in walks() {
        let ev = w.events();
        let nominal = s.step_time_s(1.0);
        for (bi, b) in w.bouts().iter().enumerate() {
            let tos: Vec<f64> = ev
                .iter()
                .filter(|e| e.bout == bi && e.kind == EventKind::ToeOff)
                .map(|e| e.t_s)
                .collect();
            first.push((tos[1] - tos[0]) / nominal);
            for k in 2..(b.steps as usize).saturating_sub(1) {
                steady.push((tos[k] - tos[k - 1]) / nominal);
            }
        }
    }
    let sd = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
    };
    assert!(
        sd(&first) > 1.5 * sd(&steady),
        "first {:.3} steady {:.3}",
        sd(&first),
        sd(&steady)
    );
}

#[test]
fn walker_is_deterministic() {
    let s = SubjectParams::generate(3, 2);
    let p = &paper_protocol(3, &s)[4];
    let (a, b, c) = (
        Walker::new(&s, p, 3),
        Walker::new(&s, p, 3),
        Walker::new(&s, p, 4),
    );
    let mut differs = false;
    for k in 0..3000 {
        let t = k as f64 * 0.01;
        assert_eq!(a.imu(0, t), b.imu(0, t));
        assert_eq!(a.force(1, t), b.force(1, t));
        differs |= a.imu(0, t) != c.imu(0, t);
    }
    assert!(differs, "another seed walks differently");
    assert_eq!(trial_to_dataset(&s, p, 3), trial_to_dataset(&s, p, 3));
}

#[test]
fn dataset_trial_has_the_expected_columns() {
    let s = SubjectParams::generate(1, 0);
    let p = &paper_protocol(1, &s)[0];
    let t = trial_to_dataset(&s, p, 1);
    assert_eq!(t.len(), 3000);
    assert_eq!(t.sites, ["shank_left", "shank_right"]);
    let h = t.header();
    assert_eq!(h.len(), 1 + 12 + 6);
    assert_eq!(
        &h[13..],
        [
            "left_heel",
            "left_mid",
            "left_toe",
            "right_heel",
            "right_mid",
            "right_toe"
        ]
    );
    assert!((t.t[1] - 0.01).abs() < 1e-12);
    assert!(
        t.force
            .iter()
            .all(|f| f.iter().flatten().all(|&x| x >= 0.0)),
        "never negative"
    );
    // noise is there: standing rows differ from each other
    assert_ne!(t.imu[10][0], t.imu[11][0]);
}

fn collect(stream: &mut RawStream, n: usize) -> Vec<RawSample> {
    (0..n).map_while(|_| stream.next()).collect()
}

#[test]
fn raw_stream_timing_rates_and_dropouts() {
    let s = SubjectParams::generate(1, 1);
    let plans = paper_protocol(1, &s)[..1].to_vec();
    let t0 = 5_000_000_000_000u64;
    let cfg = RadioConfig {
        drop_prob: 0.03,
        ..RadioConfig::default()
    };
    let all: Vec<RawSample> = RawStream::with_config(&s, plans, 1, t0, false, cfg).collect();
    // time order of delivery
    assert!(all.windows(2).all(|w| w[0].t_recv_ns() <= w[1].t_recv_ns()));
    let mut last_seq = [None::<u64>; DEVICES];
    let mut gaps = [0u64; DEVICES];
    let mut count = [0u64; DEVICES];
    let mut first_last_meas = [(u64::MAX, 0u64); DEVICES];
    for x in &all {
        let d = x.device();
        assert!(
            x.t_recv_ns() >= x.t_meas_ns() + 1_000_000,
            "received a few ms after measured"
        );
        assert!(x.t_recv_ns() <= x.t_meas_ns() + 60_000_000);
        if let Some(prev) = last_seq[d] {
            assert!(x.seq() > prev, "seq increases per device");
            gaps[d] += x.seq() - prev - 1;
        }
        last_seq[d] = Some(x.seq());
        count[d] += 1;
        let fl = &mut first_last_meas[d];
        fl.0 = fl.0.min(x.t_meas_ns());
        fl.1 = fl.1.max(x.t_meas_ns());
        match x {
            RawSample::Imu(i) => {
                assert_eq!(i.flags, flags::SIMULATED);
                assert_eq!(i.t_pub_ns, 0);
                assert!(i.sensor < 2);
            }
            RawSample::Plantar(p) => {
                assert_eq!(p.flags, flags::SIMULATED);
                assert_eq!(p.t_pub_ns, 0);
                assert_eq!(p.valid_mask, 0b111);
                assert!(p.force.iter().all(|&f| f >= 0.0));
                assert_eq!(p.force[exo_shared::cell::AUX], 0.0);
            }
        }
    }
    for d in 0..DEVICES {
        assert!(gaps[d] > 0, "device {d}: dropouts leave gaps in seq");
        // rate from the sequence numbers over the measured span: 1000 / 200 Hz ± drift
        let span_s = (first_last_meas[d].1 - first_last_meas[d].0) as f64 * 1e-9;
        let seqs = (count[d] + gaps[d] - 1) as f64;
        let rate = seqs / span_s;
        let want = if d < 2 { 1000.0 } else { 200.0 };
        assert!((rate / want - 1.0).abs() < 2e-4, "device {d}: {rate:.3} Hz");
        // every sample of the 30 s trial is accounted for
        assert!(
            ((count[d] + gaps[d]) as f64 - want * 30.0).abs() <= 1.0,
            "device {d}: {} samples",
            count[d] + gaps[d]
        );
        // received ≈ delivered at the rate, less the lost ones
        let lost = gaps[d] as f64 / (count[d] + gaps[d]) as f64;
        assert!(lost < 0.2, "device {d}: {lost}");
    }
}

#[test]
fn raw_stream_clocks_packets_and_estimates() {
    let s = SubjectParams::generate(1, 2);
    let plans = paper_protocol(1, &s)[..1].to_vec();
    let t0 = 1_000_000_000u64;
    let mut stream = RawStream::new(&s, plans, 1, t0, false);
    let all = collect(&mut stream, 24_000);
    let mut per: [Vec<&RawSample>; DEVICES] = Default::default();
    for x in &all {
        per[x.device()].push(x);
    }
    for (d, v) in per.iter().enumerate() {
        let period = if d < 2 {
            IMU_PERIOD_NS
        } else {
            PLANTAR_PERIOD_NS
        } as f64;
        let (mut bursts, mut drift_sum, mut pairs) = (1, 0.0, 0);
        for w in v.windows(2) {
            let (a, b) = (w[0], w[1]);
            let (da, db) = match (a, b) {
                (RawSample::Imu(a), RawSample::Imu(b)) => (a.device_time_ns, b.device_time_ns),
                (RawSample::Plantar(a), RawSample::Plantar(b)) => {
                    (a.device_time_ns, b.device_time_ns)
                }
                _ => unreachable!(),
            };
            let dseq = b.seq() - a.seq();
            assert_eq!(
                db - da,
                dseq * period as u64,
                "device clock ticks at its period"
            );
            let dm = (b.t_meas_ns() as f64 - a.t_meas_ns() as f64) / dseq as f64;
            assert!((dm / period - 1.0).abs() < 0.01, "t_meas spacing {dm}");
            drift_sum += dm;
            pairs += 1;
            if b.t_recv_ns() != a.t_recv_ns() {
                bursts += 1;
            }
        }
        let mean = drift_sum / pairs as f64;
        assert!(
            (mean / period - 1.0).abs() < 60e-6,
            "host period within ±50 ppm of nominal: {mean}"
        );
        // delivery in packets: several samples per receipt time
        let per_packet = v.len() as f64 / bursts as f64;
        let (lo, hi) = if d < 2 { (5.0, 20.0) } else { (1.0, 4.0) };
        assert!(
            per_packet >= lo && per_packet <= hi,
            "device {d}: {per_packet:.1} samples per packet"
        );
        // the measurement time estimate stays within a millisecond of the sample grid
        let first = v[0].t_meas_ns() as f64 - t0 as f64;
        assert!(first > -1e6 && first < period + 1e6);
    }
    // trial_at maps host time back to the trial
    assert_eq!(
        stream.trial_at(t0 + 2_500_000_000).map(|x| (x.0, x.1)),
        Some((0, 0))
    );
    assert_eq!(stream.trial_at(t0 + 31_000_000_000), None);
}

#[test]
fn raw_stream_is_deterministic_and_matches_the_dataset() {
    let s = SubjectParams::generate(5, 0);
    let plans = paper_protocol(5, &s)[2..3].to_vec();
    let t0 = 77_000_000_000u64;
    let a = collect(&mut RawStream::new(&s, plans.clone(), 5, t0, false), 30_000);
    let b = collect(&mut RawStream::new(&s, plans.clone(), 5, t0, false), 30_000);
    assert_eq!(a, b);
    let c = collect(&mut RawStream::new(&s, plans.clone(), 6, t0, false), 30_000);
    assert_ne!(a, c);

    // the same walk in the dataset: compare the live samples nearest to each 100 Hz row
    let trial = trial_to_dataset(&s, &plans[0], 5);
    let all: Vec<RawSample> = RawStream::new(&s, plans.clone(), 5, t0, false).collect();
    let mut gyr_err = Vec::new();
    let mut force_err = Vec::new();
    let (mut dot, mut n2a, mut n2b) = (0.0, 0.0, 0.0);
    for x in &all {
        let t_rel = (x.t_meas_ns() as f64 - t0 as f64) * 1e-9;
        let row = (t_rel * 100.0).round();
        if row < 0.0 || row as usize >= trial.len() || (t_rel * 100.0 - row).abs() > 0.05 {
            continue;
        }
        let r = row as usize;
        match x {
            RawSample::Imu(i) if i.sensor == 1 => {
                let (live, ds) = (i.gyr[1] as f64, trial.imu[r][1][4] as f64);
                gyr_err.push((live - ds).abs());
                dot += live * ds;
                n2a += live * live;
                n2b += ds * ds;
            }
            RawSample::Plantar(p) if p.foot == 0 => {
                for c in 0..3 {
                    force_err.push((p.force[c] as f64 - trial.force[r][0][c] as f64).abs());
                }
            }
            _ => {}
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    assert!(gyr_err.len() > 1000 && force_err.len() > 1000);
    assert!(
        median(&mut gyr_err) < 0.05,
        "gyro median diff {}",
        median(&mut gyr_err)
    );
    assert!(
        median(&mut force_err) < 8.0,
        "force median diff {}",
        median(&mut force_err)
    );
    assert!(
        dot / (n2a.sqrt() * n2b.sqrt()) > 0.99,
        "live and dataset signals are the same walk"
    );
}

#[test]
fn raw_stream_cycles_forever_and_does_not_allocate_per_sample() {
    let s = SubjectParams::generate(1, 4);
    let mut plans = paper_protocol(1, &s)[..2].to_vec();
    for p in &mut plans {
        p.duration_s = 6.0;
        p.bouts.retain(|b| b.t_start_s + 4.5 < 6.0);
    }
    let t0 = 10_000_000_000u64;
    let mut stream = RawStream::new(&s, plans, 1, t0, true);
    // warm up: the first packet of every device and its walker
    for _ in 0..100 {
        stream.next().unwrap();
    }
    let before = allocs();
    for _ in 0..4000 {
        stream.next().unwrap();
    }
    assert_eq!(
        allocs() - before,
        0,
        "RawStream::next allocated within a trial"
    );
    // past two cycles of the 12 s protocol: still going, seq keeps counting
    let mut last = None;
    let mut n = 0;
    for x in stream.by_ref() {
        if x.device() == 0 {
            if let Some(p) = last {
                assert!(x.seq() > p);
            }
            last = Some(x.seq());
        }
        n += 1;
        if x.t_meas_ns() > t0 + 26_000_000_000 {
            break;
        }
    }
    assert!(n + 4100 > 26 * 2300, "{n}");
    assert_eq!(
        stream.trial_at(t0 + 25_000_000_000).map(|x| (x.0, x.1)),
        Some((2, 0))
    );
    assert!(stream.peek_t_recv_ns().is_some());
}

#[test]
fn empty_or_degenerate_plans_do_not_panic() {
    let s = SubjectParams::generate(1, 0);
    let mut p = paper_protocol(1, &s)[0].clone();
    p.bouts.clear();
    let w = Walker::new(&s, &p, 1);
    assert!((sum6(&w, 10.0) - s.body_weight_n()).abs() < 0.01 * s.body_weight_n());
    assert_eq!(RawStream::new(&s, vec![], 1, 0, true).next(), None);
    let mut zero = p.clone();
    zero.duration_s = 0.0;
    assert_eq!(RawStream::new(&s, vec![zero], 1, 0, false).next(), None);
    // overlapping bouts and odd speeds are clamped, not a panic
    let mut odd = paper_protocol(1, &s)[1].clone();
    for b in &mut odd.bouts {
        b.t_start_s = 1.0;
        b.speed = 9.0;
        b.steps = 1;
        b.start_leg = 5;
    }
    let w = Walker::new(&s, &odd, 1);
    for k in 0..3000 {
        let t = k as f64 * 0.01;
        assert!(
            w.force(0, t).iter().all(|x| x.is_finite())
                && w.imu(1, t).0.iter().all(|x| x.is_finite())
        );
    }
}

#[test]
fn live_pipeline_frames_match_the_dataset() {
    // raw stream → the real resampler → 100 Hz frames, against trial_to_dataset for the same walk
    let s = SubjectParams::generate(2, 3);
    let plan = paper_protocol(2, &s)[5].clone();
    let t0 = 4_000 * exo_shared::FRAME_PERIOD_NS; // trial t = 0 on the frame grid
    let stream = RawStream::new(&s, vec![plan.clone()], 2, t0, false);
    // RawSample is exo_shared::raw::Raw, what the resampler takes: no conversion
    let frames = exo_resample::resample_offline(exo_resample::Config::default(), stream);
    let trial = trial_to_dataset(&s, &plan, 2);
    let truth = Walker::new(&s, &plan, 2);
    assert!(frames.len() > 2900, "{} frames", frames.len());
    let (mut n, mut live_res, mut ds_res, mut diff) = (0usize, 0.0, 0.0, Vec::new());
    let (mut live_fres, mut ds_fres) = (0.0, 0.0);
    for fr in &frames {
        let Some(r) = fr.index.checked_sub(4_000).map(|r| r as usize) else {
            continue;
        };
        if r >= trial.len() || fr.imu_valid & 0b11 != 0b11 {
            continue;
        }
        let t = r as f64 * 0.01;
        let (_, g) = truth.imu(1, t);
        let f = truth.force(0, t);
        let live = fr.imu[1][4] as f64;
        let ds = trial.imu[r][1][4] as f64;
        live_res += (live - g[1] as f64 - s.gyr_bias[1][1]).powi(2);
        ds_res += (ds - g[1] as f64 - s.gyr_bias[1][1]).powi(2);
        diff.push((live - ds).abs());
        // standing rows only for the force noise (interpolation error is large at heel strike)
        if f[0] > 50.0
            && truth
                .bouts()
                .iter()
                .all(|b| t < b.t_shift_s || t > b.t_still_s)
        {
            live_fres += (fr.force[0][0] - f[0]).powi(2) as f64;
            ds_fres += (trial.force[r][0][0] - f[0]).powi(2) as f64;
        }
        n += 1;
    }
    assert!(n > 2900, "{n}");
    diff.sort_by(f64::total_cmp);
    assert!(
        diff[n / 2] < 0.05,
        "median |live − dataset| gyro {:.4}",
        diff[n / 2]
    );
    // the same noise level (the resampler's interpolation averages neighbours a little)
    let ratio = (live_res / ds_res).sqrt();
    assert!(
        (0.55..1.3).contains(&ratio),
        "gyro noise live/dataset {ratio:.2}"
    );
    let fratio = (live_fres / ds_fres).sqrt();
    assert!(
        (0.55..1.3).contains(&fratio),
        "force noise live/dataset {fratio:.2}"
    );
}
