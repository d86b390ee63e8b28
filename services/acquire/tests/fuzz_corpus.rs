//! Replays the fuzz corpus (`services/acquire/fuzz/corpus/<target>/*`) through the same
//! harnesses the cargo-fuzz targets run, in the ordinary test run: no input may panic or break
//! a harness invariant. Inputs the fuzzer finds are added to the corpus, so each becomes a
//! regression test here.

use std::path::Path;

use exo_acquire::hw::fuzzing::TARGETS;

#[test]
fn every_corpus_file_passes_its_harness() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz")
        .join("corpus");
    let mut total = 0;
    for (name, harness) in TARGETS {
        let dir = root.join(name);
        let mut files: Vec<_> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("corpus directory {}: {e}", dir.display()))
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_file())
            .collect();
        files.sort();
        assert!(
            !files.is_empty(),
            "no corpus for target {name} in {}",
            dir.display()
        );
        for f in &files {
            let data = std::fs::read(f).unwrap();
            let r = std::panic::catch_unwind(|| harness(&data));
            assert!(
                r.is_ok(),
                "target {name}: {} failed its harness",
                f.display()
            );
            total += 1;
        }
    }
    assert!(total >= TARGETS.len());
}
