//! The closed loop of Section IV, written once against [`lsogp::Learner`] so that it runs the
//! same with the in-process model and with the IPC client.
//!
//! One iteration: apply `x_T` to the plant → observe `y_T = f(x_T) + ε` → `learn(x_T, y_T)`
//! (returns its sequence number) → `jacobian(x_T)` once that sample is learned → `Δy` from
//! the task → damped-least-squares step to `x_{T+1}`. The iteration time is learn + jacobian +
//! control (the plant's own simulation is not part of the controller's budget).

use std::time::Instant;

use glam::DVec3;
use lsogp::{Estimate, Learner};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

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
    /// Simulated time, s (iteration × dt for the mecanum robot, iteration count for the arm).
    pub time: f64,
    /// State after applying this iteration's input: pose `(x, y, θ)` or end effector.
    pub state: [f64; 3],
    /// Distance to the goal after applying the input.
    pub distance: f64,
    /// `‖J_learned − J_true‖_F / ‖J_true‖_F` at this iteration's input.
    pub jacobian_error: f64,
    /// Time of `learn`, µs.
    pub learn_us: f64,
    /// Time of `jacobian` (including waiting until the sample is learned), µs.
    pub jacobian_us: f64,
    /// Time of the controller step, µs.
    pub control_us: f64,
    /// learn + jacobian + control, µs.
    pub total_us: f64,
    /// Leaves of the model after this iteration (when the learner reports it).
    pub leaves: usize,
    /// Basis points of the model after this iteration.
    pub basis_points: usize,
}

/// The outcome of a run.
#[derive(Debug, Clone)]
pub struct RunResult {
    /// Every iteration, in order.
    pub iterations: Vec<Iteration>,
    /// Whether the goal was reached.
    pub reached: bool,
    /// Distance to the goal at the end.
    pub final_error: f64,
    /// The goal.
    pub goal: DVec3,
    /// Per-iteration time (learn + jacobian + control) in nanoseconds.
    pub latency: hdrhistogram::Histogram<u64>,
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
        /// The learner's error.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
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

/// Run the closed loop until the goal is reached or `max_iterations` pass. `model_size`
/// reports `(leaves, basis points)` of the learner for the record (return `(0, 0)` if unknown).
pub fn run<L, T>(
    learner: &mut L,
    task: &mut T,
    cfg: &RunConfig,
    model_size: &mut dyn FnMut(&L) -> (usize, usize),
) -> Result<RunResult, RunError>
where
    L: Learner,
    L::LearnError: Send + Sync,
    L::QueryError: Send + Sync,
    T: Task,
{
    let dx = task.input_dim();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let noise = Normal::new(0.0, cfg.noise_std).map_err(|_| RunError::Config {
        what: "noise_std",
        value: cfg.noise_std,
    })?;
    let mut x = vec![0.0; dx];
    let mut est = Estimate::new(dx, 3);
    let mut latency = latency_histogram();
    let mut iterations = Vec::with_capacity(cfg.max_iterations);
    let mut reached = false;
    for it in 1..=cfg.max_iterations {
        let y_true = task.apply(&x);
        let y_obs = y_true
            + DVec3::new(
                noise.sample(&mut rng),
                noise.sample(&mut rng),
                noise.sample(&mut rng),
            );
        let t0 = Instant::now();
        let seq = learner
            .learn(&x, &y_obs.to_array())
            .map_err(|e| RunError::Learn {
                iteration: it,
                source: Box::new(e),
            })?;
        let t1 = Instant::now();
        learner
            .jacobian(&x, Some(seq), &mut est)
            .map_err(|e| RunError::Jacobian {
                iteration: it,
                source: Box::new(e),
            })?;
        let t2 = Instant::now();
        let jacobian_error = frobenius_error(&est.jacobian, &task.true_jacobian(&x));
        let now_reached = task.reached();
        let distance = task.distance();
        let t3 = Instant::now();
        if !now_reached {
            let dy = task.desired_change(y_obs);
            cfg.dls.step(&mut x, &est.jacobian, dy, distance, &mut rng);
        }
        let t4 = Instant::now();
        let total = (t2 - t0) + (t4 - t3);
        record(&mut latency, total);
        let (leaves, basis_points) = model_size(learner);
        let us = |d: std::time::Duration| d.as_secs_f64() * 1e6;
        iterations.push(Iteration {
            iter: it,
            time: it as f64,
            state: task.state().to_array(),
            distance,
            jacobian_error,
            learn_us: us(t1 - t0),
            jacobian_us: us(t2 - t1),
            control_us: us(t4 - t3),
            total_us: us(total),
            leaves,
            basis_points,
        });
        if now_reached {
            reached = true;
            break;
        }
    }
    Ok(RunResult {
        final_error: task.distance(),
        goal: task.goal(),
        iterations,
        reached,
        latency,
    })
}
