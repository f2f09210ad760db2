//! Fuzzing the policy-file loader, `Model::from_bytes`, with mutated real policy files.
//!
//! Seeds: the committed corpus (`tests/fuzz-corpus/policy/`: every kind, f16, bf16 and f32,
//! tiny) and the bundled trained zoo policies. Mutations: truncation, bit flips in the header
//! JSON and in the tensor bytes, a header length prefix or `data_offsets` out of range, a
//! tensor's dtype or shape changed in the header alone (bytes kept) or rewritten consistently, a
//! tensor or a metadata key dropped, NaN or Inf written into an f16, bf16 or f32 tensor, a
//! `state_std` entry made zero, negative, subnormal or huge, and config fields set to zero,
//! negative, huge, fractional or wrongly typed values.
//!
//! The property: `from_bytes` never panics; it returns a typed error with a message, or a model
//! whose steps give finite actions of the right length or a typed `StepError`.
//! `FUZZ_CASES` scales the run (`make fuzz`); see `cedm_tests::fuzz`.

use std::collections::HashMap;

use cedm_models::{Model, StepMode};
use cedm_runtime::SequenceModel;
use cedm_tests::fuzz::data::{decode, dtype_size, encode};
use cedm_tests::fuzz::{self, corpus, zoo};
use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::TestCaseError;
use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, TensorView};

/// A policy file taken apart once: header JSON, data section and tensors.
struct Base {
    name: String,
    bytes: Vec<u8>,
    header: serde_json::Map<String, serde_json::Value>,
    data_start: usize,
    tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
    meta: HashMap<String, String>,
}

impl Base {
    fn new(name: &str, bytes: Vec<u8>) -> Base {
        let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
        let header: serde_json::Value =
            serde_json::from_slice(&bytes[8..8 + n]).expect("header JSON");
        let st = SafeTensors::deserialize(&bytes).expect("a seed parses");
        let tensors = st
            .tensors()
            .into_iter()
            .map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
            .collect::<Vec<_>>();
        let (_, md) = SafeTensors::read_metadata(&bytes).expect("a seed parses");
        let meta = md.metadata().clone().unwrap_or_default();
        let mut tensors = tensors;
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        Base {
            name: name.to_string(),
            header: header.as_object().expect("header object").clone(),
            data_start: 8 + n,
            tensors,
            meta,
            bytes,
        }
    }

    fn config(&self) -> serde_json::Map<String, serde_json::Value> {
        serde_json::from_str::<serde_json::Value>(&self.meta["config"])
            .expect("config JSON")
            .as_object()
            .expect("config object")
            .clone()
    }
}

fn corpus_bases() -> Vec<Base> {
    let mut names: Vec<String> = std::fs::read_dir(fuzz::corpus_dir().join("policy"))
        .expect("tests/fuzz-corpus/policy")
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.ends_with(".safetensors"))
        .collect();
    names.sort();
    assert!(names.len() >= 6, "the corpus lost its policies: {names:?}");
    names
        .iter()
        .map(|n| Base::new(n, corpus(&format!("policy/{n}"))))
        .collect()
}

fn zoo_bases() -> Vec<Base> {
    [
        "hopper-medium/dt.safetensors",
        "hopper-medium/cedt.safetensors",
    ]
    .iter()
    .map(|n| Base::new(n, zoo(n)))
    .collect()
}

/// A value put into a config field.
#[derive(Debug, Clone)]
enum Json {
    Int(i64),
    Huge,
    Float(f64),
    Raw(&'static str),
}

impl Json {
    fn text(&self) -> String {
        match self {
            Json::Int(v) => v.to_string(),
            Json::Huge => u64::MAX.to_string(),
            Json::Float(v) => format!("{v:?}"),
            Json::Raw(s) => s.to_string(),
        }
    }
}

/// A shape change that keeps the bytes consistent (data truncated or zero-padded).
#[derive(Debug, Clone, Copy)]
enum Reshape {
    Transpose,
    Grow(Index),
    Shrink(Index),
    ZeroDim(Index),
    AddAxis,
    Flatten,
}

#[derive(Debug, Clone)]
enum Mutation {
    Truncate(Index),
    HeaderFlips(Vec<(Index, u8)>),
    DataFlips(Vec<(Index, u8)>),
    HeaderLength(u64),
    Offsets {
        tensor: Index,
        start: u64,
        end: u64,
    },
    /// Dtype named in the header only (the bytes stay as they were).
    HeaderDtype {
        tensor: Index,
        dtype: &'static str,
    },
    /// Shape named in the header only.
    HeaderShape {
        tensor: Index,
        dims: Vec<u64>,
    },
    /// The tensor rewritten in another dtype (values converted).
    Dtype {
        tensor: Index,
        dtype: Dtype,
    },
    Reshape {
        tensor: Index,
        how: Reshape,
    },
    NonFinite {
        tensor: Index,
        at: Index,
        value: f32,
    },
    StateStd {
        at: Option<Index>,
        value: f32,
    },
    DropTensor(Index),
    DropMeta(Index),
    Config {
        field: Index,
        value: Json,
    },
    Several(Vec<Mutation>),
}

fn json_value() -> impl Strategy<Value = Json> {
    prop_oneof![
        prop_oneof![
            Just(0i64),
            Just(1),
            Just(2),
            Just(-1),
            Just(64),
            Just(65),
            Just(1 << 31),
            Just(i64::MAX)
        ]
        .prop_map(Json::Int),
        any::<i64>().prop_map(Json::Int),
        Just(Json::Huge),
        prop_oneof![Just(0.5), Just(-0.0), Just(1e300), Just(-1e-300)].prop_map(Json::Float),
        prop_oneof![
            Just("null"),
            Just("\"x\""),
            Just("true"),
            Just("[]"),
            Just("{}"),
            Just("1e400"),
            Just("\"dt\""),
            Just("\"dmamba\""),
            Just("\"histogram\""),
            Just("\"return_to_go\""),
        ]
        .prop_map(Json::Raw),
    ]
}

fn dtype() -> impl Strategy<Value = Dtype> {
    prop_oneof![
        Just(Dtype::F16),
        Just(Dtype::BF16),
        Just(Dtype::F32),
        Just(Dtype::F64),
        Just(Dtype::I32),
        Just(Dtype::I64),
        Just(Dtype::U8),
        Just(Dtype::BOOL),
    ]
}

fn special_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        Just(f32::NAN),
        Just(f32::INFINITY),
        Just(f32::NEG_INFINITY),
        Just(-f32::NAN),
        Just(f32::MAX),
        Just(f32::MIN_POSITIVE),
        Just(1e-45),
        Just(0.0),
        Just(-0.0),
        Just(65520.0), // overflows f16 to Inf
    ]
}

fn one_mutation() -> impl Strategy<Value = Mutation> {
    let flips = || prop::collection::vec((any::<Index>(), 0u8..8), 1..8);
    let big = || {
        prop_oneof![
            Just(0u64),
            Just(1),
            Just(7),
            Just(u32::MAX as u64),
            Just(u64::MAX),
            Just(u64::MAX / 2),
            Just(1 << 40),
            0u64..4_000_000,
        ]
    };
    prop_oneof![
        any::<Index>().prop_map(Mutation::Truncate),
        flips().prop_map(Mutation::HeaderFlips),
        flips().prop_map(Mutation::DataFlips),
        big().prop_map(Mutation::HeaderLength),
        (any::<Index>(), big(), big()).prop_map(|(tensor, start, end)| Mutation::Offsets {
            tensor,
            start,
            end
        }),
        (
            any::<Index>(),
            prop_oneof![
                Just("F16"),
                Just("BF16"),
                Just("F32"),
                Just("F64"),
                Just("I8"),
                Just("U64"),
                Just("BOOL"),
                Just("F8_E4M3"),
                Just("Q4"),
            ]
        )
            .prop_map(|(tensor, dtype)| Mutation::HeaderDtype { tensor, dtype }),
        (any::<Index>(), prop::collection::vec(big(), 0..4))
            .prop_map(|(tensor, dims)| Mutation::HeaderShape { tensor, dims }),
        (any::<Index>(), dtype()).prop_map(|(tensor, dtype)| Mutation::Dtype { tensor, dtype }),
        (
            any::<Index>(),
            prop_oneof![
                Just(Reshape::Transpose),
                any::<Index>().prop_map(Reshape::Grow),
                any::<Index>().prop_map(Reshape::Shrink),
                any::<Index>().prop_map(Reshape::ZeroDim),
                Just(Reshape::AddAxis),
                Just(Reshape::Flatten),
            ]
        )
            .prop_map(|(tensor, how)| Mutation::Reshape { tensor, how }),
        (any::<Index>(), any::<Index>(), special_f32())
            .prop_map(|(tensor, at, value)| Mutation::NonFinite { tensor, at, value }),
        (
            prop::option::of(any::<Index>()),
            prop_oneof![
                Just(0.0f32),
                Just(-0.0),
                Just(-1.0),
                Just(1e-45),
                Just(1e-30),
                Just(1e30),
                Just(f32::MAX),
                Just(f32::NAN),
            ]
        )
            .prop_map(|(at, value)| Mutation::StateStd { at, value }),
        any::<Index>().prop_map(Mutation::DropTensor),
        any::<Index>().prop_map(Mutation::DropMeta),
        (any::<Index>(), json_value()).prop_map(|(field, value)| Mutation::Config { field, value }),
    ]
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        6 => one_mutation(),
        1 => prop::collection::vec(one_mutation(), 2..4).prop_map(Mutation::Several),
    ]
}

/// Write one element of a float tensor as `value` (NaN, Inf, ...), in the tensor's own dtype.
fn poke(d: Dtype, data: &mut [u8], at: usize, value: f32) {
    let sz = dtype_size(d);
    if data.len() < sz {
        return;
    }
    let i = (at % (data.len() / sz)) * sz;
    let bytes: Vec<u8> = match d {
        Dtype::F64 => (value as f64).to_le_bytes().to_vec(),
        Dtype::F32 => value.to_le_bytes().to_vec(),
        Dtype::F16 => half::f16::from_f32(value).to_le_bytes().to_vec(),
        Dtype::BF16 => half::bf16::from_f32(value).to_le_bytes().to_vec(),
        _ => return,
    };
    data[i..i + sz].copy_from_slice(&bytes);
}

fn serialize(
    tensors: &[(String, Dtype, Vec<usize>, Vec<u8>)],
    meta: &HashMap<String, String>,
) -> Vec<u8> {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                TensorView::new(*d, s.clone(), b).expect("a consistent view"),
            )
        })
        .collect();
    safetensors::serialize(views, Some(meta.clone())).expect("serialises")
}

/// A file from a header object and a data section (the length prefix made to fit).
fn assemble(header: &serde_json::Map<String, serde_json::Value>, data: &[u8]) -> Vec<u8> {
    let mut h = serde_json::to_string(header).expect("header JSON");
    while !h.len().is_multiple_of(8) {
        h.push(' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend(h.as_bytes());
    out.extend(data);
    out
}

/// The tensor keys of a header object, sorted.
fn header_tensor(h: &serde_json::Map<String, serde_json::Value>, i: &Index) -> String {
    let mut keys: Vec<&String> = h.keys().filter(|k| *k != "__metadata__").collect();
    keys.sort();
    keys[i.index(keys.len())].clone()
}

fn apply(base: &Base, m: &Mutation, bytes: Vec<u8>) -> Vec<u8> {
    // the structural edits start from the base file; a later one in `Several` replaces the bytes
    // of an earlier one only for those that edit raw bytes
    match m {
        Mutation::Truncate(i) => {
            let mut b = bytes;
            let at = i.index(b.len());
            b.truncate(at);
            b
        }
        Mutation::HeaderFlips(flips) => {
            let mut b = bytes;
            let end = base.data_start.min(b.len());
            if end > 8 {
                for (i, bit) in flips {
                    let k = 8 + i.index(end - 8);
                    b[k] ^= 1 << bit;
                }
            }
            b
        }
        Mutation::DataFlips(flips) => {
            let mut b = bytes;
            if b.len() > base.data_start {
                let n = b.len() - base.data_start;
                for (i, bit) in flips {
                    let k = base.data_start + i.index(n);
                    b[k] ^= 1 << bit;
                }
            }
            b
        }
        Mutation::HeaderLength(v) => {
            let mut b = bytes;
            if b.len() >= 8 {
                b[..8].copy_from_slice(&v.to_le_bytes());
            }
            b
        }
        Mutation::Offsets { tensor, start, end } => {
            let mut h = base.header.clone();
            let k = header_tensor(&h, tensor);
            h[&k]["data_offsets"] = serde_json::json!([start, end]);
            assemble(&h, &base.bytes[base.data_start..])
        }
        Mutation::HeaderDtype { tensor, dtype } => {
            let mut h = base.header.clone();
            let k = header_tensor(&h, tensor);
            h[&k]["dtype"] = serde_json::json!(dtype);
            assemble(&h, &base.bytes[base.data_start..])
        }
        Mutation::HeaderShape { tensor, dims } => {
            let mut h = base.header.clone();
            let k = header_tensor(&h, tensor);
            h[&k]["shape"] = serde_json::json!(dims);
            assemble(&h, &base.bytes[base.data_start..])
        }
        Mutation::Dtype { tensor, dtype } => {
            let mut t = base.tensors.clone();
            let x = &mut t[tensor.index(base.tensors.len())];
            x.3 = encode(*dtype, &decode(x.1, &x.3));
            x.1 = *dtype;
            serialize(&t, &base.meta)
        }
        Mutation::Reshape { tensor, how } => {
            let mut t = base.tensors.clone();
            let x = &mut t[tensor.index(base.tensors.len())];
            let s = &mut x.2;
            match how {
                Reshape::Transpose => s.reverse(),
                Reshape::Grow(i) if !s.is_empty() => {
                    let j = i.index(s.len());
                    s[j] += 1
                }
                Reshape::Shrink(i) if !s.is_empty() => {
                    let j = i.index(s.len());
                    s[j] = s[j].saturating_sub(1)
                }
                Reshape::ZeroDim(i) if !s.is_empty() => {
                    let j = i.index(s.len());
                    s[j] = 0
                }
                Reshape::AddAxis => s.insert(0, 1),
                Reshape::Flatten => *s = vec![s.iter().product()],
                _ => s.push(1),
            }
            let want = s.iter().product::<usize>() * dtype_size(x.1);
            x.3.resize(want, 0);
            serialize(&t, &base.meta)
        }
        Mutation::NonFinite { tensor, at, value } => {
            let mut t = base.tensors.clone();
            let x = &mut t[tensor.index(base.tensors.len())];
            poke(x.1, &mut x.3, at.index(usize::MAX), *value);
            serialize(&t, &base.meta)
        }
        Mutation::StateStd { at, value } => {
            let mut t = base.tensors.clone();
            if let Some(x) = t.iter_mut().find(|x| x.0 == "cedm.state_std") {
                let n = x.3.len() / dtype_size(x.1);
                match at {
                    Some(i) => poke(x.1, &mut x.3, i.index(n.max(1)), *value),
                    None => (0..n).for_each(|i| poke(x.1, &mut x.3, i, *value)),
                }
            }
            serialize(&t, &base.meta)
        }
        Mutation::DropTensor(i) => {
            let mut t = base.tensors.clone();
            t.remove(i.index(t.len()));
            serialize(&t, &base.meta)
        }
        Mutation::DropMeta(i) => {
            let mut md = base.meta.clone();
            let mut keys: Vec<String> = md.keys().cloned().collect();
            keys.sort();
            md.remove(&keys[i.index(keys.len())]);
            serialize(&base.tensors, &md)
        }
        Mutation::Config { field, value } => {
            let cfg = base.config();
            let mut keys: Vec<&String> = cfg.keys().collect();
            keys.sort();
            let key = keys[field.index(keys.len())].clone();
            // the raw value text in place of the field's value, so that 1e400 and huge integers
            // reach the loader's own JSON parser as written
            let mut rest = cfg.clone();
            rest.remove(&key);
            let mut text = serde_json::to_string(&rest).expect("config JSON");
            text.pop(); // the closing brace
            let sep = if rest.is_empty() { "" } else { "," };
            let text = format!("{text}{sep}{key:?}:{}}}", value.text());
            let mut md = base.meta.clone();
            md.insert("config".into(), text);
            serialize(&base.tensors, &md)
        }
        Mutation::Several(ms) => ms.iter().fold(bytes, |b, m| match m {
            Mutation::Truncate(_)
            | Mutation::HeaderFlips(_)
            | Mutation::DataFlips(_)
            | Mutation::HeaderLength(_) => apply(base, m, b),
            _ => apply(base, m, base.bytes.clone()),
        }),
    }
}

/// The mutation with its indices resolved to tensor and field names (for failure reports).
fn describe(base: &Base, m: &Mutation) -> String {
    let tensor = |i: &Index| base.tensors[i.index(base.tensors.len())].0.clone();
    match m {
        Mutation::Offsets { tensor: t, .. }
        | Mutation::HeaderDtype { tensor: t, .. }
        | Mutation::HeaderShape { tensor: t, .. } => {
            format!("{m:?} on '{}'", header_tensor(&base.header, t))
        }
        Mutation::Dtype { tensor: t, .. }
        | Mutation::Reshape { tensor: t, .. }
        | Mutation::NonFinite { tensor: t, .. }
        | Mutation::DropTensor(t) => format!("{m:?} on '{}'", tensor(t)),
        Mutation::Config { field, value } => {
            let cfg = base.config();
            let mut keys: Vec<&String> = cfg.keys().collect();
            keys.sort();
            format!(
                "config '{}' = {}",
                keys[field.index(keys.len())],
                value.text()
            )
        }
        Mutation::Several(ms) => ms
            .iter()
            .map(|m| describe(base, m))
            .collect::<Vec<_>>()
            .join(" then "),
        _ => format!("{m:?}"),
    }
}

/// The property: a typed error with a message, or a model that steps to finite actions or a
/// typed error.
fn check(bytes: &[u8]) -> Result<(), TestCaseError> {
    let model = match Model::from_bytes(bytes) {
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(msg.len() > 10, "terse error {msg:?} for {e:?}");
            return Ok(());
        }
        Ok(m) => m,
    };
    let spec = model.spec();
    let obs: Vec<f32> = model.state_mean().to_vec();
    prop_assert_eq!(obs.len(), spec.state_dim);
    for mode in [StepMode::Stream, StepMode::Window] {
        let mut p = model.policy_with(mode);
        for t in 0..spec.context_len.min(8) + 2 {
            let o: Vec<f32> = obs.iter().map(|v| v + t as f32 * 0.01).collect();
            match p.step(&o, 1.0) {
                Ok(a) => {
                    prop_assert_eq!(a.len(), spec.act_dim);
                    prop_assert!(a.iter().all(|v| v.is_finite()), "non-finite action {a:?}");
                }
                Err(e) => {
                    prop_assert!(!e.to_string().is_empty());
                    break;
                }
            }
        }
    }
    Ok(())
}

fn fuzz_bases(name: &str, weight: u32, bases: Vec<Base>) {
    let n = bases.len();
    fuzz::run(name, weight, (0..n, mutation()), |(i, m)| {
        let base = &bases[i];
        let bytes = apply(base, &m, base.bytes.clone());
        fuzz::no_panic(|| check(&bytes))
            .map_err(|e| TestCaseError::fail(format!("{} {}: {e}", base.name, describe(base, &m))))
    });
}

#[test]
fn fuzz_policy_loader_corpus() {
    fuzz_bases("policy_loader_corpus", 1, corpus_bases());
}

#[test]
fn fuzz_policy_loader_zoo() {
    fuzz_bases("policy_loader_zoo", 4, zoo_bases());
}

#[test]
fn every_seed_loads_and_steps() {
    for b in corpus_bases().into_iter().chain(zoo_bases()) {
        Model::from_bytes(&b.bytes).unwrap_or_else(|e| panic!("{}: {e}", b.name));
        check(&b.bytes).unwrap_or_else(|e| panic!("{}: {e}", b.name));
        // the rebuild path itself keeps a file loadable, so what breaks a case is its mutation
        let again = serialize(&b.tensors, &b.meta);
        Model::from_bytes(&again).unwrap_or_else(|e| panic!("{} rebuilt: {e}", b.name));
        let header_only = assemble(&b.header, &b.bytes[b.data_start..]);
        Model::from_bytes(&header_only).unwrap_or_else(|e| panic!("{} reassembled: {e}", b.name));
    }
}

// Regressions: each crash the fuzzer found, as a plain test.

/// Found by `fuzz_policy_loader_*`: a config size of `u64::MAX` (`n_layer`, `d_state`,
/// `dt_rank`, ...) panicked with "capacity overflow" or "attempt to add with overflow" in the
/// architectures' constructors, or aborted on a failed allocation; now refused by name.
#[test]
fn regression_huge_config_sizes_are_refused() {
    let fields = [
        "n_layer",
        "hidden_size",
        "n_inner",
        "max_ep_len",
        "d_inner",
        "d_state",
        "d_conv",
        "dt_rank",
        "conv_window",
        "target_len",
    ];
    for base in corpus_bases() {
        let cfg = base.config();
        let mut keys: Vec<&String> = cfg.keys().collect();
        keys.sort();
        for f in fields {
            let Some(i) = keys.iter().position(|k| *k == f) else {
                continue;
            };
            for value in [Json::Huge, Json::Int(1 << 40)] {
                // an Index that resolves to key i of n (proptest's Index scales by 2^64 / n)
                let field = index_of(i, keys.len());
                let m = Mutation::Config { field, value };
                let bytes = apply(&base, &m, base.bytes.clone());
                match Model::from_bytes(&bytes) {
                    Err(e) => assert!(e.to_string().contains(f), "{}: {f}: {e}", base.name),
                    Ok(_) => panic!("{}: {} was accepted", base.name, describe(&base, &m)),
                }
            }
        }
    }
}

/// The `Index` that resolves to `i` of `n`.
fn index_of(i: usize, n: usize) -> Index {
    use proptest::strategy::ValueTree;
    let mut runner = proptest::test_runner::TestRunner::deterministic();
    loop {
        let x = any::<Index>()
            .new_tree(&mut runner)
            .expect("an Index")
            .current();
        if x.index(n) == i {
            return x;
        }
    }
}

/// Found by `fuzz_policy_loader_*`: a DT with `context_len = 1` (a valid config the exporter
/// writes) panicked in its stream step ("slice index starts at 24 but ends at 16") from the
/// second step on. A one-step window of DT, DC and DMamba now steps, in both modes, to the
/// PyTorch reference's actions (tests/fuzz-corpus/k1/, f16 storage, so the f16 bound).
#[test]
fn regression_one_step_window_matches_the_reference() {
    use cedm_runtime::{Feed, replay};
    for stem in ["dt_hopper", "dc_hopper", "dmamba_hopper"] {
        let model = Model::from_bytes(&corpus(&format!("k1/{stem}.f16.policy.safetensors")))
            .unwrap_or_else(|e| panic!("{stem}: {e}"));
        assert_eq!(model.spec().context_len, 1);
        let g = cedm_tests::read_arrays(&corpus(&format!("k1/{stem}.golden.safetensors")));
        let get = |k: &str| g[k].0.as_slice();
        let (obs, act, rew) = (get("observations"), get("actions"), get("rewards"));
        for mode in [StepMode::Stream, StepMode::Window] {
            for (feed, key) in [
                (Feed::Recorded, "expected_recorded"),
                (Feed::Own, "expected_own"),
            ] {
                let expected = get(key);
                let mut out = vec![0.0f32; expected.len()];
                let mut p = model.policy_with(mode);
                let steps = replay(&mut p, obs, act, rew, feed, &mut out).expect("replay");
                assert_eq!(steps * model.spec().act_dim, expected.len());
                let (worst, i, ..) = cedm_tests::max_diff(&out, expected);
                assert!(worst <= 5e-3, "{stem} {mode:?} {feed:?}: {worst} at {i}");
            }
        }
    }
}

/// The same crash at its source: `dt::Dt`'s own stream scratch with a one-step window (its
/// sliding branch needs two steps to keep one).
#[test]
fn regression_dt_stream_scratch_with_one_step_window() {
    use cedm_runtime::{Context, Slot};
    let Model::Dt(dt) =
        Model::from_bytes(&corpus("k1/dt_hopper.f16.policy.safetensors")).expect("loads")
    else {
        panic!("not a DT")
    };
    let mut scratch = dt.scratch(StepMode::Stream);
    let mut ctx = Context::new(dt.common().spec.context_len);
    let mut action = vec![0.0f32; dt.common().spec.act_dim];
    for t in 0..3 {
        let mut slot = Slot::ZERO;
        slot.timestep = t;
        ctx.begin_step(slot);
        dt.forward(&ctx, &mut scratch, &mut action);
        ctx.set_current_action(&action);
    }
}
