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

/// Mutations of a data file (dataset, trajectory, ARS cache, sim state): safetensors of named
/// float and integer arrays.
pub mod data {
    use std::collections::HashMap;

    use proptest::prelude::*;
    use proptest::sample::Index;
    use safetensors::SafeTensors;
    use safetensors::tensor::{Dtype, TensorView};

    /// One named array of a file.
    pub type Tensor = (String, Dtype, Vec<usize>, Vec<u8>);

    /// A file taken apart: its tensors (sorted by name) and metadata.
    #[derive(Debug, Clone)]
    pub struct File {
        pub tensors: Vec<Tensor>,
        pub meta: HashMap<String, String>,
    }

    impl File {
        pub fn parse(bytes: &[u8]) -> File {
            let st = SafeTensors::deserialize(bytes).expect("a seed parses");
            let mut tensors: Vec<Tensor> = st
                .tensors()
                .into_iter()
                .map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
                .collect();
            tensors.sort_by(|a, b| a.0.cmp(&b.0));
            let (_, md) = SafeTensors::read_metadata(bytes).expect("a seed parses");
            File {
                tensors,
                meta: md.metadata().clone().unwrap_or_default(),
            }
        }

        pub fn to_bytes(&self) -> Vec<u8> {
            let views: Vec<(String, TensorView<'_>)> = self
                .tensors
                .iter()
                .map(|(n, d, s, b)| {
                    (
                        n.clone(),
                        TensorView::new(*d, s.clone(), b).expect("a consistent view"),
                    )
                })
                .collect();
            let meta = (!self.meta.is_empty()).then(|| self.meta.clone());
            safetensors::serialize(views, meta).expect("serialises")
        }
    }

    pub fn dtype_size(d: Dtype) -> usize {
        match d {
            Dtype::F64 | Dtype::I64 | Dtype::U64 => 8,
            Dtype::F32 | Dtype::I32 | Dtype::U32 => 4,
            Dtype::F16 | Dtype::BF16 | Dtype::I16 | Dtype::U16 => 2,
            _ => 1,
        }
    }

    /// A tensor's bytes as f64, in its own dtype (bytes as unsigned integers for the rest).
    pub fn decode(d: Dtype, b: &[u8]) -> Vec<f64> {
        match d {
            Dtype::F64 => b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8")))
                .collect(),
            Dtype::F32 => b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4")) as f64)
                .collect(),
            Dtype::F16 => b
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f64())
                .collect(),
            Dtype::BF16 => b
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f64())
                .collect(),
            Dtype::I64 => b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8")) as f64)
                .collect(),
            Dtype::I32 => b
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().expect("4")) as f64)
                .collect(),
            _ => b.iter().map(|&v| v as f64).collect(),
        }
    }

    /// Values as bytes of dtype `d` (the inverse of [`decode`] where the values fit).
    pub fn encode(d: Dtype, v: &[f64]) -> Vec<u8> {
        let mut out = Vec::with_capacity(v.len() * dtype_size(d));
        for &x in v {
            match d {
                Dtype::F64 => out.extend(x.to_le_bytes()),
                Dtype::F32 => out.extend((x as f32).to_le_bytes()),
                Dtype::F16 => out.extend(half::f16::from_f64(x).to_le_bytes()),
                Dtype::BF16 => out.extend(half::bf16::from_f64(x).to_le_bytes()),
                Dtype::I64 => out.extend((x as i64).to_le_bytes()),
                Dtype::I32 => out.extend((x as i32).to_le_bytes()),
                Dtype::BOOL => out.push((x != 0.0) as u8),
                _ => out.push(x as u8),
            }
        }
        out
    }

    #[derive(Debug, Clone)]
    pub enum Mutation {
        Truncate(Index),
        Flips(Vec<(Index, u8)>),
        HeaderLength(u64),
        Drop(Index),
        /// A tensor renamed (a key missing, another present under a wrong name).
        Rename(Index, &'static str),
        /// Rows cut or added (zeros) on one tensor: lengths that disagree.
        Rows(Index, i64),
        /// Columns changed on a 2-D tensor (or a 1-D one made 2-D).
        Cols(Index, usize),
        /// Values converted to another dtype.
        Dtype(Index, Dtype),
        /// One value set to NaN, Inf, a huge or a negative one.
        Value(Index, Index, f64),
        /// Every value of a tensor set to one value (all terminals, no timeouts, zero std...).
        Fill(Index, f64),
        /// A shape claimed in the header that the data cannot back (huge dims).
        HugeShape(Index, u64),
        /// The metadata dropped, or one key's JSON replaced.
        Meta(Option<&'static str>),
        Several(Vec<Mutation>),
    }

    fn one() -> impl Strategy<Value = Mutation> {
        let value = prop_oneof![
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            Just(1e300),
            Just(-1.0),
            Just(0.0),
            Just(1.0),
            Just(2.0),
            Just(255.0),
            -1e6f64..1e6,
        ];
        prop_oneof![
            any::<Index>().prop_map(Mutation::Truncate),
            prop::collection::vec((any::<Index>(), 0u8..8), 1..6).prop_map(Mutation::Flips),
            prop_oneof![
                Just(0u64),
                Just(7),
                Just(u64::MAX),
                Just(1 << 40),
                0u64..20_000
            ]
            .prop_map(Mutation::HeaderLength),
            any::<Index>().prop_map(Mutation::Drop),
            (
                any::<Index>(),
                prop_oneof![
                    Just("observations"),
                    Just("actions"),
                    Just("rewards"),
                    Just("terminals"),
                    Just("timeouts"),
                    Just("qpos"),
                    Just("qvel"),
                    Just("w"),
                    Just("x")
                ]
            )
                .prop_map(|(i, n)| Mutation::Rename(i, n)),
            (
                any::<Index>(),
                prop_oneof![Just(-1i64), Just(1), Just(-1000), 0i64..3]
            )
                .prop_map(|(i, d)| Mutation::Rows(i, d)),
            (
                any::<Index>(),
                prop_oneof![Just(0usize), Just(1), 2usize..20]
            )
                .prop_map(|(i, c)| Mutation::Cols(i, c)),
            (
                any::<Index>(),
                prop_oneof![
                    Just(Dtype::F16),
                    Just(Dtype::F32),
                    Just(Dtype::F64),
                    Just(Dtype::I64),
                    Just(Dtype::U8),
                    Just(Dtype::BOOL)
                ]
            )
                .prop_map(|(i, d)| Mutation::Dtype(i, d)),
            (any::<Index>(), any::<Index>(), value.clone())
                .prop_map(|(i, j, v)| Mutation::Value(i, j, v)),
            (any::<Index>(), value).prop_map(|(i, v)| Mutation::Fill(i, v)),
            (
                any::<Index>(),
                prop_oneof![Just(u64::MAX), Just(1 << 32), Just(u32::MAX as u64)]
            )
                .prop_map(|(i, d)| Mutation::HugeShape(i, d)),
            prop_oneof![
                Just(None),
                Just(Some("dataset")),
                Just(Some("ars")),
                Just(Some("config"))
            ]
            .prop_map(Mutation::Meta),
        ]
    }

    pub fn mutation() -> impl Strategy<Value = Mutation> {
        prop_oneof![
            5 => one(),
            1 => prop::collection::vec(one(), 2..4).prop_map(Mutation::Several),
        ]
    }

    fn pick<'a>(f: &'a mut File, i: &Index) -> Option<&'a mut Tensor> {
        let n = f.tensors.len();
        if n == 0 {
            return None;
        }
        f.tensors.get_mut(i.index(n))
    }

    fn put(t: &mut Tensor, at: usize, v: f64) {
        let sz = dtype_size(t.1);
        let n = t.3.len() / sz;
        if n == 0 {
            return;
        }
        let k = (at % n) * sz;
        let b = encode(t.1, &[v]);
        t.3[k..k + sz].copy_from_slice(&b);
    }

    /// The mutated bytes of `seed`.
    pub fn apply(seed: &[u8], m: &Mutation) -> Vec<u8> {
        let mut f = File::parse(seed);
        match m {
            Mutation::Truncate(i) => return seed[..i.index(seed.len())].to_vec(),
            Mutation::Flips(flips) => {
                let mut b = seed.to_vec();
                for (i, bit) in flips {
                    let k = 8 + i.index(b.len() - 8);
                    b[k] ^= 1 << bit;
                }
                return b;
            }
            Mutation::HeaderLength(v) => {
                let mut b = seed.to_vec();
                b[..8].copy_from_slice(&v.to_le_bytes());
                return b;
            }
            Mutation::HugeShape(i, d) => {
                // edit the header JSON directly: safetensors' own checks must refuse it
                let n = u64::from_le_bytes(seed[..8].try_into().expect("8")) as usize;
                let mut h: serde_json::Value =
                    serde_json::from_slice(&seed[8..8 + n]).expect("header");
                let obj = h.as_object_mut().expect("object");
                let mut keys: Vec<String> = obj
                    .keys()
                    .filter(|k| *k != "__metadata__")
                    .cloned()
                    .collect();
                keys.sort();
                if let Some(k) = keys.get(i.index(keys.len().max(1))) {
                    obj[k]["shape"] = serde_json::json!([d, 2]);
                }
                let mut s = serde_json::to_string(&h).expect("header");
                while !s.len().is_multiple_of(8) {
                    s.push(' ');
                }
                let mut out = (s.len() as u64).to_le_bytes().to_vec();
                out.extend(s.as_bytes());
                out.extend(&seed[8 + n..]);
                return out;
            }
            Mutation::Drop(i) => {
                if !f.tensors.is_empty() {
                    let k = i.index(f.tensors.len());
                    f.tensors.remove(k);
                }
            }
            Mutation::Rename(i, to) => {
                let taken = f.tensors.iter().any(|t| t.0 == *to);
                if let Some(t) = pick(&mut f, i)
                    && !taken
                {
                    t.0 = to.to_string();
                }
            }
            Mutation::Rows(i, d) => {
                if let Some(t) = pick(&mut f, i)
                    && !t.2.is_empty()
                {
                    let row: usize = t.2[1..].iter().product::<usize>() * dtype_size(t.1);
                    let rows = (t.2[0] as i64 + d).max(0) as usize;
                    t.2[0] = rows;
                    t.3.resize(rows * row, 0);
                }
            }
            Mutation::Cols(i, c) => {
                if let Some(t) = pick(&mut f, i) {
                    let rows = t.2.first().copied().unwrap_or(1);
                    t.2 = vec![rows, *c];
                    t.3.resize(rows * c * dtype_size(t.1), 0);
                }
            }
            Mutation::Dtype(i, d) => {
                if let Some(t) = pick(&mut f, i) {
                    t.3 = encode(*d, &decode(t.1, &t.3));
                    t.1 = *d;
                }
            }
            Mutation::Value(i, j, v) => {
                if let Some(t) = pick(&mut f, i) {
                    put(t, j.index(usize::MAX), *v);
                }
            }
            Mutation::Fill(i, v) => {
                if let Some(t) = pick(&mut f, i) {
                    let n = t.3.len() / dtype_size(t.1);
                    t.3 = encode(t.1, &vec![*v; n]);
                }
            }
            Mutation::Meta(None) => f.meta.clear(),
            Mutation::Meta(Some(k)) => {
                f.meta
                    .insert(k.to_string(), r#"{"env": "walker2d", "level": 3}"#.into());
            }
            Mutation::Several(ms) => {
                return ms.iter().fold(seed.to_vec(), |b, m| {
                    // a raw edit may leave bytes that no longer parse; later edits then start
                    // from the seed again
                    if SafeTensors::deserialize(&b).is_ok() {
                        apply(&b, m)
                    } else {
                        b
                    }
                });
            }
        }
        f.to_bytes()
    }
}
