//! The arithmetic kernels of [`crate::lstm::Predictor`]: the recurrent matrix products, the FC
//! (and input projection) matrix-vector products and the LSTM cell non-linearities, for each
//! instruction set, chosen once when the predictor is built.
//!
//! | [`Kernel`] | where | vector | multiply-add |
//! |---|---|---|---|
//! | `scalar` | everywhere | what the compiler makes of portable code (SSE2 on x86-64) | separate |
//! | `sse2` | x86-64 | 4 × f32, hand-written | separate |
//! | `avx2` | x86-64 with AVX2 and FMA | 8 × f32 | fused |
//! | `neon` | aarch64 (Cortex-A53 of the Pi 3B) | 4 × f32 | fused |
//!
//! `scalar` is the reference (the predictor's code before the SIMD kernels). Every kernel is
//! deterministic: the same inputs give the same bits on every run, because the order of every
//! sum is fixed (see `simd.rs`). Different kernels differ in the last bits (fused or separate
//! multiply-adds, sums in another order); the tests hold each within 1e-4 N of the reference.
//!
//! [`Kernel::from_env`] reads `EXO_PREDICT_KERNEL` (`auto`, `scalar`, `sse2`, `avx2`, `neon`) so
//! tests, benchmarks and a deployed service can force one; [`Kernel::best`] is the default.

mod scalar;
mod simd;

#[cfg(target_arch = "aarch64")]
mod neon;
#[cfg(target_arch = "x86_64")]
mod x86;

use std::fmt;
use std::str::FromStr;

/// The environment variable that forces a kernel: `auto`, `scalar`, `sse2`, `avx2` or `neon`.
pub const KERNEL_ENV: &str = "EXO_PREDICT_KERNEL";

/// An instruction set the predictor's arithmetic can run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernel {
    /// Portable code, the reference.
    Scalar,
    /// x86-64 SSE2, 4 lanes.
    Sse2,
    /// x86-64 AVX2 + FMA, 8 lanes.
    Avx2,
    /// aarch64 NEON, 4 lanes, fused multiply-add.
    Neon,
}

/// A kernel that was asked for but cannot run here, or a bad name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KernelError {
    #[error("kernel {0} is not available on this CPU (available: {avail})", avail = Kernel::available_names())]
    Unavailable(Kernel),
    #[error("{var}={value:?} is not a kernel: expected auto, scalar, sse2, avx2 or neon")]
    BadName { var: &'static str, value: String },
}

impl Kernel {
    /// Every kernel, reference first.
    pub const ALL: [Kernel; 4] = [Kernel::Scalar, Kernel::Sse2, Kernel::Avx2, Kernel::Neon];

    /// Its name, as `EXO_PREDICT_KERNEL` takes it.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Scalar => "scalar",
            Kernel::Sse2 => "sse2",
            Kernel::Avx2 => "avx2",
            Kernel::Neon => "neon",
        }
    }

    /// Whether this build and this CPU can run it (checked at run time on x86-64).
    pub fn is_available(self) -> bool {
        match self {
            Kernel::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Sse2 => std::arch::is_x86_feature_detected!("sse2"),
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "aarch64")]
            Kernel::Neon => true,
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// The kernels available here, reference first.
    pub fn available() -> Vec<Kernel> {
        Kernel::ALL
            .into_iter()
            .filter(|k| k.is_available())
            .collect()
    }

    fn available_names() -> String {
        Kernel::available()
            .iter()
            .map(|k| k.name())
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// The fastest kernel available here: AVX2 + FMA, else SSE2 on x86-64; NEON on aarch64;
    /// scalar elsewhere.
    pub fn best() -> Kernel {
        [Kernel::Avx2, Kernel::Neon, Kernel::Sse2]
            .into_iter()
            .find(|k| k.is_available())
            .unwrap_or(Kernel::Scalar)
    }

    /// The kernel `EXO_PREDICT_KERNEL` asks for: `Ok(None)` when it is unset, empty or `auto`.
    pub fn from_env() -> Result<Option<Kernel>, KernelError> {
        match std::env::var(KERNEL_ENV) {
            Err(_) => Ok(None),
            Ok(v) if v.trim().is_empty() || v.trim().eq_ignore_ascii_case("auto") => Ok(None),
            Ok(v) => {
                let k: Kernel = v.parse()?;
                if k.is_available() {
                    Ok(Some(k))
                } else {
                    Err(KernelError::Unavailable(k))
                }
            }
        }
    }

    /// `EXO_PREDICT_KERNEL`'s kernel if set, else [`Kernel::best`].
    pub fn from_env_or_best() -> Result<Kernel, KernelError> {
        Ok(Kernel::from_env()?.unwrap_or_else(Kernel::best))
    }
}

impl fmt::Display for Kernel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Kernel {
    type Err = KernelError;
    fn from_str(s: &str) -> Result<Kernel, KernelError> {
        let s = s.trim();
        Kernel::ALL
            .into_iter()
            .find(|k| k.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| KernelError::BadName {
                var: KERNEL_ENV,
                value: s.to_string(),
            })
    }
}

type RecurrentFn = fn(&mut [f32], &[f32], &[f32], usize);
type DenseFn = fn(&mut [f32], &[f32], &[f32]);
type CellsFn = fn(&mut [f32], &mut [f32], &mut [f32], usize);

/// The functions of one kernel, chosen once (no per-call dispatch beyond an indirect call).
/// Public for the benchmarks that time the parts of a prediction one by one
/// (`benches/predict.rs`, group `parts`); the predictor builds its own.
#[derive(Clone, Copy)]
pub struct Ops {
    kernel: Kernel,
    recurrent: RecurrentFn,
    dense: DenseFn,
    cells: CellsFn,
}

impl fmt::Debug for Ops {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Ops").field("kernel", &self.kernel).finish()
    }
}

impl Ops {
    /// The functions of `kernel`, if this CPU can run it. This check is what makes the
    /// `unsafe` calls in the wrappers below sound: a wrapper of a kernel is only reachable
    /// through an `Ops` built here after `is_available` returned true.
    pub fn new(kernel: Kernel) -> Result<Ops, KernelError> {
        if !kernel.is_available() {
            return Err(KernelError::Unavailable(kernel));
        }
        let (recurrent, dense, cells): (RecurrentFn, DenseFn, CellsFn) = match kernel {
            Kernel::Scalar => (scalar::recurrent, scalar::dense, scalar::cells),
            #[cfg(target_arch = "x86_64")]
            Kernel::Sse2 => (wrap::recurrent_sse2, wrap::dense_sse2, wrap::cells_sse2),
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => (wrap::recurrent_avx2, wrap::dense_avx2, wrap::cells_avx2),
            #[cfg(target_arch = "aarch64")]
            Kernel::Neon => (wrap::recurrent_neon, wrap::dense_neon, wrap::cells_neon),
            #[allow(unreachable_patterns)]
            _ => return Err(KernelError::Unavailable(kernel)),
        };
        Ok(Ops {
            kernel,
            recurrent,
            dense,
            cells,
        })
    }

    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// `z[r] += Wᵀ h[r]` for `rows` rows: `z` [rows][g], `h` [rows][hd], `wt` [hd][g].
    #[inline]
    pub fn recurrent(&self, z: &mut [f32], h: &[f32], wt: &[f32], rows: usize) {
        check_product(z.len(), h.len(), wt.len(), rows);
        (self.recurrent)(z, h, wt, rows)
    }

    /// `y += Wᵀ x`, `wt` [x.len()][y.len()].
    #[inline]
    pub fn dense(&self, y: &mut [f32], x: &[f32], wt: &[f32]) {
        check_product(y.len(), x.len(), wt.len(), 1);
        (self.dense)(y, x, wt)
    }

    /// The LSTM cells of `rows` rows: `z` [rows][4H] (gates i, f, g, o; used as scratch), `c`
    /// and `h` [rows][H] updated in place.
    #[inline]
    pub fn cells(&self, z: &mut [f32], c: &mut [f32], h: &mut [f32], rows: usize) {
        assert!(
            rows > 0
                && c.len().is_multiple_of(rows)
                && h.len() == c.len()
                && z.len() == 4 * c.len(),
            "cells: bad lengths"
        );
        (self.cells)(z, c, h, rows)
    }
}

/// The shapes every product kernel relies on (a programming error if violated, never input).
#[inline(always)]
fn check_product(z: usize, h: usize, wt: usize, rows: usize) {
    assert!(
        rows > 0
            && z.is_multiple_of(rows)
            && h.is_multiple_of(rows)
            && wt == (h / rows) * (z / rows),
        "matrix product: bad lengths z {z}, h {h}, wt {wt}, rows {rows}"
    );
}

/// Safe wrappers of the target-feature functions, stored in [`Ops`].
mod wrap {
    #[cfg(target_arch = "aarch64")]
    use super::neon;
    #[cfg(target_arch = "x86_64")]
    use super::x86;

    // SAFETY (every wrapper of this module): (1) CPU features: a wrapper is only stored in an
    // `Ops` by `Ops::new`, after `Kernel::is_available` confirmed the features its function is
    // compiled for (SSE2; AVX2 + FMA; NEON is in the aarch64 baseline); the wrappers are
    // private to this module tree. (2) Memory: `Ops`' methods check the lengths (rows > 0,
    // z = rows·g, h = rows·hd, wt = hd·g; c = h, z = 4c), which is what the kernels' pointer
    // arithmetic assumes; `simd::block` re-asserts its bounds before any raw access.
    #[cfg(target_arch = "x86_64")]
    pub(super) fn recurrent_sse2(z: &mut [f32], h: &[f32], wt: &[f32], rows: usize) {
        unsafe { x86::recurrent_sse2(z, h, wt, rows) }
    }
    #[cfg(target_arch = "x86_64")]
    pub(super) fn dense_sse2(y: &mut [f32], x: &[f32], wt: &[f32]) {
        unsafe { x86::dense_sse2(y, x, wt) }
    }
    #[cfg(target_arch = "x86_64")]
    pub(super) fn cells_sse2(z: &mut [f32], c: &mut [f32], h: &mut [f32], rows: usize) {
        unsafe { x86::cells_sse2(z, c, h, rows) }
    }
    #[cfg(target_arch = "x86_64")]
    pub(super) fn recurrent_avx2(z: &mut [f32], h: &[f32], wt: &[f32], rows: usize) {
        unsafe { x86::recurrent_avx2(z, h, wt, rows) }
    }
    #[cfg(target_arch = "x86_64")]
    pub(super) fn dense_avx2(y: &mut [f32], x: &[f32], wt: &[f32]) {
        unsafe { x86::dense_avx2(y, x, wt) }
    }
    #[cfg(target_arch = "x86_64")]
    pub(super) fn cells_avx2(z: &mut [f32], c: &mut [f32], h: &mut [f32], rows: usize) {
        unsafe { x86::cells_avx2(z, c, h, rows) }
    }
    #[cfg(target_arch = "aarch64")]
    pub(super) fn recurrent_neon(z: &mut [f32], h: &[f32], wt: &[f32], rows: usize) {
        unsafe { neon::recurrent_neon(z, h, wt, rows) }
    }
    #[cfg(target_arch = "aarch64")]
    pub(super) fn dense_neon(y: &mut [f32], x: &[f32], wt: &[f32]) {
        unsafe { neon::dense_neon(y, x, wt) }
    }
    #[cfg(target_arch = "aarch64")]
    pub(super) fn cells_neon(z: &mut [f32], c: &mut [f32], h: &mut [f32], rows: usize) {
        unsafe { neon::cells_neon(z, c, h, rows) }
    }
}

/// `e^x` for f32, branch-free so loops over it vectorise: Cephes' `expf` (range reduction by
/// ln 2 in two parts, degree-5 polynomial, exponent by bit manipulation). Relative error about
/// 1e-7 on [-87, 88]; inputs are clamped to that range (e^-87 ≈ 1.6e-38, e^88 ≈ 1.7e38).
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4; // ln 2 high part
    const C2: f32 = -2.121_944_4e-4; // ln 2 low part
    let x = x.clamp(-87.0, 88.0);
    // round to nearest without SSE4.1: add and subtract 1.5 * 2^23
    const MAGIC: f32 = 12_582_912.0;
    let fx = (x * LOG2E + MAGIC) - MAGIC;
    let r = x - fx * C1 - fx * C2;
    let r2 = r * r;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r2 + r + 1.0;
    // 2^fx, fx in [-126, 127]
    let e = ((fx as i32 + 127) as u32) << 23;
    y * f32::from_bits(e)
}

/// Scalar sigmoid and tanh of the reference kernel (for tests).
#[cfg(test)]
pub(crate) use scalar::{sigmoid, tanh};

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    /// Every kernel's three operations against the reference's on odd shapes (partial vectors,
    /// odd row counts), within f32 rounding.
    #[test]
    fn every_kernel_matches_the_scalar_reference_on_odd_shapes() {
        let reference = Ops::new(Kernel::Scalar).unwrap();
        for k in Kernel::available() {
            let ops = Ops::new(k).unwrap();
            for (rows, hd, g) in [(1, 3, 5), (2, 8, 40), (3, 10, 40), (5, 32, 128), (1, 16, 6)] {
                let mut s = 7u64 + rows as u64;
                let h: Vec<f32> = (0..rows * hd).map(|_| lcg(&mut s)).collect();
                let wt: Vec<f32> = (0..hd * g).map(|_| lcg(&mut s)).collect();
                let z0: Vec<f32> = (0..rows * g).map(|_| lcg(&mut s)).collect();
                let (mut a, mut b) = (z0.clone(), z0.clone());
                reference.recurrent(&mut a, &h, &wt, rows);
                ops.recurrent(&mut b, &h, &wt, rows);
                for (x, y) in a.iter().zip(&b) {
                    assert!((x - y).abs() < 1e-5, "{k} recurrent {rows}x{hd}x{g}");
                }
                let (mut a, mut b) = (z0[..g].to_vec(), z0[..g].to_vec());
                reference.dense(&mut a, &h[..hd], &wt);
                ops.dense(&mut b, &h[..hd], &wt);
                for (x, y) in a.iter().zip(&b) {
                    assert!((x - y).abs() < 1e-5, "{k} dense {hd}x{g}");
                }
                // cells: z in a wide range to reach the clamps of exp
                let z: Vec<f32> = (0..rows * 4 * hd).map(|_| 30.0 * lcg(&mut s)).collect();
                let c0: Vec<f32> = (0..rows * hd).map(|_| 3.0 * lcg(&mut s)).collect();
                let (mut za, mut zb) = (z.clone(), z);
                let (mut ca, mut cb) = (c0.clone(), c0);
                let (mut ha, mut hb) = (vec![0f32; rows * hd], vec![0f32; rows * hd]);
                reference.cells(&mut za, &mut ca, &mut ha, rows);
                ops.cells(&mut zb, &mut cb, &mut hb, rows);
                for (x, y) in ca.iter().zip(&cb).chain(ha.iter().zip(&hb)) {
                    assert!((x - y).abs() < 1e-6, "{k} cells {rows}x{hd}: {x} vs {y}");
                }
            }
        }
    }

    #[test]
    fn kernel_names_parse_and_unavailable_kernels_are_refused() {
        for k in Kernel::ALL {
            assert_eq!(k.name().parse::<Kernel>().unwrap(), k);
            assert_eq!(Ops::new(k).is_ok(), k.is_available());
        }
        assert_eq!("AVX2".parse::<Kernel>().unwrap(), Kernel::Avx2);
        let e = "avx512".parse::<Kernel>().unwrap_err();
        assert!(e.to_string().contains("\"avx512\""), "{e}");
        assert!(Kernel::Scalar.is_available());
        assert!(Kernel::best().is_available());
        #[cfg(target_arch = "x86_64")]
        {
            assert!(Kernel::Sse2.is_available());
            assert!(!Kernel::Neon.is_available());
            let e = Ops::new(Kernel::Neon).unwrap_err();
            assert!(e.to_string().contains("not available"), "{e}");
        }
        #[cfg(target_arch = "aarch64")]
        assert_eq!(Kernel::best(), Kernel::Neon);
    }
}
