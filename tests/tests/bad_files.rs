//! Broken policy files are refused with an error that names the problem; nothing panics.

use cedm_models::{LoadError, Model};
use cedm_tensorfile::{Dtype, Writer};
use cedm_tests::golden_bytes;

/// Rebuild a policy file, letting `edit` change metadata and tensors.
fn rebuild(bytes: &[u8], edit: impl FnOnce(&mut Writer)) -> Vec<u8> {
    cedm_tests::rebuild(bytes, edit)
}

fn policy() -> Vec<u8> {
    golden_bytes("cedt_hopper.f32.policy.safetensors")
}

fn refused(bytes: &[u8]) -> LoadError {
    match Model::from_bytes(bytes) {
        Ok(_) => panic!("a broken policy was accepted"),
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.len() > 20, "terse error: {msg}");
            e
        }
    }
}

#[test]
fn the_unbroken_file_loads() {
    Model::from_bytes(&policy()).expect("golden policy loads");
    // and so does a rebuilt copy, so the edits below are what breaks the others
    Model::from_bytes(&rebuild(&policy(), |_| {})).expect("rebuilt policy loads");
}

#[test]
fn truncated_files_are_refused() {
    let p = policy();
    for cut in [0, 7, 8, 100, p.len() / 2, p.len() - 1] {
        let e = refused(&p[..cut]);
        assert!(
            matches!(e, LoadError::Safetensors { .. }),
            "cut at {cut}: {e}"
        );
        assert!(e.to_string().contains("truncated"), "{e}");
    }
}

#[test]
fn wrong_version_and_missing_metadata_are_refused() {
    let e = refused(&rebuild(&policy(), |w| {
        w.meta("format_version", "99");
    }));
    assert_eq!(e, LoadError::Version { found: "99".into() });
    assert!(e.to_string().contains("cedm_export export"), "{e}");
    let e = refused(&rebuild(&policy(), |w| {
        w.metadata.remove("config");
    }));
    assert_eq!(e, LoadError::Metadata { key: "config" });
    let e = refused(&rebuild(&policy(), |w| {
        w.meta("config", "{\"arch\": \"dt\"}");
    }));
    assert!(
        matches!(
            e,
            LoadError::Config {
                field: "config",
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn config_that_disagrees_with_the_tensors_is_refused() {
    let e = refused(&rebuild(&policy(), |w| {
        let c = w.metadata["config"].replace("\"hidden_size\": 128", "\"hidden_size\": 64");
        w.meta("config", c);
    }));
    assert!(matches!(e, LoadError::Shape { .. }), "{e}");
    let e = refused(&rebuild(&policy(), |w| {
        let c = w.metadata["config"].replace("\"arch\": \"cedt\"", "\"arch\": \"dt\"");
        w.meta("config", c);
    }));
    assert!(
        matches!(
            e,
            LoadError::Config {
                field: "conditioning",
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn missing_tensor_is_named() {
    let name = "transformer.h.1.attn.c_attn.weight";
    let e = refused(&rebuild(&policy(), |w| {
        w.remove(name);
    }));
    assert_eq!(e, LoadError::MissingTensor { name: name.into() });
    let e = refused(&rebuild(&policy(), |w| {
        w.remove("cedm.target_rows");
    }));
    assert_eq!(
        e,
        LoadError::MissingTensor {
            name: "cedm.target_rows".into()
        }
    );
}

#[test]
fn wrong_shape_is_named() {
    let name = "embed_state.weight";
    let e = refused(&rebuild(&policy(), |w| {
        let x = w.get_mut(name).expect("present");
        x.shape = vec![x.shape[1], x.shape[0]]; // transposed: same bytes, wrong layout
    }));
    assert_eq!(
        e,
        LoadError::Shape {
            name: name.into(),
            expected: vec![128, 11],
            found: vec![11, 128]
        }
    );
}

#[test]
fn nan_and_inf_in_weights_are_refused() {
    for (bad, at) in [
        (f32::NAN, 5usize),
        (f32::INFINITY, 77),
        (f32::NEG_INFINITY, 0),
    ] {
        let name = "transformer.h.2.mlp.c_fc.weight";
        let e = refused(&rebuild(&policy(), |w| {
            let x = w.get_mut(name).expect("present");
            x.data[at * 4..at * 4 + 4].copy_from_slice(&bad.to_le_bytes());
        }));
        assert_eq!(
            e,
            LoadError::NonFinite {
                name: name.into(),
                index: at
            }
        );
    }
}

#[test]
fn wrong_dtype_is_refused() {
    let e = refused(&rebuild(&policy(), |w| {
        w.get_mut("embed_ln.bias").expect("present").dtype = Dtype::I32;
    }));
    assert!(matches!(e, LoadError::Dtype { .. }), "{e}");
}

/// A DC whose window is 1, consistent in config and tensors, used to pass validation and panic at
/// load; it is refused, naming the field.
#[test]
fn a_dc_window_of_one_is_refused() {
    let dc = golden_bytes("dc_hopper.f32.policy.safetensors");
    let e = refused(&rebuild(&dc, |file| {
        let c = file.metadata["config"].replace("\"conv_window\": 6", "\"conv_window\": 1");
        file.meta("config", c);
        for cedm_tensorfile::Entry {
            name, shape, data, ..
        } in file.tensors.iter_mut()
        {
            if name.ends_with("_conv1d.weight") {
                let (h, w) = (shape[0], shape[2]);
                // keep the newest tap of each channel: [H, 1, W] -> [H, 1, 1]
                let kept: Vec<u8> = (0..h)
                    .flat_map(|c| data[(c * w + w - 1) * 4..(c * w + w) * 4].to_vec())
                    .collect();
                *data = kept;
                *shape = vec![h, 1, 1];
            }
        }
    }));
    assert!(
        matches!(
            e,
            LoadError::Config {
                field: "conv_window",
                ..
            }
        ),
        "{e}"
    );
}

/// A capacity beyond the runtime's is named by its own field: a context of 500 used to be
/// reported against 'state_dim' (#29 item 12b).
#[test]
fn a_capacity_beyond_the_runtime_names_its_field() {
    for (field, from, to) in [
        ("context_len", "\"context_len\": 20", "\"context_len\": 500"),
        ("state_dim", "\"state_dim\": 11", "\"state_dim\": 65"),
        ("act_dim", "\"act_dim\": 3", "\"act_dim\": 17"),
    ] {
        let e = refused(&rebuild(&policy(), |w| {
            assert!(w.metadata["config"].contains(from), "{from}");
            let c = w.metadata["config"].replace(from, to);
            w.meta("config", c);
        }));
        let msg = e.to_string();
        assert!(
            matches!(e, LoadError::Config { field: f, .. } if f == field),
            "{field}: {msg}"
        );
        assert!(
            msg.contains(&format!("'{field}'")) && msg.contains("capacity"),
            "{msg}"
        );
    }
}

/// The dtypes a policy stores its weights in, with the golden policy of each.
const WEIGHT_DTYPES: [(&str, Dtype); 3] = [
    ("f32", Dtype::F32),
    ("f16", Dtype::F16),
    ("bf16", Dtype::BF16),
];

fn policy_in(dtype: &str) -> Vec<u8> {
    golden_bytes(&format!("cedt_hopper.{dtype}.policy.safetensors"))
}

/// `v` as the little-endian bytes of one value of `dtype`.
fn value_bytes(dtype: Dtype, v: f64) -> Vec<u8> {
    match dtype {
        Dtype::F64 => v.to_le_bytes().to_vec(),
        Dtype::F32 => (v as f32).to_le_bytes().to_vec(),
        Dtype::F16 => half::f16::from_f64(v).to_le_bytes().to_vec(),
        Dtype::BF16 => half::bf16::from_f64(v).to_le_bytes().to_vec(),
        d => panic!("no float dtype: {d:?}"),
    }
}

/// A policy file with value `v` at flat index `at` of tensor `name`, whatever its dtype.
fn with_value(bytes: &[u8], name: &str, at: usize, v: f64) -> Vec<u8> {
    rebuild(bytes, |w| {
        let x = w.get_mut(name).expect("present");
        let b = value_bytes(x.dtype, v);
        x.data[at * b.len()..(at + 1) * b.len()].copy_from_slice(&b);
    })
}

/// The error names the tensor, and says what is wrong with it, in every dtype.
fn names(e: &LoadError, name: &str, what: &str) {
    let msg = e.to_string();
    assert!(
        msg.contains(&format!("'{name}'")) && msg.contains(what),
        "the message does not name '{name}' and say '{what}': {msg}"
    );
}

#[test]
fn nan_and_inf_are_refused_by_name_in_every_dtype() {
    let name = "transformer.h.2.mlp.c_fc.weight";
    for (file, dtype) in WEIGHT_DTYPES {
        let p = policy_in(file);
        let r = cedm_tensorfile::File::parse(&p).expect("parses");
        assert_eq!(r.tensor(name).expect("present").dtype(), dtype, "{file}");
        for (bad, at) in [
            (f64::NAN, 5usize),
            (f64::INFINITY, 77),
            (f64::NEG_INFINITY, 0),
        ] {
            let e = refused(&with_value(&p, name, at, bad));
            assert_eq!(
                e,
                LoadError::NonFinite {
                    name: name.into(),
                    index: at
                },
                "{file} {bad}"
            );
            names(&e, name, "NaN or Inf at flat index");
        }
    }
}

/// The tensors besides the weights keep their own dtypes in every file (float32 normalisation
/// and target rows, float64 bins): NaN in each, and a zero or negative std, are named.
#[test]
fn nan_in_normalisation_and_bins_and_a_zero_std_are_refused_by_name() {
    for (file, _) in WEIGHT_DTYPES {
        let p = policy_in(file);
        for name in [
            "cedm.state_mean",
            "cedm.state_std",
            "cedm.target_rows",
            "cedm.bin_edges",
            "cedm.target_hist",
        ] {
            let e = refused(&with_value(&p, name, 1, f64::NAN));
            names(&e, name, "NaN or Inf");
        }
        for std in [0.0, -1.0] {
            let e = refused(&with_value(&p, "cedm.state_std", 3, std));
            assert!(
                matches!(
                    e,
                    LoadError::Config {
                        field: "cedm.state_std",
                        ..
                    }
                ),
                "{file} std {std}: {e}"
            );
            names(&e, "cedm.state_std", "");
        }
    }
}

#[test]
fn a_wrong_shape_is_refused_by_name_in_every_dtype() {
    let name = "transformer.h.0.attn.c_proj.weight";
    for (file, _) in WEIGHT_DTYPES {
        let e = refused(&rebuild(&policy_in(file), |w| {
            let x = w.get_mut(name).expect("present");
            let n = x.shape[1];
            x.shape = vec![x.shape[0] / 2, 2 * n]; // same bytes, wrong layout
        }));
        assert!(matches!(e, LoadError::Shape { .. }), "{file}: {e}");
        names(&e, name, "has shape [64, 256]");
    }
}

/// A tensor whose bytes stop short of its shape, in a file that is otherwise whole, and a file
/// cut inside a tensor: both name the tensor.
#[test]
fn truncated_tensor_data_is_refused_by_name_in_every_dtype() {
    let name = "transformer.h.1.mlp.c_proj.weight";
    for (file, _) in WEIGHT_DTYPES {
        let p = policy_in(file);
        // the header's byte range for `name`, shortened by 6 bytes; later ranges moved down
        let n = u64::from_le_bytes(p[..8].try_into().expect("8 bytes")) as usize;
        let mut header: serde_json::Value =
            serde_json::from_slice(&p[8..8 + n]).expect("header json");
        let (start, end) = {
            let o = &header[name]["data_offsets"];
            (
                o[0].as_u64().expect("start") as usize,
                o[1].as_u64().expect("end") as usize,
            )
        };
        for (_, t) in header.as_object_mut().expect("object").iter_mut() {
            if let Some(o) = t.get_mut("data_offsets") {
                let (s, e) = (
                    o[0].as_u64().expect("s") as usize,
                    o[1].as_u64().expect("e") as usize,
                );
                let shift = |x: usize| if x >= end { x - 6 } else { x };
                *o = serde_json::json!([shift(s), if s == start { e - 6 } else { shift(e) }]);
            }
        }
        let mut h = serde_json::to_vec(&header).expect("json");
        h.resize(h.len().div_ceil(8) * 8, b' ');
        let data = [
            &p[8 + n..8 + n + start + (end - start - 6)],
            &p[8 + n + end..],
        ]
        .concat();
        let bytes = [&(h.len() as u64).to_le_bytes()[..], &h, &data].concat();
        let e = refused(&bytes);
        names(&e, name, "bytes");
        // the file cut 10 bytes into `name`'s data
        let e = refused(&p[..8 + n + start + 10]);
        names(&e, name, "truncated");
    }
}
