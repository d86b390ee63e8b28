//! Property tests of the dataset loader (`exo_shared::dataset::read_trial`): a written trial
//! reads back as written (to the written precision); a mutated CSV (cells replaced, lines cut,
//! columns dropped, NaN, inf, huge numbers) either loads with finite values and increasing time,
//! or gives an error that names the file and, for a bad cell, its line and column.

use exo_shared::dataset::{DatasetError, Trial, read_trial, write_trial};
use exo_shared::payload::{FEET, IMU_CHANNELS, MAX_CELLS, MAX_IMUS, cell};
use exo_testkit::temp_dir;
use proptest::prelude::*;

/// A force mask: per foot nothing, or the toe plus any other cells.
fn force_mask() -> impl Strategy<Value = u32> {
    (any::<u8>(), any::<u8>()).prop_map(|(l, r)| {
        let mut m = 0u32;
        for (foot, bits) in [(0usize, l), (1, r)] {
            if bits & 1 != 0 {
                let cells = (u32::from(bits >> 1) & 0xF) | (1 << cell::TOE);
                m |= cells << (foot * MAX_CELLS);
            }
        }
        m
    })
}

fn trial() -> impl Strategy<Value = Trial> {
    (
        1usize..=2,
        force_mask(),
        any::<bool>(),
        1usize..30,
        0u32..100_000,
        any::<u64>(),
    )
        .prop_map(|(n_sites, mask, switch, rows, t0, seed)| {
            let sites: Vec<String> = ["shank_left", "shank_right"][..n_sites]
                .iter()
                .map(|s| s.to_string())
                .collect();
            let mut tr = Trial::new("t01", sites, mask, switch);
            let mut x = seed | 1;
            let mut next = move || {
                // xorshift: cheap reproducible values from the seed
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 11) as f64 / (1u64 << 53) as f64
            };
            for r in 0..rows {
                tr.t.push(f64::from(t0) * 0.01 + r as f64 * 0.01);
                let mut imu = [[0f32; IMU_CHANNELS]; MAX_IMUS];
                for s in imu.iter_mut().take(n_sites) {
                    for v in s.iter_mut() {
                        *v = ((next() - 0.5) * 200.0) as f32;
                    }
                }
                let mut force = [[0f32; MAX_CELLS]; FEET];
                for (foot, f) in force.iter_mut().enumerate() {
                    for (slot, v) in f.iter_mut().enumerate() {
                        if mask & (1 << (foot * MAX_CELLS + slot)) != 0 {
                            *v = (next() * 1500.0) as f32;
                        }
                    }
                }
                tr.imu.push(imu);
                tr.force.push(force);
                if let Some(sw) = tr.assist_switch.as_mut() {
                    sw.push(u8::from(next() < 0.5));
                }
            }
            tr
        })
}

fn close(a: f64, b: f64, decimals: i32) -> bool {
    (a - b).abs() <= 0.5 * 10f64.powi(-decimals) + a.abs().max(b.abs()) * 1e-6
}

/// What every successful read must satisfy.
fn sane(t: &Trial) -> Result<(), TestCaseError> {
    prop_assert!(!t.is_empty());
    prop_assert!(t.t.windows(2).all(|w| w[1] > w[0]), "time increases");
    prop_assert!(t.t.iter().all(|v| v.is_finite()));
    for r in 0..t.len() {
        prop_assert!(
            t.imu[r].iter().flatten().all(|v| v.is_finite()),
            "row {} has a non-finite IMU value: {:?}",
            r,
            t.imu[r]
        );
        prop_assert!(
            t.force[r].iter().flatten().all(|v| v.is_finite()),
            "row {} has a non-finite force: {:?}",
            r,
            t.force[r]
        );
    }
    prop_assert_eq!(t.imu.len(), t.len());
    prop_assert_eq!(t.force.len(), t.len());
    Ok(())
}

/// Tokens that are never a valid cell of any column.
const NEVER_VALID: [&str; 8] = ["", "x", "NaN", "inf", "-inf", "1.2.3", "0x10", "--1"];
/// Tokens that parse as f64 but not as a finite f32.
const HUGE: [&str; 3] = ["1e39", "-1e300", "3.5e38"];

/// Regression: a value that is a finite f64 but beyond the f32 range (`1e39`) was stored as an
/// infinite IMU or force value instead of being refused.
#[test]
fn huge_value_beyond_f32_was_read_as_infinity() {
    let dir = temp_dir("prop-dataset-huge");
    let p = dir.join("t01.csv");
    std::fs::write(
        &p,
        "t,a_acc_x,a_acc_y,a_acc_z,a_gyr_x,a_gyr_y,a_gyr_z,left_toe\n0.00,0,0,9.8,0,0,0,10\n0.01,0,0,9.8,0,0,0,1e39\n",
    )
    .unwrap();
    let e = read_trial(&p).unwrap_err().to_string();
    assert!(
        e.contains("t01.csv: line 3, column 8 (left_toe)") && e.contains("f32"),
        "{e}"
    );
}

/// Regression: a byte that is not UTF-8 gave "stream did not contain valid UTF-8" without the
/// line.
#[test]
fn invalid_utf8_error_had_no_line() {
    let dir = temp_dir("prop-dataset-utf8reg");
    let p = dir.join("t01.csv");
    let mut bytes =
        b"t,a_acc_x,a_acc_y,a_acc_z,a_gyr_x,a_gyr_y,a_gyr_z\n0.00,0,0,9.8,0,0,0\n0.01,0,0,9.8,0,0,0\n"
            .to_vec();
    let k = bytes.len() - 3;
    bytes[k] = 0xFF;
    std::fs::write(&p, &bytes).unwrap();
    let e = read_trial(&p).unwrap_err().to_string();
    assert!(e.contains("t01.csv: line 3:") && e.contains("UTF-8"), "{e}");
}

proptest! {

    #[test]
    fn write_then_read_gives_the_same_trial(tr in trial()) {
        let dir = temp_dir("prop-dataset-rt");
        let p = dir.join("t01.csv");
        write_trial(&p, &tr).unwrap();
        let back = read_trial(&p).unwrap();
        prop_assert_eq!(&back.name, &tr.name);
        prop_assert_eq!(&back.sites, &tr.sites);
        prop_assert_eq!(back.force_mask, tr.force_mask);
        prop_assert_eq!(&back.assist_switch, &tr.assist_switch);
        prop_assert_eq!(back.len(), tr.len());
        for r in 0..tr.len() {
            prop_assert!(close(back.t[r], tr.t[r], 3), "t row {}: {} vs {}", r, back.t[r], tr.t[r]);
            for s in 0..MAX_IMUS {
                for k in 0..IMU_CHANNELS {
                    prop_assert!(close(back.imu[r][s][k].into(), tr.imu[r][s][k].into(), 5));
                }
            }
            for f in 0..FEET {
                for c in 0..MAX_CELLS {
                    prop_assert!(close(back.force[r][f][c].into(), tr.force[r][f][c].into(), 2));
                }
            }
        }
        sane(&back)?;
    }

    #[test]
    fn a_bad_cell_is_named_by_line_and_column(
        tr in trial(),
        row in any::<usize>(),
        col in any::<usize>(),
        never in proptest::sample::select(&NEVER_VALID[..]),
        huge in proptest::sample::select(&HUGE[..]),
        use_huge in any::<bool>(),
    ) {
        let dir = temp_dir("prop-dataset-cell");
        let p = dir.join("t01.csv");
        write_trial(&p, &tr).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        let mut lines: Vec<Vec<String>> =
            text.lines().map(|l| l.split(',').map(str::to_string).collect()).collect();
        let row = 1 + row % (lines.len() - 1);
        let width = lines[0].len();
        // huge numbers are valid times (the rows after them would fail instead): not in `t`
        let (col, token) = if use_huge {
            (1 + col % (width - 1), huge)
        } else {
            (col % width, never)
        };
        let column_name = lines[0][col].clone();
        lines[row][col] = token.to_string();
        let text: String = lines.iter().map(|l| l.join(",") + "\n").collect();
        std::fs::write(&p, &text).unwrap();
        let r = read_trial(&p);
        match r {
            Err(e @ DatasetError::Value { .. }) => {
                let msg = e.to_string();
                let DatasetError::Value { path, line, column, name, .. } = e else { unreachable!() };
                prop_assert_eq!(path, p.clone());
                prop_assert_eq!(line, row + 1, "{}", msg);
                prop_assert_eq!(column, col + 1, "{}", msg);
                prop_assert_eq!(&name, &column_name);
                prop_assert!(msg.contains("t01.csv") && msg.contains(&format!("line {}", row + 1)), "{}", msg);
            }
            Err(e) => {
                // the empty token in the only column of a line makes it a blank line
                prop_assert!(false, "expected a cell error at line {} column {}: {}", row + 1, col + 1, e);
            }
            Ok(t) => prop_assert!(false, "{:?} in line {} column {} was accepted: {:?}", token, row + 1, col + 1, t.imu.get(row - 1)),
        }
    }

    #[test]
    fn mutated_files_load_sanely_or_name_file_and_line(
        tr in trial(),
        ops in proptest::collection::vec((0u8..5, any::<usize>(), any::<usize>(), "[-+.eE0-9a-zA-Z, ]{0,6}"), 1..5),
    ) {
        let dir = temp_dir("prop-dataset-mut");
        let p = dir.join("t01.csv");
        write_trial(&p, &tr).unwrap();
        let mut text = std::fs::read_to_string(&p).unwrap();
        for (op, a, b, s) in &ops {
            let lines: Vec<&str> = text.lines().collect();
            let n = lines.len().max(1);
            text = match op {
                // cut the file at a byte
                0 => {
                    let mut k = a % (text.len() + 1);
                    while !text.is_char_boundary(k) {
                        k -= 1;
                    }
                    text[..k].to_string()
                }
                // drop column b of line a (or of every line when a is even)
                1 => lines
                    .iter()
                    .enumerate()
                    .map(|(i, l)| {
                        if a % 2 == 0 || i == a % n {
                            let mut f: Vec<&str> = l.split(',').collect();
                            if !f.is_empty() {
                                f.remove(b % f.len());
                            }
                            f.join(",")
                        } else {
                            l.to_string()
                        }
                    })
                    .map(|l| l + "\n")
                    .collect(),
                // replace cell b of line a by random text
                2 => lines
                    .iter()
                    .enumerate()
                    .map(|(i, l)| {
                        if i == a % n {
                            let mut f: Vec<String> = l.split(',').map(str::to_string).collect();
                            let k = b % f.len().max(1);
                            if k < f.len() {
                                f[k] = s.clone();
                            }
                            f.join(",")
                        } else {
                            l.to_string()
                        }
                    })
                    .map(|l| l + "\n")
                    .collect(),
                // delete a line
                3 => lines
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| *i != a % n)
                    .map(|(_, l)| format!("{l}\n"))
                    .collect(),
                // replace a byte by an arbitrary one (may break UTF-8)
                _ => {
                    let mut bytes = text.into_bytes();
                    if !bytes.is_empty() {
                        let k = a % bytes.len();
                        bytes[k] = (b % 256) as u8;
                    }
                    String::from_utf8_lossy(&bytes).into_owned()
                }
            };
        }
        std::fs::write(&p, &text).unwrap();
        let r = read_trial(&p);
        match r {
            Ok(t) => sane(&t)?,
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(msg.contains("t01.csv"), "the error names the file: {}", msg);
                match &e {
                    DatasetError::Value { line, column, .. } => {
                        prop_assert!(*line >= 2 && *column >= 1);
                        prop_assert!(msg.contains(&format!("line {line}, column {column}")), "{}", msg);
                    }
                    DatasetError::Header { column, .. } => {
                        prop_assert!(*column >= 1 && msg.contains("line 1, column"), "{}", msg);
                    }
                    DatasetError::Fields { line, .. } => {
                        prop_assert!(*line >= 2 && msg.contains(&format!("line {line}")), "{}", msg);
                    }
                    DatasetError::Invalid { .. } | DatasetError::Io { .. } => {}
                }
            }
        }
    }

    #[test]
    fn a_byte_that_is_not_utf8_is_named_by_line(tr in trial(), at in any::<usize>(), byte in 0x80u8..=0xFF) {
        let dir = temp_dir("prop-dataset-utf8");
        let p = dir.join("t01.csv");
        write_trial(&p, &tr).unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        let header_end = bytes.iter().position(|&b| b == b'\n').unwrap() + 1;
        let k = header_end + at % (bytes.len() - header_end);
        let line = 1 + bytes[..k].iter().filter(|&&b| b == b'\n').count();
        // not the newline itself (that would join two lines)
        if bytes[k] == b'\n' {
            bytes[k - 1] = byte;
        } else {
            bytes[k] = byte;
        }
        std::fs::write(&p, &bytes).unwrap();
        let r = read_trial(&p);
        let msg = r.expect_err("invalid UTF-8 is refused").to_string();
        prop_assert!(msg.contains("t01.csv") && msg.contains(&format!("line {line}")), "{}", msg);
    }
}
