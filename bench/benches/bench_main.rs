//! `make bench`: the latency of one policy step (windowed, K = 20, context full) and of one
//! MuJoCo env step. Policies come from the golden files (`make golden`).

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
        ("dt_halfcheetah", "f16", StepMode::Window),
        ("dc_hopper", "f32", StepMode::Window),
        ("dc_hopper", "f32", StepMode::Stream),
        ("cedc_walker2d", "f32", StepMode::Window),
        ("cedc_walker2d", "f32", StepMode::Stream),
        ("dmamba_hopper", "f32", StepMode::Window),
        ("cedmamba_halfcheetah", "f32", StepMode::Window),
    ];
    for (stem, dtype, mode) in cases {
        let model = Model::from_bytes(&golden_bytes(&format!("{stem}.{dtype}.policy.safetensors")))
            .expect("policy");
        let s = model.spec().state_dim;
        let mut policy = model.policy_with(mode);
        let obs: Vec<f32> = (0..s).map(|i| (i as f32 * 0.3).sin()).collect();
        // fill the window so every step runs the full K = 20 steps
        for _ in 0..25 {
            policy.step(&obs, 1.0).expect("step");
        }
        let mode_name = if mode == StepMode::Window {
            "window"
        } else {
            "stream"
        };
        g.bench_function(format!("{stem}/{mode_name}/cpu_f32_from_{dtype}"), |b| {
            b.iter(|| {
                if policy.t() >= 250 {
                    policy.reset();
                    for _ in 0..25 {
                        policy.step(&obs, 1.0).expect("step");
                    }
                }
                black_box(policy.step(black_box(&obs), 1.0).expect("step")[0])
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

criterion_group!(benches, policy_step, env_step);
criterion_main!(benches);
