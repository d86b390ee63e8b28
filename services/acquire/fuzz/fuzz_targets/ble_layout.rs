//! Fuzz target: see `exo_acquire::hw::fuzzing::ble_layout` for what it checks.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    exo_acquire::hw::fuzzing::ble_layout(data);
});
