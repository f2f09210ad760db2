//! `cedm eval`'s episodes: closed loop on scoped threads, episode `i` on reset seed `seed + i`
//! whichever thread runs it, results kept in episode order, so they are the same for any thread
//! count.

use anyhow::Result;
use cedm_models::Model;
use cedm_runtime::metrics::{Distances, normalise};
use cedm_runtime::{Conditioning, FeatureHistogram, SequenceModel};
use cedm_sim::{Locomotion, Mujoco, Task};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::episode::{Episode, closed_loop};
use crate::eval::target::{Target, measure_of};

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

fn run_episode(
    model: &Model,
    target: &Target,
    env: &mut Locomotion,
    seed: u64,
    fi: usize,
) -> Result<EvalEpisode> {
    let m = measure_of(model)?;
    let mut policy = model.policy();
    if let Some(rows) = &target.rows {
        policy.set_conditioning(Conditioning::Histogram {
            rows,
            n_bins: m.bins.len(),
        })?;
    }
    if let (Some(ret), Conditioning::ReturnToGo { scale, .. }) = (target.ret, model.conditioning())
    {
        policy.set_conditioning(Conditioning::ReturnToGo { target: ret, scale })?;
    }
    let mut hist = FeatureHistogram::new(m.bins);
    let mut step_us = Vec::with_capacity(1000);
    let episode = closed_loop(&mut policy, env, seed, |obs, us| {
        hist.add(obs[fi]);
        step_us.push(us);
    })?;
    let counts = hist.counts().to_vec();
    let w1 = Distances::between(&normalise(&counts), &target.hist, m.bins.width()).w1;
    Ok(EvalEpisode {
        episode,
        w1,
        counts,
        step_us,
    })
}

/// Run `episodes` closed-loop episodes on `threads` threads; results in episode order.
#[allow(clippy::too_many_arguments)]
pub fn rollouts(
    model: &Model,
    task: Task,
    mujoco: Mujoco,
    target: &Target,
    episodes: usize,
    seed: u64,
    threads: usize,
    progress: bool,
) -> Result<Vec<EvalEpisode>> {
    let fi = measure_of(model)?.feature_index;
    let threads = threads.clamp(1, episodes.max(1));
    let bar = if progress {
        ProgressBar::new(episodes as u64)
    } else {
        ProgressBar::hidden()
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
                    let mut env = match Locomotion::on(task, mujoco) {
                        Ok(e) => e,
                        Err(e) => return vec![(j, Err(e.into()))],
                    };
                    let mut out = Vec::new();
                    for i in (j..episodes).step_by(threads) {
                        out.push((i, run_episode(model, target, &mut env, seed + i as u64, fi)));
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
    slots
        .into_iter()
        .map(|s| s.unwrap_or_else(|| Err(anyhow::anyhow!("an episode was not run"))))
        .collect()
}
