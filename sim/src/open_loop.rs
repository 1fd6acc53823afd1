//! Open loop: stream samples of a plant along a random walk of its inputs to a learner
//! service at a fixed rate, no control, for load tests and for clients that only query.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::clock::{period_of, Scheduler};
use crate::output::LatencyUs;
use crate::remote::Remote;
use crate::runner::{latency_histogram, record};
use crate::stream::check_dims;
use crate::Plant;

/// `summary.json` of an open-loop stream.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct OpenLoopSummary {
    /// `mecanum` or `arm`.
    pub task: String,
    /// Samples published.
    pub samples: u64,
    /// Samples per second asked for.
    pub rate_hz: f64,
    /// Wall-clock duration, s.
    pub elapsed_s: f64,
    /// Iterations that started more than a period late.
    pub deadline_misses: u64,
    /// Slots in which no sample was sent because an earlier iteration overran them.
    pub skipped_slots: u64,
    /// Publishing one sample.
    pub publish_us: LatencyUs,
    /// How late the iterations started.
    pub start_late_us: LatencyUs,
    /// The service's `learned` counter at the end (all streams).
    pub service_learned: u64,
    /// The service's `dropped` counter at the end (all streams).
    pub service_dropped: u64,
    /// Stopped by SIGINT/SIGTERM.
    pub interrupted: bool,
}

/// Stream samples of `plant` along a seeded random walk of its inputs (wheel velocities
/// within ±2 m/s, joint angles within ±π) at `rate_hz` for `duration`, without control.
/// Returns the summary and the publish-latency histogram (ns).
pub fn open_loop<R: Remote>(
    client: &mut R,
    plant: Plant,
    rate_hz: f64,
    duration: Duration,
    seed: u64,
    spin: Duration,
) -> Result<(OpenLoopSummary, hdrhistogram::Histogram<u64>)> {
    check_dims(client, plant)?;
    let period = period_of(rate_hz)?;
    let mut task = plant.task(seed, None);
    let dx = task.input_dim();
    let (limit, step) = match plant {
        Plant::Mecanum => (crate::MECANUM_WHEEL_LIMIT, 0.05),
        Plant::Arm => (std::f64::consts::PI, 0.02),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut x = vec![0.0; dx];
    let mut publish = latency_histogram();
    let mut late_h = latency_histogram();
    let mut sched = Scheduler::new(period, spin);
    let started = Instant::now();
    let end = started
        .checked_add(duration)
        .context("--duration is too large")?;
    let (mut samples, mut last_seq) = (0u64, 0u64);
    let mut interrupted = false;
    let noise = plant.noise_std();
    while sched.next_deadline() < end {
        if client.stop_requested() {
            interrupted = true;
            break;
        }
        let late = sched.wait();
        record(&mut late_h, late);
        for xi in x.iter_mut() {
            let e: f64 = StandardNormal.sample(&mut rng);
            *xi = (*xi + step * e).clamp(-limit, limit);
        }
        let y = task.apply(&x);
        let obs = [
            y.x + noise * rng.sample::<f64, _>(StandardNormal),
            y.y + noise * rng.sample::<f64, _>(StandardNormal),
            y.z + noise * rng.sample::<f64, _>(StandardNormal),
        ];
        let t0 = Instant::now();
        // Publishing does not fail when no service listens; a real error ends the run.
        last_seq = client.learn(&x, &obs).context("publishing a sample")?;
        record(&mut publish, t0.elapsed());
        samples += 1;
    }
    let elapsed = started.elapsed();
    // Let the service catch up, then read its counters.
    let mut est = lsogp::Estimate::new(dx, 3);
    client.set_call_timeout(Duration::from_secs(2));
    let (mut learned, mut dropped) = (0, 0);
    if last_seq > 0 && client.predict(&x, Some(last_seq), &mut est).is_ok() {
        if let Ok(s) = client.stats() {
            learned = s.learned;
            dropped = s.dropped;
        }
    }
    Ok((
        OpenLoopSummary {
            task: plant.name().to_string(),
            samples,
            rate_hz,
            elapsed_s: elapsed.as_secs_f64(),
            deadline_misses: sched.misses(),
            skipped_slots: sched.skipped(),
            publish_us: LatencyUs::of(&publish),
            start_late_us: LatencyUs::of(&late_h),
            service_learned: learned,
            service_dropped: dropped,
            interrupted,
        },
        publish,
    ))
}
