//! Stable 64-bit hashes of bytes: FNV-1a through the `fnv` crate (the same on every platform and
//! release, unlike `std`'s `DefaultHasher`). Model ids, training-data fingerprints and the
//! simulator's per-trial seeds are FNV-1a 64 of their bytes, so these values are part of the
//! file formats and must never change.

use std::hash::Hasher;

pub use fnv::FnvHasher;

/// FNV-1a 64 of `bytes`.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h = FnvHasher::default();
    h.write(bytes);
    h.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference values of FNV-1a 64 (Fowler, Noll, Vo): what the hand-written copies this
    /// replaced computed, so stored model ids and fingerprints stay valid.
    #[test]
    fn fnv1a64_gives_the_reference_values() {
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
        let mut h = FnvHasher::default();
        h.write(b"foo");
        h.write(b"bar");
        assert_eq!(h.finish(), fnv1a64(b"foobar"), "incremental = at once");
    }
}
