//! The IPC subcommands of `lsogp-sim`: `stream`, `demo` and `serve`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use glam::DVec3;
use lsogp_client::Client;
use lsogp_sim::demo::{ServiceChild, WaitMode};
use lsogp_sim::output::{write_common, write_hgrm_file, LatencyUs};
use lsogp_sim::stream::{
    closed_loop, open_loop, period_of, StreamConfig, StreamResult, StreamSummary, Until,
};
use lsogp_sim::Plant;

/// `lsogp-sim stream`.
#[derive(clap::Args)]
pub struct StreamArgs {
    /// Which plant: `mecanum` or `arm` (the service must run the same preset).
    plant: Plant,
    /// The learner service's model name (its `--name`).
    #[arg(long)]
    service: String,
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

fn secs(what: &str, s: f64) -> Result<Duration> {
    if !(s.is_finite() && s > 0.0 && s < 1e9) {
        bail!("{what} must be a positive number of seconds, got {s}");
    }
    Ok(Duration::from_secs_f64(s))
}

fn wait_name(c: &mut Client) -> String {
    match c.stats().map(|s| s.wait_mode) {
        Ok(0) => "spin".into(),
        Ok(1) => "event".into(),
        _ => "unknown".into(),
    }
}

/// Write a stream's outputs and return its summary.
fn write_stream(
    dir: &Path,
    r: &StreamResult,
    cfg: &StreamConfig,
    service: &str,
    wait: &str,
    plots: bool,
) -> Result<StreamSummary> {
    write_common(dir, cfg.plant.name(), &r.run, plots)?;
    write_hgrm_file(&dir.join("start-late.hgrm"), &r.start_late)?;
    let s = StreamSummary::of(r, cfg, service, wait);
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(&s)? + "\n",
    )?;
    Ok(s)
}

fn describe(s: &StreamSummary) -> String {
    let l = &s.base.latency_us;
    format!(
        "{} over IPC at {} Hz ({} service): first goal {} in {} iterations ({} in total, {} goals); iteration latency p50 {:.1} µs, p90 {:.1}, p99 {:.1}, p99.9 {:.1}, max {:.1} µs; over 20 ms: {}; deadline misses: {} ({} slots skipped); model unavailable: {}",
        s.base.task,
        s.rate_hz,
        s.service_wait,
        if s.base.reached { "reached" } else { "NOT reached" },
        s.base.iterations,
        s.total_iterations,
        s.goals_reached,
        l.p50,
        l.p90,
        l.p99,
        l.p999,
        l.max,
        s.over_20ms,
        s.deadline_misses,
        s.skipped_slots,
        s.model_unavailable_iterations
    )
}

fn timeout_for(rate_hz: f64, ms: Option<f64>) -> Result<Duration> {
    match ms {
        Some(ms) => secs("--timeout-ms", ms / 1e3),
        None => Ok(period_of(rate_hz)?.max(Duration::from_millis(1))),
    }
}

fn bar(n: u64, visible: bool) -> indicatif::ProgressBar {
    if visible {
        indicatif::ProgressBar::new(n)
    } else {
        indicatif::ProgressBar::hidden()
    }
}

/// `lsogp-sim stream`.
pub fn stream(a: StreamArgs) -> Result<()> {
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join(format!("stream-{}", a.plant.name())));
    let period = period_of(a.rate_hz)?;
    let mut client = Client::connect(&a.service, secs("--connect-timeout", a.connect_timeout)?)
        .with_context(|| format!("connecting to the learner service {:?}", a.service))?;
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
        std::fs::write(
            out.join("summary.json"),
            serde_json::to_string_pretty(&s)? + "\n",
        )?;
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
                .unwrap_or_else(|| a.plant.default_max_iterations()),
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
        };
        let pb = bar(budget, true);
        let r = closed_loop(&mut client, &cfg, &mut |_| pb.inc(1))?;
        pb.finish_and_clear();
        let s = write_stream(&out, &r, &cfg, &a.service, &wait, !a.no_plots)?;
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
        };
        let r = closed_loop(&mut client, &cfg, &mut |_| {})?;
        let s = write_stream(
            &out.join(format!("seed-{seed}")),
            &r,
            &cfg,
            &a.service,
            &wait,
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
    println!("| seed | reached | iterations | p50 µs | p99 µs | max µs | deadline misses | model unavailable |");
    println!("| ---: | :---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    for s in &rows {
        let l = &s.base.latency_us;
        println!(
            "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {} | {} |",
            s.base.seed,
            if s.base.reached { "yes" } else { "no" },
            s.base.iterations,
            l.p50,
            l.p99,
            l.max,
            s.deadline_misses,
            s.model_unavailable_iterations
        );
    }
    let ok: Vec<&StreamSummary> = rows.iter().filter(|s| s.base.reached).collect();
    let mut its: Vec<usize> = ok.iter().map(|s| s.base.iterations).collect();
    its.sort_unstable();
    println!(
        "\n{} over IPC at {} Hz: {}/{} reached; iterations median {} max {}; deadline misses {}; model unavailable {}",
        a.plant.name(),
        a.rate_hz,
        ok.len(),
        rows.len(),
        its.get(its.len() / 2).copied().unwrap_or(0),
        its.last().copied().unwrap_or(0),
        rows.iter().map(|s| s.deadline_misses).sum::<u64>(),
        rows.iter().map(|s| s.model_unavailable_iterations).sum::<u64>()
    );
    std::fs::create_dir_all(&out)?;
    std::fs::write(
        out.join("batch.json"),
        serde_json::to_string_pretty(&rows)? + "\n",
    )?;
    eprintln!("outputs in {}", out.display());
    Ok(())
}

/// `lsogp-sim demo`.
#[derive(clap::Args)]
pub struct DemoArgs {
    /// Output folder (default: out/demo).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Rate of the first run of each task.
    #[arg(long, default_value_t = 100.0)]
    rate_hz: f64,
    /// Rate of the fast run of each task.
    #[arg(long, default_value_t = 1000.0)]
    fast_rate_hz: f64,
    /// The service's waiting strategy.
    #[arg(long, value_enum, default_value = "event")]
    wait: WaitMode,
    /// Seed of the runs.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Iteration budget per run (default: the paper's, 250 mecanum and 500 arm); a small
    /// number gives a quick check.
    #[arg(long)]
    max_iterations: Option<usize>,
    /// Skip the PNG plots.
    #[arg(long)]
    no_plots: bool,
}

/// One row of the demo's table.
#[derive(serde::Serialize)]
struct DemoRow {
    run: String,
    summary: StreamSummary,
    paper_iterations: usize,
}

/// `lsogp-sim demo`.
pub fn demo(a: DemoArgs) -> Result<()> {
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from("out/demo"));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let exe = std::env::current_exe().context("locating the lsogp-sim binary")?;
    let removed = lsogp_client::cleanup_dead_nodes();
    if removed > 0 {
        eprintln!("removed the iceoryx2 resources of {removed} dead processes");
    }
    let base = format!("lsogp-demo-{}", std::process::id());
    let mut rows: Vec<DemoRow> = Vec::new();
    let mut interrupted = false;
    'plants: for plant in [Plant::Mecanum, Plant::Arm] {
        let name = format!("{base}-{}", plant.name());
        let log = out.join(format!("{}-service.log", plant.name()));
        let mut child = ServiceChild::spawn(&exe, &name, plant, a.wait, &log)?;
        eprintln!(
            "started the {} learner service {name:?} (pid {}, --wait {}, log {})",
            plant.name(),
            child.pid().unwrap_or(0),
            a.wait.name(),
            log.display()
        );
        let mut client = Client::connect(&name, Duration::from_secs(10))
            .with_context(|| format!("the service did not come up; see {}", log.display()))?;
        for rate in [a.rate_hz, a.fast_rate_hz] {
            client.reset().context("resetting the model")?;
            let max_iterations = a
                .max_iterations
                .unwrap_or_else(|| plant.default_max_iterations());
            let cfg = StreamConfig {
                plant,
                rate_hz: rate,
                until: Until::Goal { max_iterations },
                seed: a.seed,
                goal: None,
                timeout: timeout_for(rate, None)?,
                spin: lsogp_sim::stream::SPIN_MARGIN,
            };
            let pb = bar(max_iterations as u64, true);
            pb.set_message(format!("{} at {rate} Hz", plant.name()));
            let r = closed_loop(&mut client, &cfg, &mut |_| pb.inc(1))?;
            pb.finish_and_clear();
            let label = format!("{}-{}hz", plant.name(), rate);
            let s = write_stream(
                &out.join(&label),
                &r,
                &cfg,
                &name,
                a.wait.name(),
                !a.no_plots,
            )?;
            eprintln!("{}", describe(&s));
            let stop = s.interrupted;
            rows.push(DemoRow {
                run: label,
                summary: s,
                paper_iterations: plant.default_max_iterations(),
            });
            if stop {
                interrupted = true;
                break 'plants;
            }
        }
        drop(client);
        let status = child.stop(Duration::from_secs(5))?;
        if !status.success() {
            eprintln!(
                "the {} service exited with {status}; see {}",
                plant.name(),
                log.display()
            );
        }
    }
    println!("| run | reached | iterations (paper: within) | p50 µs | p99 µs | max µs | 20 ms ÷ max | deadline misses | model unavailable |");
    println!("| --- | :---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    for r in &rows {
        let s = &r.summary;
        let l: &LatencyUs = &s.base.latency_us;
        let ratio = 20_000.0 / l.max.max(1e-3);
        let ratio = if ratio < 10.0 {
            format!("{ratio:.2}×")
        } else {
            format!("{ratio:.0}×")
        };
        println!(
            "| {} at {} Hz | {} | {} ({}) | {:.1} | {:.1} | {:.1} | {ratio} | {} | {} |",
            s.base.task,
            s.rate_hz,
            if s.base.reached { "yes" } else { "no" },
            s.base.iterations,
            r.paper_iterations,
            l.p50,
            l.p99,
            l.max,
            s.deadline_misses,
            s.model_unavailable_iterations
        );
    }
    std::fs::write(
        out.join("demo.json"),
        serde_json::to_string_pretty(&rows)? + "\n",
    )?;
    eprintln!(
        "{}plots and summaries in {}",
        if interrupted { "interrupted; " } else { "" },
        out.display()
    );
    Ok(())
}

/// `lsogp-sim serve`.
#[derive(clap::Args)]
pub struct ServeArgs {
    /// Model name N (services N/samples, N/query, N/batch, N/wake).
    #[arg(long)]
    name: String,
    /// The plant whose Table I parameters the model uses.
    #[arg(long)]
    plant: Plant,
    /// Waiting strategy.
    #[arg(long, value_enum, default_value = "event")]
    wait: WaitMode,
    /// Stop when stdin closes (how a parent process stops its child, also when it dies).
    #[arg(long)]
    stop_on_eof: bool,
}

/// `lsogp-sim serve`.
pub fn serve(a: ServeArgs) -> Result<()> {
    lsogp_service::init_logging();
    lsogp_sim::demo::serve(&a.name, a.plant, a.wait, a.stop_on_eof)
}

/// `lsogp-sim timer`.
#[derive(clap::Args)]
pub struct TimerArgs {
    /// Wake-ups per second.
    #[arg(long, default_value_t = 1000.0)]
    rate_hz: f64,
    /// How long, s.
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Stop sleeping this long before each deadline and yield instead, µs.
    #[arg(long, default_value_t = 100)]
    spin_us: u64,
}

/// `lsogp-sim timer`: the stream's scheduler alone, without IPC or a learner: how late this
/// machine wakes a sleeping thread, the floor under every stream's deadline misses.
pub fn timer(a: TimerArgs) -> Result<()> {
    let period = period_of(a.rate_hz)?;
    let d = secs("--duration", a.duration)?;
    let mut sched = lsogp_sim::stream::Scheduler::new(period, Duration::from_micros(a.spin_us));
    let mut late = lsogp_sim::runner::latency_histogram();
    let end = std::time::Instant::now() + d;
    let mut n = 0u64;
    while sched.next_deadline() < end {
        lsogp_sim::runner::record(&mut late, sched.wait());
        n += 1;
    }
    let l = LatencyUs::of(&late);
    let bound = lsogp_sim::stream::PAPER_BOUND.as_nanos() as u64;
    let over: u64 = late
        .iter_recorded()
        .filter(|v| v.value_iterated_to() > bound)
        .map(|v| v.count_at_value())
        .sum();
    let j = serde_json::json!({
        "rate_hz": a.rate_hz, "spin_us": a.spin_us, "wakeups": n, "deadline_misses": sched.misses(),
        "skipped_slots": sched.skipped(), "start_late_us": l, "late_over_20ms": over,
    });
    println!("{j}");
    eprintln!(
        "{n} wake-ups at {} Hz: late p50 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs, max {:.1} µs; {} started more than a period late ({} slots skipped), {over} more than 20 ms",
        a.rate_hz,
        l.p50,
        l.p99,
        l.p999,
        l.max,
        sched.misses(),
        sched.skipped()
    );
    Ok(())
}
