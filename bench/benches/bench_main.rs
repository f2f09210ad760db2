//! `make bench`: the latency of one policy step (context full; windowed and streaming, from f32
//! and f16 files; K = 20 for every kind, and K = 50 and 100 from `target/golden/k50`, `k100`),
//! of each kernel at the shapes a step uses on every kernel path the CPU has, and of one MuJoCo
//! env step. Policies come from the golden files (`make golden`; `make bench` adds the long
//! ones). K = 100 is also the runtime's capacity (`cedm_runtime::K_MAX`).

use std::hint::black_box;

use cedm_models::{Model, StepMode};
use cedm_runtime::SequenceModel;
use cedm_sim::{Env, Locomotion, Task};
use cedm_tests::golden_bytes;
use criterion::{Criterion, criterion_group, criterion_main};

fn policy_step(c: &mut Criterion) {
    let mut g = c.benchmark_group("policy_step");
    let cases = [
        ("dt_hopper", "f32", StepMode::Window),
        ("dt_hopper", "f32", StepMode::Stream),
        ("cedt_hopper", "f32", StepMode::Window),
        ("cedt_hopper", "f32", StepMode::Stream),
        ("dt_hopper", "f16", StepMode::Window),
        ("dt_hopper", "bf16", StepMode::Window),
        ("dt_halfcheetah", "f16", StepMode::Window),
        ("dc_hopper", "f32", StepMode::Window),
        ("dc_hopper", "f32", StepMode::Stream),
        ("dc_hopper", "f16", StepMode::Stream),
        ("cedc_walker2d", "f32", StepMode::Window),
        ("cedc_walker2d", "f32", StepMode::Stream),
        ("dmamba_hopper", "f32", StepMode::Window),
        ("dmamba_hopper", "f16", StepMode::Window),
        ("cedmamba_halfcheetah", "f32", StepMode::Window),
        ("cedmamba_halfcheetah", "f16", StepMode::Window),
    ];
    // longer contexts: every kind at K = 50 and 100, f32 and f16, each step mode it has
    let mut long = Vec::new();
    for k in ["k50", "k100"] {
        for stem in ["dt", "cedt", "dc", "cedc", "dmamba", "cedmamba"] {
            for dtype in ["f32", "f16"] {
                long.push((format!("{k}/{stem}_hopper"), dtype, StepMode::Window));
                if !stem.ends_with("mamba") {
                    long.push((format!("{k}/{stem}_hopper"), dtype, StepMode::Stream));
                }
            }
        }
    }
    let k20 = cases.iter().map(|&(s, d, m)| (String::from(s), d, m));
    for (stem, dtype, mode) in k20.chain(long) {
        let model = Model::from_bytes(&golden_bytes(&format!("{stem}.{dtype}.policy.safetensors")))
            .expect("policy");
        let k = model.config().context_len;
        let s = model.spec().state_dim;
        let mut policy = model.policy_with(mode);
        let obs: Vec<f32> = (0..s).map(|i| (i as f32 * 0.3).sin()).collect();
        // fill the window so every step runs the full K steps
        for _ in 0..k + 5 {
            policy.step(&obs, 1.0).expect("step");
        }
        let mode_name = if mode == StepMode::Window {
            "window"
        } else {
            "stream"
        };
        let name = stem.rsplit('/').next().unwrap_or(&stem);
        g.bench_function(
            format!("{name}/k{k}/{mode_name}/cpu_f32_from_{dtype}"),
            |b| {
                b.iter(|| {
                    if policy.t() >= 250 {
                        policy.reset();
                        for _ in 0..k + 5 {
                            policy.step(&obs, 1.0).expect("step");
                        }
                    }
                    black_box(policy.step(black_box(&obs), 1.0).expect("step")[0])
                })
            },
        );
    }
    g.finish();
}

/// Each kernel at the shapes a step uses (K = 20: 59 tokens, H = 128, inner 512, DMamba
/// E = 256, N = 16), on every path this CPU has (on avx512-bf16 only the products differ).
fn kernels(c: &mut Criterion) {
    use cedm_models::cpu;
    use cedm_models::format::Activation;
    use cedm_models::kernels as k;
    use cedm_models::layers::{LayerNorm, Linear};
    let mut g = c.benchmark_group("kernel");
    let v = |n: usize| -> Vec<f32> { (0..n).map(|i| (i as f32 * 0.37).sin()).collect() };
    for path in cpu::available() {
        let p = path.name();
        for (rows, n_in, n_out) in [
            (59, 128, 384),
            (59, 128, 128),
            (59, 128, 512),
            (59, 512, 128),
            (3, 128, 512),
            (1, 128, 512),
            (1, 512, 128),
            (59, 128, 256),
            (59, 256, 40),
        ] {
            let l = Linear::new(v(n_in * n_out), v(n_out), n_in, n_out);
            // the bf16 path's products need the layer's bf16 panels (a bf16-stored weight)
            let l = if path == cpu::Path::Avx512Bf16 {
                l.with_bf16()
            } else {
                l
            };
            let x = v(rows * n_in);
            let mut out = vec![0.0; rows * n_out];
            let dtype = if path == cpu::Path::Avx512Bf16 {
                "bf16"
            } else {
                "f32"
            };
            g.bench_function(format!("linear_{rows}x{n_in}x{n_out}/{p}_{dtype}"), |b| {
                b.iter(|| k::linear_on(path, black_box(&x), rows, &l, &mut out))
            });
        }
        if path == cpu::Path::Avx512Bf16 {
            continue; // every other kernel is the avx512 one
        }
        // DT's attention: one head of 128 for each of 59 rows over the keys up to it
        let (d, t) = (128, 59);
        let (q, kv) = (v(t * d), v(t * 2 * d));
        let (mut scores, mut att) = (vec![0.0; t], vec![0.0; d]);
        g.bench_function(format!("attend_59x128/{p}_f32"), |b| {
            b.iter(|| {
                for i in 0..t {
                    k::attend_on(
                        path,
                        k::Attend {
                            q: black_box(&q[i * d..(i + 1) * d]),
                            kv: &kv,
                            stride: 2 * d,
                            k_off: 0,
                            v_off: d,
                            d,
                            n: i + 1,
                            scale: (d as f32).sqrt(),
                            scores: &mut scores,
                            out: &mut att,
                        },
                    )
                }
            })
        });
        let ln = LayerNorm {
            w: v(128),
            b: v(128),
            eps: 1e-5,
        };
        let mut x = v(59 * 128);
        g.bench_function(format!("layer_norm_59x128/{p}_f32"), |b| {
            b.iter(|| k::layer_norm_on(path, black_box(&mut x), 59, &ln))
        });
        for act in [Activation::Gelu, Activation::Relu] {
            let mut m = v(59 * 512);
            g.bench_function(format!("{act:?}_59x512/{p}_f32").to_lowercase(), |b| {
                b.iter(|| k::activate_on(path, black_box(&mut m), act))
            });
        }
        let mut sc = v(59);
        g.bench_function(format!("softmax_59/{p}_f32"), |b| {
            b.iter(|| k::softmax_on(path, black_box(&mut sc)))
        });
        let (t, e, n) = (59, 256, 16);
        let (delta, xs, bc, a_t, d) = (v(t * e), v(t * e), v(t * 40), v(n * e), v(e));
        let a_t: Vec<f32> = a_t.iter().map(|a| -a.abs() - 0.5).collect();
        let (mut h, mut y) = (vec![0.0; n * e], vec![0.0; t * e]);
        g.bench_function(format!("scan_59x256x16/{p}_f32"), |b| {
            b.iter(|| {
                k::scan_on(
                    path,
                    k::Scan {
                        t,
                        e,
                        n,
                        delta: &delta,
                        x: &xs,
                        bc: &bc[8..],
                        stride: 40,
                        a_t: &a_t,
                        d: &d,
                        h: &mut h,
                        y: &mut y,
                    },
                )
            })
        });
    }
    g.finish();
}

fn env_step(c: &mut Criterion) {
    let mut g = c.benchmark_group("env_step");
    for task in Task::ALL {
        let mut env = Locomotion::new(task).expect("env");
        let a = env.spec().act_dim;
        env.reset(0);
        let (mut t, mut seed) = (0usize, 0u64);
        let mut act = vec![0.0f64; a];
        g.bench_function(format!("{}/mujoco_3.17", task.name()), |b| {
            b.iter(|| {
                act.iter_mut()
                    .enumerate()
                    .for_each(|(i, v)| *v = 1.2 * (0.05 * t as f64 + 0.7 * i as f64).sin());
                t += 1;
                let done = {
                    let s = env.step(&act).expect("step");
                    s.terminated || s.truncated
                };
                if done {
                    seed += 1;
                    env.reset(seed);
                }
            })
        });
    }
    g.finish();
}

// 1 s of warm-up and 3 s of samples a bench (criterion's 3 and 5 would make `make bench` take
// about half an hour): thousands of samples for steps of microseconds to a few milliseconds
criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(std::time::Duration::from_secs(1))
        .measurement_time(std::time::Duration::from_secs(3));
    targets = policy_step, kernels, env_step
}
criterion_main!(benches);
