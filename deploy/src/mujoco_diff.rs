//! `cedm mujoco-diff`: MuJoCo 2.2.2 against 3.17 on one task, from the same state through the
//! same fixed actions, open loop (docs/physics-versions.md).

use std::fmt::Write as _;

use anyhow::{Result, bail};
use cedm_sim::Mujoco;
use cedm_sim::versions::{Actions, Gap, divergence};
use serde::Serialize;

use crate::args::EnvArg;
use crate::out::{emit, emit_json};

/// `cedm mujoco-diff`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The task.
    #[arg(long, value_enum)]
    env: EnvArg,
    /// Control periods to step, past where an episode would end (1 to 100,000).
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Seed of the reset noise of the state both start from.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object, with the gap after every period, instead of a table.
    #[arg(long)]
    json: bool,
}

/// One action sequence's gaps.
#[derive(Serialize)]
struct Sequence {
    actions: &'static str,
    /// `max |qpos(3.17) - qpos(2.2.2)|` after each period.
    qpos: Vec<f64>,
    /// `max |qvel(3.17) - qvel(2.2.2)|` after each period.
    qvel: Vec<f64>,
    /// The first period after which the qpos gap exceeds 1e-6 (1-based), if one does.
    first_above_1e6: Option<usize>,
}

#[derive(Serialize)]
struct Report {
    env: &'static str,
    a: &'static str,
    b: &'static str,
    seed: u64,
    steps: usize,
    sequences: Vec<Sequence>,
}

/// The periods at which the text table samples the gap.
const AT: [usize; 4] = [1, 10, 100, 1000];

pub fn run(a: &Args) -> Result<()> {
    if !(1..=100_000).contains(&a.steps) {
        bail!("--steps {}: give 1 to 100000 control periods", a.steps);
    }
    // a build without the mujoco22 feature is refused by the first Locomotion::on(.., V22)
    let task = a.env.task();
    let mut sequences = Vec::new();
    for actions in Actions::ALL {
        let gaps: Vec<Gap> = divergence(task, Mujoco::V317, Mujoco::V22, actions, a.seed, a.steps)?;
        sequences.push(Sequence {
            actions: actions.name(),
            first_above_1e6: gaps.iter().position(|g| g.qpos > 1e-6).map(|i| i + 1),
            qpos: gaps.iter().map(|g| g.qpos).collect(),
            qvel: gaps.iter().map(|g| g.qvel).collect(),
        });
    }
    let r = Report {
        env: task.name(),
        a: Mujoco::V317.version(),
        b: Mujoco::V22.version(),
        seed: a.seed,
        steps: a.steps,
        sequences,
    };
    if a.json {
        return emit_json(&r);
    }
    let at: Vec<usize> = AT.iter().copied().filter(|&t| t <= a.steps).collect();
    let mut o = String::new();
    writeln!(
        o,
        "{}: MuJoCo {} against {}, from reset seed {}, open loop; largest |qpos| and |qvel| gap after",
        r.env, r.a, r.b, r.seed
    )?;
    let head: Vec<String> = at.iter().map(|t| format!("{t:>9}")).collect();
    writeln!(
        o,
        "{:<8} {:<5} {}  first qpos gap > 1e-6",
        "actions",
        "",
        head.join(" ")
    )?;
    for s in &r.sequences {
        for (what, v) in [("qpos", &s.qpos), ("qvel", &s.qvel)] {
            let cells: Vec<String> = at.iter().map(|&t| format!("{:>9.1e}", v[t - 1])).collect();
            let first = match (what, s.first_above_1e6) {
                ("qpos", Some(t)) => format!("after {t}"),
                ("qpos", None) => "never".to_string(),
                _ => String::new(),
            };
            writeln!(o, "{:<8} {what:<5} {}  {first}", s.actions, cells.join(" "))?;
        }
    }
    emit(o.trim_end())
}
