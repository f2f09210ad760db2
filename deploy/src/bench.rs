//! `cedm bench`: policy step latency on one pinned core, the context full, synthetic inputs.
//!
//! Pinning uses `sched_setaffinity` through `libc` (already in the dependency graph; one call,
//! no extra crate). The thread is pinned to `--core`, or else to the first CPU of the mask it
//! was started with, so `taskset -c N cedm bench ...` pins it to `N`. Allocations are counted
//! by this binary's global allocator (`cedm_count_alloc::Counting` in `main.rs`, the one the
//! allocation tests use), over every step of the timed loop (the refills after a reset
//! included).

use std::time::Instant;

use anyhow::{Context as _, Result, bail};
use cedm_count_alloc::allocations;
use cedm_models::cpu;
use cedm_models::{Model, StepMode};
use cedm_runtime::SequenceModel;
use clap::ValueEnum;

use crate::files::load_model;
use crate::out::emit;
use crate::stats::{Latency, p999_note};

/// How each step is computed (see `cedm_models::StepMode`).
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum ModeArg {
    /// The whole K-step window every step, as the references do.
    Window,
    /// Reuse what is exactly reusable from the last step (DC's new tokens, DT's cached keys).
    Stream,
}

/// Which kernels run.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum KernelsArg {
    /// The widest the CPU supports.
    Auto,
    /// Plain Rust, any CPU.
    Portable,
    /// AVX2 + FMA.
    Avx2,
    /// AVX-512F.
    Avx512,
    /// AVX-512F, with AVX512-BF16 products for bf16-stored weights.
    Avx512Bf16,
    /// aarch64 NEON (Raspberry Pi, Jetson, Graviton).
    Neon,
    /// NEON, with BFDOT products for bf16-stored weights (CPUs that report bf16).
    NeonBf16,
}

/// The most `--steps` (and `--warmup`) one `cedm bench` takes.
const MAX_STEPS: usize = 10_000_000;

/// The arguments of `cedm bench`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The policy .safetensors.
    #[arg(long)]
    pub policy: std::path::PathBuf,
    /// Timed steps (1 to 10,000,000).
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// How each step is computed.
    #[arg(long, value_enum, default_value_t = ModeArg::Window)]
    pub mode: ModeArg,
    /// The core to pin to (default: the first of the inherited affinity mask).
    #[arg(long)]
    pub core: Option<usize>,
    /// Which kernels run (one the CPU lacks is refused).
    #[arg(long, value_enum, default_value_t = KernelsArg::Auto)]
    pub kernels: KernelsArg,
    /// Untimed steps first (caches, branch predictors, CPU clocks).
    #[arg(long, default_value_t = 200)]
    pub warmup: usize,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Pin the calling thread to one core: `want`, or the first of its current mask.
fn pin(want: Option<usize>) -> Result<usize> {
    // SAFETY: `cpu_set_t` is plain data; all-zero is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let size = std::mem::size_of::<libc::cpu_set_t>();
    // SAFETY: `set` is a valid, writable `cpu_set_t` of `size` bytes; pid 0 is this thread.
    if unsafe { libc::sched_getaffinity(0, size, &mut set) } != 0 {
        bail!("sched_getaffinity: {}", std::io::Error::last_os_error());
    }
    let n = libc::CPU_SETSIZE as usize;
    // SAFETY: `CPU_ISSET` reads `set` (the inherited mask) at indices below `CPU_SETSIZE`.
    let allowed: Vec<usize> = (0..n)
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
        .collect();
    let core = match want {
        Some(c) => c,
        None => *allowed.first().context("empty affinity mask")?,
    };
    if !allowed.contains(&core) {
        bail!("--core {core}: this process may run on cores {allowed:?}; choose one of them");
    }
    // SAFETY: as above; `CPU_ZERO`/`CPU_SET` write only inside `set`, `core < CPU_SETSIZE`.
    unsafe {
        libc::CPU_ZERO(&mut set);
        libc::CPU_SET(core, &mut set);
        if libc::sched_setaffinity(0, size, &set) != 0 {
            bail!(
                "sched_setaffinity to core {core}: {}",
                std::io::Error::last_os_error()
            );
        }
    }
    Ok(core)
}

pub fn run(a: &Args) -> Result<()> {
    if a.steps == 0 {
        bail!("--steps must be at least 1");
    }
    // one latency sample is kept per step
    if a.steps > MAX_STEPS || a.warmup > MAX_STEPS {
        bail!(
            "--steps {} / --warmup {}: give at most {MAX_STEPS} each (run several benches for more)",
            a.steps,
            a.warmup
        );
    }
    let chosen = match a.kernels {
        KernelsArg::Auto => cpu::detect(),
        KernelsArg::Portable => cpu::Path::Portable,
        KernelsArg::Avx2 => cpu::Path::Avx2,
        KernelsArg::Avx512 => cpu::Path::Avx512,
        KernelsArg::Avx512Bf16 => cpu::Path::Avx512Bf16,
        KernelsArg::Neon => cpu::Path::Neon,
        KernelsArg::NeonBf16 => cpu::Path::NeonBf16,
    };
    if let Err(p) = cpu::set_path(chosen) {
        bail!("this CPU cannot run the {} kernels", p.name());
    }
    let core = pin(a.core)?;
    let model = load_model(&a.policy)?;
    if chosen.has_bf16_products() && model.kernels() != chosen {
        eprintln!(
            "note: --kernels {} changes only bf16-stored weights, and {} stores none: \
             it runs the {} kernels",
            chosen.name(),
            a.policy.display(),
            model.kernels().name()
        );
    }
    let cfg = model.config();
    let k = cfg.context_len;
    let mode = match a.mode {
        ModeArg::Window => StepMode::Window,
        ModeArg::Stream => StepMode::Stream,
    };
    let mut policy = model.policy_with(mode);
    let s = model.spec().state_dim;
    let obs: Vec<Vec<f32>> = (0..64)
        .map(|t| {
            (0..s)
                .map(|i| (0.3 * i as f32 + 0.1 * t as f32).sin())
                .collect()
        })
        .collect();
    // an episode runs to `horizon` steps, then restarts and refills the window untimed
    let horizon = (cfg.max_ep_len.saturating_sub(1)).clamp(k + 2, 1000);
    let mut lat = Vec::with_capacity(a.steps);
    let mut i = 0usize;
    let mut step = |policy: &mut cedm_runtime::Policy<'_, Model>| -> Result<f32> {
        i += 1;
        Ok(policy.step(&obs[i % obs.len()], 1.0)?[0])
    };
    let refill = |policy: &mut cedm_runtime::Policy<'_, Model>,
                  step: &mut dyn FnMut(&mut cedm_runtime::Policy<'_, Model>) -> Result<f32>|
     -> Result<()> {
        policy.reset();
        for _ in 0..k {
            step(policy)?;
        }
        Ok(())
    };
    refill(&mut policy, &mut step)?;
    let mut sink = 0.0f32;
    for _ in 0..a.warmup {
        if policy.t() >= horizon {
            refill(&mut policy, &mut step)?;
        }
        sink += step(&mut policy)?;
    }
    let before = allocations();
    for _ in 0..a.steps {
        if policy.t() >= horizon {
            refill(&mut policy, &mut step)?;
        }
        let t0 = Instant::now();
        sink += std::hint::black_box(step(&mut policy)?);
        lat.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    let allocs = allocations() - before;
    if !sink.is_finite() {
        bail!("the policy produced a non-finite action");
    }
    let Latency {
        p50_us: p50,
        p99_us: p99,
        p999_us: p999,
        max_us: max,
        mean_us: mean,
    } = Latency::of_us(&mut lat);
    let per_step = allocs as f64 / a.steps as f64;
    // what ran: DMamba has only the window (its stream mode runs the window too)
    let (mode_name, mode_note) = match (a.mode, &model) {
        (ModeArg::Window, _) => ("window", ""),
        (ModeArg::Stream, Model::Dmamba(_)) => ("window", " (DMamba has no stream step)"),
        (ModeArg::Stream, _) => ("stream", ""),
    };
    if a.json {
        let v = serde_json::json!({
            "policy": a.policy.display().to_string(),
            "arch": cfg.arch.name(),
            "context_len": k,
            "hidden": cfg.hidden_size,
            "n_layer": cfg.n_layer,
            "mode": mode_name,
            "kernels": model.kernels().name(),
            "core": core,
            "steps": a.steps,
            "p50_us": p50,
            "p99_us": p99,
            "p999_us": p999,
            "max_us": max,
            "mean_us": mean,
            "allocations_per_step": per_step,
        });
        emit(&v.to_string())?;
    } else {
        emit(&format!(
            "{} ({}, K {k}, H {}, {} layers), {mode_name}{mode_note}, {} kernels, core {core}, \
             {} steps\n\
             p50 {p50:.1} us  p99 {p99:.1} us  p99.9 {p999:.1} us{}  max {max:.1} us  \
             mean {mean:.1} us  allocations/step {per_step}",
            a.policy.display(),
            cfg.arch.name(),
            cfg.hidden_size,
            cfg.n_layer,
            model.kernels().name(),
            a.steps,
            p999_note(a.steps)
        ))?;
    }
    Ok(())
}
