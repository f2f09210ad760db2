//! The lean runtime (`cedm-models` loading a policy file, `cedm-runtime`'s `Policy` stepping it)
//! held to the candle oracle on random policies the goldens do not cover: random sizes (hidden
//! width, heads, layers, K, bins, DC's window, DMamba's E, N, conv width and R, state and action
//! dims), random weights written as the exporter writes a policy file, and random episodes
//! longer than K (so the window pads, then slides), the actions fed back at random.
//!
//! Every kernel path this CPU has, each step mode, and every storage dtype: f16- and
//! bf16-stored weights are compared with the oracle run on the same rounded weights (compute is
//! float32 on every path but one); the AVX512-BF16 products, which also round activations, get
//! a bound of their own. A fixed seed and a fixed number of cases: the same cases every run.

use std::sync::Mutex;

use cedm_models::cpu::{self, Path};
use cedm_models::{Model, StepMode};
mod common;

use common::{Act, Case, Episode, Family, Oracle, Storage};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestRng, TestRunner};

/// The kernel path is process-wide (`cpu::set_path`); the tests of this file take turns.
static PATH: Mutex<()> = Mutex::new(());

const SEED: [u8; 32] = *b"cedm-oracle issue 17 fixed seed!";

/// The bound on |lean - oracle| per action. Actions are tanh outputs in [-1, 1], so an absolute
/// bound is also one relative to the action's scale. Measured on an Intel Xeon with AVX-512 and
/// AVX512-BF16 (2026-12-18), over every path, mode and step: f32 files at most 1.7e-6 over the
/// cases run here and 2.8e-6 over 1,000 cases (DT's; DC and DMamba 5.7e-7); f16 and bf16 files,
/// against the oracle on the same rounded weights, 1.0e-6 here and 1.2e-6 over 400 cases. The
/// bound is about 2x the largest of these.
const TOL: f32 = 6e-6;

/// The AVX512-BF16 products round every input of a bf16-stored layer's product to bf16 too
/// (docs/format.md); the oracle does the same (`Oracle::with_bf16_products`). Then most cases
/// agree to 1e-7, and a few differ where one ulp of float32 upstream moves a value across a
/// bf16 rounding boundary: at most 9.1e-4 over the cases run here and 1.1e-3 over 400 (against
/// a float32 oracle it was 4.1e-2). The bound is about 3x.
const BF16_PRODUCTS_TOL: f32 = 3e-3;

fn case() -> impl Strategy<Value = Case> {
    let family = prop_oneof![Just(Family::Dt), Just(Family::Dc), Just(Family::Dmamba)];
    let act = prop_oneof![Just(Act::Relu), Just(Act::Gelu), Just(Act::GeluNew)];
    let dims = (
        1..=7usize,
        1..=4usize,
        1..=3usize,
        1..=6usize,
        1..=4usize,
        1..=10usize,
    );
    let dt = (1..=3usize, 2..=12usize, 1..=64usize, act);
    let dc = (4..=40usize, 2..=7usize);
    let mamba = (1..=48usize, 1..=8usize, 1..=5usize, 1..=6usize);
    (family, any::<bool>(), dims, dt, dc, mamba, any::<u64>()).prop_map(
        |(
            family,
            histogram,
            (s, a, layers, k, extra, bins),
            (heads, head_dim, inner, act),
            (hidden, w),
            (e, n, d_conv, r),
            seed,
        )| {
            let is_dt = family == Family::Dt;
            // at least 4 channels: a LayerNorm over 2 or 3 values is ill-conditioned (two
            // nearly equal values make `(x - mean) / sqrt(var + eps)` amplify one ulp of its
            // input 100-fold: 4.3e-5 between two correct forms at C = 2)
            let hidden = if is_dt {
                heads * head_dim.max(4usize.div_ceil(heads))
            } else {
                hidden
            };
            Case {
                family,
                histogram,
                state_dim: s,
                act_dim: a,
                hidden,
                n_layer: layers,
                // DC and DMamba: one "head" and a 4C MLP with exact GELU, hard-coded by their
                // references (and so written by the exporter)
                n_head: if is_dt { heads } else { 1 },
                n_inner: if is_dt { inner } else { 4 * hidden },
                act: if is_dt { act } else { Act::Gelu },
                context_len: k,
                n_bins: bins,
                conv_window: w,
                d_inner: e,
                d_state: n,
                d_conv,
                dt_rank: r,
                steps: k + extra,
                seed,
            }
        },
    )
}

/// A runner with a fixed seed per test (`SEED` mixed with the test's name) and no failure
/// files: the same cases every run.
fn runner(name: &str, cases: u32) -> TestRunner {
    let config = Config {
        cases,
        failure_persistence: None,
        ..Config::default()
    };
    let mut seed = SEED;
    for (s, b) in seed.iter_mut().zip(name.bytes()) {
        *s ^= b;
    }
    TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &seed))
}

/// The paths to run, and a line for each one this CPU lacks.
fn paths(want: &[Path]) -> Vec<Path> {
    want.iter()
        .copied()
        .filter(|p| {
            let ok = p.is_available();
            if !ok {
                println!(
                    "kernel path {} is not available on this CPU: skipped",
                    p.name()
                );
            }
            ok
        })
        .collect()
}

/// DC's stream is exact only where the newest state token's receptive field, `L (W - 1) + 1`
/// tokens, fits in the window after its first `L (W - 1)` positions: `3K - 2 >= L (W - 1)`, or
/// at `K = 1`, where the stream replays its one-step window every step. Measured over K 1..=6,
/// W 2..=7, L 1..=3: exactly those agreed with the oracle, and the others were off by up to
/// 2.5e-2, a bug this oracle found; `Dc::scratch` now gives the window form there, so every
/// case is compared in both modes (and `dc_stream_with_a_window_shorter_than_its_receptive_field`
/// holds the smallest failing one).
fn dc_stream_is_exact(case: &Case) -> bool {
    case.context_len == 1 || 3 * case.context_len - 2 >= case.n_layer * (case.conv_window - 1)
}

fn modes(case: &Case) -> &'static [StepMode] {
    match case.family {
        Family::Dmamba => &[StepMode::Window], // its one mode
        _ => &[StepMode::Window, StepMode::Stream],
    }
}

/// The oracle's action at every step of the episode, `(steps, A)`.
fn oracle_actions(case: &Case, storage: Storage, ep: &Episode) -> Vec<f32> {
    let sd = case.state_dict();
    let oracle = case.oracle(&sd, storage).expect("oracle weights");
    oracle_run(case, oracle, ep)
}

fn oracle_run(case: &Case, oracle: Oracle, ep: &Episode) -> Vec<f32> {
    (0..case.steps)
        .flat_map(|t| oracle.get_action(&ep.window(t)).expect("oracle forward"))
        .collect()
}

/// The largest difference of one path and mode from the oracle over the episode, after
/// checking each action against `tol`.
fn lean_vs_oracle(
    case: &Case,
    bytes: &[u8],
    ep: &Episode,
    want: &[f32],
    path: Path,
    mode: StepMode,
    tol: f32,
) -> Result<f32, TestCaseError> {
    cpu::set_path(path).map_err(|p| TestCaseError::fail(format!("{} unavailable", p.name())))?;
    // loaded after set_path: the bf16 products are decided at load
    let model = Model::from_bytes(bytes).map_err(|e| TestCaseError::fail(format!("load: {e}")))?;
    let (s, a) = (case.state_dim, case.act_dim);
    let mut policy = model.policy_with(mode);
    let mut worst = 0.0f32;
    for t in 0..case.steps {
        let reward = if t == 0 { 0.0 } else { ep.rewards[t - 1] };
        let got = policy
            .step(&ep.obs[t * s..(t + 1) * s], reward)
            .map_err(|e| TestCaseError::fail(format!("step {t}: {e}")))?
            .to_vec();
        for (i, (&x, &y)) in got.iter().zip(&want[t * a..(t + 1) * a]).enumerate() {
            let d = (x - y).abs();
            worst = worst.max(d);
            prop_assert!(
                d <= tol,
                "{case:?}\n{} {mode:?} step {t} dim {i}: lean {x} oracle {y} (diff {d:e} > {tol:e})",
                path.name()
            );
        }
        policy
            .feed_action(&ep.actions[t * a..(t + 1) * a])
            .map_err(|e| TestCaseError::fail(format!("feed {t}: {e}")))?;
    }
    Ok(worst)
}

fn run(name: &str, cases: u32, test: impl Fn(&Case) -> Result<f32, TestCaseError>) {
    let _turn = PATH.lock().unwrap_or_else(|e| e.into_inner());
    // the largest difference per family (DT, DC, DMamba) and how many cases each had
    let worst = std::cell::RefCell::new([(0.0f32, 0u32); 3]);
    let result = runner(name, cases).run(&case(), |c| {
        let w = test(&c)?;
        let mut all = worst.borrow_mut();
        let slot = &mut all[c.family as usize];
        *slot = (slot.0.max(w), slot.1 + 1);
        Ok(())
    });
    cpu::set_path(cpu::detect()).expect("the detected path");
    if let Err(e) = result {
        panic!("{name}: {e}");
    }
    let [dt, dc, dm] = *worst.borrow();
    println!(
        "{name}: {cases} cases, max |lean - oracle|: DT {:.2e} ({} cases), DC {:.2e} ({}), DMamba {:.2e} ({})",
        dt.0, dt.1, dc.0, dc.1, dm.0, dm.1
    );
}

#[test]
fn f32_policies_match_the_oracle_on_every_path_and_mode() {
    let all = paths(&Path::ALL);
    run("f32", 64, |case| {
        let ep = Episode::random(case);
        let want = oracle_actions(case, Storage::F32, &ep);
        let bytes = case.policy_file(&case.state_dict(), Storage::F32, &ep);
        let mut worst = 0.0f32;
        for &path in &all {
            for &mode in modes(case) {
                worst = worst.max(lean_vs_oracle(case, &bytes, &ep, &want, path, mode, TOL)?);
            }
        }
        // and the runtime's own reference forward (`predict_reference`, its plain kernels) at
        // every step
        let model = Model::from_bytes(&bytes).map_err(|e| TestCaseError::fail(format!("{e}")))?;
        let mut policy = model.policy_with(StepMode::Window);
        let s = case.state_dim;
        for t in 0..case.steps {
            let r = if t == 0 { 0.0 } else { ep.rewards[t - 1] };
            policy
                .step(&ep.obs[t * s..(t + 1) * s], r)
                .map_err(|e| TestCaseError::fail(format!("{e}")))?;
            let a = case.act_dim;
            let mut reference = vec![0.0f32; a];
            model.predict_reference(policy.context(), &mut reference);
            for (&x, &y) in reference.iter().zip(&want[t * a..(t + 1) * a]) {
                prop_assert!(
                    (x - y).abs() <= TOL,
                    "{case:?}\nreference forward step {t}: {x} vs oracle {y}"
                );
                worst = worst.max((x - y).abs());
            }
            policy
                .feed_action(&ep.actions[t * a..(t + 1) * a])
                .map_err(|e| TestCaseError::fail(format!("{e}")))?;
        }
        Ok(worst)
    });
}

/// f16 and bf16 storage: the weights are rounded once at load and the compute is float32, so
/// the oracle on the same rounded weights is held to the f32 bound, on every path whose
/// products are float32: all of them for f16 files (AVX512-BF16 runs an f16 file as AVX-512),
/// all but AVX512-BF16 for bf16 files (its bf16 products are the test below).
#[test]
fn f16_and_bf16_policies_match_the_oracle_on_their_rounded_weights() {
    let all = paths(&Path::ALL);
    run("f16 and bf16", 32, |case| {
        let ep = Episode::random(case);
        let mut worst = 0.0f32;
        for storage in [Storage::F16, Storage::Bf16] {
            let want = oracle_actions(case, storage, &ep);
            let bytes = case.policy_file(&case.state_dict(), storage, &ep);
            let f32_products = |p: &&Path| !(storage == Storage::Bf16 && **p == Path::Avx512Bf16);
            for &path in all.iter().filter(f32_products) {
                for &mode in modes(case) {
                    worst = worst.max(lean_vs_oracle(case, &bytes, &ep, &want, path, mode, TOL)?);
                }
            }
        }
        Ok(worst)
    });
}

/// The one path whose compute is not float32: a bf16-stored policy on AVX512-BF16 rounds each
/// product's inputs to bf16 as well. Held to the oracle on the same stored weights with the same
/// rounding of its products' inputs.
#[test]
fn bf16_products_stay_within_their_measured_bound() {
    let bf16_path = paths(&[Path::Avx512Bf16]);
    if bf16_path.is_empty() {
        return;
    }
    run("bf16 products", 32, |case| {
        let ep = Episode::random(case);
        let sd = case.state_dict();
        let oracle = case.oracle(&sd, Storage::Bf16).expect("oracle weights");
        let want = oracle_run(case, oracle.with_bf16_products(), &ep);
        let bytes = case.policy_file(&sd, Storage::Bf16, &ep);
        let mut worst = 0.0f32;
        for &mode in modes(case) {
            worst = worst.max(lean_vs_oracle(
                case,
                &bytes,
                &ep,
                &want,
                Path::Avx512Bf16,
                mode,
                BF16_PRODUCTS_TOL,
            )?);
        }
        Ok(worst)
    });
}

/// Found by this oracle: DC's streaming step (`StepMode::Stream`, what `Model::policy` gives)
/// was not exact when the window is shorter than the receptive field (`3K - 2 < L (W - 1)`, here
/// K 2, W 3, 3 layers): from step 1 it differed from the reference by 1.2e-2, while the window
/// mode agreed to 1e-7 (with the references' W 6 and 3 layers, every K up to 5: 9.6e-3 at K 5,
/// 2.5e-2 at K 4). `Dc::scratch` now gives the window form for such a config in either mode.
#[test]
fn dc_stream_with_a_window_shorter_than_its_receptive_field() {
    let case = Case {
        family: Family::Dc,
        histogram: false,
        state_dim: 1,
        act_dim: 1,
        hidden: 3,
        n_layer: 3,
        n_head: 1,
        n_inner: 12,
        act: Act::Gelu,
        context_len: 2,
        n_bins: 1,
        conv_window: 3,
        d_inner: 1,
        d_state: 1,
        d_conv: 1,
        dt_rank: 1,
        steps: 3,
        seed: 0,
    };
    assert!(!dc_stream_is_exact(&case));
    let _turn = PATH.lock().unwrap_or_else(|e| e.into_inner());
    let ep = Episode::random(&case);
    let want = oracle_actions(&case, Storage::F32, &ep);
    let bytes = case.policy_file(&case.state_dict(), Storage::F32, &ep);
    let path = cpu::detect();
    for mode in [StepMode::Window, StepMode::Stream] {
        if let Err(e) = lean_vs_oracle(&case, &bytes, &ep, &want, path, mode, TOL) {
            panic!("{e}");
        }
    }
}
