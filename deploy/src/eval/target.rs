//! `cedm eval --target`: what the policy is asked to do (`TargetArg`, as parsed), and the
//! `Target` it resolves to: what conditions the policy and what its rollout is measured against,
//! with the policy's measure (its feature and bins).

use std::path::PathBuf;

use anyhow::{Context as _, Result, bail};
use cedm_models::{Measure, Model};
use cedm_runtime::metrics::normalise;
use cedm_runtime::{Bins, FeatureHistogram, SequenceModel};

use crate::files::{Dataset, For, Want};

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
    /// What the user should know about the target (most of it outside the bins).
    pub note: Option<String>,
    /// The observation the policy is measured on, and its bins (the policy's measure).
    pub feature_index: usize,
    pub bins: Bins,
    /// The feature's name: "x-velocity" where it is the env's, else "obs[I]".
    pub feature: String,
}

/// The feature `measure` bins, by name: "x-velocity" where it is the env's
/// (`x_velocity_index`), else "obs[I]".
pub fn feature_name(measure: &Measure, x_velocity_index: usize) -> String {
    if measure.feature_index == x_velocity_index {
        "x-velocity".to_string()
    } else {
        format!("obs[{}]", measure.feature_index)
    }
}

impl Target {
    /// What `arg` asks of `model`, measured by `m` (the model's), on the feature named
    /// `feature` ([`feature_name`]): a velocity target drawn from `seed`, a FILE target read
    /// for the policy (refused if recorded in another env, unless `force_env`).
    pub fn resolve(
        model: &Model,
        m: &Measure,
        arg: &TargetArg,
        seed: u64,
        force_env: bool,
        feature: String,
    ) -> Result<Target> {
        let cfg = model.config();
        let of = Features {
            model,
            m,
            feature: &feature,
        };
        Ok(match arg {
            TargetArg::Best => Target {
                name: format!(
                    "best (training episode {})",
                    cfg.target_episode.unwrap_or_default()
                ),
                rows: None,
                ret: None,
                hist: m.target_hist.clone(),
                len: cfg.target_len.unwrap_or(model.spec().max_ep_len),
                episode_return: cfg.target_return,
                note: None,
                feature_index: m.feature_index,
                bins: m.bins,
                feature: feature.clone(),
            },
            TargetArg::Heldout(i) => {
                if m.heldout.is_empty() {
                    bail!(
                        "heldout:{i}: this policy carries no held-out targets (only `python -m \
                         cedm_export train` writes them; `export` does not know which episodes \
                         training held out): use --target best, a recorded episode FILE (one \
                         episode of the run's heldout.safetensors), or velocity:MEAN"
                    );
                }
                let h = m.heldout.get(*i).with_context(|| {
                    format!(
                        "heldout:{i}: the policy carries {} held-out targets, heldout:0 to heldout:{}",
                        m.heldout.len(),
                        m.heldout.len() - 1
                    )
                })?;
                let name = format!("heldout:{i} ({} {}, episode {})", h.rank, i % 5, h.episode);
                of.target(name, &h.features, Ok(h.ret))?
            }
            TargetArg::File(path) => {
                let want = Want::default();
                let ep = Dataset::read(path, For::Policy { model, force_env }, want)?;
                ep.one_episode(
                    "a target is one episode: use heldout:I, or save one episode \
                     (scripts/episode_target.py)",
                )?;
                let fi = m.feature_index;
                let features: Vec<f32> =
                    (0..ep.rows).map(|t| ep.observation(t)[fi] as f32).collect();
                let ret = match ep.rewards {
                    Some(_) => Ok(ep.ret(0..ep.rows)),
                    None => Err(
                        "the file has no 'rewards' tensor to sum: give a recorded episode with \
                         its rewards, or use a histogram kind (cedt, cedc, cedmamba), which needs \
                         none",
                    ),
                };
                of.target(path.display().to_string(), &features, ret)?
            }
            TargetArg::Velocity { mean, std } => {
                use rand::SeedableRng;
                use rand_distr::{Distribution, Normal};
                // a mean outside the bins puts the whole target in an edge bin: not what was meant.
                // The edges are printed in full (Display's shortest round-trip form): a rounded
                // bound would refuse a velocity it shows as inside.
                let edges = m.bins.edges();
                let (lo, hi) = (edges[0], edges[edges.len() - 1]);
                if !(lo..=hi).contains(mean) {
                    bail!(
                        "--target velocity:{mean} lies outside the policy's {feature} bins \
                         [{lo}, {hi}] (the range of its training data): every target step \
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
                of.target(
                    format!("velocity {mean} m/s (std {std})"),
                    &features,
                    Err(
                        "a velocity target has none: use a histogram kind (cedt, cedc, cedmamba) \
                         for a velocity target, or a recorded episode FILE with rewards",
                    ),
                )?
            }
        })
    }
}

/// A target made from a sequence of features, for `model` measured by `m`.
struct Features<'a> {
    model: &'a Model,
    m: &'a Measure,
    feature: &'a str,
}

impl Features<'_> {
    /// Rows for histogram kinds, the return (`ret`, or why there is none) for
    /// return-conditioned ones.
    fn target(&self, name: String, features: &[f32], ret: Result<f64, &str>) -> Result<Target> {
        let (model, m) = (self.model, self.m);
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
        let mut h = FeatureHistogram::new(m.bins);
        features.iter().for_each(|&x| h.add(x));
        let hist = normalise(h.counts());
        let (rows, ret_cond) = if model.config().arch.is_histogram() {
            let mut rows = vec![0.0f32; features.len() * m.bins.len()];
            m.bins.dist_to_go(features, model.hist_mode(), &mut rows)?;
            (Some(rows), None)
        } else {
            let r = ret.map_err(|fix| {
                anyhow::anyhow!(
                    "target {name} gives no return, and a {} policy is conditioned on a return; {fix}",
                    model.config().arch.name()
                )
            })?;
            (None, Some(r))
        };
        Ok(Target {
            note: self.outside_note(&name, features),
            name,
            rows,
            ret: ret_cond,
            hist,
            len: features.len(),
            episode_return: ret.ok(),
            feature_index: m.feature_index,
            bins: m.bins,
            feature: self.feature.to_string(),
        })
    }

    /// A note when half or more of a target's features lie outside the bins: they all count in
    /// the two edge bins, so the histogram the rollout is measured against is mostly those.
    fn outside_note(&self, name: &str, features: &[f32]) -> Option<String> {
        let bins = &self.m.bins;
        let (lo, hi) = (bins.edges()[0], bins.edges()[bins.len()]);
        let out = features
            .iter()
            .filter(|&&x| !(lo..=hi).contains(&(x as f64)))
            .count();
        let have = match self.feature {
            "x-velocity" => "have an x-velocity".to_string(),
            f => format!("have {f}"),
        };
        (2 * out >= features.len()).then(|| {
            format!(
                "{out} of the {} steps of target {name} {have} outside the policy's bins \
                 [{lo}, {hi}] (the range of its training data); each counts in an edge \
                 bin, so the target's histogram is mostly its edge bins",
                features.len()
            )
        })
    }
}
