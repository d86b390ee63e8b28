//! Inference cost of one prediction (`Predictor::predict`, the recurrent part over n frames +
//! FC) and of one `push_frame` (normalisation + input projection), for the paper's network
//! (2 IMUs = 12 inputs, LSTM 32, FC 16, 6 outputs) at n = 1, 10, 20, 30, 40.
//!
//! The group `parts` times the two parts of one recurrent step on every kernel of this CPU:
//! the product `z += Wᵀ h` (32 × 128 multiply-adds) and the cells (the gates' non-linearities
//! and the state update of 32 units); a prediction at n = 20 does 19 of each plus the input
//! projection and the FC layers, so these say where its time goes.
//!
//! `cargo bench -p exo-predict --bench predict` (`-- parts` for the split only)

use criterion::{BenchmarkId, Criterion, black_box, criterion_group, criterion_main};
use exo_predict::kernels::{Kernel, Ops};
use exo_predict::lstm::Predictor;
use exo_predict::model::testing::random_model;

/// The paper's hidden size.
const H: usize = 32;

fn parts(c: &mut Criterion) {
    let mut g = c.benchmark_group("parts");
    // Weights and states in the range the bundled model sees (|z| of a few units).
    let wt: Vec<f32> = (0..H * 4 * H)
        .map(|i| ((i as f32) * 0.731).sin() * 0.2)
        .collect();
    let h: Vec<f32> = (0..H).map(|i| ((i as f32) * 0.37).cos() * 0.8).collect();
    let z0: Vec<f32> = (0..4 * H)
        .map(|i| ((i as f32) * 0.11).sin() * 2.0)
        .collect();
    // What each iteration below spends besides the kernel: restoring its inputs.
    let mut z = z0.clone();
    let mut cs = vec![0.1f32; H];
    g.bench_function("inputs restored (subtract from the rows below)", |b| {
        b.iter(|| {
            z.copy_from_slice(black_box(&z0));
            cs.fill(black_box(0.1));
            black_box((&z, &cs));
        })
    });
    for kernel in Kernel::available() {
        let ops = Ops::new(kernel).expect("an available kernel");
        let mut z = z0.clone();
        g.bench_function(BenchmarkId::new("recurrent product", kernel.name()), |b| {
            b.iter(|| {
                z.copy_from_slice(&z0);
                ops.recurrent(black_box(&mut z), black_box(&h), black_box(&wt), 1);
                black_box(&z);
            })
        });
        let (mut cs, mut hs) = (vec![0.1f32; H], vec![0f32; H]);
        g.bench_function(BenchmarkId::new("cells", kernel.name()), |b| {
            b.iter(|| {
                z.copy_from_slice(&z0);
                ops.cells(black_box(&mut z), black_box(&mut cs), black_box(&mut hs), 1);
                cs.fill(0.1);
                black_box(&hs);
            })
        });
    }
    g.finish();
}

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

criterion_group!(benches, bench, parts);
criterion_main!(benches);
