//! `make soak`: one policy stepped a million times in its MuJoCo task, closed loop, episode
//! after episode, reporting resident memory and policy-step latency per window, then whether
//! memory grew or latency drifted between the first window and the last.
//!
//! ```text
//! soak [--policy FILE] [--steps N] [--window N] [--seed S]
//!      [--max-rss-growth-kib K] [--max-p50-drift R]
//! ```
//!
//! Defaults: zoo/hopper-medium/dt.safetensors, 1000000 steps, windows of a tenth of the run (at
//! most 100000 steps), reset seeds from 0.
//!
//! * Memory: `VmRSS` from /proc/self/status at the end of each window. The first window is the
//!   warm-up (MuJoCo, the policy, the allocator's first arenas), so growth is measured from its
//!   end to the last window's end; more than `--max-rss-growth-kib` (default 1024 KiB) fails.
//! * Latency: each `Policy::step` timed with `Instant` (the env step not included), p50, p99
//!   and max per window; the last window's p50 over the first's is the drift, and more than
//!   `--max-p50-drift` (default 1.5) fails. The per-window sample buffer is allocated once.
//! * Episodes end as `cedm rollout` ends them (terminated, truncated, target exhausted, the
//!   timestep embedding's `max_ep_len`); a step refused for any other reason (a non-finite
//!   observation from an unstable state, MuJoCo's own errors) is counted as a fault and the
//!   episode restarts, so a long run goes on; faults are printed at the end.
//!
//! Exit status: 0 when neither bound is exceeded, 1 when one is, 2 on a usage or load error.

#![forbid(unsafe_code)]

use std::process::ExitCode;
use std::time::Instant;

use cedm_models::Model;
use cedm_runtime::{SequenceModel, StepError};
use cedm_sim::{Env, Locomotion, Task};

struct Args {
    policy: String,
    steps: u64,
    window: u64,
    seed: u64,
    max_rss_growth_kib: u64,
    max_p50_drift: f64,
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        policy: "zoo/hopper-medium/dt.safetensors".into(),
        steps: 1_000_000,
        window: 0,
        seed: 0,
        max_rss_growth_kib: 1024,
        max_p50_drift: 1.5,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        let num = |v: String| -> Result<u64, String> {
            v.parse()
                .map_err(|_| format!("{flag} {v}: give a whole number"))
        };
        match flag.as_str() {
            "--policy" => a.policy = value()?,
            "--steps" => a.steps = num(value()?)?,
            "--window" => {
                a.window = num(value()?)?;
                if a.window == 0 {
                    return Err("--window must be positive".into());
                }
            }
            "--seed" => a.seed = num(value()?)?,
            "--max-rss-growth-kib" => a.max_rss_growth_kib = num(value()?)?,
            "--max-p50-drift" => {
                let v = value()?;
                a.max_p50_drift = v
                    .parse()
                    .ok()
                    .filter(|r: &f64| r.is_finite() && *r >= 1.0)
                    .ok_or(format!("--max-p50-drift {v}: give a ratio of 1 or more"))?;
            }
            "-h" | "--help" => {
                return Err(
                    "usage: soak [--policy FILE] [--steps N] [--window N] [--seed S] \
                     [--max-rss-growth-kib K] [--max-p50-drift R]"
                        .into(),
                );
            }
            f => return Err(format!("unknown argument {f}; see --help")),
        }
    }
    if a.window == 0 {
        // a tenth of the run, at most 100k steps
        a.window = (a.steps / 10).clamp(1, 100_000);
    }
    if a.steps == 0 {
        return Err("--steps must be positive".into());
    }
    if a.window > 10_000_000 {
        return Err(format!(
            "--window {}: at most 10000000 (its samples are kept)",
            a.window
        ));
    }
    if a.steps < 2 * a.window {
        return Err(format!(
            "--steps {} is under two windows of {}: nothing to compare the first window with",
            a.steps, a.window
        ));
    }
    Ok(a)
}

/// `VmRSS` in KiB.
fn rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// One window's figures.
#[derive(Clone, Copy)]
struct Window {
    rss_kib: Option<u64>,
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
}

fn summarise(ns: &mut [u32]) -> (f64, f64, f64) {
    ns.sort_unstable();
    let q = |p: f64| ns[((ns.len() - 1) as f64 * p).round() as usize] as f64 / 1e3;
    (q(0.5), q(0.99), q(1.0))
}

fn main() -> ExitCode {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("soak: {e}");
            return ExitCode::from(2);
        }
    };
    match soak(&args) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("soak: {e}");
            ExitCode::from(2)
        }
    }
}

fn soak(args: &Args) -> Result<bool, String> {
    let model = Model::from_path(&args.policy).map_err(|e| format!("{e}"))?;
    let task = Task::from_name(&model.config().env).map_err(|e| format!("{e}"))?;
    let mut env = Locomotion::new(task).map_err(|e| format!("{e}"))?;
    let sp = env.spec();
    let spec = model.spec();
    if (sp.obs_dim, sp.act_dim) != (spec.state_dim, spec.act_dim) {
        return Err(format!(
            "{}: the policy's dims do not match {}",
            args.policy,
            task.name()
        ));
    }
    println!(
        "soak: {} ({:?}, {}) in {}, {} steps, windows of {}, seed {}",
        args.policy,
        model.config().arch,
        model.config().env,
        task.name(),
        args.steps,
        args.window,
        args.seed
    );
    let mut policy = model.policy();
    let mut obs32 = vec![0.0f32; sp.obs_dim];
    let mut act64 = vec![0.0f64; sp.act_dim];
    let mut samples: Vec<u32> = Vec::with_capacity(args.window as usize);
    let mut windows: Vec<Window> = Vec::new();
    let (mut episodes, mut faults, mut last_fault) = (0u64, 0u64, String::new());
    let mut fresh = true;
    let mut last_reward = 0.0f64;
    let started = Instant::now();
    for step in 0..args.steps {
        if fresh {
            let o = env.reset(args.seed.wrapping_add(episodes));
            obs32.iter_mut().zip(o).for_each(|(d, &v)| *d = v as f32);
            policy.reset();
            last_reward = 0.0;
            episodes += 1;
        }
        let t0 = Instant::now();
        let r = policy.step(&obs32, last_reward);
        let ns = t0.elapsed().as_nanos().min(u32::MAX as u128) as u32;
        // every arm below says whether the next step starts a new episode
        fresh = match r {
            Ok(a) => {
                samples.push(ns);
                act64.iter_mut().zip(a).for_each(|(d, &v)| *d = v as f64);
                match env.step(&act64) {
                    Ok(s) => {
                        last_reward = s.reward;
                        obs32
                            .iter_mut()
                            .zip(s.obs)
                            .for_each(|(d, &v)| *d = v as f32);
                        s.terminated || s.truncated
                    }
                    Err(e) => {
                        faults += 1;
                        last_fault = format!("env step: {e}");
                        true
                    }
                }
            }
            Err(StepError::TargetExhausted { .. } | StepError::EpisodeOver { .. }) => true,
            Err(e) => {
                faults += 1;
                last_fault = format!("policy step: {e}");
                true
            }
        };
        if (step + 1) % args.window == 0 || step + 1 == args.steps {
            let (p50_us, p99_us, max_us) = if samples.is_empty() {
                (f64::NAN, f64::NAN, f64::NAN)
            } else {
                summarise(&mut samples)
            };
            let w = Window {
                rss_kib: rss_kib(),
                p50_us,
                p99_us,
                max_us,
            };
            println!(
                "window {:2}: steps to {:8}  episodes {:6}  rss {:>8} KiB  policy step p50 {:7.2} us  p99 {:7.2} us  max {:8.1} us",
                windows.len() + 1,
                step + 1,
                episodes,
                w.rss_kib.map_or("?".into(), |v| v.to_string()),
                w.p50_us,
                w.p99_us,
                w.max_us
            );
            windows.push(w);
            samples.clear();
        }
    }
    let secs = started.elapsed().as_secs_f64();
    let (first, last) = (windows[0], windows[windows.len() - 1]);
    println!(
        "{} steps in {secs:.1} s ({:.0} steps/s), {episodes} episodes, {faults} faults{}",
        args.steps,
        args.steps as f64 / secs,
        if faults > 0 {
            format!(" (last: {last_fault})")
        } else {
            String::new()
        }
    );
    let mut ok = true;
    match (first.rss_kib, last.rss_kib) {
        (Some(a), Some(b)) => {
            let growth = b as i64 - a as i64;
            let grew = growth > args.max_rss_growth_kib as i64;
            ok &= !grew;
            println!(
                "memory: rss {a} KiB after window 1, {b} KiB after window {}: {growth:+} KiB ({}; bound {} KiB)",
                windows.len(),
                if grew { "GREW" } else { "no growth" },
                args.max_rss_growth_kib
            );
        }
        _ => println!("memory: /proc/self/status has no VmRSS here; not checked"),
    }
    let drift = last.p50_us / first.p50_us;
    // a NaN ratio (a window with no step) counts as drift
    let drifted = drift.is_nan() || drift > args.max_p50_drift;
    ok &= !drifted;
    println!(
        "latency: p50 {:.2} us in window 1, {:.2} us in window {}: x{drift:.3} ({}; bound x{}); p99 {:.2} -> {:.2} us",
        first.p50_us,
        last.p50_us,
        windows.len(),
        if drifted { "DRIFTED" } else { "no drift" },
        args.max_p50_drift,
        first.p99_us,
        last.p99_us
    );
    println!("soak: {}", if ok { "PASS" } else { "FAIL" });
    Ok(ok)
}
