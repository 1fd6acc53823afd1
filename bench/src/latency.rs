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
use lsogp_sim::output::LatencyUs;
use lsogp_sim::runner::{latency_histogram, record};

/// Arguments of `latency`.
#[derive(clap::Args, Clone, Debug)]
pub struct Args {
    /// Calls timed per measurement.
    #[arg(long, default_value_t = 20_000)]
    pub calls: usize,
    /// Samples learned before measuring.
    #[arg(long, default_value_t = 5_000)]
    pub warmup: usize,
    /// Rate of the concurrent learning stream, Hz.
    #[arg(long, default_value_t = 1000.0)]
    pub stream_hz: f64,
    /// Folder for the .hgrm files.
    #[arg(long, default_value = "bench/results/latency")]
    pub out: PathBuf,
    /// Path of the lsogp-service binary (default: next to this executable).
    #[arg(long)]
    pub service: Option<PathBuf>,
    /// The service's waiting strategy: `spin` or `event`.
    #[arg(long, default_value = "spin")]
    pub wait: String,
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

struct Child9(Child);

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

/// As [`time_calls`], optionally paced at `rate_hz` (absolute deadlines, sleeping between
/// calls, as a control loop does), timing only the call itself.
fn time_calls_at<L: Learner>(
    l: &mut L,
    xs: &[[f64; 7]],
    calls: usize,
    jac: bool,
    rate_hz: Option<f64>,
) -> Result<hdrhistogram::Histogram<u64>>
where
    L::QueryError: Send + Sync,
{
    let mut h = latency_histogram();
    let mut est = Estimate::new(7, 3);
    let start = Instant::now();
    for i in 0..calls {
        if let Some(hz) = rate_hz {
            let due = start + Duration::from_secs_f64(i as f64 / hz);
            let now = Instant::now();
            if now < due {
                std::thread::sleep(due - now);
            }
        }
        let x = &xs[i % xs.len()];
        let t = Instant::now();
        if jac {
            l.jacobian(x, None, &mut est)
        } else {
            l.predict(x, None, &mut est)
        }
        .map_err(|e| anyhow::anyhow!("{e}"))?;
        record(&mut h, t.elapsed());
    }
    Ok(h)
}

fn write_hgrm(dir: &std::path::Path, name: &str, h: &hdrhistogram::Histogram<u64>) -> Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(dir.join(format!("{name}.hgrm")))?);
    lsogp_sim::output::write_hgrm(h, &mut f)?;
    std::io::Write::flush(&mut f)?;
    Ok(())
}

/// Run `latency`.
/// Run the measurements; returns the markdown it also prints.
pub fn run(a: Args) -> Result<String> {
    let exe = match a.service {
        Some(p) => p,
        None => std::env::current_exe()?
            .parent()
            .context("no parent folder")?
            .join("lsogp-service"),
    };
    let name = format!("lsogp-bench-{}", std::process::id());
    let _svc = Child9(
        Command::new(&exe)
            .args(["--name", &name, "--preset", "arm", "--wait", &a.wait])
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
    let mut local = LocalLearner::new(Params::arm().check()?);
    let mut traj = Trajectory::new(7, false);
    let mut last = 0;
    for _ in 0..a.warmup {
        let (x, y) = traj.next_sample();
        last = remote.learn(&x, &y)?;
        local.learn(&x, &y)?;
    }
    let mut est = Estimate::new(7, 3);
    remote.predict(&[0.0; 7], Some(last), &mut est)?;
    // Idle CPU of the service over 3 s with no traffic.
    let pid = _svc.0.id();
    let c0 = cpu_seconds(pid);
    std::thread::sleep(Duration::from_secs(3));
    let idle_cpu = match (c0, cpu_seconds(pid)) {
        (Some(a0), Some(a1)) => Some((a1 - a0) / 3.0 * 100.0),
        _ => None,
    };
    let mut held = Trajectory::new(8, false);
    let xs: Vec<[f64; 7]> = (0..1000).map(|_| held.next_sample().0).collect();
    std::fs::create_dir_all(&a.out)?;
    let mut rows = Vec::new();
    let mut measure = |label: &str, h: hdrhistogram::Histogram<u64>| -> Result<()> {
        write_hgrm(&a.out, label, &h)?;
        rows.push((label.to_string(), LatencyUs::of(&h)));
        Ok(())
    };
    measure(
        "inproc-predict",
        time_calls(&mut local, &xs, a.calls, false)?,
    )?;
    measure(
        "inproc-jacobian",
        time_calls(&mut local, &xs, a.calls, true)?,
    )?;
    measure(
        "ipc-idle-predict",
        time_calls(&mut remote, &xs, a.calls, false)?,
    )?;
    measure(
        "ipc-idle-jacobian",
        time_calls(&mut remote, &xs, a.calls, true)?,
    )?;
    // Batches of 1000 points on N/batch.
    let flat: Vec<f64> = xs.iter().flat_map(|x| x.iter().copied()).collect();
    let batch = &flat[..1000 * 7];
    let (mut bm, mut bv) = (vec![0.0; 1000 * 3], vec![0.0; 1000 * 3]);
    let mut hb = latency_histogram();
    for _ in 0..(a.calls / 100).max(10) {
        let t = Instant::now();
        remote.predict_batch(batch, &mut bm, &mut bv)?;
        record(&mut hb, t.elapsed());
    }
    measure("ipc-idle-batch-1000", hb)?;
    // A concurrent stream from a second client (its own thread and iceoryx2 node).
    let stop = Arc::new(AtomicBool::new(false));
    let (s2, n2, hz) = (stop.clone(), name.clone(), a.stream_hz);
    let streamer = std::thread::spawn(move || -> Result<(u64, u64)> {
        let mut c = Client::connect(&n2, Duration::from_secs(5))?;
        let mut t = Trajectory::new(9, false);
        let period = Duration::from_secs_f64(1.0 / hz);
        let start = Instant::now();
        let (mut k, mut missed) = (0u64, 0u64);
        while !s2.load(Ordering::Relaxed) {
            let due = start + period * k as u32;
            let now = Instant::now();
            if now < due {
                std::thread::sleep(due - now);
            } else if now > due + period {
                missed += 1;
            }
            let (x, y) = t.next_sample();
            c.learn(&x, &y)?;
            k += 1;
        }
        Ok((k, missed))
    });
    std::thread::sleep(Duration::from_millis(200));
    measure(
        "ipc-stream-predict",
        time_calls(&mut remote, &xs, a.calls, false)?,
    )?;
    measure(
        "ipc-stream-jacobian",
        time_calls(&mut remote, &xs, a.calls, true)?,
    )?;
    // The same at a control loop's pace: one call per millisecond.
    let paced = (a.calls / 4).max(100);
    measure(
        "ipc-stream-predict-1khz",
        time_calls_at(&mut remote, &xs, paced, false, Some(1000.0))?,
    )?;
    measure(
        "ipc-stream-jacobian-1khz",
        time_calls_at(&mut remote, &xs, paced, true, Some(1000.0))?,
    )?;
    stop.store(true, Ordering::Relaxed);
    let (sent, missed) = streamer
        .join()
        .map_err(|_| anyhow::anyhow!("streamer panicked"))??;
    let st = remote.stats()?;
    let mut md = String::from(
        "| call | p50 µs | p99 µs | p99.9 µs | max µs |\n| --- | ---: | ---: | ---: | ---: |\n",
    );
    for (label, m) in &rows {
        md += &format!(
            "| {label} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
            m.p50, m.p99, m.p999, m.max
        );
    }
    if let Some(c) = idle_cpu {
        md += &format!(
            "\nservice (--wait {}) idle CPU: {c:.1} % of one core over 3 s\n",
            a.wait
        );
    }
    md += &format!(
        "\nstream: {sent} samples at {hz} Hz ({missed} late), service learned {} of {} received, dropped {}, rejected {}; hgrm files in {}\n",
        st.learned,
        st.received,
        st.dropped,
        st.rejected,
        a.out.display()
    );
    print!("{md}");
    Ok(md)
}
