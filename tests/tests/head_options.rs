//! The DT family's head options (docs/format.md, "Imported policies"): `max_action` scales the
//! action, `action_tanh = false` drops the tanh, in the fast step and the reference forward
//! alike; the options are refused where they are out of range or on a kind that does not read
//! them. (Their end-to-end parity against Hugging Face and CORL is exporter/tests/test_import_*.)

use cedm_models::{LoadError, Model, StepMode};
use cedm_runtime::SequenceModel;
use cedm_tests::golden_bytes;

/// The golden DT with `key: value` added to its config.
fn with_option(file: &str, key: &str, value: serde_json::Value) -> Vec<u8> {
    cedm_tests::rebuild(&golden_bytes(file), |w| {
        let mut c: serde_json::Value =
            serde_json::from_str(&w.metadata["config"]).expect("config is JSON");
        c[key] = value;
        w.meta("config", c.to_string());
    })
}

/// Actions of `bytes`'s policy over 30 steps of a fixed observation sequence, fast and
/// reference forward, side by side.
fn actions(bytes: &[u8]) -> (Vec<f32>, Vec<f32>) {
    let model = Model::from_bytes(bytes).expect("the policy loads");
    let s = model.spec().state_dim;
    let mut p = model.policy_with(StepMode::Stream);
    let (mut fast, mut reference) = (Vec::new(), Vec::new());
    for t in 0..30 {
        let obs: Vec<f32> = (0..s).map(|i| ((t * s + i) as f32 * 0.37).sin()).collect();
        fast.extend_from_slice(p.step(&obs, 0.5).expect("a step"));
        let mut a = vec![0.0; model.spec().act_dim];
        model.predict_reference(p.context(), &mut a);
        reference.extend_from_slice(&a);
    }
    (fast, reference)
}

#[test]
fn max_action_scales_and_no_tanh_drops_the_tanh() {
    let file = "dt_hopper.f32.policy.safetensors";
    let (base, base_ref) = actions(&golden_bytes(file));
    assert!(
        base.iter().any(|v| v.abs() > 0.1),
        "the actions are not degenerate"
    );
    let (scaled, scaled_ref) = actions(&with_option(file, "max_action", 2.5.into()));
    // fed back into the context the scaled actions change the later steps: compare step 0's
    assert_eq!(
        &scaled[..3],
        &base.iter().map(|v| v * 2.5).collect::<Vec<_>>()[..3]
    );
    let want: Vec<f32> = base_ref.iter().map(|v| v * 2.5).collect();
    assert_eq!(&scaled_ref[..3], &want[..3]);
    let (raw, raw_ref) = actions(&with_option(file, "action_tanh", false.into()));
    for ((r, rr), b) in raw.iter().zip(&raw_ref).zip(&base).take(3) {
        assert!((r.tanh() - b).abs() < 1e-6, "{r} vs {b}");
        assert!((rr - r).abs() < 1e-5);
    }
    assert!(
        raw.iter().any(|v| v.abs() > 1.0),
        "the head without tanh leaves [-1, 1]"
    );
    for (a, b) in scaled
        .iter()
        .zip(&scaled_ref)
        .chain(raw.iter().zip(&raw_ref))
    {
        assert!((a - b).abs() < 1e-5, "fast {a} vs reference {b}");
    }
}

#[test]
fn head_options_out_of_range_or_on_other_kinds_are_refused() {
    let field = |bytes: &[u8]| match Model::from_bytes(bytes) {
        Err(LoadError::Config { field, problem }) => (field, problem),
        other => panic!("accepted or refused otherwise: {other:?}"),
    };
    for bad in [0.0, -1.0, 1e39] {
        let (f, p) = field(&with_option(
            "dt_hopper.f32.policy.safetensors",
            "max_action",
            bad.into(),
        ));
        assert_eq!(f, "max_action", "{p}");
    }
    let (f, p) = field(&with_option(
        "dc_hopper.f32.policy.safetensors",
        "action_tanh",
        false.into(),
    ));
    assert_eq!(f, "action_tanh");
    assert!(p.contains("only the DT family"), "{p}");
    let (f, _) = field(&with_option(
        "dmamba_hopper.f32.policy.safetensors",
        "max_action",
        2.0.into(),
    ));
    assert_eq!(f, "max_action");
}
