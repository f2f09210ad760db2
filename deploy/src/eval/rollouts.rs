//! `cedm eval`'s episodes: the plan's policy closed loop on scoped threads, episode `i` on reset
//! seed `seed + i` whichever thread runs it, results kept in episode order, so they are the same
//! for any thread count. A signal (after `interrupt::watch`) stops every thread at its next
//! step: the episodes finished before it are returned, the ones cut short are not.

use std::time::Duration;

use anyhow::Result;
use cedm_runtime::metrics::{Distances, normalise};
use cedm_runtime::{Conditioning, FeatureHistogram, SequenceModel};
use cedm_sim::Locomotion;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::episode::{End, Episode, Hook, closed_loop};
use crate::eval::plan::Plan;
use crate::interrupt;

/// One episode of `cedm eval`: what every closed loop reports, and its W1 to the target.
#[derive(Serialize, Clone)]
pub struct EvalEpisode {
    #[serde(flatten)]
    pub episode: Episode,
    /// W1 between this episode's feature histogram and the target's.
    pub w1: f64,
    /// This episode's feature histogram (counts).
    #[serde(skip)]
    pub counts: Vec<u64>,
    /// Each policy step's time, microseconds.
    #[serde(skip)]
    pub step_us: Vec<f32>,
}

/// What eval watches of each step: the feature after it, and the policy step's time.
struct Watch {
    feature_index: usize,
    hist: FeatureHistogram,
    step_us: Vec<f32>,
}

impl Hook for Watch {
    fn stepped(&mut self, took: Duration) {
        self.step_us.push(took.as_secs_f32() * 1e6);
    }

    fn after_step(&mut self, obs: &[f32], _fault: bool, _warned: bool) -> Option<End> {
        self.hist.add(obs[self.feature_index]);
        None
    }
}

fn run_episode(plan: &Plan, env: &mut Locomotion, seed: u64) -> Result<EvalEpisode> {
    let (model, target) = (&plan.model, &plan.target);
    let mut policy = model.policy();
    if let Some(rows) = &target.rows {
        policy.set_conditioning(Conditioning::Histogram {
            rows,
            n_bins: target.bins.len(),
        })?;
    }
    if let (Some(ret), Conditioning::ReturnToGo { scale, .. }) = (target.ret, model.conditioning())
    {
        policy.set_conditioning(Conditioning::ReturnToGo { target: ret, scale })?;
    }
    let mut watch = Watch {
        feature_index: target.feature_index,
        hist: FeatureHistogram::new(target.bins),
        step_us: Vec::with_capacity(1000),
    };
    let episode = closed_loop(&mut policy, env, seed, &mut watch)?;
    let counts = watch.hist.counts().to_vec();
    let w1 = Distances::between(&normalise(&counts), &target.hist, target.bins.width()).w1;
    Ok(EvalEpisode {
        episode,
        w1,
        counts,
        step_us: watch.step_us,
    })
}

/// The plan's episodes on its threads; results in episode order: all of them, or after a signal
/// those finished before it (fewer than `plan.episodes`).
pub fn rollouts(plan: &Plan) -> Result<Vec<EvalEpisode>> {
    let (episodes, threads) = (plan.episodes, plan.threads);
    let bar = if plan.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(episodes as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} episodes, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("eval");
    let mut slots: Vec<Option<Result<EvalEpisode>>> = (0..episodes).map(|_| None).collect();
    std::thread::scope(|sc| {
        let handles: Vec<_> = (0..threads)
            .map(|j| {
                let bar = &bar;
                sc.spawn(move || -> Vec<(usize, Result<EvalEpisode>)> {
                    let mut env = match Locomotion::on(plan.task, plan.mujoco) {
                        Ok(e) => e,
                        Err(e) => return vec![(j, Err(e.into()))],
                    };
                    let mut out = Vec::new();
                    for i in (j..episodes).step_by(threads) {
                        let r = run_episode(plan, &mut env, plan.seed + i as u64);
                        if matches!(&r, Ok(e) if e.episode.end == End::Interrupted) {
                            break;
                        }
                        out.push((i, r));
                        bar.inc(1);
                    }
                    out
                })
            })
            .collect();
        for h in handles {
            match h.join() {
                Ok(v) => v.into_iter().for_each(|(i, r)| slots[i] = Some(r)),
                Err(_) => slots.push(Some(Err(anyhow::anyhow!("an evaluation thread panicked")))),
            }
        }
    });
    bar.finish_and_clear();
    if interrupt::requested() {
        return slots.into_iter().flatten().collect();
    }
    slots
        .into_iter()
        .map(|s| s.unwrap_or_else(|| Err(anyhow::anyhow!("an episode was not run"))))
        .collect()
}
