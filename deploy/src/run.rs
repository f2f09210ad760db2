//! `cedm run`: a policy closed loop in its MuJoCo task as a controller would run it, optionally
//! paced in real time, with step latency, schedule jitter, missed deadlines, memory and faults
//! measured (docs/deploy.md).
//!
//! The loop is `episode::closed_loop`, the one `rollout` and `eval` run; what makes it a
//! controller is its hook, [`Controller`]: the pacing, the budget, the faults and the safe
//! action. Unpaced and given no `--budget-us`, a run holds its steps to no budget, so with no
//! faulty input its episodes are `rollout`'s for the same seed, however loaded the machine.
//!
//! Pacing keeps an absolute schedule: the deadline of step `k` is `start + k * period`, so a
//! late step never pushes the later ones back. A step that overruns the next deadline is counted
//! as missed and the ticks it overran are skipped rather than run back to back.

use std::fmt::Write as _;
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use cedm_count_alloc::live_bytes;
use cedm_models::Model;
use cedm_runtime::{Policy, StepError};
use cedm_sim::{Env, Locomotion};
use clap::ValueEnum;
use serde::Serialize;

use crate::args::{ClosedLoopArgs, check_episodes};
use crate::episode::{self, End, Hook, closed_loop, obs_to_f32};
use crate::files::load_model;
use crate::interrupt::{self, Interrupted};
use crate::out::{count, emit, emit_json};
use crate::stats::{Latency, p999_note};

/// The largest values the flags accept: beyond them a run is a typo, not a plan (the episodes'
/// is `args::MAX_EPISODES`).
const MAX_HZ: f64 = 10_000.0;
/// Below 1 Hz a 1000-step episode takes over 16 minutes: a typo, not a controller.
const MIN_HZ: f64 = 1.0;
const MAX_BUDGET_US: u64 = 10_000_000;
const MAX_FAULTS: usize = 1_000_000;
/// Sleep until this long before a deadline, then spin: `thread::sleep` overshoots by tens of
/// microseconds on an idle Linux machine and by more on a loaded one.
const SPIN: Duration = Duration::from_micros(500);

/// `cedm run`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    common: ClosedLoopArgs,
    /// Episodes to run.
    #[arg(long, default_value_t = 1)]
    episodes: usize,
    /// Pace the steps at the control rate (the env's control period unless --hz).
    #[arg(long)]
    realtime: bool,
    /// Control rate in Hz for --realtime (default: 1 / the env's control period, 125 Hz).
    #[arg(long)]
    hz: Option<f64>,
    /// Budget of one policy step in microseconds; a step over it is a fault, answered with the
    /// safe action. With --realtime the default is three quarters of the control period (the
    /// rest left to the simulator and the schedule); without it there is none unless given, so
    /// an unpaced run's episodes are `rollout`'s for the same seed, however loaded the machine.
    #[arg(long)]
    budget_us: Option<u64>,
    /// What is applied when a step faults: the last action again, or zeros.
    #[arg(long, value_enum, default_value_t = SafeAction::Hold)]
    safe_action: SafeAction,
    /// End the episode after this many faults in a row.
    #[arg(long, default_value_t = 10)]
    max_faults: usize,
    /// Testing: make every Nth observation NaN before the policy sees it.
    #[arg(long, hide = true)]
    inject_nan_every: Option<usize>,
    /// Testing: stall this many microseconds after each policy step (a slow simulator), so
    /// that a paced run misses deadlines for certain.
    #[arg(long, hide = true)]
    inject_stall_us: Option<u64>,
    /// Testing: stall this many microseconds inside each policy step's timing (a slow policy
    /// step, as on a loaded machine), so that a budget is overrun for certain.
    #[arg(long, hide = true)]
    inject_slow_step_us: Option<u64>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SafeAction {
    /// Apply the last action again.
    Hold,
    /// Apply zeros.
    Zero,
}

/// Fault counts by cause.
#[derive(Default, Debug, Clone, Copy, Serialize)]
struct Faults {
    /// A non-finite or wrong-length observation (a sensor or simulator NaN state).
    observation: usize,
    /// A policy step that took longer than the budget; its action was not used.
    over_budget: usize,
    /// The model produced a non-finite action.
    model_output: usize,
    /// MuJoCo raised a warning during the step (instability, contact overflow, ...).
    simulator_warning: usize,
}

impl Faults {
    fn total(&self) -> usize {
        self.observation + self.over_budget + self.model_output + self.simulator_warning
    }
    fn add(&mut self, o: &Faults) {
        self.observation += o.observation;
        self.over_budget += o.over_budget;
        self.model_output += o.model_output;
        self.simulator_warning += o.simulator_warning;
    }
}

/// An episode of `cedm run`: what `cedm rollout` reports, and the faults and missed deadlines.
#[derive(Serialize)]
struct RunEpisode {
    #[serde(flatten)]
    episode: episode::Episode,
    faults: Faults,
    missed_deadlines: usize,
}

/// What the run measured (docs/json.md).
#[derive(Serialize)]
struct Report {
    env: &'static str,
    /// The MuJoCo the episodes ran on: `3.17.0` or `2.2.2`.
    mujoco: &'static str,
    arch: &'static str,
    realtime: bool,
    hz: f64,
    /// The step budget in microseconds; `null` for an unpaced run given none.
    budget_us: Option<f64>,
    safe_action: SafeAction,
    max_faults: usize,
    episodes: Vec<RunEpisode>,
    steps: usize,
    return_mean: f64,
    /// Observation in to action out, every step.
    step_latency: Latency,
    /// How late each step began against its deadline (--realtime only).
    jitter: Option<Latency>,
    missed_deadlines: usize,
    faults: Faults,
    /// A signal stopped the run: `episodes` are those finished before it.
    interrupted: bool,
    /// VmRSS and VmHWM of this process at the end, from /proc/self/status.
    rss_kib: Option<u64>,
    peak_rss_kib: Option<u64>,
    /// What the loaded model holds, shared by every episode: the weights as f32, each layer's
    /// copy packed for the SIMD kernels, and the normalisation, bins and targets of the file.
    weight_bytes: usize,
    /// One episode's state: the Policy (context rings, return-to-go) plus its scratch buffers.
    episode_state_bytes: usize,
    /// Of which the scratch buffers on the heap.
    scratch_bytes: usize,
}

fn validate(a: &Args) -> Result<()> {
    check_episodes(a.episodes)?;
    if let Some(hz) = a.hz {
        if !(hz.is_finite() && (MIN_HZ..=MAX_HZ).contains(&hz)) {
            bail!("--hz {hz}: give a control rate of {MIN_HZ} to {MAX_HZ} Hz");
        }
        if !a.realtime {
            bail!("--hz paces a --realtime run; add --realtime or drop --hz");
        }
    }
    if let Some(b) = a.budget_us
        && !(1..=MAX_BUDGET_US).contains(&b)
    {
        bail!("--budget-us {b}: give 1 to {MAX_BUDGET_US} microseconds");
    }
    if !(1..=MAX_FAULTS).contains(&a.max_faults) {
        bail!(
            "--max-faults {}: give 1 to {MAX_FAULTS} consecutive faults",
            a.max_faults
        );
    }
    if a.inject_stall_us.is_some_and(|us| us > MAX_BUDGET_US)
        || a.inject_slow_step_us.is_some_and(|us| us > MAX_BUDGET_US)
    {
        bail!(
            "--inject-stall-us, --inject-slow-step-us: give at most {MAX_BUDGET_US} microseconds"
        );
    }
    if a.inject_nan_every == Some(0) {
        bail!("--inject-nan-every 0: give N >= 1 (every Nth observation becomes NaN)");
    }
    Ok(())
}

/// `VmRSS` and `VmHWM` in KiB (Linux only; `None` elsewhere).
fn rss_kib() -> (Option<u64>, Option<u64>) {
    let Ok(s) = std::fs::read_to_string("/proc/self/status") else {
        return (None, None);
    };
    let field = |name: &str| {
        s.lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// Sleep to just before `deadline`, then spin to it.
fn wait_until(deadline: Instant) {
    let now = Instant::now();
    if deadline > now + SPIN {
        std::thread::sleep(deadline - now - SPIN);
    }
    while Instant::now() < deadline {
        std::hint::spin_loop();
    }
}

/// One episode of a run as its controller sees it: [`Hook`] around each step of the closed
/// loop, recording into the run's latency and jitter samples.
struct Controller<'a> {
    a: &'a Args,
    period: Duration,
    /// `None`: no budget (unpaced, none asked for).
    budget: Option<Duration>,
    latency_ns: &'a mut Vec<u64>,
    jitter_ns: &'a mut Vec<u64>,
    faults: Faults,
    missed: usize,
    in_a_row: usize,
    /// The episode's start (its step 0) and the tick of the step to come.
    start: Instant,
    tick: u32,
}

impl Hook for Controller<'_> {
    fn before_step(&mut self, step: usize, obs: &mut [f32]) {
        if step == 0 {
            self.start = Instant::now();
        } else {
            self.tick += 1;
            // the last step overran this one's deadline: count it and skip to the first tick
            // still ahead (said here, before a step that runs: an episode's last step misses
            // nothing)
            let now = Instant::now();
            let deadline = self.start + self.period * self.tick;
            if self.a.realtime && now > deadline {
                let behind = (now - deadline).as_nanos() / self.period.as_nanos().max(1);
                self.missed += 1;
                self.tick = self.tick.saturating_add(behind as u32 + 1);
            }
        }
        if self.a.realtime {
            let deadline = self.start + self.period * self.tick;
            wait_until(deadline);
            let late = Instant::now().saturating_duration_since(deadline);
            self.jitter_ns.push(late.as_nanos() as u64);
        }
        if let Some(n) = self.a.inject_nan_every
            && (step + 1).is_multiple_of(n)
        {
            obs[0] = f32::NAN;
        }
    }

    fn in_time(&mut self, took: Duration) -> bool {
        let took = match self.a.inject_slow_step_us {
            Some(us) => {
                std::thread::sleep(Duration::from_micros(us));
                took + Duration::from_micros(us)
            }
            None => took,
        };
        let in_time = self.budget.is_none_or(|b| took <= b);
        if !in_time {
            self.faults.over_budget += 1;
        }
        in_time
    }

    fn refused(&mut self, err: StepError) -> Result<()> {
        match err {
            // the episode ends at the next step (`End::ModelFault`): the step is in the window
            StepError::ModelOutput { .. } => self.faults.model_output += 1,
            // a wrong-length or non-finite observation (or reward): the policy is unchanged
            _ => self.faults.observation += 1,
        }
        Ok(())
    }

    fn safe_action(&self, action: &mut [f32]) {
        if self.a.safe_action == SafeAction::Zero {
            action.fill(0.0);
        }
    }

    fn stepped(&mut self, took: Duration) {
        self.latency_ns.push(took.as_nanos() as u64);
        if let Some(us) = self.a.inject_stall_us {
            std::thread::sleep(Duration::from_micros(us));
        }
    }

    fn after_step(&mut self, _obs: &[f32], fault: bool, warned: bool) -> Option<End> {
        if warned {
            self.faults.simulator_warning += 1;
        }
        self.in_a_row = if fault || warned {
            self.in_a_row + 1
        } else {
            0
        };
        (self.in_a_row >= self.a.max_faults).then_some(End::Faults)
    }
}

pub fn run(a: &Args) -> Result<()> {
    validate(a)?;
    interrupt::watch()?;
    // what the model holds: the heap it took to load, less what the load freed again (the
    // file's bytes, the tensors before their transposes)
    let before = live_bytes();
    let model = load_model(&a.common.policy)?;
    let weight_bytes = (live_bytes() - before).max(0) as usize + size_of::<Model>();
    let task = a.common.task(&model)?;
    let mut e = Locomotion::on(task, a.common.mujoco.mujoco)?;
    let sp = e.spec();
    let hz = a.hz.unwrap_or(1.0 / sp.dt);
    let period = Duration::from_secs_f64(1.0 / hz);
    let budget = match (a.budget_us, a.realtime) {
        (Some(us), _) => Some(Duration::from_micros(us)),
        (None, true) => Some((period * 3 / 4).max(Duration::from_nanos(1))),
        (None, false) => None,
    };

    if a.realtime {
        eprintln!(
            "pacing at {hz} Hz: one step every {:.1} ms, up to {:.0} s an episode of {} steps",
            1e3 / hz,
            sp.max_steps as f64 / hz,
            sp.max_steps
        );
    }
    let mut policy = model.policy();
    let scratch_bytes = model.scratch().heap_bytes();
    let episode_state_bytes = size_of::<Policy<'_, Model>>() + scratch_bytes;
    // the samples of every step are kept from before the first step (each episode's loop
    // makes its own three small buffers at its start)
    let cap = a.episodes.saturating_mul(sp.max_steps).min(10_000_000);
    let mut latency_ns: Vec<u64> = Vec::with_capacity(cap);
    let mut jitter_ns: Vec<u64> = Vec::with_capacity(if a.realtime { cap } else { 0 });
    let mut episodes = Vec::with_capacity(a.episodes);
    // one uncounted step first, so the first measured one does not pay for page faults
    let mut obs32 = vec![0.0f32; sp.obs_dim];
    obs_to_f32(&mut obs32, e.reset(a.common.seed));
    let _ = policy.step(&obs32, 0.0);

    for i in 0..a.episodes as u64 {
        let seed = a.common.seed + i;
        policy.reset();
        let mut control = Controller {
            a,
            period,
            budget,
            latency_ns: &mut latency_ns,
            jitter_ns: &mut jitter_ns,
            faults: Faults::default(),
            missed: 0,
            in_a_row: 0,
            start: Instant::now(),
            tick: 0,
        };
        let episode = closed_loop(&mut policy, &mut e, seed, &mut control)?;
        if episode.end == End::Interrupted {
            break;
        }
        episodes.push(RunEpisode {
            episode,
            faults: control.faults,
            missed_deadlines: control.missed,
        });
    }

    let interrupted = episodes.len() < a.episodes;
    let mut faults = Faults::default();
    episodes.iter().for_each(|ep| faults.add(&ep.faults));
    let (rss, peak) = rss_kib();
    let report = Report {
        env: task.name(),
        mujoco: e.mujoco().version(),
        arch: model.config().arch.name(),
        realtime: a.realtime,
        hz,
        budget_us: budget.map(|b| b.as_secs_f64() * 1e6),
        safe_action: a.safe_action,
        max_faults: a.max_faults,
        steps: episodes.iter().map(|e| e.episode.steps).sum(),
        return_mean: episodes.iter().map(|e| e.episode.ret).sum::<f64>() / episodes.len() as f64,
        missed_deadlines: episodes.iter().map(|e| e.missed_deadlines).sum(),
        episodes,
        step_latency: Latency::of_ns(&mut latency_ns),
        jitter: a.realtime.then(|| Latency::of_ns(&mut jitter_ns)),
        faults,
        interrupted,
        rss_kib: rss,
        peak_rss_kib: peak,
        weight_bytes,
        episode_state_bytes,
        scratch_bytes,
    };
    print_report(&report, a.common.json)?;
    if interrupted {
        return Err(Interrupted {
            finished: report.episodes.len(),
            asked: a.episodes,
            what: "episodes",
            reported: "the report above covers those",
        }
        .into());
    }
    Ok(())
}

fn print_report(r: &Report, json: bool) -> Result<()> {
    if json {
        return emit_json(r);
    }
    let mut o = String::new();
    for ep in &r.episodes {
        writeln!(
            o,
            "episode seed {:>3}: {:>4} steps ({}), return {:>9.2}, faults {}, missed deadlines {}",
            ep.episode.seed,
            ep.episode.steps,
            ep.episode.end,
            ep.episode.ret,
            ep.faults.total(),
            ep.missed_deadlines
        )?;
    }
    let l = &r.step_latency;
    writeln!(
        o,
        "{} of {} ({}, MuJoCo {}), {}{}",
        count(r.episodes.len(), "episode"),
        r.env,
        r.arch,
        r.mujoco,
        count(r.steps, "step"),
        if r.realtime {
            format!(" paced at {:.1} Hz", r.hz)
        } else {
            " unpaced".to_string()
        }
    )?;
    writeln!(
        o,
        "step latency (observation to action): p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us{}, max {:.1} us ({})",
        l.p50_us,
        l.p99_us,
        l.p999_us,
        p999_note(r.steps),
        l.max_us,
        match r.budget_us {
            Some(b) => format!("budget {b:.0} us"),
            None => "no budget: unpaced, and no --budget-us".to_string(),
        }
    )?;
    if let Some(j) = &r.jitter {
        writeln!(
            o,
            "jitter against the schedule: p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us{}, max {:.1} us; missed deadlines {}",
            j.p50_us,
            j.p99_us,
            j.p999_us,
            p999_note(r.steps),
            j.max_us,
            r.missed_deadlines
        )?;
    }
    let f = &r.faults;
    writeln!(
        o,
        "faults {} (observation {}, over budget {}, model output {}, simulator warning {}), safe action {}",
        f.total(),
        f.observation,
        f.over_budget,
        f.model_output,
        f.simulator_warning,
        match r.safe_action {
            SafeAction::Hold => "hold",
            SafeAction::Zero => "zero",
        }
    )?;
    let kib = |v: Option<u64>| v.map_or("n/a".to_string(), |v| format!("{v} KiB"));
    writeln!(
        o,
        "memory: RSS {} (peak {}), weights {} B, per-episode state {} B",
        kib(r.rss_kib),
        kib(r.peak_rss_kib),
        r.weight_bytes,
        r.episode_state_bytes
    )?;
    if r.interrupted {
        writeln!(o, "interrupted: the episodes above are those finished")?;
    }
    emit(&o)
}
