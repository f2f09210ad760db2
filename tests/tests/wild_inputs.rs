//! One wild sensor reading must not break an episode (issue #29, item 1): an observation that
//! is finite but far out of the training data, 1e36 standard deviations once normalised, used
//! to pass the finite check, overflow inside the model, make the action NaN and, with the step
//! in the window, every later step's too. Now it is refused before it enters the context, for
//! every kind in both step modes, and the episode goes on as if it had not been sent.

use cedm_models::StepMode;
use cedm_runtime::{INPUT_BOUND, SequenceModel, StepError};
use cedm_tests::Golden;

const KINDS: [&str; 6] = [
    "dt_hopper",
    "cedt_walker2d",
    "dc_hopper",
    "cedc_walker2d",
    "dmamba_hopper",
    "cedmamba_halfcheetah",
];

#[test]
fn a_wild_observation_is_refused_and_the_episode_goes_on_bit_for_bit() {
    for stem in KINDS {
        let g = Golden::load(stem, "f32");
        let (obs, act, rew) = g.episode();
        let spec = g.model.spec();
        let (s, a) = (spec.state_dim, spec.act_dim);
        let (mean, std) = (g.model.state_mean(), g.model.state_std());
        for mode in [StepMode::Stream, StepMode::Window] {
            let mut wild = g.model.policy_with(mode);
            let mut clean = g.model.policy_with(mode);
            for t in 0..rew.len().min(40) {
                let r = if t == 0 { 0.0 } else { rew[t - 1] as f64 };
                let o = &obs[t * s..(t + 1) * s];
                if t % 9 == 4 {
                    let i = t % s;
                    // 1e36 standard deviations (finite, and past the bound), then just past the
                    // bound, on either side
                    for z in [1e36f32, -1e36, INPUT_BOUND * 1.01, -INPUT_BOUND * 1.01] {
                        let mut w = o.to_vec();
                        w[i] = mean[i] + z * std[i];
                        assert!(w[i].is_finite());
                        assert_eq!(
                            wild.step(&w, r),
                            Err(StepError::OutOfRange {
                                what: "observation",
                                index: i
                            }),
                            "{stem} {mode:?} step {t} z {z}"
                        );
                    }
                }
                let got = wild
                    .step(o, r)
                    .expect("a good observation after a wild one")
                    .to_vec();
                let want = clean.step(o, r).expect("step").to_vec();
                assert_eq!(got, want, "{stem} {mode:?} step {t}");
                wild.feed_action(&act[t * a..(t + 1) * a]).expect("feed");
                clean.feed_action(&act[t * a..(t + 1) * a]).expect("feed");
            }
        }
    }
}
