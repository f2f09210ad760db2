//! `cedm eval`: a policy closed loop in MuJoCo, measured against a target as the paper does
//! (returns, D4RL scores, W1 / KL / TV of the feature's histogram, optionally EACE and the
//! Figure 2 plot).
//!
//! Plan, then run, each module below the one before: `plan` holds the flags (`Args`) and turns
//! them into a checked `Plan` (with `target`, what the policy is asked to do); `rollouts` runs
//! its episodes on threads; `report` is what is printed, made of the plan and the episodes'
//! results. Nothing imports upward: `report` → `rollouts` → `plan` → `target`.

pub mod plan;
pub mod report;
pub mod rollouts;
pub mod target;

use anyhow::Result;

use crate::calibration::eace;
pub use crate::eval::plan::Args;
use crate::eval::plan::Plan;
use crate::eval::report::Report;
use crate::eval::rollouts::rollouts;
use crate::interrupt::{self, Interrupted};
use crate::plot;

pub fn run(a: &Args) -> Result<()> {
    let plan = Plan::new(a)?;
    interrupt::watch()?;
    // the short work first: a fault in it ends the run before the episodes
    let eace = plan
        .eace
        .as_ref()
        .map(|setup| eace(&plan.model, setup))
        .transpose()?;
    let results = rollouts(&plan)?;
    let report = Report::of(&plan, results, eace);
    report.print(plan.json)?;
    if report.interrupted {
        return Err(Interrupted {
            finished: report.episodes.len(),
            asked: plan.episodes,
            what: "episodes",
            reported: "the report above covers those (no plot written)",
        }
        .into());
    }
    if let Some(p) = &plan.plot {
        figure2(&report).write(p)?;
        if !plan.json {
            eprintln!("wrote {}", p.display());
        }
    }
    Ok(())
}

/// What Figure 2 draws of a report.
fn figure2(r: &Report) -> plot::Figure2<'_> {
    plot::Figure2 {
        arch: r.arch,
        env: r.env,
        feature: &r.feature,
        target_name: &r.target.name,
        edges: &r.histogram.edges,
        rollout: &r.histogram.rollout,
        target: &r.histogram.target,
        w1: r.metrics.w1,
        kl: r.metrics.kl,
        tv: r.metrics.tv,
        returns: r.episodes.iter().map(|e| e.episode.ret).collect(),
        return_mean: r.return_mean,
        return_std: r.return_std,
    }
}
