//! The oracle and its random cases, shared by `tests/golden.rs` and `tests/oracle.rs` (each
//! test binary uses part of it).
#![allow(dead_code, unused_imports)]

pub mod case;
pub mod model;

pub use case::{Case, Episode, Storage};
pub use model::{Act, Family, Oracle};
