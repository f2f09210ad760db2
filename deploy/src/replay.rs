//! `cedm replay`: a policy over a recorded episode, the actions it predicts at every step.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context as _, Result, bail};
use cedm_runtime::{Feed, SequenceModel, replay};
use clap::ValueEnum;

use crate::files::{Dataset, For, Want, load_model};
use crate::out::emit;

/// `cedm replay`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The policy .safetensors.
    #[arg(long)]
    policy: PathBuf,
    /// A trajectory .safetensors with observations [T,S], actions [T,A], rewards [T].
    #[arg(long)]
    trajectory: PathBuf,
    /// Which actions fill the context: the recorded ones (teacher forcing) or the policy's own.
    #[arg(long, value_enum, default_value_t = FeedArg::Recorded)]
    feed: FeedArg,
    /// Print {"actions": [[...], ...]}.
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum FeedArg {
    /// The recorded actions (teacher forcing).
    Recorded,
    /// The policy's own actions.
    Own,
}

pub fn run(a: &Args) -> Result<()> {
    let (policy, trajectory, json) = (&a.policy, &a.trajectory, a.json);
    let model = load_model(policy)?;
    let spec = model.spec();
    // replay has no env: a recording of any env with the policy's widths replays
    let of = For::Policy {
        model: &model,
        force_env: true,
    };
    let want = Want {
        actions: true,
        rewards: true,
        ..Want::default()
    };
    let traj = Dataset::read(trajectory, of, want)?;
    // several episodes replayed as one would run across their boundaries
    traj.one_episode("cut one episode out, or use `cedm eace --dataset` for every episode")?;
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let (observations, actions) = (f32s(&traj.observations), f32s(&traj.actions));
    let rewards = f32s(traj.rewards.as_deref().unwrap_or_default());
    let feed = match a.feed {
        FeedArg::Recorded => Feed::Recorded,
        FeedArg::Own => Feed::Own,
    };
    let mut out = vec![0.0f32; traj.rows * spec.act_dim];
    let mut p = model.policy();
    let steps = replay(&mut p, &observations, &actions, &rewards, feed, &mut out)
        .with_context(|| format!("replaying {}", trajectory.display()))?;
    if steps == 0 {
        bail!("the policy took no step");
    }
    let rows: Vec<&[f32]> = out[..steps * spec.act_dim].chunks(spec.act_dim).collect();
    if steps < traj.rows {
        eprintln!(
            "note: the policy stopped after {steps} of {} steps (end of its target trajectory)",
            traj.rows
        );
    }
    if json {
        return emit(&serde_json::to_string(
            &serde_json::json!({ "actions": rows }),
        )?);
    }
    let mut o = String::new();
    for (t, r) in rows.iter().enumerate() {
        let cells: Vec<String> = r.iter().map(|v| format!("{v:+.5}")).collect();
        writeln!(o, "{t:5}  {}", cells.join(" "))?;
    }
    emit(&o)
}
