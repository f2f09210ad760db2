//! Errors of the step API. Each says what was wrong and what to do about it.

use core::fmt;

/// Why a [`crate::Policy`] refused a step. The policy state is unchanged when one is returned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepError {
    /// The observation does not have the policy's state dimension.
    ObservationLength { expected: usize, found: usize },
    /// An action given to `feed_action` does not have the policy's action dimension.
    ActionLength { expected: usize, found: usize },
    /// An input holds NaN or an infinity.
    NonFinite { what: &'static str, index: usize },
    /// The episode is longer than the timestep embedding (`max_ep_len`).
    EpisodeOver { max_ep_len: usize },
    /// A histogram-conditioned policy has used every row of its target trajectory.
    TargetExhausted { target_len: usize },
    /// `feed_action` was called before any step of the episode.
    NoPendingStep,
    /// The model produced NaN or an infinity (a broken model or scratch); no action is given.
    ModelOutput { index: usize },
    /// `set_conditioning` was given a target of the wrong kind or width.
    Conditioning { expected: &'static str },
}

impl fmt::Display for StepError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            StepError::ObservationLength { expected, found } => write!(
                f,
                "observation has {found} values but the policy expects {expected}; \
                 check that the policy was exported for this environment (`cedm inspect`)"
            ),
            StepError::ActionLength { expected, found } => write!(
                f,
                "action has {found} values but the policy acts in {expected} dimensions"
            ),
            StepError::NonFinite { what, index } => write!(
                f,
                "{what}[{index}] is NaN or infinite; the step was refused and the episode \
                 state is unchanged (check the sensor or simulator that produced it)"
            ),
            StepError::EpisodeOver { max_ep_len } => write!(
                f,
                "the episode reached max_ep_len = {max_ep_len} steps, the length of the \
                 timestep embedding; call reset() to start a new episode"
            ),
            StepError::TargetExhausted { target_len } => write!(
                f,
                "the target trajectory has {target_len} conditioning rows and all were used; \
                 call reset() or export the policy with a longer target (`--target N`)"
            ),
            StepError::NoPendingStep => {
                write!(f, "feed_action needs a step() first in this episode")
            }
            StepError::Conditioning { expected } => write!(
                f,
                "the new target does not fit the policy: it needs {expected} (`cedm inspect` \
                 shows the policy's conditioning)"
            ),
            StepError::ModelOutput { index } => write!(
                f,
                "the model's action[{index}] is NaN or infinite, so no action is given; call \
                 reset() and check the policy file (`cedm inspect`) and that the scratch came \
                 from the same model"
            ),
        }
    }
}

impl core::error::Error for StepError {}
