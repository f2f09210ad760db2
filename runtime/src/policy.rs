//! The step API: `reset()` for a new episode, then `step(observation, last_reward) -> action`
//! every control step. Nothing here allocates. A [`Policy`] holds its model through
//! [`Borrow`] (as tract's `SimpleState<P: Borrow<Plan>>`): `&Model`, so one model serves any
//! number of concurrent episodes, each with its own policy, or an owner (`Model`, `Box`, `Arc`),
//! so a handle such as the C ABI's keeps model and episode together without a self-borrow.

use core::borrow::Borrow;

use crate::conditioning::{Conditioning, ReturnToGo};
use crate::context::{Context, Slot};
use crate::error::StepError;
use crate::{A_MAX, COND_MAX, K_MAX, S_MAX};

/// The bound of every action, served or fed: each architecture's head ends in tanh, so the
/// policy acts in `[-ACTION_BOUND, ACTION_BOUND]`, as its (D4RL-clipped) training data does.
pub const ACTION_BOUND: f32 = 1.0;

/// The bound of every normalised input the model sees: an observation once normalised,
/// `(s - mean) / std`, the return-to-go over its scale, and each value of a histogram row. A
/// step whose input is beyond it is refused ([`StepError::OutOfRange`]) before the input enters
/// the context, so the next good observation gets the action it would have got without it.
///
/// Why 1e4: it is far beyond anything a robot's or a simulator's state reaches in units of its
/// training data's spread (a falling hopper's widest velocity is tens of standard deviations),
/// so it refuses only a broken reading; and below it no model can overflow. The first thing each
/// architecture does with an input is a linear embedding (at most [`crate::S_MAX`] inputs
/// times weights of order 1) and then a normalisation that squares it: 1e4 stays near 1e12 there,
/// where a finite 1e37 (which passed a plain finite check) overflowed float32 and made the action
/// NaN, and with it every later step that saw it in its window.
pub const INPUT_BOUND: f32 = 1e4;

/// The index of the first value beyond [`INPUT_BOUND`] (or not finite).
fn beyond_bound(values: &[f32]) -> Option<usize> {
    values
        .iter()
        .position(|v| !v.is_finite() || v.abs() > INPUT_BOUND)
}

/// The dimensions a policy was exported with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Spec {
    pub state_dim: usize,
    pub act_dim: usize,
    /// Context length `K`.
    pub context_len: usize,
    /// Rows of the timestep embedding; a step at `t >= max_ep_len` is refused.
    pub max_ep_len: usize,
}

impl Spec {
    /// Whether every dimension fits the runtime's fixed capacities.
    pub fn fits(&self) -> bool {
        (1..=S_MAX).contains(&self.state_dim)
            && (1..=A_MAX).contains(&self.act_dim)
            && (1..=K_MAX).contains(&self.context_len)
            && self.max_ep_len >= 1
    }
}

/// A sequence model that predicts the newest step's action from a context window.
pub trait SequenceModel {
    /// Per-episode buffers, sized once from the config.
    type Scratch;
    fn spec(&self) -> Spec;
    /// Observation mean and std `(S)` of the training data.
    fn state_mean(&self) -> &[f32];
    fn state_std(&self) -> &[f32];
    fn conditioning(&self) -> Conditioning<'_>;
    /// Write the action `(A)` predicted for the newest step of `ctx` (which holds at least one
    /// step) into `action`. Must not allocate.
    fn predict(&self, ctx: &Context, scratch: &mut Self::Scratch, action: &mut [f32]);
}

/// One episode of a policy: the model `M`, held through `P` (borrowed, `&'c M`, by default),
/// and everything the episode changes.
///
/// `'c` is how long a target given to [`Policy::set_conditioning`] is borrowed for (and, with
/// the default `P = &'c M`, the model too). A policy that owns its model and conditions on the
/// model's own target or a return borrows nothing: `Policy<'static, Model, Model>`, made by
/// [`Policy::holding`] ([`Policy::new`] takes `&M`).
#[derive(Debug)]
pub struct Policy<'c, M: SequenceModel, P: Borrow<M> = &'c M> {
    model: P,
    scratch: M::Scratch,
    spec: Spec,
    ctx: Context,
    /// Histogram rows and their bin count that `set_conditioning` gave in place of the model's
    /// own target. `None`: the model's own, read from the model at each step (a policy that
    /// owns its model cannot borrow from it here); a return given lives in `rtg`.
    given_rows: Option<(&'c [f32], usize)>,
    rtg: Option<ReturnToGo>,
    t: usize,
    action: [f32; A_MAX],
    /// A step was refused because the episode is over; `feed_action` is refused until `reset`.
    ended: bool,
    /// The model gave a non-finite action: every step is refused until `reset`.
    faulted: bool,
}

impl<'c, M: SequenceModel> Policy<'c, M> {
    /// A policy of a borrowed model, ready for its first episode. `scratch` comes from the
    /// model's constructor of scratch buffers (the only place that allocates).
    pub fn new(model: &'c M, scratch: M::Scratch) -> Self {
        Policy::holding(model, scratch)
    }
}

impl<'c, M: SequenceModel, P: Borrow<M>> Policy<'c, M, P> {
    /// A policy ready for its first episode, of the model `holder` holds: a reference, or an
    /// owner (the model itself, a `Box`, an `Arc`), which the policy then keeps and drops.
    pub fn holding(holder: P, scratch: M::Scratch) -> Self {
        let model = holder;
        let m = model.borrow();
        let spec = m.spec();
        let rtg = match m.conditioning() {
            Conditioning::ReturnToGo { target, scale } => Some(ReturnToGo::new(target, scale)),
            Conditioning::Histogram { .. } => None,
        };
        Policy {
            model,
            scratch,
            spec,
            ctx: Context::new(spec.context_len),
            given_rows: None,
            rtg,
            t: 0,
            action: [0.0; A_MAX],
            ended: false,
            faulted: false,
        }
    }

    /// Forget the episode; the next `step` is step 0.
    ///
    /// ```
    /// # use cedm_runtime::{Conditioning, Context, Policy, SequenceModel, Spec, StepError};
    /// # /// A toy model: the action is the newest return-to-go token plus the newest state[0].
    /// # struct Toy;
    /// # impl SequenceModel for Toy {
    /// #     type Scratch = ();
    /// #     fn spec(&self) -> Spec {
    /// #         Spec { state_dim: 2, act_dim: 1, context_len: 4, max_ep_len: 100 }
    /// #     }
    /// #     fn state_mean(&self) -> &[f32] { &[0.0, 0.0] }
    /// #     fn state_std(&self) -> &[f32] { &[1.0, 1.0] }
    /// #     fn conditioning(&self) -> Conditioning<'_> {
    /// #         Conditioning::ReturnToGo { target: 100.0, scale: 100.0 }
    /// #     }
    /// #     fn predict(&self, ctx: &Context, _: &mut (), action: &mut [f32]) {
    /// #         let newest = ctx.current().expect("a step");
    /// #         action[0] = newest.cond[0] + newest.state[0];
    /// #     }
    /// # }
    /// let model = Toy; // return-to-go 100 at scale 100; action = return-to-go + state[0]
    /// let mut policy = Policy::new(&model, ());
    /// let first = policy.step(&[0.25, 0.0], 0.0)?.to_vec();
    /// policy.step(&[0.0, 0.0], 50.0)?;
    /// assert_eq!((policy.t(), policy.return_to_go()), (2, Some(0.5)));
    ///
    /// policy.reset(); // a new episode: step 0 again, the return-to-go back to its target
    /// assert_eq!((policy.t(), policy.return_to_go()), (0, Some(1.0)));
    /// assert_eq!(policy.step(&[0.25, 0.0], 0.0)?, &first[..]);
    /// # Ok::<(), StepError>(())
    /// ```
    pub fn reset(&mut self) {
        self.ctx.clear();
        if let Some(r) = self.rtg.as_mut() {
            r.reset();
        }
        self.t = 0;
        self.action = [0.0; A_MAX];
        self.ended = false;
        self.faulted = false;
    }

    /// Condition on another target than the model's own, from the next step on (call before
    /// an episode, or `reset()` after): other distribution-to-go rows made with the model's bins,
    /// or another initial return. The kind and width must be the model's; otherwise nothing
    /// changes and [`StepError::Conditioning`] says why.
    pub fn set_conditioning(&mut self, cond: Conditioning<'c>) -> Result<(), StepError> {
        match (self.model().conditioning(), cond) {
            (
                Conditioning::Histogram { n_bins, .. },
                Conditioning::Histogram { rows, n_bins: b },
            ) => {
                if b != n_bins || rows.is_empty() || !rows.len().is_multiple_of(b) {
                    return Err(StepError::Conditioning {
                        expected: "histogram rows of the model's bin count",
                    });
                }
                if let Some(index) = rows.iter().position(|v| !v.is_finite()) {
                    return Err(StepError::NonFinite {
                        what: "conditioning row",
                        index,
                    });
                }
                if let Some(index) = beyond_bound(rows) {
                    return Err(StepError::OutOfRange {
                        what: "conditioning row",
                        index,
                    });
                }
                self.rtg = None;
                self.given_rows = Some((rows, b));
            }
            (Conditioning::ReturnToGo { .. }, Conditioning::ReturnToGo { target, scale }) => {
                // the model sees target / scale in float32
                let fits = target.is_finite() && scale.is_finite() && scale > 0.0;
                if !(fits && beyond_bound(&[(target / scale) as f32]).is_none()) {
                    return Err(StepError::Conditioning {
                        expected: "a finite target return and a positive scale, the target \
                                   at most 1e4 times the scale (INPUT_BOUND)",
                    });
                }
                self.rtg = Some(ReturnToGo::new(target, scale));
                self.given_rows = None;
            }
            (Conditioning::Histogram { .. }, _) => {
                return Err(StepError::Conditioning {
                    expected: "histogram rows (this policy is histogram-conditioned)",
                });
            }
            (Conditioning::ReturnToGo { .. }, _) => {
                return Err(StepError::Conditioning {
                    expected: "a return (this policy is return-conditioned)",
                });
            }
        }
        self.reset();
        Ok(())
    }

    pub fn model(&self) -> &M {
        self.model.borrow()
    }

    pub fn spec(&self) -> Spec {
        self.spec
    }

    /// Steps taken in this episode.
    pub fn t(&self) -> usize {
        self.t
    }

    pub fn context(&self) -> &Context {
        &self.ctx
    }

    /// The return-to-go that conditions the next step, for return-conditioned policies.
    pub fn return_to_go(&self) -> Option<f32> {
        self.rtg.map(|r| r.value())
    }

    /// Take one control step: `observation` is `s_t`, `last_reward` is `r_{t-1}` (ignored at
    /// `t = 0`). Returns the action `a_t` (tanh output, not clipped, as the references).
    ///
    /// On an input error nothing changes, so the caller may fix the input and step again: a
    /// wrong length, NaN or an infinity, or a finite value beyond [`INPUT_BOUND`] once
    /// normalised. If the model's output is still not finite (a broken model) the step is refused
    /// with [`StepError::ModelOutput`], the episode is over, and every later step is refused with
    /// [`StepError::AfterModelFault`] until `reset`.
    ///
    /// ```
    /// # use cedm_runtime::{Conditioning, Context, Policy, SequenceModel, Spec, StepError};
    /// # /// A toy model: the action is the newest return-to-go token plus the newest state[0].
    /// # struct Toy;
    /// # impl SequenceModel for Toy {
    /// #     type Scratch = ();
    /// #     fn spec(&self) -> Spec {
    /// #         Spec { state_dim: 2, act_dim: 1, context_len: 4, max_ep_len: 100 }
    /// #     }
    /// #     fn state_mean(&self) -> &[f32] { &[0.0, 0.0] }
    /// #     fn state_std(&self) -> &[f32] { &[1.0, 1.0] }
    /// #     fn conditioning(&self) -> Conditioning<'_> {
    /// #         Conditioning::ReturnToGo { target: 100.0, scale: 100.0 }
    /// #     }
    /// #     fn predict(&self, ctx: &Context, _: &mut (), action: &mut [f32]) {
    /// #         let newest = ctx.current().expect("a step");
    /// #         action[0] = newest.cond[0] + newest.state[0];
    /// #     }
    /// # }
    /// let model = Toy; // return-to-go 100 at scale 100; action = return-to-go + state[0]
    /// let mut policy = Policy::new(&model, ());
    /// // step 0: the return-to-go token is 100 / 100 = 1
    /// assert_eq!(policy.step(&[0.25, 0.0], 0.0)?, &[1.25]);
    /// // step 1: the reward of step 0 (50) brings it down to 0.5
    /// assert_eq!(policy.step(&[0.0, 0.0], 50.0)?, &[0.5]);
    /// // a wrong observation is refused and the episode is unchanged
    /// assert_eq!(
    ///     policy.step(&[0.0], 0.0),
    ///     Err(StepError::ObservationLength { expected: 2, found: 1 })
    /// );
    /// assert!(matches!(
    ///     policy.step(&[f32::NAN, 0.0], 0.0),
    ///     Err(StepError::NonFinite { index: 0, .. })
    /// ));
    /// assert_eq!(policy.t(), 2);
    /// # Ok::<(), StepError>(())
    /// ```
    pub fn step(&mut self, observation: &[f32], last_reward: f64) -> Result<&[f32], StepError> {
        let Spec {
            state_dim,
            act_dim,
            max_ep_len,
            ..
        } = self.spec;
        if observation.len() != state_dim {
            return Err(StepError::ObservationLength {
                expected: state_dim,
                found: observation.len(),
            });
        }
        if let Some(index) = observation.iter().position(|v| !v.is_finite()) {
            return Err(StepError::NonFinite {
                what: "observation",
                index,
            });
        }
        if self.t > 0 && !last_reward.is_finite() {
            return Err(StepError::NonFinite {
                what: "reward",
                index: 0,
            });
        }
        if self.faulted {
            return Err(StepError::AfterModelFault);
        }
        if self.t >= max_ep_len {
            self.ended = true;
            return Err(StepError::EpisodeOver { max_ep_len });
        }

        let mut slot = Slot::ZERO;
        slot.timestep = self.t as u32;
        let model = self.model.borrow();
        let (mean, std) = (model.state_mean(), model.state_std());
        for i in 0..state_dim {
            slot.state[i] = (observation[i] - mean[i]) / std[i];
        }
        // a finite observation far out of the data (1e37) overflows once normalised, or in the
        // model; refused here, before it enters the context, where it would spoil the next K
        // steps
        if let Some(index) = beyond_bound(&slot.state[..state_dim]) {
            return Err(StepError::OutOfRange {
                what: "observation",
                index,
            });
        }
        // the return-to-go after this reward, kept only if the step succeeds
        let mut rtg = self.rtg;
        match (model.conditioning(), rtg.as_mut()) {
            (Conditioning::Histogram { rows, n_bins }, _) => {
                let (rows, n_bins) = self.given_rows.unwrap_or((rows, n_bins));
                let target_len = rows.len() / n_bins;
                if self.t >= target_len {
                    self.ended = true;
                    return Err(StepError::TargetExhausted { target_len });
                }
                let row = &rows[self.t * n_bins..(self.t + 1) * n_bins];
                slot.cond[..n_bins.min(COND_MAX)].copy_from_slice(row);
            }
            (Conditioning::ReturnToGo { .. }, Some(rtg)) => {
                if self.t > 0 {
                    rtg.after_reward(last_reward);
                }
                slot.cond[0] = rtg.value();
                if beyond_bound(&slot.cond[..1]).is_some() {
                    return Err(StepError::OutOfRange {
                        what: "return-to-go (after the reward)",
                        index: 0,
                    });
                }
            }
            // `rtg` is `Some` for a return-conditioned model from `Policy::holding` on:
            // `set_conditioning` replaces it with another return, and clears it only for a
            // histogram-conditioned model
            (Conditioning::ReturnToGo { .. }, None) => {
                unreachable!("a return-conditioned policy always holds its return-to-go")
            }
        }

        self.ctx.begin_step(slot);
        let action = &mut self.action[..act_dim];
        model.predict(&self.ctx, &mut self.scratch, action);
        if let Some(index) = action.iter().position(|v| !v.is_finite()) {
            // The inputs were within bounds, so the model is broken (a spoiled file, a scratch
            // from another model). Its step has entered the context and, streaming, the model's
            // own state, which cannot be taken back: the episode ends here, and every later call
            // says so until `reset`, rather than acting on a window that holds this step.
            action.fill(0.0);
            self.ended = true;
            self.faulted = true;
            return Err(StepError::ModelOutput { index });
        }
        self.rtg = rtg;
        self.ctx.set_current_action(action);
        self.t += 1;
        Ok(&self.action[..act_dim])
    }

    /// Replace the action of the newest step in the context with the one actually taken (a
    /// recorded action for teacher forcing, or a clipped or filtered one).
    ///
    /// The action must be within [`ACTION_BOUND`] ([`StepError::ActionOutOfRange`] names the
    /// first value outside), and there must be a step of a live episode to feed it to: none
    /// before the first step ([`StepError::NoPendingStep`]), none after a step was refused at
    /// the episode's end until `reset` ([`StepError::EpisodeEnded`]). Every transport (`cedm
    /// serve`, the C ABI) takes its rule from here; on an error nothing changes.
    pub fn feed_action(&mut self, action: &[f32]) -> Result<(), StepError> {
        let act_dim = self.spec.act_dim;
        if action.len() != act_dim {
            return Err(StepError::ActionLength {
                expected: act_dim,
                found: action.len(),
            });
        }
        if let Some(index) = action.iter().position(|v| !v.is_finite()) {
            return Err(StepError::NonFinite {
                what: "action",
                index,
            });
        }
        if let Some(index) = action.iter().position(|v| v.abs() > ACTION_BOUND) {
            return Err(StepError::ActionOutOfRange {
                index,
                value: action[index],
            });
        }
        if self.ended {
            return Err(StepError::EpisodeEnded);
        }
        if self.ctx.current().is_none() {
            return Err(StepError::NoPendingStep);
        }
        self.ctx.set_current_action(action);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A model whose action is a readable function of the window, to check the bookkeeping.
    struct Probe {
        rows: [f32; 6],
        hist: bool,
    }

    impl SequenceModel for Probe {
        type Scratch = ();
        fn spec(&self) -> Spec {
            Spec {
                state_dim: 2,
                act_dim: 1,
                context_len: 2,
                max_ep_len: 3,
            }
        }
        fn state_mean(&self) -> &[f32] {
            &[1.0, 0.0]
        }
        fn state_std(&self) -> &[f32] {
            &[2.0, 1e-3]
        }
        fn conditioning(&self) -> Conditioning<'_> {
            if self.hist {
                Conditioning::Histogram {
                    rows: &self.rows,
                    n_bins: 3,
                }
            } else {
                Conditioning::ReturnToGo {
                    target: 10.0,
                    scale: 10.0,
                }
            }
        }
        /// action = newest cond[0] + newest normalised state[0] + sum of previous actions
        fn predict(&self, ctx: &Context, _: &mut (), action: &mut [f32]) {
            let newest = ctx.current().unwrap();
            let prev: f32 = ctx.steps().map(|s| s.action[0]).sum();
            action[0] = newest.cond[0] + newest.state[0] + prev;
        }
    }

    #[test]
    fn rtg_normalisation_and_placeholder() {
        let m = Probe {
            rows: [0.0; 6],
            hist: false,
        };
        let mut p = Policy::new(&m, ());
        // R0 = 1, s = (3-1)/2 = 1, no previous action (the placeholder is zero)
        assert_eq!(p.step(&[3.0, 0.0], f64::NAN).unwrap(), &[2.0]);
        // R1 = 1 - 5/10 = 0.5, s = 0, previous action 2
        assert_eq!(p.step(&[1.0, 0.0], 5.0).unwrap(), &[2.5]);
        p.feed_action(&[-1.0]).unwrap(); // teacher forcing replaces 2.5
        // R2 = 0.5 - 0.0 = 0.5; window K=2 holds step 1 (action -1) and step 2
        assert_eq!(p.step(&[1.0, 0.0], 0.0).unwrap(), &[-0.5]);
        assert_eq!(
            p.step(&[1.0, 0.0], 0.0),
            Err(StepError::EpisodeOver { max_ep_len: 3 })
        );
        p.reset();
        assert_eq!(p.step(&[3.0, 0.0], 0.0).unwrap(), &[2.0]);
    }

    #[test]
    fn histogram_rows_condition_each_step_and_run_out() {
        let m = Probe {
            rows: [7.0, 0.0, 0.0, 9.0, 0.0, 0.0],
            hist: true,
        };
        let mut p = Policy::new(&m, ());
        assert_eq!(p.step(&[1.0, 0.0], 0.0).unwrap(), &[7.0]);
        assert_eq!(p.step(&[1.0, 0.0], 0.0).unwrap(), &[16.0]);
        assert_eq!(
            p.step(&[1.0, 0.0], 0.0),
            Err(StepError::TargetExhausted { target_len: 2 })
        );
    }

    /// A policy that owns its model (the model itself, or a `Box` of it, as the C ABI's handle)
    /// steps exactly as one that borrows it, its own histogram target included (read from the
    /// model at each step, since it cannot be borrowed from the policy's own field).
    #[test]
    fn an_owned_model_steps_as_a_borrowed_one() {
        let probe = || Probe {
            rows: [7.0, 0.0, 0.0, 9.0, 0.0, 0.0],
            hist: true,
        };
        let m = probe();
        let mut borrowed = Policy::new(&m, ());
        let mut owned: Policy<'static, Probe, Probe> = Policy::holding(probe(), ());
        let mut boxed: Policy<'static, Probe, Box<Probe>> = Policy::holding(Box::new(probe()), ());
        for obs in [[1.0, 0.0], [3.0, 0.0], [1.0, 0.0]] {
            let b = borrowed.step(&obs, 0.0);
            assert_eq!(owned.step(&obs, 0.0), b);
            assert_eq!(boxed.step(&obs, 0.0), b);
        }
        assert_eq!(owned.model().rows, m.rows);
        owned.reset();
        assert_eq!(owned.step(&[1.0, 0.0], 0.0).unwrap(), &[7.0]);
    }

    #[test]
    fn another_target_conditions_the_next_episode() {
        let m = Probe {
            rows: [7.0, 0.0, 0.0, 9.0, 0.0, 0.0],
            hist: true,
        };
        let mut p = Policy::new(&m, ());
        let other = [1.0, 0.0, 0.0];
        // wrong width and wrong kind are refused; the policy keeps its own target
        assert!(matches!(
            p.set_conditioning(Conditioning::Histogram {
                rows: &other,
                n_bins: 2
            }),
            Err(StepError::Conditioning { .. })
        ));
        assert!(matches!(
            p.set_conditioning(Conditioning::ReturnToGo {
                target: 1.0,
                scale: 1.0
            }),
            Err(StepError::Conditioning { .. })
        ));
        assert_eq!(p.step(&[1.0, 0.0], 0.0).unwrap(), &[7.0]);
        p.set_conditioning(Conditioning::Histogram {
            rows: &other,
            n_bins: 3,
        })
        .unwrap();
        assert_eq!(p.t(), 0, "a new target starts a new episode");
        assert_eq!(p.step(&[1.0, 0.0], 0.0).unwrap(), &[1.0]);
        assert_eq!(
            p.step(&[1.0, 0.0], 0.0),
            Err(StepError::TargetExhausted { target_len: 1 })
        );
        p.reset(); // the override outlives a reset
        assert_eq!(p.step(&[1.0, 0.0], 0.0).unwrap(), &[1.0]);

        let r = Probe {
            rows: [0.0; 6],
            hist: false,
        };
        let mut q = Policy::new(&r, ());
        q.set_conditioning(Conditioning::ReturnToGo {
            target: 30.0,
            scale: 10.0,
        })
        .unwrap();
        // R0 = 3, s = (3-1)/2 = 1
        assert_eq!(q.step(&[3.0, 0.0], 0.0).unwrap(), &[4.0]);
        assert!(
            q.set_conditioning(Conditioning::ReturnToGo {
                target: f64::NAN,
                scale: 10.0
            })
            .is_err()
        );
    }

    #[test]
    fn bad_inputs_are_refused_without_changing_state() {
        let m = Probe {
            rows: [0.0; 6],
            hist: false,
        };
        let mut p = Policy::new(&m, ());
        assert_eq!(p.feed_action(&[0.0]), Err(StepError::NoPendingStep));
        assert_eq!(
            p.step(&[1.0], 0.0),
            Err(StepError::ObservationLength {
                expected: 2,
                found: 1
            })
        );
        assert_eq!(
            p.step(&[1.0, f32::NAN], 0.0),
            Err(StepError::NonFinite {
                what: "observation",
                index: 1
            })
        );
        assert_eq!(p.t(), 0);
        p.step(&[1.0, 0.0], 0.0).unwrap();
        assert_eq!(
            p.step(&[1.0, 0.0], f64::INFINITY),
            Err(StepError::NonFinite {
                what: "reward",
                index: 0
            })
        );
        assert_eq!(
            p.feed_action(&[0.0, 1.0]),
            Err(StepError::ActionLength {
                expected: 1,
                found: 2
            })
        );
        assert_eq!(p.t(), 1);
    }

    /// A fed action outside the tanh range is refused where it is fed, naming it (1e30 would
    /// give finite actions that mean nothing, 3e38 infinite embeddings); the bound itself is
    /// taken, and the refused feed changes nothing.
    #[test]
    fn a_fed_action_outside_the_action_range_is_refused() {
        let m = Probe {
            rows: [0.0; 6],
            hist: false,
        };
        let mut p = Policy::new(&m, ());
        assert_eq!(p.step(&[3.0, 0.0], 0.0).unwrap(), &[2.0]);
        for v in [3e38, -1e30, 1.0001] {
            assert_eq!(
                p.feed_action(&[v]),
                Err(StepError::ActionOutOfRange { index: 0, value: v })
            );
        }
        // the served 2.0 is still the newest action: R1 = 0.5, s = 0, previous action 2
        let mut q = Policy::new(&m, ());
        q.step(&[3.0, 0.0], 0.0).unwrap();
        assert_eq!(p.step(&[1.0, 0.0], 5.0), q.step(&[1.0, 0.0], 5.0));
        p.feed_action(&[-ACTION_BOUND]).unwrap();
        assert_eq!(p.step(&[1.0, 0.0], 0.0).unwrap(), &[-0.5]);
    }

    /// After a step refused at the episode's end, a feed is refused too until `reset` (what
    /// `cedm serve` answers `no_episode`); the last step's own feed, before that, is taken.
    #[test]
    fn no_feed_after_the_episode_ended_until_reset() {
        for hist in [false, true] {
            let m = Probe {
                rows: [7.0, 0.0, 0.0, 9.0, 0.0, 0.0],
                hist,
            };
            let mut p = Policy::new(&m, ());
            while p.step(&[1.0, 0.0], 0.0).is_ok() {
                assert_eq!(p.feed_action(&[0.5]), Ok(()), "a live step takes its feed");
            }
            assert_eq!(p.feed_action(&[0.5]), Err(StepError::EpisodeEnded));
            p.reset();
            assert_eq!(p.feed_action(&[0.5]), Err(StepError::NoPendingStep));
            p.step(&[1.0, 0.0], 0.0).unwrap();
            assert_eq!(p.feed_action(&[0.5]), Ok(()));
        }
    }

    /// The bound is on the normalised input: obs[1]'s std is 1e-3, so 10.0 is 1e4 standard
    /// deviations (taken) and 10.1 is past it (refused, changing nothing), as is a return-to-go
    /// pushed past 1e4 times its scale by a reward, and a target row value past it.
    #[test]
    fn inputs_beyond_the_bound_are_refused_and_change_nothing() {
        let m = Probe {
            rows: [0.0; 6],
            hist: false,
        };
        let mut p = Policy::new(&m, ());
        assert_eq!(p.step(&[1.0, 10.0], 0.0).unwrap(), &[1.0]);
        p.reset();
        assert_eq!(p.step(&[3.0, 0.0], 0.0).unwrap(), &[2.0]);
        assert_eq!(
            p.step(&[1.0, 10.1], 0.0),
            Err(StepError::OutOfRange {
                what: "observation",
                index: 1
            })
        );
        assert_eq!(
            p.step(&[1.0, -10.1], 0.0),
            Err(StepError::OutOfRange {
                what: "observation",
                index: 1
            })
        );
        // the return-to-go after a reward of -1e5: (10 + 1e5) / 10 > 1e4
        assert_eq!(
            p.step(&[1.0, 0.0], -1e5),
            Err(StepError::OutOfRange {
                what: "return-to-go (after the reward)",
                index: 0
            })
        );
        assert_eq!(p.t(), 1);
        // as if the refused steps had not been: R1 = 0.5, s = 0, previous action 2
        assert_eq!(p.step(&[1.0, 0.0], 5.0).unwrap(), &[2.5]);
        // a target return of 1e5 times its scale
        assert!(matches!(
            p.set_conditioning(Conditioning::ReturnToGo {
                target: 1e6,
                scale: 10.0
            }),
            Err(StepError::Conditioning { .. })
        ));
        let wild = [0.0, 2e4, 0.0];
        let h = Probe {
            rows: [0.0; 6],
            hist: true,
        };
        let mut q = Policy::new(&h, ());
        assert_eq!(
            q.set_conditioning(Conditioning::Histogram {
                rows: &wild,
                n_bins: 3
            }),
            Err(StepError::OutOfRange {
                what: "conditioning row",
                index: 1
            })
        );
    }

    /// A model that gives NaN when the newest normalised state[0] is 1 (an observation of 3),
    /// and the probe's action otherwise: a broken model, met with inputs within bounds.
    struct Broken(Probe);

    impl SequenceModel for Broken {
        type Scratch = ();
        fn spec(&self) -> Spec {
            self.0.spec()
        }
        fn state_mean(&self) -> &[f32] {
            self.0.state_mean()
        }
        fn state_std(&self) -> &[f32] {
            self.0.state_std()
        }
        fn conditioning(&self) -> Conditioning<'_> {
            self.0.conditioning()
        }
        fn predict(&self, ctx: &Context, s: &mut (), action: &mut [f32]) {
            self.0.predict(ctx, s, action);
            if ctx.current().unwrap().state[0] == 1.0 {
                action[0] = f32::NAN;
            }
        }
    }

    /// After the model's non-finite action the episode is over: its step is in the window, so
    /// every later step and feed is refused, saying why, until `reset`, which starts afresh.
    #[test]
    fn after_a_model_fault_the_episode_is_over_until_reset() {
        let m = Broken(Probe {
            rows: [0.0; 6],
            hist: false,
        });
        let mut p = Policy::new(&m, ());
        assert_eq!(p.step(&[1.0, 0.0], 0.0).unwrap(), &[1.0]);
        assert_eq!(
            p.step(&[3.0, 0.0], 0.0),
            Err(StepError::ModelOutput { index: 0 })
        );
        assert_eq!(p.step(&[1.0, 0.0], 0.0), Err(StepError::AfterModelFault));
        assert_eq!(p.feed_action(&[0.0]), Err(StepError::EpisodeEnded));
        p.reset();
        assert_eq!(p.step(&[1.0, 0.0], 0.0).unwrap(), &[1.0]);
    }

    /// Finite inputs that overflow float32 once normalised (an observation, the return-to-go
    /// after a huge reward, a huge target) are refused and change nothing: the next good step
    /// gives what it gives in a policy that never saw them.
    #[test]
    fn inputs_that_overflow_once_normalised_change_nothing() {
        let m = Probe {
            rows: [0.0; 6],
            hist: false,
        };
        let mut p = Policy::new(&m, ());
        assert_eq!(p.step(&[3.0, 0.0], 0.0).unwrap(), &[2.0]);
        // 1e38 / 1e-3 is past f32::MAX
        assert_eq!(
            p.step(&[1.0, 1e38], 5.0),
            Err(StepError::OutOfRange {
                what: "observation",
                index: 1
            })
        );
        // 1e300 / 10 as f32 is infinite: the return-to-go would be
        assert_eq!(
            p.step(&[1.0, 0.0], 1e300),
            Err(StepError::OutOfRange {
                what: "return-to-go (after the reward)",
                index: 0
            })
        );
        assert_eq!(p.t(), 1);
        // R1 = 1 - 5/10 = 0.5, s = 0, previous action 2: as in rtg_normalisation_and_placeholder
        assert_eq!(p.step(&[1.0, 0.0], 5.0).unwrap(), &[2.5]);
        p.reset();
        assert!(matches!(
            p.set_conditioning(Conditioning::ReturnToGo {
                target: 1e300,
                scale: 10.0
            }),
            Err(StepError::Conditioning { .. })
        ));
        assert_eq!(p.step(&[3.0, 0.0], 0.0).unwrap(), &[2.0]);
    }
}

/// Which actions fill the context during a replay.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Feed {
    /// The recorded actions (teacher forcing).
    Recorded,
    /// The policy's own previous outputs.
    Own,
}

/// Run a policy over a recorded episode: `observations (T, S)`, `actions (T, A)`, `rewards (T)`
/// row-major; the predicted actions go to `out (T', A)`. Returns `T'`, the steps taken: `T`, or
/// fewer when the policy ends first (a histogram target shorter than the recording, or
/// `max_ep_len`). The return-to-go follows the recorded rewards.
pub fn replay<M: SequenceModel, P: Borrow<M>>(
    policy: &mut Policy<'_, M, P>,
    observations: &[f32],
    actions: &[f32],
    rewards: &[f32],
    feed: Feed,
    out: &mut [f32],
) -> Result<usize, StepError> {
    let Spec {
        state_dim: s,
        act_dim: a,
        ..
    } = policy.spec();
    let steps = rewards.len();
    if observations.len() != steps * s {
        return Err(StepError::ObservationLength {
            expected: steps * s,
            found: observations.len(),
        });
    }
    if actions.len() != steps * a || out.len() < steps * a {
        return Err(StepError::ActionLength {
            expected: steps * a,
            found: actions.len().min(out.len()),
        });
    }
    policy.reset();
    for t in 0..steps {
        let last_reward = if t == 0 { 0.0 } else { rewards[t - 1] as f64 };
        match policy.step(&observations[t * s..(t + 1) * s], last_reward) {
            Ok(act) => out[t * a..(t + 1) * a].copy_from_slice(act),
            Err(StepError::TargetExhausted { .. } | StepError::EpisodeOver { .. }) => return Ok(t),
            Err(e) => return Err(e),
        }
        if feed == Feed::Recorded {
            policy.feed_action(&actions[t * a..(t + 1) * a])?;
        }
    }
    Ok(steps)
}
