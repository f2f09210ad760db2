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
    /// A finite input too large for the policy's float32 inputs: it overflows once normalised
    /// (or, for the return-to-go, once divided by the scale).
    #[error(
        "{what}[{index}] is finite but overflows float32 once normalised (far outside the \
         data the policy was trained on); the step was refused and the episode state is \
         unchanged (check the sensor or simulator that produced it)"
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
    /// The model produced NaN or an infinity (a broken model or scratch); no action is given.
    #[error(
        "the model's action[{index}] is NaN or infinite, so no action is given; call \
         reset() and check the policy file (`cedm inspect`) and that the scratch came \
         from the same model"
    )]
    ModelOutput { index: usize },
    /// `set_conditioning` was given a target of the wrong kind or width.
    #[error(
        "the new target does not fit the policy: it needs {expected} (`cedm inspect` \
         shows the policy's conditioning)"
    )]
    Conditioning { expected: &'static str },
}
