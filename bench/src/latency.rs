//! `lsogp-bench latency`: IPC round trips against the same calls in process.
//!
//! Spawns `lsogp-service --wait spin|event` (the binary next to this one; build both with
//! `cargo build --release -p lsogp-service -p lsogp-bench`), warms the model up with arm-like
//! samples, then times back-to-back `predict` and `jacobian` calls (a) with the service idle
//! and (b) while another client streams samples at a fixed rate (absolute deadlines, sleeping
//! between them), and the same calls on an in-process model fed the same samples.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use lsogp::{Estimate, Learner, LocalLearner, Params};
use lsogp_client::Client;

use crate::stream::Trajectory;
use lsogp_sim::clock::{Overrun, Scheduler};
use lsogp_sim::output::LatencyUs;
use lsogp_sim::runner::{latency_histogram, record};

/// Arguments of `latency`.
#[derive(clap::Args, Clone, Debug)]
pub struct Args {
    /// Most calls timed per measurement.
    #[arg(long, default_value_t = 5_000)]
    pub calls: usize,
    /// Longest a paced measurement runs, s (at 100 Hz, 2 s are 200 calls).
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f64,
    /// Samples learned before measuring.
    #[arg(long, default_value_t = 5_000)]
    pub warmup: usize,
    /// Rate of the concurrent learning stream, Hz.
    #[arg(long, default_value_t = 1000.0)]
    pub stream_hz: f64,
    /// Request rates, Hz; 0 is as fast as possible (back to back).
    #[arg(long, value_delimiter = ',', default_value = "100,1000,10000,0")]
    pub rates: Vec<f64>,
    /// Folder for the .hgrm files, the table and the percentile plots.
    #[arg(long, default_value = "bench/results/latency")]
    pub out: PathBuf,
    /// Path of the lsogp-service binary (default: next to this executable).
    #[arg(long)]
    pub service: Option<PathBuf>,
    /// The service's waiting strategies to measure, one service each.
    #[arg(long, value_delimiter = ',', default_value = "spin,event")]
    pub wait: Vec<String>,
}

/// CPU time (user + system) of a process so far, from /proc/PID/stat, seconds.
fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which is in parentheses and may contain spaces).
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    // Clock ticks are 100 per second on Linux (USER_HZ).
    Some((utime + stime) / 100.0)
}

/// A child process sent SIGTERM, then SIGKILL after 3 s, and reaped on drop.
pub(crate) struct Child9(pub(crate) Child);

impl Drop for Child9 {
    fn drop(&mut self) {
        let pid = self.0.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        let end = Instant::now() + Duration::from_secs(3);
        while Instant::now() < end {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn time_calls<L: Learner>(
    l: &mut L,
    xs: &[[f64; 7]],
    calls: usize,
    jac: bool,
) -> Result<hdrhistogram::Histogram<u64>>
where
    L::QueryError: Send + Sync,
{
    time_calls_at(l, xs, calls, jac, None)
}

/// Run `call(i)` for `i = 0..n`, paced at `rate_hz` if given (absolute deadlines, sleeping
/// between calls, as a control loop does), timing only the call itself.
fn paced(
    n: usize,
    rate_hz: Option<f64>,
    mut call: impl FnMut(usize) -> Result<()>,
) -> Result<hdrhistogram::Histogram<u64>> {
    let mut h = latency_histogram();
    let mut sched = rate_hz.map(|hz| {
        Scheduler::new(Duration::from_secs_f64(1.0 / hz), Duration::ZERO)
            .with_overrun(Overrun::CatchUp)
    });
    for i in 0..n {
        if let Some(s) = sched.as_mut() {
            s.wait();
        }
        let t = Instant::now();
        call(i)?;
        record(&mut h, t.elapsed());
    }
    Ok(h)
}

/// As [`time_calls`], optionally paced at `rate_hz` ([`paced`]).
pub(crate) fn time_calls_at<L: Learner>(
    l: &mut L,
    xs: &[[f64; 7]],
    calls: usize,
    jac: bool,
    rate_hz: Option<f64>,
) -> Result<hdrhistogram::Histogram<u64>>
where
    L::QueryError: Send + Sync,
{
    let mut est = Estimate::new(7, 3);
    paced(calls, rate_hz, |i| {
        let x = &xs[i % xs.len()];
        if jac {
            l.jacobian(x, None, &mut est)
        } else {
            l.predict(x, None, &mut est)
        }
        .map_err(|e| anyhow::anyhow!("{e}"))
    })
}

pub(crate) fn write_hgrm(
    dir: &std::path::Path,
    name: &str,
    h: &hdrhistogram::Histogram<u64>,
) -> Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(dir.join(format!("{name}.hgrm")))?);
    lsogp_sim::output::write_hgrm(h, &mut f)?;
    std::io::Write::flush(&mut f)?;
    Ok(())
}

/// Run `latency`.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Call {
    Predict,
    Jacobian,
    Batch,
}

impl Call {
    fn name(self) -> &'static str {
        match self {
            Call::Predict => "predict",
            Call::Jacobian => "jacobian",
            Call::Batch => "batch-1000",
        }
    }
}

/// Time `n` calls of one kind, paced at `rate_hz` (absolute deadlines, sleeping between calls,
/// as a control loop does; 0 = back to back), timing only the call itself.
fn time_remote(
    c: &mut Client,
    call: Call,
    xs: &[[f64; 7]],
    flat: &[f64],
    n: usize,
    rate_hz: f64,
) -> Result<hdrhistogram::Histogram<u64>> {
    let hz = (rate_hz > 0.0).then_some(rate_hz);
    if call != Call::Batch {
        return time_calls_at(c, xs, n, call == Call::Jacobian, hz);
    }
    let (mut bm, mut bv) = (vec![0.0; 1000 * 3], vec![0.0; 1000 * 3]);
    paced(n, hz, |_| {
        c.predict_batch(&flat[..1000 * 7], &mut bm, &mut bv)?;
        Ok(())
    })
}

fn rate_name(r: f64) -> String {
    if r > 0.0 {
        format!("{r} Hz")
    } else {
        "back to back".into()
    }
}

/// Learn `n` samples of the held trajectory (seed 7) through `c`'s acknowledged ingest;
/// returns the trajectory, to go on from where the warm-up ended.
pub(crate) fn warm_up(c: &mut Client, n: usize) -> Result<Trajectory> {
    let mut traj = Trajectory::new(7, false);
    let (mut wx, mut wy) = (Vec::new(), Vec::new());
    for _ in 0..n {
        let (x, y) = traj.next_sample();
        wx.extend_from_slice(&x);
        wy.extend_from_slice(&y);
    }
    c.learn_batch(&wx, &wy)?;
    Ok(traj)
}

/// The lsogp-service binary: `given`, or the one next to this executable (both are built by
/// `cargo build --release`).
pub fn service_exe(given: Option<&std::path::Path>) -> Result<PathBuf> {
    Ok(match given {
        Some(p) => p.to_path_buf(),
        None => std::env::current_exe()?
            .parent()
            .context("no parent folder")?
            .join("lsogp-service"),
    })
}

/// Run the measurements; returns the markdown it also prints.
pub fn run(a: Args) -> Result<String> {
    let exe = service_exe(a.service.as_deref())?;
    std::fs::create_dir_all(&a.out)?;
    let mut held = Trajectory::new(8, false);
    let xs: Vec<[f64; 7]> = (0..1000).map(|_| held.next_sample().0).collect();
    let flat: Vec<f64> = xs.iter().flat_map(|x| x.iter().copied()).collect();
    let mut md = String::from(
        "| service | stream | call | rate | calls | p50 µs | p99 µs | p99.9 µs | max µs |\n| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: |\n",
    );
    let mut notes = String::new();
    let row = |md: &mut String,
               svc: &str,
               stream: &str,
               call: &str,
               rate: &str,
               h: &hdrhistogram::Histogram<u64>| {
        let m = LatencyUs::of(h);
        *md += &format!(
            "| {svc} | {stream} | {call} | {rate} | {} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
            h.len(),
            m.p50,
            m.p99,
            m.p999,
            m.max
        );
    };
    // In process: the same model (same samples), the same calls, back to back.
    let mut local = LocalLearner::new(Params::arm().check()?);
    let mut traj = Trajectory::new(7, false);
    for _ in 0..a.warmup {
        let (x, y) = traj.next_sample();
        local.learn(&x, &y)?;
    }
    let inproc_predict = time_calls(&mut local, &xs, a.calls, false)?;
    write_hgrm(&a.out, "inproc-predict", &inproc_predict)?;
    row(
        &mut md,
        "in process",
        "—",
        "predict",
        "back to back",
        &inproc_predict,
    );
    let inproc_jac = time_calls(&mut local, &xs, a.calls, true)?;
    write_hgrm(&a.out, "inproc-jacobian", &inproc_jac)?;
    row(
        &mut md,
        "in process",
        "—",
        "jacobian",
        "back to back",
        &inproc_jac,
    );
    let mut hb = latency_histogram();
    let mut est = Estimate::new(7, 3);
    for _ in 0..(a.calls / 50).max(10) {
        let t = Instant::now();
        for x in &xs {
            local.predict(x, None, &mut est)?;
        }
        record(&mut hb, t.elapsed());
    }
    write_hgrm(&a.out, "inproc-batch-1000", &hb)?;
    row(
        &mut md,
        "in process",
        "—",
        "batch-1000 (1000 predicts)",
        "back to back",
        &hb,
    );
    for wait in &a.wait {
        let name = format!("lsogp-bench-{}-{wait}", std::process::id());
        let svc = Child9(
            Command::new(&exe)
                .args(["--name", &name, "--preset", "arm", "--wait", wait])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .with_context(|| {
                    format!(
                        "cannot start {} (build it with cargo build --release -p lsogp-service)",
                        exe.display()
                    )
                })?,
        );
        let mut remote = Client::connect(&name, Duration::from_secs(10))?;
        // The warm-up goes through the acknowledged ingest: published back to back, 5000
        // samples would overflow the service's 4096-sample buffer while it learns (that, not
        // the 1 kHz stream, was where the earlier reports' drops came from).
        warm_up(&mut remote, a.warmup)?;
        remote.predict(&[0.0; 7], None, &mut est)?;
        // Idle CPU of the service over 3 s with no traffic.
        let pid = svc.0.id();
        let c0 = cpu_seconds(pid);
        std::thread::sleep(Duration::from_secs(3));
        if let (Some(a0), Some(a1)) = (c0, cpu_seconds(pid)) {
            notes += &format!(
                "- `--wait {wait}`: idle CPU {:.1} % of one core over 3 s.\n",
                (a1 - a0) / 3.0 * 100.0
            );
        }
        let mut curves: Vec<(String, hdrhistogram::Histogram<u64>)> = Vec::new();
        for streaming in [false, true] {
            let stop = Arc::new(AtomicBool::new(false));
            let streamer = streaming.then(|| {
                let (s2, n2, hz) = (stop.clone(), name.clone(), a.stream_hz);
                std::thread::spawn(move || -> Result<(u64, u64)> {
                    let mut c = Client::connect(&n2, Duration::from_secs(5))?;
                    let mut t = Trajectory::new(9, false);
                    let mut sched =
                        Scheduler::new(Duration::from_secs_f64(1.0 / hz), Duration::ZERO)
                            .with_overrun(Overrun::CatchUp);
                    let mut k = 0u64;
                    while !s2.load(Ordering::Relaxed) {
                        sched.wait();
                        let (x, y) = t.next_sample();
                        c.learn(&x, &y)?;
                        k += 1;
                    }
                    Ok((k, sched.misses()))
                })
            });
            if streaming {
                std::thread::sleep(Duration::from_millis(200));
            }
            let tag = if streaming {
                format!("{} Hz stream", a.stream_hz)
            } else {
                "idle".to_string()
            };
            for call in [Call::Predict, Call::Jacobian, Call::Batch] {
                for &rate in &a.rates {
                    let mut n = if rate > 0.0 {
                        ((rate * a.seconds) as usize).clamp(10, a.calls)
                    } else {
                        a.calls
                    };
                    if call == Call::Batch {
                        n = n.min(500);
                    }
                    let h = time_remote(&mut remote, call, &xs, &flat, n, rate)?;
                    let file = format!(
                        "ipc-{wait}-{}-{}-{}",
                        if streaming { "stream" } else { "idle" },
                        call.name(),
                        if rate > 0.0 {
                            format!("{rate}hz")
                        } else {
                            "max".into()
                        }
                    );
                    write_hgrm(&a.out, &file, &h)?;
                    row(
                        &mut md,
                        &format!("`--wait {wait}`"),
                        &tag,
                        call.name(),
                        &rate_name(rate),
                        &h,
                    );
                    if call == Call::Predict && streaming {
                        curves.push((format!("IPC predict, {}", rate_name(rate)), h));
                    }
                }
            }
            stop.store(true, Ordering::Relaxed);
            if let Some(s) = streamer {
                let (sent, missed) = s
                    .join()
                    .map_err(|_| anyhow::anyhow!("streamer panicked"))??;
                let st = remote.stats()?;
                notes += &format!(
                    "- `--wait {wait}` stream: {sent} samples at {} Hz ({missed} late); when it stopped, the service had learned {} of {} received (the rest still queued), dropped {}.\n",
                    a.stream_hz, st.learned, st.received, st.dropped
                );
            }
        }
        curves.push(("in process, back to back".into(), inproc_predict.clone()));
        let refs: Vec<(&str, &hdrhistogram::Histogram<u64>)> =
            curves.iter().map(|(l, h)| (l.as_str(), h)).collect();
        lsogp_sim::plot::percentile_plot(
            &a.out.join(format!("predict-{wait}.png")),
            &format!(
                "predict latency, lsogp-service --wait {wait}, {} Hz stream learning",
                a.stream_hz
            ),
            &refs,
            None,
        )?;
        drop(remote);
        drop(svc);
    }
    md += "\n";
    md += &notes;
    std::fs::write(a.out.join("latency.md"), &md)?;
    print!("{md}");
    Ok(md)
}
