//! `lsogp-bench journal`: what the sample journal costs, one service per policy, side by side.
//!
//! For each policy in `--policies` (`none` is `--no-journal`; the others are handed to
//! `--journal-fsync`), in one run: a release `lsogp-service --preset arm --snapshot …` in a
//! fresh temporary folder, warmed up with `--warmup` acknowledged samples, then for
//! `--seconds`:
//! - a sample stream at `--rate` (publish only, as a robot streams);
//! - a control loop at `--rate` asking `predict` with no seq: the `predict` round trip;
//! - a client that wants its samples durable: at 7 Hz it publishes one and asks for its
//!   acknowledgement (`predict` with `min_learned_seq`: answered once the service has learned
//!   the sample and, under the policy, flushed it): the `ack` round trip.
//!
//! Then three times `--ingest-rows` rows through the acknowledged ingest, back to back: the
//! median rows per second.
//! The figures: samples learned per second during the stream (from the service's counters),
//! the two round trips' percentiles, ingest rows/s, and the journal's own flush count and
//! flush p99. Written to DIR/journal.md, DIR/journal.json, one .hgrm per policy and round
//! trip, and DIR/predict.png (the predict round trip's percentile curves).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use lsogp::{Estimate, Learner};
use lsogp_client::Client;
use lsogp_sim::clock::{Overrun, Scheduler};
use lsogp_sim::output::LatencyUs;
use lsogp_sim::runner::{latency_histogram, record};

use crate::latency::{service_exe, warm_up, write_hgrm, Child9};
use crate::stream::Trajectory;

/// Arguments of `journal`.
#[derive(clap::Args, Clone, Debug)]
pub struct Args {
    /// Journal policies, one service each: `none` (no journal), or a `--journal-fsync`
    /// policy (`never`, `interval:MS`, `always`).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "none,never,interval:100,always"
    )]
    pub policies: Vec<String>,
    /// Length of the streamed phase per policy, s.
    #[arg(long, default_value_t = 30.0)]
    pub seconds: f64,
    /// Rate of the sample stream and of the control loop's predicts, Hz.
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f64,
    /// Samples learned (acknowledged ingest) before the streamed phase.
    #[arg(long, default_value_t = 5_000)]
    pub warmup: usize,
    /// Rows sent through the acknowledged ingest after the streamed phase, timed; three
    /// times, the median reported.
    #[arg(long, default_value_t = 20_000)]
    pub ingest_rows: usize,
    /// Folder for journal.md, journal.json, the .hgrm files and predict.png.
    #[arg(long, default_value = "bench/results/journal")]
    pub out: PathBuf,
    /// Path of the lsogp-service binary (default: next to this executable).
    #[arg(long)]
    pub service: Option<PathBuf>,
}

/// One policy's figures.
struct Row {
    policy: String,
    learned_per_s: f64,
    sent: u64,
    dropped: u64,
    predict: hdrhistogram::Histogram<u64>,
    ack: hdrhistogram::Histogram<u64>,
    ingest_rows_per_s: f64,
    fsyncs: u64,
    fsync_p99_us: f64,
}

/// The service's arguments for one policy.
fn policy_args(policy: &str, dir: &Path) -> Result<Vec<String>> {
    let snap = dir.join("model.snap").display().to_string();
    let mut v = vec!["--snapshot".to_string(), snap];
    match policy {
        "none" => v.push("--no-journal".into()),
        p if p == "never" || p == "always" || p.starts_with("interval:") => {
            v.extend(["--journal-fsync".into(), p.to_string()]);
        }
        p => bail!("--policies: `{p}` is not none, never, interval:MS or always"),
    }
    Ok(v)
}

/// The sample stream: publishes at `hz` until `stop`; returns the samples sent.
fn stream(name: &str, hz: f64, stop: &AtomicBool) -> Result<u64> {
    let mut c = Client::connect(name, Duration::from_secs(5))?;
    let mut traj = Trajectory::new(9, false);
    let mut sched = Scheduler::new(Duration::from_secs_f64(1.0 / hz), Duration::ZERO)
        .with_overrun(Overrun::CatchUp);
    let mut sent = 0u64;
    while !stop.load(Ordering::Relaxed) {
        sched.wait();
        let (x, y) = traj.next_sample();
        c.learn(&x, &y)?;
        sent += 1;
    }
    Ok(sent)
}

/// A client that wants each of its samples durable: at [`ACK_HZ`] it publishes a sample and
/// at once asks for its acknowledgement (`predict` with `min_learned_seq`, answered once the
/// service has learned the sample and, under the policy, flushed it), timing the two.
fn acker(name: &str, stop: &AtomicBool) -> Result<hdrhistogram::Histogram<u64>> {
    let mut c = Client::connect(name, Duration::from_secs(5))?;
    c.set_timeout(Duration::from_secs(10));
    let mut traj = Trajectory::new(10, false);
    let mut sched = Scheduler::new(Duration::from_secs_f64(1.0 / ACK_HZ), Duration::ZERO)
        .with_overrun(Overrun::CatchUp);
    let mut h = latency_histogram();
    let mut est = Estimate::new(7, 3);
    while !stop.load(Ordering::Relaxed) {
        sched.wait();
        let (x, y) = traj.next_sample();
        let t = Instant::now();
        let seq = c.learn(&x, &y)?;
        c.predict(&x, Some(seq), &mut est)?;
        record(&mut h, t.elapsed());
    }
    Ok(h)
}

/// The acknowledging client's rate, Hz: its period (143 ms) is no multiple of a flush
/// interval of 10, 50 or 100 ms, so its samples fall at every phase of the flushes.
const ACK_HZ: f64 = 7.0;

/// The control loop: `predict` at `hz` for `seconds`, each call timed.
pub(crate) fn control(
    c: &mut Client,
    hz: f64,
    seconds: f64,
) -> Result<hdrhistogram::Histogram<u64>> {
    let mut held = Trajectory::new(8, false);
    let xs: Vec<[f64; 7]> = (0..1000).map(|_| held.next_sample().0).collect();
    let mut sched = Scheduler::new(Duration::from_secs_f64(1.0 / hz), Duration::ZERO)
        .with_overrun(Overrun::CatchUp);
    let mut h = latency_histogram();
    let mut est = Estimate::new(7, 3);
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let mut i = 0;
    while Instant::now() < end {
        sched.wait();
        let t = Instant::now();
        c.predict(&xs[i % xs.len()], None, &mut est)?;
        record(&mut h, t.elapsed());
        i += 1;
    }
    Ok(h)
}

/// `n` fresh rows through the acknowledged ingest, three times; the median rows per second
/// (the machine is shared: one pass can fall on a busy moment).
fn ingest(c: &mut Client, n: usize) -> Result<f64> {
    let mut traj = Trajectory::new(11, false);
    c.set_timeout(Duration::from_secs(30));
    let mut rates = Vec::with_capacity(3);
    for _ in 0..3 {
        let (mut xs, mut ys) = (Vec::with_capacity(n * 7), Vec::with_capacity(n * 3));
        for _ in 0..n {
            let (x, y) = traj.next_sample();
            xs.extend_from_slice(&x);
            ys.extend_from_slice(&y);
        }
        let t = Instant::now();
        let r = c.learn_batch(&xs, &ys)?;
        let s = t.elapsed().as_secs_f64();
        if r.rows != n as u64 {
            bail!("ingest acknowledged {} of {n} rows", r.rows);
        }
        rates.push(n as f64 / s);
    }
    rates.sort_by(f64::total_cmp);
    Ok(rates[1])
}

/// One policy: a fresh service, the streamed phase, the ingest.
fn measure(a: &Args, exe: &Path, policy: &str, k: usize) -> Result<Row> {
    let pid = std::process::id();
    let dir = std::env::temp_dir().join(format!("lsogp-bench-journal-{pid}-{k}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let name = format!("lsogp-bench-journal-{pid}-{k}");
    let log = std::fs::File::create(dir.join("service.log"))?;
    let svc = Child9(
        Command::new(exe)
            .args(["--name", &name, "--preset", "arm"])
            .args(policy_args(policy, &dir)?)
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .with_context(|| format!("cannot start {}", exe.display()))?,
    );
    let mut c = Client::connect(&name, Duration::from_secs(10))?;
    c.set_timeout(Duration::from_secs(30));
    warm_up(&mut c, a.warmup)?;
    let s0 = c.stats()?;
    let t0 = Instant::now();
    let stop = Arc::new(AtomicBool::new(false));
    let (n2, s2, hz) = (name.clone(), Arc::clone(&stop), a.rate);
    let streamer = std::thread::spawn(move || stream(&n2, hz, &s2));
    let (n3, s3) = (name.clone(), Arc::clone(&stop));
    let acks = std::thread::spawn(move || acker(&n3, &s3));
    let predict = control(&mut c, a.rate, a.seconds);
    stop.store(true, Ordering::Relaxed);
    let sent = streamer
        .join()
        .map_err(|_| anyhow::anyhow!("the streamer panicked"))??;
    let ack = acks
        .join()
        .map_err(|_| anyhow::anyhow!("the acknowledging client panicked"))??;
    let predict = predict?;
    // Let the queue drain before the counters are read (the learned rate is over the phase).
    std::thread::sleep(Duration::from_millis(200));
    let s1 = c.stats()?;
    let secs = t0.elapsed().as_secs_f64() - 0.2;
    let ingest_rows_per_s = ingest(&mut c, a.ingest_rows)?;
    let s2 = c.stats()?;
    drop(c);
    drop(svc);
    let _ = std::fs::remove_dir_all(&dir);
    Ok(Row {
        policy: policy.to_string(),
        learned_per_s: (s1.learned - s0.learned) as f64 / secs,
        sent,
        dropped: s1.dropped - s0.dropped,
        predict,
        ack,
        ingest_rows_per_s,
        fsyncs: s2.journal_fsyncs,
        fsync_p99_us: s2.journal_fsync_p99_ns as f64 / 1e3,
    })
}

/// The markdown table, with each figure's ratio to the first policy's.
fn table(rows: &[Row]) -> String {
    let mut md = String::from(
        "| journal | learned/s | sent | dropped | predict p50 / p99 / max µs | predict p99 × | ack p50 / p99 / max µs | ingest rows/s | learned/s × | flushes | flush p99 µs |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    let base = rows.first();
    for r in rows {
        let (p, q) = (LatencyUs::of(&r.predict), LatencyUs::of(&r.ack));
        let (bp, bl) = base.map_or((p.p99, r.learned_per_s), |b| {
            (LatencyUs::of(&b.predict).p99, b.learned_per_s)
        });
        md += &format!(
            "| {} | {:.1} | {} | {} | {:.0} / {:.0} / {:.0} | {:.2} | {:.0} / {:.0} / {:.0} | {:.0} | {:.3} | {} | {:.0} |\n",
            r.policy,
            r.learned_per_s,
            r.sent,
            r.dropped,
            p.p50,
            p.p99,
            p.max,
            p.p99 / bp,
            q.p50,
            q.p99,
            q.max,
            r.ingest_rows_per_s,
            r.learned_per_s / bl,
            r.fsyncs,
            r.fsync_p99_us,
        );
    }
    md
}

/// A round trip's percentiles as JSON, µs.
pub(crate) fn latency_json(h: &hdrhistogram::Histogram<u64>) -> serde_json::Value {
    let m = LatencyUs::of(h);
    serde_json::json!({"n": h.len(), "p50": m.p50, "p99": m.p99, "p999": m.p999, "max": m.max})
}

fn json(rows: &[Row]) -> serde_json::Value {
    let lat = latency_json;
    serde_json::Value::Array(
        rows.iter()
            .map(|r| {
                serde_json::json!({
                    "policy": r.policy,
                    "learned_per_s": r.learned_per_s,
                    "sent": r.sent,
                    "dropped": r.dropped,
                    "predict_us": lat(&r.predict),
                    "ack_us": lat(&r.ack),
                    "ingest_rows_per_s": r.ingest_rows_per_s,
                    "journal_fsyncs": r.fsyncs,
                    "journal_fsync_p99_us": r.fsync_p99_us,
                })
            })
            .collect(),
    )
}

/// Run `journal`.
pub fn run(a: &Args) -> Result<()> {
    let exe = service_exe(a.service.as_deref())?;
    if !(a.rate > 0.0 && a.rate.is_finite()) {
        bail!("--rate {}: must be a positive rate", a.rate);
    }
    std::fs::create_dir_all(&a.out)?;
    let mut rows = Vec::new();
    for (k, p) in a.policies.iter().enumerate() {
        eprintln!("journal: {p}");
        let r = measure(a, &exe, p, k)?;
        let file = p.replace(':', "-");
        write_hgrm(&a.out, &format!("{file}-predict"), &r.predict)?;
        write_hgrm(&a.out, &format!("{file}-ack"), &r.ack)?;
        rows.push(r);
    }
    let md = table(&rows);
    std::fs::write(a.out.join("journal.md"), &md)?;
    std::fs::write(
        a.out.join("journal.json"),
        serde_json::to_string_pretty(&json(&rows))?,
    )?;
    let labels: Vec<String> = rows
        .iter()
        .map(|r| format!("predict, journal {}", r.policy))
        .collect();
    let curves: Vec<(&str, &hdrhistogram::Histogram<u64>)> = labels
        .iter()
        .zip(&rows)
        .map(|(l, r)| (l.as_str(), &r.predict))
        .collect();
    lsogp_sim::plot::percentile_plot(
        &a.out.join("predict.png"),
        &format!("predict at {} Hz beside a {} Hz stream", a.rate, a.rate),
        &curves,
        None,
    )?;
    print!("{md}");
    Ok(())
}
