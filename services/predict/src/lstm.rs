//! Real-time inference of the plantar-force network, allocation-free after construction.
//!
//! [`Predictor`] runs the LSTM over the last `n` frames (oldest → newest, zero initial state, as
//! PyTorch's `nn.LSTM` does for each window) and then the fully connected layers, exactly the
//! computation of [`crate::model`]'s network, in `f32` on plain slices.
//!
//! The work is split so that the per-prediction cost is only the recurrent part:
//! * [`Predictor::push_frame`] normalises one frame of raw input channels and stores its input
//!   projection `W_ih · x + b_ih + b_hh` (4H values) in a ring of the last `n` frames;
//! * [`Predictor::predict`] runs the `n` recurrent steps `z = proj_t + W_hh · h`, the gates
//!   (i, f, g, o: PyTorch's order), the FC layers with ReLU, and de-normalises to N.
//!
//! Weights are stored transposed (`[in][out]`), so every matrix-vector product is a sequence of
//! `out`-wide multiply-adds that the compiler vectorises; sigmoid and tanh use a branch-free
//! `exp` approximation (relative error ~1e-7, see [`fast_exp`]) that vectorises too.
//! Nothing here allocates, locks or logs after [`Predictor::new`] (checked by the counting
//! allocator test in `tests/no_alloc.rs`).

use crate::model::Model;

/// Why a frame or a prediction was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PredictError {
    #[error("frame has {found} input channels, the model expects {expected}")]
    InputLen { expected: usize, found: usize },
    #[error("input channel {channel} is {value}: inputs must be finite (frame not used)")]
    NonFinite { channel: usize, value: f32 },
    #[error("output buffer has {found} slots, the model has {expected} outputs")]
    OutputLen { expected: usize, found: usize },
    #[error("only {seen} of the {n} window frames seen yet")]
    NotReady { seen: usize, n: usize },
}

/// One FC layer, transposed: `wt[i * outputs + o] = W[o][i]`.
#[derive(Debug, Clone)]
struct DenseT {
    inputs: usize,
    outputs: usize,
    wt: Vec<f32>,
    bias: Vec<f32>,
}

/// The streaming predictor of one model. See the module docs.
#[derive(Debug, Clone)]
pub struct Predictor {
    n: usize,
    input: usize,
    hidden: usize,
    mean: Vec<f32>,
    inv_std: Vec<f32>,
    /// [I][4H].
    w_ih_t: Vec<f32>,
    /// [4H]: b_ih + b_hh.
    bias: Vec<f32>,
    /// [H][4H].
    w_hh_t: Vec<f32>,
    fc: Vec<DenseT>,
    out_offset: Vec<f32>,
    out_gain: Vec<f32>,
    /// [n][4H] input projections; slot `head` is the next to write.
    ring: Vec<f32>,
    head: usize,
    seen: usize,
    // scratch
    x: Vec<f32>,
    z: Vec<f32>,
    h: Vec<f32>,
    c: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
}

impl Predictor {
    /// Builds the predictor, preallocating everything it will use.
    pub fn new(model: &Model) -> Predictor {
        let l = model.lstm();
        let (i, h) = (l.input, l.hidden);
        let g = 4 * h;
        let meta = model.meta();
        let fc: Vec<DenseT> = model
            .fc()
            .iter()
            .map(|d| DenseT {
                inputs: d.inputs,
                outputs: d.outputs,
                wt: transpose(&d.weight, d.outputs, d.inputs),
                bias: d.bias.clone(),
            })
            .collect();
        let widest = fc.iter().map(|d| d.outputs).max().unwrap_or(0).max(h);
        let (off, gain) = model.output_affine();
        Predictor {
            n: meta.n,
            input: i,
            hidden: h,
            mean: meta.input_norm.mean.clone(),
            inv_std: meta.input_norm.std.iter().map(|s| 1.0 / s).collect(),
            w_ih_t: transpose(&l.w_ih, g, i),
            bias: l.b_ih.iter().zip(&l.b_hh).map(|(a, b)| a + b).collect(),
            w_hh_t: transpose(&l.w_hh, g, h),
            fc,
            out_offset: off.to_vec(),
            out_gain: gain.to_vec(),
            ring: vec![0.0; meta.n * g],
            head: 0,
            seen: 0,
            x: vec![0.0; i],
            z: vec![0.0; g],
            h: vec![0.0; h],
            c: vec![0.0; h],
            a: vec![0.0; widest],
            b: vec![0.0; widest],
        }
    }

    /// Window length n, frames.
    pub fn window(&self) -> usize {
        self.n
    }
    /// Input channels per frame.
    pub fn n_inputs(&self) -> usize {
        self.input
    }
    /// Outputs per prediction.
    pub fn n_outputs(&self) -> usize {
        self.out_gain.len()
    }
    /// Frames pushed since construction or [`Predictor::reset`] (saturates at n).
    pub fn frames_seen(&self) -> usize {
        self.seen
    }
    /// Whether n frames have been seen, so [`Predictor::predict`] can run.
    pub fn ready(&self) -> bool {
        self.seen >= self.n
    }

    /// Forgets the window (after a gap, a model swap or a restart of the stream).
    pub fn reset(&mut self) {
        self.head = 0;
        self.seen = 0;
    }

    /// Adds one frame of raw (un-normalised) input channels, in the model's input order. A frame
    /// with the wrong length or a non-finite value is refused and leaves the window unchanged.
    pub fn push_frame(&mut self, frame: &[f32]) -> Result<(), PredictError> {
        if frame.len() != self.input {
            return Err(PredictError::InputLen {
                expected: self.input,
                found: frame.len(),
            });
        }
        if let Some(channel) = frame.iter().position(|v| !v.is_finite()) {
            return Err(PredictError::NonFinite {
                channel,
                value: frame[channel],
            });
        }
        for (((x, &v), &m), &s) in self
            .x
            .iter_mut()
            .zip(frame)
            .zip(&self.mean)
            .zip(&self.inv_std)
        {
            *x = (v - m) * s;
        }
        let g = 4 * self.hidden;
        let slot = &mut self.ring[self.head * g..(self.head + 1) * g];
        slot.copy_from_slice(&self.bias);
        for (&xi, row) in self.x.iter().zip(self.w_ih_t.chunks_exact(g)) {
            axpy(slot, xi, row);
        }
        self.head = if self.head + 1 == self.n {
            0
        } else {
            self.head + 1
        };
        if self.seen < self.n {
            self.seen += 1;
        }
        Ok(())
    }

    /// Runs the network over the last n frames and writes the outputs (model order, N) to `out`.
    pub fn predict(&mut self, out: &mut [f32]) -> Result<(), PredictError> {
        self.predict_normalized(out)?;
        for ((o, &off), &gain) in out.iter_mut().zip(&self.out_offset).zip(&self.out_gain) {
            *o = off + gain * *o;
        }
        Ok(())
    }

    /// Like [`Predictor::predict`] but writes the network's raw outputs (before the output
    /// scaling of the model file): what the training loss sees.
    pub fn predict_normalized(&mut self, out: &mut [f32]) -> Result<(), PredictError> {
        if out.len() != self.n_outputs() {
            return Err(PredictError::OutputLen {
                expected: self.n_outputs(),
                found: out.len(),
            });
        }
        if !self.ready() {
            return Err(PredictError::NotReady {
                seen: self.seen,
                n: self.n,
            });
        }
        let hd = self.hidden;
        let g = 4 * hd;
        self.h.fill(0.0);
        self.c.fill(0.0);
        // oldest frame is at `head` once the ring is full
        for step in 0..self.n {
            let t = (self.head + step) % self.n;
            self.z.copy_from_slice(&self.ring[t * g..(t + 1) * g]);
            if step > 0 {
                gemv_t(&mut self.z, &self.h, &self.w_hh_t);
            }
            let (zi, rest) = self.z.split_at_mut(hd);
            let (zf, rest) = rest.split_at_mut(hd);
            let (zg, zo) = rest.split_at_mut(hd);
            sigmoid_in_place(zi);
            sigmoid_in_place(zf);
            tanh_in_place(zg);
            sigmoid_in_place(zo);
            for ((((c, &i), &f), &gg), (h, &o)) in self
                .c
                .iter_mut()
                .zip(zi.iter())
                .zip(zf.iter())
                .zip(zg.iter())
                .zip(self.h.iter_mut().zip(zo.iter()))
            {
                *c = f * *c + i * gg;
                *h = o * tanh(*c);
            }
        }
        // FC: ReLU on the last hidden state and after every layer but the last
        let (a, b) = (&mut self.a, &mut self.b);
        for (dst, &v) in a.iter_mut().zip(&self.h) {
            *dst = v.max(0.0);
        }
        let last = self.fc.len() - 1;
        for (k, d) in self.fc.iter().enumerate() {
            let y = &mut b[..d.outputs];
            y.copy_from_slice(&d.bias);
            for (&xi, row) in a[..d.inputs].iter().zip(d.wt.chunks_exact(d.outputs)) {
                axpy(y, xi, row);
            }
            if k == last {
                out.copy_from_slice(y);
            } else {
                for v in y.iter_mut() {
                    *v = v.max(0.0);
                }
                std::mem::swap(a, b);
            }
        }
        Ok(())
    }
}

fn transpose(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
    t
}

/// `y += Wᵀ x` for `wt` = [x.len()][y.len()], four rows at a time (fewer passes over `y`).
#[inline(always)]
fn gemv_t(y: &mut [f32], x: &[f32], wt: &[f32]) {
    let g = y.len();
    let mut rows = wt.chunks_exact(4 * g);
    let mut xs = x.chunks_exact(4);
    for (xq, w4) in (&mut xs).zip(&mut rows) {
        let (w0, rest) = w4.split_at(g);
        let (w1, rest) = rest.split_at(g);
        let (w2, w3) = rest.split_at(g);
        let (a0, a1, a2, a3) = (xq[0], xq[1], xq[2], xq[3]);
        for ((((y, &b0), &b1), &b2), &b3) in y.iter_mut().zip(w0).zip(w1).zip(w2).zip(w3) {
            *y += (a0 * b0 + a1 * b1) + (a2 * b2 + a3 * b3);
        }
    }
    for (&a, row) in xs.remainder().iter().zip(rows.remainder().chunks_exact(g)) {
        axpy(y, a, row);
    }
}

/// `y += a * x`.
#[inline(always)]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += a * x;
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

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

#[inline(always)]
fn tanh(x: f32) -> f32 {
    // tanh x = 1 - 2 / (e^{2x} + 1): no cancellation trouble for large |x|, absolute error
    // ~1e-7 near 0 (enough: the network is compared with candle to 1e-5)
    1.0 - 2.0 / (fast_exp(2.0 * x) + 1.0)
}

#[inline(always)]
fn sigmoid_in_place(v: &mut [f32]) {
    for x in v {
        *x = sigmoid(*x);
    }
}

#[inline(always)]
fn tanh_in_place(v: &mut [f32]) {
    for x in v {
        *x = tanh(*x);
    }
}

/// A straightforward reference implementation (row-major weights, std `exp`/`tanh`, allocating),
/// used by the tests to check [`Predictor`]. `window` holds n frames of raw inputs, oldest first.
#[allow(clippy::needless_range_loop)]
pub fn reference_forward(model: &Model, window: &[Vec<f32>]) -> Vec<f32> {
    let l = model.lstm();
    let (i_n, hd) = (l.input, l.hidden);
    let meta = model.meta();
    let mut h = vec![0f64; hd];
    let mut c = vec![0f64; hd];
    let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
    for frame in window {
        let x: Vec<f64> = (0..i_n)
            .map(|k| ((frame[k] - meta.input_norm.mean[k]) / meta.input_norm.std[k]) as f64)
            .collect();
        let mut z = vec![0f64; 4 * hd];
        for (r, zr) in z.iter_mut().enumerate() {
            let mut acc = l.b_ih[r] as f64 + l.b_hh[r] as f64;
            for k in 0..i_n {
                acc += l.w_ih[r * i_n + k] as f64 * x[k];
            }
            for k in 0..hd {
                acc += l.w_hh[r * hd + k] as f64 * h[k];
            }
            *zr = acc;
        }
        for j in 0..hd {
            let (ig, fg, gg, og) = (
                sig(z[j]),
                sig(z[hd + j]),
                z[2 * hd + j].tanh(),
                sig(z[3 * hd + j]),
            );
            c[j] = fg * c[j] + ig * gg;
            h[j] = og * c[j].tanh();
        }
    }
    let mut a: Vec<f64> = h.iter().map(|v| v.max(0.0)).collect();
    let last = model.fc().len() - 1;
    for (k, d) in model.fc().iter().enumerate() {
        let mut y: Vec<f64> = (0..d.outputs)
            .map(|o| {
                d.bias[o] as f64
                    + (0..d.inputs)
                        .map(|i| d.weight[o * d.inputs + i] as f64 * a[i])
                        .sum::<f64>()
            })
            .collect();
        if k != last {
            y.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        a = y;
    }
    let (off, gain) = model.output_affine();
    a.iter()
        .zip(off.iter().zip(gain))
        .map(|(&z, (&o, &g))| (o as f64 + g as f64 * z) as f32)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::testing::{Lcg, random_model};

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0f64;
        let mut x = -80.0f32;
        while x < 80.0 {
            let want = (x as f64).exp();
            let got = fast_exp(x) as f64;
            worst = worst.max(((got - want) / want).abs());
            x += 0.0137;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert!(fast_exp(-1000.0) >= 0.0 && fast_exp(-1000.0) < 1e-37);
        assert!(fast_exp(1000.0).is_finite());
        assert!((sigmoid(0.0) - 0.5).abs() < 1e-7);
        assert!((tanh(0.3) - 0.3f32.tanh()).abs() < 1e-6);
        assert_eq!(tanh(50.0), 1.0);
        assert_eq!(tanh(-50.0), -1.0);
    }

    fn frames(rng: &mut Lcg, count: usize, inputs: usize) -> Vec<Vec<f32>> {
        (0..count).map(|_| rng.vec(inputs, 3.0)).collect()
    }

    #[test]
    fn matches_reference_over_a_sliding_window() {
        for (n, hidden, fc) in [(1, 4, vec![3]), (20, 32, vec![16]), (7, 10, vec![9, 5])] {
            let m = random_model(n, 20, 2, hidden, &fc, n as u64);
            let mut p = Predictor::new(&m);
            let mut rng = Lcg(99);
            let stream = frames(&mut rng, n + 15, m.n_inputs());
            let mut out = vec![0f32; m.n_outputs()];
            for (t, f) in stream.iter().enumerate() {
                p.push_frame(f).unwrap();
                if t + 1 < n {
                    assert!(!p.ready());
                    assert_eq!(
                        p.predict(&mut out),
                        Err(PredictError::NotReady { seen: t + 1, n })
                    );
                    continue;
                }
                assert!(p.ready());
                p.predict(&mut out).unwrap();
                let want = reference_forward(&m, &stream[t + 1 - n..=t]);
                for (o, w) in out.iter().zip(&want) {
                    // outputs are in N (std 150): 1e-5 relative to that scale
                    assert!((o - w).abs() < 2e-3, "n={n} t={t}: {out:?} vs {want:?}");
                }
            }
        }
    }

    #[test]
    fn reset_and_refused_frames() {
        let m = random_model(3, 2, 1, 4, &[3], 1);
        let mut p = Predictor::new(&m);
        let mut rng = Lcg(5);
        let fs = frames(&mut rng, 6, 6);
        for f in &fs[..3] {
            p.push_frame(f).unwrap();
        }
        assert!(p.ready());
        let mut a = vec![0f32; 6];
        p.predict(&mut a).unwrap();
        // refused frames leave the window unchanged
        assert_eq!(
            p.push_frame(&[0.0; 5]),
            Err(PredictError::InputLen {
                expected: 6,
                found: 5
            })
        );
        let mut bad = fs[3].clone();
        bad[4] = f32::NAN;
        assert!(matches!(
            p.push_frame(&bad),
            Err(PredictError::NonFinite { channel: 4, .. })
        ));
        let mut b = vec![0f32; 6];
        p.predict(&mut b).unwrap();
        assert_eq!(a, b);
        assert_eq!(
            p.predict(&mut [0f32; 4]),
            Err(PredictError::OutputLen {
                expected: 6,
                found: 4
            })
        );
        // after reset the window refills from scratch, giving the same result for the same frames
        p.reset();
        assert!(!p.ready());
        for f in &fs[..3] {
            p.push_frame(f).unwrap();
        }
        p.predict(&mut b).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn window_order_matters() {
        // the LSTM is not symmetric in time: reversing the window changes the output
        let m = random_model(4, 2, 1, 8, &[6], 3);
        let mut rng = Lcg(11);
        let fs = frames(&mut rng, 4, 6);
        let mut p = Predictor::new(&m);
        fs.iter().for_each(|f| p.push_frame(f).unwrap());
        let mut a = vec![0f32; 6];
        p.predict(&mut a).unwrap();
        p.reset();
        fs.iter().rev().for_each(|f| p.push_frame(f).unwrap());
        let mut b = vec![0f32; 6];
        p.predict(&mut b).unwrap();
        assert!(a.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-3));
    }
}
