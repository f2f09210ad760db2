//! `cedm sim`: MuJoCo open loop, from a given state through given actions, or from a dataset
//! row's recorded state through its recorded actions, measuring the drift (`Drift`).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context as _, Result, bail};
use cedm_sim::warnings::WarningLog;
use cedm_sim::{Env, Locomotion, score};
use serde::Serialize;

use crate::args::{EnvArg, MujocoArg};
use crate::files::{Dataset, For, Want, read_arrays, take};
use crate::out::{count, emit};

/// `cedm sim`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The task; with --dataset, defaults to the env the dataset was made for.
    #[arg(long, value_enum, required_unless_present = "dataset")]
    pub env: Option<EnvArg>,
    /// A .safetensors with qpos [nq] and qvel [nv] (f64 or f32): the state to start from.
    #[arg(
        long,
        required_unless_present = "dataset",
        conflicts_with = "dataset",
        requires = "actions"
    )]
    pub init_state: Option<PathBuf>,
    /// A .safetensors with actions [T, A] (f32 or f64). With --dataset, they replace the
    /// recorded actions, and no drift is reported.
    #[arg(long)]
    pub actions: Option<PathBuf>,
    /// A dataset with the states of its rows, infos/qpos and infos/qvel (`cedm datagen`, or
    /// D4RL's v2 files imported by `python -m cedm_export dataset --d4rl`): start from row
    /// --row's recorded state, replay the recorded actions to the end of that episode, and
    /// report how far the simulation drifts from the recording.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// The dataset row to start from (0-based, any row of an episode) [default: 0]. From an
    /// episode's first row a `cedm datagen` file replays exactly (drift 0); from a later row
    /// MuJoCo's solver lacks the warm start the recording had (it is not recorded): about 1e-14
    /// in Hopper's and Walker2d's states, which HalfCheetah's contacts can grow to order 1.
    #[arg(long, requires = "dataset")]
    pub row: Option<usize>,
    #[command(flatten)]
    pub mujoco: MujocoArg,
    /// Print {"observations", "rewards", "terminated", "x_velocity", "warnings"} (and "drift"
    /// with --dataset).
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct SimOut {
    /// The MuJoCo the steps ran on: `3.17.0` or `2.2.2`.
    mujoco: &'static str,
    observations: Vec<Vec<f64>>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    x_velocity: Vec<f64>,
    /// MuJoCo's warnings during the steps (an unstable simulation is an error instead).
    warnings: Warnings,
    #[serde(skip_serializing_if = "Option::is_none")]
    drift: Option<Drift>,
}

/// MuJoCo's warnings during the steps: all kinds together, each kind raised (`contact_full`,
/// ...) with its count and the first step (0-based) it was raised in, and MuJoCo's own text.
#[derive(Serialize, Debug, Default)]
struct Warnings {
    total: u64,
    kinds: BTreeMap<&'static str, Kind>,
    messages: Vec<String>,
}

#[derive(Serialize, Debug)]
struct Kind {
    count: u64,
    first_step: usize,
}

impl Warnings {
    fn of(log: &WarningLog) -> Warnings {
        let kinds = log.kinds.iter().map(|w| {
            let kind = Kind {
                count: w.count,
                first_step: w.first_step,
            };
            (w.kind.name(), kind)
        });
        Warnings {
            total: log.total(),
            kinds: kinds.collect(),
            messages: log.messages.clone(),
        }
    }

    /// "3 (contact_full 3, the first at step 12): MuJoCo's text".
    fn said(&self) -> String {
        let kinds: Vec<String> = self
            .kinds
            .iter()
            .map(|(k, w)| format!("{k} {}, the first at step {}", w.count, w.first_step))
            .collect();
        format!(
            "{} ({}): {}",
            self.total,
            kinds.join("; "),
            self.messages.join("; ")
        )
    }
}

/// How far a replay from a dataset row drifts from the recording: the largest absolute
/// differences, observations and rewards in the dataset's float32, states in float64.
#[derive(Serialize, Debug, Default)]
struct Drift {
    dataset: String,
    row: usize,
    /// The rows replayed, `row..end` (the rest of the episode).
    end: usize,
    /// Whether the episode ends inside the file (at a terminal or a timeout).
    episode_complete: bool,
    steps: usize,
    max_obs: f64,
    max_reward: f64,
    /// `infos/qpos` and `infos/qvel` of each next row of the episode against the simulator's.
    max_state: f64,
    /// The simulator terminated exactly where the recording did (or neither did).
    terminations_agree: bool,
}

/// The larger of two differences; NaN wins (`f64::max` would drop it).
fn worse(a: f64, b: f64) -> f64 {
    if b.is_nan() || b > a { b } else { a }
}

fn max_abs_diff(sim: &[f64], recorded: &[f64], as_f32: bool) -> f64 {
    sim.iter().zip(recorded).fold(0.0, |w, (&x, &y)| {
        let x = if as_f32 { x as f32 as f64 } else { x };
        worse(w, (x - y).abs())
    })
}

/// The rows of `ds` from `row` to the end of its episode (a terminal or timeout, or the file's
/// end).
fn episode_from(ds: &Dataset, row: usize) -> Result<std::ops::Range<usize>> {
    if row >= ds.rows {
        bail!(
            "--row {row} is outside {}'s {} (0 to {})",
            ds.path.display(),
            count(ds.rows, "row"),
            ds.rows.saturating_sub(1)
        );
    }
    let end = (row..ds.rows)
        .find(|&i| ds.ends[i])
        .map_or(ds.rows, |i| i + 1);
    Ok(row..end)
}

pub fn run(a: &Args) -> Result<()> {
    let want = Want {
        actions: true,
        rewards: true,
        episodes: true,
        states: true,
    };
    let recording = a
        .dataset
        .as_deref()
        .map(|d| Dataset::read(d, For::Env(a.env), want))
        .transpose()?;
    let task = match (recording.as_ref().and_then(|r| r.task), a.env) {
        (Some(t), _) => t,
        (None, Some(e)) => e.task(),
        (None, None) => bail!("give --env, or --dataset to start from one of its rows"),
    };
    let env = task.name();
    let mut e = Locomotion::on(task, a.mujoco.mujoco)?;
    let sp = e.spec();
    let (nq, nv, s, na) = (sp.nq, sp.nv, sp.obs_dim, sp.act_dim);
    let replay = match &recording {
        Some(r) => Some((r, episode_from(r, a.row.unwrap_or(0))?)),
        None => None,
    };
    let (qpos, qvel, from) = match (&replay, &a.init_state) {
        (Some((r, rows)), _) => {
            let i = rows.start;
            (
                r.qpos[i * nq..(i + 1) * nq].to_vec(),
                r.qvel[i * nv..(i + 1) * nv].to_vec(),
                format!("row {i} of {}", r.path.display()),
            )
        }
        (None, Some(init)) => {
            let mut st = read_arrays(init)?;
            let qpos = take(&mut st, init, "qpos", None, &format!("{env} has nq = {nq}"))?;
            let qvel = take(&mut st, init, "qvel", None, &format!("{env} has nv = {nv}"))?;
            (qpos.data, qvel.data, init.display().to_string())
        }
        (None, None) => bail!("give --init-state FILE (qpos, qvel), or --dataset D --row N"),
    };
    let acts = match (&a.actions, &replay) {
        (Some(path), _) => {
            let mut at = read_arrays(path)?;
            take(
                &mut at,
                path,
                "actions",
                Some(na),
                &format!("{env} has {na} actuators"),
            )?
            .data
        }
        (None, Some((r, rows))) => r.actions[rows.start * na..rows.end * na].to_vec(),
        (None, None) => bail!("give --actions FILE (actions [T, {na}])"),
    };
    // the drift is measured only when the recorded actions are replayed
    let compare = replay.as_ref().filter(|_| a.actions.is_none());
    let obs0 = e
        .set_state(&qpos, &qvel)
        .with_context(|| format!("setting the state from {from}"))?;
    let mut drift = compare.map(|(r, rows)| Drift {
        dataset: r.path.display().to_string(),
        row: rows.start,
        end: rows.end,
        episode_complete: r.ends[rows.end - 1],
        max_obs: max_abs_diff(
            obs0,
            &r.observations[rows.start * s..(rows.start + 1) * s],
            true,
        ),
        terminations_agree: true,
        ..Drift::default()
    });
    let mut out = SimOut {
        mujoco: a.mujoco.mujoco.version(),
        observations: vec![obs0.to_vec()],
        rewards: vec![],
        terminated: vec![],
        x_velocity: vec![],
        warnings: Warnings::default(),
        drift: None,
    };
    for (t, act) in acts.chunks(na).enumerate() {
        let st = e
            .step(act)
            .with_context(|| format!("stepping the actions from {from}"))?;
        out.observations.push(st.obs.to_vec());
        out.rewards.push(st.reward);
        out.terminated.push(st.terminated);
        out.x_velocity.push(st.info.x_velocity);
        let (terminated, truncated) = (st.terminated, st.truncated);
        if let (Some(d), Some((r, rows))) = (drift.as_mut(), compare) {
            let i = rows.start + t;
            let next = r.next_observations.as_ref().map_or_else(
                || (i + 1 < rows.end).then(|| &r.observations[(i + 1) * s..(i + 2) * s]),
                |n| Some(&n[i * s..(i + 1) * s]),
            );
            if let Some(next) = next {
                d.max_obs = worse(d.max_obs, max_abs_diff(e.observation(), next, true));
            }
            let reward = (out.rewards[t] as f32 as f64 - r.ret(i..i + 1)).abs();
            d.max_reward = worse(d.max_reward, reward);
            if i + 1 < rows.end {
                let q = max_abs_diff(e.qpos(), &r.qpos[(i + 1) * nq..(i + 2) * nq], false);
                let v = max_abs_diff(e.qvel(), &r.qvel[(i + 1) * nv..(i + 2) * nv], false);
                d.max_state = worse(d.max_state, worse(q, v));
            }
            d.terminations_agree &= terminated == r.terminals[i];
            d.steps = t + 1;
        }
        if terminated || truncated {
            break;
        }
    }
    if let Some(d) = drift.as_mut() {
        // a replay the simulator ended early did not reach the recording's end
        d.terminations_agree &= d.steps == d.end - d.row;
    }
    out.drift = drift;
    out.warnings = Warnings::of(e.warning_log());
    if a.json {
        return emit(&serde_json::to_string(&out)?);
    }
    let ret: f64 = out.rewards.iter().sum();
    let mut o = String::new();
    writeln!(
        o,
        "{env} from {from}: {}{}, return {ret:.3} (D4RL-normalised {:.2})",
        count(out.rewards.len(), "step"),
        if out.terminated.last() == Some(&true) {
            ", terminated"
        } else {
            ""
        },
        score::normalized_score(task.name(), ret).unwrap_or(f64::NAN)
    )?;
    if out.warnings.total > 0 {
        writeln!(o, "  MuJoCo warnings: {}", out.warnings.said())?;
    }
    if let Some(d) = &out.drift {
        writeln!(
            o,
            "  replayed rows {}..{} (the rest of {}episode): max drift from the recording: \
             observations {:e}, rewards {:e} (float32), states {:e} (qpos, qvel; float64); \
             terminations {}",
            d.row,
            d.end,
            if d.episode_complete {
                "its "
            } else {
                "the file's last, incomplete, "
            },
            d.max_obs,
            d.max_reward,
            d.max_state,
            if d.terminations_agree {
                "agree"
            } else {
                "disagree"
            }
        )?;
    }
    emit(&o)
}
