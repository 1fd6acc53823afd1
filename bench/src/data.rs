//! The benchmark streams: 7-D inputs, 3-D outputs, from the spiral arm's forward kinematics
//! (`lsogp_sim::plants::SpiralArm`, the arm of the experiments) or a smooth synthetic
//! function, along control-like trajectories or as independent random joint vectors
//! (exploration); and the normalised mean squared error on a held-out set.

use lsogp_sim::plants::SpiralArm;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The function learned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Target {
    /// End-effector position of the 7-DOF spiral arm (m).
    Arm,
    /// `[sin(x₀+x₁) + ½cos(x₂−x₃), cos(x₄)·sin(x₅) + 0.3x₆, ½sin(x₀x₆) + ½cos(x₁+x₂+x₃)]`.
    Smooth,
}

/// How the inputs move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Inputs {
    /// Control-like paths: each joint moves 5 % of the way to a target per sample, with a
    /// little noise; the target, uniform in [−1.5, 1.5]⁷, changes every 200 samples.
    Trajectory,
    /// Independent joint vectors, uniform in [−1.5, 1.5]⁷ (exploration).
    Exploration,
}

/// Observation noise of the streams (σ_ε of the arm preset, Table I).
pub const NOISE_STD: f64 = 0.01;

/// The noise-free target value at `x`.
pub fn truth(target: Target, arm: &SpiralArm, x: &[f64; 7]) -> [f64; 3] {
    match target {
        Target::Arm => arm.fk(x).to_array(),
        Target::Smooth => [
            (x[0] + x[1]).sin() + 0.5 * (x[2] - x[3]).cos(),
            x[4].cos() * x[5].sin() + 0.3 * x[6],
            0.5 * (x[0] * x[6]).sin() + 0.5 * (x[1] + x[2] + x[3]).cos(),
        ],
    }
}

/// A seeded sample stream.
#[derive(Debug, Clone)]
pub struct Source {
    target: Target,
    inputs: Inputs,
    arm: SpiralArm,
    rng: ChaCha8Rng,
    q: [f64; 7],
    goal: [f64; 7],
    t: usize,
}

impl Source {
    /// A stream starting at `q = 0`.
    pub fn new(target: Target, inputs: Inputs, seed: u64) -> Self {
        Self {
            target,
            inputs,
            arm: SpiralArm::standard(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            q: [0.0; 7],
            goal: [0.0; 7],
            t: 0,
        }
    }

    /// The same stream for another arm (a changed plant: `lsogp-bench drift`).
    pub fn with_arm(mut self, arm: SpiralArm) -> Self {
        self.arm = arm;
        self
    }

    /// The next input, without its output (for held-out sets).
    pub fn next_input(&mut self) -> [f64; 7] {
        match self.inputs {
            Inputs::Exploration => {
                for v in &mut self.q {
                    *v = self.rng.random_range(-1.5..1.5);
                }
            }
            Inputs::Trajectory => {
                if self.t % 200 == 0 {
                    for v in &mut self.goal {
                        *v = self.rng.random_range(-1.5..1.5);
                    }
                }
                for i in 0..7 {
                    self.q[i] +=
                        0.05 * (self.goal[i] - self.q[i]) + 0.01 * self.rng.random_range(-1.0..1.0);
                }
            }
        }
        self.t += 1;
        self.q
    }

    /// The next sample: input and noisy output (Gaussian noise, σ = [`NOISE_STD`]).
    pub fn next_sample(&mut self) -> ([f64; 7], [f64; 3]) {
        let x = self.next_input();
        let mut y = truth(self.target, &self.arm, &x);
        for v in &mut y {
            let e: f64 = self.rng.sample(rand_distr::StandardNormal);
            *v += NOISE_STD * e;
        }
        (x, y)
    }

    /// `n` held-out inputs of the same distribution (another seed) with noise-free outputs.
    pub fn test_set(target: Target, inputs: Inputs, seed: u64, n: usize) -> TestSet {
        Self::test_set_of(target, inputs, seed, n, &SpiralArm::standard())
    }

    /// [`Source::test_set`] for another arm.
    pub fn test_set_of(
        target: Target,
        inputs: Inputs,
        seed: u64,
        n: usize,
        arm: &SpiralArm,
    ) -> TestSet {
        let mut s = Source::new(target, inputs, seed ^ 0xdead_beef_cafe_f00d);
        // Trajectories: spread the held-out points over many targets, not one path.
        let stride = if inputs == Inputs::Trajectory { 37 } else { 1 };
        let mut x = Vec::with_capacity(n);
        for i in 0..n * stride {
            let q = s.next_input();
            if i % stride == 0 {
                x.push(q);
            }
        }
        let y = x.iter().map(|q| truth(target, arm, q)).collect();
        TestSet { x, y }
    }
}

/// Held-out inputs and their noise-free outputs.
#[derive(Debug, Clone)]
pub struct TestSet {
    /// Inputs.
    pub x: Vec<[f64; 7]>,
    /// Noise-free outputs.
    pub y: Vec<[f64; 3]>,
}

impl TestSet {
    /// Normalised mean squared error of `pred` (one row per point): per output the MSE over
    /// the variance of the true output ([`nmse`]), averaged over the outputs.
    pub fn nmse(&self, pred: &[[f64; 3]]) -> f64 {
        nmse(pred, &self.y).iter().sum::<f64>() / 3.0
    }
}

/// Normalised mean squared error per output: MSE / Var(truth) over the rows the two share
/// (the MSE itself for an output whose truth is constant).
pub fn nmse<P: AsRef<[f64]>, T: AsRef<[f64]>>(pred: &[P], truth: &[T]) -> Vec<f64> {
    let dy = truth.first().map_or(0, |t| t.as_ref().len());
    let n = truth.len().min(pred.len()).max(1) as f64;
    (0..dy)
        .map(|j| {
            let mean = truth.iter().map(|t| t.as_ref()[j]).sum::<f64>() / n;
            let var = truth
                .iter()
                .map(|t| (t.as_ref()[j] - mean).powi(2))
                .sum::<f64>()
                / n;
            let mse = pred
                .iter()
                .zip(truth)
                .map(|(p, t)| (p.as_ref()[j] - t.as_ref()[j]).powi(2))
                .sum::<f64>()
                / n;
            if var > 0.0 {
                mse / var
            } else {
                mse
            }
        })
        .collect()
}
