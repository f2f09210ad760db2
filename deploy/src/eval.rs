//! `cedm eval` (a policy closed loop in MuJoCo, measured against a target as the paper does) and
//! `cedm eace` (its calibration error, teacher-forced over recorded episodes).
//!
//! Episodes are spread over threads, episode `i` on reset seed `seed + i` whichever thread runs
//! it, and the rollout histogram is a sum of integer counts: the result is the same for any
//! thread count.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, Result, bail};
use cedm_models::format::HeldOutCfg;
use cedm_models::{Measure, Model};
use cedm_runtime::metrics::{Distances, Eace, EaceParams, KL_EPS, normalise};
use cedm_runtime::{Conditioning, FeatureHistogram, HistMode, SequenceModel};
use cedm_sim::{Locomotion, Task, score};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::args::{ClosedLoopArgs, count};
use crate::emit;
use crate::files::{Array, read_arrays};
use crate::sim::EpisodeEnd;

/// What the policy is asked to do (`--target`).
#[derive(Clone, Debug, PartialEq)]
pub enum TargetArg {
    /// The target the policy was exported with (the training dataset's best episode).
    Best,
    /// One of the held-out targets the policy file carries (0-4 best, 5-9 median).
    Heldout(usize),
    /// A recorded episode: a .safetensors with observations [T, S] (and rewards [T]).
    File(PathBuf),
    /// A synthetic feature sequence: constant MEAN, or MEAN + STD * N(0, 1) drawn from --seed.
    Velocity { mean: f64, std: f64 },
}

impl std::str::FromStr for TargetArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let num = |v: &str, what: &str| {
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or(format!("{what} '{v}' is not a finite number"))
        };
        if s == "best" {
            return Ok(TargetArg::Best);
        }
        if let Some(i) = s.strip_prefix("heldout:") {
            return i.parse().map(TargetArg::Heldout).map_err(|_| {
                format!("heldout:{i}: give the index of a held-out target, 0..9 (`cedm inspect`)")
            });
        }
        if let Some(v) = s.strip_prefix("velocity:") {
            let mut it = v.splitn(2, ':');
            let mean = num(it.next().unwrap_or_default(), "velocity mean")?;
            let std = it
                .next()
                .map(|x| num(x, "velocity std"))
                .transpose()?
                .unwrap_or(0.0);
            if std < 0.0 {
                return Err(format!("velocity std {std} is negative"));
            }
            return Ok(TargetArg::Velocity { mean, std });
        }
        if s.is_empty() {
            return Err("empty target; use best, heldout:I, FILE or velocity:MEAN[:STD]".into());
        }
        let path = PathBuf::from(s);
        if !path.exists() {
            return Err(format!(
                "{s} is no file; a target is best, heldout:I, velocity:MEAN[:STD] or the path \
                 of a recorded episode (.safetensors)"
            ));
        }
        Ok(TargetArg::File(path))
    }
}

/// A resolved target: what conditions the policy and what its rollout is measured against.
pub struct Target {
    pub name: String,
    /// Distribution-to-go rows for histogram kinds (None: the policy's own).
    pub rows: Option<Vec<f32>>,
    /// Initial return for return-conditioned kinds (None: the policy's own).
    pub ret: Option<f64>,
    /// The target episode's whole feature histogram, summing to 1.
    pub hist: Vec<f64>,
    pub len: usize,
    /// The target episode's return, where it has one (reported, whatever the kind).
    pub episode_return: Option<f64>,
}

fn measure_of(model: &Model) -> Result<&Measure> {
    model.common().measure.as_ref().context(
        "this policy file carries no bins or target histogram, so its behaviour cannot be \
         measured; re-export it with a current `python -m cedm_export export` or `train`",
    )
}

fn hist_of(bins: &cedm_runtime::Bins, features: &[f32]) -> Vec<f64> {
    let mut h = FeatureHistogram::new(*bins);
    features.iter().for_each(|&x| h.add(x));
    normalise(h.counts())
}

fn hist_mode(model: &Model) -> HistMode {
    match model.config().hist_mode {
        Some(cedm_models::format::HistModeCfg::Normalized) => HistMode::Normalized,
        _ => HistMode::Cdt,
    }
}

/// Features and return of a target made from features: rows for histogram kinds, the return for
/// return-conditioned ones.
fn from_features(
    model: &Model,
    name: String,
    features: &[f32],
    ret: Option<f64>,
) -> Result<Target> {
    let m = measure_of(model)?;
    let max = model.spec().max_ep_len;
    if features.is_empty() {
        bail!("target {name} is empty");
    }
    if features.len() > max {
        bail!(
            "target {name} has {} steps; the policy's episodes end at max_ep_len = {max}",
            features.len()
        );
    }
    if let Some(i) = features.iter().position(|v| !v.is_finite()) {
        bail!("target {name}: feature at step {i} is NaN or infinite");
    }
    let hist = hist_of(&m.bins, features);
    let (rows, ret_cond) = if model.config().arch.is_histogram() {
        let mut rows = vec![0.0f32; features.len() * m.bins.len()];
        m.bins.dist_to_go(features, hist_mode(model), &mut rows)?;
        (Some(rows), None)
    } else {
        let r = ret.with_context(|| {
            format!(
                "target {name} gives no return, and a {} policy is conditioned on a return; \
                 use a histogram kind (cedt, cedc, cedmamba) for a velocity target",
                model.config().arch.name()
            )
        })?;
        (None, Some(r))
    };
    Ok(Target {
        name,
        rows,
        ret: ret_cond,
        hist,
        len: features.len(),
        episode_return: ret,
    })
}

pub fn resolve_target(model: &Model, arg: &TargetArg, seed: u64) -> Result<Target> {
    let m = measure_of(model)?;
    let cfg = model.config();
    match arg {
        TargetArg::Best => Ok(Target {
            name: format!(
                "best (training episode {})",
                cfg.target_episode.unwrap_or_default()
            ),
            rows: None,
            ret: None,
            hist: m.target_hist.clone(),
            len: cfg.target_len.unwrap_or(model.spec().max_ep_len),
            episode_return: cfg.target_return,
        }),
        TargetArg::Heldout(i) => {
            let h = m.heldout.get(*i).with_context(|| {
                format!(
                    "heldout:{i}: the policy carries {} held-out targets (0..{})",
                    m.heldout.len(),
                    m.heldout.len().saturating_sub(1)
                )
            })?;
            let name = format!("heldout:{i} ({} {}, episode {})", h.rank, i % 5, h.episode);
            from_features(model, name, &h.features, Some(h.ret))
        }
        TargetArg::File(path) => {
            let mut a = read_arrays(path)?;
            let obs = a.remove("observations").with_context(|| {
                format!(
                    "{} has no 'observations' tensor; a target file is one recorded episode",
                    path.display()
                )
            })?;
            let s = model.spec().state_dim;
            if obs.shape.len() != 2 || obs.shape[1] != s {
                bail!(
                    "{}: observations have shape {:?}, the policy needs [T, {s}]",
                    path.display(),
                    obs.shape
                );
            }
            let t = obs.shape[0];
            if let Some(n) = episode_count(&a, t)
                && n > 1
            {
                bail!(
                    "{} holds {n} episodes; a target is one episode: use heldout:I, or save one episode",
                    path.display()
                );
            }
            let fi = m.feature_index;
            let features: Vec<f32> = (0..t).map(|r| obs.data[r * s + fi] as f32).collect();
            let ret = a.get("rewards").map(|r| r.data.iter().sum::<f64>());
            from_features(model, path.display().to_string(), &features, ret)
        }
        TargetArg::Velocity { mean, std } => {
            use rand::SeedableRng;
            use rand_distr::{Distribution, Normal};
            // a mean outside the bins puts the whole target in an edge bin: not what was meant
            let edges = measure_of(model)?.bins.edges().to_vec();
            let (lo, hi) = (edges[0], edges[edges.len() - 1]);
            if !(lo..=hi).contains(mean) {
                bail!(
                    "--target velocity:{mean} lies outside the policy's x-velocity bins \
                     [{lo:.2}, {hi:.2}] (the range of its training data): every target step \
                     would fall in an edge bin; give a velocity within them"
                );
            }
            let len = cfg.target_len.unwrap_or(1000).min(model.spec().max_ep_len);
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            let normal = Normal::new(*mean, *std).context("velocity target")?;
            let features: Vec<f32> = (0..len)
                .map(|_| {
                    if *std > 0.0 {
                        normal.sample(&mut rng) as f32
                    } else {
                        *mean as f32
                    }
                })
                .collect();
            from_features(
                model,
                format!("velocity {mean} m/s (std {std})"),
                &features,
                None,
            )
        }
    }
}

/// Complete episodes (terminal or timeout) in a file that has the flags, None if it has none.
fn episode_count(a: &std::collections::HashMap<String, Array>, rows: usize) -> Option<usize> {
    let term = a.get("terminals")?;
    let tout = a.get("timeouts");
    let n = (0..rows.min(term.data.len()))
        .filter(|&i| {
            term.data[i] > 0.0 || tout.is_some_and(|t| t.data.get(i).is_some_and(|v| *v > 0.0))
        })
        .count();
    Some(n.max(1))
}

#[derive(Serialize, Clone)]
pub struct EpisodeResult {
    pub seed: u64,
    #[serde(rename = "return")]
    pub ret: f64,
    pub normalized: f64,
    pub length: usize,
    pub end: &'static str,
    pub w1: f64,
    #[serde(skip)]
    counts: Vec<u64>,
    #[serde(skip)]
    step_us: Vec<f32>,
}

fn run_episode(
    model: &Model,
    target: &Target,
    env: &mut Locomotion,
    seed: u64,
    fi: usize,
) -> Result<EpisodeResult> {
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
    let EpisodeEnd { steps, ret, end } =
        crate::sim::closed_loop(&mut policy, env, seed, |obs, us| {
            hist.add(obs[fi]);
            step_us.push(us);
        })?;
    let counts = hist.counts().to_vec();
    let w1 = Distances::between(&normalise(&counts), &target.hist, m.bins.width()).w1;
    Ok(EpisodeResult {
        seed,
        ret,
        normalized: score::normalized_score(env.task().name(), ret).unwrap_or(f64::NAN),
        length: steps,
        end,
        w1,
        counts,
        step_us,
    })
}

/// Run `episodes` closed-loop episodes on `threads` threads; results in episode order.
pub fn rollouts(
    model: &Model,
    task: Task,
    target: &Target,
    episodes: usize,
    seed: u64,
    threads: usize,
    progress: bool,
) -> Result<Vec<EpisodeResult>> {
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
    let mut slots: Vec<Option<Result<EpisodeResult>>> = (0..episodes).map(|_| None).collect();
    std::thread::scope(|sc| {
        let handles: Vec<_> = (0..threads)
            .map(|j| {
                let bar = &bar;
                sc.spawn(move || -> Vec<(usize, Result<EpisodeResult>)> {
                    let mut env = match Locomotion::new(task) {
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

/// Mean and population standard deviation (numpy's `std`, ddof 0), as D4RL reports returns.
pub(crate) fn mean_std(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = v.clone().count().max(1) as f64;
    let m = v.clone().sum::<f64>() / n;
    let var = v.map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, var.sqrt())
}

fn percentile(sorted: &[f32], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i] as f64
}

/// Everything `cedm eval` reports.
#[derive(Serialize)]
pub struct Report {
    pub env: &'static str,
    pub policy: String,
    pub arch: &'static str,
    pub target: serde_json::Value,
    pub episodes: Vec<EpisodeResult>,
    pub return_mean: f64,
    pub return_std: f64,
    pub normalized_mean: f64,
    pub normalized_std: f64,
    pub metrics: serde_json::Value,
    pub histogram: serde_json::Value,
    pub latency_us: serde_json::Value,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eace: Option<serde_json::Value>,
}

/// `cedm eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    common: ClosedLoopArgs,
    /// Episodes per target (CDT evaluates 20).
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// best, heldout:I (0-4 best, 5-9 median), a recorded episode FILE, or velocity:MEAN[:STD].
    #[arg(long, default_value = "best")]
    target: TargetArg,
    /// Also measure EACE, teacher-forced over this dataset's held-out episodes (for example
    /// the zoo's heldout.safetensors).
    #[arg(long)]
    eace_dataset: Option<PathBuf>,
    #[command(flatten)]
    threads: crate::args::Threads,
    /// Write the paper's Figure 2 for this run (histograms and returns) as SVG.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Overwrite --plot if it exists.
    #[arg(long)]
    force: bool,
}

pub fn eval_cmd(a: &EvalArgs) -> Result<()> {
    if let Some(p) = &a.plot {
        crate::plot::check_path(p)?;
        crate::files::check_writable(p, a.force)?;
    }
    let model = crate::load_model(&a.common.policy)?;
    let task = a.common.task(&model)?;
    if let Some(path) = a.eace_dataset.as_deref() {
        check_dataset_env(&model, path, a.common.force_env)?;
    }
    let threads = a.threads.get()?;
    let json = a.common.json;
    let report = evaluate(
        &model,
        &a.common.policy,
        task,
        &a.target,
        a.episodes,
        a.common.seed,
        threads,
        a.eace_dataset.as_deref(),
        !json,
    )?;
    print_report(&report, json)?;
    if let Some(p) = &a.plot {
        crate::plot::figure2(&report, p)?;
        if !json {
            eprintln!("wrote {}", p.display());
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    model: &Model,
    policy_path: &Path,
    task: Task,
    target_arg: &TargetArg,
    episodes: usize,
    seed: u64,
    threads: usize,
    eace_dataset: Option<&Path>,
    progress: bool,
) -> Result<Report> {
    if episodes == 0 {
        bail!("--episodes 0: evaluate at least one episode (CDT evaluates 20 per target)");
    }
    if episodes > 100_000 {
        bail!("--episodes {episodes} is more than 100000; evaluate fewer, in several runs");
    }
    let m = measure_of(model)?;
    let target = resolve_target(model, target_arg, seed)?;
    let results = rollouts(model, task, &target, episodes, seed, threads, progress)?;
    let mut pooled = vec![0u64; m.bins.len()];
    for r in &results {
        pooled.iter_mut().zip(&r.counts).for_each(|(p, c)| *p += c);
    }
    let p = normalise(&pooled);
    let d = Distances::between(&p, &target.hist, m.bins.width());
    let (rm, rs) = mean_std(results.iter().map(|r| r.ret));
    let (nm, ns) = mean_std(results.iter().map(|r| r.normalized));
    let (wm, ws) = mean_std(results.iter().map(|r| r.w1));
    let mut lat: Vec<f32> = results
        .iter()
        .flat_map(|r| r.step_us.iter().copied())
        .collect();
    lat.sort_by(f32::total_cmp);
    let eace = eace_dataset
        .map(|path| eace_over(model, path, EpisodeSet::Heldout))
        .transpose()?;
    Ok(Report {
        env: task.name(),
        policy: policy_path.display().to_string(),
        arch: model.config().arch.name(),
        target: serde_json::json!({"name": target.name, "length": target.len,
                                   "return": target.episode_return}),
        return_mean: rm,
        return_std: rs,
        normalized_mean: nm,
        normalized_std: ns,
        metrics: serde_json::json!({
            "w1": d.w1, "kl": d.kl, "tv": d.tv,
            "kl_direction": "KL(rollout || target)", "kl_eps": KL_EPS,
            "w1_episode_mean": wm, "w1_episode_std": ws,
            "pooled": "rollout histogram pooled over all episodes (features after each step), target histogram of the whole target episode",
        }),
        histogram: serde_json::json!({
            "feature_index": m.feature_index,
            "edges": m.bins.edges(),
            "rollout": pooled,
            "target": target.hist,
        }),
        latency_us: serde_json::json!({
            "p50": percentile(&lat, 0.5), "p99": percentile(&lat, 0.99), "max": lat.last().copied().unwrap_or(0.0),
            "steps": lat.len(), "threads": threads,
        }),
        eace: eace.map(|e| e.to_json()),
        episodes: results,
    })
}

pub fn print_report(r: &Report, json: bool) -> Result<()> {
    if json {
        return emit(&serde_json::to_string_pretty(r)?);
    }
    let mut o = String::new();
    writeln!(
        o,
        "{} ({}) in {}, target {}",
        r.policy,
        r.arch,
        r.env,
        r.target["name"].as_str().unwrap_or("")
    )?;
    for e in &r.episodes {
        writeln!(
            o,
            "  episode seed {:>3}: {:>4} steps ({}), return {:>8.1}, normalised {:>6.1}, W1 {:.3}",
            e.seed, e.length, e.end, e.ret, e.normalized, e.w1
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
        "x-velocity histogram vs target (pooled): W1 {:.4}  KL {:.4}  TV {:.4}   (per episode W1 {:.3} ± {:.3})",
        mt["w1"].as_f64().unwrap_or(f64::NAN),
        mt["kl"].as_f64().unwrap_or(f64::NAN),
        mt["tv"].as_f64().unwrap_or(f64::NAN),
        mt["w1_episode_mean"].as_f64().unwrap_or(f64::NAN),
        mt["w1_episode_std"].as_f64().unwrap_or(f64::NAN),
    )?;
    if let Some(e) = &r.eace {
        writeln!(
            o,
            "EACE {:.4} over {} teacher-forced steps of {} (mean action error {:.4})",
            e["eace"].as_f64().unwrap_or(f64::NAN),
            e["steps"],
            count(
                e["episodes"].as_u64().unwrap_or_default() as usize,
                "episode"
            ),
            e["mean_error"].as_f64().unwrap_or(f64::NAN)
        )?;
    }
    writeln!(
        o,
        "step latency: p50 {:.0} us, p99 {:.0} us, max {:.0} us over {} steps",
        r.latency_us["p50"].as_f64().unwrap_or(f64::NAN),
        r.latency_us["p99"].as_f64().unwrap_or(f64::NAN),
        r.latency_us["max"].as_f64().unwrap_or(f64::NAN),
        r.latency_us["steps"]
    )?;
    emit(&o)
}

/// Which episodes of a dataset EACE covers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum EpisodeSet {
    /// The policy's held-out targets (all of a `heldout.safetensors` written by training).
    Heldout,
    /// Every complete episode of the file.
    All,
}

/// Recorded episodes of a dataset file (complete ones: a terminal or a timeout ends each).
pub struct Episodes {
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub bounds: Vec<(usize, usize)>,
    /// For a held-out file (`level: heldout`, written by `train`): the training dataset's
    /// indices of its episodes, in its order.
    pub heldout_of: Option<Vec<usize>>,
}

pub fn read_episodes(path: &Path, s: usize, a: usize) -> Result<Episodes> {
    let mut arr = read_arrays(path)?;
    let mut take = |name: &str, cols: Option<usize>, why: &str| {
        crate::files::take(&mut arr, path, name, cols, why)
    };
    let obs = take(
        "observations",
        Some(s),
        &format!("the policy needs {s}-dim observations"),
    )?;
    let act = take(
        "actions",
        Some(a),
        &format!("the policy needs {a}-dim actions"),
    )?;
    let rew = take("rewards", None, "")?;
    let d4rl = "a dataset needs terminals and timeouts (D4RL keys)";
    let term = take("terminals", None, d4rl)?;
    let tout = take("timeouts", None, d4rl)?;
    let n = rew.shape[0];
    if obs.shape[0] != n || act.shape[0] != n || term.shape[0] != n || tout.shape[0] != n {
        bail!("{}: the D4RL keys have different lengths", path.display());
    }
    let mut bounds = Vec::new();
    let mut start = 0;
    for i in 0..n {
        if term.data[i] > 0.0 || tout.data[i] > 0.0 {
            bounds.push((start, i + 1));
            start = i + 1;
        }
    }
    if bounds.is_empty() {
        bail!(
            "{} holds no complete episode (no terminal or timeout is set)",
            path.display()
        );
    }
    let meta: serde_json::Value = crate::files::metadata(path, "dataset")
        .and_then(|m| serde_json::from_str(&m).ok())
        .unwrap_or_default();
    let heldout_of = (meta["level"] == "heldout").then(|| {
        meta["episodes"]
            .as_array()
            .map(|v| {
                v.iter()
                    .filter_map(|e| e.as_u64())
                    .map(|e| e as usize)
                    .collect()
            })
            .unwrap_or_default()
    });
    let f = |v: Array| v.data.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
    Ok(Episodes {
        observations: f(obs),
        actions: f(act),
        rewards: f(rew),
        bounds,
        heldout_of,
    })
}

/// EACE with its context: the value and what it covered.
pub struct EaceResult {
    pub eace: Eace,
    pub episodes: usize,
    pub source: String,
}

impl EaceResult {
    pub fn to_json(&self) -> serde_json::Value {
        let p = EaceParams::default();
        serde_json::json!({
            "eace": self.eace.value(), "steps": self.eace.steps(), "episodes": self.episodes,
            "mean_error": self.eace.mean_error(), "alpha": p.alpha, "delta": p.delta, "confidence_bins": p.bins,
            "teacher_forcing": true, "dataset": self.source,
            "bins": self.eace.bins().iter().map(|(n, c, a)| serde_json::json!({"steps": n, "confidence": c, "accuracy": a})).collect::<Vec<_>>(),
        })
    }
}

/// EACE over recorded episodes with teacher forcing: each episode is its own target (its
/// distribution-to-go rows, or its return), the recorded actions fill the context, and each
/// step's prediction is compared with the recorded action.
/// Refuse a dataset recorded in another env than the policy's (by the env its metadata names;
/// HalfCheetah and Walker2d share dims, so dims alone cannot tell), unless `force_env`.
pub fn check_dataset_env(model: &Model, path: &Path, force_env: bool) -> Result<()> {
    let meta = crate::files::metadata(path, "dataset").unwrap_or_default();
    let recorded = serde_json::from_str::<serde_json::Value>(&meta)
        .ok()
        .and_then(|v| v.get("env").and_then(|e| e.as_str()).map(String::from));
    let own = &model.config().env;
    match recorded {
        Some(env) if &env != own && !force_env => bail!(
            "{} was recorded in {env}, but the policy was made for {own}; pass a {own} dataset, \
             or --force-env to measure it there anyway",
            path.display()
        ),
        _ => Ok(()),
    }
}

/// Episode `i` of `eps` must be the held-out episode `h` the policy recorded: its length and
/// return (to 1e-3 of it), or the EACE would be of other episodes than the policy held out.
fn same_episode(eps: &Episodes, path: &Path, i: usize, h: &HeldOutCfg) -> Result<()> {
    let (b0, b1) = eps.bounds[i];
    let ret: f64 = eps.rewards[b0..b1].iter().map(|&r| r as f64).sum();
    if b1 - b0 != h.len || (ret - h.ret).abs() > 1e-3 * h.ret.abs().max(1.0) {
        bail!(
            "episode {i} of {} has {} steps and return {ret:.1}, but the policy's held-out \
             episode {} had {} steps and return {:.1}: the file is not the dataset (or held-out \
             file) this policy was trained with; pass that one, or --episodes all",
            path.display(),
            b1 - b0,
            h.episode,
            h.len,
            h.ret
        );
    }
    Ok(())
}

pub fn eace_over(model: &Model, path: &Path, set: EpisodeSet) -> Result<EaceResult> {
    let spec = model.spec();
    let (s, a) = (spec.state_dim, spec.act_dim);
    let eps = read_episodes(path, s, a)?;
    let held = &model.config().heldout;
    let chosen: Vec<usize> = match (set, &eps.heldout_of) {
        (EpisodeSet::All, _) => (0..eps.bounds.len()).collect(),
        (EpisodeSet::Heldout, Some(of)) => {
            // a held-out file: its episodes must be this policy's (when it lists them)
            if !held.is_empty() {
                let mut mine: Vec<usize> = held.iter().map(|h| h.episode).collect();
                let mut its = of.clone();
                mine.sort_unstable();
                its.sort_unstable();
                if mine != its || of.len() != eps.bounds.len() {
                    bail!(
                        "{} holds the held-out episodes {of:?} of another run, but this policy \
                         held out {mine:?} of its training dataset: pass the heldout.safetensors \
                         written with this policy, or --episodes all",
                        path.display()
                    );
                }
                for (i, e) in of.iter().enumerate() {
                    if let Some(h) = held.iter().find(|h| h.episode == *e) {
                        same_episode(&eps, path, i, h)?;
                    }
                }
            }
            (0..eps.bounds.len()).collect()
        }
        (EpisodeSet::Heldout, None) => {
            if held.is_empty() {
                bail!("the policy lists no held-out episodes; pass --episodes all");
            }
            for h in held {
                if h.episode >= eps.bounds.len() {
                    bail!(
                        "{} has {} episodes but the policy's held-out episode {} is beyond them: \
                         is it the training dataset? pass its heldout.safetensors, or --episodes all",
                        path.display(),
                        eps.bounds.len(),
                        h.episode
                    );
                }
                same_episode(&eps, path, h.episode, h)?;
            }
            held.iter().map(|h| h.episode).collect()
        }
    };
    let m = measure_of(model);
    let mut eace = Eace::new(EaceParams::default());
    for &e in &chosen {
        let (b0, b1) = eps.bounds[e];
        let len = (b1 - b0).min(spec.max_ep_len);
        let mut policy = model.policy();
        let rows;
        match model.conditioning() {
            Conditioning::Histogram { n_bins, .. } => {
                let m = m.as_ref().map_err(|e| anyhow::anyhow!("{e}"))?;
                let fi = m.feature_index;
                let feats: Vec<f32> = (b0..b0 + len)
                    .map(|t| eps.observations[t * s + fi])
                    .collect();
                let mut r = vec![0.0f32; len * n_bins];
                m.bins.dist_to_go(&feats, hist_mode(model), &mut r)?;
                rows = r;
                policy.set_conditioning(Conditioning::Histogram {
                    rows: &rows,
                    n_bins,
                })?;
            }
            Conditioning::ReturnToGo { scale, .. } => {
                let ret: f64 = eps.rewards[b0..b1].iter().map(|&r| r as f64).sum();
                policy.set_conditioning(Conditioning::ReturnToGo { target: ret, scale })?;
            }
        }
        for t in b0..b0 + len {
            let last = if t == b0 {
                0.0
            } else {
                eps.rewards[t - 1] as f64
            };
            let pred = policy.step(&eps.observations[t * s..(t + 1) * s], last)?;
            let recorded = &eps.actions[t * a..(t + 1) * a];
            eace.add(pred, recorded);
            policy.feed_action(recorded)?;
        }
    }
    Ok(EaceResult {
        eace,
        episodes: chosen.len(),
        source: path.display().to_string(),
    })
}
