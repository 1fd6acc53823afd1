//! # lsogp-sim — the paper's two experiments, closed loop
//!
//! Section IV of the LSOGP paper: a robot whose model is unknown learns it on the fly and
//! reaches a goal using the learned gradient.
//!
//! - [`plants`]: the mecanum-wheeled robot (Eq. 20) and the 7-DOF spiral arm, with their
//!   analytic kinematics (used only to simulate and to score the learned Jacobian; the learner
//!   sees only `(x, y_noisy)` samples).
//! - [`dynamics`]: the spiral arm's rigid-body parameters and its inverse dynamics by the
//!   recursive Newton–Euler algorithm (the inverse-dynamics benchmark of `lsogp-bench`).
//! - [`change`]: plant changes for drift experiments (`link-scale:F`, `joint-offset:RAD`,
//!   `wheel-radius:F`), applied once at an iteration by [`runner::drive`]
//!   ([`runner::Plan::change`]), with the goal that follows reported as
//!   [`change::AfterChange`] (`after_change` in summary.json, a red line in the plots).
//! - [`control`]: the damped-least-squares step of Eqs. 21–22 with exploration noise
//!   proportional to the distance to the goal, and the two tasks.
//! - [`runner`]: the loop, written once against [`lsogp::Learner`]: [`runner::Controller::step`]
//!   (one iteration) and [`runner::drive`] (the loop around it, for any learner and any
//!   [`clock::Clock`]; errors of kind `Unavailable` hold the command), so the same code runs
//!   with the in-process model and over any transport.
//! - [`clock`]: the fixed-rate [`clock::Scheduler`] (absolute deadlines, overrun rule), also
//!   used by the benchmarks' paced loads.
//! - [`stream`]: the closed loop at a fixed rate for a plant ([`stream::closed_loop`], over
//!   iceoryx2 when the learner is `lsogp_client::Client`) and its `summary.json`;
//!   [`open_loop`]: samples along a random walk, no control, for load tests.
//! - [`remote`]: the service over either transport ([`remote::Remote`]: iceoryx2's `Client`,
//!   or Zenoh's `ZenohClient` with the feature `zenoh`; [`remote::Transport`]).
//! - [`fleet`]: K robots closing their own loops at once through one learner (or one each).
//! - [`demo`]: the learner service as a child process of the simulator binary (started,
//!   watched and stopped), used by `lsogp-sim demo`.
//! - [`prior`]: prior means for the plants ([`prior::NominalArm`]: the arm's kinematics with
//!   wrong link lengths), for `lsogp-sim run arm --prior nominal`.
//! - [`output`] and [`plot`]: `iterations.csv`, `summary.json`, `latency.hgrm`, PNG plots.
//!
//! [`Plant`] bundles each experiment's settings (Table I and the documented controller gains).

pub mod change;
pub mod clock;
pub mod control;
pub mod demo;
pub mod dynamics;
pub mod fleet;
pub mod fresh;
pub mod open_loop;
pub mod output;
pub mod plants;
pub mod plot;
pub mod prior;
pub mod remote;
pub mod runner;
pub mod stream;

use control::{ArmTask, Dls, MecanumTask, Task};
use glam::DVec3;
use lsogp::Params;
use runner::RunConfig;

/// The two experiments.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Plant {
    /// Mecanum-wheeled robot: wheel velocities → body velocities.
    Mecanum,
    /// 7-DOF spiral manipulator: joint angles → end-effector position.
    Arm,
}

impl Plant {
    /// Name used in file names and summaries.
    pub fn name(self) -> &'static str {
        match self {
            Plant::Mecanum => "mecanum",
            Plant::Arm => "arm",
        }
    }

    /// Learner parameters: Table I (`P = I`, `σ_ε`, `ν = 0.01`, `r_max = 200`, pruning above
    /// 100 points).
    pub fn learner_params(self) -> Params {
        match self {
            Plant::Mecanum => Params::mecanum(),
            Plant::Arm => Params::arm(),
        }
    }

    /// Observation noise of the plant, `σ_ε` (Table I).
    pub fn noise_std(self) -> f64 {
        match self {
            Plant::Mecanum => 0.05,
            Plant::Arm => 0.01,
        }
    }

    /// Controller: `w` and `ρ` from Table I (except the arm's `w`, see [`ARM_DAMPING`]),
    /// exploration gain `c` (noise std per unit of distance to the goal), its cap and the
    /// actuator limit, chosen for these tasks (sim/README.md).
    pub fn controller(self) -> Dls {
        match self {
            Plant::Mecanum => Dls {
                w: 0.01,
                rho: 0.1,
                explore: MECANUM_EXPLORE,
                explore_cap: 10.0,
                input_limit: MECANUM_WHEEL_LIMIT,
            },
            Plant::Arm => Dls {
                // Table I has w = 0.1; 0.05 is needed to meet the target (sim/README.md).
                w: ARM_DAMPING,
                rho: 0.1,
                explore: ARM_EXPLORE,
                explore_cap: 1.0,
                input_limit: f64::INFINITY,
            },
        }
    }

    /// The paper's iteration budget: 250 for the mecanum robot, 500 for the arm.
    pub fn default_max_iterations(self) -> usize {
        match self {
            Plant::Mecanum => 250,
            Plant::Arm => 500,
        }
    }

    /// The run configuration for a seed.
    pub fn run_config(self, seed: u64, max_iterations: usize) -> RunConfig {
        RunConfig {
            max_iterations,
            seed,
            noise_std: self.noise_std(),
            dls: self.controller(),
        }
    }

    /// A new random goal after one was reached (`--duration` runs): for the mecanum robot a
    /// pose 2–5 m from the current position in a random direction with a random heading; for
    /// the arm a random reachable point at least 0.3 m from the end effector.
    pub fn next_goal<R: rand::Rng>(self, state: DVec3, rng: &mut R) -> DVec3 {
        match self {
            Plant::Mecanum => {
                let r = rng.random_range(2.0..5.0);
                let phi = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
                let heading = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
                DVec3::new(state.x + r * phi.cos(), state.y + r * phi.sin(), heading)
            }
            Plant::Arm => {
                let arm = plants::SpiralArm::standard();
                ArmTask::random_goal(&arm, state, 0.3, rng)
            }
        }
    }

    /// The task for a seed: the paper's goal for the mecanum robot, a random reachable goal
    /// (seeded) for the arm, unless `goal` is given.
    pub fn task(self, seed: u64, goal: Option<DVec3>) -> Box<dyn Task> {
        match self {
            Plant::Mecanum => {
                Box::new(goal.map_or_else(MecanumTask::paper, MecanumTask::with_goal))
            }
            Plant::Arm => {
                let arm = plants::SpiralArm::standard();
                let g = goal.unwrap_or_else(|| {
                    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(
                        seed ^ 0x9e37_79b9_7f4a_7c15,
                    );
                    ArmTask::random_goal(&arm, arm.fk(&[0.0; 7]), 0.3, &mut rng)
                });
                Box::new(ArmTask::with_goal(g))
            }
        }
    }
}

/// Exploration gain of the mecanum task (wheel-velocity noise std per unit of distance).
pub const MECANUM_EXPLORE: f64 = 0.03;
/// Wheel-velocity limit of the mecanum robot, m/s (a 1 m/s body speed plus a full turn rate
/// needs at most about 2).
pub const MECANUM_WHEEL_LIMIT: f64 = 2.0;
/// Damping `w` of the arm controller. Table I gives 0.1; with it 96 of 100 random goals are
/// touched within 500 iterations, the misses stalling a few centimetres short where the
/// learned Jacobian is weak in one direction and `w` damps that direction away. With 0.05
/// all 100 are (sim/README.md).
pub const ARM_DAMPING: f64 = 0.05;
/// Exploration gain of the arm task (joint-angle noise std in rad per metre of distance).
pub const ARM_EXPLORE: f64 = 0.1;

impl<T: Task + ?Sized> Task for Box<T> {
    fn input_dim(&self) -> usize {
        (**self).input_dim()
    }
    fn apply(&mut self, x: &[f64]) -> DVec3 {
        (**self).apply(x)
    }
    fn true_jacobian(&self, x: &[f64]) -> Vec<f64> {
        (**self).true_jacobian(x)
    }
    fn desired_change(&self, y: DVec3) -> DVec3 {
        (**self).desired_change(y)
    }
    fn distance(&self) -> f64 {
        (**self).distance()
    }
    fn reached(&self) -> bool {
        (**self).reached()
    }
    fn state(&self) -> DVec3 {
        (**self).state()
    }
    fn goal(&self) -> DVec3 {
        (**self).goal()
    }
    fn set_goal(&mut self, goal: DVec3) {
        (**self).set_goal(goal)
    }
    fn change(&mut self, c: change::PlantChange) -> Result<(), change::ChangeError> {
        (**self).change(c)
    }
}
