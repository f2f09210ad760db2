//! Errors of the step API. Each says what was wrong and what to do about it.

/// Why a [`crate::Policy`] refused a step. The policy state is unchanged when one is returned.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum StepError {
    /// The observation does not have the policy's state dimension.
    #[error(
        "observation has {found} values but the policy expects {expected}; \
         check that the policy was exported for this environment (`cedm inspect`)"
    )]
    ObservationLength { expected: usize, found: usize },
    /// An action given to `feed_action` does not have the policy's action dimension.
    #[error("action has {found} values but the policy acts in {expected} dimensions")]
    ActionLength { expected: usize, found: usize },
    /// An input holds NaN or an infinity.
    #[error(
        "{what}[{index}] is NaN or infinite; the step was refused and the episode \
         state is unchanged (check the sensor or simulator that produced it)"
    )]
    NonFinite { what: &'static str, index: usize },
    /// A finite input too far out of the policy's training data: once normalised (an
    /// observation `(s - mean) / std`, the return-to-go over its scale, a histogram value) it is
    /// beyond [`crate::INPUT_BOUND`] standard deviations, where the model could overflow.
    #[error(
        "{what}[{index}] is finite but more than 1e4 standard deviations of the policy's \
         training data from its mean once normalised (INPUT_BOUND), a reading no sensor or \
         simulator in working order gives; the step was refused and the episode state is \
         unchanged, so the next good {what} gets its action (check the sensor or simulator \
         that produced it)"
    )]
    OutOfRange { what: &'static str, index: usize },
    /// The episode is longer than the timestep embedding (`max_ep_len`).
    #[error(
        "the episode reached max_ep_len = {max_ep_len} steps, the length of the \
         timestep embedding; call reset() to start a new episode"
    )]
    EpisodeOver { max_ep_len: usize },
    /// A histogram-conditioned policy has used every row of its target trajectory.
    #[error(
        "the target trajectory has {target_len} conditioning rows and all were used; \
         call reset() or export the policy with a longer target (`--target N`)"
    )]
    TargetExhausted { target_len: usize },
    /// An action given to `feed_action` is outside `[-1, 1]`, the range of the policy's
    /// actions (every head ends in tanh) and of the data it was trained on; a value far out of
    /// it (1e30, 3e38) would overflow or drown the action embedding of the next K steps.
    #[error(
        "the fed action[{index}] = {value} is outside [-1, 1], the range of the policy's \
         actions (a tanh output) and of its training data; it was refused and the episode \
         state is unchanged (feed the action actually applied, in the policy's units: clip \
         it to [-1, 1])"
    )]
    ActionOutOfRange { index: usize, value: f32 },
    /// `feed_action` after a step was refused because the episode is over ([`Self::EpisodeOver`]
    /// or [`Self::TargetExhausted`]): there is no episode to feed until `reset()`.
    #[error(
        "the episode is over (its last step was refused at its end), so there is no step to \
         feed an action to; call reset() to start a new episode"
    )]
    EpisodeEnded,
    /// `feed_action` was called before any step of the episode.
    #[error("feed_action needs a step() first in this episode")]
    NoPendingStep,
    /// The model produced NaN or an infinity from inputs within bounds (a broken policy file,
    /// or a scratch from another model); no action is given and the episode ends.
    #[error(
        "the model's action[{index}] is NaN or infinite although every input was within \
         bounds, so no action is given and the episode is over: call reset(); if it happens \
         again, check the policy file (`cedm inspect`) and that the scratch came from the same \
         model"
    )]
    ModelOutput { index: usize },
    /// A step after [`Self::ModelOutput`] in the same episode: that step entered the context
    /// (and a streaming model's state), so the episode cannot go on.
    #[error(
        "an earlier step of this episode got a non-finite action from the model, and that \
         step is in the context, so no later step of the episode is taken; call reset() to \
         start a new episode"
    )]
    AfterModelFault,
    /// `set_conditioning` was given a target of the wrong kind or width.
    #[error(
        "the new target does not fit the policy: it needs {expected} (`cedm inspect` \
         shows the policy's conditioning)"
    )]
    Conditioning { expected: &'static str },
}
