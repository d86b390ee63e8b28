//! `exo-import moticon` on real OpenGo exports (`tests/fixtures/moticon/`, see its README) and
//! on broken copies of them: what a trial gets, that the cell regions are the foot's, and that
//! bad input is refused by line and column without a panic.

use std::path::{Path, PathBuf};
use std::process::Command;

use exo_import::moticon::{self, MoticonError, Recording};
use exo_shared::payload::cell;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/moticon")
        .join(name)
}

const WALKS: [&str; 3] = [
    "230927_102114.txt",
    "230927_102137.txt",
    "230927_102231.txt",
];

fn read(name: &str) -> Recording {
    moticon::read(&fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn bytes(name: &str) -> Vec<u8> {
    std::fs::read(fixture(name)).unwrap()
}

/// The fixture's lines, and the index of its first data row.
fn lines(name: &str) -> (Vec<String>, usize) {
    let text = String::from_utf8(bytes(name)).unwrap();
    let lines: Vec<String> = text.lines().map(str::to_string).collect();
    let first = lines.iter().position(|l| !l.starts_with('#')).unwrap();
    (lines, first)
}

fn parse_lines(lines: &[String]) -> Result<Recording, MoticonError> {
    moticon::parse(Path::new("broken.txt"), lines.join("\n").as_bytes())
}

/// Total force of a foot per frame (heel + mid + toe).
fn total(r: &Recording, foot: usize) -> Vec<f32> {
    r.trial
        .force
        .iter()
        .map(|f| f[foot][..3].iter().sum())
        .collect()
}

/// Stances of a foot: frames from the total rising above 80 N to falling below 30 N.
fn stances(r: &Recording, foot: usize) -> Vec<(usize, usize)> {
    let tot = total(r, foot);
    let mut out = Vec::new();
    // Armed once the foot was off the ground: a trial's first stance (standing) is no step.
    let mut start = None;
    let mut armed = false;
    for (k, &v) in tot.iter().enumerate() {
        match start {
            None if v < 30.0 => armed = true,
            None if armed && v > 80.0 => start = Some(k),
            Some(s) if v < 30.0 => {
                if (30..150).contains(&(k - s)) {
                    out.push((s, k));
                }
                start = None;
            }
            _ => {}
        }
    }
    out
}

#[test]
fn every_fixture_imports_at_100_hz_with_both_feet() {
    for name in WALKS.iter().chain(["walking_with_events.txt"].iter()) {
        let r = read(name);
        let t = &r.trial;
        assert_eq!(t.sites, ["foot_left", "foot_right"], "{name}");
        assert!(t.len() > 250, "{name}: {} frames", t.len());
        for w in t.t.windows(2) {
            assert!((w[1] - w[0] - 0.01).abs() < 1e-9, "{name}: {w:?}");
        }
        for foot in 0..2 {
            for c in [cell::HEEL, cell::MID, cell::TOE] {
                assert!(t.has_force(foot, c), "{name}: foot {foot} cell {c}");
            }
            assert!(!t.has_force(foot, cell::AUX));
        }
        // Gravity is in the acceleration (g → m/s²): where the foot is stillest (least
        // rotation over 10 frames), the acceleration is 1 g.
        for site in 0..2 {
            let gyr = |row: &[[f32; 6]; 4]| row[site][3..].iter().map(|w| w * w).sum::<f32>();
            let still = (0..t.len() - 10)
                .min_by(|&a, &b| {
                    let e = |s: usize| t.imu[s..s + 10].iter().map(gyr).sum::<f32>();
                    e(a).total_cmp(&e(b))
                })
                .unwrap();
            let mut mean = [0.0f32; 3];
            for row in &t.imu[still..still + 10] {
                for a in 0..3 {
                    mean[a] += row[site][a] / 10.0;
                }
            }
            let g = mean.iter().map(|a| a * a).sum::<f32>().sqrt();
            assert!(
                (9.3..10.3).contains(&g),
                "{name}: site {site} |acc| {g} at rest"
            );
        }
        let peak = (0..2).flat_map(|f| total(&r, f)).fold(0.0f32, f32::max);
        assert!(
            (400.0..2500.0).contains(&peak),
            "{name}: peak foot force {peak} N"
        );
    }
    let r = read("230927_102231.txt");
    assert_eq!(
        r.header.insoles.as_deref(),
        Some("Left SN5968, Right SN9171")
    );
    assert_eq!(r.header.tag.as_deref(), Some("fast"));
    assert!(r.trimmed_rows > 0, "the export starts with one insole only");
    assert!(
        r.note("230927_102231.txt").contains("insoles=Left SN5968"),
        "{}",
        r.note("x")
    );
}

#[test]
fn cells_one_to_four_are_the_heel_and_nine_to_sixteen_the_toes() {
    // Load-weighted centre of each region's force within a stance (0 = contact, 1 = lift-off):
    // the heel carries the start of a stance, the toes its end.
    let mut checked = 0;
    for name in WALKS {
        let r = read(name);
        for foot in 0..2 {
            for (a, b) in stances(&r, foot) {
                let centre = |c: usize| {
                    let (mut sum, mut w) = (0.0f64, 0.0f64);
                    for k in a..b {
                        let v = f64::from(r.trial.force[k][foot][c]);
                        sum += v * (k - a) as f64;
                        w += v;
                    }
                    sum / w.max(1e-9) / (b - a) as f64
                };
                let (heel, mid, toe) = (centre(cell::HEEL), centre(cell::MID), centre(cell::TOE));
                assert!(
                    heel < mid && mid < toe,
                    "{name} foot {foot} stance {a}..{b}: heel {heel:.2} mid {mid:.2} toe {toe:.2}"
                );
                checked += 1;
            }
        }
    }
    assert!(checked >= 20, "only {checked} stances");
}

#[test]
fn the_toe_force_falls_to_50_n_at_moticons_own_toe_offs() {
    // The insole's step detector marks toe-offs in its `steps` channel; the gait tracker's swing
    // onset (toe force falling through 50 N after being above 100 N) must find the same ones.
    let (mut matched, mut events) = (0, 0);
    let mut worst = 0.0f64;
    for name in WALKS {
        let r = read(name);
        for foot in 0..2u32 {
            let toe: Vec<f32> = r
                .trial
                .force
                .iter()
                .map(|f| f[foot as usize][cell::TOE])
                .collect();
            let mut ours = Vec::new();
            let mut armed = false;
            for k in 1..toe.len() {
                armed |= toe[k] > 100.0;
                if armed && toe[k - 1] >= 50.0 && toe[k] < 50.0 {
                    ours.push(k);
                    armed = false;
                }
            }
            for s in r.steps.iter().filter(|s| s.foot == foot && s.toe_off) {
                events += 1;
                let near = ours
                    .iter()
                    .map(|&k| (k as f64 - s.frame as f64).abs() / 100.0)
                    .fold(f64::INFINITY, f64::min);
                if near <= 0.1 {
                    matched += 1;
                    worst = worst.max(near);
                }
            }
        }
    }
    assert!(
        events >= 20,
        "{events} toe-offs in the fixtures' steps channels"
    );
    assert!(
        matched * 10 >= events * 9,
        "{matched} of {events} Moticon toe-offs have a swing onset within 0.1 s"
    );
    eprintln!("{matched}/{events} toe-offs matched, worst {worst:.2} s");
}

#[test]
fn a_short_gap_of_one_insole_is_interpolated_between_its_neighbours() {
    let (mut l, first) = lines("230927_102231.txt");
    let whole = parse_lines(&l).unwrap();
    // Blank the right insole's fields on 3 rows well inside the recording.
    blank(&mut l, first, 400, 3, "right");
    let r = parse_lines(&l).unwrap();
    assert_eq!(r.filled[1], whole.filled[1] + 3);
    assert_eq!(r.trial.len(), whole.trial.len());
    // The filled frames lie between the frames around them.
    let k = (0..r.trial.len())
        .find(|&j| r.trial.imu[j][1] != whole.trial.imu[j][1])
        .expect("the blanked rows changed nothing");
    for j in k..k + 3 {
        for c in 0..6 {
            let (a, b) = (r.trial.imu[k - 1][1][c], r.trial.imu[k + 3][1][c]);
            let v = r.trial.imu[j][1][c];
            assert!(
                v >= a.min(b) - 1e-4 && v <= a.max(b) + 1e-4,
                "frame {j} channel {c}: {v} outside {a}..{b}"
            );
        }
    }
}

fn err(lines: &[String]) -> String {
    match parse_lines(lines) {
        Ok(_) => panic!("accepted"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_exports_are_refused_by_line_column_and_what_was_expected() {
    let (orig, first) = lines("230927_102231.txt");

    let mut l = orig.clone();
    let mut f: Vec<String> = l[first + 100].split('\t').map(str::to_string).collect();
    f[30] = "12,5".into();
    l[first + 100] = f.join("\t");
    let e = err(&l);
    assert!(
        e.contains(&format!("line {}, column 31", first + 101))
            && e.contains("right pressure 5")
            && e.contains("\"12,5\"")
            && e.contains("a finite number"),
        "{e}"
    );

    let mut l = orig.clone();
    l[first - 1] = l[first - 1].replace("right angular Y[dps]", "right angular Q[dps]");
    let e = err(&l);
    assert!(
        e.contains(&format!("line {first}")) && e.contains("right angular Y"),
        "{e}"
    );

    let mut l = orig.clone();
    l[first - 1] = l[first - 1].replace("left acceleration X[g]", "left acceleration X[mg]");
    let e = err(&l);
    assert!(
        e.contains("left acceleration X[mg]") && e.contains("[g] or [m/s²]"),
        "{e}"
    );

    // 50 Hz: every other row.
    let l: Vec<String> = orig
        .iter()
        .enumerate()
        .filter(|(i, _)| *i < first || (i - first) % 2 == 0)
        .map(|(_, s)| s.clone())
        .collect();
    let e = err(&l);
    assert!(e.contains("0.0200 s apart") && e.contains("100 Hz"), "{e}");

    // 0.3 s without the left insole.
    let mut l = orig.clone();
    blank(&mut l, first, 300, 30, "left");
    let e = err(&l);
    assert!(
        e.contains("the left insole has no data for 0.30 s") && e.contains("split the recording"),
        "{e}"
    );

    // Time going backwards.
    let mut l = orig.clone();
    l.swap(first + 200, first + 201);
    let e = err(&l);
    assert!(
        e.contains(&format!("line {}", first + 202)) && e.contains("does not increase"),
        "{e}"
    );

    // Not an export at all: a dataset CSV.
    let e = err(&["t,shank_left_acc_x".to_string(), "0.0,1.0".to_string()]);
    assert!(
        e.contains("line 1") && e.contains("not an OpenGo text export"),
        "{e}"
    );
    let e = err(&[]);
    assert!(e.contains("not an OpenGo text export"), "{e}");
}

#[test]
fn mutated_exports_never_panic() {
    let orig = bytes("230927_102231.txt");
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    for _ in 0..150 {
        let mut b = orig.clone();
        for _ in 0..1 + next() % 8 {
            let at = (next() % b.len() as u64) as usize;
            match next() % 4 {
                0 => b[at] = (next() % 256) as u8,
                1 => {
                    b.remove(at);
                }
                2 => b.insert(at, b"\t\n-.e#"[(next() % 6) as usize]),
                _ => b.truncate(at),
            }
        }
        let _ = moticon::parse(Path::new("mutated.txt"), &b);
    }
}

fn exo_import(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_exo-import"))
        .args(args)
        .env("RUST_LOG", "warn")
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("running exo-import")
}

#[test]
fn the_command_writes_a_dataset_that_reads_back_and_keeps_what_exists() {
    let dir = exo_testkit::temp_dir("import-moticon");
    let out = dir.path().join("data");
    let files: Vec<String> = WALKS
        .iter()
        .map(|w| fixture(w).display().to_string())
        .collect();
    let mut args = vec![
        "moticon",
        "--out",
        out.to_str().unwrap(),
        "--subject",
        "p01",
    ];
    args.extend(files.iter().map(String::as_str));
    let o = exo_import(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(stdout.lines().count(), 3, "{stdout}");

    let ds = exo_shared::dataset::read_dataset(&out).unwrap();
    assert_eq!(ds.subjects.len(), 1);
    assert_eq!(ds.subjects[0].trials.len(), 3);
    let meta = exo_shared::dataset::read_meta(&out).unwrap();
    let notes = &meta.subjects["p01"].notes;
    assert!(
        notes["moticon_230927_102114"].contains("file=230927_102114.txt"),
        "{notes:?}"
    );
    // What was imported reads back as it was converted (to the CSV's decimals).
    let r = read("230927_102137.txt");
    let back = &ds.subjects[0].trials[1];
    assert_eq!(back.len(), r.trial.len());
    for k in (0..back.len()).step_by(97) {
        for f in 0..2 {
            for c in 0..3 {
                assert!((back.force[k][f][c] - r.trial.force[k][f][c]).abs() <= 0.006);
            }
        }
    }

    // A second import into the same subject does not replace a trial, and leaves the files.
    let before = std::fs::read(out.join("p01/230927_102114.csv")).unwrap();
    let one = fixture(WALKS[0]).display().to_string();
    let o = exo_import(&[
        "moticon",
        "--out",
        out.to_str().unwrap(),
        "--subject",
        "p01",
        &one,
    ]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("230927_102114.csv: exists"), "{stderr}");
    assert_eq!(
        std::fs::read(out.join("p01/230927_102114.csv")).unwrap(),
        before
    );
    // Under another trial name it is added beside the others, dataset.toml extended.
    let o = exo_import(&[
        "moticon",
        "--out",
        out.to_str().unwrap(),
        "--subject",
        "p01",
        "--trial-names",
        "again",
        &one,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let meta = exo_shared::dataset::read_meta(&out).unwrap();
    assert_eq!(meta.subjects["p01"].notes.len(), 4);

    // A broken file among good ones: nothing is written.
    let bad = dir.path().join("bad.txt");
    std::fs::write(&bad, "t,a\n1,2\n").unwrap();
    let o = exo_import(&[
        "moticon",
        "--out",
        dir.path().join("other").to_str().unwrap(),
        "--subject",
        "p02",
        &one,
        bad.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("bad.txt: line 1"), "{stderr}");
    assert!(!dir.path().join("other").exists());

    let o = exo_import(&["moticon", "--help"]);
    assert!(o.status.success() && String::from_utf8_lossy(&o.stdout).contains("--subject"));
}

/// Blanks one insole's fields on `count` rows from data row `from`.
fn blank(lines: &mut [String], first: usize, from: usize, count: usize, side: &str) {
    let header = lines[first - 1].trim_start_matches("# ").to_string();
    let names: Vec<String> = header.split('\t').map(str::to_string).collect();
    for line in lines.iter_mut().skip(first + from).take(count) {
        let mut f: Vec<String> = line.split('\t').map(str::to_string).collect();
        for (k, n) in names.iter().enumerate() {
            if n.starts_with(&format!("{side} ")) && k < f.len() {
                f[k].clear();
            }
        }
        *line = f.join("\t");
    }
}

#[test]
fn split_at_gaps_makes_one_trial_per_piece_and_names_what_it_leaves_out() {
    let (mut l, first) = lines("230927_102231.txt");
    let whole = parse_lines(&l).unwrap();
    // a 0.3 s dropout of the left insole at data row 400, and one of 0.2 s 50 rows before the end
    blank(&mut l, first, 400, 30, "left");
    let rows = l.len() - first;
    blank(&mut l, first, rows - 70, 20, "right");
    assert!(parse_lines(&l).is_err(), "without splitting: refused");
    let p = moticon::parse_split(Path::new("gaps.txt"), l.join("\n").as_bytes()).unwrap();
    assert_eq!(p.recordings.len(), 2, "{:?}", p.dropped);
    assert_eq!(p.dropped.len(), 1, "the last 0.5 s piece is under 1 s");
    let (a, b) = (&p.recordings[0], &p.recordings[1]);
    // the pieces are the rows before and after the first gap, each from t = 0
    assert!(
        a.lines.1 < first + 401 && b.lines.0 > first + 430,
        "{:?} {:?}",
        a.lines,
        b.lines
    );
    assert_eq!(b.trial.t[0], 0.0);
    assert!(b.lines.1 < p.dropped[0].0, "{:?} {:?}", b.lines, p.dropped);
    let kept = a.trial.len() + b.trial.len();
    // left out: the 0.3 s gap, and the 0.2 s gap with the 0.5 s after it
    assert!(
        (whole.trial.len() - 110..=whole.trial.len() - 90).contains(&kept),
        "{kept}"
    );
    // a piece's rows are the original's: the first frame of the first piece is unchanged
    assert_eq!(a.trial.imu[0], whole.trial.imu[0]);
    assert_eq!(a.trial.force[5], whole.trial.force[5]);

    // the command
    let dir = exo_testkit::temp_dir("import-split");
    let src = dir.path().join("gappy.txt");
    std::fs::write(&src, l.join("\n")).unwrap();
    let out = dir.path().join("data");
    let args = |extra: &[&str]| {
        let mut v = vec![
            "moticon",
            "--out",
            out.to_str().unwrap(),
            "--subject",
            "p01",
        ];
        v.extend_from_slice(extra);
        v.push(src.to_str().unwrap());
        exo_import(&v)
    };
    let o = args(&[]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("--split-at-gaps"), "{stderr}");
    let o = args(&["--split-at-gaps"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.join("p01/gappy_1.csv").is_file() && out.join("p01/gappy_2.csv").is_file());
    let meta = exo_shared::dataset::read_meta(&out).unwrap();
    let notes = &meta.subjects["p01"].notes;
    assert!(
        notes["moticon_gappy_left_out"].contains("pieces under 1 s"),
        "{notes:?}"
    );
    assert!(notes["moticon_gappy_2"].contains("lines "), "{notes:?}");
}
