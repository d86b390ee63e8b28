//! The training loop: AdamW on the MSE of normalised targets (weighted around toe-offs),
//! shuffled and augmented mini-batches (seeded), early stopping on the validation windows with
//! the best epoch's weights restored.

use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::Serialize;

use crate::config::TrainConfig;
use crate::data::{Prepared, Window};
use crate::finetune::Init;
use crate::net::Net;

/// Loss per epoch.
#[derive(Debug, Clone, Serialize)]
pub struct Epoch {
    pub epoch: usize,
    pub train_mse: f64,
    pub val_mse: f64,
    pub secs: f64,
}

/// What [`train`] returns.
pub struct Trained {
    pub net: Net,
    pub history: Vec<Epoch>,
    pub best_epoch: usize,
    pub best_val_mse: f64,
    pub stopped_early: bool,
    pub secs: f64,
}

/// Mean squared error (normalised units) of the network over windows.
pub fn mse(net: &Net, prep: &Prepared, windows: &[Window]) -> candle_core::Result<f64> {
    let (mut x, mut y) = (Vec::new(), Vec::new());
    let mut sum = 0f64;
    let mut count = 0usize;
    for chunk in windows.chunks(1024) {
        prep.fill(chunk, &mut x, &mut y, None);
        let xt = Tensor::from_slice(&x, (chunk.len(), prep.n, prep.inputs), &Device::Cpu)?;
        let yt = Tensor::from_slice(&y, (chunk.len(), prep.outputs), &Device::Cpu)?;
        let out = net.forward(&xt)?.detach();
        let se = (out - yt)?.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        sum += se;
        count += chunk.len() * prep.outputs;
    }
    Ok(if count == 0 {
        f64::NAN
    } else {
        sum / count as f64
    })
}

/// Trains a network on `prep.train`, validating on `prep.val`: a fresh one, or one that starts
/// from `init`'s weights (then its validation loss before the first epoch is epoch 0, the one
/// to beat: a fine-tuning that never improves returns the weights it started from).
pub fn train(
    prep: &Prepared,
    cfg: &TrainConfig,
    init: Option<&Init>,
    mut on_epoch: impl FnMut(&Epoch, bool),
) -> anyhow::Result<Trained> {
    let t0 = Instant::now();
    let net = Net::new(prep.inputs, cfg.hidden, &cfg.fc, prep.outputs, cfg.seed)?;
    let mut best = (0usize, f64::INFINITY);
    if let Some(init) = init {
        net.load_weights(&init.lstm, &init.fc)?;
        if !prep.val.is_empty() {
            best.1 = mse(&net, prep, &prep.val)?;
        }
    }
    let params = ParamsAdamW {
        lr: cfg.lr,
        weight_decay: cfg.weight_decay,
        ..ParamsAdamW::default()
    };
    let mut opt = AdamW::new(net.vars(), params)?;
    let mut order: Vec<Window> = prep.train.clone();
    let (mut x, mut y, mut w) = (Vec::new(), Vec::new(), Vec::new());
    let mut history = Vec::new();
    let mut snapshot = net.snapshot()?;
    let mut waited = 0;
    let mut stopped_early = false;
    for epoch in 1..=cfg.epochs {
        let te = Instant::now();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
            cfg.seed.wrapping_mul(1_000_003).wrapping_add(epoch as u64),
        );
        order.shuffle(&mut rng);
        let mut sum = 0f64;
        let mut count = 0usize;
        for chunk in order.chunks(cfg.batch) {
            prep.fill(chunk, &mut x, &mut y, Some((&cfg.augment, &mut rng)));
            prep.weights(chunk, &mut w);
            let xt = Tensor::from_slice(&x, (chunk.len(), prep.n, prep.inputs), &Device::Cpu)?;
            let yt = Tensor::from_slice(&y, (chunk.len(), prep.outputs), &Device::Cpu)?;
            let wt = Tensor::from_slice(&w, (chunk.len(), 1), &Device::Cpu)?;
            let out = net.forward(&xt)?;
            // weighted MSE: frames near a toe-off count more (weights average to 1 per batch)
            let se = (out - yt)?.sqr()?.broadcast_mul(&wt)?;
            let loss = (se.sum_all()? / (w.iter().sum::<f32>() as f64 * prep.outputs as f64))?;
            opt.backward_step(&loss)?;
            let l = loss.to_scalar::<f32>()? as f64;
            if !l.is_finite() {
                anyhow::bail!(
                    "epoch {epoch}: the training loss became {l}; try a smaller --lr (now {})",
                    cfg.lr
                );
            }
            sum += l * chunk.len() as f64;
            count += chunk.len();
        }
        let train_mse = sum / count.max(1) as f64;
        let val_mse = if prep.val.is_empty() {
            train_mse
        } else {
            mse(&net, prep, &prep.val)?
        };
        let e = Epoch {
            epoch,
            train_mse,
            val_mse,
            secs: te.elapsed().as_secs_f64(),
        };
        let improved = val_mse < best.1;
        on_epoch(&e, improved);
        history.push(e);
        if improved {
            best = (epoch, val_mse);
            snapshot = net.snapshot()?;
            waited = 0;
        } else {
            waited += 1;
            if waited >= cfg.patience {
                stopped_early = epoch < cfg.epochs;
                break;
            }
        }
    }
    Net::restore(&snapshot)?;
    Ok(Trained {
        net,
        history,
        best_epoch: best.0,
        best_val_mse: best.1,
        stopped_early,
        secs: t0.elapsed().as_secs_f64(),
    })
}
