//! Bounded fuzz loops on stable Rust: proptest's runner, a case count and a seed from the
//! environment, and a count of executions printed for `make fuzz`.
//!
//! * `FUZZ_CASES=N` sets the cases of every target (default [`DEFAULT_CASES`], so that plain
//!   `cargo test` stays at seconds); `make fuzz` sets it to thousands.
//! * Without `FUZZ_CASES` the runner is deterministic (the same cases every `cargo test`); with
//!   it the seed is random unless `FUZZ_SEED=<u64>` fixes it. The seed is printed, so a failure
//!   found by `make fuzz` is replayed with `FUZZ_SEED=... FUZZ_CASES=... cargo test ...`.
//! * Each target prints `fuzz <name>: <executions> executions, <cases> cases, seed <seed>` on
//!   stderr (shown with `--nocapture`); executions include the shrinking steps after a failure.
//! * A failure is shrunk by proptest and reported as the minimal input (a small description of
//!   a mutation, never the mutated bytes); each one found is kept as a plain `#[test]` beside
//!   its target.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

use proptest::strategy::Strategy;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestError, TestRng, TestRunner};

pub use proptest;

/// Cases per target when `FUZZ_CASES` is not set.
pub const DEFAULT_CASES: u32 = 24;

/// The committed seed corpus (`tests/fuzz-corpus/`, written by `scripts/make_fuzz_corpus.py`).
pub fn corpus_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz-corpus")
}

/// One corpus file's bytes.
pub fn corpus(name: &str) -> Vec<u8> {
    let p = corpus_dir().join(name);
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e} (the committed fuzz corpus)", p.display()))
}

/// A bundled zoo file's bytes.
pub fn zoo(name: &str) -> Vec<u8> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../zoo")
        .join(name);
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e} (a bundled zoo file)", p.display()))
}

/// Run `f`, turning a panic into a test failure that carries the panic's message (so that the
/// failure report names the input, and a shrink step's panic is not printed as a crash).
pub fn no_panic(f: impl FnOnce() -> Result<(), TestCaseError>) -> Result<(), TestCaseError> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "a panic".into());
            Err(TestCaseError::fail(format!("PANIC: {msg}")))
        }
    }
}

fn cases() -> (u32, bool) {
    match std::env::var("FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        Some(n) => (n, true),
        None => (DEFAULT_CASES, false),
    }
}

/// Cases for a target whose one case costs about `weight` ordinary cases (at least 1).
fn scaled(weight: u32) -> (u32, bool) {
    let (n, set) = cases();
    ((n / weight.max(1)).max(1), set)
}

/// Run `test` on `cases` inputs of `strategy` (divided by `weight` for slow targets), printing
/// the executions; panics with the minimal failing input.
pub fn run<S: Strategy>(
    name: &str,
    weight: u32,
    strategy: S,
    test: impl Fn(S::Value) -> Result<(), TestCaseError>,
) where
    S::Value: std::fmt::Debug,
{
    let (cases, set) = scaled(weight);
    let seed: u64 = match std::env::var("FUZZ_SEED").ok().and_then(|v| v.parse().ok()) {
        Some(s) => s,
        None if set => {
            let t = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(0);
            t ^ (std::process::id() as u64).rotate_left(32)
        }
        None => 0x00c0_ffee,
    };
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    let config = Config {
        cases,
        failure_persistence: None,
        max_shrink_iters: 256,
        ..Config::default()
    };
    let mut runner =
        TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &key));
    let executions = AtomicU64::new(0);
    let result = runner.run(&strategy, |v| {
        executions.fetch_add(1, Ordering::Relaxed);
        test(v)
    });
    eprintln!(
        "fuzz {name}: {} executions, {cases} cases, seed {seed}",
        executions.load(Ordering::Relaxed)
    );
    match result {
        Ok(()) => {}
        Err(TestError::Fail(why, input)) => {
            panic!("fuzz {name} (seed {seed}): {why}\nminimal input: {input:#?}")
        }
        Err(TestError::Abort(why)) => panic!("fuzz {name} (seed {seed}) aborted: {why}"),
    }
}
