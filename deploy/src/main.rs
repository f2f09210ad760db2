//! `cedm`: inspect, replay and run CEDM policies.
//!
//! This file parses the command line and dispatches; each subcommand is one module with its
//! `Args` and its `run`. Below them: `episode` (the one closed loop, which `rollout`, `eval` and
//! `run` wrap in their hooks), `calibration` (EACE, for `eace` and `eval`), `plot`, and under
//! everything `args` (flags several commands share, limits), `files` (loading the policy, the
//! one reader of recorded steps, writing files), `stats` and `out` (printing).

mod args;
mod bench;
mod bench_sim;
mod calibration;
mod data_info;
mod datagen;
mod eace;
mod episode;
mod eval;
mod files;
mod inspect;
mod interrupt;
mod metrics;
mod mujoco_diff;
mod out;
mod plot;
mod protocol;
mod replay;
mod rollout;
mod run;
mod serve;
mod sim;
mod stats;

use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};

/// Counts allocations (`cedm bench`'s steps) and the bytes they hold (`cedm run`'s model).
#[global_allocator]
static GLOBAL: cedm_count_alloc::Counting = cedm_count_alloc::Counting;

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
    Inspect(inspect::Args),
    /// Step a MuJoCo task from a given state through given actions (open loop), or from a
    /// dataset row's recorded state through its recorded actions, measuring the drift.
    Sim(sim::Args),
    /// Run a policy closed loop in its MuJoCo task and report returns and D4RL scores
    /// (mean ± std over the episodes).
    Rollout(rollout::Args),
    /// Evaluate a policy closed loop against a target: returns, D4RL scores, W1 / KL / TV of the
    /// histogram of the feature it is measured by (the x-velocity), optionally EACE and the
    /// Figure 2 plot.
    Eval(eval::Args),
    /// Expected Agent Calibration Error (the paper's appendix D.1: alpha 10, delta 0.1, 10
    /// bins), teacher-forced over a dataset's recorded episodes.
    Eace(eace::Args),
    /// W1, KL and TV between two histograms on the same equal-width bins (as `cedm eval`
    /// computes them), for comparing saved runs.
    Metrics(metrics::Args),
    /// Generate a D4RL-style dataset from ARS behaviour policies trained here.
    Datagen(datagen::Args),
    /// Datasets: `cedm data info FILE`.
    Data {
        #[command(subcommand)]
        cmd: DataCmd,
    },
    /// Time policy steps on one pinned core, the context full: p50/p99/p99.9/max latency.
    Bench(bench::Args),
    /// Time environment steps (for the Gymnasium comparison in bench/sim_vs_gym.py).
    BenchSim(bench_sim::Args),
    /// MuJoCo 2.2.2 against 3.17 on one task: the gap between their states from the same state
    /// through the same fixed actions, open loop (a build with the mujoco22 feature).
    MujocoDiff(mujoco_diff::Args),
    /// Run a policy over a recorded episode and print the actions it predicts at every step.
    Replay(replay::Args),
    /// Run a policy closed loop as a controller: optionally paced in real time, with latency,
    /// jitter, missed deadlines, memory and faults reported (docs/deploy.md).
    Run(run::Args),
    /// Serve one policy to clients over stdio, a unix socket or UDP on loopback, in the binary
    /// message format of docs/protocol.md (one episode state per client).
    Serve(serve::Args),
}

#[derive(Subcommand, Debug)]
enum DataCmd {
    /// Episodes, returns (raw and D4RL-normalised), the best episode, the feature's histogram.
    Info(data_info::Args),
}

fn main() -> ExitCode {
    match dispatch(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.is::<interrupt::Interrupted>() => {
            eprintln!("{e}");
            ExitCode::from(interrupt::EXIT_STATUS)
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn dispatch(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Inspect(a) => inspect::run(&a),
        Cmd::Sim(a) => sim::run(&a),
        Cmd::Rollout(a) => rollout::run(&a),
        Cmd::Eval(a) => eval::run(&a),
        Cmd::Eace(a) => eace::run(&a),
        Cmd::Metrics(a) => metrics::run(&a),
        Cmd::Datagen(a) => datagen::run(&a),
        Cmd::Data {
            cmd: DataCmd::Info(a),
        } => data_info::run(&a),
        Cmd::Bench(a) => bench::run(&a),
        Cmd::BenchSim(a) => bench_sim::run(&a),
        Cmd::MujocoDiff(a) => mujoco_diff::run(&a),
        Cmd::Replay(a) => replay::run(&a),
        Cmd::Run(a) => run::run(&a),
        Cmd::Serve(a) => serve::run(&a),
    }
}
