//! cedm-models: the policy file and the forward passes of the CEDM sequence models.
//!
//! A policy `.safetensors` (docs/format.md) goes in through [`Model::from_bytes`]; out comes an
//! immutable [`Model`] that implements [`cedm_runtime::SequenceModel`], so a
//! [`cedm_runtime::Policy`] can step it with no allocation after construction.
//!
//! `no_std` with `alloc`: weights and scratch are allocated once, at load; loading from a path is
//! behind the `std` feature.
//!
//! One axis vocabulary, in shape comments and in variable names alike: `K` steps (`k`), `T`
//! tokens (`t`), `C` channels of the residual stream (`c`), `S` state dim, `A` action dim, `B`
//! bins; DMamba adds `E` inner channels (`e`), `N` SSM state size (`n`), `R` the rank of its
//! step projection (`r`). Configs are `cfg`. The SSM state is `h` only inside the scan kernel
//! (`kernels::Scan::h`, the `h_l` of its recurrence), as in the Mamba paper.
//!
//! Modules, each importing only those above it: `cpu` (which kernel path), `format` (the file),
//! `layers` (`Linear`, `LayerNorm`, packing), `kernels` (dispatch, reference twins, portable
//! and x86 paths), `common` (what every architecture shares: `Common`, `Dims`, `StepMode`),
//! `nn` (weight lookup and the shared blocks), then one file per architecture (`dt`, `dc`,
//! `dmamba`) and, here, the [`Model`] that is any of them.
#![cfg_attr(not(feature = "std"), no_std)]
// unsafe only in the SIMD kernels and their dispatch (`kernels`), each block with a SAFETY
// comment; anywhere else it is an error
#![deny(unsafe_code)]

extern crate alloc;

pub mod common;
pub mod cpu;
pub mod dc;
pub mod dmamba;
pub mod dt;
pub mod format;
#[allow(unsafe_code)]
pub mod kernels;
pub mod layers;
pub mod nn;

use cedm_runtime::{Conditioning, Context, HistMode, Policy, SequenceModel, Spec};

pub use common::{Common, CondData, Dims, HeldOut, Measure, StepMode};
pub use format::{Arch, HeldOutCfg, LoadError, PolicyConfig, PolicyFile, TensorInfo};

use format::HistModeCfg;

/// A loaded policy of any architecture. Immutable and `Sync`: one model serves many episodes.
#[derive(Debug)]
pub enum Model {
    /// DT and CEDT (they differ only in the width of the conditioning token).
    Dt(dt::Dt),
    /// DC and CEDC.
    Dc(dc::Dc),
    /// DMamba and CEDMamba.
    Dmamba(dmamba::Dmamba),
}

/// Per-episode scratch of a [`Model`].
#[derive(Debug)]
pub enum Scratch {
    Dt(dt::DtScratch),
    Dc(dc::DcScratch),
    Dmamba(dmamba::DmambaScratch),
}

impl Scratch {
    /// Bytes of the scratch buffers on the heap; with `size_of::<Policy<'_, Model>>()` (rings,
    /// return-to-go, the last action) this is what one episode costs besides the shared weights.
    pub fn heap_bytes(&self) -> usize {
        match self {
            Scratch::Dt(s) => s.heap_bytes(),
            Scratch::Dc(s) => s.heap_bytes(),
            Scratch::Dmamba(s) => s.heap_bytes(),
        }
    }
}

impl Model {
    /// Parse and check a policy file held in memory (flash, `include_bytes!`, a read file).
    ///
    /// ```
    /// use cedm_models::{LoadError, Model};
    /// use cedm_runtime::SequenceModel;
    ///
    /// // the bundled demo: a DT for Hopper (11-dim observations, 3 actions), f16 weights
    /// let bytes = include_bytes!(concat!(
    ///     env!("CARGO_MANIFEST_DIR"),
    ///     "/../zoo/dt-hopper-demo.f16.safetensors"
    /// ));
    /// let model = Model::from_bytes(bytes)?;
    /// let spec = model.spec();
    /// assert_eq!((spec.state_dim, spec.act_dim), (11, 3));
    ///
    /// let mut policy = model.policy();
    /// let action = policy.step(&[0.0; 11], 0.0).expect("a finite observation");
    /// assert!(action.iter().all(|a| a.abs() <= 1.0)); // tanh output
    ///
    /// // a damaged file is refused with what is wrong, never a panic
    /// let err = Model::from_bytes(&bytes[..bytes.len() / 2]).unwrap_err();
    /// assert!(matches!(err, LoadError::Safetensors { .. }), "{err}");
    /// # Ok::<(), LoadError>(())
    /// ```
    pub fn from_bytes(bytes: &[u8]) -> Result<Model, LoadError> {
        let file = PolicyFile::parse(bytes)?;
        check_sizes(&file, bytes.len())?;
        // the one place the bf16 products are decided: on the bf16 path, for a file with
        // bf16-stored weights (only those layers get the pair panels, `nn::Vb`)
        let bf16_products = cpu::path().has_bf16_products() && file.has_bf16();
        let common = Common::read(&file, bf16_products)?;
        match common.config.arch {
            Arch::Dt | Arch::Cedt => Ok(Model::Dt(dt::Dt::new(common, &file)?)),
            Arch::Dc | Arch::Cedc => Ok(Model::Dc(dc::Dc::new(common, &file)?)),
            Arch::Dmamba | Arch::Cedmamba => Ok(Model::Dmamba(dmamba::Dmamba::new(common, &file)?)),
        }
    }

    /// The kernel path this model's steps take: [`cpu::path`], except that a model without
    /// bf16 products (no bf16-stored weight, or loaded before the bf16 path was chosen) runs
    /// a bf16 path exactly as its f32 twin ([`cpu::Path::Avx512Bf16`] as
    /// [`cpu::Path::Avx512`], [`cpu::Path::NeonBf16`] as [`cpu::Path::Neon`]).
    pub fn kernels(&self) -> cpu::Path {
        match cpu::path() {
            p if p.has_bf16_products() && !self.common().bf16_products => p.f32_products(),
            p => p,
        }
    }

    /// Read and load a policy file.
    #[cfg(feature = "std")]
    pub fn from_path(path: impl AsRef<std::path::Path>) -> Result<Model, LoadError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| LoadError::Io {
            path: alloc::format!("{}", path.display()),
            message: alloc::format!("{e}"),
        })?;
        Model::from_bytes(&bytes)
    }

    pub fn common(&self) -> &Common {
        match self {
            Model::Dt(m) => m.common(),
            Model::Dc(m) => m.common(),
            Model::Dmamba(m) => m.common(),
        }
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.common().config
    }

    /// How this policy's behaviour is measured (its feature, bins, target histogram and
    /// held-out targets), where its file carries it: every kind `cedm_export train` or `export`
    /// writes does, return-conditioned ones included; the untrained demo does not.
    pub fn measure(&self) -> Option<&Measure> {
        self.common().measure.as_ref()
    }

    /// How this policy's distribution-to-go rows are made from a target's features: CDT's
    /// unless the file says `normalized`.
    pub fn hist_mode(&self) -> HistMode {
        match self.config().hist_mode {
            Some(HistModeCfg::Normalized) => HistMode::Normalized,
            Some(HistModeCfg::Cdt) | None => HistMode::Cdt,
        }
    }

    /// Scratch buffers for one episode, sized from the config, for the fastest exact step.
    pub fn scratch(&self) -> Scratch {
        self.scratch_with(StepMode::Stream)
    }

    /// Scratch for a chosen step mode.
    pub fn scratch_with(&self, mode: StepMode) -> Scratch {
        match self {
            Model::Dt(m) => Scratch::Dt(m.scratch(mode)),
            Model::Dc(m) => Scratch::Dc(m.scratch(mode)),
            Model::Dmamba(m) => Scratch::Dmamba(m.scratch()), // one mode: the window
        }
    }

    /// A fresh episode of this policy.
    pub fn policy(&self) -> Policy<'_, Model> {
        Policy::new(self, self.scratch())
    }

    /// A fresh episode with a chosen step mode.
    pub fn policy_with(&self, mode: StepMode) -> Policy<'_, Model> {
        Policy::new(self, self.scratch_with(mode))
    }

    /// A fresh episode that owns this model (for a handle that keeps both, as the C ABI's):
    /// it steps exactly as [`Model::policy`]'s.
    pub fn into_policy(self) -> Policy<'static, Model, Model> {
        let scratch = self.scratch();
        Policy::holding(self, scratch)
    }

    /// The full-window forward with the plain reference kernels: the oracle the fast step is
    /// tested against. Allocates.
    pub fn predict_reference(&self, ctx: &Context, action: &mut [f32]) {
        match self {
            Model::Dt(m) => m.forward_reference(ctx, action),
            Model::Dc(m) => m.forward_reference(ctx, action),
            Model::Dmamba(m) => m.forward_reference(ctx, action),
        }
    }
}

/// Refuse config sizes that no tensor of the file can back, before any of them sizes an
/// allocation or enters an index sum.
///
/// Each architecture checks every tensor's shape against the config, but it computes some sizes
/// from the config first: `Vec::with_capacity(n_layer)`, DMamba's `dt_rank + 2 * d_state`, the
/// scratch of `n_layer * t * h`. A field of `u64::MAX` then panicked with "capacity overflow" or
/// an arithmetic overflow, or aborted the process on a failed allocation, instead of being
/// refused (found by `tests/tests/fuzz_policy.rs`). A real dimension is one of a stored tensor's,
/// so it is at most the file's length; each layer stores at least one tensor, so `n_layer` is at
/// most the number of tensors. The shape checks that follow stay what refuses a file whose sizes
/// are merely inconsistent.
fn check_sizes(file: &PolicyFile<'_>, len: usize) -> Result<(), LoadError> {
    let c = &file.config;
    let tensors = file.tensors().len();
    if c.n_layer > tensors {
        return Err(LoadError::Config {
            field: "n_layer",
            problem: alloc::format!(
                "{} layers, but the file holds only {tensors} tensors",
                c.n_layer
            ),
        });
    }
    let fields = [
        ("hidden_size", Some(c.hidden_size)),
        ("n_head", Some(c.n_head)),
        ("n_inner", Some(c.n_inner)),
        ("max_ep_len", Some(c.max_ep_len)),
        ("conv_window", c.conv_window),
        ("d_inner", c.d_inner),
        ("d_state", c.d_state),
        ("d_conv", c.d_conv),
        ("dt_rank", c.dt_rank),
        ("target_len", c.target_len),
    ];
    for (field, v) in fields {
        if let Some(v) = v.filter(|&v| v > len) {
            return Err(LoadError::Config {
                field,
                problem: alloc::format!(
                    "{v} is larger than any tensor of this {len}-byte file could be"
                ),
            });
        }
    }
    Ok(())
}

impl SequenceModel for Model {
    type Scratch = Scratch;

    fn spec(&self) -> Spec {
        self.common().spec
    }

    fn state_mean(&self) -> &[f32] {
        &self.common().state_mean
    }

    fn state_std(&self) -> &[f32] {
        &self.common().state_std
    }

    fn conditioning(&self) -> Conditioning<'_> {
        self.common().conditioning()
    }

    fn predict(&self, ctx: &Context, scratch: &mut Scratch, action: &mut [f32]) {
        match (self, scratch) {
            (Model::Dt(m), Scratch::Dt(s)) => m.forward(ctx, s, action),
            (Model::Dc(m), Scratch::Dc(s)) => m.forward(ctx, s, action),
            (Model::Dmamba(m), Scratch::Dmamba(s)) => m.forward(ctx, s, action),
            // scratch comes from Model::scratch of the same model; a mismatch is a caller bug
            _ => action.fill(f32::NAN),
        }
    }
}
