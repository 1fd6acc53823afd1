//! The closed loop at a fixed rate against any learner: [`closed_loop`] is
//! [`crate::runner::drive`] on the [`Scheduler`] for a [`Plant`], with new goals from the
//! plant once a goal is reached in a timed run, and [`StreamSummary`], its `summary.json`.
//!
//! Over IPC (the [`lsogp_client::Client`] as the learner: publish sample → jacobian with
//! `min_learned_seq` → damped-least-squares step → apply) it is the same code as the
//! in-process [`crate::runner::run`], so for the same seed and an empty model it gives the
//! same trajectory. When the service is unreachable (killed, restarting), the step fails,
//! the command is held, the iteration is counted as *model unavailable*, samples keep being
//! published, and the loop resumes as soon as a service is attached again.

use std::time::Duration;

use anyhow::{bail, Result};
use glam::DVec3;
use lsogp::Learner;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::change::PlantChange;
use crate::clock::{period_of, Clock, Scheduler, PAPER_BOUND};
use crate::control::Task;
use crate::output::{LatencyUs, Summary};
use crate::remote::Transport;
use crate::runner::{drive, LoopResult, OnError, Plan, Until};
use crate::Plant;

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
    /// Change the plant before this iteration (0-based), and how ([`Plan::change`]).
    pub change: Option<(usize, PlantChange)>,
}

/// The outcome of a closed-loop stream.
pub type StreamResult = LoopResult;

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
    /// How the service was reached (`ipc` or `zenoh`).
    #[serde(default)]
    pub transport: Transport,
    /// Stopped by SIGINT/SIGTERM.
    pub interrupted: bool,
    /// The last error the model gave, if any.
    pub last_model_error: Option<String>,
}

impl StreamSummary {
    /// Summarise a stream.
    pub fn of(
        r: &StreamResult,
        cfg: &StreamConfig,
        service: &str,
        wait: &str,
        transport: Transport,
    ) -> Self {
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
            transport,
            interrupted: r.interrupted,
            last_model_error: r.last_model_error.clone(),
        }
    }
}

/// Check that the running model has the plant's dimensions.
pub fn check_dims<L: Learner>(learner: &L, plant: Plant) -> Result<()> {
    let want = (plant.learner_params().input_dim, 3);
    let got = (learner.input_dim(), learner.output_dim());
    if got != want {
        bail!(
            "the learner runs a model with d_x = {}, d_y = {}, but the {} plant needs d_x = {}, d_y = {} (start the service with --preset {})",
            got.0,
            got.1,
            plant.name(),
            want.0,
            want.1,
            plant.name()
        );
    }
    Ok(())
}

/// Run the closed loop at a fixed rate (module docs), every error holding the command
/// ([`OnError::Hold`]), with the learner's per-call timeout set to `cfg.timeout` for the run
/// ([`Learner::set_call_timeout`]) and restored after. `progress` is called after every
/// iteration with the iterations so far.
pub fn closed_loop<L: Learner>(
    learner: &mut L,
    cfg: &StreamConfig,
    progress: &mut dyn FnMut(usize),
) -> Result<StreamResult> {
    check_dims(learner, cfg.plant)?;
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
    if let Some((_, c)) = cfg.change {
        // Refused before the run, not at the change.
        plant.task(cfg.seed, cfg.goal).change(c)?;
    }
    let run_cfg = plant.run_config(cfg.seed, max_iterations);
    let mut goal_rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5bd1_e995_5bd1_e995);
    let plan = Plan {
        until: cfg.until,
        clock: Clock::Fixed(Scheduler::new(period, cfg.spin)),
        on_error: OnError::Hold,
        next_goal: &mut |state| plant.next_goal(state, &mut goal_rng),
        progress,
        change: cfg.change,
    };
    let saved = learner.call_timeout();
    learner.set_call_timeout(cfg.timeout);
    let r = drive(learner, &mut task, &run_cfg, plan);
    if let Some(t) = saved {
        learner.set_call_timeout(t);
    }
    Ok(r?)
}
