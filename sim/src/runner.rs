//! The closed loop of Section IV, written once against [`lsogp::Learner`] so that it runs the
//! same with the in-process model and with the IPC client.
//!
//! One iteration ([`Controller::step`]): apply `x_T` to the plant → observe
//! `y_T = f(x_T) + ε` (the sample is *taken*) → `learn(x_T, y_T)` (returns its sequence
//! number) → `jacobian(x_T)` once that sample is learned → `Δy` from the task →
//! damped-least-squares step to `x_{T+1}` (the control is *applied*). The iteration time is
//! from taking the sample to applying the control; the plant's own simulation and the scoring
//! of the learned Jacobian against the analytic one are outside it. [`drive`] is the one loop
//! around the step, for any [`Learner`] and either [`Clock`]: [`run`] drives it in process
//! until the goal is reached, [`crate::stream::closed_loop`] at a fixed rate over any
//! transport.

use std::time::{Duration, Instant};

use glam::DVec3;
use lsogp::{ErrorKind, Estimate, Learner, LearnerError};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::change::{AfterChange, ChangeError, PlantChange};
use crate::clock::Clock;
use crate::control::{Dls, Task};

/// Settings of one closed-loop run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunConfig {
    /// Stop after this many iterations if the goal is not reached.
    pub max_iterations: usize,
    /// Seed of the observation and exploration noise.
    pub seed: u64,
    /// Observation noise standard deviation `σ_ε` of the plant.
    pub noise_std: f64,
    /// The controller.
    pub dls: Dls,
}

/// What one iteration did, for `iterations.csv`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Iteration {
    /// Iteration number, from 1.
    pub iter: usize,
    /// Time in iterations (the plant advances one step per iteration).
    pub time: f64,
    /// State after applying this iteration's input: pose `(x, y, θ)` or end effector.
    pub state: [f64; 3],
    /// Distance to the goal after applying the input.
    pub distance: f64,
    /// `‖J_learned − J_true‖_F / ‖J_true‖_F` at this iteration's input (NaN without an
    /// answer from the model).
    pub jacobian_error: f64,
    /// Time of `learn`, µs (over IPC: publishing the sample).
    pub learn_us: f64,
    /// Part of the `jacobian` call spent waiting for the sample to be learned, µs (0 in
    /// process, where `learn` returns after learning).
    pub wait_us: f64,
    /// The rest of the `jacobian` call, µs (over IPC: the request's round trip).
    pub jacobian_us: f64,
    /// Time of the controller step, µs.
    pub control_us: f64,
    /// From taking the sample to applying the control, µs.
    pub total_us: f64,
    /// How late the iteration started after its scheduled time, µs (0 in process).
    pub late_us: f64,
    /// Whether the model answered (`false`: the last command was held).
    pub answered: bool,
    /// Index of the goal being worked on, from 0 (`--duration` runs replace reached goals).
    pub goal_index: usize,
    /// Leaves of the model after this iteration (when the learner reports it).
    pub leaves: usize,
    /// Basis points of the model after this iteration.
    pub basis_points: usize,
}

/// Per-part latency histograms of a run, ns.
#[derive(Debug, Clone)]
pub struct Parts {
    /// `learn` (publish over IPC).
    pub learn: hdrhistogram::Histogram<u64>,
    /// Waiting for the sample to be learned.
    pub wait: hdrhistogram::Histogram<u64>,
    /// The rest of the Jacobian query.
    pub jacobian: hdrhistogram::Histogram<u64>,
    /// The controller step.
    pub control: hdrhistogram::Histogram<u64>,
}

impl Default for Parts {
    fn default() -> Self {
        Self {
            learn: latency_histogram(),
            wait: latency_histogram(),
            jacobian: latency_histogram(),
            control: latency_histogram(),
        }
    }
}

impl Parts {
    /// Record one answered iteration's parts.
    pub fn record(&mut self, it: &Iteration) {
        let ns = |us: f64| Duration::from_nanos((us * 1e3).max(0.0) as u64);
        record(&mut self.learn, ns(it.learn_us));
        record(&mut self.wait, ns(it.wait_us));
        record(&mut self.jacobian, ns(it.jacobian_us));
        record(&mut self.control, ns(it.control_us));
    }
}

/// The outcome of a run.
#[derive(Debug, Clone)]
pub struct RunResult {
    /// Every iteration, in order.
    pub iterations: Vec<Iteration>,
    /// Whether the (first) goal was reached.
    pub reached: bool,
    /// Iterations until the first goal was reached (all iterations if it was not).
    pub first_goal_iterations: usize,
    /// Distance to the goal at the end.
    pub final_error: f64,
    /// The (first) goal.
    pub goal: DVec3,
    /// Per-iteration time (taking the sample to applying the control) in nanoseconds; over
    /// IPC also the iterations the model did not answer (until the query gave up).
    pub latency: hdrhistogram::Histogram<u64>,
    /// Its parts.
    pub parts: Parts,
    /// With a plant change ([`Plan::change`]): when it happened and how the goal that
    /// followed it went.
    pub after_change: Option<AfterChange>,
    /// The learner's surprise gauge at the end ([`Learner::surprise`]), if it reports one.
    pub surprise: Option<lsogp::Surprise>,
}

/// Why a run stopped early.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RunError {
    /// The learner refused a sample.
    #[error("learn failed at iteration {iteration}: {source}")]
    Learn {
        /// Iteration number.
        iteration: usize,
        /// What the error means ([`ErrorKind::Unavailable`]: the loop holds and goes on).
        kind: ErrorKind,
        /// The learner's error.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A setting is out of range.
    #[error("invalid run setting `{what}`: {value}")]
    Config {
        /// The setting.
        what: &'static str,
        /// Its value.
        value: f64,
    },
    /// The learner could not answer a Jacobian query.
    #[error("jacobian failed at iteration {iteration}: {source}")]
    Jacobian {
        /// Iteration number.
        iteration: usize,
        /// What the error means ([`ErrorKind::Unavailable`]: the loop holds and goes on).
        kind: ErrorKind,
        /// The learner's error.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// No learner is attached ([`Learner::available`] said so): the sample was sent, no
    /// query was made.
    #[error("no learner attached at iteration {iteration}")]
    Unattached {
        /// Iteration number.
        iteration: usize,
    },
    /// The plant change asked for does not fit the plant.
    #[error(transparent)]
    Change(#[from] ChangeError),
}

impl RunError {
    /// Whether the error means the model was unavailable, so the loop holds its command and
    /// goes on ([`ErrorKind::Unavailable`], or no learner attached).
    pub fn unavailable(&self) -> bool {
        match self {
            RunError::Learn { kind, .. } | RunError::Jacobian { kind, .. } => {
                *kind == ErrorKind::Unavailable
            }
            RunError::Unattached { .. } => true,
            RunError::Config { .. } | RunError::Change(_) => false,
        }
    }
}

/// An iteration whose `learn` or `jacobian` failed: the command was held (the input is
/// unchanged), and `iteration` records what happened.
#[derive(Debug)]
pub struct HeldStep {
    /// The record (`answered == false`).
    pub iteration: Iteration,
    /// Why.
    pub error: RunError,
}

/// The controller's state between iterations: the current input, the noise source and the
/// query buffers (allocated once).
#[derive(Debug)]
pub struct Controller {
    cfg: RunConfig,
    rng: ChaCha8Rng,
    noise: Normal<f64>,
    x: Vec<f64>,
    x_prev: Vec<f64>,
    est: Estimate,
    iter: usize,
}

impl Controller {
    /// A controller for a plant with `input_dim` inputs, starting at `x = 0`.
    pub fn new(input_dim: usize, cfg: &RunConfig) -> Result<Self, RunError> {
        let noise = Normal::new(0.0, cfg.noise_std).map_err(|_| RunError::Config {
            what: "noise_std",
            value: cfg.noise_std,
        })?;
        Ok(Self {
            cfg: *cfg,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            noise,
            x: vec![0.0; input_dim],
            x_prev: vec![0.0; input_dim],
            est: Estimate::new(input_dim, 3),
            iter: 0,
        })
    }

    /// The current input (the command applied next).
    pub fn input(&self) -> &[f64] {
        &self.x
    }

    /// Iterations done so far.
    pub fn iterations(&self) -> usize {
        self.iter
    }

    /// One iteration (module docs). With `query == false` the sample is still learned
    /// (streamed) but no Jacobian is asked for and the command is held, as after a failed
    /// query. The record's wait comes from [`Learner::last_timing`] and its model size from
    /// [`Learner::model_size`] (zero when the learner does not know it without asking).
    // The held iteration's record travels by value in the error: no allocation per step.
    #[allow(clippy::result_large_err)]
    pub fn step<L, T>(
        &mut self,
        learner: &mut L,
        task: &mut T,
        query: bool,
    ) -> Result<Iteration, HeldStep>
    where
        L: Learner,
        T: Task,
    {
        self.iter += 1;
        let it = self.iter;
        let y_true = task.apply(&self.x);
        let n = &self.noise;
        let r = &mut self.rng;
        let y_obs = y_true + DVec3::new(n.sample(r), n.sample(r), n.sample(r));
        self.x_prev.copy_from_slice(&self.x);
        let us = |d: Duration| d.as_secs_f64() * 1e6;
        let t0 = Instant::now();
        let learned = learner.learn(&self.x, &y_obs.to_array());
        let t1 = Instant::now();
        let mut rec = Iteration {
            iter: it,
            time: it as f64,
            state: task.state().to_array(),
            distance: task.distance(),
            jacobian_error: f64::NAN,
            learn_us: us(t1 - t0),
            wait_us: 0.0,
            jacobian_us: 0.0,
            control_us: 0.0,
            total_us: us(t1 - t0),
            late_us: 0.0,
            answered: false,
            goal_index: 0,
            leaves: 0,
            basis_points: 0,
        };
        let seq = match learned {
            Ok(seq) => seq,
            Err(e) => {
                (rec.leaves, rec.basis_points) = size_of(learner);
                return Err(HeldStep {
                    iteration: rec,
                    error: RunError::Learn {
                        iteration: it,
                        kind: e.kind(),
                        source: Box::new(e),
                    },
                });
            }
        };
        if !query {
            (rec.leaves, rec.basis_points) = size_of(learner);
            return Err(HeldStep {
                iteration: rec,
                error: RunError::Unattached { iteration: it },
            });
        }
        let answer = learner.jacobian(&self.x, Some(seq), &mut self.est);
        let t2 = Instant::now();
        if let Err(e) = answer {
            rec.jacobian_us = us(t2 - t1);
            rec.total_us = us(t2 - t0);
            (rec.leaves, rec.basis_points) = size_of(learner);
            return Err(HeldStep {
                iteration: rec,
                error: RunError::Jacobian {
                    iteration: it,
                    kind: e.kind(),
                    source: Box::new(e),
                },
            });
        }
        let reached = task.reached();
        let distance = task.distance();
        if !reached {
            let dy = task.desired_change(y_obs);
            self.cfg
                .dls
                .step(&mut self.x, &self.est.jacobian, dy, distance, &mut self.rng);
        }
        let t3 = Instant::now();
        let wait = learner.last_timing().wait_within(t2 - t1);
        rec.wait_us = us(wait);
        rec.jacobian_us = us((t2 - t1).saturating_sub(wait));
        rec.control_us = us(t3 - t2);
        rec.total_us = us(t3 - t0);
        rec.answered = true;
        // Bookkeeping and scoring, outside the timed part.
        (rec.leaves, rec.basis_points) = size_of(learner);
        rec.jacobian_error = frobenius_error(&self.est.jacobian, &task.true_jacobian(&self.x_prev));
        Ok(rec)
    }
}

/// A histogram for nanosecond latencies up to 100 s, 3 significant digits.
#[allow(clippy::expect_used)]
pub fn latency_histogram() -> hdrhistogram::Histogram<u64> {
    hdrhistogram::Histogram::new_with_bounds(1, 100_000_000_000, 3)
        .expect("constant bounds are valid (low 1, high ≥ 2·low, 3 significant digits)")
}

/// Record a duration in nanoseconds (saturating into the histogram's range).
pub fn record(h: &mut hdrhistogram::Histogram<u64>, d: std::time::Duration) {
    h.saturating_record(d.as_nanos().clamp(1, u128::from(u64::MAX)) as u64);
}

fn frobenius_error(est: &[f64], truth: &[f64]) -> f64 {
    let num: f64 = est.iter().zip(truth).map(|(a, b)| (a - b) * (a - b)).sum();
    let den: f64 = truth.iter().map(|b| b * b).sum();
    (num / den.max(1e-300)).sqrt()
}

fn size_of<L: Learner>(learner: &L) -> (usize, usize) {
    learner
        .model_size()
        .map_or((0, 0), |s| (s.leaves, s.basis_points))
}

/// When a closed loop ends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Until {
    /// At the first goal, or after this many iterations.
    Goal {
        /// Iteration budget.
        max_iterations: usize,
    },
    /// After this much wall-clock time; reached goals are replaced by new ones.
    Elapsed(Duration),
}

/// What [`drive`] does when a step fails with an error not of kind
/// [`ErrorKind::Unavailable`] (those always hold the command and go on).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnError {
    /// End the run with the error (in process: a refused sample or query is a bug to see).
    Stop,
    /// Hold the command, count the iteration as without an answer, and go on (a real-time
    /// stream: a service restarted with another model, or refusing a request, must not end
    /// the robot's loop; the error is kept as `last_model_error`).
    Hold,
}

/// How [`drive`] runs: when it ends, what paces it, what an error does, where new goals come
/// from.
pub struct Plan<'a> {
    /// When to stop.
    pub until: Until,
    /// Immediate (in process) or the fixed-rate scheduler.
    pub clock: Clock,
    /// What an error other than [`ErrorKind::Unavailable`] does.
    pub on_error: OnError,
    /// The goal after a reached one, from the state reached (only with [`Until::Elapsed`]).
    pub next_goal: &'a mut dyn FnMut(DVec3) -> DVec3,
    /// Called after every iteration with the iterations so far.
    pub progress: &'a mut dyn FnMut(usize),
    /// Change the plant before iteration `.0` (0-based) and replace the goal in force with
    /// [`Plan::next_goal`]'s; goals reached before it are replaced the same way, and with
    /// [`Until::Goal`] the run ends at the first goal reached after the change.
    pub change: Option<(usize, PlantChange)>,
}

/// The outcome of [`drive`].
#[derive(Debug, Clone)]
pub struct LoopResult {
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
    /// How late the iterations started, ns (all zero on [`Clock::Immediate`]).
    pub start_late: hdrhistogram::Histogram<u64>,
    /// Wall-clock time of the run.
    pub elapsed: Duration,
    /// Stopped because [`Learner::stop_requested`] (SIGINT/SIGTERM).
    pub interrupted: bool,
    /// The last error that held an iteration, if any.
    pub last_model_error: Option<String>,
}

/// The closed loop, once for every learner and every clock: at each tick one
/// [`Controller::step`]. An error of kind [`ErrorKind::Unavailable`] (a learner service that
/// is gone or slow) holds the command, counts the iteration as *model unavailable*, keeps
/// the samples flowing, and stops the queries until [`Learner::available`] says a learner is
/// back, which is then [`Learner::resync`]ed; any other error ends the run with it or is held
/// the same way, as [`Plan::on_error`] says. The model's size for the last record comes from
/// [`Learner::fetch_model_size`] when the learner does not know it for free.
pub fn drive<L, T>(
    learner: &mut L,
    task: &mut T,
    cfg: &RunConfig,
    plan: Plan<'_>,
) -> Result<LoopResult, RunError>
where
    L: Learner,
    T: Task,
{
    let Plan {
        until,
        mut clock,
        on_error,
        next_goal,
        progress,
        change,
    } = plan;
    if let Some((at, _)) = change {
        // A change at 0 would replace the first goal before it is pursued; one at or past the
        // budget would never happen.
        if at == 0 || at >= cfg.max_iterations {
            return Err(RunError::Config {
                what: "change-at (1 ..< the iteration budget)",
                value: at as f64,
            });
        }
    }
    // The change's iteration, and the post-change goal's outcome once known.
    let mut changed_at: Option<usize> = None;
    let mut after_reached: Option<usize> = None;
    let mut ctl = Controller::new(task.input_dim(), cfg)?;
    let mut latency = latency_histogram();
    let mut parts = Parts::default();
    let mut late_h = latency_histogram();
    let mut iterations = Vec::with_capacity(cfg.max_iterations.min(1_000_000));
    let (mut unavailable, mut goals, mut goal_index) = (0u64, 0u64, 0usize);
    let mut first_goal_iterations = None;
    let first_goal = task.goal();
    let mut attached = true;
    let mut last_error = None;
    let mut interrupted = false;
    let started = Instant::now();
    let end = match until {
        Until::Elapsed(d) => started.checked_add(d),
        Until::Goal { .. } => None,
    };
    while iterations.len() < cfg.max_iterations {
        if learner.stop_requested() {
            interrupted = true;
            break;
        }
        if end.is_some_and(|e| clock.next_at_or_after(e)) {
            break;
        }
        let late = clock.wait();
        if matches!(clock, Clock::Fixed(_)) {
            record(&mut late_h, late);
        }
        if let Some((at, c)) = change {
            if changed_at.is_none() && iterations.len() == at {
                task.change(c).map_err(RunError::Change)?;
                task.set_goal(next_goal(task.state()));
                goal_index += 1;
                changed_at = Some(at);
            }
        }
        if !attached && learner.available() {
            // A learner is back (a restart may wait differently): pick up its settings.
            attached = learner.resync().is_ok();
        }
        let mut rec = match ctl.step(learner, task, attached) {
            Ok(rec) => {
                parts.record(&rec);
                rec
            }
            Err(held) if held.error.unavailable() || on_error == OnError::Hold => {
                unavailable += 1;
                if attached {
                    if held.error.unavailable() {
                        // Gone, or only slow? The learner checks (and may tidy up after a
                        // dead one); queries stop until it is available again.
                        attached = learner.available();
                    }
                    last_error = Some(held.error.to_string());
                }
                held.iteration
            }
            Err(held) => return Err(held.error),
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
            // The first goal only: a plant change replaces it (then it was not reached).
            if first_goal_iterations.is_none() && goal_index == 0 {
                first_goal_iterations = Some(iterations.len());
            }
            if let (Some(at), None) = (changed_at, after_reached) {
                after_reached = Some(iterations.len() - at);
            }
            // With a change still to come, or just after one, a reached goal is replaced
            // until the goal that follows the change is reached.
            let waiting_for_change = change.is_some() && changed_at.is_none();
            match until {
                Until::Goal { .. } if !waiting_for_change => break,
                _ => {
                    task.set_goal(next_goal(task.state()));
                    goal_index += 1;
                }
            }
        }
    }
    let elapsed = started.elapsed();
    if learner.model_size().is_none() {
        // Outside the timed loop: this one call may take longer than a period.
        if let (Ok(Some(s)), Some(last)) = (learner.fetch_model_size(), iterations.last_mut()) {
            last.leaves = s.leaves;
            last.basis_points = s.basis_points;
        }
    }
    // Outside the timed loop too (over IPC a stats round trip).
    let surprise = learner.surprise().ok().flatten();
    let (deadline_misses, skipped_slots) = clock.misses();
    Ok(LoopResult {
        run: RunResult {
            reached: first_goal_iterations.is_some(),
            // A first goal abandoned at a plant change was pursued until the change.
            first_goal_iterations: first_goal_iterations
                .unwrap_or(changed_at.unwrap_or(iterations.len())),
            final_error: task.distance(),
            goal: first_goal,
            after_change: changed_at.map(|at| {
                let after = &iterations[at.min(iterations.len())..];
                // The goal that followed the change only (with Until::Elapsed more follow).
                let after = &after[..after_reached.unwrap_or(after.len()).min(after.len())];
                let answered: Vec<f64> = after
                    .iter()
                    .filter(|r| r.answered && r.jacobian_error.is_finite())
                    .map(|r| r.jacobian_error)
                    .collect();
                AfterChange {
                    at,
                    reached: after_reached.is_some(),
                    iterations: after_reached.unwrap_or(after.len()),
                    jacobian_error: (!answered.is_empty())
                        .then(|| answered.iter().sum::<f64>() / answered.len() as f64),
                }
            }),
            iterations,
            latency,
            parts,
            surprise,
        },
        deadline_misses,
        skipped_slots,
        model_unavailable_iterations: unavailable,
        goals_reached: goals,
        start_late: late_h,
        elapsed,
        interrupted,
        last_model_error: last_error,
    })
}

/// Run the closed loop in process ([`drive`] on [`Clock::Immediate`]) until the goal is
/// reached or `max_iterations` pass. A failed `learn` or `jacobian` ends the run with its
/// error (an in-process model is never unavailable).
pub fn run<L, T>(learner: &mut L, task: &mut T, cfg: &RunConfig) -> Result<RunResult, RunError>
where
    L: Learner,
    T: Task,
{
    let plan = Plan {
        until: Until::Goal {
            max_iterations: cfg.max_iterations,
        },
        clock: Clock::Immediate,
        on_error: OnError::Stop,
        next_goal: &mut |g| g,
        progress: &mut |_| {},
        change: None,
    };
    Ok(drive(learner, task, cfg, plan)?.run)
}
