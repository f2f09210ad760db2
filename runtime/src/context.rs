//! The context window: the last `K` steps of (conditioning, normalised state, action, timestep).
//!
//! Completed steps live in a fixed-capacity ring ([`heapless::HistoryBuf`]); the step being
//! predicted is held apart as `current` until its action is known, so that the action slot of
//! the newest step is the references' zero placeholder while the model runs. Left padding to `K`
//! is the model's business (DT masks it, DC and DMamba see zero tokens with timestep 0), so the
//! context only reports how many real steps it holds.

use heapless::HistoryBuf;

use crate::{A_MAX, COND_MAX, K_MAX, S_MAX};

/// One step of the context. Only the first `cond_dim`, `state_dim` and `act_dim` values of the
/// arrays are meaningful; the rest stay zero.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Slot {
    pub cond: [f32; COND_MAX], // (B) or (1)
    pub state: [f32; S_MAX],   // (S), normalised
    pub action: [f32; A_MAX],  // (A)
    pub timestep: u32,
}

impl Slot {
    pub const ZERO: Slot = Slot {
        cond: [0.0; COND_MAX],
        state: [0.0; S_MAX],
        action: [0.0; A_MAX],
        timestep: 0,
    };
}

impl Default for Slot {
    fn default() -> Self {
        Slot::ZERO
    }
}

/// The last `k` steps of one episode, newest last.
#[derive(Clone, Debug)]
pub struct Context {
    history: HistoryBuf<Slot, K_MAX>,
    current: Slot,
    has_current: bool,
    k: usize,
}

impl Context {
    /// A context window of `k` steps (`1 <= k <= K_MAX`, checked by the policy loader).
    pub fn new(k: usize) -> Self {
        assert!(
            (1..=K_MAX).contains(&k),
            "context length {k} outside 1..={K_MAX}"
        );
        Context {
            history: HistoryBuf::new(),
            current: Slot::ZERO,
            has_current: false,
            k,
        }
    }

    /// The window length `K`.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Forget the episode.
    pub fn clear(&mut self) {
        self.history.clear();
        self.current = Slot::ZERO;
        self.has_current = false;
    }

    /// Start a new step: the previous step (if any) is committed with the action it holds, and
    /// `slot` becomes the newest step with its action zeroed (the placeholder).
    pub fn begin_step(&mut self, mut slot: Slot) {
        if self.has_current {
            self.history.write(self.current);
        }
        slot.action = [0.0; A_MAX];
        self.current = slot;
        self.has_current = true;
    }

    /// Write the action taken at the newest step (the policy's own, or a recorded one).
    pub fn set_current_action(&mut self, action: &[f32]) {
        self.current.action[..action.len()].copy_from_slice(action);
    }

    /// The newest step, if a step was begun.
    pub fn current(&self) -> Option<&Slot> {
        self.has_current.then_some(&self.current)
    }

    /// Number of real steps in the window: `min(steps so far, K)`.
    pub fn len(&self) -> usize {
        if !self.has_current {
            return 0;
        }
        (self.history.len() + 1).min(self.k)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The real steps of the window, oldest first; the last one is the step being predicted.
    pub fn steps(&self) -> impl Iterator<Item = &Slot> + '_ {
        let n = self.len();
        let from_history = n.saturating_sub(1);
        let skip = self.history.len() - from_history;
        self.history
            .oldest_ordered()
            .skip(skip)
            .chain(self.current())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slot(t: u32) -> Slot {
        let mut s = Slot::ZERO;
        s.timestep = t;
        s.state[0] = t as f32;
        s.action[0] = 100.0 + t as f32; // must be zeroed by begin_step
        s
    }

    #[test]
    fn window_keeps_last_k_oldest_first_with_placeholder_action() {
        let mut c = Context::new(3);
        assert_eq!(c.len(), 0);
        assert_eq!(c.steps().count(), 0);
        for t in 0..5u32 {
            c.begin_step(slot(t));
            assert_eq!(c.current().map(|s| s.action[0]), Some(0.0));
            c.set_current_action(&[t as f32 * 10.0]);
        }
        // steps 2, 3, 4 remain; 4 is the newest and holds the action set last
        let ts: heapless::Vec<u32, 8> = c.steps().map(|s| s.timestep).collect();
        assert_eq!(&ts[..], &[2, 3, 4]);
        let acts: heapless::Vec<f32, 8> = c.steps().map(|s| s.action[0]).collect();
        assert_eq!(&acts[..], &[20.0, 30.0, 40.0]);
        assert_eq!(c.len(), 3);
    }

    #[test]
    fn short_episode_reports_real_steps_only() {
        let mut c = Context::new(20);
        c.begin_step(slot(0));
        c.set_current_action(&[1.0]);
        c.begin_step(slot(1));
        assert_eq!(c.len(), 2);
        let acts: heapless::Vec<f32, 4> = c.steps().map(|s| s.action[0]).collect();
        assert_eq!(&acts[..], &[1.0, 0.0]);
        c.clear();
        assert!(c.is_empty());
    }

    #[test]
    fn ring_wraps_past_its_capacity() {
        let mut c = Context::new(K_MAX);
        for t in 0..(3 * K_MAX as u32 + 7) {
            c.begin_step(slot(t));
        }
        let last = 3 * K_MAX as u32 + 6;
        let first = c.steps().next().map(|s| s.timestep);
        assert_eq!(first, Some(last + 1 - K_MAX as u32));
        assert_eq!(c.steps().count(), K_MAX);
    }
}
