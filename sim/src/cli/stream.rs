//! `lsogp-sim stream`: the closed loop (one seed, or several with a table) or the open loop
//! against a running learner service.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use glam::DVec3;
use lsogp_sim::clock::period_of;
use lsogp_sim::open_loop::open_loop;
use lsogp_sim::output::{write_hgrm_file, write_json};
use lsogp_sim::remote::Remote;
use lsogp_sim::runner::Until;
use lsogp_sim::stream::{closed_loop, StreamConfig};
use lsogp_sim::Plant;

use super::transport::{with_remote, TransportArgs};
use super::{bar, describe, secs, tables, timeout_for, wait_name, write_stream};

/// `lsogp-sim stream`.
#[derive(clap::Args)]
pub struct StreamArgs {
    /// Which plant: `mecanum` or `arm` (the service must run the same preset).
    plant: Plant,
    /// The learner service's model name (its `--name`).
    #[arg(long)]
    service: String,
    #[command(flatten)]
    to: TransportArgs,
    /// Iterations (samples) per second.
    #[arg(long)]
    rate_hz: f64,
    /// Seed of the noise, the exploration and the goals.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run this many seeds one after the other (until the goal each), resetting the model
    /// before each, and print a table; each run writes to DIR/seed-N.
    #[arg(long, conflicts_with_all = ["duration", "open_loop"])]
    seeds: Option<u64>,
    /// Run for this many seconds; a reached goal is replaced by a new random one.
    #[arg(long, conflicts_with = "until_goal")]
    duration: Option<f64>,
    /// Stop at the first goal (the default without --duration).
    #[arg(long)]
    until_goal: bool,
    /// Iteration budget with --until-goal (default: 250 mecanum, 500 arm, as in process).
    #[arg(long, conflicts_with = "duration")]
    max_iterations: Option<usize>,
    /// First goal: `x,y,θ` for the mecanum robot, `x,y,z` for the arm.
    #[arg(long, value_parser = crate::parse_goal, conflicts_with = "open_loop")]
    goal: Option<DVec3>,
    /// Stream samples along a random walk of the inputs without control (needs --duration).
    #[arg(long, requires = "duration", conflicts_with_all = ["reset", "timeout_ms", "until_goal"])]
    open_loop: bool,
    /// Per-call timeout of the Jacobian query, ms (default: one period, at least 1 ms); a
    /// later answer counts as model unavailable.
    #[arg(long)]
    timeout_ms: Option<f64>,
    /// Change the plant before this iteration (0-based; a drift experiment, with --change):
    /// the goal in force is then replaced by a new one, and summary.json gains
    /// `after_change` for it.
    #[arg(long, requires = "change", conflicts_with = "open_loop")]
    change_at: Option<usize>,
    /// How the plant changes: `link-scale:F` or `joint-offset:RAD` (arm: the first three
    /// joints' zero), `wheel-radius:F` (mecanum).
    #[arg(long, requires = "change_at", value_parser = str::parse::<lsogp_sim::change::PlantChange>)]
    change: Option<lsogp_sim::change::PlantChange>,
    /// Stop sleeping this long before each deadline and yield instead, µs (sleep wake-ups
    /// are late by 60–100 µs on a VM; yielding costs CPU).
    #[arg(long, default_value_t = 100)]
    spin_us: u64,
    /// How long to wait for the service at start, s.
    #[arg(long, default_value_t = 10.0)]
    connect_timeout: f64,
    /// Reset the model before the run (so it starts empty, as in process).
    #[arg(long)]
    reset: bool,
    /// Output folder (default: out/stream-<plant>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Skip the PNG plots.
    #[arg(long)]
    no_plots: bool,
}

/// `lsogp-sim stream`.
pub fn stream(a: StreamArgs) -> Result<()> {
    let timeout = secs("--connect-timeout", a.connect_timeout)?;
    with_remote!(a.to, &a.service, timeout, |client| stream_on(&a, client))
}

fn stream_on<R: Remote>(a: &StreamArgs, mut client: R) -> Result<()> {
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join(format!("stream-{}", a.plant.name())));
    let period = period_of(a.rate_hz)?;
    let transport = client.transport();
    let wait = wait_name(&mut client);
    if a.open_loop {
        let d = secs("--duration", a.duration.unwrap_or(0.0))?;
        let pb = indicatif::ProgressBar::new_spinner();
        pb.set_message(format!("open loop at {} Hz for {:?}", a.rate_hz, d));
        pb.enable_steady_tick(Duration::from_millis(200));
        let spin = Duration::from_micros(a.spin_us);
        let (s, h) = open_loop(&mut client, a.plant, a.rate_hz, d, a.seed, spin)?;
        pb.finish_and_clear();
        std::fs::create_dir_all(&out)?;
        write_hgrm_file(&out.join("publish.hgrm"), &h)?;
        write_json(&out.join("summary.json"), &s)?;
        println!("{}", serde_json::to_string(&s)?);
        eprintln!(
            "{} open loop at {} Hz: {} samples in {:.2} s, publish p50 {:.2} µs p99 {:.2} µs, deadline misses {}, service learned {} dropped {}; outputs in {}",
            s.task,
            s.rate_hz,
            s.samples,
            s.elapsed_s,
            s.publish_us.p50,
            s.publish_us.p99,
            s.deadline_misses,
            s.service_learned,
            s.service_dropped,
            out.display()
        );
        return Ok(());
    }
    let until = match a.duration {
        Some(d) => Until::Elapsed(secs("--duration", d)?),
        None => Until::Goal {
            max_iterations: a
                .max_iterations
                .unwrap_or_else(|| a.plant.default_max_iterations() + a.change_at.unwrap_or(0)),
        },
    };
    let timeout = timeout_for(a.rate_hz, a.timeout_ms)?;
    let budget = match until {
        Until::Goal { max_iterations } => max_iterations as u64,
        Until::Elapsed(d) => (d.as_secs_f64() / period.as_secs_f64()).ceil() as u64,
    };
    let Some(n) = a.seeds else {
        if a.reset {
            client.reset().context("resetting the model")?;
        }
        let cfg = StreamConfig {
            plant: a.plant,
            rate_hz: a.rate_hz,
            until,
            seed: a.seed,
            goal: a.goal,
            timeout,
            spin: Duration::from_micros(a.spin_us),
            change: a.change_at.zip(a.change),
        };
        let pb = bar(budget, true);
        let r = closed_loop(&mut client, &cfg, &mut |_| pb.inc(1))?;
        pb.finish_and_clear();
        let s = write_stream(&out, &r, &cfg, &a.service, &wait, transport, !a.no_plots)?;
        println!("{}", serde_json::to_string(&s)?);
        eprintln!("{}; outputs in {}", describe(&s), out.display());
        return Ok(());
    };
    if n == 0 {
        bail!("--seeds must be at least 1");
    }
    let mut rows = Vec::new();
    let pb = bar(n, true);
    let last = a
        .seed
        .checked_add(n)
        .context("--seed + --seeds overflows")?;
    for seed in a.seed..last {
        client.reset().context("resetting the model")?;
        let cfg = StreamConfig {
            plant: a.plant,
            rate_hz: a.rate_hz,
            until,
            seed,
            goal: a.goal,
            timeout,
            spin: Duration::from_micros(a.spin_us),
            change: a.change_at.zip(a.change),
        };
        let r = closed_loop(&mut client, &cfg, &mut |_| {})?;
        let s = write_stream(
            &out.join(format!("seed-{seed}")),
            &r,
            &cfg,
            &a.service,
            &wait,
            transport,
            !a.no_plots,
        )?;
        pb.inc(1);
        let stop = s.interrupted;
        rows.push(s);
        if stop {
            break;
        }
    }
    pb.finish_and_clear();
    print!("{}", tables::seeds(a.plant.name(), a.rate_hz, &rows));
    write_json(&out.join("batch.json"), &rows)?;
    eprintln!("outputs in {}", out.display());
    Ok(())
}
