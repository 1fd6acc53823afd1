//! The IPC subcommands of `lsogp-sim`: `stream` ([`stream`]), `fleet` ([`fleet`]), `demo`
//! ([`demo`]), `serve` and `timer`, with the helpers they share; the tables they print are in
//! `tables` (the fleet's in `fleet`).

mod demo;
mod fleet;
mod stream;
mod tables;
mod transport;

use std::path::Path;
use std::time::Duration;

use anyhow::{bail, Result};
use lsogp_client::wire::WaitMode;
use lsogp_sim::clock::{period_of, Scheduler, PAPER_BOUND};
use lsogp_sim::output::{write_common, write_hgrm_file, write_json, LatencyUs};
use lsogp_sim::remote::{Remote, Transport};
use lsogp_sim::stream::{StreamConfig, StreamResult, StreamSummary};
use lsogp_sim::Plant;

pub use demo::{demo, DemoArgs};
pub use fleet::{fleet, FleetArgs};
pub use stream::{stream, StreamArgs};

pub(crate) fn secs(what: &str, s: f64) -> Result<Duration> {
    if !(s.is_finite() && s > 0.0 && s < 1e9) {
        bail!("{what} must be a positive number of seconds, got {s}");
    }
    Ok(Duration::from_secs_f64(s))
}

pub(crate) fn wait_name<R: Remote>(c: &mut R) -> String {
    match c.stats().map(|s| WaitMode::from_wire(s.wait_mode)) {
        Ok(Some(w)) => w.name().into(),
        _ => "unknown".into(),
    }
}

/// Write a stream's outputs and return its summary.
pub(crate) fn write_stream(
    dir: &Path,
    r: &StreamResult,
    cfg: &StreamConfig,
    service: &str,
    wait: &str,
    transport: Transport,
    plots: bool,
) -> Result<StreamSummary> {
    write_common(dir, cfg.plant.name(), &r.run, plots)?;
    write_hgrm_file(&dir.join("start-late.hgrm"), &r.start_late)?;
    let s = StreamSummary::of(r, cfg, service, wait, transport);
    write_json(&dir.join("summary.json"), &s)?;
    Ok(s)
}

/// `IPC` or `Zenoh`, for the lines and tables printed.
pub(crate) fn transport_label(t: Transport) -> &'static str {
    match t {
        Transport::Ipc => "IPC",
        Transport::Zenoh => "Zenoh",
    }
}

pub(crate) fn describe(s: &StreamSummary) -> String {
    let l = &s.base.latency_us;
    format!(
        "{} over {} at {} Hz ({} service): first goal {} in {} iterations{} ({} in total, {} goals); iteration latency p50 {:.1} µs, p90 {:.1}, p99 {:.1}, p99.9 {:.1}, max {:.1} µs; over 20 ms: {}; deadline misses: {} ({} slots skipped); model unavailable: {}",
        s.base.task,
        transport_label(s.transport),
        s.rate_hz,
        s.service_wait,
        if s.base.reached { "reached" } else { "NOT reached" },
        s.base.iterations,
        s.base.change_note(),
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

pub(crate) fn timeout_for(rate_hz: f64, ms: Option<f64>) -> Result<Duration> {
    match ms {
        Some(ms) => secs("--timeout-ms", ms / 1e3),
        None => Ok(period_of(rate_hz)?.max(Duration::from_millis(1))),
    }
}

pub(crate) fn bar(n: u64, visible: bool) -> indicatif::ProgressBar {
    if visible {
        indicatif::ProgressBar::new(n)
    } else {
        indicatif::ProgressBar::hidden()
    }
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
    #[arg(long, default_value = "event")]
    wait: WaitMode,
    /// Stop when stdin closes (how a parent process stops its child, also when it dies).
    #[arg(long)]
    stop_on_eof: bool,
    /// Serve over Zenoh too, listening on this endpoint, `tcp/HOST:PORT` (repeatable; the
    /// feature `zenoh`).
    #[arg(long, value_name = "ENDPOINT")]
    zenoh_listen: Vec<String>,
    /// Serve over Zenoh too, configured by this Zenoh config file (JSON5: TLS with the feature
    /// `zenoh-tls`, access control, a router); `--zenoh-listen` endpoints replace its own.
    #[arg(long, value_name = "FILE.json5")]
    zenoh_config: Option<std::path::PathBuf>,
}

/// `lsogp-sim serve`.
pub fn serve(a: ServeArgs) -> Result<()> {
    lsogp_service::init_logging();
    let zenoh = lsogp_client::Endpoints {
        listen: a.zenoh_listen.clone(),
        connect: Vec::new(),
        config: a.zenoh_config.clone(),
    };
    let zenoh = (!zenoh.is_empty()).then_some(zenoh);
    lsogp_sim::demo::serve(&a.name, a.plant, a.wait, a.stop_on_eof, zenoh)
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
    let mut sched = Scheduler::new(period, Duration::from_micros(a.spin_us));
    let mut late = lsogp_sim::runner::latency_histogram();
    let end = std::time::Instant::now() + d;
    let mut n = 0u64;
    while sched.next_deadline() < end {
        lsogp_sim::runner::record(&mut late, sched.wait());
        n += 1;
    }
    let l = LatencyUs::of(&late);
    let bound = PAPER_BOUND.as_nanos() as u64;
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
