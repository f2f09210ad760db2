//! `cedm`: inspect, replay and run CEDM policies.

mod args;
mod bench;
mod data;
mod eval;
mod files;
mod plot;
mod protocol;
mod run;
mod serve;
mod sim;

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context as _, Result, bail};
use cedm_models::{CondData, Model, PolicyFile};
use cedm_runtime::{Feed, SequenceModel, replay};
use clap::{Parser, Subcommand, ValueEnum};

use crate::args::EnvArg;

/// Deploy offline-RL sequence-model policies (DT, DC, DMamba and their CEDM variants: CEDT,
/// CEDC, CEDMamba) exported by `python -m cedm_export`.
#[derive(Parser, Debug)]
#[command(name = "cedm", version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Print a policy's config and a summary of its tensors.
    Inspect {
        /// The policy .safetensors (also accepted as the first argument).
        #[arg(long = "policy", value_name = "POLICY")]
        policy_flag: Option<PathBuf>,
        /// The policy .safetensors, as in `cedm inspect FILE`.
        #[arg(
            value_name = "POLICY",
            required_unless_present = "policy_flag",
            conflicts_with = "policy_flag"
        )]
        policy: Option<PathBuf>,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Step a MuJoCo task from a given state through given actions (open loop), or from a
    /// dataset row's recorded state through its recorded actions, measuring the drift.
    Sim(sim::SimArgs),
    /// Run a policy closed loop in its MuJoCo task and report returns and D4RL scores
    /// (mean ± std over the episodes).
    Rollout(sim::RolloutArgs),
    /// Evaluate a policy closed loop against a target: returns, D4RL scores, W1 / KL / TV of the
    /// x-velocity histogram, optionally EACE and the Figure 2 plot.
    Eval(eval::EvalArgs),
    /// Expected Agent Calibration Error (the paper's appendix D.1: alpha 10, delta 0.1, 10
    /// bins), teacher-forced over a dataset's recorded episodes.
    Eace {
        /// The policy .safetensors.
        #[arg(long)]
        policy: PathBuf,
        /// A dataset with the D4RL keys (the zoo's heldout.safetensors, or the training dataset).
        #[arg(long)]
        dataset: PathBuf,
        /// The policy's held-out episodes (default) or every episode of the file.
        #[arg(long, value_enum, default_value_t = eval::EpisodeSet::Heldout)]
        episodes: eval::EpisodeSet,
        /// Measure on a dataset recorded in another env than the policy's.
        #[arg(long)]
        force_env: bool,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// W1, KL and TV between two histograms on the same equal-width bins (as `cedm eval`
    /// computes them), for comparing saved runs.
    Metrics {
        /// The first histogram (the rollout): comma-separated counts or probabilities.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        p: Vec<f64>,
        /// The second histogram (the target), on the same bins.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        q: Vec<f64>,
        /// Bin width.
        #[arg(long, default_value_t = 1.0)]
        width: f64,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Generate a D4RL-style dataset from ARS behaviour policies trained here.
    Datagen(data::DatagenArgs),
    /// Datasets: `cedm data info FILE`.
    Data {
        #[command(subcommand)]
        cmd: DataCmd,
    },
    /// Time policy steps on one pinned core, the context full: p50/p99/p99.9/max latency.
    Bench(bench::BenchArgs),
    /// Time environment steps (for the Gymnasium comparison in bench/sim_vs_gym.py).
    BenchSim {
        /// The task.
        #[arg(long, value_enum)]
        env: EnvArg,
        /// Environment steps to time (the env is reset whenever an episode ends).
        #[arg(long, default_value_t = 20_000)]
        steps: usize,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Run a policy over a recorded episode and print the actions it predicts at every step.
    Replay {
        /// The policy .safetensors.
        #[arg(long)]
        policy: PathBuf,
        /// A trajectory .safetensors with observations [T,S], actions [T,A], rewards [T].
        #[arg(long)]
        trajectory: PathBuf,
        /// Which actions fill the context: the recorded ones (teacher forcing) or the policy's own.
        #[arg(long, value_enum, default_value_t = FeedArg::Recorded)]
        feed: FeedArg,
        /// Print {"actions": [[...], ...]}.
        #[arg(long)]
        json: bool,
    },
    /// Run a policy closed loop as a controller: optionally paced in real time, with latency,
    /// jitter, missed deadlines, memory and faults reported (docs/deploy.md).
    Run(run::RunArgs),
    /// Serve one policy to clients over stdio, a unix socket or UDP on loopback, in the binary
    /// message format of docs/protocol.md (one episode state per client).
    Serve(serve::ServeArgs),
}

#[derive(Subcommand, Debug)]
enum DataCmd {
    /// Episodes, returns (raw and D4RL-normalised), the best episode, the feature's histogram.
    Info(data::InfoArgs),
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum FeedArg {
    /// The recorded actions (teacher forcing).
    Recorded,
    /// The policy's own actions.
    Own,
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Inspect {
            policy_flag,
            policy,
            json,
        } => match policy_flag.or(policy) {
            Some(p) => inspect(&p, json),
            None => bail!("give the policy: cedm inspect --policy FILE"),
        },
        Cmd::Run(a) => run::run_cmd(&a),
        Cmd::Serve(a) => serve::serve_cmd(&a),
        Cmd::Replay {
            policy,
            trajectory,
            feed,
            json,
        } => replay_cmd(&policy, &trajectory, feed, json),
        Cmd::Sim(a) => sim::sim_cmd(&a),
        Cmd::Bench(args) => bench::bench_cmd(&args),
        Cmd::BenchSim { env, steps, json } => sim::bench_sim(env, steps, json),
        Cmd::Datagen(a) => data::datagen_cmd(&a),
        Cmd::Data {
            cmd: DataCmd::Info(a),
        } => data::info_cmd(&a),
        Cmd::Eval(a) => eval::eval_cmd(&a),
        Cmd::Metrics { p, q, width, json } => metrics_cmd(&p, &q, width, json),
        Cmd::Eace {
            policy,
            dataset,
            episodes,
            force_env,
            json,
        } => {
            let model = load_model(&policy)?;
            eval::check_dataset_env(&model, &dataset, force_env)?;
            let r = eval::eace_over(&model, &dataset, episodes)?;
            if json {
                return emit(&serde_json::to_string_pretty(&r.to_json())?);
            }
            emit(&format!(
                "EACE {:.4} over {} teacher-forced steps of {} of {} (alpha 10, delta 0.1, 10 bins); mean action error {:.4}",
                r.eace.value(),
                r.eace.steps(),
                args::count(r.episodes, "episode"),
                dataset.display(),
                r.eace.mean_error()
            ))
        }
        Cmd::Rollout(a) => sim::rollout_cmd(&a),
    }
}

fn metrics_cmd(p: &[f64], q: &[f64], width: f64, json: bool) -> Result<()> {
    use cedm_runtime::metrics::{Distances, KL_EPS};
    if p.len() != q.len() || p.is_empty() {
        bail!(
            "--p has {} bins and --q {}; give two non-empty histograms over the same bins",
            p.len(),
            q.len()
        );
    }
    if !(width.is_finite() && width > 0.0) {
        bail!("--width {width}: give the bins' positive width");
    }
    let norm = |h: &[f64], name: &str| -> Result<Vec<f64>> {
        if let Some(i) = h.iter().position(|v| !v.is_finite() || *v < 0.0) {
            bail!("--{name}[{i}] = {} is not a non-negative number", h[i]);
        }
        // scaled by the largest count first, so that counts near f64::MAX do not sum to inf
        let top = h.iter().copied().fold(0.0, f64::max);
        if top <= 0.0 {
            bail!("--{name} sums to zero; a histogram needs some mass");
        }
        let s: f64 = h.iter().map(|v| v / top).sum();
        Ok(h.iter().map(|v| v / top / s).collect())
    };
    let (p, q) = (norm(p, "p")?, norm(q, "q")?);
    let d = Distances::between(&p, &q, width);
    if json {
        return emit(
            &serde_json::json!({"w1": d.w1, "kl": d.kl, "tv": d.tv, "kl_direction": "KL(p || q)", "kl_eps": KL_EPS})
                .to_string(),
        );
    }
    emit(&format!(
        "W1 {:.6}  KL(p||q) {:.6} (eps {KL_EPS:e})  TV {:.6}",
        d.w1, d.kl, d.tv
    ))
}

pub(crate) fn load_model(path: &Path) -> Result<Model> {
    Model::from_path(path).with_context(|| policy_error(path))
}

/// The context of a policy that failed to load: what the file is instead, when it is another
/// of the project's kinds (a dataset, a trajectory, ...).
pub(crate) fn policy_error(path: &Path) -> String {
    match files::kind_of(path) {
        Some((kind, hint)) if kind != "a policy file" => format!(
            "loading policy {}: it is {kind}, not a policy; {hint}, and give --policy a file of \
             python -m cedm_export export or train",
            path.display()
        ),
        _ => format!("loading policy {}", path.display()),
    }
}

fn inspect(path: &Path, json: bool) -> Result<()> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let model = Model::from_bytes(&bytes).with_context(|| policy_error(path))?;
    let file = PolicyFile::parse(&bytes)?;
    let cfg = model.config();
    let tensors = file.tensors();
    let params: usize = tensors
        .iter()
        .filter(|t| !t.name.starts_with("cedm."))
        .map(|t| t.shape.iter().product::<usize>())
        .sum();
    let raw_config: serde_json::Value = serde_json::from_str(file.meta("config").unwrap_or("{}"))?;
    if json {
        let t: Vec<_> = tensors
            .iter()
            .map(|t| serde_json::json!({"name": t.name, "dtype": t.dtype, "shape": t.shape}))
            .collect();
        let out = serde_json::json!({"config": raw_config, "parameters": params, "tensors": t});
        return emit(&serde_json::to_string_pretty(&out)?);
    }
    let mut o = String::new();
    writeln!(o, "policy {}", path.display())?;
    writeln!(
        o,
        "  {} on {}: S={} A={} hidden={} layers={} heads={} inner={} K={} max_ep_len={} activation={}",
        cfg.arch.name(),
        cfg.env,
        cfg.state_dim,
        cfg.act_dim,
        cfg.hidden_size,
        cfg.n_layer,
        cfg.n_head,
        cfg.n_inner,
        cfg.context_len,
        cfg.max_ep_len,
        cfg.activation.name()
    )?;
    if let Some(w) = cfg.conv_window {
        writeln!(o, "  convolution window {w} (exact streaming step)")?;
    }
    if let (Some(e), Some(n), Some(dc), Some(r)) =
        (cfg.d_inner, cfg.d_state, cfg.d_conv, cfg.dt_rank)
    {
        writeln!(
            o,
            "  mamba: d_inner {e}, d_state {n}, d_conv {dc}, dt_rank {r} (window recomputed every step)"
        )?;
    }
    match &model.common().cond {
        CondData::ReturnToGo { target, scale } => writeln!(
            o,
            "  conditioning: return-to-go, target {target}, scale {scale}"
        ),
        CondData::Histogram {
            rows,
            n_bins,
            edges,
            ..
        } => writeln!(
            o,
            "  conditioning: {n_bins}-bin histogram of obs[{}] over [{:.4}, {:.4}], mode {}, target {} ({} rows)",
            cfg.feature_index.unwrap_or_default(),
            edges[0],
            edges[*n_bins],
            cfg.hist_mode.map_or("cdt (default)", |m| m.name()),
            cfg.target_episode
                .map_or("not recorded".to_string(), |e| format!("episode {e}")),
            rows.len() / n_bins
        ),
    }?;
    writeln!(
        o,
        "  provenance: dataset {}, checkpoint {}, exporter {}",
        cfg.provenance.dataset, cfg.provenance.checkpoint, cfg.provenance.exporter_commit
    )?;
    if let Some(t) = raw_config.pointer("/provenance/training") {
        writeln!(
            o,
            "  trained: {} steps, seed {}, {} ({}), {} s, final loss {:.5}",
            t["steps"],
            t["seed"],
            t["device"].as_str().unwrap_or("?"),
            t["threads"]
                .as_u64()
                .map_or("? threads".to_string(), |n| args::count(
                    n as usize, "thread"
                )),
            t["wall_seconds"],
            t["final_loss"].as_f64().unwrap_or(f64::NAN)
        )?;
    }
    if let Some(m) = &model.common().measure {
        writeln!(
            o,
            "  measured on obs[{}] in {} bins over [{:.4}, {:.4}]; {}{}",
            m.feature_index,
            m.bins.len(),
            m.bins.edges()[0],
            m.bins.edges()[m.bins.len()],
            args::count(m.heldout.len(), "held-out target"),
            if m.heldout.is_empty() {
                ""
            } else {
                " (cedm eval --target heldout:I):"
            }
        )?;
        for (i, h) in m.heldout.iter().enumerate() {
            writeln!(
                o,
                "    heldout:{i}  {:<6} episode {:>5}, {:>4} steps, return {:.1}",
                h.rank,
                h.episode,
                h.features.len(),
                h.ret
            )?;
        }
    }
    writeln!(
        o,
        "  {}, {params} model parameters",
        args::count(tensors.len(), "tensor")
    )?;
    for t in &tensors {
        let shape: Vec<String> = t.shape.iter().map(usize::to_string).collect();
        writeln!(
            o,
            "    {:<40} {:<5} [{}]",
            t.name,
            t.dtype,
            shape.join(", ")
        )?;
    }
    emit(&o)
}

fn replay_cmd(policy: &Path, trajectory: &Path, feed: FeedArg, json: bool) -> Result<()> {
    let model = load_model(policy)?;
    let spec = model.spec();
    let traj = files::Trajectory::read(trajectory, spec.state_dim, spec.act_dim)?;
    let feed = match feed {
        FeedArg::Recorded => Feed::Recorded,
        FeedArg::Own => Feed::Own,
    };
    let mut out = vec![0.0f32; traj.steps * spec.act_dim];
    let mut p = model.policy();
    let steps = replay(
        &mut p,
        &traj.observations,
        &traj.actions,
        &traj.rewards,
        feed,
        &mut out,
    )
    .with_context(|| format!("replaying {}", trajectory.display()))?;
    if steps == 0 {
        bail!("the policy took no step");
    }
    let rows: Vec<&[f32]> = out[..steps * spec.act_dim].chunks(spec.act_dim).collect();
    if steps < traj.steps {
        eprintln!(
            "note: the policy stopped after {steps} of {} steps (end of its target trajectory)",
            traj.steps
        );
    }
    if json {
        return emit(&serde_json::to_string(
            &serde_json::json!({ "actions": rows }),
        )?);
    }
    let mut o = String::new();
    for (t, r) in rows.iter().enumerate() {
        let cells: Vec<String> = r.iter().map(|v| format!("{v:+.5}")).collect();
        writeln!(o, "{t:5}  {}", cells.join(" "))?;
    }
    emit(&o)
}

/// Write to stdout; a closed pipe (`| head`) is not an error.
pub(crate) fn emit(text: &str) -> Result<()> {
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|_| {
        if text.ends_with('\n') {
            Ok(())
        } else {
            out.write_all(b"\n")
        }
    }) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}
