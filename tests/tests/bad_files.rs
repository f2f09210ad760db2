//! Broken policy files are refused with an error that names the problem; nothing panics.

use std::collections::HashMap;

use cedm_models::{LoadError, Model};
use cedm_tests::golden_bytes;
use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, TensorView};

/// Rebuild a policy file, letting `edit` change metadata and tensors.
fn rebuild(
    bytes: &[u8],
    edit: impl Fn(&mut HashMap<String, String>, &mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>),
) -> Vec<u8> {
    let (_, meta) = SafeTensors::read_metadata(bytes).expect("parses");
    let mut md = meta.metadata().clone().unwrap_or_default();
    let st = SafeTensors::deserialize(bytes).expect("parses");
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
        .collect();
    edit(&mut md, &mut tensors);
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                TensorView::new(*d, s.clone(), b).expect("consistent view"),
            )
        })
        .collect();
    safetensors::serialize(views, Some(md)).expect("serialises")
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
    Model::from_bytes(&rebuild(&policy(), |_, _| {})).expect("rebuilt policy loads");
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
    let e = refused(&rebuild(&policy(), |md, _| {
        md.insert("format_version".into(), "99".into());
    }));
    assert_eq!(e, LoadError::Version { found: "99".into() });
    assert!(e.to_string().contains("cedm_export export"), "{e}");
    let e = refused(&rebuild(&policy(), |md, _| {
        md.remove("config");
    }));
    assert_eq!(e, LoadError::Metadata { key: "config" });
    let e = refused(&rebuild(&policy(), |md, _| {
        md.insert("config".into(), "{\"arch\": \"dt\"}".into());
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
    let e = refused(&rebuild(&policy(), |md, _| {
        let c = md["config"].replace("\"hidden_size\": 128", "\"hidden_size\": 64");
        md.insert("config".into(), c);
    }));
    assert!(matches!(e, LoadError::Shape { .. }), "{e}");
    let e = refused(&rebuild(&policy(), |md, _| {
        let c = md["config"].replace("\"arch\": \"cedt\"", "\"arch\": \"dt\"");
        md.insert("config".into(), c);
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
    let e = refused(&rebuild(&policy(), |_, t| t.retain(|x| x.0 != name)));
    assert_eq!(e, LoadError::MissingTensor { name: name.into() });
    let e = refused(&rebuild(&policy(), |_, t| {
        t.retain(|x| x.0 != "cedm.target_rows")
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
    let e = refused(&rebuild(&policy(), |_, t| {
        let x = t.iter_mut().find(|x| x.0 == name).expect("present");
        x.2 = vec![x.2[1], x.2[0]]; // transposed: same bytes, wrong layout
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
        let e = refused(&rebuild(&policy(), |_, t| {
            let x = t.iter_mut().find(|x| x.0 == name).expect("present");
            x.3[at * 4..at * 4 + 4].copy_from_slice(&bad.to_le_bytes());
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
    let e = refused(&rebuild(&policy(), |_, t| {
        let x = t
            .iter_mut()
            .find(|x| x.0 == "embed_ln.bias")
            .expect("present");
        x.1 = Dtype::I32;
    }));
    assert!(matches!(e, LoadError::Dtype { .. }), "{e}");
}

/// A DC whose window is 1, consistent in config and tensors, used to pass validation and panic at
/// load; it is refused, naming the field.
#[test]
fn a_dc_window_of_one_is_refused() {
    let dc = golden_bytes("dc_hopper.f32.policy.safetensors");
    let e = refused(&rebuild(&dc, |md, tensors| {
        let c = md["config"].replace("\"conv_window\": 6", "\"conv_window\": 1");
        md.insert("config".into(), c);
        for (name, _, shape, bytes) in tensors.iter_mut() {
            if name.ends_with("_conv1d.weight") {
                let (h, w) = (shape[0], shape[2]);
                // keep the newest tap of each channel: [H, 1, W] -> [H, 1, 1]
                let kept: Vec<u8> = (0..h)
                    .flat_map(|c| bytes[(c * w + w - 1) * 4..(c * w + w) * 4].to_vec())
                    .collect();
                *bytes = kept;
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
