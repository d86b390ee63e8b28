//! The model file: the paper's network (one LSTM layer + fully connected layers) as safetensors.
//!
//! The tensor names and the gate order are PyTorch's, so a model trained in PyTorch as
//! `lstm = nn.LSTM(I, H, batch_first=True)` plus `fc = nn.Sequential(Linear, ReLU, Linear, ...)`
//! and saved with `safetensors.torch.save_file(model.state_dict(), path, metadata=...)` loads as
//! it is:
//!
//! | tensor               | shape     | note                                          |
//! |----------------------|-----------|-----------------------------------------------|
//! | `lstm.weight_ih_l0`  | [4H, I]   | gate blocks in order i, f, g, o                |
//! | `lstm.weight_hh_l0`  | [4H, H]   |                                               |
//! | `lstm.bias_ih_l0`    | [4H]      |                                               |
//! | `lstm.bias_hh_l0`    | [4H]      |                                               |
//! | `fc.<j>.weight`      | [out, in] | any integer indices, applied in numeric order |
//! | `fc.<j>.bias`        | [out]     |                                               |
//!
//! All tensors are F32. ReLU is applied to the LSTM's last hidden state and after every FC layer
//! except the last (the paper's 32 → ReLU → 16 → ReLU → 2k). [`Model::save`] writes the FC
//! layers as `fc.0`, `fc.2`, `fc.4`, … (the names `nn.Sequential` gives when ReLU modules sit at
//! the odd indices).
//!
//! The safetensors `__metadata__` map holds one key, [`METADATA_KEY`] (`exo.model`), whose value
//! is the JSON of [`ModelMeta`]: window and horizon, input channel and output cell names in
//! order, input normalisation, output scaling, force unit, the training data fingerprint, the
//! training configuration and the test metrics. Format 2 adds two optional fields: `align`
//! (one sensor → segment rotation per IMU site, the wearer's IMU calibration, see
//! [`crate::align`]; folded into the input weights when the model is loaded, so the streaming
//! predictor runs it at no cost) and `load` (the quiet-standing load the outputs are scaled for
//! and the wearer's, [`Model::with_wearer_load`]). Format 1 files load as before.
//!
//! [`ModelFile::load`] refuses anything inconsistent with a message that names the file and the
//! tensor or metadata field. [`Model::model_id`] is the FNV-1a 64 hash of the file bytes.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::Path;

use exo_shared::dataset::IMU_SUFFIXES;
use exo_shared::payload::{FEET, IMU_CHANNELS, MAX_CELLS, MAX_IMUS, cell, side};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

/// The `__metadata__` key holding the JSON of [`ModelMeta`].
pub const METADATA_KEY: &str = "exo.model";
/// The metadata format version this code writes. Version 2 added the optional `align` (IMU
/// calibration) and `load` (wearer load) fields; version 1 files (without them) still load.
pub const FORMAT_VERSION: u32 = 2;
/// The oldest metadata format version this code reads.
pub const OLDEST_FORMAT_VERSION: u32 = 1;
/// Largest hidden size accepted (a guard against absurd files; the paper uses 32).
pub const MAX_HIDDEN: usize = 1024;
/// Largest window accepted, frames.
pub const MAX_WINDOW: usize = 10_000;

const W_IH: &str = "lstm.weight_ih_l0";
const W_HH: &str = "lstm.weight_hh_l0";
const B_IH: &str = "lstm.bias_ih_l0";
const B_HH: &str = "lstm.bias_hh_l0";

/// A model file that could not be read, written or accepted. Display: `<file>: <problem>`.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {problem}")]
pub struct ModelError {
    /// The file (or `<in-memory model>` for a model built in memory).
    pub file: String,
    pub problem: ModelProblem,
}

/// What is wrong with a model file.
#[derive(Debug, thiserror::Error)]
pub enum ModelProblem {
    #[error("cannot read or write the file: {0}")]
    Io(#[from] std::io::Error),
    #[error("not a valid safetensors file (truncated or corrupt): {0}")]
    Format(String),
    #[error("tensor {name:?} is missing{hint}")]
    MissingTensor { name: String, hint: String },
    #[error("unexpected tensor {name:?}: {detail}")]
    UnexpectedTensor { name: String, detail: String },
    #[error("tensor {name:?} has shape {found:?}, expected {expected}")]
    Shape {
        name: String,
        expected: String,
        found: Vec<usize>,
    },
    #[error("tensor {name:?} has dtype {found}, expected F32")]
    Dtype { name: String, found: String },
    #[error("tensor {name:?} element {index} is {value} (weights must be finite)")]
    NonFinite {
        name: String,
        index: usize,
        value: f32,
    },
    #[error(
        "no {METADATA_KEY:?} entry in the safetensors __metadata__ (the JSON with n, s, channels, normalisation)"
    )]
    MissingMetadata,
    #[error("metadata {METADATA_KEY:?}: invalid JSON: {0}")]
    MetadataJson(String),
    #[error("metadata field {field:?}: {detail}")]
    Metadata { field: String, detail: String },
}

impl ModelError {
    fn new(file: &str, problem: ModelProblem) -> Self {
        Self {
            file: file.to_string(),
            problem,
        }
    }
}

fn meta_err(field: impl Into<String>, detail: impl Into<String>) -> ModelProblem {
    ModelProblem::Metadata {
        field: field.into(),
        detail: detail.into(),
    }
}

/// Input normalisation: the network sees `(x - mean) / std` per input channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputNorm {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// Output scaling: the network's output `z` is `mean + std * z` in [`ModelMeta::force_unit`]
/// (or `scale * z` for the scale-only form).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum OutputScale {
    MeanStd { mean: Vec<f32>, std: Vec<f32> },
    Scale { scale: Vec<f32> },
}

impl OutputScale {
    /// `(offset, gain)` per output: `force = offset + gain * z`.
    pub fn offset_gain(&self) -> (Vec<f32>, Vec<f32>) {
        match self {
            OutputScale::MeanStd { mean, std } => (mean.clone(), std.clone()),
            OutputScale::Scale { scale } => (vec![0.0; scale.len()], scale.clone()),
        }
    }

    fn len_pair(&self) -> (usize, usize) {
        match self {
            OutputScale::MeanStd { mean, std } => (mean.len(), std.len()),
            OutputScale::Scale { scale } => (scale.len(), scale.len()),
        }
    }
}

/// The JSON stored under [`METADATA_KEY`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelMeta {
    /// [`FORMAT_VERSION`].
    pub format: u32,
    /// Window: frames of past input the network sees.
    pub n: usize,
    /// Horizon: the output is the force `s` frames after the window's last frame.
    pub s: usize,
    /// Frame rate the model was trained at (the pipeline's grid: 100 Hz).
    #[serde(default = "default_rate")]
    pub frame_rate_hz: f64,
    /// Input channel names in network order: `<site>_<acc|gyr>_<x|y|z>`, whole 6-channel blocks
    /// per IMU site in the dataset order (acc_x, acc_y, acc_z, gyr_x, gyr_y, gyr_z).
    pub inputs: Vec<String>,
    /// Output cell names in network order: `<left|right>_<heel|mid|toe|aux>`; any subset per
    /// foot that includes the toe.
    pub outputs: Vec<String>,
    pub input_norm: InputNorm,
    pub output_scale: OutputScale,
    /// Unit of the network's (scaled) outputs: `N`, `kgf` or `lbf`. Predictions are always
    /// returned in N.
    #[serde(default = "default_unit")]
    pub force_unit: String,
    /// Fingerprint of the training data, a u64 as 16 hex digits.
    pub data_fingerprint: String,
    /// Training configuration (free JSON object).
    #[serde(default = "empty_object")]
    pub training: serde_json::Value,
    /// Test metrics (free JSON object).
    #[serde(default = "empty_object")]
    pub metrics: serde_json::Value,
    /// Format 2: the network was trained on segment-frame IMU channels; these rotations take
    /// the wearer's sensors there (see [`crate::align`]). `None`: raw sensor axes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub align: Option<AlignMeta>,
    /// Format 2: the network's (scaled) outputs are the force of a wearer whose quiet-standing
    /// load is `reference_n`; the predictor scales them by `wearer_n / reference_n`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub load: Option<LoadMeta>,
}

/// The IMU calibration of a model (format 2): one sensor → segment rotation per IMU site.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlignMeta {
    /// One rotation per IMU site, input order, row-major: `v_segment = R · v_sensor`.
    pub rotations: Vec<crate::align::Rotation>,
    /// Where the rotations come from (e.g. `mean of 16 training trials`, `wearer calibration
    /// from s03/t01`).
    #[serde(default)]
    pub source: String,
    /// Per site: whether the swing's asymmetry decided the sign of the swing axis `x` (for
    /// every trial the rotation was estimated from). Only then can the predictor's mounting
    /// check ([`crate::mounting`]) tell a sensor strapped on back to front; a site whose sign
    /// came from the fixed rule of its axes (a foot IMU's nearly symmetric swing) is checked
    /// for gravity only. Absent (files written before the field): every site is judged by its
    /// swing too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub swing_known: Option<Vec<bool>>,
}

/// The load scaling of a model (format 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadMeta {
    /// Quiet-standing load (sum of the output cells) the outputs are scaled for, in
    /// `force_unit` (the training trials' mean).
    pub reference_n: f32,
    /// The wearer's quiet-standing load, same unit (equal to `reference_n` until
    /// [`Model::with_wearer_load`] sets it).
    pub wearer_n: f32,
    /// Where `wearer_n` comes from.
    #[serde(default)]
    pub source: String,
}

fn default_rate() -> f64 {
    exo_shared::dataset::FRAME_RATE_HZ
}
fn default_unit() -> String {
    "N".into()
}
fn empty_object() -> serde_json::Value {
    serde_json::Value::Object(Default::default())
}

/// A u64 as the 16 lowercase hex digits used in [`ModelMeta::data_fingerprint`].
pub fn fingerprint_hex(v: u64) -> String {
    format!("{v:016x}")
}

impl ModelMeta {
    /// The data fingerprint as a number (`0x` prefix accepted).
    pub fn fingerprint(&self) -> Option<u64> {
        let s = self.data_fingerprint.trim_start_matches("0x");
        if s.is_empty() || s.len() > 16 {
            return None;
        }
        u64::from_str_radix(s, 16).ok()
    }

    /// Input channel names for these IMU sites, in order.
    pub fn input_names(sites: &[String]) -> Vec<String> {
        sites
            .iter()
            .flat_map(|s| IMU_SUFFIXES.iter().map(move |c| format!("{s}_{c}")))
            .collect()
    }

    /// Output names (`left_heel`, …) for a force mask (bit `foot * MAX_CELLS + slot`), in slot
    /// order, left foot first.
    pub fn output_names(mask: u32) -> Vec<String> {
        let mut v = Vec::new();
        for foot in 0..FEET {
            for slot in 0..MAX_CELLS {
                if mask & (1 << (foot * MAX_CELLS + slot)) != 0 {
                    v.push(format!("{}_{}", side::NAMES[foot], cell::NAMES[slot]));
                }
            }
        }
        v
    }
}

/// Parses `left_toe` into (foot, slot).
pub fn parse_cell_name(name: &str) -> Option<(usize, usize)> {
    let (f, c) = name.split_once('_')?;
    let foot = side::NAMES.iter().position(|n| *n == f)?;
    let slot = cell::NAMES.iter().position(|n| *n == c)?;
    Some((foot, slot))
}

/// The LSTM layer, PyTorch layout (row-major, gate blocks i, f, g, o).
#[derive(Debug, Clone, PartialEq)]
pub struct LstmWeights {
    /// Input size I.
    pub input: usize,
    /// Hidden size H.
    pub hidden: usize,
    /// [4H, I].
    pub w_ih: Vec<f32>,
    /// [4H, H].
    pub w_hh: Vec<f32>,
    /// [4H].
    pub b_ih: Vec<f32>,
    /// [4H].
    pub b_hh: Vec<f32>,
}

/// One fully connected layer, PyTorch layout: `y = W x + b` with `W` [outputs, inputs].
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    pub inputs: usize,
    pub outputs: usize,
    /// [outputs, inputs], row-major.
    pub weight: Vec<f32>,
    /// [outputs].
    pub bias: Vec<f32>,
}

/// A validated model: weights, metadata and the derived channel/cell maps.
///
/// A model with an IMU calibration (`align`) folds it into what the predictor runs: for the
/// rotation `R` (block-diagonal over sites and acc/gyr triples), input mean `m` and std `s` of
/// the file, [`Model::lstm`] returns `W_ih · diag(1/s) · R` as the input weights and
/// [`Model::meta`] the input normalisation `mean = Rᵀ m`, `std = 1`, so that
/// `W_ih' (x - m') = W_ih ((R x - m) / s)` for raw sensor channels `x`: the streaming
/// predictor applies the rotation at no cost per frame. [`Model::save`] writes the file's own
/// weights and metadata.
#[derive(Debug, Clone)]
pub struct Model {
    /// As in the file.
    file_meta: ModelMeta,
    file_lstm: LstmWeights,
    /// What the predictor runs (equal to the file's without `align`).
    meta: ModelMeta,
    lstm: LstmWeights,
    fc: Vec<Dense>,
    /// (foot, slot) per output, network order.
    cells: Vec<(usize, usize)>,
    /// IMU site names in input order.
    sites: Vec<String>,
    /// Output offset and gain in N.
    out_offset: Vec<f32>,
    out_gain: Vec<f32>,
    id: u64,
}

/// Namespace for loading model files.
pub struct ModelFile;

impl ModelFile {
    /// Loads and validates a model file.
    pub fn load(path: impl AsRef<Path>) -> Result<Model, ModelError> {
        Model::load(path)
    }
}

/// FNV-1a 64 of the file's bytes: the model id ([`exo_shared::hash::fnv1a64`]).
pub use exo_shared::hash::fnv1a64;

const IN_MEMORY: &str = "<in-memory model>";

impl Model {
    /// Builds a model from its parts, validating everything [`ModelFile::load`] validates.
    /// Its [`Model::model_id`] is the hash of the bytes [`Model::save`] would write.
    pub fn new(meta: ModelMeta, lstm: LstmWeights, fc: Vec<Dense>) -> Result<Model, ModelError> {
        let mut m = Self::validate(meta, lstm, fc).map_err(|p| ModelError::new(IN_MEMORY, p))?;
        let bytes = m.to_bytes().map_err(|p| ModelError::new(IN_MEMORY, p))?;
        m.id = fnv1a64(&bytes);
        Ok(m)
    }

    /// Loads and validates a model file.
    pub fn load(path: impl AsRef<Path>) -> Result<Model, ModelError> {
        let path = path.as_ref();
        let file = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| ModelError::new(&file, ModelProblem::Io(e)))?;
        Self::from_bytes(&bytes).map_err(|p| ModelError::new(&file, p))
    }

    /// Parses and validates the bytes of a model file.
    pub fn from_bytes(bytes: &[u8]) -> Result<Model, ModelProblem> {
        let format = |e| ModelProblem::Format(describe_format_error(bytes, &e));
        let st = SafeTensors::deserialize(bytes).map_err(format)?;
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(format)?;
        let json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(METADATA_KEY))
            .ok_or(ModelProblem::MissingMetadata)?;
        let meta = parse_meta(json)?;

        let names: Vec<String> = st.names().into_iter().cloned().collect();
        for name in &names {
            let known =
                [W_IH, W_HH, B_IH, B_HH].contains(&name.as_str()) || fc_index(name).is_some();
            if !known {
                let detail = if name.starts_with("lstm.") {
                    "only one unidirectional LSTM layer without projection is supported (tensors lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)"
                } else {
                    "expected only lstm.{weight,bias}_{ih,hh}_l0 and fc.<index>.{weight,bias}"
                };
                return Err(ModelProblem::UnexpectedTensor {
                    name: name.clone(),
                    detail: detail.into(),
                });
            }
        }

        let (w_ih, s_ih) = read_f32(&st, W_IH)?;
        if s_ih.len() != 2 || s_ih[0] == 0 || s_ih[0] % 4 != 0 || s_ih[1] == 0 {
            return Err(ModelProblem::Shape {
                name: W_IH.into(),
                expected: "[4H, I] with H, I > 0".into(),
                found: s_ih,
            });
        }
        let hidden = s_ih[0] / 4;
        let input = s_ih[1];
        if hidden > MAX_HIDDEN {
            return Err(ModelProblem::Shape {
                name: W_IH.into(),
                expected: format!("[4H, I] with H <= {MAX_HIDDEN}"),
                found: s_ih,
            });
        }
        let w_hh = read_shaped(&st, W_HH, &[4 * hidden, hidden], "[4H, H]")?;
        let b_ih = read_shaped(&st, B_IH, &[4 * hidden], "[4H]")?;
        let b_hh = read_shaped(&st, B_HH, &[4 * hidden], "[4H]")?;

        // FC layers in numeric index order
        let mut idx: BTreeMap<u64, (bool, bool)> = BTreeMap::new();
        for name in &names {
            if let Some((j, is_weight)) = fc_index(name) {
                let e = idx.entry(j).or_default();
                if is_weight {
                    e.0 = true;
                } else {
                    e.1 = true;
                }
            }
        }
        if idx.is_empty() {
            return Err(ModelProblem::MissingTensor {
                name: "fc.0.weight".into(),
                hint: " (at least one fully connected layer fc.<index>.weight/bias is needed)"
                    .into(),
            });
        }
        let mut fc = Vec::with_capacity(idx.len());
        let mut prev = hidden;
        for (&j, &(has_w, has_b)) in &idx {
            let wn = format!("fc.{j}.weight");
            let bn = format!("fc.{j}.bias");
            if !has_w || !has_b {
                return Err(ModelProblem::MissingTensor {
                    name: if has_w { bn } else { wn },
                    hint: format!(" (layer fc.{j} needs both weight and bias)"),
                });
            }
            let (weight, ws) = read_f32(&st, &wn)?;
            if ws.len() != 2 || ws[1] != prev || ws[0] == 0 {
                let what = if fc.is_empty() {
                    "the LSTM hidden size".to_string()
                } else {
                    "the previous layer's outputs".to_string()
                };
                return Err(ModelProblem::Shape {
                    name: wn,
                    expected: format!("[out, {prev}] ({prev} = {what})"),
                    found: ws,
                });
            }
            let bias = read_shaped(&st, &bn, &[ws[0]], &format!("[{}] (rows of {wn})", ws[0]))?;
            fc.push(Dense {
                inputs: ws[1],
                outputs: ws[0],
                weight,
                bias,
            });
            prev = ws[0];
        }
        let lstm = LstmWeights {
            input,
            hidden,
            w_ih,
            w_hh,
            b_ih,
            b_hh,
        };
        let mut m = Self::validate(meta, lstm, fc)?;
        m.id = fnv1a64(bytes);
        Ok(m)
    }

    /// Checks a model's weights and metadata, section by section (weights, header, inputs,
    /// outputs, output scale, records, wearer load, IMU alignment), and builds the runnable
    /// model. The first problem found is the error.
    fn validate(meta: ModelMeta, lstm: LstmWeights, fc: Vec<Dense>) -> Result<Model, ModelProblem> {
        let n_out = check_weights(&lstm, &fc)?;
        check_header(&meta)?;
        let sites = check_inputs(&meta, lstm.input)?;
        let cells = check_outputs(&meta, n_out, fc.len())?;
        let (unit_factor, offset, gain) = output_scale(&meta, n_out)?;
        check_records(&meta)?;
        let load_factor = load_factor(&meta)?;
        let out_offset = offset
            .iter()
            .map(|o| o * unit_factor * load_factor)
            .collect();
        let out_gain = gain.iter().map(|g| g * unit_factor * load_factor).collect();
        let (run_meta, run_lstm) = run_form(&meta, &lstm, &sites)?;
        Ok(Model {
            file_meta: meta,
            file_lstm: lstm,
            meta: run_meta,
            lstm: run_lstm,
            fc,
            cells,
            sites,
            out_offset,
            out_gain,
            id: 0,
        })
    }

    /// This model with the IMU calibration `rotations` (one per site, e.g. a wearer's, from
    /// [`crate::align::estimate`]; `swing_known`: whether each site's swing decided its axis
    /// sign, [`AlignMeta::swing_known`]) in place of its own. The model id changes with it.
    pub fn with_calibration(
        &self,
        rotations: Vec<crate::align::Rotation>,
        swing_known: Option<Vec<bool>>,
        source: &str,
    ) -> Result<Model, ModelError> {
        let mut meta = self.file_meta.clone();
        meta.format = meta.format.max(2);
        meta.align = Some(AlignMeta {
            rotations,
            source: source.to_string(),
            swing_known,
        });
        Model::new(meta, self.file_lstm.clone(), self.fc.clone())
    }

    /// This model scaled for a wearer whose quiet-standing load is `wearer_n` (in the model's
    /// `force_unit`). A model without `load` metadata (format 1) gets `reference_n` from its
    /// output means' sum (its training data's mean force, a rough stand-in for the load).
    pub fn with_wearer_load(&self, wearer_n: f32, source: &str) -> Result<Model, ModelError> {
        let mut meta = self.file_meta.clone();
        meta.format = meta.format.max(2);
        let reference_n = match &meta.load {
            Some(l) => l.reference_n,
            None => self.file_meta.output_scale.offset_gain().0.iter().sum(),
        };
        meta.load = Some(LoadMeta {
            reference_n,
            wearer_n,
            source: source.to_string(),
        });
        Model::new(meta, self.file_lstm.clone(), self.fc.clone())
    }

    /// The metadata as stored in the file (the input normalisation before any calibration is
    /// folded in).
    pub fn file_meta(&self) -> &ModelMeta {
        &self.file_meta
    }

    /// The LSTM weights as stored in the file (before any calibration is folded in): what the
    /// network was trained as, for training on from it (`exo-train --init`).
    pub fn file_lstm(&self) -> &LstmWeights {
        &self.file_lstm
    }

    /// The bytes of the model file.
    pub fn to_bytes(&self) -> Result<Vec<u8>, ModelProblem> {
        let json = serde_json::to_string(&self.file_meta)
            .map_err(|e| ModelProblem::MetadataJson(e.to_string()))?;
        let lstm = &self.file_lstm;
        let mut tensors: Vec<(String, Vec<u8>, Vec<usize>)> = vec![
            (
                W_IH.into(),
                le_bytes(&lstm.w_ih),
                vec![4 * lstm.hidden, lstm.input],
            ),
            (
                W_HH.into(),
                le_bytes(&lstm.w_hh),
                vec![4 * lstm.hidden, lstm.hidden],
            ),
            (B_IH.into(), le_bytes(&lstm.b_ih), vec![4 * lstm.hidden]),
            (B_HH.into(), le_bytes(&lstm.b_hh), vec![4 * lstm.hidden]),
        ];
        for (j, d) in self.fc.iter().enumerate() {
            tensors.push((
                format!("fc.{}.weight", 2 * j),
                le_bytes(&d.weight),
                vec![d.outputs, d.inputs],
            ));
            tensors.push((
                format!("fc.{}.bias", 2 * j),
                le_bytes(&d.bias),
                vec![d.outputs],
            ));
        }
        let views = tensors
            .iter()
            .map(|(name, data, shape)| {
                TensorView::new(Dtype::F32, shape.clone(), data)
                    .map(|v| (name.clone(), v))
                    .map_err(|e| ModelProblem::Format(format!("{name}: {e:?}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let md: HashMap<String, String> = [(METADATA_KEY.to_string(), json)].into();
        safetensors::serialize(views, &Some(md)).map_err(|e| ModelProblem::Format(format!("{e:?}")))
    }

    /// Writes the model file (atomically: a temporary file renamed over `path`). Returns the
    /// model id of the written bytes.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<u64, ModelError> {
        let path = path.as_ref();
        let file = path.display().to_string();
        let bytes = self.to_bytes().map_err(|p| ModelError::new(&file, p))?;
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".tmp");
        let tmp = std::path::PathBuf::from(tmp);
        let io = |e| ModelError::new(&file, ModelProblem::Io(e));
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        std::fs::write(&tmp, &bytes).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)?;
        Ok(fnv1a64(&bytes))
    }

    /// FNV-1a 64 of the file bytes (of the bytes [`Model::save`] writes for a model built with
    /// [`Model::new`]).
    pub fn model_id(&self) -> u64 {
        self.id
    }

    pub fn meta(&self) -> &ModelMeta {
        &self.meta
    }
    pub fn lstm(&self) -> &LstmWeights {
        &self.lstm
    }
    pub fn fc(&self) -> &[Dense] {
        &self.fc
    }
    /// Window n, frames.
    pub fn window(&self) -> usize {
        self.meta.n
    }
    /// Horizon s, frames.
    pub fn horizon(&self) -> usize {
        self.meta.s
    }
    /// Number of input channels I (6 per IMU site).
    pub fn n_inputs(&self) -> usize {
        self.lstm.input
    }
    /// Number of outputs (2k for k cells per foot).
    pub fn n_outputs(&self) -> usize {
        self.cells.len()
    }
    /// IMU site names in input order (input `6 * i + c` is channel `c` of site `i`).
    pub fn sites(&self) -> &[String] {
        &self.sites
    }
    /// (foot, slot) of each output, network order.
    pub fn output_cells(&self) -> &[(usize, usize)] {
        &self.cells
    }
    /// Bit `foot * MAX_CELLS + slot` per output cell (`Prediction::force_mask`).
    pub fn force_mask(&self) -> u32 {
        self.cells
            .iter()
            .fold(0, |m, &(f, s)| m | (1 << (f * MAX_CELLS + s)))
    }
    /// Output offset and gain in N: `force_N = offset + gain * z`.
    pub fn output_affine(&self) -> (&[f32], &[f32]) {
        (&self.out_offset, &self.out_gain)
    }

    /// Copies the input channels of one frame (`Frame::imu`, sites in model order) into `out`
    /// (length [`Model::n_inputs`]). No allocation.
    pub fn gather_input(&self, imu: &[[f32; IMU_CHANNELS]; MAX_IMUS], out: &mut [f32]) {
        for (i, site) in imu.iter().take(self.sites.len()).enumerate() {
            let dst = &mut out[i * IMU_CHANNELS..(i + 1) * IMU_CHANNELS];
            dst.copy_from_slice(site);
        }
    }

    /// Spreads the outputs (network order, N) into `force[foot][slot]`; other slots are zeroed.
    /// No allocation.
    pub fn scatter_output(&self, outputs: &[f32], force: &mut [[f32; MAX_CELLS]; FEET]) {
        *force = [[0.0; MAX_CELLS]; FEET];
        for (&(f, s), &v) in self.cells.iter().zip(outputs) {
            force[f][s] = v;
        }
    }
}

impl fmt::Display for Model {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let layers: Vec<String> = self.fc.iter().map(|d| d.outputs.to_string()).collect();
        write!(
            f,
            "LSTM({} -> {}) + FC({}), n = {}, s = {}, sites {:?}, outputs {:?}, id {:016x}",
            self.lstm.input,
            self.lstm.hidden,
            layers.join(" -> "),
            self.meta.n,
            self.meta.s,
            self.sites,
            self.meta.outputs,
            self.id
        )
    }
}

fn parse_meta(json: &str) -> Result<ModelMeta, ModelProblem> {
    let v: serde_json::Value =
        serde_json::from_str(json).map_err(|e| ModelProblem::MetadataJson(e.to_string()))?;
    match v.get("format").and_then(|f| f.as_u64()) {
        Some(f) if (OLDEST_FORMAT_VERSION as u64..=FORMAT_VERSION as u64).contains(&f) => {}
        Some(f) => {
            return Err(meta_err(
                "format",
                format!(
                    "version {f} is not supported (this build reads {OLDEST_FORMAT_VERSION} to {FORMAT_VERSION})"
                ),
            ));
        }
        None => {
            return Err(meta_err(
                "format",
                format!("missing, expected {FORMAT_VERSION}"),
            ));
        }
    }
    // The path names the field of a wrong type or value (serde_json alone does not).
    serde_path_to_error::deserialize(v).map_err(|e| {
        let field = e.path().to_string();
        let detail = e.into_inner().to_string();
        if field == "." {
            ModelProblem::MetadataJson(detail)
        } else {
            meta_err(field, detail)
        }
    })
}

/// What is wrong with bytes that are not a safetensors file, with the byte offsets involved
/// (safetensors' own errors name neither the bytes nor the tensor).
fn describe_format_error(bytes: &[u8], e: &safetensors::SafeTensorError) -> String {
    use safetensors::SafeTensorError as E;
    use safetensors::tensor::TensorInfo;
    let len = bytes.len();
    let n = bytes
        .get(..8)
        .map_or(0, |b| u64::from_le_bytes(b.try_into().unwrap_or_default()));
    let stop = 8u128 + u128::from(n);
    let header = usize::try_from(stop)
        .ok()
        .and_then(|stop| bytes.get(8..stop))
        .and_then(|h| std::str::from_utf8(h).ok());
    // The header's tensor entries, as far as they parse.
    let entries = || -> Vec<(String, Result<TensorInfo, String>)> {
        let Some(Ok(serde_json::Value::Object(map))) = header.map(serde_json::from_str) else {
            return Vec::new();
        };
        map.into_iter()
            .filter(|(k, _)| k != "__metadata__")
            .map(|(k, v)| (k, serde_json::from_value(v).map_err(|e| e.to_string())))
            .collect()
    };
    match e {
        E::HeaderTooSmall => {
            format!("the file is {len} bytes, too short for the header length at bytes 0..8")
        }
        E::HeaderTooLarge | E::InvalidHeaderLength => format!(
            "bytes 0..8 give a JSON header of {n} bytes, ending at byte {stop}, but the file is {len} bytes"
        ),
        E::InvalidHeader => {
            let h = &bytes[8.min(len)..usize::try_from(stop).unwrap_or(len).min(len)];
            let at = std::str::from_utf8(h).err().map_or(0, |u| u.valid_up_to());
            format!(
                "the JSON header (bytes 8..{stop}) is not UTF-8 at byte {}",
                8 + at
            )
        }
        E::InvalidHeaderStart | E::InvalidHeaderDeserialization => {
            let h = header.unwrap_or("");
            match serde_json::from_str::<serde_json::Value>(h) {
                Err(j) => {
                    let line_start: usize = h
                        .split_inclusive('\n')
                        .take(j.line().saturating_sub(1))
                        .map(str::len)
                        .sum();
                    format!(
                        "the JSON header (bytes 8..{stop}) is not valid JSON at byte {}: {j}",
                        8 + line_start + j.column().saturating_sub(1)
                    )
                }
                Ok(_) => match entries()
                    .into_iter()
                    .find_map(|(k, r)| r.err().map(|e| (k, e)))
                {
                    Some((name, why)) => {
                        format!("the JSON header (bytes 8..{stop}): tensor {name:?}: {why}")
                    }
                    None => format!(
                        "the JSON header (bytes 8..{stop}) is not a safetensors header (an object of tensors with dtype, shape and data_offsets, and a __metadata__ map of strings)"
                    ),
                },
            }
        }
        E::MetadataIncompleteBuffer => {
            let end = entries()
                .iter()
                .filter_map(|(_, r)| r.as_ref().ok().map(|i| i.data_offsets.1))
                .max()
                .unwrap_or(0);
            format!(
                "the header's tensors end at byte {} (data section from byte {stop}), but the file is {len} bytes",
                stop + end as u128
            )
        }
        E::InvalidOffset(name) => format!(
            "tensor {name:?}: its data_offsets do not continue where the previous tensor ends (data section: bytes {stop}..{len})"
        ),
        E::TensorInvalidInfo | E::ValidationOverflow => {
            let bad = entries().into_iter().find_map(|(k, r)| {
                let i = r.ok()?;
                let want = i
                    .shape
                    .iter()
                    .try_fold(i.dtype.size(), |a, &d| a.checked_mul(d));
                (want != i.data_offsets.1.checked_sub(i.data_offsets.0)).then_some((k, i))
            });
            match bad {
                Some((name, i)) => format!(
                    "tensor {name:?}: shape {:?} of {:?} does not fill its data_offsets {}..{} (bytes {}..{} of the file)",
                    i.shape,
                    i.dtype,
                    i.data_offsets.0,
                    i.data_offsets.1,
                    stop + i.data_offsets.0 as u128,
                    stop + i.data_offsets.1 as u128
                ),
                None => format!("{e:?} (header bytes 8..{stop}, file {len} bytes)"),
            }
        }
        other => format!("{other:?} (header bytes 8..{stop}, file {len} bytes)"),
    }
}

/// The weights: shapes (for in-memory models) and finiteness; the number of outputs.
fn check_weights(lstm: &LstmWeights, fc: &[Dense]) -> Result<usize, ModelProblem> {
    let h = lstm.hidden;
    let shape_err = |name: &str, expected: String, found: Vec<usize>| ModelProblem::Shape {
        name: name.into(),
        expected,
        found,
    };
    if h == 0 || lstm.input == 0 || h > MAX_HIDDEN {
        return Err(shape_err(
            W_IH,
            format!("[4H, I] with 0 < H <= {MAX_HIDDEN}, I > 0"),
            vec![4 * h, lstm.input],
        ));
    }
    for (name, v, want) in [
        (W_IH, &lstm.w_ih, 4 * h * lstm.input),
        (W_HH, &lstm.w_hh, 4 * h * h),
        (B_IH, &lstm.b_ih, 4 * h),
        (B_HH, &lstm.b_hh, 4 * h),
    ] {
        if v.len() != want {
            return Err(shape_err(name, format!("{want} elements"), vec![v.len()]));
        }
        check_finite(name, v)?;
    }
    if fc.is_empty() {
        return Err(ModelProblem::MissingTensor {
            name: "fc.0.weight".into(),
            hint: " (at least one fully connected layer is needed)".into(),
        });
    }
    let mut prev = h;
    for (j, d) in fc.iter().enumerate() {
        let wn = format!("fc.{}.weight", 2 * j);
        let bn = format!("fc.{}.bias", 2 * j);
        if d.inputs != prev || d.outputs == 0 || d.weight.len() != d.inputs * d.outputs {
            return Err(shape_err(
                &wn,
                format!("[out, {prev}]"),
                vec![d.outputs, d.inputs],
            ));
        }
        if d.bias.len() != d.outputs {
            return Err(shape_err(
                &bn,
                format!("[{}]", d.outputs),
                vec![d.bias.len()],
            ));
        }
        check_finite(&wn, &d.weight)?;
        check_finite(&bn, &d.bias)?;
        prev = d.outputs;
    }
    Ok(prev)
}

/// The format version, the window (n, s) and the frame rate.
fn check_header(meta: &ModelMeta) -> Result<(), ModelProblem> {
    if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&meta.format) {
        return Err(meta_err(
            "format",
            format!(
                "version {} is not supported (this build reads {OLDEST_FORMAT_VERSION} to {FORMAT_VERSION})",
                meta.format
            ),
        ));
    }
    if meta.format < 2 && (meta.align.is_some() || meta.load.is_some()) {
        return Err(meta_err(
            if meta.align.is_some() {
                "align"
            } else {
                "load"
            },
            format!("needs format 2 or later, the file says {}", meta.format),
        ));
    }
    if meta.n == 0 || meta.n > MAX_WINDOW {
        return Err(meta_err(
            "n",
            format!("{} frames, expected 1..={MAX_WINDOW}", meta.n),
        ));
    }
    if meta.s > MAX_WINDOW {
        return Err(meta_err(
            "s",
            format!("{} frames, expected 0..={MAX_WINDOW}", meta.s),
        ));
    }
    if !(meta.frame_rate_hz.is_finite() && meta.frame_rate_hz > 0.0) {
        return Err(meta_err(
            "frame_rate_hz",
            format!("{}, expected > 0", meta.frame_rate_hz),
        ));
    }
    Ok(())
}

/// The input channels (one per LSTM input, named by IMU site) and their normalisation; the
/// sites.
fn check_inputs(meta: &ModelMeta, inputs: usize) -> Result<Vec<String>, ModelProblem> {
    if meta.inputs.len() != inputs {
        return Err(meta_err(
            "inputs",
            format!(
                "{} channel names, but {W_IH} takes I = {} inputs",
                meta.inputs.len(),
                inputs
            ),
        ));
    }
    let sites = parse_sites(&meta.inputs)?;
    if meta.input_norm.mean.len() != inputs {
        return Err(meta_err(
            "input_norm.mean",
            format!(
                "{} values, expected {} (one per input)",
                meta.input_norm.mean.len(),
                inputs
            ),
        ));
    }
    if meta.input_norm.std.len() != inputs {
        return Err(meta_err(
            "input_norm.std",
            format!(
                "{} values, expected {} (one per input)",
                meta.input_norm.std.len(),
                inputs
            ),
        ));
    }
    for (i, (&m, &s)) in meta
        .input_norm
        .mean
        .iter()
        .zip(&meta.input_norm.std)
        .enumerate()
    {
        if !m.is_finite() {
            return Err(meta_err(
                format!("input_norm.mean[{i}]"),
                format!("{m}, expected a finite number"),
            ));
        }
        if !(s.is_finite() && s > 0.0) {
            return Err(meta_err(
                format!("input_norm.std[{i}]"),
                format!("{s}, expected a finite number > 0"),
            ));
        }
    }
    Ok(sites)
}

/// The output cells (one per row of the last layer, each foot with its toe); (foot, slot) of
/// each.
fn check_outputs(
    meta: &ModelMeta,
    n_out: usize,
    layers: usize,
) -> Result<Vec<(usize, usize)>, ModelProblem> {
    if meta.outputs.len() != n_out {
        return Err(meta_err(
            "outputs",
            format!(
                "{} cell names, but the last layer fc.{}.weight has {n_out} rows",
                meta.outputs.len(),
                2 * (layers - 1)
            ),
        ));
    }
    let mut cells = Vec::with_capacity(n_out);
    let mut mask = 0u32;
    for (i, name) in meta.outputs.iter().enumerate() {
        let (foot, slot) = parse_cell_name(name).ok_or_else(|| {
            meta_err(
                format!("outputs[{i}]"),
                format!("{name:?}, expected <left|right>_<heel|mid|toe|aux>"),
            )
        })?;
        let bit = 1 << (foot * MAX_CELLS + slot);
        if mask & bit != 0 {
            return Err(meta_err(
                format!("outputs[{i}]"),
                format!("{name:?} appears twice"),
            ));
        }
        mask |= bit;
        cells.push((foot, slot));
    }
    for foot in 0..FEET {
        let foot_bits = ((1u32 << MAX_CELLS) - 1) << (foot * MAX_CELLS);
        if mask & foot_bits != 0 && mask & (1 << (foot * MAX_CELLS + cell::TOE)) == 0 {
            return Err(meta_err(
                "outputs",
                format!(
                    "the {} foot has cells but no {}_toe: a foot's cells must include the toe",
                    side::NAMES[foot],
                    side::NAMES[foot]
                ),
            ));
        }
    }
    Ok(cells)
}

/// The force unit and the output scale: (unit → N, offset, gain).
fn output_scale(meta: &ModelMeta, n_out: usize) -> Result<(f32, Vec<f32>, Vec<f32>), ModelProblem> {
    let unit_factor = match meta.force_unit.as_str() {
        "N" => 1.0f32,
        "kgf" => 9.80665,
        "lbf" => 4.448_222,
        other => {
            return Err(meta_err(
                "force_unit",
                format!("{other:?}, expected \"N\", \"kgf\" or \"lbf\""),
            ));
        }
    };
    let (offset, gain) = meta.output_scale.offset_gain();
    let (lo, lg) = meta.output_scale.len_pair();
    let field = match meta.output_scale {
        OutputScale::MeanStd { .. } => ("output_scale.mean", "output_scale.std"),
        OutputScale::Scale { .. } => ("output_scale.scale", "output_scale.scale"),
    };
    if lo != n_out {
        return Err(meta_err(
            field.0,
            format!("{lo} values, expected {n_out} (one per output)"),
        ));
    }
    if lg != n_out {
        return Err(meta_err(
            field.1,
            format!("{lg} values, expected {n_out} (one per output)"),
        ));
    }
    for i in 0..n_out {
        if !offset[i].is_finite() {
            return Err(meta_err(
                format!("{}[{i}]", field.0),
                format!("{}, expected a finite number", offset[i]),
            ));
        }
        if !(gain[i].is_finite() && gain[i] != 0.0) {
            return Err(meta_err(
                format!("{}[{i}]", field.1),
                format!("{}, expected a finite non-zero number", gain[i]),
            ));
        }
    }
    Ok((unit_factor, offset, gain))
}

/// The training-data fingerprint and the `training` / `metrics` records.
fn check_records(meta: &ModelMeta) -> Result<(), ModelProblem> {
    if meta.fingerprint().is_none() {
        return Err(meta_err(
            "data_fingerprint",
            format!(
                "{:?}, expected a u64 as up to 16 hex digits",
                meta.data_fingerprint
            ),
        ));
    }
    for (field, v) in [("training", &meta.training), ("metrics", &meta.metrics)] {
        if !v.is_object() {
            return Err(meta_err(field, "expected a JSON object"));
        }
    }
    Ok(())
}

/// The wearer's load relative to the training data's (1 without a `load` section).
fn load_factor(meta: &ModelMeta) -> Result<f32, ModelProblem> {
    let mut load_factor = 1.0f32;
    if let Some(l) = &meta.load {
        for (field, v) in [
            ("load.reference_n", l.reference_n),
            ("load.wearer_n", l.wearer_n),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(meta_err(
                    field,
                    format!("{v}, expected a finite number > 0"),
                ));
            }
        }
        load_factor = l.wearer_n / l.reference_n;
    }
    Ok(load_factor)
}

/// The metadata and LSTM the predictor runs: the file's, with an IMU alignment folded into the
/// input weights.
fn run_form(
    meta: &ModelMeta,
    lstm: &LstmWeights,
    sites: &[String],
) -> Result<(ModelMeta, LstmWeights), ModelProblem> {
    Ok(match &meta.align {
        None => (meta.clone(), lstm.clone()),
        Some(a) => {
            if a.rotations.len() != sites.len() {
                return Err(meta_err(
                    "align.rotations",
                    format!(
                        "{} rotations, expected {} (one per IMU site)",
                        a.rotations.len(),
                        sites.len()
                    ),
                ));
            }
            if let Some(k) = &a.swing_known
                && k.len() != sites.len()
            {
                return Err(meta_err(
                    "align.swing_known",
                    format!(
                        "{} entries, expected {} (one per IMU site)",
                        k.len(),
                        sites.len()
                    ),
                ));
            }
            for (i, r) in a.rotations.iter().enumerate() {
                if !crate::align::is_rotation(r, 1e-3) {
                    return Err(meta_err(
                        format!("align.rotations[{i}]"),
                        format!("{r:?} is not a rotation matrix (orthonormal, determinant +1)"),
                    ));
                }
            }
            fold_rotation(meta, lstm, &a.rotations)
        }
    })
}

/// Input names must be whole IMU blocks `<site>_acc_x .. <site>_gyr_z` in order.
fn parse_sites(inputs: &[String]) -> Result<Vec<String>, ModelProblem> {
    if !inputs.len().is_multiple_of(IMU_CHANNELS) || inputs.is_empty() {
        return Err(meta_err(
            "inputs",
            format!(
                "{} names, expected a multiple of {IMU_CHANNELS} (whole IMU sites)",
                inputs.len()
            ),
        ));
    }
    let n_sites = inputs.len() / IMU_CHANNELS;
    if n_sites > MAX_IMUS {
        return Err(meta_err(
            "inputs",
            format!("{n_sites} IMU sites, at most {MAX_IMUS} are supported"),
        ));
    }
    let mut sites: Vec<String> = Vec::with_capacity(n_sites);
    for i in 0..n_sites {
        let first = &inputs[i * IMU_CHANNELS];
        let site = first.strip_suffix("_acc_x").ok_or_else(|| {
            meta_err(
                format!("inputs[{}]", i * IMU_CHANNELS),
                format!("{first:?}, expected <site>_acc_x"),
            )
        })?;
        if site.is_empty() || sites.iter().any(|s| s == site) {
            return Err(meta_err(
                format!("inputs[{}]", i * IMU_CHANNELS),
                format!("{first:?}: IMU site names must be non-empty and unique"),
            ));
        }
        for (k, suffix) in IMU_SUFFIXES.iter().enumerate() {
            let want = format!("{site}_{suffix}");
            let got = &inputs[i * IMU_CHANNELS + k];
            if *got != want {
                return Err(meta_err(
                    format!("inputs[{}]", i * IMU_CHANNELS + k),
                    format!(
                        "{got:?}, expected {want:?} (channels come as acc_x, acc_y, acc_z, gyr_x, gyr_y, gyr_z)"
                    ),
                ));
            }
        }
        sites.push(site.to_string());
    }
    Ok(sites)
}

/// `fc.<j>.weight` → (j, true), `fc.<j>.bias` → (j, false).
fn fc_index(name: &str) -> Option<(u64, bool)> {
    let rest = name.strip_prefix("fc.")?;
    let (j, kind) = rest.split_once('.')?;
    if j.is_empty() || !j.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let j: u64 = j.parse().ok()?;
    match kind {
        "weight" => Some((j, true)),
        "bias" => Some((j, false)),
        _ => None,
    }
}

fn read_f32(st: &SafeTensors<'_>, name: &str) -> Result<(Vec<f32>, Vec<usize>), ModelProblem> {
    let t = st.tensor(name).map_err(|_| ModelProblem::MissingTensor {
        name: name.into(),
        hint: String::new(),
    })?;
    if t.dtype() != Dtype::F32 {
        return Err(ModelProblem::Dtype {
            name: name.into(),
            found: format!("{:?}", t.dtype()),
        });
    }
    let data: Vec<f32> = t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    check_finite(name, &data)?;
    Ok((data, t.shape().to_vec()))
}

fn read_shaped(
    st: &SafeTensors<'_>,
    name: &str,
    shape: &[usize],
    what: &str,
) -> Result<Vec<f32>, ModelProblem> {
    let (data, found) = read_f32(st, name)?;
    if found != shape {
        return Err(ModelProblem::Shape {
            name: name.into(),
            expected: format!("{shape:?} = {what}"),
            found,
        });
    }
    Ok(data)
}

/// The metadata and LSTM weights the predictor runs for a calibrated model (see [`Model`]).
fn fold_rotation(
    meta: &ModelMeta,
    lstm: &LstmWeights,
    rotations: &[crate::align::Rotation],
) -> (ModelMeta, LstmWeights) {
    let ni = lstm.input;
    let g = 4 * lstm.hidden;
    let (m, s) = (&meta.input_norm.mean, &meta.input_norm.std);
    // R as a block-diagonal [I][I]: input channel c = 6 * site + 3 * block + axis
    let r_at = |out: usize, inp: usize| -> f32 {
        if out / 3 != inp / 3 {
            return 0.0;
        }
        rotations[out / 6][out % 3][inp % 3]
    };
    let mut w = vec![0f32; g * ni];
    for row in 0..g {
        for j in 0..ni {
            let base = (j / 3) * 3;
            // in f64, rounded once: the folded weight is as close to W diag(1/s) R as f32 allows
            w[row * ni + j] = (base..base + 3)
                .map(|k| lstm.w_ih[row * ni + k] as f64 / s[k] as f64 * r_at(k, j) as f64)
                .sum::<f64>() as f32;
        }
    }
    let mean = (0..ni)
        .map(|j| {
            let base = (j / 3) * 3;
            (base..base + 3)
                .map(|k| r_at(k, j) as f64 * m[k] as f64)
                .sum::<f64>() as f32
        })
        .collect();
    let mut run_meta = meta.clone();
    run_meta.input_norm = InputNorm {
        mean,
        std: vec![1.0; ni],
    };
    let run_lstm = LstmWeights {
        w_ih: w,
        ..lstm.clone()
    };
    (run_meta, run_lstm)
}

fn check_finite(name: &str, v: &[f32]) -> Result<(), ModelProblem> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(ModelProblem::NonFinite {
            name: name.into(),
            index,
            value: v[index],
        }),
        None => Ok(()),
    }
}

fn le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Helpers to build models in tests and benchmarks.
pub mod testing {
    use super::*;

    /// A small deterministic pseudo-random generator (xorshift64*), so tests need no `rand`.
    pub struct Lcg(pub u64);
    impl Lcg {
        /// Uniform in [-a, a).
        pub fn uniform(&mut self, a: f32) -> f32 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            let r = self.0.wrapping_mul(0x2545_f491_4f6c_dd1d);
            let u = (r >> 40) as f32 / (1u64 << 24) as f32; // [0, 1)
            (2.0 * u - 1.0) * a
        }
        pub fn vec(&mut self, len: usize, a: f32) -> Vec<f32> {
            (0..len).map(|_| self.uniform(a)).collect()
        }
    }

    /// Metadata for `sites` IMU sites and the paper's 6 outputs (heel, mid, toe per foot).
    pub fn meta(n: usize, s: usize, n_sites: usize) -> ModelMeta {
        let sites: Vec<String> = ["shank_left", "shank_right", "thigh_left", "thigh_right"]
            [..n_sites]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let inputs = ModelMeta::input_names(&sites);
        let mask = 0b0111 | (0b0111 << MAX_CELLS);
        let outputs = ModelMeta::output_names(mask);
        let ni = inputs.len();
        let no = outputs.len();
        ModelMeta {
            format: FORMAT_VERSION,
            n,
            s,
            frame_rate_hz: 100.0,
            inputs,
            outputs,
            input_norm: InputNorm {
                mean: (0..ni).map(|i| 0.1 * i as f32).collect(),
                std: (0..ni).map(|i| 1.0 + 0.05 * i as f32).collect(),
            },
            output_scale: OutputScale::MeanStd {
                mean: vec![200.0; no],
                std: vec![150.0; no],
            },
            force_unit: "N".into(),
            data_fingerprint: fingerprint_hex(0x1234_5678_9abc_def0),
            training: empty_object(),
            metrics: empty_object(),
            align: None,
            load: None,
        }
    }

    /// A random model: LSTM(6 * n_sites → hidden) + FC(hidden → fc[0] → … → 6).
    pub fn random_model(
        n: usize,
        s: usize,
        n_sites: usize,
        hidden: usize,
        fc: &[usize],
        seed: u64,
    ) -> Model {
        let meta = meta(n, s, n_sites);
        let mut rng = Lcg(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
        let i = meta.inputs.len();
        let a = 1.0 / (hidden as f32).sqrt();
        let lstm = LstmWeights {
            input: i,
            hidden,
            w_ih: rng.vec(4 * hidden * i, a),
            w_hh: rng.vec(4 * hidden * hidden, a),
            b_ih: rng.vec(4 * hidden, a),
            b_hh: rng.vec(4 * hidden, a),
        };
        let mut dims = vec![hidden];
        dims.extend_from_slice(fc);
        dims.push(meta.outputs.len());
        let layers = dims
            .windows(2)
            .map(|w| {
                let a = 1.0 / (w[0] as f32).sqrt();
                Dense {
                    inputs: w[0],
                    outputs: w[1],
                    weight: rng.vec(w[0] * w[1], a),
                    bias: rng.vec(w[1], a),
                }
            })
            .collect();
        Model::new(meta, lstm, layers).expect("random model is valid")
    }
}

#[cfg(test)]
mod tests {
    use super::testing::*;
    use super::*;

    /// A path `name` in a scratch directory of the test kit (kept while the guard lives).
    fn tmp(name: &str) -> (exo_testkit::TempDir, std::path::PathBuf) {
        let d = exo_testkit::temp_dir("model");
        let p = d.join(name);
        (d, p)
    }

    /// Rewrites a model file with `edit` applied to its tensors and metadata JSON.
    fn rewrite(
        m: &Model,
        edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, &mut serde_json::Value),
    ) -> Vec<u8> {
        let bytes = m.to_bytes().unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let mut ts: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = st
            .tensors()
            .into_iter()
            .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
            .collect();
        let mut meta = serde_json::to_value(m.file_meta()).unwrap();
        edit(&mut ts, &mut meta);
        let views: Vec<(String, TensorView<'_>)> = ts
            .iter()
            .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        let md: HashMap<String, String> = [(METADATA_KEY.to_string(), meta.to_string())].into();
        safetensors::serialize(views, &Some(md)).unwrap()
    }

    fn load_err(bytes: &[u8], name: &str) -> String {
        let (_dir, p) = tmp(name);
        std::fs::write(&p, bytes).unwrap();
        let e = ModelFile::load(&p).unwrap_err().to_string();
        assert!(
            e.contains(&p.display().to_string()),
            "error names the file: {e}"
        );
        e
    }

    #[test]
    fn save_load_roundtrip_and_id() {
        let m = random_model(20, 20, 2, 32, &[16], 7);
        let (_dir, p) = tmp("roundtrip.safetensors");
        let id = m.save(&p).unwrap();
        assert_eq!(id, m.model_id());
        let back = ModelFile::load(&p).unwrap();
        assert_eq!(back.model_id(), m.model_id());
        assert_eq!(back.model_id(), fnv1a64(&std::fs::read(&p).unwrap()));
        assert_eq!(back.lstm(), m.lstm());
        assert_eq!(back.fc(), m.fc());
        assert_eq!(back.meta(), m.meta());
        assert_eq!(back.sites(), ["shank_left", "shank_right"]);
        assert_eq!(back.n_outputs(), 6);
        assert_eq!(back.force_mask(), 0b0111_0111);
        let other = random_model(20, 20, 2, 32, &[16], 8);
        assert_ne!(other.model_id(), m.model_id());
    }

    #[test]
    fn fc_layers_ordered_numerically_with_any_indices() {
        let m = random_model(5, 3, 1, 8, &[7, 5], 1);
        // rename fc.0, fc.2, fc.4 to fc.3, fc.10, fc.21 (numeric order != string order)
        let bytes = rewrite(&m, |ts, _| {
            for t in ts.iter_mut() {
                t.0 =
                    t.0.replace("fc.0.", "fc.3.")
                        .replace("fc.2.", "fc.10.")
                        .replace("fc.4.", "fc.21.");
            }
        });
        let back = Model::from_bytes(&bytes).unwrap();
        assert_eq!(back.fc(), m.fc());
    }

    #[test]
    fn missing_file_and_corrupt_file() {
        let (_dir, p) = tmp("does-not-exist.safetensors");
        let e = ModelFile::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("does-not-exist.safetensors") && e.contains("cannot read"),
            "{e}"
        );

        let m = random_model(4, 2, 1, 4, &[3], 2);
        let bytes = m.to_bytes().unwrap();
        let e = load_err(&bytes[..bytes.len() - 3], "truncated.safetensors");
        assert!(e.contains("truncated or corrupt"), "{e}");
        let e = load_err(b"hello", "tiny.safetensors");
        assert!(e.contains("truncated or corrupt"), "{e}");
    }

    #[test]
    fn missing_tensor_wrong_shape_dtype_nonfinite() {
        let m = random_model(4, 2, 1, 4, &[3], 3);
        let e = load_err(
            &rewrite(&m, |ts, _| ts.retain(|t| t.0 != "lstm.bias_hh_l0")),
            "missing.st",
        );
        assert!(e.contains("\"lstm.bias_hh_l0\" is missing"), "{e}");

        let e = load_err(
            &rewrite(&m, |ts, _| ts.retain(|t| t.0 != "fc.2.bias")),
            "missing-fc.st",
        );
        assert!(e.contains("\"fc.2.bias\" is missing"), "{e}");

        let e = load_err(
            &rewrite(&m, |ts, _| {
                let t = ts.iter_mut().find(|t| t.0 == "lstm.weight_hh_l0").unwrap();
                t.2 = vec![4, 16];
            }),
            "shape.st",
        );
        assert!(
            e.contains("lstm.weight_hh_l0") && e.contains("[4, 16]") && e.contains("[16, 4]"),
            "{e}"
        );

        let e = load_err(
            &rewrite(&m, |ts, _| {
                let t = ts.iter_mut().find(|t| t.0 == "fc.0.weight").unwrap();
                t.1 = Dtype::I32;
            }),
            "dtype.st",
        );
        assert!(
            e.contains("fc.0.weight") && e.contains("I32") && e.contains("F32"),
            "{e}"
        );

        let e = load_err(
            &rewrite(&m, |ts, _| {
                let t = ts.iter_mut().find(|t| t.0 == "fc.2.weight").unwrap();
                t.3[8..12].copy_from_slice(&f32::NAN.to_le_bytes());
            }),
            "nan.st",
        );
        assert!(
            e.contains("fc.2.weight") && e.contains("element 2") && e.contains("NaN"),
            "{e}"
        );

        let e = load_err(
            &rewrite(&m, |ts, _| {
                let t = ts
                    .iter()
                    .find(|t| t.0 == "lstm.bias_ih_l0")
                    .unwrap()
                    .clone();
                ts.push(("lstm.bias_ih_l1".into(), t.1, t.2, t.3));
            }),
            "layer2.st",
        );
        assert!(e.contains("unexpected tensor \"lstm.bias_ih_l1\""), "{e}");
    }

    #[test]
    fn inconsistent_metadata_is_refused() {
        let m = random_model(4, 2, 1, 4, &[3], 4);
        type Edit = Box<dyn Fn(&mut serde_json::Value)>;
        let cases: Vec<(&str, Edit, &str)> = vec![
            ("n0", Box::new(|j| j["n"] = 0.into()), "\"n\""),
            (
                "inputs",
                Box::new(|j| j["inputs"].as_array_mut().unwrap().truncate(5)),
                "\"inputs\"",
            ),
            (
                "inputorder",
                Box::new(|j| j["inputs"][1] = "shank_left_acc_z".into()),
                "inputs[1]",
            ),
            (
                "outputs",
                Box::new(|j| {
                    j["outputs"]
                        .as_array_mut()
                        .unwrap()
                        .pop()
                        .map(|_| ())
                        .unwrap()
                }),
                "last layer",
            ),
            (
                "notoe",
                Box::new(|j| j["outputs"][2] = "left_aux".into()),
                "left_toe",
            ),
            (
                "badcell",
                Box::new(|j| j["outputs"][0] = "left_ankle".into()),
                "outputs[0]",
            ),
            (
                "std0",
                Box::new(|j| j["input_norm"]["std"][3] = 0.0.into()),
                "input_norm.std[3]",
            ),
            (
                "scale",
                Box::new(|j| j["output_scale"]["std"].as_array_mut().unwrap().truncate(2)),
                "output_scale.std",
            ),
            (
                "fp",
                Box::new(|j| j["data_fingerprint"] = "xyz".into()),
                "data_fingerprint",
            ),
            (
                "unit",
                Box::new(|j| j["force_unit"] = "psi".into()),
                "force_unit",
            ),
            (
                "version",
                Box::new(|j| j["format"] = 99.into()),
                "version 99",
            ),
            ("unknown", Box::new(|j| j["nn"] = 3.into()), "unknown field"),
        ];
        for (name, edit, want) in cases {
            let e = load_err(&rewrite(&m, |_, j| edit(j)), name);
            assert!(e.contains(want), "{name}: {e}");
        }
        // no metadata at all
        let bytes = m.to_bytes().unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let raw = safetensors::serialize(st.tensors(), &None).unwrap();
        let e = load_err(&raw, "nometa.st");
        assert!(e.contains("exo.model"), "{e}");
    }

    #[test]
    fn output_scale_forms_and_units() {
        let m = random_model(4, 2, 1, 4, &[3], 5);
        let bytes = rewrite(&m, |_, j| {
            j["output_scale"] = serde_json::json!({ "scale": [2.0, 2.0, 2.0, 2.0, 2.0, 2.0] });
            j["force_unit"] = "kgf".into();
        });
        let back = Model::from_bytes(&bytes).unwrap();
        let (off, gain) = back.output_affine();
        assert_eq!(off, [0.0; 6]);
        assert!((gain[0] - 2.0 * 9.80665).abs() < 1e-5);
    }

    #[test]
    fn gather_and_scatter() {
        let m = random_model(4, 2, 2, 4, &[3], 6);
        let mut imu = [[0f32; IMU_CHANNELS]; MAX_IMUS];
        imu[1][5] = 3.0;
        imu[2][0] = 9.0; // site beyond the model's: ignored
        let mut x = [0f32; 12];
        m.gather_input(&imu, &mut x);
        assert_eq!(x[11], 3.0);
        let mut force = [[7f32; MAX_CELLS]; FEET];
        m.scatter_output(&[1., 2., 3., 4., 5., 6.], &mut force);
        assert_eq!(force, [[1., 2., 3., 0.], [4., 5., 6., 0.]]);
    }

    fn predict_on(m: &Model, frames: &[Vec<f32>]) -> Vec<f32> {
        let mut p = crate::lstm::Predictor::new(m);
        for f in frames {
            p.push_frame(f).unwrap();
        }
        let mut out = vec![0f32; m.n_outputs()];
        p.predict(&mut out).unwrap();
        out
    }

    #[test]
    fn calibration_is_folded_so_raw_frames_predict_like_rotated_ones() {
        let m = random_model(6, 2, 2, 8, &[5], 11);
        let rot = [
            crate::align::axis_angle([1.0, 0.0, 0.0], std::f64::consts::PI),
            crate::align::axis_angle([0.2, 0.7, -0.3], 1.3),
        ];
        let cal = m.with_calibration(rot.to_vec(), None, "test").unwrap();
        assert_ne!(cal.model_id(), m.model_id());
        let mut rng = Lcg(5);
        let raw: Vec<Vec<f32>> = (0..6).map(|_| rng.vec(12, 8.0)).collect();
        let rotated: Vec<Vec<f32>> = raw
            .iter()
            .map(|f| {
                let mut g = f.clone();
                crate::align::rotate_row(&rot, &mut g);
                g
            })
            .collect();
        let want = predict_on(&m, &rotated);
        let got = predict_on(&cal, &raw);
        for (a, b) in got.iter().zip(&want) {
            assert!(
                (a - b).abs() < 1e-3 * b.abs().max(1.0),
                "{got:?} vs {want:?}"
            );
        }
        // the file keeps the trained weights and the calibration; it loads back the same
        let (_dir, p) = tmp("calibrated.safetensors");
        cal.save(&p).unwrap();
        let back = ModelFile::load(&p).unwrap();
        assert_eq!(back.model_id(), cal.model_id());
        assert_eq!(back.file_meta().input_norm, m.meta().input_norm);
        assert_eq!(back.file_meta().format, 2);
        assert_eq!(predict_on(&back, &raw), got);
    }

    #[test]
    fn wearer_load_scales_the_output() {
        let m = random_model(4, 2, 1, 4, &[3], 3);
        let mut rng = Lcg(9);
        let frames: Vec<Vec<f32>> = (0..4).map(|_| rng.vec(6, 2.0)).collect();
        let base = predict_on(&m, &frames);
        let reference: f32 = m.meta().output_scale.offset_gain().0.iter().sum();
        let heavy = m.with_wearer_load(reference * 1.5, "test").unwrap();
        for (a, b) in predict_on(&heavy, &frames).iter().zip(&base) {
            assert!((a - 1.5 * b).abs() < 1e-3 * b.abs().max(1.0));
        }
        let e = m.with_wearer_load(0.0, "zero").unwrap_err().to_string();
        assert!(e.contains("load.wearer_n"), "{e}");
    }

    #[test]
    fn format_1_files_still_load_and_cannot_carry_format_2_fields() {
        let m = random_model(4, 2, 2, 4, &[3], 6);
        let v1 = rewrite(&m, |_, j| j["format"] = 1.into());
        let back = Model::from_bytes(&v1).unwrap();
        assert_eq!(back.meta().format, 1);
        assert_eq!(back.lstm(), m.lstm());
        let cal = m
            .with_calibration(vec![crate::align::IDENTITY; 2], None, "t")
            .unwrap();
        let bad = rewrite(&cal, |_, j| j["format"] = 1.into());
        let e = load_err(&bad, "v1 with align");
        assert!(e.contains("\"align\"") && e.contains("format 2"), "{e}");
        let skew = rewrite(&cal, |_, j| j["align"]["rotations"][0][0][0] = 2.0.into());
        let e = load_err(&skew, "not a rotation");
        assert!(e.contains("align.rotations[0]"), "{e}");
        let few = rewrite(&cal, |_, j| {
            j["align"]["rotations"].as_array_mut().unwrap().pop();
        });
        assert!(load_err(&few, "one rotation").contains("one per IMU site"));
        // the swing signs the calibration knew: one per site, kept through a save
        let known = m
            .with_calibration(
                vec![crate::align::IDENTITY; 2],
                Some(vec![true, false]),
                "t",
            )
            .unwrap();
        let back = Model::from_bytes(&known.to_bytes().unwrap()).unwrap();
        let align = back.file_meta().align.as_ref().unwrap();
        assert_eq!(align.swing_known.as_deref(), Some(&[true, false][..]));
        let short = rewrite(&known, |_, j| j["align"]["swing_known"] = vec![true].into());
        let e = load_err(&short, "one swing sign");
        assert!(
            e.contains("align.swing_known") && e.contains("one per IMU site"),
            "{e}"
        );
    }
}
