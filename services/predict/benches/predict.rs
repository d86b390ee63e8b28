//! Inference cost of one prediction (`Predictor::predict`, the recurrent part over n frames +
//! FC) and of one `push_frame` (normalisation + input projection), for the paper's network
//! (2 IMUs = 12 inputs, LSTM 32, FC 16, 6 outputs) at n = 1, 10, 20, 30, 40.
//!
//! `cargo bench -p exo-predict --bench predict`

use criterion::{BenchmarkId, Criterion, black_box, criterion_group, criterion_main};
use exo_predict::lstm::Predictor;
use exo_predict::model::testing::random_model;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("predict");
    for n in [1usize, 10, 20, 30, 40] {
        let model = random_model(n, 20, 2, 32, &[16], 3);
        let mut p = Predictor::new(&model);
        let frame: Vec<f32> = (0..model.n_inputs())
            .map(|i| (i as f32 * 0.37).sin() * 5.0)
            .collect();
        for _ in 0..n {
            p.push_frame(&frame).unwrap();
        }
        let mut out = vec![0f32; model.n_outputs()];
        g.bench_with_input(BenchmarkId::new("predict", n), &n, |b, _| {
            b.iter(|| {
                p.predict(black_box(&mut out)).unwrap();
                black_box(&out);
            })
        });
        if n == 20 {
            g.bench_function("push_frame", |b| {
                b.iter(|| p.push_frame(black_box(&frame)).unwrap())
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
