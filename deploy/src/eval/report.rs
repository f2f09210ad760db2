//! What `cedm eval` reports: one struct, made of the plan and its episodes' results, that both
//! the text and `--json` read (docs/json.md).

use std::fmt::Write as _;

use anyhow::Result;
use cedm_runtime::metrics::{Distances, KL_EPS, normalise};
use serde::Serialize;

use crate::calibration::{EaceReport, EaceResult};
use crate::eval::plan::Plan;
use crate::eval::rollouts::EvalEpisode;
use crate::out::{count, emit, emit_json};
use crate::stats::{Latency, mean_std};

/// Everything `cedm eval` reports.
#[derive(Serialize)]
pub struct Report {
    pub env: &'static str,
    /// The MuJoCo the episodes ran on: `3.17.0` or `2.2.2`.
    pub mujoco: &'static str,
    pub policy: String,
    pub arch: &'static str,
    pub target: TargetSummary,
    pub episodes: Vec<EvalEpisode>,
    pub return_mean: f64,
    pub return_std: f64,
    pub normalized_mean: f64,
    pub normalized_std: f64,
    pub metrics: Metrics,
    pub histogram: Histogram,
    /// Environment steps over all episodes (each timed in `step_latency`).
    pub steps: usize,
    /// Threads the episodes ran on.
    pub threads: usize,
    /// The policy's step, observation in to action out, every step of every episode.
    pub step_latency: Latency,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eace: Option<EaceReport>,
    /// A signal stopped the run: `episodes` (and every figure) are those finished before it.
    pub interrupted: bool,
    /// The feature's name, for the text ("x-velocity", or "obs[I]").
    #[serde(skip)]
    pub feature: String,
}

/// The target the policy was given.
#[derive(Serialize)]
pub struct TargetSummary {
    pub name: String,
    /// Its length in steps.
    pub steps: usize,
    /// Its return, where it has one.
    #[serde(rename = "return")]
    pub ret: Option<f64>,
    /// What to know about the target (most of its steps outside the bins), where there is any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// The rollout's feature histogram against the target's.
#[derive(Serialize)]
pub struct Metrics {
    pub w1: f64,
    pub kl: f64,
    pub tv: f64,
    pub kl_direction: &'static str,
    pub kl_eps: f64,
    pub w1_episode_mean: f64,
    pub w1_episode_std: f64,
    /// What was compared with what.
    pub pooled: &'static str,
}

/// The histograms the metrics are of, on the policy's bins.
#[derive(Serialize)]
pub struct Histogram {
    pub feature_index: usize,
    pub edges: Vec<f64>,
    /// Counts of every episode's features, pooled.
    pub rollout: Vec<u64>,
    /// The target episode's whole feature histogram, summing to 1.
    pub target: Vec<f64>,
}

impl Report {
    /// The report of `plan`'s episodes (`results`, in episode order) and its EACE.
    pub fn of(plan: &Plan, results: Vec<EvalEpisode>, eace: Option<EaceResult>) -> Report {
        let target = &plan.target;
        let mut pooled = vec![0u64; target.bins.len()];
        for r in &results {
            pooled.iter_mut().zip(&r.counts).for_each(|(p, c)| *p += c);
        }
        let d = Distances::between(&normalise(&pooled), &target.hist, target.bins.width());
        let (rm, rs) = mean_std(results.iter().map(|r| r.episode.ret));
        let (nm, ns) = mean_std(results.iter().map(|r| r.episode.normalized));
        let (wm, ws) = mean_std(results.iter().map(|r| r.w1));
        let mut lat: Vec<f64> = results
            .iter()
            .flat_map(|r| r.step_us.iter().map(|&us| us as f64))
            .collect();
        Report {
            env: plan.task.name(),
            mujoco: plan.mujoco.version(),
            policy: plan.policy.clone(),
            arch: plan.model.config().arch.name(),
            target: TargetSummary {
                name: target.name.clone(),
                steps: target.len,
                ret: target.episode_return,
                note: target.note.clone(),
            },
            return_mean: rm,
            return_std: rs,
            normalized_mean: nm,
            normalized_std: ns,
            metrics: Metrics {
                w1: d.w1,
                kl: d.kl,
                tv: d.tv,
                kl_direction: "KL(rollout || target)",
                kl_eps: KL_EPS,
                w1_episode_mean: wm,
                w1_episode_std: ws,
                pooled: "rollout histogram pooled over all episodes (features after each step), target histogram of the whole target episode",
            },
            histogram: Histogram {
                feature_index: target.feature_index,
                edges: target.bins.edges().to_vec(),
                rollout: pooled,
                target: target.hist.clone(),
            },
            steps: lat.len(),
            threads: plan.threads,
            step_latency: Latency::of_us(&mut lat),
            eace: eace.map(|e| e.report()),
            interrupted: results.len() < plan.episodes,
            episodes: results,
            feature: target.feature.clone(),
        }
    }

    /// Print the report: text, or one JSON object.
    pub fn print(&self, json: bool) -> Result<()> {
        if json {
            return emit_json(self);
        }
        emit(&self.text()?)
    }

    fn text(&self) -> Result<String> {
        let r = self;
        let mut o = String::new();
        writeln!(
            o,
            "{} ({}) in {} on MuJoCo {}, target {}",
            r.policy, r.arch, r.env, r.mujoco, r.target.name
        )?;
        if let Some(n) = &r.target.note {
            writeln!(o, "note: {n}")?;
        }
        for e in &r.episodes {
            let ep = &e.episode;
            writeln!(
                o,
                "  episode seed {:>3}: {:>4} steps ({}), return {:>8.1}, normalised {:>6.1}, W1 {:.3}",
                ep.seed, ep.steps, ep.end, ep.ret, ep.normalized, e.w1
            )?;
        }
        writeln!(
            o,
            "{}: return {:.1} ± {:.1}, D4RL-normalised {:.1} ± {:.1} (mean ± std)",
            count(r.episodes.len(), "episode"),
            r.return_mean,
            r.return_std,
            r.normalized_mean,
            r.normalized_std
        )?;
        let mt = &r.metrics;
        writeln!(
            o,
            "{} histogram vs target (pooled): W1 {:.4}  KL {:.4}  TV {:.4}   (per episode W1 {:.3} ± {:.3})",
            r.feature, mt.w1, mt.kl, mt.tv, mt.w1_episode_mean, mt.w1_episode_std,
        )?;
        if let Some(e) = &r.eace {
            writeln!(
                o,
                "EACE {:.4}, mean action error {:.4}, over {} teacher-forced steps of {} (EACE \
                 alone rewards a policy that is wrong with low confidence: read the two together)",
                e.eace,
                e.mean_error,
                e.steps,
                count(e.episodes, "episode"),
            )?;
        }
        let l = &r.step_latency;
        writeln!(
            o,
            "step latency: p50 {:.0} us, p99 {:.0} us, max {:.0} us over {} steps on {}",
            l.p50_us,
            l.p99_us,
            l.max_us,
            r.steps,
            count(r.threads, "thread")
        )?;
        if r.interrupted {
            writeln!(
                o,
                "interrupted: every figure above is of the episodes finished"
            )?;
        }
        Ok(o)
    }
}
