//! `cedm rollout`: a policy closed loop in its MuJoCo task, returns and D4RL scores over the
//! episodes.

use std::fmt::Write as _;

use anyhow::Result;
use cedm_sim::Locomotion;
use serde::Serialize;

use crate::args::{ClosedLoopArgs, check_episodes};
use crate::episode::{End, Episode, closed_loop};
use crate::files::load_model;
use crate::interrupt::{self, Interrupted};
use crate::out::{count, emit, emit_json};
use crate::stats::mean_std;

/// `cedm rollout`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub common: ClosedLoopArgs,
    /// Episodes to run.
    #[arg(long, default_value_t = 3)]
    pub episodes: usize,
}

/// What `cedm rollout --json` prints (docs/json.md).
#[derive(Serialize)]
struct Report {
    env: &'static str,
    /// The MuJoCo the episodes ran on: `3.17.0` or `2.2.2`.
    mujoco: &'static str,
    arch: &'static str,
    episodes: Vec<Episode>,
    return_mean: f64,
    return_std: f64,
    normalized_mean: f64,
    normalized_std: f64,
    /// A signal stopped the run: `episodes` are those finished before it.
    interrupted: bool,
}

pub fn run(a: &Args) -> Result<()> {
    check_episodes(a.episodes)?;
    interrupt::watch()?;
    let model = load_model(&a.common.policy)?;
    let task = a.common.task(&model)?;
    let seed = a.common.seed;
    let mut e = Locomotion::on(task, a.common.mujoco.mujoco)?;
    let mut policy = model.policy();
    let mut episodes = Vec::with_capacity(a.episodes);
    for i in 0..a.episodes as u64 {
        policy.reset();
        let episode = closed_loop(&mut policy, &mut e, seed + i, &mut ())?;
        if episode.end == End::Interrupted {
            break;
        }
        episodes.push(episode);
    }
    let interrupted = episodes.len() < a.episodes;
    let (return_mean, return_std) = mean_std(episodes.iter().map(|e| e.ret));
    let (normalized_mean, normalized_std) = mean_std(episodes.iter().map(|e| e.normalized));
    let r = Report {
        env: task.name(),
        mujoco: e.mujoco().version(),
        arch: model.config().arch.name(),
        episodes,
        return_mean,
        return_std,
        normalized_mean,
        normalized_std,
        interrupted,
    };
    print(&r, a.common.json)?;
    if interrupted {
        return Err(Interrupted {
            finished: r.episodes.len(),
            asked: a.episodes,
            what: "episodes",
            reported: "the report above covers those",
        }
        .into());
    }
    Ok(())
}

fn print(r: &Report, json: bool) -> Result<()> {
    if json {
        return emit_json(r);
    }
    let mut o = String::new();
    for e in &r.episodes {
        writeln!(
            o,
            "episode seed {:>3}: {:>4} steps ({}), return {:>9.2}, D4RL-normalised {:>6.2}",
            e.seed, e.steps, e.end, e.ret, e.normalized
        )?;
    }
    writeln!(
        o,
        "{} of {} (MuJoCo {}): return {:.2} ± {:.2}, D4RL-normalised score {:.2} ± {:.2} (mean ± std)",
        count(r.episodes.len(), "episode"),
        r.env,
        r.mujoco,
        r.return_mean,
        r.return_std,
        r.normalized_mean,
        r.normalized_std,
    )?;
    if r.interrupted {
        writeln!(o, "interrupted: the episodes above are those finished")?;
    }
    emit(&o)
}
