//! `lsogp-bench soak`: the service under a robot's load for a long time, killed and restarted.
//!
//! One `lsogp-service` (the release binary next to this one) with a snapshot every
//! `--snapshot-every` s; two sample streams at `--rate` (1 kHz), a client alternating predict
//! and jacobian at `--rate`, and a batch client (100 points) at `--batch-hz` (10 Hz), each in
//! its own thread with its own connection. Every `--restart-every` s the supervisor takes the
//! service's counters and kills it with SIGKILL in the middle of that traffic, then restarts
//! it from its snapshot file. Before the restarted service learns anything, the answer at a
//! fixed probe point must equal, bit for bit, the answer of the snapshot's model read from
//! the file in this process (the answer recorded at the snapshot).
//!
//! The services' logs go to DIR/logs/ (not committed: `.gitignore`).
//!
//! Accounting (DIR/summary.json):
//! - `sent`: samples published while a service was up; while it is down (from the kill until
//!   the restarted service has answered the probe) the streams count their due samples as
//!   `lost_while_down` without publishing them (they would reach no subscriber).
//! - `dropped`: samples published while a service was up and never learned by it: the gaps the
//!   service counted in its streams, minus the gaps a restart causes by design (the samples
//!   after the restored snapshot's seq, which the killed service learned or still had queued,
//!   reported apart as `lost_to_kill`). The service's counters are read just before each kill,
//!   so a gap found in the last moment before a kill would be missed.
//! - `unanswered`: calls that failed although the same service was up for the whole call
//!   (calls cut by a kill are `interrupted_by_kill`).
//! - RSS of the service every second (`rss_kib`: start after `--warmup` s, max, end), the
//!   model's basis points beside it, and p50/p99/max per call kind; `soak.png` plots RSS and
//!   the per-second worst predict/jacobian latency over time, with the restarts marked, and
//!   `soak-model.png` the basis points (`basis_points`: start, max, end, and the budget)
//!   beside the RSS; `rss_at` gives RSS at 10 minutes, 1 hour and the end.
//! - `snapshot_stall_us`: the learning thread's work per snapshot (p50, p99, max), from each
//!   service instance's own figures read before its kill (see `stall_summary`).
//! - `--max-basis-points N` is handed to the service (default: the service's default budget);
//!   `--journal-fsync POLICY` and `--no-journal` the journal's settings. With a journal the
//!   probe's expected answer is the snapshot's model with the journal's later records learned
//!   again (`lsogp_service::journal::recovered_model`), and `lost_to_kill` splits into
//!   `lost_acknowledged` (samples up to the last seq each stream had acknowledged, once a
//!   second, through a `min_learned_seq` answer) and `lost_unacknowledged`; a stream's loss at
//!   a restart is measured from what the restarted service says it restored of it.

use std::collections::HashMap;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use lsogp::{Estimate, Learner};
use lsogp_client::{Client, ClientError};
use lsogp_sim::clock::{Overrun, Scheduler};
use lsogp_sim::runner::{latency_histogram, record};

use crate::stream::Trajectory;

/// Arguments of `soak`.
#[derive(clap::Args, Clone, Debug)]
pub struct Args {
    /// Length of the run, s.
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Folder for summary.json, soak.png, the .hgrm files and the service logs.
    #[arg(long, default_value = "bench/results/soak")]
    pub out: PathBuf,
    /// Rate of each sample stream and of the predict/jacobian client, Hz.
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f64,
    /// Rate of the batch client (100 points per request), Hz.
    #[arg(long, default_value_t = 10.0)]
    pub batch_hz: f64,
    /// Period of the service's own snapshots, s.
    #[arg(long, default_value_t = 10.0)]
    pub snapshot_every: f64,
    /// Period of the SIGKILL and restart from the snapshot, s (0: never).
    #[arg(long, default_value_t = 60.0)]
    pub restart_every: f64,
    /// Seconds after the start from which RSS growth is measured.
    #[arg(long, default_value_t = 30.0)]
    pub warmup: f64,
    /// The service's waiting strategy.
    #[arg(long, default_value = "event")]
    pub wait: String,
    /// Path of the lsogp-service binary (default: next to this executable).
    #[arg(long)]
    pub service: Option<PathBuf>,
    /// The service's memory budget in basis points (`--max-basis-points`; 0: unbounded;
    /// default: the service's own default).
    #[arg(long, value_name = "N")]
    pub max_basis_points: Option<usize>,
    /// The service's journal policy (`--journal-fsync`: `always`, `interval:MS`, `never`;
    /// default: the service's, `interval:100`).
    #[arg(long, value_name = "POLICY", conflicts_with = "no_journal")]
    pub journal_fsync: Option<String>,
    /// Run the service without its journal (`--no-journal`): a kill loses what was learned
    /// since the last snapshot.
    #[arg(long)]
    pub no_journal: bool,
}

/// What the threads share with the supervisor.
struct Shared {
    /// A service is up and has answered the probe.
    up: AtomicBool,
    /// Incremented at every kill and every restart: a call whose epoch changed was cut.
    epoch: AtomicU64,
    stop: AtomicBool,
    /// Each stream's id and, after each restart, the restarted service's progress of the
    /// stream (the seq it restored) and the stream's first seq published to it.
    streams: Mutex<HashMap<u64, Vec<(u64, u64)>>>,
    /// Each stream's highest seq acknowledged (a `min_learned_seq` answer).
    acked: Mutex<HashMap<u64, u64>>,
}

/// Per-thread results.
#[derive(Default)]
struct Tally {
    sent: u64,
    lost_while_down: u64,
    unanswered: u64,
    interrupted: u64,
    /// Worst call per second: (seconds since start, µs).
    worst: Vec<(f64, f64)>,
}

fn connect(name: &str, sh: &Shared) -> Result<Client> {
    let end = Instant::now() + Duration::from_secs(30);
    loop {
        match Client::connect(name, Duration::from_secs(2)) {
            Ok(c) => return Ok(c),
            Err(e) if Instant::now() > end || sh.stop.load(Ordering::Relaxed) => {
                return Err(e.into())
            }
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    }
}

/// Run `f` at `hz` on absolute deadlines (a late tick runs at once, none is skipped) until
/// stopped; `f(k, t)` gets the tick number and the seconds since `t0`.
fn paced(
    sh: &Shared,
    hz: f64,
    t0: Instant,
    mut f: impl FnMut(u64, f64) -> Result<()>,
) -> Result<()> {
    let mut sched = Scheduler::new(Duration::from_secs_f64(1.0 / hz), Duration::ZERO)
        .with_overrun(Overrun::CatchUp);
    let mut k = 0u64;
    while !sh.stop.load(Ordering::Relaxed) {
        sched.wait();
        f(k, t0.elapsed().as_secs_f64())?;
        k += 1;
    }
    Ok(())
}

/// Keep the worst value of each second.
fn worst_per_second(worst: &mut Vec<(f64, f64)>, t: f64, us: f64) {
    let s = t.floor();
    match worst.last_mut() {
        Some((ls, w)) if *ls == s => *w = w.max(us),
        _ => worst.push((s, us)),
    }
}

fn streamer(
    name: String,
    sh: Arc<Shared>,
    seed: u64,
    hz: f64,
    t0: Instant,
) -> Result<(Tally, hdrhistogram::Histogram<u64>)> {
    let mut c = connect(&name, &sh)?;
    sh.streams
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned"))?
        .insert(c.stream_id(), Vec::new());
    let mut traj = Trajectory::new(seed, false);
    let mut tally = Tally::default();
    let mut h = latency_histogram();
    // The epoch of the last publication: even while a service is up, odd from a kill to the
    // restarted service's probe. The first sample of each new even epoch is recorded (its
    // seq against the restored snapshot's gives the samples lost to the kill), also when this
    // thread slept through the whole restart.
    let mut last_epoch = 0u64;
    let mut est = Estimate::new(7, 3);
    paced(&sh, hz, t0, |k, _| {
        let (x, y) = traj.next_sample();
        // `up` first: the supervisor moves the epoch to even before it sets `up` again, so
        // a stream that sees `up` also sees the restarted service's epoch.
        if !sh.up.load(Ordering::Acquire) {
            tally.lost_while_down += 1;
            return Ok(());
        }
        let epoch = sh.epoch.load(Ordering::Acquire);
        // The first sample to a restarted service: what it restored of this stream first
        // (the samples between that and this one were lost to the kill).
        let restart = epoch != last_epoch && epoch % 2 == 0;
        let restored = if restart {
            c.predict(&x, Some(0), &mut est)
                .map(|()| c.last_response().stream_seq)
                .ok()
        } else {
            None
        };
        let t = Instant::now();
        match c.learn(&x, &y) {
            Ok(seq) => {
                record(&mut h, t.elapsed());
                tally.sent += 1;
                if restart {
                    if let (Ok(mut m), Some(r)) = (sh.streams.lock(), restored) {
                        m.entry(c.stream_id()).or_default().push((r, seq));
                    }
                }
                last_epoch = epoch;
                // Once a second, an acknowledgement: answered once the service has learned
                // the stream up to `seq` and journaled it durably.
                if k % 1000 == 999 && c.predict(&x, Some(seq), &mut est).is_ok() {
                    if let Ok(mut m) = sh.acked.lock() {
                        m.insert(c.stream_id(), seq);
                    }
                }
            }
            Err(e) => {
                tally.unanswered += 1;
                eprintln!("soak: publishing failed: {e}");
            }
        }
        Ok(())
    })?;
    Ok((tally, h))
}

type Hists = (hdrhistogram::Histogram<u64>, hdrhistogram::Histogram<u64>);

fn querier(name: String, sh: Arc<Shared>, hz: f64, t0: Instant) -> Result<(Tally, Hists)> {
    let mut c = connect(&name, &sh)?;
    let mut traj = Trajectory::new(31, false);
    let mut tally = Tally::default();
    let (mut hp, mut hj) = (latency_histogram(), latency_histogram());
    let mut est = Estimate::new(7, 3);
    paced(&sh, hz, t0, |k, secs| {
        let (x, _) = traj.next_sample();
        let epoch = sh.epoch.load(Ordering::Acquire);
        if !sh.up.load(Ordering::Acquire) {
            return Ok(());
        }
        let t = Instant::now();
        let r = if k % 2 == 0 {
            c.predict(&x, None, &mut est)
        } else {
            c.jacobian(&x, None, &mut est)
        };
        let d = t.elapsed();
        let cut = sh.epoch.load(Ordering::Acquire) != epoch;
        match r {
            Ok(()) => {
                record(if k % 2 == 0 { &mut hp } else { &mut hj }, d);
                worst_per_second(&mut tally.worst, secs, d.as_secs_f64() * 1e6);
                tally.sent += 1;
            }
            Err(_) if cut => tally.interrupted += 1,
            Err(e) => {
                tally.unanswered += 1;
                eprintln!("soak: query failed with the service up: {e}");
            }
        }
        Ok(())
    })?;
    Ok((tally, (hp, hj)))
}

fn batcher(
    name: String,
    sh: Arc<Shared>,
    hz: f64,
    t0: Instant,
) -> Result<(Tally, hdrhistogram::Histogram<u64>)> {
    let mut c = connect(&name, &sh)?;
    let mut traj = Trajectory::new(41, false);
    let xs: Vec<f64> = (0..100).flat_map(|_| traj.next_sample().0).collect();
    let (mut means, mut vars) = (vec![0.0; 300], vec![0.0; 300]);
    let mut tally = Tally::default();
    let mut h = latency_histogram();
    paced(&sh, hz, t0, |_, _| {
        let epoch = sh.epoch.load(Ordering::Acquire);
        if !sh.up.load(Ordering::Acquire) {
            return Ok(());
        }
        let t = Instant::now();
        let r = c.predict_batch(&xs, &mut means, &mut vars);
        let cut = sh.epoch.load(Ordering::Acquire) != epoch;
        match r {
            Ok(()) => {
                record(&mut h, t.elapsed());
                tally.sent += 1;
            }
            Err(_) if cut => tally.interrupted += 1,
            Err(e) => {
                tally.unanswered += 1;
                eprintln!("soak: batch failed with the service up: {e}");
            }
        }
        Ok(())
    })?;
    Ok((tally, h))
}

fn rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// The service child, reaped on drop.
struct Svc(Child);

impl Drop for Svc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Counters of one service instance, read just before it was killed or at the end.
#[derive(Clone, Copy, Default, Debug)]
struct Instance {
    received: u64,
    learned: u64,
    rejected: u64,
    dropped: u64,
    duplicates: u64,
    learned_total: u64,
    /// Snapshots written and the learning thread's work per snapshot (ns).
    snapshots: u64,
    stall_p50_ns: u64,
    stall_p99_ns: u64,
    stall_max_ns: u64,
    max_basis_points: u64,
    reclaimed: u64,
}

fn counters(c: &mut Client) -> Result<Instance, ClientError> {
    let s = c.stats()?;
    Ok(Instance {
        received: s.received,
        learned: s.learned,
        rejected: s.rejected,
        dropped: s.dropped,
        duplicates: s.duplicates,
        learned_total: c.last_response().learned_total,
        snapshots: s.snapshots,
        stall_p50_ns: s.snapshot_stall_p50_ns,
        stall_p99_ns: s.snapshot_stall_p99_ns,
        stall_max_ns: s.snapshot_stall_max_ns,
        max_basis_points: s.max_basis_points,
        reclaimed: s.reclaimed,
    })
}

/// Ask for a snapshot, wait until the file is replaced, and return its model's heap size
/// (what the model holds, to set the RSS beside).
fn model_heap(ctl: &mut Client, snap: &std::path::Path) -> Result<u64> {
    let before = std::fs::metadata(snap).and_then(|m| m.modified()).ok();
    // Answered once the file is durable: a large model takes seconds.
    let saved = ctl.timeout();
    ctl.set_timeout(Duration::from_secs(60));
    let asked = ctl.snapshot();
    ctl.set_timeout(saved);
    asked?;
    let end = Instant::now() + Duration::from_secs(20);
    while std::fs::metadata(snap).and_then(|m| m.modified()).ok() == before {
        if Instant::now() > end {
            bail!("the requested snapshot was not written");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    // The rename is atomic: once the file changed it is complete.
    let (model, _) = lsogp_service::read_snapshot_with_streams(snap, 7, 3)?;
    Ok(model.stats().heap_bytes as u64)
}

/// RSS at 10 minutes, 1 hour and the end (the sample nearest each, KiB), and the end's
/// growth over the 10-minute figure.
fn rss_at(rss: &[(f64, u64, u64)]) -> serde_json::Value {
    let near = |t: f64| {
        rss.iter()
            .filter(|r| r.0 >= t - 5.0)
            .min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs()))
            .filter(|r| (r.0 - t).abs() <= 5.0)
            .map(|r| r.1)
    };
    let (ten, hour, end) = (near(600.0), near(3600.0), rss.last().map(|r| r.1));
    serde_json::json!({
        "10min_kib": ten, "1h_kib": hour, "end_kib": end,
        "end_over_10min": match (ten, end) {
            (Some(t), Some(e)) if t > 0 => Some(e as f64 / t as f64 - 1.0),
            _ => None,
        },
    })
}

/// The learning thread's work per snapshot over the instances: each instance's service
/// reports its own median, 99th percentile and maximum (its histogram dies with it), so
/// `p50` is the median of the instances' medians, `p99` the largest of their 99th
/// percentiles (an upper bound of the run's) and `max` the largest of their maxima.
fn stall_summary(instances: &[Instance]) -> serde_json::Value {
    let with: Vec<&Instance> = instances.iter().filter(|i| i.snapshots > 0).collect();
    let mut p50: Vec<u64> = with.iter().map(|i| i.stall_p50_ns).collect();
    p50.sort_unstable();
    let us = |ns: u64| ns as f64 / 1e3;
    serde_json::json!({
        "snapshots": with.iter().map(|i| i.snapshots).sum::<u64>(),
        "p50": p50.get(p50.len() / 2).copied().map(us),
        "p99": with.iter().map(|i| i.stall_p99_ns).max().map(us),
        "max": with.iter().map(|i| i.stall_max_ns).max().map(us),
    })
}

/// SIGTERM the service as soon as a snapshot a client asked for has been handed to its
/// writer (`log` is the service's log): how long it takes to exit (the write in progress is
/// abandoned and the final snapshot written), whether the request was answered `Ok`, and
/// whether the snapshot left holds every sample the model learned (`learned`).
fn stop_during_write(
    svc: &mut Svc,
    name: &str,
    log: &std::path::Path,
    snap: &std::path::Path,
    learned: u64,
) -> Result<serde_json::Value> {
    let handed = || {
        std::fs::read_to_string(log)
            .map(|l| l.matches("snapshot handed to the writer").count())
            .unwrap_or(0)
    };
    let before = handed();
    let requester = {
        let name = name.to_string();
        std::thread::spawn(move || {
            Client::connect(&name, Duration::from_secs(10)).and_then(|mut c| c.snapshot())
        })
    };
    let deadline = Instant::now() + Duration::from_secs(30);
    while handed() == before {
        if Instant::now() > deadline {
            bail!("no snapshot started within 30 s of a request");
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let t = Instant::now();
    Command::new("kill")
        .args(["-TERM", &svc.0.id().to_string()])
        .status()?;
    let status = svc.0.wait()?;
    let stop_ms = t.elapsed().as_secs_f64() * 1e3;
    let answer = requester
        .join()
        .map_err(|_| anyhow::anyhow!("the snapshot requester panicked"))?;
    let text = std::fs::read_to_string(log)?;
    let model = lsogp_service::read_snapshot(snap, 7, 3).context("the snapshot after SIGTERM")?;
    Ok(serde_json::json!({
        "stop_ms": stop_ms,
        "exit_ok": status.success(),
        "write_abandoned": text.contains("snapshot write abandoned for the final one"),
        "request_answer": answer.map_or_else(|e| e.to_string(), |()| "Ok".into()),
        "snapshot_bytes": std::fs::metadata(snap)?.len(),
        "snapshot_learned": model.learned(),
        "learned": learned,
    }))
}

/// The probe point and the answer at it.
const PROBE: [f64; 7] = [0.1, -0.2, 0.3, 0.05, -0.4, 0.25, 0.0];

fn bits(e: &Estimate) -> Vec<u64> {
    e.mean.iter().chain(&e.var).map(|v| v.to_bits()).collect()
}

/// Run `soak`.
pub fn run(a: &Args) -> Result<()> {
    if !(a.duration > 0.0 && a.rate > 0.0 && a.batch_hz > 0.0) {
        bail!("--duration, --rate and --batch-hz must be positive");
    }
    let exe = crate::latency::service_exe(a.service.as_deref())?;
    std::fs::create_dir_all(a.out.join("logs"))?;
    let name = format!("lsogp-soak-{}", std::process::id());
    let snap = a.out.join("soak.snap");
    let _ = std::fs::remove_file(&snap);
    let journal_dir = (!a.no_journal).then(|| a.out.join("soak.snap.journal"));
    if let Some(d) = &journal_dir {
        let _ = std::fs::remove_dir_all(d);
    }
    let spawn = |k: usize| -> Result<Svc> {
        let log = std::fs::File::create(a.out.join("logs").join(format!("service-{k}.log")))?;
        let child = Command::new(&exe)
            .args(["--name", &name, "--preset", "arm", "--wait", &a.wait])
            .arg("--snapshot")
            .arg(&snap)
            .args(["--snapshot-every", &a.snapshot_every.to_string()])
            .args(
                a.max_basis_points
                    .map(|n| vec!["--max-basis-points".to_string(), n.to_string()])
                    .unwrap_or_default(),
            )
            .args(
                a.journal_fsync
                    .iter()
                    .flat_map(|p| ["--journal-fsync".to_string(), p.clone()]),
            )
            .args(a.no_journal.then_some("--no-journal"))
            .stdout(Stdio::null())
            .stderr(log)
            // Its own process group: Ctrl-C in the terminal stops this harness (which then
            // writes its summary), not the service under it.
            .process_group(0)
            .spawn()
            .with_context(|| format!("cannot start {}", exe.display()))?;
        Ok(Svc(child))
    };
    let mut svc = spawn(0)?;
    let mut ctl = Client::connect_control(&name, Duration::from_secs(30))?;
    ctl.set_timeout(Duration::from_secs(2));
    let sh = Arc::new(Shared {
        up: AtomicBool::new(true),
        epoch: AtomicU64::new(0),
        stop: AtomicBool::new(false),
        streams: Mutex::new(HashMap::new()),
        acked: Mutex::new(HashMap::new()),
    });
    let t0 = Instant::now();
    let streamers: Vec<_> = (0..2)
        .map(|i| {
            let (n, s, hz) = (name.clone(), sh.clone(), a.rate);
            std::thread::spawn(move || streamer(n, s, 100 + i, hz, t0))
        })
        .collect();
    let q = {
        let (n, s, hz) = (name.clone(), sh.clone(), a.rate);
        std::thread::spawn(move || querier(n, s, hz, t0))
    };
    let b = {
        let (n, s, hz) = (name.clone(), sh.clone(), a.batch_hz);
        std::thread::spawn(move || batcher(n, s, hz, t0))
    };
    let mut instances: Vec<Instance> = Vec::new();
    // (seconds, RSS KiB, basis points)
    let mut rss: Vec<(f64, u64, u64)> = Vec::new();
    let mut restarts_at: Vec<f64> = Vec::new();
    let (mut probe_checks, mut probe_mismatches) = (0u64, 0u64);
    let (mut restart_gaps, mut unmeasured_gaps, mut lost_acked) = (0u64, 0u64, 0u64);
    let mut next_restart =
        (a.restart_every > 0.0).then(|| Duration::from_secs_f64(a.restart_every));
    let end = Duration::from_secs_f64(a.duration);
    let mut last_rss = Duration::ZERO;
    let mut est = Estimate::new(7, 3);
    // (seconds, RSS KiB, model heap KiB) at the end of the warm-up and at the end.
    let mut heap: Vec<(f64, u64, u64)> = Vec::new();
    while t0.elapsed() < end {
        std::thread::sleep(Duration::from_millis(20));
        // iceoryx2 catches SIGINT and SIGTERM: stop early, and still write the summary.
        if ctl.termination_requested() {
            eprintln!("soak: interrupted, writing the summary of the run so far");
            break;
        }
        let now = t0.elapsed();
        if heap.is_empty() && now.as_secs_f64() >= a.warmup {
            let kib = model_heap(&mut ctl, &snap)? / 1024;
            heap.push((now.as_secs_f64(), rss_kib(svc.0.id()).unwrap_or(0), kib));
        }
        if now >= last_rss + Duration::from_secs(1) {
            last_rss = now;
            if let (Some(kib), Ok(s)) = (rss_kib(svc.0.id()), ctl.stats()) {
                rss.push((now.as_secs_f64(), kib, s.basis_points));
            }
        }
        if next_restart.is_some_and(|t| now >= t) && now + Duration::from_secs(5) < end {
            next_restart = next_restart.map(|t| t + Duration::from_secs_f64(a.restart_every));
            // The counters of this instance, then SIGKILL in the middle of the traffic.
            let last = counters(&mut ctl).context("stats before the kill")?;
            let acked_at_kill = sh
                .acked
                .lock()
                .map_err(|_| anyhow::anyhow!("poisoned"))?
                .clone();
            sh.up.store(false, Ordering::Release);
            sh.epoch.fetch_add(1, Ordering::AcqRel);
            let _ = svc.0.kill();
            let _ = svc.0.wait();
            instances.push(last);
            restarts_at.push(t0.elapsed().as_secs_f64());
            // The answer the restarted service must give: the snapshot file's model, with the
            // journal's records after it learned again (with a journal), in this process.
            let model = match &journal_dir {
                Some(dir) => lsogp_service::journal::recovered_model(&snap, dir, 7, 3)
                    .context("the snapshot and journal after the kill")?,
                None => lsogp_service::read_snapshot(&snap, 7, 3)
                    .context("the snapshot after the kill")?,
            };
            let mut local = lsogp::LocalLearner::from_model(model);
            local.predict(&PROBE, None, &mut est)?;
            let want = bits(&est);
            svc = spawn(instances.len())?;
            // The restarted service attaches to the existing ports; wait until it answers.
            let ready = Instant::now() + Duration::from_secs(60);
            let got = loop {
                match ctl.predict(&PROBE, None, &mut est) {
                    Ok(()) => break bits(&est),
                    Err(_) if Instant::now() < ready => {
                        std::thread::sleep(Duration::from_millis(20))
                    }
                    Err(e) => bail!("the restarted service does not answer: {e}"),
                }
            };
            probe_checks += 1;
            if got != want {
                probe_mismatches += 1;
                eprintln!("soak: probe mismatch after restart {}", instances.len());
            }
            // Every stream's first seq after the restart is compared with what the restarted
            // service restored of it.
            let mark: HashMap<u64, usize> = sh
                .streams
                .lock()
                .map_err(|_| anyhow::anyhow!("poisoned"))?
                .iter()
                .map(|(id, v)| (*id, v.len()))
                .collect();
            sh.epoch.fetch_add(1, Ordering::AcqRel);
            sh.up.store(true, Ordering::Release);
            // Wait for each stream's first sample after the restart, then count its gap.
            let wait_end = Instant::now() + Duration::from_secs(10);
            loop {
                let m = sh.streams.lock().map_err(|_| anyhow::anyhow!("poisoned"))?;
                let seen =
                    |id: &u64, v: &Vec<(u64, u64)>| v.len() > mark.get(id).copied().unwrap_or(0);
                if m.iter().all(|(id, v)| seen(id, v)) || Instant::now() > wait_end {
                    for (id, v) in m.iter() {
                        match v.get(mark.get(id).copied().unwrap_or(0)) {
                            Some(&(base, first)) => {
                                restart_gaps += first.saturating_sub(base + 1);
                                let acked = acked_at_kill.get(id).copied().unwrap_or(0);
                                lost_acked += acked.saturating_sub(base);
                            }
                            None => unmeasured_gaps += 1,
                        }
                    }
                    break;
                }
                drop(m);
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    }
    sh.stop.store(true, Ordering::Relaxed);
    let mut tallies = Vec::new();
    let mut learn_h = latency_histogram();
    for s in streamers {
        let (t, h) = s
            .join()
            .map_err(|_| anyhow::anyhow!("a streamer panicked"))??;
        learn_h.add(&h)?;
        tallies.push(t);
    }
    let (qt, (hp, hj)) = q
        .join()
        .map_err(|_| anyhow::anyhow!("the querier panicked"))??;
    let (bt, hb) = b
        .join()
        .map_err(|_| anyhow::anyhow!("the batcher panicked"))??;
    // Let the last samples be learned, then read the last instance.
    std::thread::sleep(Duration::from_millis(500));
    instances.push(counters(&mut ctl)?);
    if let Some(kib) = rss_kib(svc.0.id()) {
        rss.push((t0.elapsed().as_secs_f64(), kib, ctl.stats()?.basis_points));
        let model = model_heap(&mut ctl, &snap)? / 1024;
        heap.push((t0.elapsed().as_secs_f64(), kib, model));
    }
    let stop = stop_during_write(
        &mut svc,
        &name,
        &a.out
            .join("logs")
            .join(format!("service-{}.log", restarts_at.len())),
        &snap,
        instances.last().map_or(0, |i| i.learned_total),
    )?;
    eprintln!("soak: SIGTERM during a snapshot write: {stop}");
    let sent: u64 = tallies.iter().map(|t| t.sent).sum();
    let lost_while_down: u64 = tallies.iter().map(|t| t.lost_while_down).sum();
    let sum = |f: fn(&Instance) -> u64| instances.iter().map(f).sum::<u64>();
    let service_dropped = sum(|i| i.dropped);
    let after = rss.iter().filter(|r| r.0 >= a.warmup).collect::<Vec<_>>();
    let rss_start = after.first().map_or(0, |r| r.1);
    let rss_max = rss.iter().map(|r| r.1).max().unwrap_or(0);
    let rss_end = rss.last().map_or(0, |r| r.1);
    let lat = |h: &hdrhistogram::Histogram<u64>| {
        serde_json::json!({
            "calls": h.len(),
            "p50_us": h.value_at_quantile(0.5) as f64 / 1e3,
            "p99_us": h.value_at_quantile(0.99) as f64 / 1e3,
            "max_us": h.max() as f64 / 1e3,
        })
    };
    let instances_json: Vec<serde_json::Value> = instances
        .iter()
        .map(|i| {
            serde_json::json!({
                "received": i.received, "learned": i.learned, "dropped": i.dropped,
                "duplicates": i.duplicates, "learned_total": i.learned_total,
                "snapshots": i.snapshots, "snapshot_stall_max_us": i.stall_max_ns as f64 / 1e3,
                "reclaimed": i.reclaimed,
            })
        })
        .collect();
    let journal_label = if a.no_journal {
        "none".to_string()
    } else {
        a.journal_fsync
            .clone()
            .unwrap_or_else(|| "interval:100".into())
    };
    let summary = serde_json::json!({
        "duration_s": t0.elapsed().as_secs_f64(),
        "machine": crate::report::machine(),
        "settings": {
            "rate_hz": a.rate, "batch_hz": a.batch_hz, "snapshot_every_s": a.snapshot_every,
            "restart_every_s": a.restart_every, "wait": a.wait, "warmup_s": a.warmup,
        },
        "sent": sent,
        // Each instance's learned count, summed: it includes the samples an instance learned
        // after its last snapshot, which the kill then lost (counted again in lost_to_kill).
        "learned": sum(|i| i.learned),
        // Signed: a negative value would mean the restart gaps were over-counted.
        "dropped": service_dropped as i64 - restart_gaps as i64,
        "lost_to_kill": restart_gaps,
        // Of those, samples the killed service had acknowledged (must be 0 with a journal)
        // and samples never acknowledged.
        "lost_acknowledged": lost_acked,
        "lost_unacknowledged": restart_gaps.saturating_sub(lost_acked),
        "journal": journal_label,
        "restart_gaps_unmeasured": unmeasured_gaps,
        "publish_errors": tallies.iter().map(|t| t.unanswered).sum::<u64>(),
        "service_dropped_raw": service_dropped,
        "lost_while_down": lost_while_down,
        "received": sum(|i| i.received),
        "duplicates": sum(|i| i.duplicates),
        "rejected": sum(|i| i.rejected),
        "model_learned_total": instances.last().map_or(0, |i| i.learned_total),
        "restarts": restarts_at.len(),
        "probe_checks": probe_checks,
        "probe_mismatches": probe_mismatches,
        "unanswered": qt.unanswered + bt.unanswered,
        "interrupted_by_kill": qt.interrupted + bt.interrupted,
        "answered": qt.sent + bt.sent,
        "rss_kib": {"start": rss_start, "max": rss_max, "end": rss_end},
        "rss_growth_after_warmup": if rss_start > 0 { rss_end as f64 / rss_start as f64 - 1.0 } else { 0.0 },
        "basis_points": {
            "start": after.first().map_or(0, |r| r.2),
            "max": rss.iter().map(|r| r.2).max().unwrap_or(0),
            "end": rss.last().map_or(0, |r| r.2),
            "budget": instances.last().map_or(0, |i| i.max_basis_points),
        },
        "rss_at": rss_at(&rss),
        "snapshot_stall_us": stall_summary(&instances),
        "reclaimed": sum(|i| i.reclaimed),
        // RSS and the model's own heap, at the end of the warm-up and at the end: how much of
        // the RSS growth is the model growing with the data.
        "model_heap_kib": heap.iter().map(|h| serde_json::json!({
            "at_s": h.0, "rss_kib": h.1, "model_kib": h.2,
            "rss_minus_model_kib": h.1.saturating_sub(h.2),
        })).collect::<Vec<_>>(),
        "latency": {
            "learn_publish": lat(&learn_h), "predict": lat(&hp), "jacobian": lat(&hj),
            "batch_100": lat(&hb),
        },
        "instances": instances_json,
        "stop_during_snapshot_write": stop,
    });
    std::fs::write(
        a.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    for (file, h) in [
        ("predict", &hp),
        ("jacobian", &hj),
        ("batch-100", &hb),
        ("learn", &learn_h),
    ] {
        lsogp_sim::output::write_hgrm_file(&a.out.join(format!("{file}.hgrm")), h)?;
    }
    let rss_series: Vec<(f64, f64)> = rss.iter().map(|r| (r.0, r.1 as f64 / 1024.0)).collect();
    lsogp_sim::plot::timeline(
        &a.out.join("soak.png"),
        "lsogp-bench soak: service RSS and the worst predict/jacobian of each second",
        ("RSS, MiB", &rss_series),
        ("worst call per second, µs", &qt.worst),
        &restarts_at,
    )?;
    let points: Vec<(f64, f64)> = rss.iter().map(|r| (r.0, r.2 as f64)).collect();
    lsogp_sim::plot::timeline(
        &a.out.join("soak-model.png"),
        "lsogp-bench soak: the model's basis points and the service RSS",
        ("basis points", &points),
        ("RSS, MiB", &rss_series),
        &restarts_at,
    )?;
    drop(svc);
    let _ = std::fs::remove_file(&snap);
    if let Some(d) = &journal_dir {
        let _ = std::fs::remove_dir_all(d);
    }
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
