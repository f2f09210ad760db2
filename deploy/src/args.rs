//! Command-line values and flags shared by several subcommands, so that the same thing has the
//! same flag, the same choices and the same help everywhere.

use std::path::PathBuf;

use anyhow::{Result, bail};
use cedm_models::Model;
use cedm_runtime::SequenceModel;
use cedm_sim::datagen::Level;
use cedm_sim::{Env, Locomotion, Mujoco, Task};
use clap::{Args, ValueEnum};

/// A MuJoCo task, by the names Gymnasium, D4RL and `python -m cedm_export --env` use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EnvArg {
    #[value(name = "halfcheetah")]
    HalfCheetah,
    #[value(name = "hopper")]
    Hopper,
    #[value(name = "walker2d")]
    Walker2d,
}

impl EnvArg {
    pub fn task(self) -> Task {
        match self {
            EnvArg::HalfCheetah => Task::HalfCheetah,
            EnvArg::Hopper => Task::Hopper,
            EnvArg::Walker2d => Task::Walker2d,
        }
    }

    pub fn name(self) -> &'static str {
        self.task().name()
    }
}

/// A dataset level, as D4RL names them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LevelArg {
    #[value(name = "random")]
    Random,
    #[value(name = "medium")]
    Medium,
    #[value(name = "medium-replay")]
    MediumReplay,
    #[value(name = "expert")]
    Expert,
    #[value(name = "medium-expert")]
    MediumExpert,
}

impl LevelArg {
    pub fn level(self) -> Level {
        match self {
            LevelArg::Random => Level::Random,
            LevelArg::Medium => Level::Medium,
            LevelArg::MediumReplay => Level::MediumReplay,
            LevelArg::Expert => Level::Expert,
            LevelArg::MediumExpert => Level::MediumExpert,
        }
    }
}

/// `--mujoco 3.17|2.2`: which MuJoCo a task steps on (`sim`, `rollout`, `eval`, `run`,
/// `bench-sim`). 2.2 needs a build with the `mujoco22` feature, and says how to get one.
#[derive(Args, Debug, Clone, Copy)]
pub struct MujocoArg {
    /// The MuJoCo library to step on: 3.17 (linked, the default) or 2.2 (Debian's 2.2.2, opened
    /// at run time; a build with `make build MUJOCO22=1`). Reported in every JSON output.
    #[arg(long = "mujoco", default_value = "3.17", value_parser = parse_mujoco)]
    pub mujoco: Mujoco,
}

fn parse_mujoco(s: &str) -> Result<Mujoco, String> {
    let m = Mujoco::from_name(s).map_err(|e| e.to_string())?;
    if !m.built() {
        return Err(cedm_sim::SimError::MujocoNotBuilt.to_string());
    }
    Ok(m)
}

/// The most episodes one `rollout`, `eval` or `run` takes: beyond it a run is a typo, not a
/// plan (and `--seed` leaves room for it).
pub const MAX_EPISODES: usize = 100_000;

/// Refuse a `--seed` whose episodes' seeds, `seed` to `seed + span`, would pass `u64::MAX` and
/// wrap around to 0, so that its later episodes repeat seed 0's. The one seed check: `rollout`,
/// `eval` and `run` (span: the most episodes, [`MAX_EPISODES`]) and `datagen` (span: its
/// episodes' seed offsets, `cedm_sim::datagen::seed_span`). `episodes` says whose seeds.
pub fn check_seed(seed: u64, span: u64, episodes: &str) -> Result<()> {
    let max = u64::MAX - span;
    if seed > max {
        bail!(
            "--seed {seed} leaves no room for {episodes}: their seeds, seed + 0 to seed + {span}, \
             would pass 2^64 - 1 and wrap around to 0, repeating the episodes of seed 0; give a \
             --seed of at most {max}"
        );
    }
    Ok(())
}

/// `--seed` of a closed loop, through [`check_seed`].
fn parse_seed(s: &str) -> Result<u64, String> {
    let seed: u64 = s.parse().map_err(|e| format!("{e}"))?;
    check_seed(seed, MAX_EPISODES as u64, "100000 episodes").map_err(|e| e.to_string())?;
    Ok(seed)
}

/// Refuse an `--episodes` outside 1 to [`MAX_EPISODES`] (`rollout`, `eval`, `run`).
pub fn check_episodes(episodes: usize) -> Result<()> {
    if !(1..=MAX_EPISODES).contains(&episodes) {
        bail!("--episodes {episodes}: give 1 to {MAX_EPISODES} episodes");
    }
    Ok(())
}

/// The policy and the task of a closed loop (`rollout`, `eval`, `run`).
#[derive(Args, Debug, Clone)]
pub struct ClosedLoopArgs {
    /// The policy .safetensors (written by `python -m cedm_export export` or `train`).
    #[arg(long)]
    pub policy: PathBuf,
    /// The task; defaults to the env the policy was exported for.
    #[arg(long, value_enum)]
    pub env: Option<EnvArg>,
    /// Run a policy in another env than its own (dims must still match).
    #[arg(long)]
    pub force_env: bool,
    #[command(flatten)]
    pub mujoco: MujocoArg,
    /// Seed of the first episode's reset noise; episode i uses seed + i (so the seed leaves
    /// room for 100,000 episodes below 2^64).
    #[arg(long, default_value_t = 0, value_parser = parse_seed)]
    pub seed: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

impl ClosedLoopArgs {
    /// The task `model` runs in: `--env`, or the env the policy was exported for. The policy and
    /// the task must agree in dims (nothing runs across them); in name too, unless
    /// `--force-env`. The one env check of `rollout`, `eval` and `run`.
    pub fn task(&self, model: &Model) -> Result<Task> {
        let own = model.config().env.as_str();
        let task = match self.env {
            Some(e) => e.task(),
            None => Task::from_name(own)?,
        };
        let spec = model.spec();
        let dims = (spec.state_dim, spec.act_dim);
        let dims_of = |t: Task| -> Result<(usize, usize)> {
            let sp = Locomotion::new(t)?.spec();
            Ok((sp.obs_dim, sp.act_dim))
        };
        // a file whose dims are not those of the env it names is inconsistent: no --env makes
        // it right, so say so rather than advise its own env
        let own_task = Task::from_name(own).ok();
        let inconsistent = match own_task {
            Some(t) => dims_of(t)? != dims,
            None => false,
        };
        let (obs, act) = dims_of(task)?;
        if (obs, act) != dims {
            if inconsistent {
                bail!(
                    "the policy file says it was made for {own}, but it acts on {}-dim \
                     observations with {} actions, which are not {own}'s: the file is \
                     inconsistent; re-export it naming the env it was trained in{}",
                    dims.0,
                    dims.1,
                    fits_dims(dims)?
                );
            }
            bail!(
                "the policy acts on {}-dim observations with {} actions, {} has {obs} and {act}; choose --env {own}",
                dims.0,
                dims.1,
                task.name(),
            );
        }
        if own != task.name() && !self.force_env {
            if inconsistent {
                bail!(
                    "the policy file says it was made for {own}, but its dims ({}-dim \
                     observations, {} actions) are {}'s, not {own}'s: the file is inconsistent; \
                     re-export it naming the env it was trained in, or pass --force-env to run \
                     it in {} anyway",
                    dims.0,
                    dims.1,
                    task.name(),
                    task.name()
                );
            }
            bail!(
                "the policy was made for {own}, not {}; pass --force-env to run it there anyway",
                task.name()
            );
        }
        Ok(task)
    }
}

/// The envs whose dims are `dims` (observations, actions), as the end of an advice ("; its
/// dims are hopper's: --env hopper --force-env runs it there"); empty where none has them.
fn fits_dims(dims: (usize, usize)) -> Result<String> {
    let mut fits = Vec::new();
    for t in Task::ALL {
        let sp = Locomotion::new(t)?.spec();
        if (sp.obs_dim, sp.act_dim) == dims {
            fits.push(t.name());
        }
    }
    Ok(match fits[..] {
        [] => String::new(),
        [one] => format!("; its dims are {one}'s: --env {one} --force-env runs it there"),
        _ => format!("; its dims fit {}", fits.join(" and ")),
    })
}

/// `--threads`, wherever work is spread over threads (`eval`'s episodes, `datagen`'s episodes and
/// ARS rollouts): each piece of work depends on its index alone, so the result is the same for
/// any number, and the default is every core.
#[derive(Args, Debug, Clone, Copy)]
pub struct Threads {
    /// Threads to spread the episodes over (default: every available core; the result is the
    /// same, bit for bit, for any number).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// The most `--threads`: beyond it the number is a typo (a command also runs no more threads
/// than it has pieces of work, and says how many ran).
pub const MAX_THREADS: usize = 1024;

impl Threads {
    /// The number asked for, or every available core; 0 and more than [`MAX_THREADS`] are
    /// refused.
    pub fn get(self) -> Result<usize> {
        match self.threads {
            Some(0) => bail!("--threads 0: use at least one thread"),
            Some(n) if n > MAX_THREADS => {
                bail!("--threads {n}: give 1 to {MAX_THREADS} threads")
            }
            Some(n) => Ok(n),
            None => Ok(std::thread::available_parallelism().map_or(1, |n| n.get())),
        }
    }
}
