//! `lsogp-bench fairness`: whether saturating clients share the service fairly, and what they
//! cost a control loop beside them.
//!
//! One release `lsogp-service --preset arm`, warmed up with 5 000 acknowledged samples, then
//! three phases, each with a 1 kHz control loop asking `predict` (no seq) throughout:
//! - `unloaded`: the control loop alone, for half of `--seconds`;
//! - `batch`: `--batch-clients` clients each sending `--points`-point batches back to back
//!   (the next as soon as the last is answered), for `--seconds`;
//! - `ingest`: `--ingest-clients` clients each sending 256-row acknowledged ingest requests
//!   back to back (fresh rows), for half of `--seconds`.
//!
//! Per loaded client: the answers it got, its share of the phase's answers, and the
//! percentiles of its wait (send to answer). Per phase: the control loop's predict round trip.
//! Written to DIR/fairness.md, DIR/fairness.json, one .hgrm per phase of the control loop, and
//! DIR/control.png (its percentile curves).

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use lsogp_client::Client;
use lsogp_sim::output::LatencyUs;
use lsogp_sim::runner::{latency_histogram, record};

use crate::latency::{service_exe, warm_up, write_hgrm, Child9};
use crate::stream::Trajectory;

/// Arguments of `fairness`.
#[derive(clap::Args, Clone, Debug)]
pub struct Args {
    /// Clients sending batches back to back in the `batch` phase.
    #[arg(long, default_value_t = 8,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=12))]
    pub batch_clients: usize,
    /// Points per batch (at most 1024).
    #[arg(long, default_value_t = 1024,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=1024))]
    pub points: usize,
    /// Clients sending ingest requests back to back in the `ingest` phase.
    #[arg(long, default_value_t = 3,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=12))]
    pub ingest_clients: usize,
    /// Length of the `batch` phase, s (the other two take half as long).
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    /// Folder for fairness.md, fairness.json, the .hgrm files and control.png.
    #[arg(long, default_value = "bench/results/fairness")]
    pub out: PathBuf,
    /// Path of the lsogp-service binary (default: next to this executable).
    #[arg(long)]
    pub service: Option<PathBuf>,
}

/// Rows of one ingest request.
const INGEST_ROWS: usize = 256;

/// One loaded client's figures.
struct Share {
    answers: u64,
    wait: hdrhistogram::Histogram<u64>,
}

/// One phase: its clients and the control loop beside them.
struct Phase {
    name: &'static str,
    seconds: f64,
    clients: Vec<Share>,
    control: hdrhistogram::Histogram<u64>,
}

/// A client sending `points`-point batches back to back until `stop`.
fn batcher(name: &str, points: usize, seed: u64, stop: &AtomicBool) -> Result<Share> {
    let mut c = Client::connect(name, Duration::from_secs(10))?;
    c.set_timeout(Duration::from_secs(30));
    let mut traj = Trajectory::new(seed, false);
    let xs: Vec<f64> = (0..points).flat_map(|_| traj.next_sample().0).collect();
    let (mut means, mut vars) = (vec![0.0; points * 3], vec![0.0; points * 3]);
    let mut s = Share {
        answers: 0,
        wait: latency_histogram(),
    };
    while !stop.load(Ordering::Relaxed) {
        let t = Instant::now();
        c.predict_batch(&xs, &mut means, &mut vars)?;
        record(&mut s.wait, t.elapsed());
        s.answers += 1;
    }
    Ok(s)
}

/// A client sending 256-row ingest requests of fresh rows back to back until `stop`.
fn ingester(name: &str, seed: u64, stop: &AtomicBool) -> Result<Share> {
    let mut c = Client::connect(name, Duration::from_secs(10))?;
    c.set_timeout(Duration::from_secs(30));
    let mut traj = Trajectory::new(seed, false);
    let (mut xs, mut ys) = (
        Vec::with_capacity(INGEST_ROWS * 7),
        Vec::with_capacity(INGEST_ROWS * 3),
    );
    let mut s = Share {
        answers: 0,
        wait: latency_histogram(),
    };
    while !stop.load(Ordering::Relaxed) {
        xs.clear();
        ys.clear();
        for _ in 0..INGEST_ROWS {
            let (x, y) = traj.next_sample();
            xs.extend_from_slice(&x);
            ys.extend_from_slice(&y);
        }
        let t = Instant::now();
        let r = c.learn_batch(&xs, &ys)?;
        record(&mut s.wait, t.elapsed());
        if r.rows != INGEST_ROWS as u64 {
            bail!("ingest acknowledged {} of {INGEST_ROWS} rows", r.rows);
        }
        s.answers += 1;
    }
    Ok(s)
}

/// Run `clients` loaded clients (each `load(k, &stop)`) beside the control loop for
/// `seconds`.
fn phase<F>(
    name: &'static str,
    c: &mut Client,
    seconds: f64,
    clients: usize,
    load: F,
) -> Result<Phase>
where
    F: Fn(usize, &AtomicBool) -> Result<Share> + Sync,
{
    let stop = AtomicBool::new(false);
    let (control, shares) = std::thread::scope(|s| {
        let handles: Vec<_> = (0..clients)
            .map(|k| {
                let (load, stop) = (&load, &stop);
                s.spawn(move || load(k, stop))
            })
            .collect();
        // The loaded clients connect and get going before the control loop's clock starts.
        std::thread::sleep(Duration::from_millis(300));
        let control = crate::journal::control(c, 1000.0, seconds);
        stop.store(true, Ordering::Relaxed);
        let shares: Vec<Result<Share>> = handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a client panicked")))
            })
            .collect();
        (control, shares)
    });
    Ok(Phase {
        name,
        seconds,
        clients: shares.into_iter().collect::<Result<_>>()?,
        control: control?,
    })
}

fn ms(h: &hdrhistogram::Histogram<u64>) -> (f64, f64, f64) {
    let l = LatencyUs::of(h);
    (l.p50 / 1e3, l.p99 / 1e3, l.max / 1e3)
}

/// The markdown tables: each loaded client's share and wait; the control loop per phase.
fn table(phases: &[Phase]) -> String {
    let mut md = String::from(
        "| phase | client | answers | share | × fair share | wait p50 / p99 / max ms |\n| --- | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for p in phases.iter().filter(|p| !p.clients.is_empty()) {
        let total: u64 = p.clients.iter().map(|s| s.answers).sum();
        let n = p.clients.len() as f64;
        for (k, s) in p.clients.iter().enumerate() {
            let share = s.answers as f64 / total.max(1) as f64;
            let (p50, p99, max) = ms(&s.wait);
            md += &format!(
                "| {} | {k} | {} | {share:.3} | {:.2} | {p50:.1} / {p99:.1} / {max:.1} |\n",
                p.name,
                s.answers,
                share * n,
            );
        }
    }
    md += "\n| phase | control predict p50 / p99 / max µs | p99 × unloaded |\n| --- | ---: | ---: |\n";
    let base = phases.first().map(|p| LatencyUs::of(&p.control).p99);
    for p in phases {
        let l = LatencyUs::of(&p.control);
        md += &format!(
            "| {} | {:.0} / {:.0} / {:.0} | {:.2} |\n",
            p.name,
            l.p50,
            l.p99,
            l.max,
            base.map_or(1.0, |b| l.p99 / b),
        );
    }
    md
}

fn json(a: &Args, phases: &[Phase]) -> serde_json::Value {
    let lat = crate::journal::latency_json;
    let phases: Vec<_> = phases
        .iter()
        .map(|p| {
            let total: u64 = p.clients.iter().map(|s| s.answers).sum();
            serde_json::json!({
                "phase": p.name,
                "seconds": p.seconds,
                "control_predict_us": lat(&p.control),
                "clients": p.clients.iter().map(|s| serde_json::json!({
                    "answers": s.answers,
                    "share": s.answers as f64 / total.max(1) as f64,
                    "wait_us": lat(&s.wait),
                })).collect::<Vec<_>>(),
            })
        })
        .collect();
    serde_json::json!({
        "batch_clients": a.batch_clients,
        "points": a.points,
        "ingest_clients": a.ingest_clients,
        "ingest_rows": INGEST_ROWS,
        "phases": phases,
    })
}

/// Run `fairness`.
pub fn run(a: &Args) -> Result<()> {
    let exe = service_exe(a.service.as_deref())?;
    if !(a.seconds >= 2.0 && a.seconds.is_finite()) {
        bail!("--seconds {}: must be at least 2", a.seconds);
    }
    std::fs::create_dir_all(&a.out)?;
    let name = format!("lsogp-bench-fairness-{}", std::process::id());
    let log = std::fs::File::create(a.out.join("service.log"))?;
    let _svc = Child9(
        Command::new(&exe)
            .args(["--name", &name, "--preset", "arm"])
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .with_context(|| format!("cannot start {}", exe.display()))?,
    );
    let mut c = Client::connect(&name, Duration::from_secs(10))?;
    c.set_timeout(Duration::from_secs(30));
    warm_up(&mut c, 5_000)?;
    let half = a.seconds / 2.0;
    eprintln!("fairness: unloaded");
    let unloaded = phase("unloaded", &mut c, half, 0, |_, _| {
        bail!("the unloaded phase has no clients")
    })?;
    eprintln!("fairness: {} batch clients", a.batch_clients);
    let batch = phase("batch", &mut c, a.seconds, a.batch_clients, |k, stop| {
        batcher(&name, a.points, 20 + k as u64, stop)
    })?;
    eprintln!("fairness: {} ingest clients", a.ingest_clients);
    let ingest = phase("ingest", &mut c, half, a.ingest_clients, |k, stop| {
        ingester(&name, 40 + k as u64, stop)
    })?;
    let phases = [unloaded, batch, ingest];
    for p in &phases {
        write_hgrm(&a.out, &format!("control-{}", p.name), &p.control)?;
    }
    let md = table(&phases);
    std::fs::write(a.out.join("fairness.md"), &md)?;
    std::fs::write(
        a.out.join("fairness.json"),
        serde_json::to_string_pretty(&json(a, &phases))?,
    )?;
    let labels: Vec<String> = phases
        .iter()
        .map(|p| format!("control predict, {}", p.name))
        .collect();
    let curves: Vec<(&str, &hdrhistogram::Histogram<u64>)> = labels
        .iter()
        .zip(&phases)
        .map(|(l, p)| (l.as_str(), &p.control))
        .collect();
    lsogp_sim::plot::percentile_plot(
        &a.out.join("control.png"),
        "1 kHz control predict beside saturating clients",
        &curves,
        None,
    )?;
    print!("{md}");
    Ok(())
}
