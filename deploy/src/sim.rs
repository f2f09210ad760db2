//! `cedm sim`: MuJoCo open loop, from a given state through given actions, or from a dataset
//! row's recorded state through its recorded actions, measuring the drift (`Recording`).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, Result, bail};
use cedm_sim::{Env, Locomotion, Task, score};
use serde::Serialize;

use crate::args::{EnvArg, MujocoArg};
use crate::files::{metadata, read_arrays, take, unless_dataset};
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
    /// Print {"observations", "rewards", "terminated", "x_velocity"} (and "drift" with
    /// --dataset).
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
    #[serde(skip_serializing_if = "Option::is_none")]
    drift: Option<Drift>,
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

/// A dataset opened for `cedm sim --dataset`: its task, and the columns a replay compares.
struct Recording {
    path: PathBuf,
    task: Task,
    rows: usize,
    obs: Vec<f64>,
    next_obs: Option<Vec<f64>>,
    actions: Vec<f64>,
    rewards: Vec<f64>,
    ends: Vec<bool>,
    terminals: Vec<bool>,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
}

impl Recording {
    fn read(path: &Path, env: Option<EnvArg>) -> Result<Recording> {
        let meta: Option<serde_json::Value> =
            metadata(path, "dataset").and_then(|m| serde_json::from_str(&m).ok());
        let recorded = meta
            .as_ref()
            .and_then(|m| m["env"].as_str().map(String::from));
        let task = match (env, recorded.as_deref()) {
            (Some(e), Some(r)) if e.name() != r => bail!(
                "{} was made for {r}, not --env {}; drop --env or pass the right file",
                path.display(),
                e.name()
            ),
            (Some(e), _) => e.task(),
            (None, Some(r)) => Task::from_name(r)?,
            (None, None) => match unless_dataset(path) {
                other if !other.is_empty() => bail!("{} is no dataset{other}", path.display()),
                _ => bail!(
                    "{} does not say its env (no cedm metadata); pass --env \
                     halfcheetah|hopper|walker2d",
                    path.display()
                ),
            },
        };
        let sp = Locomotion::new(task)?.spec();
        let env = task.name();
        let mut a = read_arrays(path)?;
        for k in ["infos/qpos", "infos/qvel"] {
            if !a.contains_key(k) {
                bail!(
                    "{} has no '{k}': cedm sim --dataset starts from a row's recorded state \
                     (infos/qpos and infos/qvel); the files of cedm datagen hold them, and so do \
                     D4RL's v2 .hdf5 files (import one with python -m cedm_export dataset --d4rl)",
                    path.display()
                );
            }
        }
        // the env's columns: a dataset of another env fails here, saying so
        let mut columns = |name: &str, cols: usize, has: String| {
            let why =
                format!("{env} has {has}; was the dataset recorded in another env? pass its --env");
            take(&mut a, path, name, Some(cols), &why)
        };
        let obs = columns(
            "observations",
            sp.obs_dim,
            format!("{}-dim observations", sp.obs_dim),
        )?;
        let acts = columns("actions", sp.act_dim, format!("{} actuators", sp.act_dim))?;
        let qpos = columns("infos/qpos", sp.nq, format!("nq = {}", sp.nq))?;
        let qvel = columns("infos/qvel", sp.nv, format!("nv = {}", sp.nv))?;
        let d4rl = "a dataset needs terminals and timeouts (D4RL keys)";
        let rew = take(&mut a, path, "rewards", None, "")?;
        let term = take(&mut a, path, "terminals", None, d4rl)?;
        let tout = take(&mut a, path, "timeouts", None, d4rl)?;
        let next_obs = match a.contains_key("next_observations") {
            true => Some(take(&mut a, path, "next_observations", Some(sp.obs_dim), "")?.data),
            false => None,
        };
        let rows = rew.shape[0];
        let lens = [
            ("observations", obs.shape[0]),
            ("actions", acts.shape[0]),
            ("terminals", term.shape[0]),
            ("timeouts", tout.shape[0]),
            ("infos/qpos", qpos.shape[0]),
            ("infos/qvel", qvel.shape[0]),
        ];
        if let Some((k, n)) = lens.iter().find(|(_, n)| *n != rows) {
            bail!(
                "{}: '{k}' has {n} rows and 'rewards' {rows}; every key needs one row per step",
                path.display()
            );
        }
        if next_obs
            .as_ref()
            .is_some_and(|v| v.len() != rows * sp.obs_dim)
        {
            bail!(
                "{}: 'next_observations' and 'rewards' disagree in rows",
                path.display()
            );
        }
        let ends = (0..rows)
            .map(|i| term.data[i] != 0.0 || tout.data[i] != 0.0)
            .collect();
        Ok(Recording {
            path: path.to_path_buf(),
            task,
            rows,
            obs: obs.data,
            next_obs,
            actions: acts.data,
            rewards: rew.data,
            ends,
            terminals: term.data.iter().map(|&v| v != 0.0).collect(),
            qpos: qpos.data,
            qvel: qvel.data,
        })
    }

    /// The rows from `row` to the end of its episode (a terminal or timeout, or the file's end).
    fn episode_from(&self, row: usize) -> Result<std::ops::Range<usize>> {
        if row >= self.rows {
            bail!(
                "--row {row} is outside {}'s {} (0 to {})",
                self.path.display(),
                count(self.rows, "row"),
                self.rows.saturating_sub(1)
            );
        }
        let end = (row..self.rows)
            .find(|&i| self.ends[i])
            .map_or(self.rows, |i| i + 1);
        Ok(row..end)
    }
}

pub fn run(a: &Args) -> Result<()> {
    let recording = a
        .dataset
        .as_deref()
        .map(|d| Recording::read(d, a.env))
        .transpose()?;
    let task = match (&recording, a.env) {
        (Some(r), _) => r.task,
        (None, Some(e)) => e.task(),
        (None, None) => bail!("give --env, or --dataset to start from one of its rows"),
    };
    let env = task.name();
    let mut e = Locomotion::on(task, a.mujoco.mujoco)?;
    let sp = e.spec();
    let (nq, nv, s, na) = (sp.nq, sp.nv, sp.obs_dim, sp.act_dim);
    let replay = match &recording {
        Some(r) => Some((r, r.episode_from(a.row.unwrap_or(0))?)),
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
        max_obs: max_abs_diff(obs0, &r.obs[rows.start * s..(rows.start + 1) * s], true),
        terminations_agree: true,
        ..Drift::default()
    });
    let mut out = SimOut {
        mujoco: a.mujoco.mujoco.version(),
        observations: vec![obs0.to_vec()],
        rewards: vec![],
        terminated: vec![],
        x_velocity: vec![],
        drift: None,
    };
    for (t, act) in acts.chunks(na).enumerate() {
        let st = e.step(act).with_context(|| format!("step {t}"))?;
        out.observations.push(st.obs.to_vec());
        out.rewards.push(st.reward);
        out.terminated.push(st.terminated);
        out.x_velocity.push(st.info.x_velocity);
        let (terminated, truncated) = (st.terminated, st.truncated);
        if let (Some(d), Some((r, rows))) = (drift.as_mut(), compare) {
            let i = rows.start + t;
            let next = r.next_obs.as_ref().map_or_else(
                || (i + 1 < rows.end).then(|| &r.obs[(i + 1) * s..(i + 2) * s]),
                |n| Some(&n[i * s..(i + 1) * s]),
            );
            if let Some(next) = next {
                d.max_obs = worse(d.max_obs, max_abs_diff(e.observation(), next, true));
            }
            let reward = (out.rewards[t] as f32 as f64 - r.rewards[i]).abs();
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
