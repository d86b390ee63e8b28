//! The deployed inference (`exo_predict::lstm::Predictor`, plain f32 slices) computes the same
//! function as candle: candle's own `LSTM::seq` and the fused training forward, on the same
//! weights and inputs, agree within 1e-5. And a file written exactly as PyTorch's
//! `safetensors.torch.save_file(model.state_dict())` writes it, for
//! `lstm = nn.LSTM(12, 32, batch_first=True)` + `fc = nn.Sequential(Linear(32, 16), ReLU(),
//! Linear(16, 6))`, plus our metadata, loads and predicts the same as candle reading that file.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use exo_predict::lstm::Predictor;
use exo_predict::model::testing::Lcg;
use exo_predict::model::{
    FORMAT_VERSION, InputNorm, Model, ModelFile, ModelMeta, OutputScale, fingerprint_hex,
};
use exo_train::net::Net;
use safetensors::tensor::{Dtype, TensorView};

const N: usize = 20;
const I: usize = 12;
const H: usize = 32;
const K: usize = 6;

fn meta(mean: Vec<f32>, std: Vec<f32>, out_mean: Vec<f32>, out_std: Vec<f32>) -> ModelMeta {
    let sites = vec!["shank_left".to_string(), "shank_right".to_string()];
    ModelMeta {
        format: FORMAT_VERSION,
        n: N,
        s: 20,
        frame_rate_hz: 100.0,
        inputs: ModelMeta::input_names(&sites),
        outputs: ModelMeta::output_names(0b0111 | (0b0111 << 4)),
        input_norm: InputNorm { mean, std },
        output_scale: OutputScale::MeanStd {
            mean: out_mean,
            std: out_std,
        },
        force_unit: "N".into(),
        data_fingerprint: fingerprint_hex(42),
        training: serde_json::json!({"source": "test"}),
        metrics: serde_json::json!({}),
        align: None,
        load: None,
    }
}

/// Random raw windows [B][N][I] and their normalised tensor for candle.
fn inputs(rng: &mut Lcg, b: usize, mean: &[f32], std: &[f32]) -> (Vec<Vec<Vec<f32>>>, Tensor) {
    let raw: Vec<Vec<Vec<f32>>> = (0..b)
        .map(|_| {
            (0..N)
                .map(|_| {
                    (0..I)
                        .map(|k| mean[k] + std[k] * rng.uniform(2.5))
                        .collect()
                })
                .collect()
        })
        .collect();
    let flat: Vec<f32> = raw
        .iter()
        .flat_map(|w| {
            w.iter()
                .flat_map(|f| f.iter().enumerate().map(|(k, v)| (v - mean[k]) / std[k]))
        })
        .collect();
    (
        raw,
        Tensor::from_vec(flat, (b, N, I), &Device::Cpu).unwrap(),
    )
}

fn predictor_outputs(model: &Model, raw: &[Vec<Vec<f32>>]) -> Vec<Vec<f32>> {
    let mut p = Predictor::new(model);
    raw.iter()
        .map(|w| {
            p.reset();
            for f in w {
                p.push_frame(f).unwrap();
            }
            let mut out = vec![0f32; K];
            p.predict_normalized(&mut out).unwrap();
            out
        })
        .collect()
}

fn assert_close(a: &[Vec<f32>], b: &[Vec<f32>], tol: f32, what: &str) {
    let mut worst = 0f32;
    for (x, y) in a.iter().zip(b) {
        for (u, v) in x.iter().zip(y) {
            worst = worst.max((u - v).abs());
        }
    }
    assert!(worst < tol, "{what}: max difference {worst:e} >= {tol:e}");
}

#[test]
fn predictor_matches_candle() {
    for seed in [1u64, 2, 3] {
        let net = Net::new(I, H, &[16], K, seed).unwrap();
        let (lstm, fc) = net.export().unwrap();
        let mut rng = Lcg(seed * 77 + 1);
        let mean: Vec<f32> = (0..I).map(|_| rng.uniform(5.0)).collect();
        let std: Vec<f32> = (0..I).map(|_| 0.5 + rng.uniform(0.4).abs()).collect();
        let model = Model::new(
            meta(mean.clone(), std.clone(), vec![300.0; K], vec![150.0; K]),
            lstm,
            fc,
        )
        .unwrap();
        let (raw, xt) = inputs(&mut rng, 16, &mean, &std);

        let seq: Vec<Vec<f32>> = net.forward_candle_seq(&xt).unwrap().to_vec2().unwrap();
        let fused: Vec<Vec<f32>> = net.forward(&xt).unwrap().to_vec2().unwrap();
        assert_close(
            &fused,
            &seq,
            1e-5,
            "fused training forward vs candle LSTM::seq",
        );
        let ours = predictor_outputs(&model, &raw);
        assert_close(&ours, &seq, 1e-5, "Predictor vs candle LSTM::seq");
        // the outputs are not trivially equal (e.g. all zero after a dead ReLU)
        assert!(seq.iter().flatten().any(|v| v.abs() > 1e-3));
    }
}

fn le(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[test]
fn pytorch_state_dict_file_loads_and_predicts() {
    let mut rng = Lcg(2024);
    let a = 1.0 / (H as f32).sqrt();
    // tensors as `model.state_dict()` names them for lstm = nn.LSTM(12, 32, batch_first=True)
    // and fc = nn.Sequential(nn.Linear(32, 16), nn.ReLU(), nn.Linear(16, 6))
    let tensors: Vec<(&str, Vec<usize>, Vec<f32>)> = vec![
        ("lstm.weight_ih_l0", vec![4 * H, I], rng.vec(4 * H * I, a)),
        ("lstm.weight_hh_l0", vec![4 * H, H], rng.vec(4 * H * H, a)),
        ("lstm.bias_ih_l0", vec![4 * H], rng.vec(4 * H, a)),
        ("lstm.bias_hh_l0", vec![4 * H], rng.vec(4 * H, a)),
        (
            "fc.0.weight",
            vec![16, H],
            rng.vec(16 * H, 1.0 / (H as f32).sqrt()),
        ),
        ("fc.0.bias", vec![16], rng.vec(16, 1.0 / (H as f32).sqrt())),
        ("fc.2.weight", vec![K, 16], rng.vec(K * 16, 0.25)),
        ("fc.2.bias", vec![K], rng.vec(K, 0.25)),
    ];
    let bytes: Vec<Vec<u8>> = tensors.iter().map(|t| le(&t.2)).collect();
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .zip(&bytes)
        .map(|(t, b)| {
            (
                t.0.to_string(),
                TensorView::new(Dtype::F32, t.1.clone(), b).unwrap(),
            )
        })
        .collect();
    let mean = vec![0.0; I];
    let std = vec![1.0; I];
    let m = meta(mean.clone(), std.clone(), vec![250.0; K], vec![120.0; K]);
    // save_file(..., metadata={"format": "pt", "exo.model": json.dumps(meta)})
    let md: HashMap<String, String> = [
        ("format".to_string(), "pt".to_string()),
        ("exo.model".to_string(), serde_json::to_string(&m).unwrap()),
    ]
    .into();
    let file_bytes = safetensors::serialize(views, &Some(md)).unwrap();
    let dir = exo_testkit::temp_dir("train-eq");
    let path = dir.join("torch.safetensors");
    std::fs::write(&path, &file_bytes).unwrap();

    let model = ModelFile::load(&path).unwrap();
    assert_eq!(model.lstm().hidden, H);
    assert_eq!(model.fc().len(), 2);
    assert_eq!(model.model_id(), exo_predict::model::fnv1a64(&file_bytes));

    // candle reads the very same file through PyTorch's names
    let vb = VarBuilder::from_buffered_safetensors(file_bytes.clone(), DType::F32, &Device::Cpu)
        .unwrap();
    let net = Net::from_var_builder(vb, I, H, &[16], K).unwrap();
    let (raw, xt) = inputs(&mut rng, 8, &mean, &std);
    let want: Vec<Vec<f32>> = net.forward_candle_seq(&xt).unwrap().to_vec2().unwrap();
    let got = predictor_outputs(&model, &raw);
    assert_close(
        &got,
        &want,
        1e-5,
        "Predictor on the PyTorch file vs candle on the same file",
    );

    // and predict() de-normalises to N with the metadata's output scaling
    let mut p = Predictor::new(&model);
    for f in &raw[0] {
        p.push_frame(f).unwrap();
    }
    let mut out = vec![0f32; K];
    p.predict(&mut out).unwrap();
    for k in 0..K {
        assert!((out[k] - (250.0 + 120.0 * want[0][k])).abs() < 1e-3);
    }
}
