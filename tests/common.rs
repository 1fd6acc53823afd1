//! Shared helpers: seeded streams, a from-scratch exact GP, tolerance checks.

use lsogp::{Lsogp, Params, Topology, Workspace};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Uniform vector in `[-a, a]^n`.
pub fn uniform(r: &mut ChaCha8Rng, n: usize, a: f64) -> Vec<f64> {
    (0..n).map(|_| r.random_range(-a..a)).collect()
}

/// A smooth nonlinear test function `R^dx → R^dy`.
pub fn smooth(x: &[f64], dy: usize) -> Vec<f64> {
    (0..dy)
        .map(|j| {
            let mut s = 0.0;
            for (i, &xi) in x.iter().enumerate() {
                s += ((i + 1) as f64 * 0.7 + j as f64).sin() * (xi * (0.5 + 0.3 * j as f64)).sin();
            }
            s + 0.1 * x[0] * x[x.len() - 1]
        })
        .collect()
}

/// `|a - b| <= atol + rtol |b|`.
pub fn close(a: f64, b: f64, atol: f64, rtol: f64) -> bool {
    (a - b).abs() <= atol + rtol * b.abs()
}

/// The exact batch GP on `(xs, ys)` (one output column `j`), RBF kernel with precision `p`
/// (diagonal), signal variance `s2`, noise variance `n2`. Returns (mean, latent variance) at `x`.
pub struct ExactGp {
    xs: Vec<Vec<f64>>,
    prec: Vec<f64>,
    s2: f64,
    alpha: Vec<DVector<f64>>,
    chol: nalgebra::Cholesky<f64, nalgebra::Dyn>,
}

impl ExactGp {
    pub fn fit(xs: &[Vec<f64>], ys: &[Vec<f64>], prec: &[f64], s2: f64, n2: &[f64]) -> Vec<Self> {
        let t = xs.len();
        let dy = ys[0].len();
        (0..dy)
            .map(|j| {
                let mut k = DMatrix::zeros(t, t);
                for a in 0..t {
                    for b in 0..t {
                        k[(a, b)] = kern(&xs[a], &xs[b], prec, s2);
                    }
                    k[(a, a)] += n2[j];
                }
                let chol = k.cholesky().expect("K + σ²I is SPD");
                let y = DVector::from_iterator(t, ys.iter().map(|y| y[j]));
                let alpha = chol.solve(&y);
                Self {
                    xs: xs.to_vec(),
                    prec: prec.to_vec(),
                    s2,
                    alpha: vec![alpha],
                    chol,
                }
            })
            .collect()
    }

    pub fn predict(&self, x: &[f64]) -> (f64, f64) {
        let ks = DVector::from_iterator(
            self.xs.len(),
            self.xs.iter().map(|xi| kern(x, xi, &self.prec, self.s2)),
        );
        let mean = ks.dot(&self.alpha[0]);
        let v = self.chol.solve(&ks);
        (mean, self.s2 - ks.dot(&v))
    }
}

pub fn kern(a: &[f64], b: &[f64], prec: &[f64], s2: f64) -> f64 {
    let q: f64 = a
        .iter()
        .zip(b)
        .zip(prec)
        .map(|((x, y), p)| p * (x - y) * (x - y))
        .sum();
    s2 * (-0.5 * q).exp()
}

/// Predict (mean, var) at `x` with a fresh workspace.
pub fn predict(m: &Lsogp, ws: &mut Workspace, x: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let dy = m.output_dim();
    let (mut mean, mut var) = (vec![0.0; dy], vec![0.0; dy]);
    m.predict(x, ws, &mut mean, &mut var).unwrap();
    (mean, var)
}

/// Feed `n` samples of `smooth` on `[-a, a]^dx` with noise `noise` into `m`.
pub fn feed(m: &mut Lsogp, r: &mut ChaCha8Rng, n: usize, a: f64, noise: f64) {
    let (dx, dy) = (m.input_dim(), m.output_dim());
    for _ in 0..n {
        let x = uniform(r, dx, a);
        let mut y = smooth(&x, dy);
        for v in &mut y {
            *v += noise * r.random_range(-1.0..1.0);
        }
        m.learn(&x, &y).unwrap();
    }
}

/// Params with small structure so that trees grow quickly in tests.
pub fn small_tree(dx: usize, dy: usize, r_max: usize, max_children: usize) -> Params {
    Params {
        r_max,
        max_children,
        prune_after: r_max / 2,
        noise_std: vec![0.05],
        topology: Topology::Tree,
        ..Params::new(dx, dy)
    }
}
