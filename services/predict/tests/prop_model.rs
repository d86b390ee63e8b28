//! Property tests of the model loader (`exo_predict::model::Model::from_bytes`), on mutations of
//! the bundled `models/default.safetensors`: cut at any byte, bytes flipped, the JSON metadata
//! corrupted, tensors of the wrong dtype or shape, missing or extra tensors. The loader never
//! panics; it refuses what is not a valid model with a message naming the tensor, the metadata
//! field or the byte, and what it accepts is the model the bytes say.

use std::collections::HashMap;

use exo_predict::model::{METADATA_KEY, Model, ModelProblem};
use proptest::prelude::*;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

const GOOD: &[u8] = include_bytes!("../models/default.safetensors");

/// The file's parts: header length, tensors (name, dtype, shape, bytes) and the metadata map.
struct Parts {
    header_len: usize,
    tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
    /// name → byte range of its data, relative to the data section.
    offsets: HashMap<String, (usize, usize)>,
    metadata: HashMap<String, String>,
}

fn parts(bytes: &[u8]) -> Parts {
    let (n, header) = SafeTensors::read_metadata(bytes).unwrap();
    let st = SafeTensors::deserialize(bytes).unwrap();
    let mut tensors: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(name, v)| (name, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let offsets = header
        .tensors()
        .into_iter()
        .map(|(k, info)| (k, info.data_offsets))
        .collect();
    Parts {
        header_len: n,
        tensors,
        offsets,
        metadata: header.metadata().clone().unwrap_or_default(),
    }
}

fn build(
    tensors: &[(String, Dtype, Vec<usize>, Vec<u8>)],
    metadata: &HashMap<String, String>,
) -> Vec<u8> {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize(views, &Some(metadata.clone())).unwrap()
}

/// The weights of a loaded model by tensor name, as in its file (before an IMU calibration is
/// folded into the input weights).
fn weights(m: &Model) -> HashMap<String, Vec<f32>> {
    let mut w = HashMap::new();
    let l = m.file_lstm();
    w.insert("lstm.weight_ih_l0".to_string(), l.w_ih.clone());
    w.insert("lstm.weight_hh_l0".to_string(), l.w_hh.clone());
    w.insert("lstm.bias_ih_l0".to_string(), l.b_ih.clone());
    w.insert("lstm.bias_hh_l0".to_string(), l.b_hh.clone());
    // the bundled model's layers are fc.0 and fc.2
    for (j, d) in m.fc().iter().enumerate() {
        w.insert(format!("fc.{}.weight", 2 * j), d.weight.clone());
        w.insert(format!("fc.{}.bias", 2 * j), d.bias.clone());
    }
    w
}

/// A refusal must say what is wrong: a tensor, a metadata field, or a byte of the file.
fn named(p: &ModelProblem) -> bool {
    let msg = p.to_string();
    match p {
        ModelProblem::Format(_) => msg.contains("byte"),
        _ => msg.contains("tensor \"") || msg.contains("metadata"),
    }
}

#[test]
fn the_bundled_model_loads_and_its_weights_are_the_file_s() {
    let m = Model::from_bytes(GOOD).unwrap();
    let p = parts(GOOD);
    let w = weights(&m);
    for (name, _, _, bytes) in &p.tensors {
        let want: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        assert_eq!(w[name], want, "{name}");
    }
}

/// Regression: a cut model file was refused with safetensors' bare variant name
/// (`InvalidHeaderLength`, `MetadataIncompleteBuffer`), naming no byte.
#[test]
fn cut_model_error_named_no_byte() {
    let p = parts(GOOD);
    let e = Model::from_bytes(&GOOD[..4]).unwrap_err().to_string();
    assert!(
        e.contains("the file is 4 bytes") && e.contains("bytes 0..8"),
        "{e}"
    );
    let e = Model::from_bytes(&GOOD[..100]).unwrap_err().to_string();
    assert!(
        e.contains(&format!("JSON header of {} bytes", p.header_len))
            && e.contains("the file is 100 bytes"),
        "{e}"
    );
    let cut = GOOD.len() - 10;
    let e = Model::from_bytes(&GOOD[..cut]).unwrap_err().to_string();
    assert!(
        e.contains(&format!("tensors end at byte {}", GOOD.len()))
            && e.contains(&format!("the file is {cut} bytes")),
        "{e}"
    );
}

/// Regression: a metadata field of the wrong type (`"n": "x"`) gave serde's "invalid type:
/// string \"x\", expected usize" without naming the field.
#[test]
fn metadata_wrong_type_did_not_name_the_field() {
    let p = parts(GOOD);
    for (key, value, field) in [
        ("n", serde_json::json!("x"), "\"n\""),
        (
            "data_fingerprint",
            serde_json::json!(null),
            "\"data_fingerprint\"",
        ),
        (
            "input_norm",
            serde_json::json!({"mean": [0.0], "std": "x"}),
            "\"input_norm.std\"",
        ),
        ("inputs", serde_json::json!(["a_acc_x", 3]), "\"inputs[1]\""),
    ] {
        let mut meta: serde_json::Map<String, serde_json::Value> =
            serde_json::from_str(&p.metadata[METADATA_KEY]).unwrap();
        meta.insert(key.into(), value);
        let mut md = p.metadata.clone();
        md.insert(
            METADATA_KEY.to_string(),
            serde_json::Value::Object(meta).to_string(),
        );
        let e = Model::from_bytes(&build(&p.tensors, &md))
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("metadata field {field}")), "{key}: {e}");
    }
}

/// Regression: a corrupt JSON header gave `InvalidHeaderDeserialization` without the byte.
#[test]
fn corrupt_header_json_named_no_byte() {
    let mut bytes = GOOD.to_vec();
    bytes[8] = b'x';
    let e = Model::from_bytes(&bytes).unwrap_err().to_string();
    assert!(e.contains("not valid JSON at byte 8"), "{e}");
}

proptest! {

    #[test]
    fn a_cut_file_is_refused_naming_the_byte(cut in 0usize..GOOD.len()) {
        let e = Model::from_bytes(&GOOD[..cut]).expect_err("a cut model never loads");
        prop_assert!(matches!(e, ModelProblem::Format(_)), "{}", e);
        let msg = e.to_string();
        prop_assert!(named(&e), "{}", msg);
        prop_assert!(msg.contains(&format!("{cut} bytes")), "the error gives the file's length: {}", msg);
    }

    #[test]
    fn a_flipped_data_byte_is_refused_in_its_tensor_or_loads_as_written(
        at in any::<usize>(),
        flip in 1u8..=255,
    ) {
        let p = parts(GOOD);
        let data_start = 8 + p.header_len;
        let at = data_start + at % (GOOD.len() - data_start);
        let mut bytes = GOOD.to_vec();
        bytes[at] ^= flip;
        let rel = at - data_start;
        let (name, (start, _)) = p
            .offsets
            .iter()
            .find(|(_, (a, b))| (*a..*b).contains(&rel))
            .map(|(n, r)| (n.clone(), *r))
            .expect("the data section holds only tensors");
        let index = (rel - start) / 4;
        let value = {
            let o = data_start + start + index * 4;
            f32::from_le_bytes(bytes[o..o + 4].try_into().unwrap())
        };
        match Model::from_bytes(&bytes) {
            Ok(m) => {
                prop_assert!(value.is_finite());
                let w = weights(&m);
                prop_assert_eq!(w[&name][index].to_bits(), value.to_bits());
                prop_assert_ne!(m.model_id(), Model::from_bytes(GOOD).unwrap().model_id());
            }
            Err(ModelProblem::NonFinite { name: n, index: i, value: v }) => {
                prop_assert!(!value.is_finite());
                prop_assert_eq!(&n, &name);
                prop_assert_eq!(i, index);
                prop_assert_eq!(v.to_bits(), value.to_bits());
            }
            Err(e) => prop_assert!(false, "flip in tensor {} element {}: {}", name, index, e),
        }
    }

    #[test]
    fn flipped_header_bytes_never_panic_and_errors_say_where(
        at in any::<usize>(),
        flip in 1u8..=255,
        more in proptest::collection::vec((any::<usize>(), 1u8..=255), 0..3),
    ) {
        let p = parts(GOOD);
        let header_end = 8 + p.header_len;
        let mut bytes = GOOD.to_vec();
        for (a, f) in std::iter::once((at, flip)).chain(more) {
            bytes[a % header_end] ^= f;
        }
        match Model::from_bytes(&bytes) {
            Ok(m) => {
                // still a valid file: then it is a consistent model
                prop_assert!(m.n_inputs() > 0 && m.n_outputs() > 0);
            }
            Err(e) => prop_assert!(named(&e), "{}", e),
        }
    }

    #[test]
    fn a_corrupted_metadata_field_is_named(
        key_index in any::<usize>(),
        action in 0usize..12,
    ) {
        let p = parts(GOOD);
        let mut meta: serde_json::Map<String, serde_json::Value> =
            serde_json::from_str(&p.metadata[METADATA_KEY]).unwrap();
        let keys: Vec<String> = meta.keys().cloned().collect();
        let key = keys[key_index % keys.len()].clone();
        let replacement = match action {
            0 => None,
            1 => Some(serde_json::json!(null)),
            2 => Some(serde_json::json!(-1)),
            3 => Some(serde_json::json!(1e30)),
            4 => Some(serde_json::json!("x")),
            5 => Some(serde_json::json!([])),
            6 => Some(serde_json::json!({})),
            7 => Some(serde_json::json!(true)),
            8 => Some(serde_json::json!(0)),
            9 => Some(serde_json::json!(u64::MAX)),
            10 => Some(serde_json::json!(["left_toe", 1])),
            _ => Some(serde_json::json!({"mean": [1.0], "std": "x"})),
        };
        match &replacement {
            None => {
                meta.remove(&key);
            }
            Some(v) => {
                meta.insert(key.clone(), v.clone());
            }
        }
        let mut md = p.metadata.clone();
        md.insert(METADATA_KEY.to_string(), serde_json::Value::Object(meta).to_string());
        let bytes = build(&p.tensors, &md);
        match Model::from_bytes(&bytes) {
            Ok(m) => {
                let got = serde_json::to_value(m.file_meta()).unwrap()[&key].clone();
                match &replacement {
                    // only a field with a default, or format 2's optional ones, may be left out
                    None => prop_assert!(
                        ["frame_rate_hz", "force_unit", "training", "metrics", "align", "load"]
                            .contains(&key.as_str()),
                        "{} left out was accepted", key
                    ),
                    // a value in the field's domain: the model carries it
                    Some(v) => {
                        let same = got == *v
                            || matches!((got.as_f64(), v.as_f64()), (Some(a), Some(b)) if a == b);
                        prop_assert!(same, "{} = {} was accepted as {}", key, v, got);
                    }
                }
            }
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(msg.contains(&key), "the error names the field {:?}: {}", key, msg);
            }
        }
    }

    #[test]
    fn wrong_dtype_shape_or_tensor_set_names_the_tensor(which in any::<usize>(), action in 0usize..6) {
        let p = parts(GOOD);
        let mut tensors = p.tensors.clone();
        let k = which % tensors.len();
        let name = tensors[k].0.clone();
        let mut expect = name.clone();
        match action {
            // another dtype over the same bytes
            0 => tensors[k].1 = Dtype::I32,
            1 => {
                tensors[k].1 = Dtype::F16;
                let last = tensors[k].2.len() - 1;
                tensors[k].2[last] *= 2;
            }
            // the same elements in another shape
            2 => {
                let n: usize = tensors[k].2.iter().product();
                tensors[k].2 = vec![n, 1];
            }
            3 => {
                tensors[k].2.reverse();
                tensors[k].2.push(1);
            }
            // missing
            4 => {
                tensors.remove(k);
            }
            // an extra tensor
            _ => {
                expect = "lstm.weight_ih_l1".into();
                let t = tensors[k].clone();
                tensors.push((expect.clone(), t.1, t.2, t.3));
            }
        }
        let bytes = build(&tensors, &p.metadata);
        let e = Model::from_bytes(&bytes).expect_err("a wrong tensor never loads");
        let msg = e.to_string();
        prop_assert!(named(&e), "{}", msg);
        match action {
            0 | 1 => prop_assert!(matches!(&e, ModelProblem::Dtype { name: n, .. } if *n == expect), "{}", msg),
            4 | 5 => prop_assert!(msg.contains(&format!("{expect:?}")), "{}", msg),
            // a reshaped tensor may be reported where the inconsistency shows (the next layer)
            _ => prop_assert!(matches!(e, ModelProblem::Shape { .. }), "{}", msg),
        }
    }
}
