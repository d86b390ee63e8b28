//! Baseline for `exo-predict`'s `predict` bench: one prediction (batch 1) of the same network
//! (12 inputs, LSTM 32, FC 16, 6 outputs) with candle on the CPU, fused forward and candle's own
//! `LSTM::seq`, at n = 1, 10, 20, 30, 40. `cargo bench -p exo-train --bench candle_predict`

use candle_core::{Device, Tensor};
use criterion::{BenchmarkId, Criterion, black_box, criterion_group, criterion_main};
use exo_train::net::Net;

fn bench(c: &mut Criterion) {
    // SAFETY: set before any thread is started; candle reads it per matmul.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    let net = Net::new(12, 32, &[16], 6, 1).unwrap();
    let mut g = c.benchmark_group("candle");
    for n in [1usize, 10, 20, 30, 40] {
        let x: Vec<f32> = (0..n * 12).map(|i| (i as f32 * 0.37).sin()).collect();
        let xt = Tensor::from_vec(x, (1, n, 12), &Device::Cpu).unwrap();
        g.bench_with_input(BenchmarkId::new("fused", n), &n, |b, _| {
            b.iter(|| {
                black_box(
                    net.forward(black_box(&xt))
                        .unwrap()
                        .to_vec2::<f32>()
                        .unwrap(),
                )
            })
        });
        g.bench_with_input(BenchmarkId::new("lstm_seq", n), &n, |b, _| {
            b.iter(|| {
                black_box(
                    net.forward_candle_seq(black_box(&xt))
                        .unwrap()
                        .to_vec2::<f32>()
                        .unwrap(),
                )
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
