//! `lsogp-bench refit`: the service's online fit end to end. A service started with a poor
//! kernel (length-scale 0.2 on the arm's joint space) and `--fit-after N` learns a fixed-rate
//! stream of the arm's exploration samples while a second client predicts at a fixed rate;
//! each predict's round trip is filed by phase (before the fit starts, while the fit and the
//! rebuild run and the new model catches up, after the swap). At the end the service's nMSE on
//! held-out points (another seed, never tuned on) is set against the same model without the
//! fit (the in-process model with the poor kernel on the same samples, which the service
//! answers bit for bit: the conformance suite). Writes refit.json, one .hgrm per phase,
//! refit.md and refit.png.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use lsogp::{Estimate, Learner, Lsogp, Params, Precision, Workspace};
use lsogp_client::Client;
use lsogp_sim::clock::{Overrun, Scheduler};
use lsogp_sim::output::{write_hgrm_file, write_json, LatencyUs};
use lsogp_sim::runner::{latency_histogram, record};

use crate::data::{Inputs, Source, Target};

/// Arguments of `refit`.
#[derive(clap::Args)]
pub struct Args {
    /// Samples streamed.
    #[arg(long, default_value_t = 5000)]
    samples: usize,
    /// The service's `--fit-after`.
    #[arg(long, default_value_t = 1000)]
    fit_after: u64,
    /// The service's `--fit-points`.
    #[arg(long, default_value_t = 1000)]
    fit_points: usize,
    /// Rate of the sample stream and of the predict loop, Hz.
    #[arg(long, default_value_t = 1000.0)]
    rate_hz: f64,
    /// Held-out points for the nMSE.
    #[arg(long, default_value_t = 1000)]
    test_points: usize,
    /// The service's waiting strategy.
    #[arg(long, default_value = "event")]
    wait: String,
    /// Seed of the stream (the held-out points use another).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Path of the lsogp-service binary (default: next to this executable).
    #[arg(long)]
    service: Option<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "bench/results/fit/refit")]
    out: PathBuf,
}

/// Phases of the run, as the predict loop files its calls.
const PHASES: [&str; 3] = [
    "before the fit",
    "fit, rebuild and catch-up",
    "after the swap",
];

/// nMSE averaged over the outputs of `predict` on the test set.
fn nmse(
    predict: &mut dyn FnMut(&[f64; 7], &mut Estimate) -> Result<()>,
    x: &[[f64; 7]],
    y: &[[f64; 3]],
) -> Result<f64> {
    let mut est = Estimate::new(7, 3);
    let mut pred = Vec::with_capacity(x.len());
    for q in x {
        predict(q, &mut est)?;
        pred.push(est.mean.clone());
    }
    Ok(crate::accuracy::mean_nmse(&pred, y))
}

/// Run `refit`.
pub fn run(a: Args) -> Result<()> {
    std::fs::create_dir_all(&a.out)?;
    let poor = Params {
        precision: Precision::Isotropic(25.0),
        ..Params::arm()
    };
    let config = a.out.join("poor.toml");
    std::fs::write(&config, toml::to_string(&poor)?)?;
    let mut src = Source::new(Target::Arm, Inputs::Exploration, a.seed);
    let data: Vec<([f64; 7], [f64; 3])> = (0..a.samples).map(|_| src.next_sample()).collect();
    let test = Source::test_set(
        Target::Arm,
        Inputs::Exploration,
        a.seed + 1000,
        a.test_points,
    );
    let exe = crate::latency::service_exe(a.service.as_deref())?;
    let name = format!("lsogp-bench-refit-{}", std::process::id());
    let log = std::fs::File::create(a.out.join("service.log"))?;
    let child = Command::new(&exe)
        .args(["--name", &name, "--config"])
        .arg(&config)
        .args(["--wait", &a.wait, "--fit-after", &a.fit_after.to_string()])
        .args(["--fit-points", &a.fit_points.to_string()])
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .with_context(|| format!("cannot start {}", exe.display()))?;
    let _svc = crate::latency::Child9(child);
    // The first connection waits for the service to come up; iceoryx2 clients stay on the
    // thread that made them, so each thread below connects its own.
    let mut scorer = Client::connect(&name, Duration::from_secs(10))?;
    let connect = || Client::connect(&name, Duration::from_secs(10));
    let phase = Arc::new(AtomicU8::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let period = Duration::from_secs_f64(1.0 / a.rate_hz);
    let t0 = Instant::now();
    let (fit_started_s, swapped_s) = (Mutex::new(None::<f64>), Mutex::new(None::<f64>));
    let (missed, hs) =
        std::thread::scope(|s| -> Result<(u64, Vec<hdrhistogram::Histogram<u64>>)> {
            let stream = s.spawn(|| -> Result<u64> {
                let mut streamer = connect()?;
                let mut sched =
                    Scheduler::new(period, Duration::ZERO).with_overrun(Overrun::CatchUp);
                for (i, (x, y)) in data.iter().enumerate() {
                    sched.wait();
                    streamer.learn(x, y).map_err(|e| anyhow::anyhow!("{e}"))?;
                    if i as u64 + 1 == a.fit_after {
                        phase.store(1, Ordering::Relaxed);
                        *lock(&fit_started_s) = Some(t0.elapsed().as_secs_f64());
                    }
                }
                Ok(sched.misses())
            });
            let watch = s.spawn(|| -> Result<()> {
                let mut watcher = Client::connect_control(&name, Duration::from_secs(10))?;
                let end = Instant::now() + Duration::from_secs(600);
                while Instant::now() < end {
                    let v: serde_json::Value = serde_json::from_str(&watcher.params_json()?)?;
                    if v["fitted"] == true {
                        phase.store(2, Ordering::Relaxed);
                        *lock(&swapped_s) = Some(t0.elapsed().as_secs_f64());
                        return Ok(());
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
                anyhow::bail!("the fit was not in force after 600 s")
            });
            let probe = s.spawn(|| -> Result<Vec<hdrhistogram::Histogram<u64>>> {
                let mut prober = connect()?;
                let mut hs: Vec<_> = (0..3).map(|_| latency_histogram()).collect();
                let mut sched =
                    Scheduler::new(period, Duration::ZERO).with_overrun(Overrun::CatchUp);
                let mut est = Estimate::new(7, 3);
                let mut i = 0usize;
                while !done.load(Ordering::Relaxed) {
                    sched.wait();
                    let p = phase.load(Ordering::Relaxed) as usize;
                    let t = Instant::now();
                    prober
                        .predict(&test.x[i % test.x.len()], None, &mut est)
                        .map_err(|e| anyhow::anyhow!("predict in phase {p}: {e}"))?;
                    record(&mut hs[p], t.elapsed());
                    i += 1;
                }
                Ok(hs)
            });
            let missed = stream
                .join()
                .map_err(|_| anyhow::anyhow!("streamer panicked"))??;
            let watched = watch
                .join()
                .map_err(|_| anyhow::anyhow!("watcher panicked"));
            // A second of predictions after the swap (or after the stream, if it failed).
            std::thread::sleep(Duration::from_secs(1));
            done.store(true, Ordering::Relaxed);
            let hs = probe
                .join()
                .map_err(|_| anyhow::anyhow!("prober panicked"))??;
            watched??;
            Ok((missed, hs))
        })?;
    let (fit_started_s, swapped_s) = (*lock(&fit_started_s), *lock(&swapped_s));
    {
        // Every sample processed before scoring.
        let end = Instant::now() + Duration::from_secs(60);
        while scorer.stats()?.received < a.samples as u64 {
            anyhow::ensure!(
                Instant::now() < end,
                "the service did not receive every sample"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
        let st = scorer.stats()?;
        let params: Params = serde_json::from_str(&scorer.params_json()?)?;
        let with = nmse(
            &mut |q, e| {
                scorer
                    .predict(q, None, e)
                    .map_err(|e| anyhow::anyhow!("{e}"))
            },
            &test.x,
            &test.y,
        )?;
        let mut plain = Lsogp::new(poor.clone().check()?);
        for (x, y) in &data {
            plain.learn(x, y)?;
        }
        let mut ws = Workspace::new(&plain);
        let without = nmse(
            &mut |q, e| {
                plain.predict(q, &mut ws, &mut e.mean, &mut e.var)?;
                Ok(())
            },
            &test.x,
            &test.y,
        )?;
        let lat: Vec<LatencyUs> = hs.iter().map(LatencyUs::of).collect();
        for (k, h) in hs.iter().enumerate() {
            write_hgrm_file(&a.out.join(format!("predict-phase{k}.hgrm")), h)?;
        }
        let refs: Vec<(&str, &hdrhistogram::Histogram<u64>)> =
            PHASES.iter().copied().zip(hs.iter()).collect();
        lsogp_sim::plot::percentile_plot(
            &a.out.join("refit.png"),
            &format!(
                "predict round trip at {} Hz while the service learns at {} Hz, by phase of --fit-after {}",
                a.rate_hz, a.rate_hz, a.fit_after
            ),
            &refs,
            None,
        )?;
        let summary = serde_json::json!({
            "samples": a.samples, "fit_after": a.fit_after, "fit_points": a.fit_points,
            "rate_hz": a.rate_hz, "wait": a.wait, "stream_late": missed,
            "fit_started_s": fit_started_s, "swapped_s": swapped_s,
            "nmse_with_fit": with, "nmse_without_fit": without, "gain": without / with,
            "fitted": params, "received": st.received, "learned": st.learned,
            "dropped": st.dropped,
            "predict_us": PHASES.iter().zip(&lat).zip(&hs).map(|((p, l), h)| serde_json::json!({
                "phase": p, "calls": h.len(), "p50": l.p50, "p99": l.p99, "p999": l.p999, "max": l.max,
            })).collect::<Vec<_>>(),
        });
        write_json(&a.out.join("refit.json"), &summary)?;
        let mut md = String::from("| phase | predicts | p50 µs | p99 µs | p99.9 µs | max µs |\n| --- | ---: | ---: | ---: | ---: | ---: |\n");
        for ((p, l), h) in PHASES.iter().zip(&lat).zip(&hs) {
            md += &format!(
                "| {p} | {} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
                h.len(),
                l.p50,
                l.p99,
                l.p999,
                l.max
            );
        }
        md += &format!(
            "\nnMSE on {} held-out points: {with:.4e} with --fit-after {}, {without:.4e} without ({:.1}×); fit started at {:.2} s, in force at {:.2} s; {} received, {} dropped, {} stream ticks late.\n",
            a.test_points, a.fit_after, without / with,
            fit_started_s.unwrap_or(f64::NAN), swapped_s.unwrap_or(f64::NAN),
            st.received, st.dropped, missed
        );
        std::fs::write(a.out.join("refit.md"), &md)?;
        println!("{md}");
    }
    Ok(())
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}
