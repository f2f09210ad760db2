//! `cedm bench-sim`: environment steps per second, for the Gymnasium comparison in
//! bench/sim_vs_gym.py.

use anyhow::{Result, bail};
use cedm_sim::{Env, Locomotion};
// the action the step benchmarks apply at step t: smooth, saturating now and then, the same
// sequence in Rust and in bench/sim_vs_gym.py
use cedm_sim::versions::sine;

use crate::args::{EnvArg, MujocoArg};
use crate::out::emit;

/// `cedm bench-sim`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The task.
    #[arg(long, value_enum)]
    env: EnvArg,
    /// Environment steps to time (the env is reset whenever an episode ends).
    #[arg(long, default_value_t = 20_000)]
    steps: usize,
    #[command(flatten)]
    mujoco: MujocoArg,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(a: &Args) -> Result<()> {
    let (env, steps, json) = (a.env, a.steps, a.json);
    if steps == 0 {
        bail!("--steps must be at least 1");
    }
    let task = env.task();
    let mut e = Locomotion::on(task, a.mujoco.mujoco)?;
    let a = e.spec().act_dim;
    let mut act = vec![0.0f64; a];
    let (mut resets, mut seed) = (0usize, 0u64);
    e.reset(seed);
    let start = std::time::Instant::now();
    for t in 0..steps {
        act.iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = sine(t, i));
        let s = e.step(&act)?;
        if s.terminated || s.truncated {
            seed += 1;
            resets += 1;
            e.reset(seed);
        }
    }
    let secs = start.elapsed().as_secs_f64();
    let mujoco = e.mujoco().version();
    let out = serde_json::json!({"env": task.name(), "mujoco": mujoco, "steps": steps, "resets": resets, "seconds": secs,
                                 "steps_per_s": steps as f64 / secs});
    if json {
        return emit(&out.to_string());
    }
    emit(&format!(
        "{} on MuJoCo {mujoco}: {steps} steps in {secs:.3} s = {:.0} steps/s ({resets} resets)",
        task.name(),
        steps as f64 / secs
    ))
}
