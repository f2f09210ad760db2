//! cedm-runtime: the allocation-free core of the CEDM policy runtime.
//!
//! It keeps what one episode of a Decision-Transformer-style policy needs between control steps
//! and nothing else: the context window in fixed-capacity rings ([`context`]), the binning
//! executor that turns a feature into histogram tokens ([`binning`]), return-to-go bookkeeping
//! ([`conditioning`]) and the [`policy::Policy`] step API that drives any
//! [`policy::SequenceModel`].
//!
//! The crate is `no_std` and never allocates: every buffer has its capacity in its type. It knows
//! nothing of files, MuJoCo or a particular architecture (those live in `cedm-models` and
//! `cedm-sim`).
//!
//! Axis names used in shape comments across the workspace: `K` context steps, `T` tokens
//! (`3K` for the (conditioning, state, action) layout), `C` channels (hidden size), `S` state
//! dim, `A` action dim, `B` histogram bins.
#![forbid(unsafe_code)]
#![cfg_attr(not(feature = "std"), no_std)]

pub mod binning;
pub mod conditioning;
pub mod context;
pub mod error;
#[cfg(feature = "std")]
pub mod metrics;
pub mod policy;

pub use binning::{Bins, FeatureHistogram, HistMode};
pub use conditioning::{Conditioning, ReturnToGo};
pub use context::{Context, Slot};
pub use error::StepError;
pub use policy::{ACTION_BOUND, Feed, INPUT_BOUND, Policy, SequenceModel, Spec, replay};

/// Largest context length `K` a policy may use: the longest the benchmarks measure (issue #9:
/// K = 20, 50, 100). The context ring holds `K_MAX` slots of about 580 bytes in every policy,
/// whatever its `K`, so this is what keeps DT's per-episode state under 256 KiB.
pub const K_MAX: usize = 100;
/// Largest observation dimension `S`.
pub const S_MAX: usize = 64;
/// Largest action dimension `A`.
pub const A_MAX: usize = 16;
/// Largest conditioning-token dimension (1 for return-to-go, the bin count for histograms).
pub const COND_MAX: usize = 64;
/// Largest number of histogram bins `B`.
pub const BINS_MAX: usize = COND_MAX;
