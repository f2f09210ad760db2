//! Criterion benches live in `benches/`; `make bench` runs them.
