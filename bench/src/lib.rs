//! Criterion benches live in `benches/`; `make bench` runs them.
#![forbid(unsafe_code)]
