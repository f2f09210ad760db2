//! The same seed gives bit-identical rollouts, for every kind, and bit-identical ARS training
//! (issue #10). In process: each policy is loaded twice from separate copies of its bytes (other
//! heap addresses, so other alignments reach the kernels), stepped closed loop in MuJoCo from the
//! same reset seeds, and every action and observation is compared bit for bit; an episode
//! must also not depend on the one before it. Across processes,
//! `cedm rollout` and `cedm datagen` are run twice in deploy/tests/determinism.rs.

use cedm_models::{Model, StepMode};
use cedm_runtime::StepError;
use cedm_sim::{Env, Locomotion, Task};
use cedm_tests::golden_bytes;

/// Every kind, at the stored dtypes that load differently (f32 as is, f16 widened).
const POLICIES: &[&str] = &[
    "dt_hopper.f32",
    "cedt_hopper.f32",
    "dc_hopper.f32",
    "cedc_walker2d.f32",
    "dmamba_hopper.f32",
    "cedmamba_halfcheetah.f32",
    "dt_hopper.f16",
];

/// Bits of every action and observation of `episodes` closed-loop episodes (capped at `cap`
/// steps each) of one policy, from reset seeds `seed..`, one vector per episode.
fn trace(model: &Model, mode: StepMode, seed: u64, episodes: u64, cap: usize) -> Vec<Vec<u32>> {
    let task = Task::from_name(&model.config().env).expect("env");
    let mut env = Locomotion::new(task).expect("env");
    let mut p = model.policy_with(mode);
    let mut all = Vec::new();
    for ep in 0..episodes {
        let mut out = Vec::new();
        p.reset();
        let mut obs: Vec<f32> = env.reset(seed + ep).iter().map(|&v| v as f32).collect();
        let mut reward = 0.0;
        for _ in 0..cap {
            out.extend(obs.iter().map(|v| v.to_bits()));
            let a: Vec<f64> = match p.step(&obs, reward) {
                Ok(a) => a.iter().map(|&v| v as f64).collect(),
                Err(StepError::TargetExhausted { .. } | StepError::EpisodeOver { .. }) => break,
                Err(e) => panic!("step: {e}"),
            };
            out.extend(a.iter().map(|&v| (v as f32).to_bits()));
            let s = env.step(&a).expect("env step");
            reward = s.reward;
            out.extend([(s.reward as f32).to_bits()]);
            obs = s.obs.iter().map(|&v| v as f32).collect();
            if s.terminated || s.truncated {
                break;
            }
        }
        all.push(out);
    }
    all
}

#[test]
fn the_same_seed_gives_bit_identical_rollouts_for_every_kind() {
    for name in POLICIES {
        let bytes = golden_bytes(&format!("{name}.policy.safetensors"));
        let a = Model::from_bytes(&bytes.clone()).expect("loads");
        let b = Model::from_bytes(&bytes.to_vec()).expect("loads");
        for mode in [StepMode::Stream, StepMode::Window] {
            let ta = trace(&a, mode, 11, 2, 150);
            let tb = trace(&b, mode, 11, 2, 150);
            assert!(
                ta[0].len() > 100,
                "{name}: a trace of {} values",
                ta[0].len()
            );
            assert!(ta == tb, "{name} {mode:?}: two loads of one file diverge");
            // an episode depends on its seed alone, not on the episode the policy ran before
            // (its rings, return-to-go and stream scratch are all reset)
            let fresh = trace(&a, mode, 12, 1, 150);
            assert!(
                ta[1] == fresh[0],
                "{name} {mode:?}: the previous episode leaks"
            );
            assert!(ta[0] != fresh[0], "{name} {mode:?}: the seed is ignored");
        }
    }
}

#[test]
fn ars_training_is_bit_identical_for_a_seed_whatever_the_threads() {
    let run = |threads| {
        let snaps =
            cedm_sim::ars::train(Task::Hopper, 3, 2, threads, 0, |_| {}, |_| {}).expect("trains");
        cedm_sim::datagen::snapshots_to_bytes(Task::Hopper, 3, &snaps).expect("bytes")
    };
    let one = run(1);
    assert!(one == run(2), "1 and 2 threads train differently");
    assert!(one == run(2), "two runs of 2 threads differ");
}
