//! The inverse-dynamics stream: the spiral arm's `(q, q̇, q̈) → τ` (21 inputs, 7 torques) from
//! the recursive Newton–Euler algorithm (`lsogp_sim::dynamics`), along smooth random
//! trajectories, standardised.
//!
//! A trajectory segment moves every joint as a sum of three sines,
//! `q_j(t) = o_j + Σ_m A_jm sin(2π f_jm t + φ_jm)` with `o ~ U(−0.5, 0.5)`,
//! `A ~ U(0.1, 0.4)` rad and `f ~ U(0.05, 0.4)` Hz, sampled every 10 ms for 10 s, so `q̇` and
//! `q̈` are exact; the stream strings segments of new draws together. Torques get Gaussian
//! noise of 2 % of each joint's standard deviation. Of the training stream every 10th sample is
//! held out (noise-free), interleaved; a fresh stream of another seed gives the second test
//! set (never tuned on). Inputs and outputs are standardised with the training samples' mean
//! and standard deviation, and every learner and the exact GP use the isotropic kernel of
//! length-scale [`LENGTHSCALE`] on them.

use lsogp_sim::dynamics::ArmDynamics;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Sampling period, s.
pub const DT: f64 = 0.01;
/// Samples per trajectory segment (10 s); each segment draws new sines.
pub const SEGMENT: usize = 1000;
/// Kernel length-scale of the learners and the exact GP on the standardised inputs.
pub const LENGTHSCALE: f64 = 2.0;
/// Observation noise, relative to each torque's standard deviation (so also in standardised
/// units).
pub const NOISE_REL: f64 = 0.02;

/// One smooth random joint trajectory.
#[derive(Debug, Clone)]
pub struct SineTrajectory {
    offset: [f64; 7],
    amp: [[f64; 3]; 7],
    freq: [[f64; 3]; 7],
    phase: [[f64; 3]; 7],
}

impl SineTrajectory {
    /// A trajectory drawn from `seed`.
    pub fn new(seed: u64) -> Self {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        let mut t = Self {
            offset: [0.0; 7],
            amp: [[0.0; 3]; 7],
            freq: [[0.0; 3]; 7],
            phase: [[0.0; 3]; 7],
        };
        for j in 0..7 {
            t.offset[j] = r.random_range(-0.5..0.5);
            for m in 0..3 {
                t.amp[j][m] = r.random_range(0.1..0.4);
                t.freq[j][m] = r.random_range(0.05..0.4);
                t.phase[j][m] = r.random_range(0.0..std::f64::consts::TAU);
            }
        }
        t
    }

    /// `(q, q̇, q̈)` at time `t`.
    pub fn state(&self, t: f64) -> ([f64; 7], [f64; 7], [f64; 7]) {
        let (mut q, mut qd, mut qdd) = (self.offset, [0.0; 7], [0.0; 7]);
        for j in 0..7 {
            for m in 0..3 {
                let w = std::f64::consts::TAU * self.freq[j][m];
                let (s, c) = (w * t + self.phase[j][m]).sin_cos();
                let a = self.amp[j][m];
                q[j] += a * s;
                qd[j] += a * w * c;
                qdd[j] -= a * w * w * s;
            }
        }
        (q, qd, qdd)
    }
}

/// Raw (unstandardised) samples: input `[q, q̇, q̈]` and noise-free torque, every `DT`, a
/// new trajectory segment every [`SEGMENT`] samples.
fn raw(seed: u64, n: usize) -> Vec<(Vec<f64>, Vec<f64>)> {
    let dyn_ = ArmDynamics::standard();
    let mut traj = SineTrajectory::new(seed);
    (0..n)
        .map(|i| {
            if i % SEGMENT == 0 && i > 0 {
                traj = SineTrajectory::new(seed.wrapping_add(i as u64));
            }
            let (q, qd, qdd) = traj.state((i % SEGMENT) as f64 * DT);
            let tau = dyn_.inverse_dynamics(&q, &qd, &qdd);
            ([q, qd, qdd].concat(), tau.to_vec())
        })
        .collect()
}

/// Per-column mean and standard deviation.
fn moments(rows: &[Vec<f64>]) -> (Vec<f64>, Vec<f64>) {
    let (n, d) = (rows.len().max(1) as f64, rows.first().map_or(0, Vec::len));
    let mean: Vec<f64> = (0..d)
        .map(|c| rows.iter().map(|r| r[c]).sum::<f64>() / n)
        .collect();
    let std = (0..d)
        .map(|c| {
            let v = rows.iter().map(|r| (r[c] - mean[c]).powi(2)).sum::<f64>() / n;
            v.sqrt().max(1e-12)
        })
        .collect();
    (mean, std)
}

fn standardise(rows: &mut [Vec<f64>], (mean, std): &(Vec<f64>, Vec<f64>)) {
    for r in rows {
        for (c, v) in r.iter_mut().enumerate() {
            *v = (*v - mean[c]) / std[c];
        }
    }
}

/// The benchmark stream: `n_train` noisy standardised training samples, the interleaved
/// held-out samples and `fresh` samples of a fresh trajectory (spread over ten times as long).
pub fn stream(seed: u64, n_train: usize, fresh: usize) -> crate::accuracy::Stream {
    let total = n_train + n_train / 9 + 1;
    let samples = raw(seed, total);
    let (mut tx, mut ty, mut hx, mut hy) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (i, (x, y)) in samples.into_iter().enumerate() {
        if i % 10 == 9 {
            hx.push(x);
            hy.push(y);
        } else if tx.len() < n_train {
            tx.push(x);
            ty.push(y);
        }
    }
    let fresh_raw: Vec<_> = raw(seed ^ 0x00F2_E511, fresh * 10)
        .into_iter()
        .step_by(10)
        .collect();
    let (mut fx, mut fy): (Vec<_>, Vec<_>) = fresh_raw.into_iter().unzip();
    let (mx, my) = (moments(&tx), moments(&ty));
    for set in [&mut tx, &mut hx, &mut fx] {
        standardise(set, &mx);
    }
    for set in [&mut ty, &mut hy, &mut fy] {
        standardise(set, &my);
    }
    // Noise after standardising: NOISE_REL of each torque's standard deviation.
    let mut r = ChaCha8Rng::seed_from_u64(seed ^ 0x0015E);
    let train = tx
        .into_iter()
        .zip(ty)
        .map(|(x, mut y)| {
            for v in &mut y {
                let e: f64 = r.sample(rand_distr::StandardNormal);
                *v += NOISE_REL * e;
            }
            (x, y)
        })
        .collect();
    crate::accuracy::Stream {
        train,
        tests: vec![
            ("InvDyn interleaved".into(), hx, hy),
            ("InvDyn fresh".into(), fx, fy),
        ],
        noise_std: NOISE_REL,
        precision: Some(1.0 / (LENGTHSCALE * LENGTHSCALE)),
        min_residual: None,
    }
}

#[cfg(test)]
mod unit {
    use super::*;

    #[test]
    fn velocities_and_accelerations_are_the_derivatives_of_the_path() {
        let t = SineTrajectory::new(3);
        let h = 1e-5;
        for time in [0.0, 1.3, 7.9] {
            let (q, qd, qdd) = t.state(time);
            let (qp, qdp, _) = t.state(time + h);
            let (qm, qdm, _) = t.state(time - h);
            for j in 0..7 {
                assert!((qd[j] - (qp[j] - qm[j]) / (2.0 * h)).abs() < 1e-7);
                assert!((qdd[j] - (qdp[j] - qdm[j]) / (2.0 * h)).abs() < 1e-7);
                assert!(q[j].abs() < 2.0);
            }
        }
    }

    #[test]
    fn the_stream_is_standardised_and_split_as_documented() {
        let s = stream(1, 900, 50);
        assert_eq!(s.train.len(), 900);
        assert_eq!(s.tests[0].1.len(), 100);
        assert_eq!(s.tests[1].1.len(), 50);
        let xs: Vec<Vec<f64>> = s.train.iter().map(|d| d.0.clone()).collect();
        let (m, sd) = moments(&xs);
        assert!(m.iter().all(|v| v.abs() < 1e-9) && sd.iter().all(|v| (v - 1.0).abs() < 1e-9));
        assert!(s.train.iter().all(|(x, y)| x.len() == 21 && y.len() == 7));
    }
}
