//! Fuzz target: see `exo_acquire::hw::fuzzing::loadsol_export` for what it checks.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    exo_acquire::hw::fuzzing::loadsol_export(data);
});
