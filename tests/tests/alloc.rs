//! Zero heap allocations per step after construction, counted by a global allocator.

use cedm_count_alloc::{Counting, allocations};
use cedm_models::{Model, StepMode};
use cedm_runtime::{Policy, SequenceModel};
use cedm_tests::Golden;

// the allocator `cedm bench` counts with (count-alloc/), so the two measure the same thing; it
// counts per thread, so the tests here run side by side without disturbing each other
#[global_allocator]
static GLOBAL: Counting = Counting;

const KINDS: [&str; 6] = [
    "dt_hopper",
    "cedt_walker2d",
    "dc_hopper",
    "cedc_walker2d",
    "dmamba_hopper",
    "cedmamba_halfcheetah",
];

#[test]
fn steps_allocate_nothing_after_construction() {
    for stem in KINDS {
        let g = Golden::load(stem, "f32");
        for mode in [StepMode::Stream, StepMode::Window] {
            let (model, (obs, act, rew)) = (&g.model, g.episode());
            let spec = model.spec();
            let (s, a) = (spec.state_dim, spec.act_dim);
            let mut policy = model.policy_with(mode);
            let mut checksum = 0.0f32;
            let before = allocations();
            for episode in 0..2 {
                policy.reset();
                for t in 0..rew.len() {
                    let r = if t == 0 { 0.0 } else { rew[t - 1] as f64 };
                    let out = policy.step(&obs[t * s..(t + 1) * s], r).expect("step");
                    checksum += out[0];
                    if episode == 0 {
                        policy.feed_action(&act[t * a..(t + 1) * a]).expect("feed");
                    }
                }
            }
            let during = allocations() - before;
            assert!(checksum.is_finite());
            assert_eq!(
                during,
                0,
                "{stem} {mode:?}: {during} heap allocations in {} steps",
                2 * rew.len()
            );
        }
    }
}

/// What one episode costs besides the shared weights, at the paper's size (K = 20, C = 128,
/// 3 layers): the policy (context ring, conditioning, last action) plus the model's scratch.
/// Issue #12 asks for under 256 KiB per kind; the figures are in docs/deploy.md.
#[test]
fn per_episode_state_fits_in_256_kib() {
    for stem in KINDS {
        let g = Golden::load(stem, "f32");
        let cfg = g.model.config();
        assert_eq!(
            (cfg.context_len, cfg.hidden_size, cfg.n_layer),
            (20, 128, 3)
        );
        for mode in [StepMode::Stream, StepMode::Window] {
            let bytes = size_of::<Policy<'_, Model>>() + g.model.scratch_with(mode).heap_bytes();
            println!("{stem} {mode:?}: {bytes} B");
            assert!(bytes < 256 * 1024, "{stem} {mode:?}: {bytes} B per episode");
        }
    }
}
