//! `cedm sim` (open-loop MuJoCo) and `cedm rollout` (a policy closed loop in MuJoCo).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context as _, Result, bail};
use cedm_models::Model;
use cedm_runtime::{SequenceModel, StepError};
use cedm_sim::{Env, Locomotion, Task, score};
use serde::Serialize;

use crate::args::{ClosedLoopArgs, EnvArg, count};
use crate::emit;
use crate::eval::mean_std;
use crate::files::{read_arrays, take};

/// `cedm rollout`.
#[derive(clap::Args, Debug)]
pub struct RolloutArgs {
    #[command(flatten)]
    pub common: ClosedLoopArgs,
    /// Episodes to run.
    #[arg(long, default_value_t = 3)]
    pub episodes: usize,
}

#[derive(Serialize)]
struct SimOut {
    observations: Vec<Vec<f64>>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    x_velocity: Vec<f64>,
}

pub fn sim_cmd(env: EnvArg, init: &Path, actions: &Path, json: bool) -> Result<()> {
    let task = env.task();
    let env = task.name();
    let mut e = Locomotion::new(task)?;
    let sp = e.spec();
    let mut st = read_arrays(init)?;
    let qpos = take(
        &mut st,
        init,
        "qpos",
        None,
        &format!("{env} has nq = {}", sp.nq),
    )?;
    let qvel = take(
        &mut st,
        init,
        "qvel",
        None,
        &format!("{env} has nv = {}", sp.nv),
    )?;
    let mut at = read_arrays(actions)?;
    let acts = take(
        &mut at,
        actions,
        "actions",
        Some(sp.act_dim),
        &format!("{env} has {} actuators", sp.act_dim),
    )?;
    let obs0 = e
        .set_state(&qpos.data, &qvel.data)
        .with_context(|| format!("setting the state from {}", init.display()))?;
    let mut out = SimOut {
        observations: vec![obs0.to_vec()],
        rewards: vec![],
        terminated: vec![],
        x_velocity: vec![],
    };
    for (t, a) in acts.data.chunks(sp.act_dim).enumerate() {
        let s = e.step(a).with_context(|| format!("step {t}"))?;
        out.observations.push(s.obs.to_vec());
        out.rewards.push(s.reward);
        out.terminated.push(s.terminated);
        out.x_velocity.push(s.info.x_velocity);
        if s.terminated || s.truncated {
            break;
        }
    }
    if json {
        return emit(&serde_json::to_string(&out)?);
    }
    let ret: f64 = out.rewards.iter().sum();
    let mut o = String::new();
    writeln!(
        o,
        "{env}: {}{}, return {ret:.3} (D4RL-normalised {:.2})",
        count(out.rewards.len(), "step"),
        if out.terminated.last() == Some(&true) {
            ", terminated"
        } else {
            ""
        },
        score::normalized_score(task.name(), ret).unwrap_or(f64::NAN)
    )?;
    emit(&o)
}

/// One closed-loop episode, as `cedm rollout` and `cedm run` report it.
#[derive(Serialize, Debug, Clone)]
pub struct Episode {
    pub seed: u64,
    pub steps: usize,
    pub episode_return: f64,
    pub normalized_score: f64,
    /// Why the episode ended: terminated, truncated, target_exhausted or max_ep_len (and, in
    /// `cedm run`, faults).
    pub end: &'static str,
}

impl Episode {
    pub fn new(task: Task, seed: u64, steps: usize, ret: f64, end: &'static str) -> Episode {
        Episode {
            seed,
            steps,
            episode_return: ret,
            normalized_score: score::normalized_score(task.name(), ret).unwrap_or(f64::NAN),
            end,
        }
    }
}

/// The task a policy runs in: `env`, or the env the policy was exported for. The policy and the
/// task must agree in dims (nothing runs across them); in name too, unless `force_env`.
pub fn check_env(model: &Model, env: Option<EnvArg>, force_env: bool) -> Result<Task> {
    let own = model.config().env.as_str();
    let task = match env {
        Some(e) => e.task(),
        None => Task::from_name(own)?,
    };
    let spec = model.spec();
    let sp = Locomotion::new(task)?.spec();
    if (sp.obs_dim, sp.act_dim) != (spec.state_dim, spec.act_dim) {
        bail!(
            "the policy acts on {}-dim observations with {} actions, {} has {} and {}; choose --env {own}",
            spec.state_dim,
            spec.act_dim,
            task.name(),
            sp.obs_dim,
            sp.act_dim,
        );
    }
    if own != task.name() && !force_env {
        bail!(
            "the policy was made for {own}, not {}; pass --force-env to run it there anyway",
            task.name()
        );
    }
    Ok(task)
}

/// The simulator's f64 observation into the policy's f32 buffer.
pub fn obs_to_f32(dst: &mut [f32], obs: &[f64]) {
    dst.iter_mut().zip(obs).for_each(|(o, &v)| *o = v as f32);
}

/// The policy's f32 action into the simulator's f64 buffer.
pub fn action_to_f64(dst: &mut [f64], action: &[f32]) {
    dst.iter_mut().zip(action).for_each(|(o, &v)| *o = v as f64);
}

/// How a closed-loop episode ended.
pub struct EpisodeEnd {
    pub steps: usize,
    pub ret: f64,
    /// terminated, truncated, target_exhausted or max_ep_len.
    pub end: &'static str,
}

/// One closed-loop episode of `policy` (already conditioned and reset) in `env`, from reset seed
/// `seed`, until the env terminates or truncates, or the policy's target or timestep embedding
/// runs out. `after_step` sees each new observation and the policy step's time in microseconds.
pub fn closed_loop<M: SequenceModel>(
    policy: &mut cedm_runtime::Policy<'_, M>,
    env: &mut Locomotion,
    seed: u64,
    mut after_step: impl FnMut(&[f32], f32),
) -> Result<EpisodeEnd> {
    let sp = env.spec();
    let mut obs32 = vec![0.0f32; sp.obs_dim];
    let mut act64 = vec![0.0f64; sp.act_dim];
    let obs = env.reset(seed);
    obs_to_f32(&mut obs32, obs);
    let (mut ret, mut last_reward, mut steps) = (0.0f64, 0.0f64, 0usize);
    let end = loop {
        let t0 = std::time::Instant::now();
        let action = match policy.step(&obs32, last_reward) {
            Ok(a) => a,
            Err(StepError::TargetExhausted { .. }) => break "target_exhausted",
            Err(StepError::EpisodeOver { .. }) => break "max_ep_len",
            Err(err) => {
                return Err(err)
                    .with_context(|| format!("policy step {steps} of episode seed {seed}"));
            }
        };
        let step_us = t0.elapsed().as_secs_f32() * 1e6;
        action_to_f64(&mut act64, action);
        let s = env
            .step(&act64)
            .with_context(|| format!("env step {steps} of episode seed {seed}"))?;
        ret += s.reward;
        last_reward = s.reward;
        steps += 1;
        obs_to_f32(&mut obs32, s.obs);
        let (terminated, truncated) = (s.terminated, s.truncated);
        after_step(&obs32, step_us);
        if terminated {
            break "terminated";
        }
        if truncated {
            break "truncated";
        }
    };
    Ok(EpisodeEnd { steps, ret, end })
}

pub fn rollout_cmd(a: &RolloutArgs) -> Result<()> {
    let episodes = a.episodes;
    if episodes == 0 || episodes > 100_000 {
        bail!("--episodes {episodes}: give 1 to 100000 episodes");
    }
    let model = crate::load_model(&a.common.policy)?;
    let task = a.common.task(&model)?;
    let seed = a.common.seed;
    let mut e = Locomotion::new(task)?;
    let mut policy = model.policy();
    let mut results = Vec::with_capacity(episodes);
    for i in 0..episodes as u64 {
        policy.reset();
        let EpisodeEnd { steps, ret, end } = closed_loop(&mut policy, &mut e, seed + i, |_, _| {})?;
        results.push(Episode::new(task, seed + i, steps, ret, end));
    }
    let (rm, rs) = mean_std(results.iter().map(|e| e.episode_return));
    let (nm, ns) = mean_std(results.iter().map(|e| e.normalized_score));
    if a.common.json {
        let out = serde_json::json!({
            "env": task.name(),
            "policy_arch": model.config().arch.name(),
            "episodes": results,
            "return_mean": rm,
            "return_std": rs,
            "normalized_mean": nm,
            "normalized_std": ns,
        });
        return emit(&serde_json::to_string_pretty(&out)?);
    }
    let mut o = String::new();
    for r in &results {
        writeln!(
            o,
            "episode seed {:>3}: {:>4} steps ({}), return {:>9.2}, D4RL-normalised {:>6.2}",
            r.seed, r.steps, r.end, r.episode_return, r.normalized_score
        )?;
    }
    writeln!(
        o,
        "{} of {}: return {rm:.2} ± {rs:.2}, D4RL-normalised score {nm:.2} ± {ns:.2} (mean ± std)",
        count(results.len(), "episode"),
        task.name(),
    )?;
    emit(&o)
}

/// The action the step benchmarks apply at step `t`: smooth, saturating now and then, the same
/// sequence in Rust and in bench/sim_vs_gym.py.
pub fn bench_action(t: usize, i: usize) -> f64 {
    1.2 * (0.05 * t as f64 + 0.7 * i as f64).sin()
}

pub fn bench_sim(env: EnvArg, steps: usize, json: bool) -> Result<()> {
    let task = env.task();
    let mut e = Locomotion::new(task)?;
    let a = e.spec().act_dim;
    let mut act = vec![0.0f64; a];
    let (mut resets, mut seed) = (0usize, 0u64);
    e.reset(seed);
    let start = std::time::Instant::now();
    for t in 0..steps {
        act.iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = bench_action(t, i));
        let s = e.step(&act)?;
        if s.terminated || s.truncated {
            seed += 1;
            resets += 1;
            e.reset(seed);
        }
    }
    let secs = start.elapsed().as_secs_f64();
    let out = serde_json::json!({"env": task.name(), "steps": steps, "resets": resets, "seconds": secs,
                                 "steps_per_s": steps as f64 / secs});
    if json {
        return emit(&out.to_string());
    }
    emit(&format!(
        "{}: {steps} steps in {secs:.3} s = {:.0} steps/s ({resets} resets)",
        task.name(),
        steps as f64 / secs
    ))
}
