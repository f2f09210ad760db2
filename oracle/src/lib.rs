//! cedm-oracle: a second, plainly written implementation of DT, DC and DMamba (and their CE
//! kinds) on candle-core tensors, and the property tests that hold the lean `cedm-models`
//! runtime to it (issue #17). Tests only: the code lives under `tests/`, so that candle-core
//! and its dependencies are built for `cargo test` alone, never for `cargo build --workspace`.
//!
//! - `tests/common/model.rs`: the oracle, written from the references (docs/format.md,
//!   `exporter/cedm_export/{dt,dc,dmamba}.py`) and not from `cedm-models`: the padded, masked
//!   window as `get_action` builds it, candle's matmul, depthwise `conv1d` and reductions, a
//!   per-token selective scan;
//! - `tests/common/case.rs`: random sizes, weights under the references' names, the policy
//!   file the exporter would write for them (f32, f16 or bf16), and a random episode;
//! - `tests/golden.rs`: the oracle against PyTorch on the golden files (`make golden`);
//! - `tests/oracle.rs`: the lean runtime against the oracle on random policies, on every kernel
//!   path the CPU has, each step mode and storage dtype.
#![forbid(unsafe_code)]
