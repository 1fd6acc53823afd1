//! `lsogp-sim`: run the paper's experiments in process, or as a separate process streaming
//! to the learner service over IPC.
//!
//! - `lsogp-sim run mecanum|arm [--seed N] [--seeds N] [--goal a,b,c] [--max-iterations N]
//!   [--out DIR] [--predict nearest|mixture:K|blend] [--topology tree|split|single]
//!   [--change-at N --change KIND [--fresh-at-change]] [--forgetting none|auto|back-to-prior]
//!   [--prior nominal]`: in process.
//! - `lsogp-sim stream mecanum|arm --service NAME --rate-hz HZ [--seed N] [--seeds N]
//!   [--duration S | --until-goal] [--open-loop] [--out DIR]`: over IPC at a fixed rate.
//!   `--transport zenoh --connect ENDPOINT` (feature `zenoh`) reaches the service over Zenoh.
//! - `lsogp-sim fleet mecanum|arm --robots K [--models shared|separate|both] [--spawn]
//!   [--transport ipc|zenoh] [--runs N] [--stagger-s S]`: K robots at once, one model or K.
//! - `lsogp-sim demo`: start the service as a child, run both tasks through it, print a table.
//! - `lsogp-sim serve --name N --plant P [--wait event|spin]`: the learner service in this
//!   binary (what the demo starts).
//! - `lsogp-sim timer [--rate-hz HZ] [--duration S]`: the scheduler alone, to see how
//!   precisely this machine wakes a thread.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use glam::DVec3;
use lsogp::{LocalLearner, PredictionMode, Topology};
use lsogp_sim::clock::Clock;
use lsogp_sim::control::Task;
use lsogp_sim::output::{write_json, write_run, LatencyUs, Summary};
use lsogp_sim::runner::{drive, latency_histogram, OnError, Plan, Until};
use lsogp_sim::Plant;
use rand::SeedableRng;

mod cli;

/// Closed-loop experiments of the LSOGP paper with a learner that starts empty.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run one experiment (or a batch over seeds) in process and write its outputs.
    Run(RunArgs),
    /// Stream to a running learner service at a fixed rate and close the loop over IPC (or
    /// Zenoh, `--transport zenoh`).
    Stream(cli::StreamArgs),
    /// K robots with their own seeds and goals close their own loops at once through one
    /// shared model, or one model each, over IPC or Zenoh; a table per robot index.
    Fleet(cli::FleetArgs),
    /// Start the learner service as a child, run the mecanum and the arm task through it at
    /// 100 Hz and at 1 kHz, stop it, print a table against the paper's figures.
    Demo(cli::DemoArgs),
    /// Run the learner service for a plant in this process (Table I parameters).
    Serve(cli::ServeArgs),
    /// The fixed-rate scheduler alone (no IPC): how late this machine wakes a sleeping
    /// thread, the floor under the stream's deadline misses.
    Timer(cli::TimerArgs),
}

#[derive(clap::Args)]
struct RunArgs {
    /// Which plant: `mecanum` (reach (0, 10, π/4)) or `arm` (touch a random reachable goal).
    plant: Plant,
    /// Seed of the noise, the exploration and (arm) the goal.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run this many seeds (seed, seed+1, …) and print a table; each run writes to DIR/seed-N.
    #[arg(long)]
    seeds: Option<u64>,
    /// Goal: `x,y,θ` (m, m, rad) for the mecanum robot, `x,y,z` (m) for the arm.
    #[arg(long, value_parser = parse_goal)]
    goal: Option<DVec3>,
    /// Iteration budget (default: 250 mecanum, 500 arm).
    #[arg(long)]
    max_iterations: Option<usize>,
    /// Output folder (default: out/<plant>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Prediction rule of the learner: `nearest` (the paper), `mixture:K` or `blend` (split
    /// topology). Default: the preset's.
    #[arg(long, value_parser = str::parse::<PredictionMode>)]
    predict: Option<PredictionMode>,
    /// Topology of the learner: `tree` (the paper's Algorithm 2), `split` or `single`.
    /// Default: the preset's; a topology given without `--predict` takes its own default rule
    /// (`nearest` for the tree, `blend` for the split tree).
    #[arg(long, value_parser = str::parse::<Topology>)]
    topology: Option<Topology>,
    /// Skip the PNG plots.
    #[arg(long)]
    no_plots: bool,
    /// Change the plant before this iteration (0-based; a drift experiment, with --change):
    /// the goal in force is then replaced by a new one, and summary.json gains
    /// `after_change` for it.
    #[arg(long, requires = "change")]
    change_at: Option<usize>,
    /// How the plant changes: `link-scale:F` or `joint-offset:RAD` (arm: the first three
    /// joints' zero), `wheel-radius:F` (mecanum).
    #[arg(long, requires = "change_at", value_parser = str::parse::<lsogp_sim::change::PlantChange>)]
    change: Option<lsogp_sim::change::PlantChange>,
    /// With --change-at: the learner forgets everything at the change and learns the changed
    /// plant from scratch (the "fresh model" baseline forgetting is measured against).
    #[arg(long, requires = "change_at", conflicts_with = "prior")]
    fresh_at_change: bool,
    /// How the learner forgets old data: `none` (the paper, the default), `auto` or
    /// `back-to-prior` (`Params::forgetting`).
    #[arg(long, value_parser = str::parse::<lsogp::Forgetting>)]
    forgetting: Option<lsogp::Forgetting>,
    /// Start from a prior mean and learn the residual: `nominal` (arm only: its kinematics with
    /// every link ±10 % off).
    #[arg(long, value_enum)]
    prior: Option<PriorArg>,
    /// With --prior: the residual model's signal variance (the preset's 1 is for the whole
    /// output; a residual of a prior with ±10 % links is about 0.1 m, variance 0.01).
    #[arg(long, default_value_t = 0.01, requires = "prior")]
    residual_signal_var: f64,
}

/// `--prior`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum PriorArg {
    /// The plant's nominal model with deliberately wrong parameters.
    Nominal,
}

pub(crate) fn parse_goal(s: &str) -> Result<DVec3, String> {
    let v: Result<Vec<f64>, _> = s.split(',').map(|p| p.trim().parse::<f64>()).collect();
    match v {
        Ok(v) if v.len() == 3 && v.iter().all(|x| x.is_finite()) => {
            Ok(DVec3::new(v[0], v[1], v[2]))
        }
        _ => Err(format!("expected three finite numbers `a,b,c`, got {s:?}")),
    }
}

fn run_one(
    a: &RunArgs,
    seed: u64,
    dir: &std::path::Path,
    bar: bool,
) -> Result<(Summary, hdrhistogram::Histogram<u64>)> {
    let preset = a.plant.learner_params();
    let topology = a.topology.unwrap_or(preset.topology);
    let prediction = a.predict.unwrap_or(match (a.topology, topology) {
        (None, _) => preset.prediction,
        (Some(_), Topology::Split) => PredictionMode::Blend,
        (Some(_), _) => PredictionMode::Nearest,
    });
    let signal_var = if a.prior.is_some() {
        a.residual_signal_var
    } else {
        preset.signal_var
    };
    let params = lsogp::Params {
        prediction,
        topology,
        signal_var,
        forgetting: a.forgetting.unwrap_or(preset.forgetting),
        ..preset
    }
    .check()
    .context("learner parameters")?;
    let mut learner = LocalLearner::new(params);
    let mut task = a.plant.task(seed, a.goal);
    if let Some(c) = a.change {
        // Refused before the run, not at the change.
        a.plant.task(seed, a.goal).change(c)?;
    }
    // With a plant change the default budget starts at the change.
    let max_it = a
        .max_iterations
        .unwrap_or_else(|| a.plant.default_max_iterations() + a.change_at.unwrap_or(0));
    if max_it == 0 {
        bail!("--max-iterations must be at least 1");
    }
    let cfg = a.plant.run_config(seed, max_it);
    let pb = if bar {
        indicatif::ProgressBar::new(max_it as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    // Goals after the first (only with a plant change), as the stream draws them.
    let mut goal_rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5bd1_e995_5bd1_e995);
    let plan = Plan {
        until: Until::Goal {
            max_iterations: max_it,
        },
        clock: Clock::Immediate,
        on_error: OnError::Stop,
        next_goal: &mut |state| a.plant.next_goal(state, &mut goal_rng),
        progress: &mut |_| pb.inc(1),
        change: a.change_at.zip(a.change),
    };
    let result = match a.prior {
        None if a.fresh_at_change => {
            let at = a.change_at.unwrap_or(0);
            let mut fresh = lsogp_sim::fresh::FreshAt::new(learner, at);
            drive(&mut fresh, &mut task, &cfg, plan)?.run
        }
        None => drive(&mut learner, &mut task, &cfg, plan)?.run,
        Some(PriorArg::Nominal) => {
            let prior = lsogp_sim::prior::NominalArm::with_link_error(0.1);
            let mut w = lsogp::WithPrior::new(learner, prior)
                .context("--prior nominal: the arm's prior (7 → 3) does not fit this plant")?;
            drive(&mut w, &mut task, &cfg, plan)?.run
        }
    };
    pb.finish_and_clear();
    let summary = write_run(dir, a.plant.name(), seed, &result, !a.no_plots)?;
    Ok((summary, result.latency))
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    lsogp_client::quiet_iceoryx2_logs();
    let a = match cli.cmd {
        Cmd::Run(a) => a,
        Cmd::Stream(a) => return cli::stream(a),
        Cmd::Demo(a) => return cli::demo(a),
        Cmd::Fleet(a) => return cli::fleet(a),
        Cmd::Serve(a) => return cli::serve(a),
        Cmd::Timer(a) => return cli::timer(a),
    };
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join(a.plant.name()));
    match a.seeds {
        None => {
            let (s, _) = run_one(&a, a.seed, &out, true)?;
            println!("{}", serde_json::to_string(&s)?);
            eprintln!(
                "{}: first goal {} in {} iterations (final error {:.4}){}, iteration time p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs; outputs in {}",
                a.plant.name(),
                if s.reached { "reached" } else { "NOT reached" },
                s.iterations,
                s.final_error,
                s.change_note(),
                s.latency_us.p50,
                s.latency_us.p99,
                s.latency_us.max,
                out.display()
            );
        }
        Some(n) => {
            if n == 0 {
                bail!("--seeds must be at least 1");
            }
            let mut pooled = latency_histogram();
            let mut rows = Vec::new();
            let bar = indicatif::ProgressBar::new(n);
            for seed in a.seed..a.seed + n {
                let (s, h) = run_one(&a, seed, &out.join(format!("seed-{seed}")), false)?;
                pooled.add(&h).context("merging histograms")?;
                rows.push(s);
                bar.inc(1);
            }
            bar.finish_and_clear();
            let ok: Vec<&Summary> = rows.iter().filter(|s| s.reached).collect();
            let mut its: Vec<usize> = ok.iter().map(|s| s.iterations).collect();
            its.sort_unstable();
            let median = its.get(its.len() / 2).copied().unwrap_or(0);
            let lat = LatencyUs::of(&pooled);
            // With a plant change: the goal after it, per seed and in the median.
            let after: Vec<_> = rows.iter().filter_map(|s| s.after_change).collect();
            let mut after_its: Vec<usize> = after
                .iter()
                .filter(|c| c.reached)
                .map(|c| c.iterations)
                .collect();
            after_its.sort_unstable();
            let after_median = after_its.get(after_its.len() / 2).copied();
            if !after.is_empty() {
                println!("| seed | after the change: reached | iterations | mean Jacobian error |");
                println!("| ---: | :---: | ---: | ---: |");
                for (s, c) in rows.iter().filter_map(|s| s.after_change.map(|c| (s, c))) {
                    println!(
                        "| {} | {} | {} | {} |",
                        s.seed,
                        if c.reached { "yes" } else { "no" },
                        c.iterations,
                        c.jacobian_error.map_or("—".into(), |e| format!("{e:.3}"))
                    );
                }
                println!(
                    "\nafter the change: {}/{} reached; iterations median {}\n",
                    after_its.len(),
                    after.len(),
                    after_median.map_or("—".into(), |m| m.to_string())
                );
            }
            println!("| seed | first goal reached | iterations | final error | p99 µs |");
            println!("| ---: | :---: | ---: | ---: | ---: |");
            for s in &rows {
                println!(
                    "| {} | {} | {} | {:.4} | {:.1} |",
                    s.seed,
                    if s.reached { "yes" } else { "no" },
                    s.iterations,
                    s.final_error,
                    s.latency_us.p99
                );
            }
            println!(
                "\n{}: {}/{} reached; iterations median {} max {}; iteration time over all runs p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs",
                a.plant.name(),
                ok.len(),
                rows.len(),
                median,
                its.last().copied().unwrap_or(0),
                lat.p50,
                lat.p99,
                lat.max
            );
            let batch = serde_json::json!({
                "task": a.plant.name(),
                "runs": rows.len(),
                "reached": ok.len(),
                "median_iterations": median,
                "max_iterations": its.last().copied().unwrap_or(0),
                "latency_us": lat,
                "after_change_reached": after_its.len(),
                "after_change_median_iterations": after_median,
                "summaries": rows,
            });
            write_json(&out.join("batch.json"), &batch)?;
            eprintln!("outputs in {}", out.display());
        }
    }
    Ok(())
}
