//! Streaming steps equal the full-window forward at every step of long episodes, the padded
//! start included: DC/CEDC computing only new tokens, DT/CEDT reusing cached keys and values,
//! each against the whole window.

use cedm_models::{Model, StepMode};
use cedm_runtime::{SequenceModel, StepError};
use cedm_tests::{golden_bytes, max_diff, test_steps};

/// A deterministic, varied observation for step `t`.
fn obs(t: usize, s: usize) -> Vec<f32> {
    (0..s)
        .map(|i| (0.37 * t as f32 + 1.3 * i as f32).sin() * (1.0 + 0.5 * (0.011 * t as f32).cos()))
        .collect()
}

/// Window against stream over two episodes of `steps` steps each (fewer under
/// `CEDM_TEST_STEPS`, or where a histogram target runs out); returns the steps taken.
fn compare(stem: &str, steps: usize) -> usize {
    let model =
        Model::from_bytes(&golden_bytes(&format!("{stem}.f32.policy.safetensors"))).expect("loads");
    let spec = model.spec();
    let (s, a) = (spec.state_dim, spec.act_dim);
    let mut window = model.policy_with(StepMode::Window);
    let mut stream = model.policy_with(StepMode::Stream);
    let mut worst = 0.0f32;
    let mut taken = 0;
    for episode in 0..2 {
        window.reset();
        stream.reset();
        for t in 0..steps {
            let o = obs(t + 7 * episode, s);
            let r = if t == 0 { 0.0 } else { (0.1 * t as f64).sin() };
            let aw = match window.step(&o, r) {
                Ok(x) => x.to_vec(),
                Err(StepError::TargetExhausted { .. }) => break,
                Err(e) => panic!("{e}"),
            };
            let asw = stream.step(&o, r).expect("stream step").to_vec();
            worst = worst.max(max_diff(&aw, &asw).0);
            // teacher-force every third step, as a replay with recorded actions would
            if t % 3 == 0 {
                let forced: Vec<f32> = (0..a).map(|i| (0.2 * (t + i) as f32).cos()).collect();
                window.feed_action(&forced).expect("feed");
                stream.feed_action(&forced).expect("feed");
            }
            taken += 1;
        }
    }
    println!("{stem}: stream vs window over {taken} steps, max diff {worst:.3e}");
    assert!(
        worst <= 1e-6,
        "{stem}: streaming differs from the window by {worst:e}"
    );
    taken
}

#[test]
fn dc_stream_equals_window_for_1000_steps() {
    let n = test_steps(1000);
    assert_eq!(compare("dc_hopper", n), 2 * n);
}

#[test]
fn cedc_stream_equals_window_over_its_whole_target() {
    // a histogram policy runs for its target's length (300 rows here)
    let n = test_steps(1000);
    assert!(compare("cedc_walker2d", n) >= 2 * n.min(260));
}

#[test]
fn dt_stream_equals_window_for_1000_steps() {
    let n = test_steps(1000);
    assert_eq!(compare("dt_hopper", n), 2 * n);
    assert!(compare("cedt_walker2d", n) >= 2 * n.min(260));
}

#[test]
fn dt_stream_equals_the_literal_reference_forward() {
    let model =
        Model::from_bytes(&golden_bytes("dt_halfcheetah.f32.policy.safetensors")).expect("loads");
    let s = model.spec().state_dim;
    let mut stream = model.policy_with(StepMode::Stream);
    let mut reference = vec![0.0f32; model.spec().act_dim];
    let mut worst = 0.0f32;
    for t in 0..45 {
        let a = stream.step(&obs(t, s), 0.3).expect("step").to_vec();
        model.predict_reference(stream.context(), &mut reference);
        worst = worst.max(max_diff(&a, &reference).0);
    }
    assert!(worst <= 1e-5, "{worst:e}");
}

#[test]
fn dc_stream_recovers_when_it_missed_steps() {
    // a stream scratch that did not see the episode so far rebuilds from the window: exact
    let model =
        Model::from_bytes(&golden_bytes("dc_hopper.f32.policy.safetensors")).expect("loads");
    let s = model.spec().state_dim;
    let mut window = model.policy_with(StepMode::Window);
    for t in 0..50 {
        window.step(&obs(t, s), 0.5).expect("step");
    }
    let mut fresh = model.scratch_with(StepMode::Stream);
    let mut a_stream = vec![0.0f32; model.spec().act_dim];
    let mut a_window = vec![0.0f32; model.spec().act_dim];
    let mut a_reference = vec![0.0f32; model.spec().act_dim];
    model.predict(window.context(), &mut fresh, &mut a_stream);
    model.predict(
        window.context(),
        &mut model.scratch_with(StepMode::Window),
        &mut a_window,
    );
    model.predict_reference(window.context(), &mut a_reference);
    assert_eq!(
        a_stream, a_window,
        "the rebuilt stream is the window, exactly"
    );
    // the plain reference kernels round differently (measured 1.1e-6)
    let worst = max_diff(&a_stream, &a_reference).0;
    assert!(worst <= 4e-6, "{worst:e}");
}
