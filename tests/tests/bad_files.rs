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
