//! Writes the synthetic walking dataset of the tests at any size, for trying `exo-train`
//! before real or simulated data exist:
//! `cargo run --release -p exo-train --example synth_dataset -- DIR [SUBJECTS TRIALS SECS]`.

#[path = "../tests/common/mod.rs"]
mod common;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(dir) = args.first() else {
        eprintln!("usage: synth_dataset DIR [SUBJECTS TRIALS SECS]  (default 9 10 30)");
        std::process::exit(2);
    };
    let num = |i: usize, d: f32| args.get(i).and_then(|s| s.parse::<f32>().ok()).unwrap_or(d);
    let (s, t, secs) = (num(1, 9.0) as usize, num(2, 10.0) as usize, num(3, 30.0));
    common::write_dataset(std::path::Path::new(dir), s, t, secs);
    eprintln!("wrote {s} subjects x {t} trials x {secs} s to {dir}");
}
