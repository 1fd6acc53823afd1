//! The paper's controller (Eqs. 21–22) and the two tasks of Section IV.
//!
//! Damped least squares on the learned Jacobian `J = ∇ₓf` (`3 × d_x`):
//! `Δx* = Jᵀ (J Jᵀ + w² I)⁻¹ Δy` (Eq. 22), then `x_{T+1} = x_T + ρ Δx* + ε` with exploration
//! noise `ε ~ N(0, (c · d)² I)`, `d` the distance to the goal (capped), so the robot explores
//! while the model is poor and settles as it approaches (Section IV-A). Inputs are clamped to
//! the actuator limit.
//!
//! What `Δy` is depends on the task ([`Task::desired_change`]):
//! - arm: the end-effector error, `Δy = goal − y_T`;
//! - mecanum: the change of body velocity that drives the pose to the goal. The desired world
//!   velocity is proportional to the position error, `v_w = k_p (p_goal − p)`, saturated at
//!   1 m/s; it is rotated into the body frame, `v_b = R(θ)ᵀ v_w`; the desired turn rate is
//!   `ω = k_θ · wrap(θ_goal − θ)`, saturated at 1 rad/s; `Δy = [v_b, ω] − y_T`.

use glam::{DMat3, DVec3};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::change::{ChangeError, PlantChange};
use crate::plants::{Mecanum, SpiralArm};

/// Damped-least-squares controller parameters (Table I: `w`, `ρ`) and the exploration gain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dls {
    /// Damping weight `w` of Eq. 21.
    pub w: f64,
    /// Step size `ρ`.
    pub rho: f64,
    /// Exploration: noise standard deviation per unit of distance to the goal, `c`.
    pub explore: f64,
    /// The distance used for the exploration noise is capped here, so a robot that is far off
    /// does not explore ever harder (a positive feedback loop when the model is still empty).
    pub explore_cap: f64,
    /// Actuator limit: every input component is clamped to `±limit` after the step.
    pub input_limit: f64,
}

impl Dls {
    /// `Δx* = Jᵀ (J Jᵀ + w² I)⁻¹ Δy` (Eq. 22) for a `3 × n` row-major `J`, into `out` (`n`).
    /// `J Jᵀ + w² I` is symmetric positive definite for `w > 0`, so the solve always exists.
    pub fn solve(&self, j: &[f64], n: usize, dy: DVec3, out: &mut [f64]) {
        let row = |r: usize| &j[r * n..(r + 1) * n];
        let dotr = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let w2 = self.w * self.w;
        let mut m = [[0.0; 3]; 3];
        for (r, mr) in m.iter_mut().enumerate() {
            for (c, mrc) in mr.iter_mut().enumerate() {
                *mrc = dotr(row(r), row(c)) + if r == c { w2 } else { 0.0 };
            }
        }
        let mm = DMat3::from_cols_array_2d(&m).transpose();
        let z = mm.inverse() * dy;
        for (i, o) in out.iter_mut().enumerate().take(n) {
            *o = j[i] * z.x + j[n + i] * z.y + j[2 * n + i] * z.z;
        }
    }

    /// One control step: `x ← clamp(x + ρ Δx* + ε, ±limit)`,
    /// `ε ~ N(0, (c · min(dist, cap))²)` per component.
    pub fn step<R: Rng>(&self, x: &mut [f64], j: &[f64], dy: DVec3, dist: f64, rng: &mut R) {
        let n = x.len();
        let mut dx = [0.0f64; 16];
        self.solve(j, n, dy, &mut dx[..n]);
        let sd = self.explore * dist.min(self.explore_cap);
        for (xi, d) in x.iter_mut().zip(&dx[..n]) {
            let e: f64 = StandardNormal.sample(rng);
            *xi = (*xi + self.rho * d + sd * e).clamp(-self.input_limit, self.input_limit);
        }
    }
}

/// A reaching task: the plant, its goal, and how to turn an observation into `Δy`.
pub trait Task {
    /// Input dimension of the plant.
    fn input_dim(&self) -> usize;
    /// Apply input `x` for one iteration and return the true (noise-free) output.
    fn apply(&mut self, x: &[f64]) -> DVec3;
    /// The analytic Jacobian of the plant at `x` (`3 × d_x`, row-major), for the error metric.
    fn true_jacobian(&self, x: &[f64]) -> Vec<f64>;
    /// `Δy` from the observed (noisy) output `y` (module docs).
    fn desired_change(&self, y: DVec3) -> DVec3;
    /// Distance to the goal in the task's own metric (drives the exploration noise).
    fn distance(&self) -> f64;
    /// Whether the goal is reached (on the true state).
    fn reached(&self) -> bool;
    /// The state to record: the pose `(x, y, θ)` or the end-effector position.
    fn state(&self) -> DVec3;
    /// The goal, in the same coordinates as [`Task::state`].
    fn goal(&self) -> DVec3;
    /// Replace the goal (used by long runs that chain goals).
    fn set_goal(&mut self, goal: DVec3);
    /// Change the plant (the drift experiments); a change the plant has no part for is
    /// refused.
    fn change(&mut self, c: PlantChange) -> Result<(), ChangeError>;
}

/// Wrap an angle to `(−π, π]`.
pub fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI;
    if r <= -std::f64::consts::PI {
        r + t
    } else {
        r
    }
}

/// The mecanum task: reach `goal = (x, y, θ)` within `tol_pos` m and `tol_ang` rad.
#[derive(Debug, Clone)]
pub struct MecanumTask {
    /// The robot.
    pub robot: Mecanum,
    /// Goal pose.
    pub goal: DVec3,
    /// Position gain `k_p`, 1/s.
    pub kp: f64,
    /// Heading gain `k_θ`, 1/s.
    pub ktheta: f64,
    /// Speed limit on the commanded body velocity, m/s.
    pub max_speed: f64,
    /// Turn-rate limit, rad/s.
    pub max_turn: f64,
    /// Position tolerance, m.
    pub tol_pos: f64,
    /// Heading tolerance, rad.
    pub tol_ang: f64,
}

impl MecanumTask {
    /// The paper's task: from `(0, 0, 0)` to `(0, 10, π/4)`, 0.05 m and 0.05 rad.
    pub fn paper() -> Self {
        Self::with_goal(DVec3::new(0.0, 10.0, std::f64::consts::FRAC_PI_4))
    }

    /// From `(0, 0, 0)` to `goal`.
    pub fn with_goal(goal: DVec3) -> Self {
        Self {
            robot: Mecanum::default(),
            goal,
            kp: 0.5,
            ktheta: 0.5,
            max_speed: 1.0,
            max_turn: 1.0,
            tol_pos: 0.05,
            tol_ang: 0.05,
        }
    }

    /// The desired body velocity `[v_b, ω]` (module docs).
    pub fn desired_velocity(&self) -> DVec3 {
        let p = self.robot.pose;
        let mut v = (self.goal.truncate() - p.truncate()) * self.kp;
        let speed = v.length();
        if speed > self.max_speed {
            v *= self.max_speed / speed;
        }
        let (s, c) = p.z.sin_cos();
        let vb = glam::DVec2::new(c * v.x + s * v.y, -s * v.x + c * v.y);
        let w = (self.ktheta * wrap(self.goal.z - p.z)).clamp(-self.max_turn, self.max_turn);
        DVec3::new(vb.x, vb.y, w)
    }
}

impl Task for MecanumTask {
    fn input_dim(&self) -> usize {
        4
    }
    fn apply(&mut self, x: &[f64]) -> DVec3 {
        let v = self.robot.step(&[x[0], x[1], x[2], x[3]]);
        DVec3::from_array(v)
    }
    fn true_jacobian(&self, _x: &[f64]) -> Vec<f64> {
        Mecanum::jacobian()
            .iter()
            .map(|v| v * self.robot.wheel_radius)
            .collect()
    }
    fn change(&mut self, c: PlantChange) -> Result<(), ChangeError> {
        match c {
            PlantChange::WheelRadius(f) => {
                self.robot.wheel_radius *= f;
                Ok(())
            }
            _ => Err(ChangeError::Unsupported {
                plant: "mecanum",
                change: c,
            }),
        }
    }
    fn desired_change(&self, y: DVec3) -> DVec3 {
        self.desired_velocity() - y
    }
    fn distance(&self) -> f64 {
        let p = self.robot.pose;
        let e = self.goal.truncate() - p.truncate();
        (e.length_squared() + wrap(self.goal.z - p.z).powi(2)).sqrt()
    }
    fn reached(&self) -> bool {
        let p = self.robot.pose;
        (self.goal.truncate() - p.truncate()).length() <= self.tol_pos
            && wrap(self.goal.z - p.z).abs() <= self.tol_ang
    }
    fn state(&self) -> DVec3 {
        self.robot.pose
    }
    fn goal(&self) -> DVec3 {
        self.goal
    }
    fn set_goal(&mut self, goal: DVec3) {
        self.goal = goal;
    }
}

/// The arm task: touch a sphere of radius `tol` around `goal` with the end effector.
#[derive(Debug, Clone)]
pub struct ArmTask {
    /// The arm.
    pub arm: SpiralArm,
    /// Current joint angles (the last applied input).
    pub q: [f64; 7],
    /// Goal position.
    pub goal: DVec3,
    /// Sphere radius, m.
    pub tol: f64,
}

impl ArmTask {
    /// Start at `q = 0` with the given goal.
    pub fn with_goal(goal: DVec3) -> Self {
        Self {
            arm: SpiralArm::standard(),
            q: [0.0; 7],
            goal,
            tol: 0.02,
        }
    }

    /// A random reachable goal: `fk(q_goal)`, `q_goal ~ U(−1, 1)⁷`, redrawn until it is at least
    /// `min_dist` from `from`.
    pub fn random_goal<R: Rng>(arm: &SpiralArm, from: DVec3, min_dist: f64, rng: &mut R) -> DVec3 {
        loop {
            let q: [f64; 7] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let g = arm.fk(&q);
            if (g - from).length() >= min_dist {
                return g;
            }
        }
    }
}

impl Task for ArmTask {
    fn input_dim(&self) -> usize {
        7
    }
    fn change(&mut self, c: PlantChange) -> Result<(), ChangeError> {
        c.apply_to_arm(&mut self.arm)
    }
    fn apply(&mut self, x: &[f64]) -> DVec3 {
        self.q = std::array::from_fn(|i| x[i]);
        self.arm.fk(&self.q)
    }
    fn true_jacobian(&self, x: &[f64]) -> Vec<f64> {
        self.arm.jacobian(&std::array::from_fn(|i| x[i])).to_vec()
    }
    fn desired_change(&self, y: DVec3) -> DVec3 {
        self.goal - y
    }
    fn distance(&self) -> f64 {
        (self.goal - self.arm.fk(&self.q)).length()
    }
    fn reached(&self) -> bool {
        self.distance() <= self.tol
    }
    fn state(&self) -> DVec3 {
        self.arm.fk(&self.q)
    }
    fn goal(&self) -> DVec3 {
        self.goal
    }
    fn set_goal(&mut self, goal: DVec3) {
        self.goal = goal;
    }
}

#[cfg(test)]
mod unit {
    use super::*;

    #[test]
    fn dls_inverts_a_well_conditioned_jacobian() {
        let j = [1.0, 0.2, 0.0, 0.5, 0.0, 1.0, 0.3, 0.0, 0.1, 0.0, 1.0, 0.4];
        let c = Dls {
            w: 1e-6,
            rho: 1.0,
            explore: 0.0,
            explore_cap: 0.0,
            input_limit: f64::INFINITY,
        };
        let dy = DVec3::new(0.3, -0.1, 0.7);
        let mut dx = [0.0; 4];
        c.solve(&j, 4, dy, &mut dx);
        for r in 0..3 {
            let got: f64 = (0..4).map(|i| j[r * 4 + i] * dx[i]).sum();
            assert!((got - dy[r]).abs() < 1e-9);
        }
        // With a zero Jacobian the step is zero (only exploration moves the robot).
        let mut z = [1.0; 4];
        c.solve(&[0.0; 12], 4, dy, &mut z);
        assert_eq!(z, [0.0; 4]);
    }

    #[test]
    fn wrap_is_into_minus_pi_pi() {
        for a in [-10.0, -3.5, -3.0, 0.0, 3.0, 3.2, 7.0, 100.0] {
            let w = wrap(a);
            assert!(w > -std::f64::consts::PI - 1e-12 && w <= std::f64::consts::PI);
            assert!(
                ((a - w) / std::f64::consts::TAU).fract().abs() < 1e-9
                    || ((a - w) / std::f64::consts::TAU).fract().abs() > 1.0 - 1e-9
            );
        }
    }

    #[test]
    fn mecanum_desired_velocity_is_saturated_and_in_the_body_frame() {
        let mut t = MecanumTask::paper();
        let v = t.desired_velocity();
        assert!((glam::DVec2::new(v.x, v.y).length() - 1.0).abs() < 1e-12);
        assert!(
            v.y > 0.99,
            "goal straight ahead along world y = body y at θ = 0: {v}"
        );
        t.robot.pose.z = std::f64::consts::FRAC_PI_2; // facing world y
        let v = t.desired_velocity();
        assert!(v.x > 0.99, "now the goal is along body x: {v}");
    }
}
