//! The network in candle: `candle_nn::rnn::lstm` + `candle_nn::linear` layers, with variables
//! named as PyTorch names them (`lstm.weight_ih_l0`, …, `fc.0.weight`, `fc.2.weight`, …), so
//! the trained variables map one to one onto the model file.
//!
//! [`Net::forward`] is a fused version of candle's `LSTM::seq` for training speed: the input
//! projection `x W_ihᵀ + b_ih + b_hh` of all frames of the batch is one matmul, each of the n
//! steps then only adds `h W_hhᵀ`. The test `tests/equality.rs` checks it against candle's own
//! `LSTM::seq` and against [`exo_predict::lstm::Predictor`].

use candle_core::{DType, Device, Module, Result, Tensor, Var};
use candle_nn::rnn::{LSTM, LSTMConfig};
use candle_nn::{Linear, VarBuilder, VarMap};
use exo_predict::model::{Dense, LstmWeights};
use rand::{Rng, SeedableRng};

/// The LSTM + FC network with its variables.
pub struct Net {
    pub varmap: VarMap,
    pub lstm: LSTM,
    pub fc: Vec<Linear>,
    pub inputs: usize,
    pub hidden: usize,
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
}

/// PyTorch's name of FC layer `j` (ReLU modules take the odd indices of `nn.Sequential`).
pub fn fc_name(j: usize) -> String {
    format!("fc.{}", 2 * j)
}

impl Net {
    /// Builds the network `inputs → LSTM(hidden) → fc[0] → … → outputs` with PyTorch's default
    /// initialisation (uniform ±1/√H for the LSTM, ±1/√fan_in for the linear layers), drawn
    /// from a ChaCha8 generator seeded with `seed`, so a seed gives the same start every time.
    pub fn new(
        inputs: usize,
        hidden: usize,
        fc: &[usize],
        outputs: usize,
        seed: u64,
    ) -> Result<Net> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let mut net = Self::from_var_builder(vb, inputs, hidden, fc, outputs)?;
        net.varmap = varmap;
        let mut dims = vec![hidden];
        dims.extend_from_slice(fc);
        dims.push(outputs);
        net.init(seed, &dims)?;
        Ok(net)
    }

    /// Builds the network on the variables of `vb` (a [`VarMap`] or, for tests, a safetensors
    /// file with PyTorch's names). The returned [`Net::varmap`] is empty unless built by
    /// [`Net::new`].
    pub fn from_var_builder(
        vb: VarBuilder,
        inputs: usize,
        hidden: usize,
        fc: &[usize],
        outputs: usize,
    ) -> Result<Net> {
        let lstm = candle_nn::rnn::lstm(inputs, hidden, LSTMConfig::default(), vb.pp("lstm"))?;
        let mut dims = vec![hidden];
        dims.extend_from_slice(fc);
        dims.push(outputs);
        let mut layers = Vec::new();
        for (j, w) in dims.windows(2).enumerate() {
            layers.push(candle_nn::linear(w[0], w[1], vb.pp(fc_name(j)))?);
        }
        // the same variables, fetched by name (this also checks the names candle gave them)
        let lv = vb.pp("lstm");
        let w_ih = lv.get((4 * hidden, inputs), "weight_ih_l0")?;
        let w_hh = lv.get((4 * hidden, hidden), "weight_hh_l0")?;
        let b_ih = lv.get(4 * hidden, "bias_ih_l0")?;
        let b_hh = lv.get(4 * hidden, "bias_hh_l0")?;
        Ok(Net {
            varmap: VarMap::new(),
            lstm,
            fc: layers,
            inputs,
            hidden,
            w_ih,
            w_hh,
            b_ih,
            b_hh,
        })
    }

    fn init(&mut self, seed: u64, dims: &[usize]) -> Result<()> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let h = self.hidden;
        let k = 1.0 / (h as f32).sqrt();
        let mut plan: Vec<(String, usize, f32)> = vec![
            ("lstm.weight_ih_l0".into(), 4 * h * self.inputs, k),
            ("lstm.weight_hh_l0".into(), 4 * h * h, k),
            ("lstm.bias_ih_l0".into(), 4 * h, k),
            ("lstm.bias_hh_l0".into(), 4 * h, k),
        ];
        for (j, w) in dims.windows(2).enumerate() {
            let k = 1.0 / (w[0] as f32).sqrt();
            plan.push((format!("{}.weight", fc_name(j)), w[0] * w[1], k));
            plan.push((format!("{}.bias", fc_name(j)), w[1], k));
        }
        let vars = self.vars_by_name();
        for (name, len, k) in plan {
            let v: Vec<f32> = (0..len).map(|_| rng.random_range(-k..k)).collect();
            let var = vars
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, v)| v)
                .ok_or_else(|| {
                    candle_core::Error::Msg(format!("candle created no variable {name:?}"))
                })?;
            var.set(&Tensor::from_vec(v, var.shape(), &Device::Cpu)?)?;
        }
        Ok(())
    }

    /// Sets every variable from weights in the model file's layout (the start of a fine-tuning);
    /// the shapes must be this network's.
    pub fn load_weights(&self, lstm: &LstmWeights, fc: &[Dense]) -> Result<()> {
        let mut values: Vec<(String, &[f32])> = vec![
            ("lstm.weight_ih_l0".into(), &lstm.w_ih),
            ("lstm.weight_hh_l0".into(), &lstm.w_hh),
            ("lstm.bias_ih_l0".into(), &lstm.b_ih),
            ("lstm.bias_hh_l0".into(), &lstm.b_hh),
        ];
        for (j, d) in fc.iter().enumerate() {
            values.push((format!("{}.weight", fc_name(j)), &d.weight));
            values.push((format!("{}.bias", fc_name(j)), &d.bias));
        }
        let vars = self.vars_by_name();
        if vars.len() != values.len() {
            return Err(candle_core::Error::Msg(format!(
                "{} weight tensors for a network of {}",
                values.len(),
                vars.len()
            )));
        }
        for (name, v) in values {
            let var = vars
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, v)| v)
                .ok_or_else(|| candle_core::Error::Msg(format!("no variable {name:?}")))?;
            if var.elem_count() != v.len() {
                return Err(candle_core::Error::Msg(format!(
                    "{name}: {} values for a tensor of {:?}",
                    v.len(),
                    var.shape()
                )));
            }
            var.set(&Tensor::from_slice(v, var.shape(), &Device::Cpu)?)?;
        }
        Ok(())
    }

    /// The variables, sorted by name.
    pub fn vars_by_name(&self) -> Vec<(String, Var)> {
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// The trainable variables in a fixed (name) order.
    pub fn vars(&self) -> Vec<Var> {
        self.vars_by_name().into_iter().map(|(_, v)| v).collect()
    }

    /// Fused forward: `x` [B, n, I] normalised inputs → [B, K] normalised outputs.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, i) = x.dims3()?;
        let h = self.hidden;
        let xp = x
            .reshape((b * n, i))?
            .matmul(&self.w_ih.t()?)?
            .broadcast_add(&(&self.b_ih + &self.b_hh)?)?
            .reshape((b, n, 4 * h))?
            .transpose(0, 1)?
            .contiguous()?; // [n, B, 4H]
        let w_hh_t = self.w_hh.t()?;
        let mut hs = Tensor::zeros((b, h), DType::F32, x.device())?;
        let mut cs = hs.clone();
        for t in 0..n {
            let z = if t == 0 {
                xp.get(0)?
            } else {
                (xp.get(t)? + hs.matmul(&w_hh_t)?)?
            };
            let ig = candle_nn::ops::sigmoid(&z.narrow(1, 0, h)?)?;
            let fg = candle_nn::ops::sigmoid(&z.narrow(1, h, h)?)?;
            let gg = z.narrow(1, 2 * h, h)?.tanh()?;
            let og = candle_nn::ops::sigmoid(&z.narrow(1, 3 * h, h)?)?;
            cs = ((fg * &cs)? + (ig * gg)?)?;
            hs = (og * cs.tanh()?)?;
        }
        self.head(&hs)
    }

    /// Forward with candle's own `LSTM::seq` (slower; the reference for tests).
    pub fn forward_candle_seq(&self, x: &Tensor) -> Result<Tensor> {
        use candle_nn::rnn::RNN;
        let states = self.lstm.seq(x)?;
        let last = states
            .last()
            .ok_or_else(|| candle_core::Error::Msg("empty sequence".into()))?;
        self.head(last.h())
    }

    /// ReLU(h) → FC layers with ReLU between them.
    fn head(&self, h: &Tensor) -> Result<Tensor> {
        let mut a = h.relu()?;
        let last = self.fc.len() - 1;
        for (k, l) in self.fc.iter().enumerate() {
            a = l.forward(&a)?;
            if k != last {
                a = a.relu()?;
            }
        }
        Ok(a)
    }

    /// Copies of all variable values (for keeping the best epoch).
    pub fn snapshot(&self) -> Result<Vec<(Var, Tensor)>> {
        self.vars()
            .into_iter()
            .map(|v| Ok((v.clone(), v.as_tensor().copy()?)))
            .collect()
    }

    /// Restores a [`Net::snapshot`].
    pub fn restore(snap: &[(Var, Tensor)]) -> Result<()> {
        for (v, t) in snap {
            v.set(t)?;
        }
        Ok(())
    }

    /// The weights in the model file's layout.
    pub fn export(&self) -> Result<(LstmWeights, Vec<Dense>)> {
        let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
        let lstm = LstmWeights {
            input: self.inputs,
            hidden: self.hidden,
            w_ih: flat(&self.w_ih)?,
            w_hh: flat(&self.w_hh)?,
            b_ih: flat(&self.b_ih)?,
            b_hh: flat(&self.b_hh)?,
        };
        let mut fc = Vec::new();
        for l in &self.fc {
            let (o, i) = l.weight().dims2()?;
            let bias = match l.bias() {
                Some(b) => flat(b)?,
                None => vec![0.0; o],
            };
            fc.push(Dense {
                inputs: i,
                outputs: o,
                weight: flat(l.weight())?,
                bias,
            });
        }
        Ok((lstm, fc))
    }
}
