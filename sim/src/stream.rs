//! The simulator as a separate process: stream samples to a learner service at a fixed rate
//! and close the loop over IPC.
//!
//! - [`Scheduler`]: absolute deadlines `t₀ + k·T` (no drift), sleeping until shortly before
//!   each deadline and yielding for the rest, since the learner shares the cores. An
//!   iteration that starts more than one period after its scheduled time is a *deadline
//!   miss*; the slots it overran are skipped, not bunched up.
//! - [`closed_loop`]: at each deadline one [`Controller::step`] with the
//!   [`lsogp_client::Client`] as the learner (publish sample → jacobian with
//!   `min_learned_seq` → damped-least-squares step → apply): the same code as the in-process
//!   [`crate::runner::run`], so for the same seed and an empty model it gives the same
//!   trajectory. When the service is unreachable (killed, restarting), the step fails, the
//!   command is held, the iteration is counted as *model unavailable*, samples keep being
//!   published, and the loop resumes as soon as a service is attached again.
//! - [`open_loop`]: stream samples of a plant along a random walk of its inputs, no control,
//!   for load tests and for clients that only query.

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use glam::DVec3;
use lsogp::Learner;
use lsogp_client::{Client, ClientError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::output::{LatencyUs, Summary};
use crate::runner::{latency_histogram, record, Controller, Parts, RunResult};
use crate::Plant;

/// The paper's per-iteration time (Section IV), 20 ms.
pub const PAPER_BOUND: Duration = Duration::from_millis(20);

/// Absolute-deadline scheduler at a fixed period.
#[derive(Debug)]
pub struct Scheduler {
    start: Instant,
    period: Duration,
    next: u64,
    misses: u64,
    skipped: u64,
    spin: Duration,
}

impl Scheduler {
    /// Slots at `now + k·period`, `k = 0, 1, …` (a period under 1 µs is raised to 1 µs). The
    /// last `spin` before each deadline is spent yielding instead of sleeping (the sleep's
    /// wake-up is not precise).
    pub fn new(period: Duration, spin: Duration) -> Self {
        Self {
            start: Instant::now(),
            period: period.max(Duration::from_micros(1)),
            next: 0,
            misses: 0,
            skipped: 0,
            spin,
        }
    }

    /// The period.
    pub fn period(&self) -> Duration {
        self.period
    }

    /// Deadline misses so far: iterations that started more than a period late.
    pub fn misses(&self) -> u64 {
        self.misses
    }

    /// Slots skipped so far because an iteration overran them (no iteration ran in them).
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// The next slot's scheduled time.
    pub fn next_deadline(&self) -> Instant {
        self.start + self.slot_offset(self.next)
    }

    fn slot_offset(&self, k: u64) -> Duration {
        Duration::from_nanos((self.period.as_nanos() as u64).saturating_mul(k))
    }

    /// Wait for the next slot and return how late it starts. More than one period late
    /// counts as a miss, and the next slot is then the first one still in the future.
    pub fn wait(&mut self) -> Duration {
        let due = self.next_deadline();
        let now = Instant::now();
        if due > now + self.spin {
            std::thread::sleep(due - now - self.spin);
        }
        while Instant::now() < due {
            std::thread::yield_now();
        }
        let now = Instant::now();
        let late = now - due;
        if late > self.period {
            self.misses += 1;
            let elapsed = (now - self.start).as_nanos() as u64;
            let next = elapsed / (self.period.as_nanos() as u64).max(1) + 1;
            self.skipped += next.saturating_sub(self.next + 1);
            self.next = next;
        } else {
            self.next += 1;
        }
        late
    }
}

/// When a closed-loop run ends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Until {
    /// At the first goal, or after this many iterations.
    Goal {
        /// Iteration budget.
        max_iterations: usize,
    },
    /// After this much wall-clock time; reached goals are replaced by new random ones.
    Elapsed(Duration),
}

/// Settings of a closed-loop stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamConfig {
    /// The plant.
    pub plant: Plant,
    /// Iterations per second.
    pub rate_hz: f64,
    /// When to stop.
    pub until: Until,
    /// Seed (noise, exploration, goals), as for the in-process runner.
    pub seed: u64,
    /// Fixed first goal (else the plant's default for the seed).
    pub goal: Option<DVec3>,
    /// Per-call timeout of the Jacobian query (a slower answer counts as unavailable).
    pub timeout: Duration,
    /// How long before each deadline the scheduler stops sleeping and yields.
    pub spin: Duration,
}

/// The outcome of a closed-loop stream.
#[derive(Debug, Clone)]
pub struct StreamResult {
    /// Iterations, latency histograms and the first goal's outcome.
    pub run: RunResult,
    /// Iterations that started more than a period late.
    pub deadline_misses: u64,
    /// Slots in which no iteration ran because an earlier one overran them.
    pub skipped_slots: u64,
    /// Iterations without an answer from the model (command held).
    pub model_unavailable_iterations: u64,
    /// Goals reached.
    pub goals_reached: u64,
    /// How late the iterations started, ns.
    pub start_late: hdrhistogram::Histogram<u64>,
    /// Wall-clock time of the run.
    pub elapsed: Duration,
    /// Stopped by SIGINT/SIGTERM.
    pub interrupted: bool,
    /// The last error the model gave, if any.
    pub last_model_error: Option<String>,
}

/// `summary.json` of a stream: the in-process keys plus the real-time ones.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct StreamSummary {
    /// The in-process runner's keys (`reached`, `iterations` refer to the first goal).
    #[serde(flatten)]
    pub base: Summary,
    /// Iterations run in total.
    pub total_iterations: usize,
    /// Goals reached (more than one only with a duration).
    pub goals_reached: u64,
    /// Iterations that started more than a period after their scheduled time.
    pub deadline_misses: u64,
    /// Slots in which no iteration ran because an earlier one overran them.
    pub skipped_slots: u64,
    /// Iterations without an answer from the model.
    pub model_unavailable_iterations: u64,
    /// Iterations (answered or not) over the paper's 20 ms.
    pub over_20ms: u64,
    /// How late the iterations started.
    pub start_late_us: LatencyUs,
    /// Iterations per second asked for.
    pub rate_hz: f64,
    /// Wall-clock duration, s.
    pub elapsed_s: f64,
    /// The learner service's name.
    pub service: String,
    /// The service's wait mode (`spin` or `event`).
    pub service_wait: String,
    /// Stopped by SIGINT/SIGTERM.
    pub interrupted: bool,
    /// The last error the model gave, if any.
    pub last_model_error: Option<String>,
}

impl StreamSummary {
    /// Summarise a stream.
    pub fn of(r: &StreamResult, cfg: &StreamConfig, service: &str, wait: &str) -> Self {
        let over = r
            .run
            .latency
            .iter_recorded()
            .filter(|v| v.value_iterated_to() > PAPER_BOUND.as_nanos() as u64)
            .map(|v| v.count_at_value())
            .sum();
        Self {
            base: Summary::of(cfg.plant.name(), cfg.seed, &r.run),
            total_iterations: r.run.iterations.len(),
            goals_reached: r.goals_reached,
            deadline_misses: r.deadline_misses,
            skipped_slots: r.skipped_slots,
            model_unavailable_iterations: r.model_unavailable_iterations,
            over_20ms: over,
            start_late_us: LatencyUs::of(&r.start_late),
            rate_hz: cfg.rate_hz,
            elapsed_s: r.elapsed.as_secs_f64(),
            service: service.to_string(),
            service_wait: wait.to_string(),
            interrupted: r.interrupted,
            last_model_error: r.last_model_error.clone(),
        }
    }
}

/// The period of a rate, checked.
pub fn period_of(rate_hz: f64) -> Result<Duration> {
    if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 100_000.0) {
        bail!("--rate-hz must be in (0, 100000], got {rate_hz}");
    }
    Ok(Duration::from_secs_f64(1.0 / rate_hz))
}

/// Default margin: yield for the last 100 µs before a deadline, since a sleep on this VM
/// wakes 60–100 µs late (`lsogp-sim timer --spin-us 0` against the default shows it). At
/// 1 kHz that costs about 7 % of a core in `sched_yield` (300 µs: 24 %, measured with `time`);
/// `--spin-us` trades it against
/// start-time jitter.
pub const SPIN_MARGIN: Duration = Duration::from_micros(100);

/// Check that the running model has the plant's dimensions.
pub fn check_dims(client: &Client, plant: Plant) -> Result<()> {
    let want = (plant.learner_params().input_dim, 3);
    if client.dims() != want {
        bail!(
            "the service {:?} runs a model with d_x = {}, d_y = {}, but the {} plant needs d_x = {}, d_y = {} (start it with --preset {})",
            client.name(),
            client.dims().0,
            client.dims().1,
            plant.name(),
            want.0,
            want.1,
            plant.name()
        );
    }
    Ok(())
}

/// Run the closed loop over IPC at a fixed rate (module docs). `progress` is called after
/// every iteration with the iterations so far.
pub fn closed_loop(
    client: &mut Client,
    cfg: &StreamConfig,
    progress: &mut dyn FnMut(usize),
) -> Result<StreamResult> {
    check_dims(client, cfg.plant)?;
    let period = period_of(cfg.rate_hz)?;
    let plant = cfg.plant;
    let max_iterations = match cfg.until {
        Until::Goal { max_iterations } => max_iterations,
        // A float-to-int cast saturates.
        Until::Elapsed(d) => ((d.as_secs_f64() * cfg.rate_hz).ceil() as usize).saturating_add(1),
    };
    if max_iterations == 0 {
        bail!("the iteration budget must be at least 1");
    }
    let mut task = plant.task(cfg.seed, cfg.goal);
    let first_goal = task.goal();
    let run_cfg = plant.run_config(cfg.seed, max_iterations);
    let mut ctl = Controller::new(task.input_dim(), &run_cfg)?;
    let mut goal_rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5bd1_e995_5bd1_e995);
    let saved_timeout = client.timeout();
    client.set_timeout(cfg.timeout);
    let mut latency = latency_histogram();
    let mut parts = Parts::default();
    let mut late_h = latency_histogram();
    let mut iterations = Vec::with_capacity(max_iterations.min(1_000_000));
    let (mut unavailable, mut goals, mut goal_index) = (0u64, 0u64, 0usize);
    let mut first_goal_iterations = None;
    let mut attached = true;
    let mut last_error = None;
    let mut interrupted = false;
    let mut sched = Scheduler::new(period, cfg.spin);
    let started = Instant::now();
    let end = match cfg.until {
        Until::Elapsed(d) => started.checked_add(d),
        Until::Goal { .. } => None,
    };
    let mut last_answer = Instant::now();
    let mut last_cleanup: Option<Instant> = None;
    let mut wait_of = |c: &Client, rtt: Duration| c.wait_for_learned(rtt);
    let mut no_size = |_: &Client| (0usize, 0usize);
    while iterations.len() < max_iterations {
        if client.termination_requested() {
            interrupted = true;
            break;
        }
        if end.is_some_and(|e| sched.next_deadline() >= e) {
            break;
        }
        let late = sched.wait();
        record(&mut late_h, late);
        if !attached && client.service_available() {
            // A service is back (a restart may wait differently): pick up its settings.
            attached = client.resync().is_ok();
            client.set_timeout(cfg.timeout);
        }
        let mut rec = match ctl.step(client, &mut task, attached, &mut wait_of, &mut no_size) {
            Ok(rec) => {
                parts.record(&rec);
                last_answer = Instant::now();
                rec
            }
            Err(held) => {
                unavailable += 1;
                if attached {
                    // Timeouts for 100 ms may mean the service died: remove dead nodes (at
                    // most once a second, it scans every node) so that `service_available`
                    // sees it, and skip queries until one is back.
                    let is_timeout = matches!(
                        held.error,
                        crate::runner::RunError::Jacobian { ref source, .. }
                            if matches!(source.downcast_ref::<ClientError>(), Some(ClientError::Timeout(_)))
                    );
                    let now = Instant::now();
                    if is_timeout
                        && now - last_answer >= Duration::from_millis(100)
                        && last_cleanup.is_none_or(|c| now - c >= Duration::from_secs(1))
                    {
                        last_cleanup = Some(now);
                        lsogp_client::cleanup_dead_nodes();
                        attached = client.service_available();
                    }
                    last_error = Some(held.error.to_string());
                }
                held.iteration
            }
        };
        // Every iteration, answered or held, counts in the latency.
        record(
            &mut latency,
            Duration::from_nanos((rec.total_us * 1e3) as u64),
        );
        rec.late_us = late.as_secs_f64() * 1e6;
        rec.goal_index = goal_index;
        iterations.push(rec);
        progress(iterations.len());
        if task.reached() {
            goals += 1;
            if first_goal_iterations.is_none() {
                first_goal_iterations = Some(iterations.len());
            }
            match cfg.until {
                Until::Goal { .. } => break,
                Until::Elapsed(_) => {
                    let g = plant.next_goal(task.state(), &mut goal_rng);
                    task.set_goal(g);
                    goal_index += 1;
                }
            }
        }
    }
    let elapsed = started.elapsed();
    // The model's size at the end, for the summary (the loop itself does not ask); this one
    // call may take longer than a period. Then the caller's timeout is back.
    client.set_timeout(saved_timeout.max(Duration::from_secs(1)));
    if let (Ok(s), Some(last)) = (client.stats(), iterations.last_mut()) {
        last.leaves = s.leaves as usize;
        last.basis_points = s.basis_points as usize;
    }
    client.set_timeout(saved_timeout);
    let run = RunResult {
        reached: first_goal_iterations.is_some(),
        first_goal_iterations: first_goal_iterations.unwrap_or(iterations.len()),
        final_error: task.distance(),
        goal: first_goal,
        iterations,
        latency,
        parts,
    };
    Ok(StreamResult {
        run,
        deadline_misses: sched.misses(),
        skipped_slots: sched.skipped(),
        model_unavailable_iterations: unavailable,
        goals_reached: goals,
        start_late: late_h,
        elapsed,
        interrupted,
        last_model_error: last_error,
    })
}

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
pub fn open_loop(
    client: &mut Client,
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
        if client.termination_requested() {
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
    client.set_timeout(Duration::from_secs(2));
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
